"""UV maps that are not model predictions: a file's texture coordinates, SLIM, LSCM; and their per-face statistics.

* :func:`read_uv` reads an OBJ file's ``vt`` coordinates, per corner of each triangle
  (polygons fan-triangulated exactly as :func:`njf.mesh.load_mesh` does), and per vertex where
  no seam splits a vertex's coordinates (:class:`UVMap`);
* :func:`reference_uv` parameterizes a disk: SLIM (:func:`njf.uvdata.slim_uv`, the UV data's
  reference) or libigl's least-squares conformal map with two boundary vertices pinned;
* :func:`uv_stats` measures a map in the triangle frames of :mod:`njf.operators`: per face its
  jacobian, distortion ``max(σ1, 1/σ2)`` (:func:`njf.metrics.distortion`) and whether it is
  flipped (:func:`njf.metrics.inverted_2d`, ``det J < 0``).

A file's coordinates and an LSCM map have no meaningful scale (a texture atlas lives in the unit
square, LSCM's scale is set by its two pins), so :func:`equal_area` rescales a map to the
surface's area before its distortion is compared with others'; flips do not depend on scale.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import igl
import numpy as np
import scipy.sparse as sp

from . import metrics
from .errors import MeshError, NJFError, OptionsError
from .mesh import _fan, _row_starts, _rows, _text, read_mesh
from .operators import MeshOperators

#: Methods of :func:`reference_uv`.
REFERENCE_METHODS = ("slim", "lscm")
#: Corner coordinates within this fraction of the map's extent count as one (no seam at that vertex).
SEAM_TOLERANCE = 1e-9


@dataclass(frozen=True, eq=False)
class UVMap:
    """A UV map of a triangle mesh ``F`` (m, 3) over ``n`` vertices.

    Attributes
    ----------
    corners : (m, 3, 2) float64
        Coordinates of each triangle's corners (always defined, seams included).
    vertices : (n, 2) float64 or None
        One coordinate per vertex, where every vertex's corners agree (no seams); else ``None``.
    """

    corners: np.ndarray
    vertices: np.ndarray | None

    @classmethod
    def from_vertices(cls, F: np.ndarray, UV: np.ndarray) -> "UVMap":
        """The map of per-vertex coordinates ``UV`` (n, 2)."""
        UV = np.asarray(UV, dtype=np.float64)
        return cls(UV[F], UV)

    @classmethod
    def from_corners(cls, F: np.ndarray, corners: np.ndarray, n: int) -> "UVMap":
        """The map of per-corner coordinates ``corners`` (m, 3, 2); per vertex too if no vertex has a seam."""
        corners = np.asarray(corners, dtype=np.float64)
        UV = np.zeros((n, 2))
        UV[F.ravel()] = corners.reshape(-1, 2)
        extent = float(np.ptp(corners.reshape(-1, 2), axis=0).max()) if corners.size else 0.0
        seamless = np.abs(UV[F] - corners).max(initial=0.0) <= SEAM_TOLERANCE * max(extent, 1e-300)
        used = np.zeros(n, dtype=bool)
        used[F.ravel()] = True
        return cls(corners, UV if seamless and used.all() else None)

    @property
    def seams(self) -> bool:
        """Some vertex has several coordinates (only :attr:`corners` describes the map)."""
        return self.vertices is None

    def faces(self, face_map: np.ndarray, F: np.ndarray, n: int) -> "UVMap":
        """The map on the kept faces of a repaired mesh: ``face_map`` (new face -> old face), its ``F`` and ``n``."""
        return UVMap.from_corners(F, self.corners[face_map], n)

    def scaled(self, s: float) -> "UVMap":
        """The map multiplied by ``s``."""
        return UVMap(self.corners * s, None if self.vertices is None else self.vertices * s)


# --------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------

def _texture_indices(tokens: list[str]) -> np.ndarray | None:
    """The ``vt`` field of each ``v/vt/vn`` face corner, 0 where it is absent; ``None`` if one is not an integer."""
    fields = [t.split("/") for t in tokens]
    try:
        return np.array([f[1] if len(f) > 1 and f[1] else "0" for f in fields], dtype=str).astype(np.int64)
    except ValueError:
        return None


def read_uv(path, missing_ok: bool = False) -> UVMap | None:
    """An OBJ file's texture coordinates (``vt`` lines, referenced as ``f v/vt ...``).

    Parameters
    ----------
    path : path-like
        An ``.obj`` file; its triangles are those of :func:`njf.mesh.load_mesh`, in the same order.
    missing_ok : bool
        Return ``None`` for a file without ``vt`` lines instead of raising.

    Returns
    -------
    UVMap or None
        ``corners`` (m, 3, 2) and, when no vertex is split by a seam, ``vertices`` (n, 2).

    Raises
    ------
    MeshError
        One line naming the file: not an OBJ file, unreadable, no ``vt`` lines, a face corner
        without a texture coordinate, an index outside the ``vt`` list, or a used coordinate that is NaN or infinite.
    """
    path = Path(path)
    if path.suffix.lower() != ".obj":
        raise MeshError(f"{path}: texture coordinates are read from OBJ files only")
    V, F, _ = read_mesh(path)
    lines = _text(path.read_bytes(), "OBJ").splitlines()
    vt_rows = [line[3:] for line in lines if line[:3] == "vt "]
    if not vt_rows:
        if missing_ok:
            return None
        raise MeshError(f"{path}: no texture coordinates (no vt lines)")
    try:
        counts, flat = _rows(vt_rows, np.float64, "texture coordinates")
    except ValueError as e:
        raise MeshError(f"{path}: {e}") from None
    short = np.flatnonzero(counts < 2)
    if short.size:
        raise MeshError(f"{path}: texture coordinate {short[0] + 1} has fewer than 2 values")
    TC = flat[_row_starts(counts)[:, None] + np.arange(2)]
    face_lines = [line[2:].split() for line in lines if line[:2] == "f "]
    corners_per_face = np.array([len(f) for f in face_lines], dtype=np.int64)
    vt = _texture_indices([t for f in face_lines for t in f])
    if vt is None:
        raise MeshError(f"{path}: malformed face (a texture coordinate index is not an integer)")
    if np.any(vt < 0):  # relative to the texture coordinates defined so far
        is_vt = np.array([line[:3] == "vt " for line in lines if line[:3] == "vt " or line[:2] == "f "])
        seen = np.cumsum(is_vt)[~is_vt]
        vt = np.where(vt < 0, vt + np.repeat(seen, corners_per_face) + 1, vt)
    face_of = np.repeat(np.arange(len(face_lines)), corners_per_face)
    missing = np.flatnonzero(vt == 0)
    if missing.size == len(vt):
        raise MeshError(f"{path}: the faces use no texture coordinates (expected f v/vt ...)")
    if missing.size:
        raise MeshError(f"{path}: face {face_of[missing[0]] + 1} has a corner without a texture coordinate")
    bad = np.flatnonzero((vt < 1) | (vt > len(TC)))
    if bad.size:
        raise MeshError(f"{path}: face {face_of[bad[0]] + 1} uses texture coordinate {vt[bad[0]]}, "
                        f"but the file has {len(TC)}")
    infinite = np.flatnonzero(~np.isfinite(TC[vt - 1]).all(axis=1))
    if infinite.size:  # a scene opened showing only "not finite", and numpy warned on stderr
        raise MeshError(f"{path}: texture coordinate {vt[infinite[0]]} (used by face {face_of[infinite[0]] + 1}) is "
                        "not a finite number")
    triangles = _fan(corners_per_face, vt - 1, _row_starts(corners_per_face))
    return UVMap.from_corners(F, TC[triangles], len(V))


# --------------------------------------------------------------------------
# Reference parameterizations
# --------------------------------------------------------------------------

def _pins(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Two vertices of the boundary loop far apart (the farthest from the farthest from its first)."""
    loop = igl.boundary_loop(F)
    P = V[loop]
    a = int(np.argmax(np.linalg.norm(P - P[0], axis=1)))
    b = int(np.argmax(np.linalg.norm(P - P[a], axis=1)))
    return loop[[a, b]].astype(np.int64)


