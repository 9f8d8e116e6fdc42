"""Ground-truth data sets on disk: the format, its reader and its sample writers.

:mod:`njf.datagen` writes these folders (``python main.py generate {arap,pose,uv}``)
and the training code reads them through :class:`Dataset`. ``arap`` and
``pose`` sets deform one source mesh; in a ``uv`` set every sample is its own
mesh (a disk patch) with its UV map.

Layout of ``arap`` and ``pose`` sets
------------------------------------
``DIR/dataset.json``
    ``{"format": "njf-dataset", "version": 1, "kind": "arap" | "pose",
    "source": "source.obj", "mesh_hash": njf.mesh.mesh_hash(V, F), "z": Z,
    "params": {generator options}, "seed": int, "count": int}``, where ``Z`` is
    ``{"kind": "handles", "handles": [{"name", "rest": [x, y, z], "region": [int, ...]}, ...]}``
    (``z`` is the handles' target positions, concatenated in handle order:
    ``3 * len(handles)`` numbers) or ``{"kind": "pose", "parameters": [{"name",
    "min", "max", "default"}, ...]}`` (``z`` is the joint angles in radians).
``DIR/source.obj``
    The source mesh; ``mesh_hash`` is the hash of the arrays read back from it.
``DIR/samples/000123.npz``
    One finished sample ``k = 123``: ``z`` (z_dim,) float64, ``X`` (n, 3) float64
    target vertex positions, ``iterations`` () int64, ``rel_change`` () float64
    and ``energy`` () float64 of the ARAP solve.
``DIR/samples/000123.dropped.json``
    ``{"reason": "..."}`` for a sample the generator dropped.

Layout of ``uv`` sets
---------------------
``DIR/dataset.json``
    ``{"format", "version", "kind": "uv", "sources": [{"label", "hash",
    "vertices", "faces"}, ...], "z": {"kind": "pointnet", "points": P,
    "features": {njf.features.FeatureOptions fields}}, "params", "seed",
    "count", "alignment": UV_ALIGNMENT}``: the source meshes patches were
    grown on (``hash``: :func:`njf.mesh.mesh_hash`), the PointNet input of
    each sample: ``P`` points of ``6 + wks_dim`` numbers, and how the patches
    were laid onto the plane (:data:`UV_ALIGNMENT`). There is no ``source.obj``.
``DIR/samples/000123.npz``
    The members of :data:`UV_SAMPLE_ARRAYS`: ``V`` (n, 3) float64, the patch
    moved onto the ``xy`` plane (:func:`njf.uvdata.align_to_plane`); ``F``
    (m, 3) int64, a disk; ``UV`` (n, 2) float64, its SLIM map rigidly aligned
    to ``V[:, :2]``; ``points`` (P, 6 + wks_dim) float32, the PointNet input
    (:func:`njf.features.sample_surface` of the patch); the SLIM record
    ``iterations``, ``rel_change``, ``energy`` and ``energy_init`` (symmetric
    Dirichlet energy of the result and of its start); the Table 1 numbers of
    the map, ``distortion_max``, ``distortion_gt`` (triangles with distortion
    above 10) and ``flips`` (always 0: maps with flips are dropped); and
    where the patch came from: ``source`` (a label of ``sources``),
    ``seed_face`` and ``radius`` (mesh units).
``DIR/samples/000123.dropped.json``
    As above: a seed that gave no disk patch, or a failed SLIM solve.

All kinds
---------
``DIR/manifest.json``
    A snapshot of :meth:`Dataset.manifest` written at the end of each generator
    run (shards running concurrently each write their own snapshot; the reader
    always recomputes it).

Every file is written atomically (:mod:`njf.atomic`). Temporary files are
hidden (``.000123.npz.*.tmp``) and never match the sample names.
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import zipfile
from pathlib import Path

import numpy as np

from . import files
from .atomic import atomic_path, write_bytes_atomic
from .errors import MeshError, NJFError, OptionsError
from .options import FLOAT32_MAX, MAX_NAME, check_keys, is_integer, is_name, is_number_list

FORMAT = "njf-dataset"
VERSION = 1
KINDS = ("arap", "pose", "uv")
#: Most samples a data set may have: readers list every index below ``count``, so an edited
#: ``count`` of 10**12 would otherwise take all memory and hours instead of being refused.
MAX_COUNT = 10_000_000
#: How the patches of a ``uv`` set lie in the plane (:func:`njf.uvdata.align_to_plane`), recorded in its
#: ``dataset.json``: sets made before the in-plane sign was fixed (no ``alignment`` entry) hold patches turned
#: by 180 degrees against the ones this version grows, so they are refused rather than mixed or trained on.
UV_ALIGNMENT = "principal axes; x to the positive third moment"
SPEC_FILE = "dataset.json"
SOURCE_FILE = "source.obj"
MANIFEST_FILE = "manifest.json"
SAMPLES_DIR = "samples"

#: Arrays of an ``arap`` or ``pose`` sample file, with their dtype kind and number of dimensions.
SAMPLE_ARRAYS = {"z": ("f", 1), "X": ("f", 2), "iterations": ("i", 0), "rel_change": ("f", 0), "energy": ("f", 0)}
#: Arrays of a ``uv`` sample file (see the module docstring).
UV_SAMPLE_ARRAYS = {"V": ("f", 2), "F": ("i", 2), "UV": ("f", 2), "points": ("f", 2), "iterations": ("i", 0),
                    "rel_change": ("f", 0), "energy": ("f", 0), "energy_init": ("f", 0),
                    "distortion_max": ("f", 0), "distortion_gt": ("i", 0), "flips": ("i", 0), "source": ("U", 0),
                    "seed_face": ("i", 0), "radius": ("f", 0)}
_SCHEMAS = {"arap": SAMPLE_ARRAYS, "pose": SAMPLE_ARRAYS, "uv": UV_SAMPLE_ARRAYS}
_DTYPES = {"f": np.float64, "i": np.int64, "U": np.str_}
_SAMPLE_NAME = re.compile(r"(\d{6,})\.npz")
_DROPPED_NAME = re.compile(r"(\d{6,})\.dropped\.json")
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed, so equal samples are equal files


class DatasetError(NJFError):
    """A data set folder or one of its files is missing, corrupt or of the wrong kind."""


def sample_path(root: str | os.PathLike, k: int) -> Path:
    """``root/samples/{k:06d}.npz``."""
    return Path(root) / SAMPLES_DIR / f"{k:06d}.npz"


def dropped_path(root: str | os.PathLike, k: int) -> Path:
    """``root/samples/{k:06d}.dropped.json``."""
    return Path(root) / SAMPLES_DIR / f"{k:06d}.dropped.json"


def _json_text(obj) -> bytes:
    """Canonical JSON bytes (indented, keys in insertion order, trailing newline)."""
    return (json.dumps(obj, indent=1) + "\n").encode()


#: The ``uv`` generator's labels of its procedural sources (:func:`njf.datagen.uv_sources`): ``critter:N`` and
#: ``patch:KIND:N``; a file source is labelled by its name or path.
PROCEDURAL_SOURCE = re.compile(r"critter:\d+|patch:[a-z]+:\d+")


def comparable(identity):
    """A data set description (``dataset.json``, or the identity a model records) as it is compared with another.

    A ``uv`` set's procedural sources are compared by their label and counts, not their hash: numpy's
    transcendental functions round differently on CPUs with AVX-512 than on AVX2-only ones, so the same
    patch differs in its last bits from one to the other (the shipped UV model's bumpy and cap patches and
    both critters hashed otherwise on an AVX2 machine, and its regenerated check samples' numbers agreed to
    1e-7 relative). A file's hash is kept: the file itself may have changed.
    """
    if not isinstance(identity, dict) or not isinstance(identity.get("sources"), list):
        return identity
    return {**identity, "sources": [
        {k: v for k, v in s.items() if k != "hash" or not PROCEDURAL_SOURCE.fullmatch(str(s.get("label")))}
        if isinstance(s, dict) else s for s in identity["sources"]]}


def write_json(path: str | os.PathLike, obj, exclusive: bool = False) -> bool:
    """Write ``obj`` as JSON, atomically; with ``exclusive`` only if ``path`` does not exist (returns whether it
    was written: see :func:`njf.atomic.atomic_path`)."""
    return write_bytes_atomic(path, _json_text(obj), exclusive)


def read_json(path: str | os.PathLike, what: str):
    """Parse a JSON file, raising :class:`DatasetError` naming it when missing or corrupt."""
    return files.read_json(path, DatasetError, missing=f" ({what})")


# --------------------------------------------------------------------------
# Samples


def write_sample(path: str | os.PathLike, z: np.ndarray, X: np.ndarray, iterations: int, rel_change: float,
                 energy: float) -> None:
    """Write one finished sample atomically, as an uncompressed ``.npz`` that ``np.load`` reads.

    The archive is what ``np.savez`` writes except for a fixed member date,
    so equal samples give byte-identical files on every machine and shard.

    Parameters
    ----------
    path : path-like
    z : (z_dim,) float
    X : (n, 3) float
        Target vertex positions.
    iterations : int
        ARAP iterations run.
    rel_change : float
        Relative energy change of the last iteration.
    energy : float
        ARAP energy of ``X``.
    """
    _write_npz(path, {"z": np.asarray(z, np.float64), "X": np.asarray(X, np.float64),
                      "iterations": np.int64(iterations), "rel_change": np.float64(rel_change),
                      "energy": np.float64(energy)})


def write_uv_sample(path: str | os.PathLike, arrays: dict) -> None:
    """Write one finished ``uv`` sample atomically (byte-reproducible, as :func:`write_sample`).

    Parameters
    ----------
    path : path-like
    arrays : dict
        Exactly the members of :data:`UV_SAMPLE_ARRAYS` (see the module
        docstring); stored as float64, int64 and str, except ``points`` (float32).
    """
    if set(arrays) != set(UV_SAMPLE_ARRAYS):
        raise DatasetError(f"{path}: a uv sample needs exactly the arrays {', '.join(UV_SAMPLE_ARRAYS)}")
    _write_npz(path, {name: np.asarray(arrays[name], np.float32 if name == "points" else _DTYPES[kind])
                      for name, (kind, _) in UV_SAMPLE_ARRAYS.items()})


def _write_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` in order as an uncompressed ``.npz`` with a fixed member date, atomically."""
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as archive:
        for name, array in arrays.items():
            with archive.open(zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE), "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(array), allow_pickle=False)


