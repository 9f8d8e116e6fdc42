"""Atomic file writes: a reader sees the old file or the complete new one.

A write that fails (a full disk, a read-only or missing folder, a quota) leaves
the destination as it was, removes its temporary file and raises
:class:`WriteError`, one line naming the destination and the reason.

A symbolic link is written through (its target is replaced, the link stays), and
a destination that is not a regular file is refused: renaming onto ``/dev/null``
as root replaces the device itself with a regular file, for every program.
"""
from __future__ import annotations

import contextlib
import errno
import os
import secrets
from pathlib import Path

from .errors import NJFError
from .files import what_is_at


class WriteError(NJFError, OSError):
    """A file could not be written (``"path: cannot write (reason)"``); the old file, if any, is intact.

    Also an ``OSError``, so callers that treat a failed write as optional (the
    operator cache) catch it as before.
    """


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None, exclusive: bool = False):
    """Yield a temporary path next to ``path``; on success rename it into place.

    The temporary file lives in the destination folder so the final
    :func:`os.replace` is atomic on POSIX. On error it is removed and ``path``
    is left untouched; an ``OSError`` of the folder, the writer or the rename
    becomes a :class:`WriteError`.

    Parameters
    ----------
    path : path-like
        Final destination.
    suffix : str, optional
        Suffix of the temporary file (some writers choose the format from it);
        defaults to the destination's suffix.
    exclusive : bool
        Only create ``path``: the complete file is hard-linked into place, which fails if ``path``
        exists, however many processes try at once (a check before the write leaves a gap).

    Raises
    ------
    WriteError
    FileExistsError
        With ``exclusive``, ``path`` exists (the temporary file is removed).
    """
    path = Path(path)
    target = Path(os.path.realpath(path)) if path.is_symlink() else path  # the link stays, its target is written
    tmp = None
    try:
        _refuse_non_regular(path, target)
        target.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(100):
            # Named before it exists (not tempfile.mkstemp, which names it after creating it): a signal, Ctrl+C or
            # SIGTERM, arriving as the file is created cannot leave it behind unnamed (.MODEL.XXXX.safetensors.tmp
            # was left once in CI). Mode 0o666 less the umask, an ordinary file's (mkstemp makes 0o600).
            tmp = _temporary_name(target, suffix if suffix is not None else target.suffix + ".tmp")
            try:
                os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
                break
            except FileExistsError:  # another writer's temporary file: not ours to remove
                tmp = None
        else:
            raise FileExistsError(errno.EEXIST, "no free temporary file name", str(target.parent))
        yield Path(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        if exclusive:
            _link_new(Path(tmp), target)
        else:
            os.replace(tmp, target)
    except BaseException as err:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        if exclusive and isinstance(err, FileExistsError) and tmp is not None:
            raise
        if isinstance(err, OSError) and not isinstance(err, WriteError):
            reason = err.strerror or " ".join(str(err).split()) or type(err).__name__
            in_the_way = isinstance(err, (FileExistsError, NotADirectoryError)) and tmp is None
            blocker = file_in_the_way(target.parent) if in_the_way else None
            if blocker is not None:  # mkdir says "File exists" or "Not a directory", naming neither
                reason = blocker
            raise WriteError(f"{path}: cannot write ({reason})") from None
        raise


def _temporary_name(target: Path, suffix: str) -> str:
    """A fresh temporary file name beside ``target``, shortened: a destination name near the 255-byte limit is
    valid, ``.name.XXXX.tmp`` not."""
    return str(target.parent / f".{target.name[:100]}.{secrets.token_hex(6)}{suffix}")


def file_in_the_way(folder: Path) -> str | None:
    """Why ``mkdir(parents=True)`` of ``folder`` fails, if an existing non-folder among it and its ancestors
    stops it: ``"out/notes.txt is a file, not a folder"`` (or ``is a device``, ``is a named pipe``, ...)."""
    for candidate in (folder, *folder.parents):
        if candidate.exists():
            return None if candidate.is_dir() else \
                f"{candidate} is {what_is_at(candidate) or 'a file'}, not a folder"
    return None


def check_destination(path: str | os.PathLike, folder: bool = False) -> None:
    """Refuse, before any work, a destination that :func:`atomic_path` would refuse only when writing.

    Parameters
    ----------
    path : path-like
        A file to write (``folder=False``) or a folder to write files into.
    folder : bool

    Raises
    ------
    WriteError
        ``path: cannot write (it is a folder, not a regular file)`` (or a device, a named pipe, ...), or
        ``path: cannot write (out/notes.txt is a file, not a folder)``.
    """
    path = Path(path)
    try:
        if not folder:
            _refuse_non_regular(path, path)
        blocker = file_in_the_way(path if folder else path.parent)
    except WriteError:
        raise
    except OSError as e:  # a name too long, a folder not searchable
        raise WriteError(f"{path}: cannot write ({e.strerror or type(e).__name__})") from None
    if blocker is not None:
        raise WriteError(f"{path}: cannot write ({blocker})")


def _refuse_non_regular(path: Path, target: Path) -> None:
    """:class:`WriteError` naming ``path`` if ``target`` (``path`` or its link's target) exists and is not a
    regular file (a folder, a device, a named pipe)."""
    kind = what_is_at(target)
    if kind is not None:
        raise WriteError(f"{path}: cannot write (it is {kind}, not a regular file)")


def _link_new(tmp: Path, target: Path) -> None:
    """Put the finished ``tmp`` at ``target`` unless something is there (``FileExistsError``)."""
    try:
        os.link(tmp, target)
    except FileExistsError:
        raise
    except OSError:  # no hard links on this file system: the check has a gap there, the write stays atomic
        if os.path.lexists(target):
            raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), str(target)) from None
        os.replace(tmp, target)
        return
    os.unlink(tmp)


def write_bytes_atomic(path: str | os.PathLike, data: bytes, exclusive: bool = False) -> bool:
    """Write ``data`` to ``path`` atomically (:class:`WriteError` if it cannot be written).

    With ``exclusive``, only if ``path`` does not exist (see :func:`atomic_path`); returns whether it was written.
    """
    try:
        with atomic_path(path, exclusive=exclusive) as tmp:
            Path(tmp).write_bytes(data)
    except FileExistsError:
        if not exclusive:
            raise
        return False
    return True
