"""Mesh loading, validation and explicit repair.

Loading never changes the mesh: vertices keep their file order and are never
welded, faces keep their file order. Polygons are fan-triangulated in place and
counted so that the report can say so. STL is the one format without shared
vertices (each triangle stores its three corners' coordinates), so its corners at
exactly equal coordinates are read as one vertex, and the report says so.
Validation only counts problems; :func:`repair_mesh` is the one place that drops
anything, and it says what it dropped and how indices moved.

OBJ and OFF are read here rather than by trimesh: with ``process=False`` and
``maintain_order=True`` trimesh 5.2 still copies the whole vertex list once per
material (``usemtl``) of an OBJ, leaving unreferenced copies; moves the second
triangle of every quad after all first triangles when all faces are quads; and
puts an OFF file's triangles before its triangulated quads. It also silently
skips faces with fewer than three corners, which hides truncated files.

:func:`load_checked` refuses (or, asked to, repairs) what breaks a Poisson
solve: non-finite or out-of-range data, zero-area and duplicate faces and
unreferenced vertices (singular Laplacian). Non-manifold edges and vertices,
inconsistent orientation, polygons and several components are only reported.

Conventions used by :class:`MeshReport`
---------------------------------------
* Topological counts (edges, fans, components, boundary loops, orientation)
  use the faces whose three indices are in range and distinct; faces with an
  out-of-range or repeated index are reported on their own.
* ``components`` counts groups of faces connected through shared *edges* (as
  the mesh manifest does), so two patches touching only at a (bowtie) vertex
  are two components; the summary calls them edge-connected. The Laplacian's
  null space follows vertex connectivity instead (``MeshOperators.n_components``,
  vertex-connected) and can be smaller when non-manifold vertices exist.
* ``boundary_loops`` counts connected groups of boundary edges (edges with
  exactly one incident face); two holes touching at one vertex count as one.
* A vertex is non-manifold when its incident faces form more than one fan,
  a fan being a group of faces around the vertex linked through edges incident
  to that vertex. A vertex on a non-manifold edge is not non-manifold by
  itself: the faces around that edge form one fan.
* ``inconsistent_orientation`` counts edges with exactly two incident faces
  that traverse the edge in the same direction. Edges with three or more faces
  are counted as non-manifold instead. A closed mesh whose normals all point
  inwards is consistently oriented.
"""
from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import re
import shlex
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse
from scipy.sparse.csgraph import connected_components

from .errors import MeshError
from .files import NotARegularFile, read_regular, regular_size

#: Faces with area at most this times the squared bounding-box diagonal are zero-area.
ZERO_AREA_REL = 1e-14

#: File extensions :func:`load_mesh` reads.
SUPPORTED_EXTENSIONS = (".glb", ".gltf", ".obj", ".off", ".ply", ".stl")

_MAX_ERROR_CHARS = 300


# ---------------------------------------------------------------------------
# Reports


def counted(n: int, singular: str, plural: str | None = None) -> str:
    """``"1 face"`` / ``"3 faces"``."""
    return f"{n} {singular if n == 1 else (plural or singular + 's')}"