def _check_array(path: Path, name: str, array: np.ndarray, schema: dict) -> None:
    """Raise unless ``array`` has the dtype kind and dimension ``schema`` gives ``name``."""
    kind, ndim = schema[name]
    if array.dtype.kind != kind or array.ndim != ndim:
        expected = {"f": "float", "i": "integer", "U": "str"}[kind]
        raise DatasetError(f"{path}: {name!r} has dtype {array.dtype} and shape {array.shape}, "
                           f"expected {expected} with {ndim} dimension(s)")


def _load_npz(path: Path, names, schema: dict = SAMPLE_ARRAYS) -> dict[str, np.ndarray]:
    """The named members of a sample file, each checked against ``schema``; :class:`DatasetError` if unreadable."""
    try:
        # Our own file handle: np.load leaks its handle when the archive is not a zip file; and a regular file's
        # only (files.open_regular): a named pipe in place of a sample blocked the reader forever.
        with files.open_regular(path) as fh, np.load(fh, allow_pickle=False) as archive:
            missing = [name for name in names if name not in archive.files]
            if missing:
                raise DatasetError(f"{path}: corrupt sample (missing {', '.join(missing)})")
            out = {name: archive[name] for name in names}
    except (FileNotFoundError, NotADirectoryError):
        raise DatasetError(f"{path}: no such sample") from None
    except files.NotARegularFile as err:
        raise DatasetError(f"{path}: {err}, not a sample file") from None
    except DatasetError:
        raise
    except Exception as err:  # noqa: BLE001 - zipfile, zlib and numpy raise many kinds on a corrupt archive
        reason = " ".join(str(err).split()) or type(err).__name__
        raise DatasetError(f"{path}: corrupt or truncated sample ({reason[:200]})") from None
    for name, array in out.items():
        _check_array(path, name, array, schema)
    return out