def require_disk(F: np.ndarray, n_vertices: int, method: str, name: str = "mesh") -> None:
    """Raise :class:`NJFError` ``"<name>: <METHOD> needs a disk-like mesh, this one has ..."`` unless the faces
    ``F (m, 3)`` of ``n_vertices`` vertices are a topological disk (:func:`njf.uvdata.disk_problems`), which the UV
    ``method`` (``"slim"``, ``"lscm"``) needs."""
    from .uvdata import disk_problems

    problems = disk_problems(F, n_vertices)
    if problems:
        raise NJFError(f"{name}: {method.upper()} needs a disk-like mesh, this one has {', '.join(problems)}")


def reference_uv(V: np.ndarray, F: np.ndarray, method: str = "slim", name: str = "mesh") -> np.ndarray:
    """A parameterization of the disk ``(V, F)`` by SLIM or LSCM.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
        A topological disk (:func:`njf.uvdata.disk_problems` finds none).
    method : {"slim", "lscm"}
        ``"slim"``: :func:`njf.uvdata.slim_uv` (symmetric Dirichlet, converged, orientation of the
        triangles' winding). ``"lscm"``: ``igl.lscm`` with the two boundary vertices of
        :func:`_pins` at ``(0, 0)`` and ``(1, 0)`` (conformal, so orientation-preserving; arbitrary scale).
    name : str
        The mesh's name in messages.

    Returns
    -------
    (n, 2) float64

    Raises
    ------
    OptionsError
        An unknown method.
    NJFError
        The mesh is not a disk.
    """
    from .uvdata import slim_uv

    if method not in REFERENCE_METHODS:
        raise OptionsError(f"unknown UV method {method!r}; valid methods are {', '.join(REFERENCE_METHODS)}")
    require_disk(F, len(V), method, name)
    if method == "slim":
        return slim_uv(V, F)[0]
    UV, _ = igl.lscm(np.ascontiguousarray(V, dtype=np.float64), np.ascontiguousarray(F, dtype=np.int64),
                     _pins(V, F), np.array([[0.0, 0.0], [1.0, 0.0]]))
    return np.asarray(UV, dtype=np.float64)