@dataclass(frozen=True)
class MeshReport:
    """Counts of everything :func:`validate_mesh` checks.

    Attributes
    ----------
    name : str
        File name or label used in messages.
    n_vertices, n_faces : int
        Sizes of the arrays (faces after triangulation).
    non_triangle_faces : int
        Polygons with other than 3 corners in the file, fan-triangulated by the
        loader (0 when validated from arrays, and for PLY/STL/glTF files).
    nonfinite_vertices : int
        Vertices with a NaN or infinite coordinate.
    out_of_range_faces : int
        Faces with an index ``< 0`` or ``>= n_vertices``.
    zero_area_faces : int
        In-range faces with a repeated index or an area at most
        ``ZERO_AREA_REL * d**2``, ``d`` being the bounding-box diagonal of the
        finite vertices used by in-range faces.
    duplicate_faces : int
        In-range faces with the same vertices as an earlier face, in any order
        or orientation (extra copies only).
    unreferenced_vertices : int
        Vertices used by no in-range face.
    nonmanifold_edges : int
        Undirected edges with more than two incident faces.
    nonmanifold_vertices : int
        Vertices whose incident faces form more than one fan ("bowtie").
    inconsistent_orientation : int
        Two-face edges whose faces traverse them in the same direction.
    components : int
        Groups of faces connected through shared edges.
    boundary_loops : int
        Connected groups of boundary edges (edges with one incident face).
    stl_corners : int
        Triangle corners stored in an STL file (three per triangle, each with its own coordinates),
        which the loader merged into the ``n_vertices`` vertices at exactly equal coordinates;
        0 for other formats and for arrays.
    """

    name: str
    n_vertices: int
    n_faces: int
    non_triangle_faces: int
    nonfinite_vertices: int
    out_of_range_faces: int
    zero_area_faces: int
    duplicate_faces: int
    unreferenced_vertices: int
    nonmanifold_edges: int
    nonmanifold_vertices: int
    inconsistent_orientation: int
    components: int
    boundary_loops: int
    stl_corners: int = 0

    def _issues(self) -> list[tuple[str, str]]:
        """``(phrase, severity)`` pairs, severity ``fatal``, ``blocking`` or ``warning``."""
        checks = [
            (self.n_vertices == 0, "no vertices", "fatal"),
            (self.n_faces == 0, "no faces", "fatal"),
            (self.nonfinite_vertices, counted(self.nonfinite_vertices, "vertex with non-finite coordinates",
                                             "vertices with non-finite coordinates"), "fatal"),
            (self.out_of_range_faces, counted(self.out_of_range_faces, "face with out-of-range vertex indices",
                                             "faces with out-of-range vertex indices"), "fatal"),
            (self.zero_area_faces, counted(self.zero_area_faces, "zero-area face"), "blocking"),
            (self.duplicate_faces, counted(self.duplicate_faces, "duplicate face"), "blocking"),
            (self.unreferenced_vertices, counted(self.unreferenced_vertices, "unreferenced vertex",
                                                "unreferenced vertices"), "blocking"),
            (self.non_triangle_faces, counted(self.non_triangle_faces, "non-triangle face") + " (fan-triangulated)",
             "warning"),
            (self.nonmanifold_edges, counted(self.nonmanifold_edges, "non-manifold edge"), "warning"),
            (self.nonmanifold_vertices, counted(self.nonmanifold_vertices, "non-manifold vertex",
                                               "non-manifold vertices"), "warning"),
            (self.inconsistent_orientation, counted(self.inconsistent_orientation, "edge with inconsistent orientation",
                                                   "edges with inconsistent orientation"), "warning"),
        ]
        return [(phrase, severity) for present, phrase, severity in checks if present]

    def problems(self) -> list[str]:
        """Every problem found, as phrases with counts (``"3 duplicate faces"``)."""
        return [phrase for phrase, _ in self._issues()]

    @property
    def fatal(self) -> list[str]:
        """Problems that make the mesh unusable without repair: empty, non-finite, out of range."""
        return [phrase for phrase, severity in self._issues() if severity == "fatal"]

    @property
    def blocking(self) -> list[str]:
        """Problems that prevent a Poisson solve: the fatal ones plus zero-area and
        duplicate faces and unreferenced vertices (all dropped by :func:`repair_mesh`)."""
        return [phrase for phrase, severity in self._issues() if severity != "warning"]

    @property
    def kept(self) -> list[str]:
        """Problems that do not block a Poisson solve, which :func:`repair_mesh` leaves as they are."""
        return [phrase for phrase, severity in self._issues() if severity == "warning"]

    @property
    def ok(self) -> bool:
        """True when there is no problem at all."""
        return not self._issues()

    def summary(self) -> str:
        """One line: sizes, edge-connected components, boundary loops and problems."""
        merged = f" (merged from {self.stl_corners} STL corners)" if self.stl_corners > self.n_vertices else ""
        head = (f"{self.name}: {counted(self.n_vertices, 'vertex', 'vertices')}{merged}, "
                f"{counted(self.n_faces, 'face')}, {counted(self.components, 'edge-connected component')}, "
                f"{counted(self.boundary_loops, 'boundary loop')}")
        return f"{head}; " + ("no problems" if self.ok else "problems: " + ", ".join(self.problems()))


@dataclass(frozen=True, eq=False)  # holds arrays: compared by identity
class RepairReport:
    """What :func:`repair_mesh` dropped and where the kept elements went.

    Attributes
    ----------
    vertex_map : (n_old,) int64
        New index of each old vertex, -1 if dropped.
    face_map : (m_new,) int64
        Old index of each kept face.
    dropped_unreferenced : int
        Vertices dropped because no kept face uses them.
    dropped_degenerate : int
        Zero-area faces dropped (repeated index or tiny area).
    dropped_duplicate : int
        Later copies of a face dropped (first occurrence kept).
    dropped_out_of_range : int
        Faces with an out-of-range index dropped.
    dropped_nonfinite_faces : int
        Faces using a vertex with non-finite coordinates dropped.

    Each face is counted once, under the first of out-of-range, non-finite,
    degenerate, duplicate that applies.
    """

    vertex_map: np.ndarray
    face_map: np.ndarray
    dropped_unreferenced: int
    dropped_degenerate: int
    dropped_duplicate: int
    dropped_out_of_range: int
    dropped_nonfinite_faces: int

    def message(self) -> str:
        """One line, e.g. ``"repaired: dropped 3 duplicate faces, 5005 unreferenced vertices"``."""
        parts = [
            (self.dropped_out_of_range, "face with out-of-range indices", "faces with out-of-range indices"),
            (self.dropped_nonfinite_faces, "face with non-finite vertices", "faces with non-finite vertices"),
            (self.dropped_degenerate, "zero-area face", None),
            (self.dropped_duplicate, "duplicate face", None),
            (self.dropped_unreferenced, "unreferenced vertex", "unreferenced vertices"),
        ]
        dropped = [counted(n, singular, plural) for n, singular, plural in parts if n]
        return "repaired: dropped " + ", ".join(dropped) if dropped else "repair: nothing to drop"

    @property
    def changed(self) -> bool:
        """True when anything was dropped."""
        return bool(self.dropped_unreferenced or self.dropped_degenerate or self.dropped_duplicate
                    or self.dropped_out_of_range or self.dropped_nonfinite_faces)


