"""Ground-truth UV parameterizations of disk patches (§4.1): patch growing, SLIM, alignment.

:mod:`njf.datagen` (``python main.py generate uv``) draws a source mesh, a
seed triangle and a radius per sample and calls :func:`uv_sample`, which

1. grows a topological disk around the seed (:class:`PatchGrower`);
2. moves the patch rigidly onto the plane that minimizes its vertices'
   squared distances, normal along ``+z`` (:func:`align_to_plane`);
3. parameterizes it with libigl's SLIM, symmetric Dirichlet energy, from a
   harmonic map to the circle, to convergence (:func:`slim_uv`);
4. rotates and translates the UV map onto the patch's projection to the
   plane (:func:`procrustes_2d`), since a UV map is defined up to a rigid
   motion of the plane;
5. samples the PointNet input points on the patch (:func:`njf.features.sample_surface`).

Patch growing
-------------
Distances are shortest paths along mesh edges (Dijkstra) from the seed
triangle's centroid; a triangle's distance is that of its farthest vertex.
Triangles join the patch in order of distance, each through an edge it shares
with the patch, and only when the patch stays a disk: a triangle sharing one
edge must bring a new vertex, one sharing two edges fills a notch, one sharing
three edges would close the surface. Where the growing front meets itself
(around a handle, a thin limb or a hole) it therefore leaves a cut instead of
closing a loop. Triangles across non-manifold or inconsistently oriented edges
are never joined. A patch under ``min_faces`` triangles raises
:class:`PatchError`; so does one that fails the final topology check (one
component and one boundary loop, manifold, consistently oriented, Euler
characteristic 1), which the growth rules only miss on non-manifold input.

SLIM and orientation
--------------------
The symmetric Dirichlet energy of a UV map with jacobians ``J_i`` (in the
triangle frames of :mod:`njf.operators`, area ``A_i``) is, as in libigl::

    E = sum_i A_i (|J_i|_F^2 + |J_i^-1|_F^2) / sum_i A_i   (4 for an isometry)

and infinite if some ``det J_i <= 0``. The start is the cotangent-harmonic
map with the boundary on a circle (spacing proportional to boundary edge
lengths), or Tutte's uniform-weight map where the harmonic one inverts
triangles (Tutte's never does: the circle is convex); its ``x`` is negated if
most of its triangles are inverted (libigl's boundary loop follows the
triangles' winding, so this only guards against a loop traversed the other
way), and it is scaled by the factor minimizing ``E``. SLIM then runs one iteration at a time until the relative
change of ``E`` is below ``tolerance``. The map's orientation agrees with the
triangles' winding: ``det J_i > 0`` for every triangle of a valid result
(:func:`njf.metrics.inverted_2d` counts the others).
"""
from __future__ import annotations

import heapq
from dataclasses import dataclass
from typing import TYPE_CHECKING

import igl
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla
from scipy.sparse.csgraph import dijkstra

from .errors import NJFError
from .features import FeatureOptions, sample_surface, vertex_wks
from .mesh import counted, validate_mesh
from .metrics import distortion_stats, inverted_2d
from .operators import MeshOperators, bbox_diagonal, face_areas, jacobians

if TYPE_CHECKING:
    from .datagen import UvOptions


class PatchError(NJFError):
    """No usable disk patch grows from this seed (too small, or not a disk)."""


class SlimError(NJFError):
    """SLIM did not give a valid map (not converged, non-finite, inverted triangles)."""


# --------------------------------------------------------------------------
# Patches
# --------------------------------------------------------------------------

def face_neighbours(F: np.ndarray) -> np.ndarray:
    """Neighbour across each edge of each triangle, -1 where there is none to grow into.

    Parameters
    ----------
    F : (m, 3) int64

    Returns
    -------
    (m, 3) int64
        Entry ``(f, j)`` is the face across edge ``F[f, j] -> F[f, (j + 1) % 3]``
        when that edge has exactly two faces traversing it in opposite
        directions; -1 on boundary, non-manifold and inconsistently oriented edges.
    """
    tail, head = F.ravel(), F[:, [1, 2, 0]].ravel()
    key = np.minimum(tail, head) * (int(F.max()) + 1) + np.maximum(tail, head)  # undirected edge id
    order = np.argsort(key, kind="stable")
    _, start, count = np.unique(key[order], return_index=True, return_counts=True)
    a, b = order[start[count == 2]], order[start[count == 2] + 1]
    opposite = tail[a] == head[b]
    out = np.full(F.size, -1, dtype=np.int64)
    out[a[opposite]], out[b[opposite]] = b[opposite] // 3, a[opposite] // 3
    return out.reshape(-1, 3)


