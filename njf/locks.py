"""Exclusive lock files: one process at a time writes a data set shard or a model.

A job array resubmitted while its first job still runs, or two trainings given the same ``--out``,
used to run side by side: a second generator of the same shard deleted the first one's temporary
files at start-up (the first then failed to rename its sample into place), and two trainings left a
model file of one run beside the training state of the other, which ``--resume`` then mixed into
one model. :func:`held` refuses the second process at once instead.

The lock is ``flock(2)`` on a hidden file beside what is written, so it is released however its
holder ends (``kill -9`` included) and never has to be cleaned up by hand; the holder removes the
file when it is done. A file system without ``flock`` (some network mounts), a folder where the lock
file cannot be created, or a system without ``fcntl`` (Windows) leaves the block unlocked: the writes
themselves then say what is wrong.
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows: no flock; the blocks run unlocked, as on a file system without it
    fcntl = None

from .errors import NJFError


class LockedError(NJFError):
    """Another process holds the lock (``"what: another process is writing it now ..."``)."""


@contextlib.contextmanager
def held(path: str | os.PathLike, what: str):
    """Hold the exclusive lock file ``path`` for the block, or raise :class:`LockedError` at once.

    Parameters
    ----------
    path : path-like
        The lock file (created, and removed at the end).
    what : str
        What the lock protects, for the message (a model file, a data set shard).

    Raises
    ------
    LockedError
        Another process holds it.
    """
    path = Path(path)
    fd = _acquire(path, what)
    try:
        yield
    finally:
        if fd is not None:
            with contextlib.suppress(OSError):
                path.unlink()  # while still holding it: a process that opened it meanwhile sees another file
            os.close(fd)


def _acquire(path: Path, what: str) -> int | None:
    """The open, locked descriptor of ``path``; None if locking is not possible here."""
    if fcntl is None:
        return None
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError:
            return None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise LockedError(f"{what}: another process is writing it now (it holds {path}); wait for that one "
                              "to end, or write elsewhere") from None
        except OSError:
            os.close(fd)
            return None
        try:
            current = os.stat(path).st_ino
        except FileNotFoundError:
            current = None
        if current == os.fstat(fd).st_ino:
            return fd
        os.close(fd)  # its holder removed it between our open and our lock: take the new one
