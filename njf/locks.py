"""Lock files: one process at a time writes a data set shard or a model, and claims a new data set folder.

A job array resubmitted while its first job still runs, or two trainings given the same ``--out``,
used to run side by side: a second generator of the same shard deleted the first one's temporary
files at start-up (the first then failed to rename its sample into place), and two trainings left a
model file of one run beside the training state of the other, which ``--resume`` then mixed into
one model. :func:`held` refuses the second process at once instead (or, with ``wait``, lets it wait
its turn), and :func:`shared` tells a generator whether any other runs on the same data set, so that
it only removes temporary files when none can be a live writer's.

The locks are ``flock(2)`` on hidden files beside what is written, so they are released however their
holder ends (``kill -9`` included) and never have to be cleaned up by hand; the last holder removes the
file. A file system without ``flock`` (some network mounts), a folder where the lock file cannot be
created, or a system without ``fcntl`` (Windows) leaves the block unlocked: the writes themselves then
say what is wrong. On a network file system, whether processes on *other* machines are kept apart
depends on the mount (NFS with ``nolock`` or ``local_lock=flock``, Lustre's ``localflock``: only processes
of one machine are).
"""
from __future__ import annotations

import contextlib
import errno
import os
from pathlib import Path

from .errors import NJFError

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows: no flock; the blocks run unlocked, as on a file system without it
    fcntl = None

_EX, _SH, _NB = (fcntl.LOCK_EX, fcntl.LOCK_SH, fcntl.LOCK_NB) if fcntl else (0, 0, 0)
#: ``flock`` errors that mean another process holds the lock (EACCES where flock is emulated by byte-range locks).
_HELD = (errno.EAGAIN, errno.EWOULDBLOCK, errno.EACCES)
#: Tries before a lock file that keeps going stale (NFS: its holder on another machine removed it) is given up.
_TRIES = 20


class LockedError(NJFError):
    """Another process holds the lock (``"what: another process is writing it now ..."``)."""


@contextlib.contextmanager
def held(path: str | os.PathLike, what: str, wait: bool = False):
    """Hold the exclusive lock file ``path`` for the block.

    Parameters
    ----------
    path : path-like
        The lock file (created, and removed at the end).
    what : str
        What the lock protects, for the message (a model file, a data set shard).
    wait : bool
        Wait for another holder to end instead of raising (for short critical sections).

    Raises
    ------
    LockedError
        Another process holds it (without ``wait``).
    """
    path = Path(path)
    state, fd = _acquire(path, _EX | (0 if wait else _NB))
    if state == "held":
        raise LockedError(f"{what}: another process is writing it now (it holds {path}); wait for that one to end, "
                          "or write elsewhere")
    try:
        yield
    finally:
        _release(path, fd, remove=True)


@contextlib.contextmanager
def shared(path: str | os.PathLike):
    """Hold ``path`` together with any other holders for the block; yields whether this process was alone
    when it began (True also where locking is not possible: the caller then acts as it did before locks)."""
    path = Path(path)
    state, fd = _acquire(path, _EX | _NB)
    alone = state != "held"
    if state == "held":
        state, fd = _acquire(path, _SH)  # waits only while a newcomer holds it alone, for its clean-up
    elif fd is not None and _flock(fd, _SH) != "ok":  # let the others in from now on, or hold nothing
        fd = _release(path, fd, remove=False)
    try:
        yield alone
    finally:
        _release(path, fd, remove=fd is not None and _flock(fd, _EX | _NB) == "ok")  # the last one removes it


def _flock(fd: int, operation: int) -> str:
    """``"ok"``, ``"held"`` (another process holds a conflicting lock), ``"stale"`` (NFS) or ``"unsupported"``."""
    try:
        fcntl.flock(fd, operation)
    except OSError as err:
        return "held" if err.errno in _HELD else "stale" if err.errno == errno.ESTALE else "unsupported"
    return "ok"


def _acquire(path: Path, operation: int) -> tuple[str, int | None]:
    """``("ok", fd)`` with ``path`` open and locked, ``("held", None)``, or ``("none", None)`` where locking is
    not possible (no fcntl, no flock on this file system, a folder where the file cannot be created)."""
    if fcntl is None:
        return "none", None
    for _ in range(_TRIES):
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError:
            return "none", None
        state = _flock(fd, operation)
        if state == "ok":
            try:
                same = os.stat(path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                return "ok", fd
            state = "stale"  # its holder removed it between our open and our lock: take the new one
        os.close(fd)
        if state != "stale":
            return ("held" if state == "held" else "none"), None
    return "none", None


def _release(path: Path, fd: int | None, remove: bool) -> None:
    """Close ``fd`` (None: nothing held), removing ``path`` first if ``remove`` (while still holding it, so that a
    process that opened it meanwhile sees another file and takes that one)."""
    if fd is None:
        return None
    if remove:
        with contextlib.suppress(OSError):
            path.unlink()
    os.close(fd)
    return None