def read_sample(path: str | os.PathLike, z_dim: int, n_vertices: int | None = None) -> dict[str, np.ndarray]:
    """Load and check one sample file.

    Parameters
    ----------
    path : path-like
    z_dim : int
        Expected length of ``z``.
    n_vertices : int, optional
        Expected number of rows of ``X``.

    Returns
    -------
    dict
        ``z`` (z_dim,) float64, ``X`` (n, 3) float64, ``iterations`` () int64,
        ``rel_change`` () float64, ``energy`` () float64.

    Raises
    ------
    DatasetError
        Missing, truncated or corrupt file, wrong shapes or non-finite values (``z`` and ``X``: in float32).
    """
    path = Path(path)
    out = _load_npz(path, SAMPLE_ARRAYS)
    n = out["X"].shape[0] if n_vertices is None else n_vertices
    if out["z"].shape != (z_dim,) or out["X"].shape != (n, 3):
        raise DatasetError(f"{path}: z has shape {out['z'].shape} and X {out['X'].shape}, "
                           f"expected ({z_dim},) and ({n}, 3)")
    _check_values(path, out, ("z", "X"))
    return out


def _check_values(path: Path, arrays: dict[str, np.ndarray], kept: tuple[str, ...]) -> None:
    """Raise :class:`DatasetError` unless every float array of a sample's ``arrays`` is finite, and those named in
    ``kept`` finite in float32 too, the type training keeps them in (a code of 1e300 trained an epoch on
    infinities and wrote a model; a target of 1e300 gave NaN numbers, and ``eval --json`` printed ``NaN``)."""
    if not all(np.isfinite(a).all() for a in arrays.values() if a.dtype.kind == "f"):
        raise DatasetError(f"{path}: corrupt sample (non-finite values)")
    with np.errstate(over="ignore"):
        huge = [name for name in kept if not np.isfinite(arrays[name].astype(np.float32)).all()]
    if huge:
        raise DatasetError(f"{path}: corrupt sample ({' and '.join(huge)} not finite in float32: values beyond "
                           "+-3.4e38)")


