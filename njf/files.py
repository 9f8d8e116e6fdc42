"""Reading files a user names: only regular files are read.

A path that names a device (``/dev/zero``, ``/dev/urandom``), a named pipe or a
socket, directly or through a symbolic link, is refused before a byte is read:
reading ``/dev/zero`` to its end fills the memory, and a pipe with no writer
blocks forever.
"""
from __future__ import annotations

import errno
import json
import os
import re
import stat
from pathlib import Path


def typed_path(text: str | os.PathLike) -> Path:
    """A path a person typed into a text field: stripped, ``~`` expanded (no shell did it there)."""
    return Path(str(text).strip()).expanduser()


def home_folder() -> Path | None:
    """The user's home folder: ``$HOME`` where it is set and not empty, else the password database's entry.

    ``None`` where there is neither: a container run under a user id its ``/etc/passwd`` does not list
    (``docker run --user 1000``), where :meth:`pathlib.Path.home` raises ``RuntimeError``, and ``HOME=""``, which
    Python takes for ``/``.
    """
    if os.environ.get("HOME"):
        return Path(os.environ["HOME"])
    try:
        import pwd
    except ImportError:  # Windows: USERPROFILE
        try:
            return Path.home()
        except RuntimeError:
            return None
    try:
        entry = pwd.getpwuid(os.getuid()).pw_dir
    except KeyError:
        return None
    return Path(entry) if entry else None


def parse_json(text: str | bytes):
    """:func:`json.loads`, where nesting too deep for Python's parser is malformed JSON like any other.

    ``json.loads("[" * 100_000)`` raises :class:`RecursionError`, which every reader's
    ``except ValueError`` let through as a traceback (``--z``, ``--handles``, presets, data sets).

    Raises
    ------
    json.JSONDecodeError
        Malformed, nested more deeply than the interpreter's recursion limit, or an object naming a key twice
        (at the key's last occurrence).
    """
    try:
        return json.loads(text, object_pairs_hook=_unique_keys)
    except RecursionError:
        raise json.JSONDecodeError("nested too deeply", text if isinstance(text, str) else "", 0) from None
    except _DuplicateKey as dup:
        doc = text if isinstance(text, str) else text.decode("utf-8", "replace")
        found = [m.start() for m in re.finditer(re.escape(json.dumps(dup.key)) + r"\s*:", doc)]
        raise json.JSONDecodeError(f"duplicate key {dup.key!r}", doc, found[-1] if found else 0) from None


class _DuplicateKey(Exception):
    def __init__(self, key: str):
        super().__init__(key)
        self.key = key


def _unique_keys(pairs: list) -> dict:
    """A JSON object's dict, or :class:`_DuplicateKey`: Python keeps the last of two equal keys silently
    (``{"head": [0, 0, 0], "head": [1, 1, 1]}`` moved the head to the second target without a word)."""
    seen = set()
    for key, _ in pairs:
        if key in seen:
            raise _DuplicateKey(key)
        seen.add(key)
    return dict(pairs)


def read_json(path: str | os.PathLike, error: type[Exception], name: str | None = None, missing: str = ""):
    """The parsed JSON file ``path``.

    Parameters
    ----------
    path : path-like
    error : exception class
        Raised with one line starting with ``name``.
    name : str, optional
        How the line names the file (default: the path), e.g. ``"--handles FILE"``.
    missing : str
        Appended to the lines of a missing or non-regular file, e.g. ``" (not an NJF data set folder)"``.

    Raises
    ------
    error
        ``{name}: no such file{missing}``, ``{name}: not a regular file (a named pipe){missing}`` (see
        :func:`read_regular`) or ``{name}: not readable JSON (reason)``.
    """
    name = str(path) if name is None else name
    try:
        return parse_json(read_regular(path))
    except (FileNotFoundError, NotADirectoryError):  # the second: a file where its folder should be
        raise error(f"{name}: no such file{missing}") from None
    except NotARegularFile as err:
        raise error(f"{name}: {err}{missing}") from None
    except (OSError, ValueError) as err:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        raise error(f"{name}: not readable JSON ({' '.join(str(err).split())})") from None


class NotARegularFile(OSError):
    """The path exists but names a directory, a device, a pipe or a socket (``str()`` is the reason)."""


def what_it_is(mode: int) -> str | None:
    """What a non-regular file is (``"a directory"``, ``"a named pipe"``, ...), or ``None`` for a regular file.

    Parameters
    ----------
    mode : int
        ``st_mode`` of :func:`os.stat`.
    """
    if stat.S_ISREG(mode):
        return None
    return ("a directory" if stat.S_ISDIR(mode) else "a named pipe" if stat.S_ISFIFO(mode) else
            "a socket" if stat.S_ISSOCK(mode) else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else
            "not a file")


def existing_name(path: str | os.PathLike) -> str | os.PathLike:
    """``path``, or :class:`FileNotFoundError` where its name holds a NUL byte: no file can have one, and the
    operating system's calls raise ``ValueError: embedded null byte`` for it (a preset naming ``"\\u0000"`` as its
    model, a data set's ``source``, ended in that traceback instead of "no such file")."""
    if "\0" in os.fsdecode(path):
        raise FileNotFoundError(errno.ENOENT, "a file name cannot hold a NUL byte", os.fsdecode(path))
    return path


def what_is_at(path: str | os.PathLike) -> str | None:
    """What stands at ``path`` (symbolic links followed) if it is not a regular file (``"a directory"``, ``"a named
    pipe"``, see :func:`what_it_is`); ``None`` for a regular file, or where nothing can be found."""
    try:
        return what_it_is(os.stat(existing_name(path)).st_mode)
    except OSError:
        return None


def _kind(mode: int) -> str | None:
    """Why a non-regular file cannot be read, or ``None`` for a regular file."""
    what = what_it_is(mode)
    return None if what is None else "is a directory" if what == "a directory" else f"not a regular file ({what})"


def regular_size(path: str | os.PathLike) -> int:
    """The size in bytes of the regular file ``path`` (symbolic links followed).

    Raises
    ------
    FileNotFoundError, PermissionError, OSError
        As :func:`os.stat`.
    NotARegularFile
        ``path`` names a directory, a device, a pipe or a socket.
    """
    st = os.stat(existing_name(path))
    kind = _kind(st.st_mode)
    if kind:
        raise NotARegularFile(kind)
    return st.st_size


def open_regular(path: str | os.PathLike):
    """The regular file ``path`` open for binary reading (a file object to close).

    The file is opened without blocking and checked on the open descriptor, so a
    path swapped for a pipe between a check and the read cannot hang the reader.

    Raises
    ------
    FileNotFoundError, PermissionError, OSError
        As :func:`os.open`.
    NotARegularFile
        ``path`` names a directory, a device, a pipe or a socket.
    """
    fd = os.open(existing_name(path), os.O_RDONLY | os.O_NONBLOCK)
    try:
        kind = _kind(os.fstat(fd).st_mode)
        if kind:
            raise NotARegularFile(kind)
        return open(fd, "rb")  # owns the descriptor from here on
    except BaseException:
        os.close(fd)
        raise


def read_regular(path: str | os.PathLike) -> bytes:
    """The bytes of the regular file ``path`` (see :func:`open_regular`).

    Raises
    ------
    FileNotFoundError, PermissionError, OSError
        As :func:`os.open` and :func:`os.read`.
    NotARegularFile
        ``path`` names a directory, a device, a pipe or a socket.
    """
    with open_regular(path) as fh:
        return fh.read()
