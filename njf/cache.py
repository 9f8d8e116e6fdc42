"""On-disk cache of preprocessed meshes, keyed by a hash of ``(V, F)`` and the settings.

An entry is one ``.npz`` file (loaded with ``allow_pickle=False``, so it can
never execute code) holding named arrays and a JSON header with the key and a
SHA-256 checksum of every array. A missing, truncated, corrupted or stale
entry is detected and rebuilt, never trusted. Entries are written atomically.

The folder is ``$NJF_CACHE_DIR``, else ``$XDG_CACHE_HOME/njf``, else ``~/.cache/njf``; ``cache_dir=False``
disables caching, and so does a process with none of these (no home folder).
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Callable

import numpy as np
import scipy.sparse as sp

from .atomic import atomic_path
from .files import home_folder, open_regular, parse_json

FORMAT_VERSION = 2  # 2: pinned vertex is the highest index of each component


def default_cache_dir() -> Path | None:
    """``$NJF_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/njf`` (an absolute path, as the XDG specification
    asks), else ``~/.cache/njf``; ``None`` without a home folder (:func:`njf.files.home_folder`)."""
    if os.environ.get("NJF_CACHE_DIR"):
        return Path(os.environ["NJF_CACHE_DIR"])
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    if os.path.isabs(xdg):
        return Path(xdg) / "njf"
    home = home_folder()
    return None if home is None else home / ".cache" / "njf"


def cache_key(*parts) -> str:
    """SHA-256 hex digest of JSON-serializable parts (hashes, settings)."""
    blob = json.dumps([FORMAT_VERSION, *parts], sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()


def _checksum(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def load_entry(path: Path, key: str) -> dict[str, np.ndarray] | None:
    """Read a verified entry, or ``None`` if it is missing, unreadable, corrupt or stale."""
    try:
        # A pipe at the path would block np.load forever, a folder it cannot search raises PermissionError: misses.
        with open_regular(path) as fh, np.load(fh, allow_pickle=False) as z:
            arrays = {name: z[name] for name in z.files}
    except Exception:  # noqa: BLE001 - a corrupt archive raises anything from zipfile, zlib or numpy: a miss
        return None
    try:
        header = parse_json(bytes(arrays.pop("__header__")).decode())
    except (KeyError, ValueError, UnicodeDecodeError):
        return None
    if not isinstance(header, dict) or header.get("key") != key or header.get("checksum") != _checksum(arrays):
        return None  # a header of valid JSON that is no object ([1], null) raised AttributeError through prepare
    return arrays


def save_entry(path: Path, key: str, arrays: dict[str, np.ndarray]) -> None:
    """Write an entry atomically (a crash leaves the old entry or none)."""
    header = json.dumps({"key": key, "checksum": _checksum(arrays), "version": FORMAT_VERSION}).encode()
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, __header__=np.frombuffer(header, dtype=np.uint8), **arrays)


def cached(key: str, build: Callable[[], dict[str, np.ndarray]], cache_dir: Path | str | None | bool = None,
           not_stored: Callable[[str], None] | None = None) -> tuple[dict[str, np.ndarray], bool]:
    """Return the arrays stored under ``key``, building and storing them if needed.

    Parameters
    ----------
    key : str
        From :func:`cache_key`.
    build : callable
        Computes the arrays on a miss.
    cache_dir : path, None or False
        ``None`` uses :func:`default_cache_dir`; ``False`` disables the cache.
    not_stored : callable(str), optional
        Called with the one-line reason when built arrays could not be stored (a full or
        read-only cache folder, a file where it should be); the arrays are returned all the same.

    Returns
    -------
    arrays : dict of str to ndarray
    hit : bool
        Whether the arrays came from disk.
    """
    if cache_dir is False:
        return build(), False
    folder = cache_dir if cache_dir is not None else default_cache_dir()
    if folder is None:
        if not_stored is not None:
            not_stored("no cache folder: there is no home folder; set NJF_CACHE_DIR")
        return build(), False
    path = Path(folder) / f"{key}.npz"
    arrays = load_entry(path, key)
    if arrays is not None:
        return arrays, True
    arrays = build()
    try:
        save_entry(path, key, arrays)
    except OSError as err:  # a read-only or full cache folder only costs the next open a recomputation
        if not_stored is not None:
            not_stored(str(err))
    return arrays, False


def pack_sparse(prefix: str, A: sp.spmatrix) -> dict[str, np.ndarray]:
    """CSR arrays of ``A`` under ``prefix.*`` names."""
    A = sp.csr_matrix(A)
    return {f"{prefix}.data": A.data, f"{prefix}.indices": A.indices, f"{prefix}.indptr": A.indptr,
            f"{prefix}.shape": np.asarray(A.shape, dtype=np.int64)}


def unpack_sparse(prefix: str, arrays: dict[str, np.ndarray]) -> sp.csr_matrix:
    """Inverse of :func:`pack_sparse`."""
    return sp.csr_matrix((arrays[f"{prefix}.data"], arrays[f"{prefix}.indices"], arrays[f"{prefix}.indptr"]),
                         shape=tuple(arrays[f"{prefix}.shape"]))