def _check_extent(path: Path, arrays: dict[str, np.ndarray], names: tuple[str, ...]) -> None:
    """Raise :class:`DatasetError` if a vertex array of ``arrays`` named in ``names`` has all its vertices at one
    point (in float32, as training keeps it): a target or patch without extent. Errors are relative to the target's
    extent (:func:`njf.metrics.unit_radius`) and patches are scaled to unit size (:func:`njf.uvmodel.unit_scale`):
    such a sample made ``L2-V`` infinite and a ``ZeroDivisionError``."""
    collapsed = [name for name in names
                 if len(arrays[name]) < 2 or not np.ptp(arrays[name].astype(np.float32), axis=0).any()]
    if collapsed:
        raise DatasetError(f"{path}: corrupt sample ({' and '.join(collapsed)} with all vertices at one point)")


def read_uv_sample(path: str | os.PathLike, point_shape: tuple[int, int]) -> dict[str, np.ndarray]:
    """Load and check one ``uv`` sample file.

    Parameters
    ----------
    path : path-like
    point_shape : (int, int)
        Expected shape of ``points``.

    Returns
    -------
    dict
        The members of :data:`UV_SAMPLE_ARRAYS` (see the module docstring).

    Raises
    ------
    DatasetError
        Missing, truncated or corrupt file, wrong shapes, face indices out of
        range or non-finite values (``V``, ``UV`` and ``points``: in float32).
    """
    path = Path(path)
    out = _load_npz(path, UV_SAMPLE_ARRAYS, UV_SAMPLE_ARRAYS)
    n = len(out["V"])
    shapes = {"V": (n, 3), "F": (len(out["F"]), 3), "UV": (n, 2), "points": tuple(point_shape)}
    bad = [f"{name} {out[name].shape}" for name, shape in shapes.items() if out[name].shape != shape]
    if bad:
        raise DatasetError(f"{path}: wrong shapes ({', '.join(bad)}; expected V (n, 3), F (m, 3), UV (n, 2), "
                           f"points {tuple(point_shape)})")
    if len(out["F"]) == 0 or out["F"].min() < 0 or out["F"].max() >= n:
        raise DatasetError(f"{path}: corrupt sample (no faces, or face indices outside 0..{n - 1})")
    _check_values(path, out, ("V", "UV", "points"))
    return out