# --------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------

def corner_jacobians(grad2: sp.csr_matrix, F: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Jacobians ``(m, 2, 2)`` in the triangle frames of a map given per corner ``(m, 3, 2)``.

    Triangle ``i``'s rows of the intrinsic gradient ``grad2`` (:class:`njf.operators.MeshOperators`)
    weigh its three corners; per-corner values (seams included) go through the same weights, so
    for a per-vertex map ``UV`` this equals :func:`njf.operators.jacobians` ``(grad2, UV, 2)``.
    """
    m = len(F)
    rows = (2 * np.arange(m)[:, None] + np.arange(2)[None, :])[:, :, None]  # (m, 2, 1)
    weights = np.asarray(grad2[np.broadcast_to(rows, (m, 2, 3)).ravel(),
                               np.broadcast_to(F[:, None, :], (m, 2, 3)).ravel()]).reshape(m, 2, 3)
    return np.einsum("ikj,ijd->idk", weights, corners)


@dataclass(frozen=True, eq=False)
class UVStats:
    """Per-face measures of one UV map.

    Attributes
    ----------
    jacobians : (m, 2, 2) float64
        In the triangle frames.
    distortion : (m,) float64
        ``max(σ1, 1/σ2)`` (:func:`njf.metrics.distortion`; ``inf`` for a collapsed triangle).
    flipped : (m,) bool
        ``det J < 0`` (:func:`njf.metrics.inverted_2d`).
    """

    jacobians: np.ndarray
    distortion: np.ndarray
    flipped: np.ndarray

    @property
    def flips(self) -> int:
        """Number of flipped triangles."""
        return int(self.flipped.sum())

    def above(self, threshold: float) -> int:
        """Triangles whose distortion exceeds ``threshold`` (Table 1 counts those above 10)."""
        return int((self.distortion > threshold).sum())


def uv_stats(ops: MeshOperators, uv: UVMap) -> UVStats:
    """:class:`UVStats` of ``uv`` on the mesh of ``ops``."""
    J = corner_jacobians(ops.grad2, ops.F, uv.corners)
    return UVStats(J, metrics.distortion(J), metrics.inverted_2d(J))


def equal_area(ops: MeshOperators, uv: UVMap, name: str = "the UV map") -> UVMap:
    """``uv`` scaled so its triangles' total (unsigned) area equals the surface's.

    The area is measured on the map divided by its largest coordinate about its centroid first: a file's map scaled
    by 1e200 overflowed (distortion ``inf``) and one scaled by 1e-200 underflowed to a false "collapses every
    triangle".

    Raises
    ------
    NJFError
        ``"{name} collapses every triangle (zero area)"``.
    """
    points = uv.corners.reshape(-1, 2)
    size = float(np.abs(points - points.mean(axis=0)).max()) if points.size else 0.0
    unit = uv.scaled(1.0 / size) if size > 0.0 else uv
    J = corner_jacobians(ops.grad2, ops.F, unit.corners)
    uv_area = float(ops.areas @ np.abs(np.linalg.det(J)))
    # On a map of unit extent, rounding leaves a collapsed map (every triangle on one line) about 1e-17 of area:
    # it was shown, 6e8 times the mesh's size, with "max distortion inf"
    if not uv_area > metrics.COLLAPSED:  # the same relative tolerance as a collapsed triangle's
        raise NJFError(f"{name} collapses every triangle (zero area)")
    return unit.scaled(np.sqrt(ops.areas.sum() / uv_area))