def _edges(F: np.ndarray) -> np.ndarray:
    """(e, 2) int64: the undirected edges of triangles ``F`` (m, 3), each once, as sorted vertex pairs."""
    return np.unique(np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1), axis=0)


def disk_problems(F: np.ndarray, n: int) -> list[str]:
    """Why faces ``F`` (m, 3) over ``n`` vertices (all used) are not a topological disk; empty if they are.

    A disk: one edge-connected component, one boundary loop, no non-manifold
    edge or vertex, consistent orientation, Euler characteristic ``n - e + m = 1``.
    """
    report = validate_mesh(np.zeros((n, 3)), F, name="patch")
    edges = len(_edges(F))
    counts = [(report.components, 1, "components"), (report.boundary_loops, 1, "boundary loops"),
              (report.nonmanifold_edges, 0, "non-manifold edges"),
              (report.nonmanifold_vertices, 0, "non-manifold vertices"),
              (report.inconsistent_orientation, 0, "inconsistently oriented edges")]
    problems = [f"{count} {what}" for count, wanted, what in counts if count != wanted]
    euler = n - edges + len(F)
    return problems + ([] if euler == 1 else [f"Euler characteristic {euler}"])


class PatchGrower:
    """Grows disk patches on one mesh; precomputes its edge graph and face adjacency.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
        A validated mesh (:func:`njf.mesh.load_checked`).
    min_faces : int
        Smaller patches raise :class:`PatchError`.

    Attributes
    ----------
    V, F, min_faces
        As given.
    areas : (m,) float64
        Triangle areas (seeds are drawn proportionally to them).
    diagonal : float
        Bounding-box diagonal (radii are drawn relative to it).
    """

    def __init__(self, V: np.ndarray, F: np.ndarray, min_faces: int = 1):
        self.V, self.F, self.min_faces = V, F, min_faces
        self.areas = face_areas(V, F)
        self.diagonal = bbox_diagonal(V)
        e = _edges(F)
        length = np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1)
        self._graph = sp.csr_matrix((length, (e[:, 0], e[:, 1])), shape=(len(V), len(V)))
        self._neighbours = face_neighbours(F).tolist()
        self._faces = F.tolist()

    def distances(self, seed_face: int, radius: float) -> np.ndarray:
        """(n,) edge-path distances from the seed triangle's centroid, ``inf`` where the path from the nearest corner
        alone is longer than ``radius`` (a finite one may exceed ``radius`` by the corner's offset: compare with it)."""
        corners = self.F[seed_face]
        offset = np.linalg.norm(self.V[corners] - self.V[corners].mean(axis=0), axis=1)
        D = dijkstra(self._graph, directed=False, indices=corners, limit=radius)
        return np.min(offset[:, None] + D, axis=0)

    def grow(self, seed_face: int, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The disk patch of triangles within ``radius`` of the seed (see the module docstring).

        The seed triangle is always part of it, even if it reaches beyond ``radius``.

        Parameters
        ----------
        seed_face : int
        radius : float
            In mesh units.

        Returns
        -------
        Vp : (k, 3) float64
            Patch vertices, ``V[vertex_ids]``.
        Fp : (p, 3) int64
            Patch triangles, in source order, indexing ``Vp``.
        vertex_ids : (k,) int64
            Source index of each patch vertex, ascending.

        Raises
        ------
        PatchError
            Fewer than ``min_faces`` triangles, or not a disk.
        """
        face_distance = self.distances(seed_face, radius)[self.F].max(axis=1)
        faces = np.flatnonzero(self._grow(seed_face, face_distance <= radius, face_distance))
        if len(faces) < self.min_faces:
            raise PatchError(f"patch too small: {counted(len(faces), 'face')} within radius {radius:.3g} "
                             f"of face {seed_face} (min_faces {self.min_faces})")
        vertex_ids, Fp = np.unique(self.F[faces], return_inverse=True)
        Fp = Fp.reshape(-1, 3).astype(np.int64)
        problems = disk_problems(Fp, len(vertex_ids))
        if problems:
            raise PatchError(f"patch from face {seed_face} is not a disk: {', '.join(problems)}")
        return self.V[vertex_ids], Fp, vertex_ids

    def _grow(self, seed: int, inside: np.ndarray, distance: np.ndarray) -> np.ndarray:
        """(m,) bool: the faces joined, growing from ``seed`` through ``inside`` faces in ``distance`` order."""
        faces, neighbours = self._faces, self._neighbours
        joined, in_patch = bytearray(len(faces)), bytearray(len(self.V))
        inside, distance = inside.tolist(), distance.tolist()
        heap = [(distance[seed], seed)]
        while heap:
            f = heapq.heappop(heap)[1]
            if joined[f] or (f != seed and not _keeps_disk(faces[f], neighbours[f], joined, in_patch)):
                continue
            joined[f] = 1
            for v in faces[f]:
                in_patch[v] = 1
            for g in neighbours[f]:
                if g >= 0 and inside[g] and not joined[g]:
                    heapq.heappush(heap, (distance[g], g))
        return np.frombuffer(bytes(joined), dtype=bool)


def _keeps_disk(corners: list[int], neighbours: list[int], joined: bytearray, in_patch: bytearray) -> bool:
    """Whether joining a triangle keeps the patch a disk: one shared edge and a new vertex, or two shared edges."""
    shared = [j for j, g in enumerate(neighbours) if g >= 0 and joined[g]]
    if len(shared) == 1:
        return not in_patch[corners[(shared[0] + 2) % 3]]
    return len(shared) == 2


def grow_patch(V: np.ndarray, F: np.ndarray, seed_face: int, radius: float,
               min_faces: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:meth:`PatchGrower.grow` on a mesh used once (build a :class:`PatchGrower` to grow many)."""
    return PatchGrower(V, F, min_faces).grow(seed_face, radius)


# --------------------------------------------------------------------------
# Alignment
# --------------------------------------------------------------------------

def align_to_plane(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Move a patch rigidly onto the least-squares plane of its vertices, normal along ``+z``.

    The centroid goes to the origin and the principal axes of the vertices to
    ``x`` (largest variance), ``y`` and ``z`` (smallest: the plane's normal).
    ``z`` points to the side of the area-weighted mean face normal, so the
    projection to ``xy`` keeps the triangles' orientation where the patch
    faces the plane, and ``x`` to the side where the vertices' third moment
    along it is positive (the sign ``numpy.linalg.eigh`` gives an axis is
    arbitrary: with it, aligning an aligned patch again turned half of the
    patches by 180 degrees in their plane, and a network, which is not
    invariant to that turn, predicted differently for the same patch).
    The alignment is thus idempotent and the same for any rigid motion of
    the input, up to rounding, except for a patch whose third moment along
    ``x`` vanishes (symmetric under the turn, so both alignments show a
    network the same shape).

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64

    Returns
    -------
    Va : (n, 3) float64
        ``V @ R.T + t``.
    R : (3, 3) float64
        A rotation (``det R = 1``).
    t : (3,) float64
    """
    center = V.mean(axis=0)
    X = V - center
    # The axes do not depend on the scale; without it, X.T @ X and the cubes overflowed for coordinates of 1e150.
    unit = X / (np.abs(X).max() or 1.0)
    axes = np.linalg.eigh(unit.T @ unit)[1]  # columns by ascending variance
    normal, first = axes[:, 0], axes[:, 2]
    first = first if np.sum((unit @ first) ** 3) >= 0 else -first
    mean_normal = np.cross(unit[F[:, 1]] - unit[F[:, 0]], unit[F[:, 2]] - unit[F[:, 0]]).sum(axis=0)
    normal = normal if normal @ mean_normal >= 0 else -normal
    R = np.stack([first, np.cross(normal, first), normal])
    return X @ R.T, R, -R @ center


def procrustes_2d(P: np.ndarray, UV: np.ndarray) -> np.ndarray:
    """The rotation and translation of ``UV`` closest to ``P`` in the least-squares sense.

    Reflections are excluded: a UV map's orientation is part of it.

    Parameters
    ----------
    P : (n, 2) float
        Target points (the patch projected to its plane).
    UV : (n, 2) float

    Returns
    -------
    (n, 2) float64
        ``(UV - mean(UV)) @ R.T + mean(P)`` with the best rotation ``R``.
    """
    p, u = P - P.mean(axis=0), UV - UV.mean(axis=0)
    angle = np.arctan2(np.sum(u[:, 0] * p[:, 1] - u[:, 1] * p[:, 0]), np.sum(u * p))
    c, s = np.cos(angle), np.sin(angle)
    return u @ np.array([[c, s], [-s, c]]) + P.mean(axis=0)


# --------------------------------------------------------------------------
# SLIM
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class SlimStats:
    """How :func:`slim_uv` went.

    Attributes
    ----------
    iterations : int
        SLIM iterations run.
    energy : float
        Symmetric Dirichlet energy of the result (inf if it inverts triangles).
    energy_init : float
        Energy of the (scaled) start.
    rel_change : float
        Relative energy change of the last iteration.
    converged : bool
        ``rel_change < tolerance``.
    start : str
        ``"harmonic"`` or ``"tutte"``.
    flips : int
        Inverted triangles of the result.
    """

    iterations: int
    energy: float
    energy_init: float
    rel_change: float
    converged: bool
    start: str
    flips: int


def symmetric_dirichlet(J: np.ndarray, areas: np.ndarray) -> float:
    """Area-weighted mean of ``|J|_F^2 + |J^-1|_F^2`` over 2x2 jacobians ``J`` (m, 2, 2); inf if some ``det <= 0``."""
    det = np.linalg.det(J)
    if np.any(det <= 0) or not np.isfinite(J).all():
        return np.inf
    frob = np.sum(J * J, axis=(1, 2))
    return float(areas @ (frob + frob / det**2) / areas.sum())


def _tutte(F: np.ndarray, n: int, boundary: np.ndarray, circle: np.ndarray) -> np.ndarray:
    """Tutte's embedding: interior vertices at the mean of their neighbours, ``boundary`` fixed at ``circle``."""
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    A = sp.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    A = ((A + A.T) > 0).astype(np.float64)
    L = (sp.diags(np.asarray(A.sum(axis=1)).ravel()) - A).tocsr()
    interior = np.setdiff1d(np.arange(n), boundary)
    UV = np.zeros((n, 2))
    UV[boundary] = circle
    UV[interior] = sla.spsolve(L[interior][:, interior].tocsc(), -L[interior][:, boundary] @ circle).reshape(-1, 2)
    return UV


def _oriented(UV: np.ndarray, grad2: sp.csr_matrix) -> np.ndarray:
    """``UV`` with ``x`` negated if most of its triangles are inverted."""
    return UV * [-1.0, 1.0] if inverted_2d(jacobians(grad2, UV, 2)).mean() > 0.5 else UV


def _start(ops: MeshOperators) -> tuple[np.ndarray, str]:
    """Harmonic map to the circle, or Tutte's where it inverts triangles; oriented, optimally scaled."""
    V, F = ops.V, ops.F
    boundary = igl.boundary_loop(F)
    circle = igl.map_vertices_to_circle(V, boundary.astype(np.int32))
    UV, start = _oriented(igl.harmonic(V, F, boundary, circle, 1), ops.grad2), "harmonic"
    if inverted_2d(jacobians(ops.grad2, UV, 2)).any():
        UV, start = _oriented(_tutte(F, len(V), boundary, circle), ops.grad2), "tutte"
    J = jacobians(ops.grad2, UV, 2)
    frob = np.sum(J * J, axis=(1, 2))
    scale = (ops.areas @ (frob / np.linalg.det(J) ** 2) / (ops.areas @ frob)) ** 0.25  # argmin of s^2 a + b / s^2
    return UV * scale, start


def slim_uv(V: np.ndarray, F: np.ndarray, max_iterations: int = 1000, tolerance: float = 1e-6,
            operators: MeshOperators | None = None) -> tuple[np.ndarray, SlimStats]:
    """SLIM parameterization of a disk, symmetric Dirichlet energy, run to convergence.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
        A topological disk.
    max_iterations : int
    tolerance : float
        Stop at the first iteration whose relative energy change is below this.
    operators : MeshOperators, optional
        Of ``(V, F)``, if already built.

    Returns
    -------
    UV : (n, 2) float64
    stats : SlimStats
    """
    ops = operators if operators is not None else MeshOperators.build(V, F)
    UV, start = _start(ops)
    energy = energy_init = symmetric_dirichlet(jacobians(ops.grad2, UV, 2), ops.areas)
    data = igl.slim_precompute(np.asfortranarray(V), np.asfortranarray(F, dtype=np.int32), np.asfortranarray(UV),
                               igl.MappingEnergyType.SYMMETRIC_DIRICHLET, np.zeros(0, np.int32),
                               np.zeros((0, 2), order="F"), 0.0)
    rel, k = np.nan, 0
    for k in range(1, max_iterations + 1):
        UV = np.array(igl.slim_solve(data, 1))
        previous, energy = energy, symmetric_dirichlet(jacobians(ops.grad2, UV, 2), ops.areas)
        rel = abs(previous - energy) / previous if np.isfinite(energy) else np.nan
        if not rel >= tolerance:  # converged, or NaN: non-finite energy
            break
    flips = int(inverted_2d(jacobians(ops.grad2, UV, 2)).sum())
    return UV, SlimStats(k, energy, energy_init, rel, bool(rel < tolerance), start, flips)


# --------------------------------------------------------------------------
# One sample
# --------------------------------------------------------------------------

def uv_sample(grower: PatchGrower, label: str, seed_face: int, radius: float, rng: np.random.Generator,
              options: "UvOptions", features: FeatureOptions) -> dict[str, np.ndarray]:
    """Grow, align and parameterize one patch; the arrays of its sample file (:mod:`njf.dataset`).

    Parameters
    ----------
    grower : PatchGrower
        Of the source mesh.
    label : str
        The source's label, recorded in the sample.
    seed_face : int
    radius : float
        In mesh units.
    rng : numpy Generator
        Draws the PointNet points.
    options : njf.datagen.UvOptions
        ``max_iterations``, ``tolerance`` and ``points`` are used here.
    features : FeatureOptions
        The WKS of the points.

    Returns
    -------
    dict
        ``V, F, UV, points`` and the scalars of :data:`njf.dataset.UV_SAMPLE_ARRAYS`.

    Raises
    ------
    PatchError
        No disk patch (see :meth:`PatchGrower.grow`), or its projection onto its plane
        inverts more than ``options.max_projection_folds`` of its triangles.
    SlimError
        SLIM did not converge, or its map is non-finite or inverts triangles.
    """
    Vp, Fp, _ = grower.grow(seed_face, radius)
    Va, _, _ = align_to_plane(Vp, Fp)
    ops = MeshOperators.build(Va, Fp)
    folds = int((np.linalg.det(jacobians(ops.grad2, Va[:, :2], 2)) < 0).sum())
    if folds > options.max_projection_folds * len(Fp):
        raise PatchError(f"its projection onto its plane inverts {folds} of {len(Fp)} triangles (more than "
                         f"max_projection_folds {options.max_projection_folds:g})")
    UV, stats = slim_uv(Va, Fp, options.max_iterations, options.tolerance, operators=ops)
    if stats.flips:
        raise SlimError(f"SLIM: {stats.flips} inverted triangle(s)")
    if not (np.isfinite(UV).all() and np.isfinite(stats.energy)):
        raise SlimError(f"SLIM: non-finite map after {stats.iterations} iterations")
    if not stats.converged:
        raise SlimError(f"SLIM not converged: relative energy change {stats.rel_change:.3g} after "
                        f"{stats.iterations} iterations (tolerance {options.tolerance:g})")
    UV = procrustes_2d(Va[:, :2], UV)
    table = distortion_stats(jacobians(ops.grad2, UV, 2))
    points = sample_surface(ops, vertex_wks(ops, features), options.points, rng)
    return {"V": Va, "F": Fp, "UV": UV, "points": points, "iterations": stats.iterations,
            "rel_change": stats.rel_change, "energy": stats.energy, "energy_init": stats.energy_init,
            "distortion_max": table["distortion_max"], "distortion_gt": table["distortion_gt"],
            "flips": table["flips"], "source": label, "seed_face": seed_face, "radius": radius}