def write_dropped(path: str | os.PathLike, reason: str) -> None:
    """Record a dropped sample: ``{"reason": reason}``, atomically."""
    write_json(path, {"reason": reason})


def read_dropped(path: str | os.PathLike) -> str:
    """The reason recorded in a ``.dropped.json`` file; :class:`DatasetError` if unreadable."""
    record = read_json(path, "dropped-sample record")
    if not isinstance(record, dict) or not isinstance(record.get("reason"), str):
        raise DatasetError(f"{path}: corrupt dropped-sample record (expected {{\"reason\": str}})")
    return record["reason"]


# --------------------------------------------------------------------------
# dataset.json


def z_dim(z_spec: dict) -> int | None:
    """Length of ``z`` of a ``"z"`` entry of ``dataset.json``; None for ``pointnet`` (see :func:`point_shape`)."""
    if z_spec["kind"] == "pointnet":
        return None
    return 3 * len(z_spec["handles"]) if z_spec["kind"] == "handles" else len(z_spec["parameters"])


def point_shape(z_spec: dict) -> tuple[int, int]:
    """Shape ``(points, 6 + wks_dim)`` of a sample's PointNet input, for a ``pointnet`` ``"z"`` entry."""
    from .features import FeatureOptions

    return z_spec["points"], FeatureOptions(**z_spec["features"]).dim


def _check_pointnet_spec(path: Path, z: dict) -> None:
    """Raise :class:`DatasetError` unless ``z`` is a valid ``pointnet`` entry."""
    from .features import point_code_problem

    problem = point_code_problem(z)
    if problem:
        raise DatasetError(f"{path}: corrupt 'z' entry ({problem})")


#: The list each deformation code of a ``"z"`` entry holds, and the keys of its items (model files keep a
#: handle's ``region`` as an array of their own).
Z_ITEMS = {"handles": ("handles", ("name", "rest", "region")), "pose": ("parameters", ("name", "min", "max", "default"))}


def _check_z_spec(path: Path, z, kind: str) -> None:
    """Raise :class:`DatasetError` unless ``z`` is a valid ``"z"`` entry for a data set of ``kind``."""
    expected = ("pointnet",) if kind == "uv" else tuple(Z_ITEMS)
    if not isinstance(z, dict) or z.get("kind") not in expected:
        raise DatasetError(f"{path}: corrupt 'z' entry (expected kind {' or '.join(map(repr, expected))})")
    if kind == "uv":
        _check_pointnet_spec(path, z)
        return
    key, fields = Z_ITEMS[z["kind"]]
    items = z.get(key)
    if not isinstance(items, list) or not items or not all(isinstance(i, dict) and set(fields) == set(i)
                                                          for i in items):
        # exactly these keys: training copies the entries into its model file, whose reader refuses any other
        raise DatasetError(f"{path}: corrupt 'z' entry ({key!r} must be a non-empty list of {{{', '.join(fields)}}})")
    try:
        check_keys(z, ("kind", key), "z", "key")
    except OptionsError as e:
        raise DatasetError(f"{path}: corrupt 'z' entry ({str(e).removeprefix('z: ')})") from None
    if z["kind"] == "handles":
        ok = all(is_number_list(h["rest"], 3, FLOAT32_MAX) and isinstance(h["region"], list) and h["region"]
                 and all(is_integer(i) and i >= 0 for i in h["region"]) for h in items)
        what = "each handle needs a 3D 'rest' (numbers finite in float32) and a non-empty 'region' of vertex indices"
    else:
        ok = all(is_number_list([p["min"], p["default"], p["max"]], 3, FLOAT32_MAX)
                 and p["min"] <= p["default"] <= p["max"] for p in items)
        what = "each parameter needs numbers min <= default <= max, finite in float32"
    if not ok or not all(is_name(i["name"]) for i in items) or len({i["name"] for i in items}) != len(items):
        raise DatasetError(f"{path}: corrupt 'z' entry ({what}, and distinct printable names of 1 to {MAX_NAME} "
                           "characters)")