# ---------------------------------------------------------------------------
# Array checks and per-face measures


def _as_mesh_arrays(V, F, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Return ``V`` as float64 (n, 3) and ``F`` as int64 (m, 3), or raise :class:`MeshError`."""
    try:
        V, F = np.asarray(V), np.asarray(F)
    except (TypeError, ValueError) as err:  # ragged nested lists and the like
        raise MeshError(f"{name}: not a triangle mesh ({_one_line(err)})") from None
    if V.ndim != 2 or V.shape[1] != 3:
        raise MeshError(f"{name}: not a triangle mesh (vertices have shape {V.shape}, expected (n, 3))")
    if F.ndim != 2 or F.shape[1] != 3:
        raise MeshError(f"{name}: not a triangle mesh (faces have shape {F.shape}, expected (m, 3))")
    if V.dtype.kind not in "iuf":
        raise MeshError(f"{name}: vertex coordinates have dtype {V.dtype}, expected real numbers")
    if F.dtype.kind not in "iu":
        raise MeshError(f"{name}: face indices have dtype {F.dtype}, expected integers")
    return np.ascontiguousarray(V, dtype=np.float64), np.ascontiguousarray(F.astype(np.int64, copy=False))


def _in_range(F: np.ndarray, n: int) -> np.ndarray:
    """(m,) bool: all three indices in ``[0, n)``."""
    return ((F >= 0) & (F < n)).all(axis=1)


def _repeated(F: np.ndarray) -> np.ndarray:
    """(m,) bool: some index of the face appears twice."""
    return (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 2] == F[:, 0])


def _zero_area(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(m,) bool for in-range faces ``F``: repeated index or area <= ``ZERO_AREA_REL * d**2``.

    ``d`` is the bounding-box diagonal of the finite vertices that ``F`` uses.
    Faces touching a non-finite vertex have NaN area and are not zero-area
    unless an index repeats.
    """
    used = np.zeros(len(V), dtype=bool)
    used[F.ravel()] = True
    pts = V[used & np.isfinite(V).all(axis=1)]
    with np.errstate(over="ignore", invalid="ignore"):  # huge or non-finite coordinates
        diag2 = float(np.sum((pts.max(axis=0) - pts.min(axis=0)) ** 2)) if len(pts) else 0.0
        a = V[F[:, 0]]
        twice_area = np.linalg.norm(np.cross(V[F[:, 1]] - a, V[F[:, 2]] - a), axis=1)
        return _repeated(F) | (twice_area <= 2 * ZERO_AREA_REL * diag2)


def _first_equal(rows: np.ndarray) -> np.ndarray:
    """(m,) int64: index of the first row of ``rows`` (m, k) equal to each row.

    Equal as ``==`` says: 0.0 equals -0.0, and a NaN equals nothing.
    """
    if len(rows) == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.lexsort(rows.T[::-1])  # stable: equal rows stay in index order
    s = rows[order]
    starts = np.r_[True, ~(s[1:] == s[:-1]).all(axis=1)]
    first = np.empty(len(rows), dtype=np.int64)
    first[order] = order[np.flatnonzero(starts)][np.cumsum(starts) - 1]
    return first


def _later_copies(rows: np.ndarray) -> np.ndarray:
    """(m,) bool: row equals an earlier row of ``rows`` (m, k)."""
    return _first_equal(rows) != np.arange(len(rows))


def merge_equal_vertices(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One vertex for each group of vertices (rows of ``V`` (n, k)) at exactly equal coordinates, in order of
    first appearance, and ``F`` renumbered to them: ``(V', F')``.

    What STL files mean: they store each triangle's corners, and vertex identity only by value (an OBJ's
    per-corner texture coordinates are written the same way, :func:`njf.shapes.save_mesh`). As
    ``igl.remove_duplicate_vertices(V, F, 0)`` (which sorts the vertices) but in file order; no
    tolerance, so corners that differ in the last bit stay apart and the report shows the seam.
    """
    first = _first_equal(V)
    kept = first == np.arange(len(V))
    return V[kept], (np.cumsum(kept) - 1)[first][F]


def _n_components(n_nodes: int, a: np.ndarray, b: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of the undirected graph on ``n_nodes`` nodes with edges ``a[i]--b[i]``."""
    graph = scipy.sparse.coo_matrix((np.ones(len(a), dtype=np.int8), (a, b)), shape=(n_nodes, n_nodes))
    return connected_components(graph, directed=False)


def _fans_per_vertex(F: np.ndarray, h: np.ndarray, forward: np.ndarray, same: np.ndarray) -> np.ndarray:
    """(n,) number of fans around each vertex.

    Corner ``c = 3*f + i`` is face ``f`` at vertex ``F[f, i]``; half-edge ``h`` runs
    from corner ``h`` to the next corner of its face. Faces sharing an edge are
    linked at both of its endpoints; a fan is a connected group of corners.
    """
    following = h - h % 3 + (h + 1) % 3
    at_lo, at_hi = np.where(forward, h, following), np.where(forward, following, h)
    n_fans, fan = _n_components(F.size, np.r_[at_lo[:-1][same], at_hi[:-1][same]],
                                np.r_[at_lo[1:][same], at_hi[1:][same]])
    vertex_of_fan = np.empty(n_fans, dtype=np.int64)
    vertex_of_fan[fan] = F.ravel()
    return np.bincount(vertex_of_fan)


def _topology(F: np.ndarray, n: int) -> dict[str, int]:
    """Edge, fan, orientation, component and boundary counts for faces ``F`` (m, 3).

    ``F`` holds in-range faces with three distinct indices. Half-edge ``3*f + i``
    runs from ``F[f, i]`` to ``F[f, (i + 1) % 3]``.
    """
    if len(F) == 0:
        return dict(nonmanifold_edges=0, nonmanifold_vertices=0, inconsistent_orientation=0, components=0,
                    boundary_loops=0)
    tail, head = F.ravel(), F[:, [1, 2, 0]].ravel()
    h = np.argsort(np.minimum(tail, head) * n + np.maximum(tail, head), kind="stable")  # grouped by edge
    tail, head = tail[h], head[h]
    forward = tail < head
    lo, hi = np.where(forward, tail, head), np.where(forward, head, tail)
    same = (lo[1:] == lo[:-1]) & (hi[1:] == hi[:-1])  # neighbours in h on the same undirected edge
    edge = np.r_[0, np.cumsum(~same)]
    faces_per_edge = np.bincount(edge)
    forward_per_edge = np.bincount(edge, weights=forward)
    boundary = np.r_[0, np.flatnonzero(~same) + 1][faces_per_edge == 1]  # half-edges alone on their edge
    n_parts, _ = _n_components(len(F), h[:-1][same] // 3, h[1:][same] // 3)
    _, boundary_label = _n_components(n, lo[boundary], hi[boundary])
    return dict(
        nonmanifold_edges=int(np.count_nonzero(faces_per_edge > 2)),
        nonmanifold_vertices=int(np.count_nonzero(_fans_per_vertex(F, h, forward, same) > 1)),
        inconsistent_orientation=int(np.count_nonzero((faces_per_edge == 2) & (forward_per_edge != 1))),
        components=n_parts,
        boundary_loops=len(np.unique(boundary_label[lo[boundary]])),
    )


def validate_mesh(V, F, name: str = "mesh", non_triangle_faces: int = 0, stl_corners: int = 0) -> MeshReport:
    """Count the problems of a triangle mesh without changing it.

    Parameters
    ----------
    V : (n, 3) array_like of float
        Vertex positions.
    F : (m, 3) array_like of int
        Vertex indices of each triangle.
    name : str
        Label used in the report and in error messages.
    non_triangle_faces : int
        Number of polygons the loader triangulated (see :func:`load_checked`).
    stl_corners : int
        Number of STL corners the loader merged into the vertices (see :attr:`MeshReport.stl_corners`).

    Returns
    -------
    MeshReport

    Raises
    ------
    MeshError
        When ``V`` or ``F`` do not have the shape or dtype of a triangle mesh.
    """
    V, F = _as_mesh_arrays(V, F, name)
    Fr = F[_in_range(F, len(V))]
    return MeshReport(name=name, n_vertices=len(V), n_faces=len(F), non_triangle_faces=int(non_triangle_faces),
                      **_element_counts(V, F, Fr), **_topology(Fr[~_repeated(Fr)], len(V)),
                      stl_corners=int(stl_corners))


def _element_counts(V: np.ndarray, F: np.ndarray, Fr: np.ndarray) -> dict[str, int]:
    """The per-element counts of :class:`MeshReport` (no topology); ``Fr`` are the in-range faces."""
    used = np.zeros(len(V), dtype=bool)
    used[Fr.ravel()] = True
    return dict(
        nonfinite_vertices=int(np.count_nonzero(~np.isfinite(V).all(axis=1))),
        out_of_range_faces=len(F) - len(Fr),
        zero_area_faces=int(np.count_nonzero(_zero_area(V, Fr))),
        duplicate_faces=int(np.count_nonzero(_later_copies(np.sort(Fr, axis=1)))),
        unreferenced_vertices=int(len(V) - np.count_nonzero(used)),
    )


def check_solvable(V, F, name: str = "mesh") -> None:
    """Raise :class:`MeshError` if a Poisson solve on ``(V, F)`` would be singular or undefined.

    The cheap part of :func:`validate_mesh` (no topology): empty, non-finite,
    out-of-range, zero-area or duplicate faces, unreferenced vertices. Called
    before anything is factorized, so arrays that bypassed :func:`load_checked`
    get the same one-line message instead of NaNs or a failed factorization.
    """
    problems = solve_blockers(V, F, name)
    if problems:
        raise MeshError(f"{name}: {', '.join(problems)}; cannot build a Poisson system "
                        "(repair the mesh first: njf.mesh.repair_mesh or `main.py check --repair`)")


def solve_blockers(V, F, name: str = "mesh") -> list[str]:
    """What :func:`check_solvable` refuses in ``(V, F)``, with counts (``["1 zero-area face"]``); empty if nothing.

    Raises
    ------
    MeshError
        ``V`` or ``F`` is not an array of the right shape.
    """
    V, F = _as_mesh_arrays(V, F, name)
    Fr = F[_in_range(F, len(V))]
    counts = _element_counts(V, F, Fr)
    return MeshReport(name=name, n_vertices=len(V), n_faces=len(F), non_triangle_faces=0, **counts,
                      nonmanifold_edges=0, nonmanifold_vertices=0, inconsistent_orientation=0, components=0,
                      boundary_loops=0).blocking


def repair_mesh(V, F) -> tuple[np.ndarray, np.ndarray, RepairReport]:
    """Drop what makes the mesh unusable for a Poisson solve, keeping order.

    In turn: faces with an out-of-range index, faces using a non-finite vertex,
    zero-area faces, later copies of duplicate faces, then vertices no kept
    face uses. Non-manifold edges and vertices and orientation are left alone.

    Parameters
    ----------
    V : (n, 3) array_like of float
    F : (m, 3) array_like of int

    Returns
    -------
    V_new : (n_new, 3) float64
        ``V_new[vertex_map[i]] == V[i]`` for each kept vertex ``i``.
    F_new : (m_new, 3) int64
        ``F_new[j] == vertex_map[F[face_map[j]]]``.
    report : RepairReport

    Raises
    ------
    MeshError
        When ``V`` or ``F`` do not have the shape or dtype of a triangle mesh.
    """
    V, F = _as_mesh_arrays(V, F, "mesh")
    n = len(V)
    keep = _in_range(F, n)
    n_out_of_range = len(F) - int(np.count_nonzero(keep))
    zero = np.zeros(len(F), dtype=bool)
    zero[keep] = _zero_area(V, F[keep])  # before other drops, exactly as validate_mesh
    finite = np.isfinite(V).all(axis=1)
    nonfinite = keep.copy()
    nonfinite[keep] = ~finite[F[keep]].all(axis=1)
    keep &= ~nonfinite
    degenerate = keep & zero
    keep &= ~degenerate
    duplicate = keep.copy()
    duplicate[keep] = _later_copies(np.sort(F[keep], axis=1))
    keep &= ~duplicate

    face_map = np.flatnonzero(keep).astype(np.int64)
    used = np.zeros(n, dtype=bool)
    used[F[face_map].ravel()] = True
    vertex_map = np.full(n, -1, dtype=np.int64)
    vertex_map[used] = np.arange(np.count_nonzero(used))
    report = RepairReport(
        vertex_map=vertex_map, face_map=face_map,
        dropped_unreferenced=int(n - np.count_nonzero(used)),
        dropped_degenerate=int(np.count_nonzero(degenerate)),
        dropped_duplicate=int(np.count_nonzero(duplicate)),
        dropped_out_of_range=n_out_of_range,
        dropped_nonfinite_faces=int(np.count_nonzero(nonfinite)),
    )
    return np.ascontiguousarray(V[used]), np.ascontiguousarray(vertex_map[F[face_map]]), report


def mesh_hash(V, F) -> str:
    """SHA-256 hex digest of ``V`` (float64) and ``F`` (int64), used as a cache key.

    For each array in turn, its shape as text (``"(n, 3)"``) and its
    little-endian C-contiguous bytes are hashed, so equal meshes get equal keys
    on every machine and the shapes tell where ``V`` ends.
    """
    h = hashlib.sha256()
    for a in (np.ascontiguousarray(V, dtype="<f8"), np.ascontiguousarray(F, dtype="<i8")):
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------------------
# File readers. Each returns (V, F, n_polygons) or raises ValueError naming the problem.


def _rows(rows: list[str], dtype, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Parse whitespace-separated numbers of each text row.

    Returns
    -------
    counts : (r,) int64
        Number of values on each row.
    flat : (counts.sum(),) ``dtype``
        All values, row after row.
    """
    counts = np.fromiter(map(len, map(str.split, rows)), dtype=np.int64, count=len(rows))
    try:
        flat = np.fromstring("\n".join(rows), dtype=dtype, sep=" ") if counts.sum() else np.zeros(0, dtype)
    except ValueError:
        flat = None
    if flat is None or flat.size != counts.sum():
        raise ValueError(f"malformed {what} (a value is not a number)")
    return counts, flat


def _row_starts(counts: np.ndarray) -> np.ndarray:
    """(r,) offset of each row's first value in the flat array."""
    return np.cumsum(counts) - counts


def _ranks(counts: np.ndarray) -> np.ndarray:
    """(counts.sum(),) position of each value within its row: ``0..counts[r]-1`` for each row."""
    return np.arange(counts.sum()) - np.repeat(_row_starts(counts), counts)


def _check_min(counts: np.ndarray, minimum: int, what: str, unit: str) -> None:
    """Raise if some row has fewer than ``minimum`` values (a truncated or malformed line)."""
    short = np.flatnonzero(counts < minimum)
    if short.size:
        i = int(short[0])
        raise ValueError(f"{what} {i + 1} has {counted(int(counts[i]), unit)} (truncated or malformed file)")


def _vertex_rows(rows: list[str]) -> np.ndarray:
    """(n, 3) float64 from vertex rows; values after the third (w, colour) are ignored."""
    counts, flat = _rows(rows, np.float64, "vertex coordinates")
    _check_min(counts, 3, "vertex", "coordinate")
    return flat[_row_starts(counts)[:, None] + np.arange(3)].reshape(-1, 3)


def _fan(counts: np.ndarray, flat: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Fan-triangulate polygons in file order.

    Polygon ``p`` has corners ``flat[starts[p] : starts[p] + counts[p]]`` (``counts >= 3``);
    it becomes triangles ``(c0, c1, c2), (c0, c2, c3), ...``. Returns (sum(counts - 2), 3).
    """
    n_tri = counts - 2
    s = np.repeat(starts, n_tri)
    j = _ranks(n_tri)
    return np.stack([flat[s], flat[s + j + 1], flat[s + j + 2]], axis=1)


def _text(data: bytes, fmt: str) -> str:
    """Decode a text mesh file, joining continued lines and normalising blanks."""
    if b"\0" in data:
        raise ValueError(f"contains binary data (corrupt, or not a text {fmt} file)")
    text = data.decode("latin-1").replace("\\\r\n", " ").replace("\\\n", " ").replace("\t", " ")
    if "#" in text:
        text = re.sub(r"#[^\n]*", "", text)
    return re.sub(r"\n +", "\n", text).lstrip(" ")


def _read_obj(data: bytes) -> tuple[np.ndarray, np.ndarray, int]:
    """Wavefront OBJ: ``v`` and ``f`` lines (``f a/b/c ...``, 1-based or negative relative indices)."""
    lines = _text(data, "OBJ").splitlines()
    V = _vertex_rows([line[2:] for line in lines if line[:2] == "v "])
    face_text = "\n".join(line[2:] for line in lines if line[:2] == "f ")
    if "/" in face_text:
        face_text = re.sub(r"/\S*", "", face_text)
    counts, flat = _rows(face_text.split("\n") if face_text else [], np.int64, "face indices")
    _check_min(counts, 3, "face", "corner")
    if (flat < 0).any():  # relative to the number of vertices defined so far
        is_v = np.array([line[:2] == "v " for line in lines if line[:2] in ("v ", "f ")])
        seen = np.cumsum(is_v)[~is_v]
        flat = np.where(flat < 0, flat + np.repeat(seen, counts), flat - 1)
    else:
        flat = flat - 1  # 0 becomes -1: out of range, reported by validate_mesh
    return V, _fan(counts, flat, _row_starts(counts)), int(np.count_nonzero(counts != 3))


def _read_off(data: bytes) -> tuple[np.ndarray, np.ndarray, int]:
    """Object File Format (text): header, counts, vertex lines, ``k i1 .. ik [colour]`` face lines."""
    lines = [line for line in _text(data, "OFF").splitlines() if line.strip()]
    if not lines:
        raise ValueError("no data")
    header, body = lines[0].split(), lines[1:]
    if re.fullmatch(r"\w*OFF", header[0]):  # the keyword is optional
        if not re.fullmatch(r"(ST)?C?N?OFF", header[0]) or header[1:2] == ["BINARY"]:
            raise ValueError(f"unsupported OFF variant {' '.join(header[:2])!r}")
        header = header[1:]
        if not header and body:  # counts on their own line
            header, body = body[0].split(), body[1:]
    if len(header) < 2 or not (header[0].isdigit() and header[1].isdigit()):
        raise ValueError("malformed header (expected vertex and face counts)")
    nv, nf = int(header[0]), int(header[1])
    if len(body) < nv + nf:
        raise ValueError(f"truncated: header declares {nv} vertices and {nf} faces, "
                         f"file has {len(body)} data lines")
    V = _vertex_rows(body[:nv])
    counts, flat = _rows(body[nv:nv + nf], np.float64, "face")
    _check_min(counts, 1, "face", "value")
    starts = _row_starts(counts)
    corners = flat[starts]
    if not np.array_equal(corners, np.round(corners)):
        raise ValueError("malformed face (corner count is not an integer)")
    corners = corners.astype(np.int64)
    _check_min(corners, 3, "face", "corner")
    short = np.flatnonzero(counts - 1 < corners)
    if short.size:
        i = int(short[0])
        raise ValueError(f"face {i + 1} declares {corners[i]} corners but lists {counts[i] - 1} "
                         "(truncated or malformed file)")
    idx = flat[np.repeat(starts + 1, corners) + _ranks(corners)]
    if not (np.array_equal(idx, np.round(idx)) and np.all(np.abs(idx) < 2.0**53)):
        raise ValueError("malformed face (a vertex index is not an integer)")
    return V, _fan(corners, idx.astype(np.int64), _row_starts(corners)), int(np.count_nonzero(corners != 3))


def _ply_elements(path: Path) -> dict[str, int]:
    """``{element name: count}`` from a PLY header."""
    with open(path, "rb") as fh:
        header = fh.read(1 << 16).split(b"end_header", 1)[0].decode("latin-1")
    return {m[1]: int(m[2]) for m in re.finditer(r"^element\s+(\S+)\s+(\d+)", header, re.M)}


def _read_with_trimesh(path: Path) -> tuple[np.ndarray, np.ndarray, int]:
    """PLY, STL, glTF via trimesh (never processed); PLY triangle strips via libigl; STL corners merged."""
    import trimesh

    with _quiet("trimesh"):
        mesh = trimesh.load(path, process=False, maintain_order=True, force="mesh")
    V = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), dtype=np.float64)
    F = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64)
    if len(F) == 0 and path.suffix.lower() == ".ply" and _ply_elements(path).get("tristrips", 0):
        # trimesh reads strips as a point cloud; libigl decodes them. Only reached
        # when trimesh accepted the file, as libigl reads truncated files without error.
        import igl

        V, F = igl.read_triangle_mesh(str(path))
    if path.suffix.lower() == ".stl":
        V, F = merge_equal_vertices(V, F)
    return V, F, 0


@contextlib.contextmanager
def _quiet(logger_name: str):
    """Silence a library's logger and warnings while it parses a file.

    trimesh logs a traceback to stderr when, e.g., an ASCII STL's normals do not
    parse (it drops them and reads the faces), and numpy warns when a corrupt PLY
    casts NaN to an index; the commands print one line (or nothing), never those.
    What the file really holds is then judged by :func:`validate_mesh`.
    """
    logger = logging.getLogger(logger_name)  # its modules' loggers ("trimesh.util", ...) inherit the level
    level = logger.level
    logger.setLevel(logging.CRITICAL + 1)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)


_READERS = {".obj": _read_obj, ".off": _read_off}


def _one_line(err: BaseException) -> str:
    """Exception text on one line, shortened; named by its type unless a ValueError."""
    text = " ".join(str(err).split())
    if not isinstance(err, ValueError) or not text:
        text = f"{type(err).__name__}: {text}" if text else type(err).__name__
    return text if len(text) <= _MAX_ERROR_CHARS else text[:_MAX_ERROR_CHARS - 3] + "..."


def read_mesh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, int]:
    """:func:`load_mesh` that also returns how many polygons it fan-triangulated.

    Returns
    -------
    V : (n, 3) float64, C-contiguous
    F : (m, 3) int64, C-contiguous
    non_triangle_faces : int
        Faces of the file with other than 3 corners (OBJ and OFF; 0 for other formats).

    Raises
    ------
    MeshError
        As :func:`load_mesh`.
    """
    p = Path(path)
    ext = p.suffix.lower()
    try:
        size = regular_size(p)
    except NotARegularFile as err:
        raise MeshError(f"{path}: {err}") from None
    except OSError as err:
        reason = "no such file" if isinstance(err, FileNotFoundError) else (err.strerror or _one_line(err)).lower()
        raise MeshError(f"{path}: {reason}") from None
    if ext not in SUPPORTED_EXTENSIONS:
        raise MeshError(f"{path}: unsupported file type {ext or '(no extension)'!r} "
                        f"(supported: {', '.join(SUPPORTED_EXTENSIONS)})")
    if size == 0:
        raise MeshError(f"{path}: empty file")
    try:
        V, F, n_poly = _READERS[ext](read_regular(p)) if ext in _READERS else _read_with_trimesh(p)
    except Exception as err:  # any parser failure, ours or trimesh's, becomes one line
        raise MeshError(f"{path}: cannot read {ext[1:].upper()} file: {_one_line(err)}") from None
    if len(F) == 0:
        raise MeshError(f"{path}: no faces (a point cloud of {counted(len(V), 'vertex', 'vertices')})" if len(V) else
                        f"{path}: no vertices or faces (truncated, or not a {ext[1:].upper()} file)")
    return np.ascontiguousarray(V, dtype=np.float64).reshape(-1, 3), np.ascontiguousarray(F, dtype=np.int64), n_poly


def load_mesh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh exactly as stored.

    No welding and no reordering: vertices and faces keep their file order.
    Polygons are fan-triangulated in place (use :func:`load_checked` to learn
    how many there were). OBJ and OFF are read by a vectorized reader here;
    PLY, STL, GLB and glTF by ``trimesh.load(path, process=False,
    maintain_order=True, force='mesh')``, with ``igl.read_triangle_mesh`` for
    PLY files storing triangle strips. STL stores each triangle's corners
    separately, vertex identity only by value: its corners at exactly equal
    coordinates become one vertex (no tolerance), numbered in order of first
    appearance, as ``igl.remove_duplicate_vertices(V, F, 0)`` does after
    ``igl.read_triangle_mesh``, which keeps three vertices per triangle.

    Parameters
    ----------
    path : path-like
        ``.obj``, ``.off``, ``.ply``, ``.stl``, ``.glb`` or ``.gltf`` file.

    Returns
    -------
    V : (n, 3) float64, C-contiguous
    F : (m, 3) int64, C-contiguous

    Raises
    ------
    MeshError
        ``"path: problem"`` on one line: missing, empty or truncated file,
        unknown extension, unparsable content, no faces.
    """
    V, F, _ = read_mesh(path)
    return V, F


def load_checked(path: str | os.PathLike, repair: bool = False, repair_option: str | None = None
                 ) -> tuple[np.ndarray, np.ndarray, MeshReport, RepairReport | None]:
    """Load and validate a mesh; refuse or repair meshes a Poisson solve cannot use.

    Without ``repair``, a mesh with blocking problems (:attr:`MeshReport.blocking`:
    empty, non-finite, out-of-range, zero-area or duplicate faces, unreferenced
    vertices) raises. With ``repair`` the mesh goes through :func:`repair_mesh`
    and is validated again. Non-manifold edges and vertices, inconsistent
    orientation, polygons and several components are returned in the report
    for the caller to warn about: the cotangent Laplacian is still defined.

    Parameters
    ----------
    path : path-like
    repair : bool
        Drop the faces and vertices that block the solve.
    repair_option : str, optional
        How the caller's user asks for ``repair`` (``"--repair"``): the refusal then says to rerun
        with it. Without one it names the explicit route, ``python main.py check PATH --repair
        --out FIXED.obj``. Either way it names what repair keeps (non-manifold elements,
        orientation, polygons), which does not block a solve.

    Returns
    -------
    V : (n, 3) float64
    F : (m, 3) int64
    report : MeshReport
        Of the returned mesh (for an STL file, with the corners the loader merged).
    repair_report : RepairReport or None
        None when ``repair`` is False.

    Raises
    ------
    MeshError
        Unreadable file, blocking problems without ``repair``, or nothing
        usable left after repair.
    """
    V, F, n_poly = read_mesh(path)
    name = Path(path).name
    stl_corners = F.size if Path(path).suffix.lower() == ".stl" else 0
    report = validate_mesh(V, F, name=name, non_triangle_faces=n_poly, stl_corners=stl_corners)
    if not repair:
        if report.blocking:
            remedy = (f"rerun with {repair_option} to drop them" if repair_option else
                      f"to drop them, repair a copy: python main.py check {shlex.quote(str(path))} --repair "
                      "--out FIXED.obj")
            kept = f" (repair keeps what does not block a solve: {', '.join(report.kept)})" if report.kept else ""
            raise MeshError(f"{path}: {', '.join(report.blocking)}; {remedy}{kept}")
        return V, F, report, None
    V, F, repaired = repair_mesh(V, F)
    report = validate_mesh(V, F, name=name, non_triangle_faces=n_poly, stl_corners=stl_corners)
    if report.blocking:
        raise MeshError(f"{path}: {', '.join(report.blocking)} after repair ({repaired.message()})")
    return V, F, report, repaired