def read_spec(path: str | os.PathLike) -> dict:
    """Load and check ``dataset.json``.

    Raises
    ------
    DatasetError
        Missing or corrupt file, another format or version, unknown kind,
        missing or mistyped entries.
    """
    path = Path(path)
    spec = read_json(path, "not an NJF data set folder")
    if not isinstance(spec, dict) or spec.get("format") != FORMAT:
        got = spec.get("format") if isinstance(spec, dict) else type(spec).__name__
        raise DatasetError(f"{path}: not an NJF data set (format {got!r}, expected {FORMAT!r})")
    if spec.get("version") != VERSION:
        raise DatasetError(f"{path}: unsupported data set version {spec.get('version')!r} (this reader: {VERSION})")
    if spec.get("kind") not in KINDS:
        raise DatasetError(f"{path}: unknown data set kind {spec.get('kind')!r} (expected {' or '.join(KINDS)})")
    own = {"sources": list} if spec["kind"] == "uv" else {"source": str, "mesh_hash": str}
    types = {**own, "params": dict, "seed": int, "count": int}
    bad = [key for key, t in types.items() if not isinstance(spec.get(key), t) or isinstance(spec.get(key), bool)]
    if spec["kind"] == "uv" and "sources" not in bad and not all(
            isinstance(s, dict) and isinstance(s.get("label"), str) and isinstance(s.get("hash"), str)
            for s in spec["sources"]):
        bad.append("sources (a list of {label, hash})")
    if not bad and not (1 <= spec["count"] <= MAX_COUNT and spec["seed"] >= 0):
        bad.append(f"count (1 to {MAX_COUNT:,}) or seed (at least 0)")
    if bad:
        raise DatasetError(f"{path}: corrupt data set description (missing or mistyped {', '.join(bad)})")
    if spec["kind"] == "uv" and spec.get("alignment") != UV_ALIGNMENT:
        raise DatasetError(f"{path}: its patches were laid onto the plane another way (alignment "
                           f"{spec.get('alignment', 'before the in-plane sign was fixed')!r}; this version: "
                           f"{UV_ALIGNMENT!r}); generate the set again")
    _check_z_spec(path, spec.get("z"), spec["kind"])
    from .datagen import recorded_options  # datagen writes data sets with this module: imported when read

    try:
        recorded_options(spec["kind"], spec["params"])
    except OptionsError as e:
        raise DatasetError(f"{path}: corrupt data set description ({e})") from None
    return spec


def table1(distortion_gt, flips) -> dict:
    """Table 1 of the paper over a set of UV maps.

    Parameters
    ----------
    distortion_gt, flips : sequence of int
        Per map: triangles with distortion above 10, and inverted triangles
        (:func:`njf.metrics.distortion_stats`).

    Returns
    -------
    dict
        ``avg_d10``, ``med_d10`` (mean and median of ``distortion_gt``),
        ``avg_flips`` and ``flipped_percent`` (maps with at least one flip).
    """
    d, i = np.asarray(distortion_gt, dtype=np.float64), np.asarray(flips, dtype=np.float64)
    return {"avg_d10": float(d.mean()), "med_d10": float(np.median(d)), "avg_flips": float(i.mean()),
            "flipped_percent": float(100.0 * np.mean(i > 0))}


# --------------------------------------------------------------------------
# Reader


class Dataset:
    """Read-only view of a data set folder written by :mod:`njf.datagen`.

    Parameters
    ----------
    path : path-like
        The folder holding ``dataset.json``.
    kind : {"arap", "pose", "uv"}, optional
        Refuse a data set of another kind.

    Attributes
    ----------
    path : Path
    spec : dict
        The parsed ``dataset.json``.
    kind : str
    z_spec : dict
        Its ``"z"`` entry.
    z_dim : int or None
        Length of ``z``; None for ``uv`` sets, whose code is the PointNet
        encoding of each sample's ``points``.
    point_shape : (int, int) or None
        ``uv`` sets: shape of each sample's ``points``; None otherwise.
    count : int
        Samples the generator was asked for (indices ``0 .. count - 1``).

    Raises
    ------
    DatasetError
        See :func:`read_spec`, or the kind differs from ``kind``.
    """

    def __init__(self, path: str | os.PathLike, kind: str | None = None):
        self.path = Path(path)
        self.spec = read_spec(self.path / SPEC_FILE)
        self.kind = self.spec["kind"]
        if kind is not None and kind != self.kind:
            raise DatasetError(f"{self.path / SPEC_FILE}: a {self.kind!r} data set, expected {kind!r}")
        self.z_spec = self.spec["z"]
        self.z_dim = z_dim(self.z_spec)
        self.point_shape = point_shape(self.z_spec) if self.kind == "uv" else None
        self.count = self.spec["count"]
        self._n_vertices: int | None = None

    def source(self) -> tuple[np.ndarray, np.ndarray]:
        """The source mesh ``V`` (n, 3) float64, ``F`` (m, 3) int64, checked against ``mesh_hash``.

        Raises
        ------
        DatasetError
            For a ``uv`` set, which has no single source: each sample holds
            its own patch ``V``, ``F`` (the meshes the patches were grown on
            are listed, with their hashes, in ``spec["sources"]``).
        """
        from .mesh import load_checked, mesh_hash

        if self.kind == "uv":
            raise DatasetError(f"{self.path / SPEC_FILE}: a 'uv' data set has no single source mesh; "
                               "every sample holds its own patch V, F")
        path = self.path / self.spec["source"]
        V, F, _, _ = load_checked(path)
        if mesh_hash(V, F) != self.spec["mesh_hash"]:
            raise DatasetError(f"{path}: does not match the mesh_hash of {self.path / SPEC_FILE}")
        outside = [h["name"] for h in self.z_spec.get("handles", ()) if max(h["region"]) >= len(V)]
        if outside:
            raise DatasetError(f"{self.path / SPEC_FILE}: handle {outside[0]!r} has vertex indices outside "
                               f"0..{len(V) - 1} of {path.name}")
        self._n_vertices = len(V)
        return V, F

    def _listed(self, pattern: re.Pattern) -> np.ndarray:
        """Sorted indices ``k < count`` of the sample-folder files whose name matches ``pattern``."""
        try:
            names = os.listdir(self.path / SAMPLES_DIR)
        except FileNotFoundError:
            names = []
        except OSError as err:  # not a folder, not readable
            raise DatasetError(f"{self.path / SAMPLES_DIR}: cannot list the samples ({err.strerror or err})") from None
        found = (int(m[1]) for m in map(pattern.fullmatch, names) if m)
        return np.array(sorted(k for k in found if k < self.count), dtype=np.int64)

    def indices(self) -> np.ndarray:
        """(k,) int64: indices of the finished samples (those with a ``.npz`` file), sorted."""
        return self._listed(_SAMPLE_NAME)

    def dropped(self) -> int:
        """How many samples ``k < count`` the generator dropped (a ``.dropped.json`` record each)."""
        return len(self._listed(_DROPPED_NAME))

    def unfinished_note(self) -> str | None:
        """A line saying how many of the ``count`` samples are neither written nor dropped, or ``None`` if none
        are (or if none is written: then there is nothing to use, and the caller says that).

        A generator stopped early (or a shard of several not run yet) leaves a set that trains and
        evaluates on what is there; the line says so, so a partial set is not mistaken for a whole one.
        """
        written = len(self.indices())
        done = written + self.dropped()
        if done >= self.count or not written:
            return None
        return (f"{self.path}: {done:,} of its {self.count:,} samples are finished, {self.count - done:,} not generated "
                f"yet (rerun generate to finish them); using the {written:,} there")

    @contextlib.contextmanager
    def patch_of(self, k: int):
        """Around the preparation of sample ``k``'s patch (``uv`` sets): its mesh problems are said as the sample
        file's (they read ``mesh: 292 zero-area faces; ...``, naming no file)."""
        try:
            yield
        except MeshError as e:
            raise DatasetError(f"{sample_path(self.path, k)}: corrupt sample (its patch: "
                               f"{str(e).removeprefix('mesh: ')})") from None

    def sample(self, k: int) -> dict[str, np.ndarray]:
        """Sample ``k``; :class:`DatasetError` names a missing or corrupt file.

        ``arap`` and ``pose``: see :func:`read_sample`; ``X`` is checked
        against the source's vertex count once :meth:`source` has been
        called. ``uv``: see :func:`read_uv_sample` (``V, F, UV, points`` and
        the scalars of :data:`UV_SAMPLE_ARRAYS`). A target ``X`` or ``UV``, or
        a patch ``V``, with all its vertices at one point is refused too
        (:func:`_check_extent`; a sample file itself may hold any positions).
        """
        path = sample_path(self.path, k)
        if self.kind == "uv":
            out = read_uv_sample(path, self.point_shape)
        else:
            out = read_sample(path, self.z_dim, self._n_vertices)
        _check_extent(path, out, ("V", "UV") if self.kind == "uv" else ("X",))
        return out

    def manifest(self) -> dict:
        """Counts and solver records of every sample, read from the sample files.

        Only the scalar members of each sample are read (fast); a file whose
        archive or scalars cannot be read counts as corrupt.

        Returns
        -------
        dict
            ``kind, mesh_hash, params, seed, count`` (``uv``: ``sources``
            instead of ``mesh_hash``); ``n_ok, n_dropped, n_missing,
            n_corrupt``; ``samples``: ``[{index, iterations, rel_change,
            energy}]`` (``uv``: every scalar of :data:`UV_SAMPLE_ARRAYS`);
            ``dropped``: ``[{index, reason}]``; ``corrupt``: ``[{index,
            error}]``; ``missing``: ``[index]``; and, with at least one
            sample, ``iterations``: ``{min, median, max}`` and
            ``rel_change_max``, and for ``uv`` ``table1``: the paper's Table 1
            numbers of the ground truth over the samples (:func:`table1`).
        """
        schema = _SCHEMAS[self.kind]
        scalars = [name for name, (_, ndim) in schema.items() if ndim == 0]
        samples, corrupt, dropped = [], [], []
        for k in map(int, self.indices()):
            try:
                record = _load_npz(sample_path(self.path, k), scalars, schema)
            except DatasetError as err:
                corrupt.append({"index": k, "error": str(err)})
                continue
            samples.append({"index": k, **{name: record[name].item() for name in scalars}})
        for k in map(int, self._listed(_DROPPED_NAME)):
            try:
                dropped.append({"index": k, "reason": read_dropped(dropped_path(self.path, k))})
            except DatasetError as err:
                corrupt.append({"index": k, "error": str(err)})
        done = {r["index"] for r in samples + dropped + corrupt}
        missing = [k for k in range(self.count) if k not in done]
        identity = "sources" if self.kind == "uv" else "mesh_hash"
        out = {key: self.spec[key] for key in ("kind", identity, "params", "seed", "count")}
        out |= {"n_ok": len(samples), "n_dropped": len(dropped), "n_missing": len(missing), "n_corrupt": len(corrupt)}
        if samples:
            iterations = np.array([r["iterations"] for r in samples])
            out["iterations"] = {"min": int(iterations.min()), "median": float(np.median(iterations)),
                                 "max": int(iterations.max())}
            out["rel_change_max"] = max(r["rel_change"] for r in samples)
            if self.kind == "uv":
                out["table1"] = table1([r["distortion_gt"] for r in samples], [r["flips"] for r in samples])
        return out | {"samples": samples, "dropped": dropped, "corrupt": corrupt, "missing": missing}

    def split(self, val_fraction: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Deterministic train/validation split of the finished samples.

        A fixed permutation of all ``count`` indices (``np.random.default_rng(seed)``)
        puts its first ``round(val_fraction * count)`` in validation, so a
        sample's side depends only on ``count`` and ``seed``, never on which
        other samples are finished or dropped.

        Parameters
        ----------
        val_fraction : float
            In ``[0, 1]``.
        seed : int

        Returns
        -------
        train, val : (k,) int64
            Sorted indices of finished samples.
        """
        if not 0.0 <= val_fraction <= 1.0:
            raise OptionsError(f"Dataset.split: val_fraction must be in [0, 1], got {val_fraction!r}")
        val_set = np.random.default_rng(seed).permutation(self.count)[:round(val_fraction * self.count)]
        ok = self.indices()
        is_val = np.isin(ok, val_set)
        return ok[~is_val], ok[is_val]
