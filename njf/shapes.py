"""Procedural default meshes, generated in code so the product needs no downloads.

Every function here is deterministic (the same call returns bitwise-identical
arrays) and keeps no cache; callers cache what they reuse.

Conventions: ``V`` is a float64 ``(n, 3)`` vertex array and ``F`` an int64
``(m, 3)`` triangle array whose faces are counter-clockwise seen from outside
(closed meshes have positive signed volume). Shapes fit in about a unit box,
``+y`` is up. The critter faces ``+x``, so its left side is ``-z`` and its right
side ``+z``.

The critter is the zero level of one implicit function, a smooth union of
ellipsoids and round cones. Its mesh is extracted by marching cubes on a grid
whose spacing is chosen from the requested face count, cleaned (welded,
degenerate and duplicate faces removed, largest component kept) and relaxed
tangentially with every vertex projected back onto the zero level, so every
resolution samples the same surface with well-shaped triangles.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import trimesh
from scipy.ndimage import binary_dilation
from scipy.sparse.csgraph import connected_components
from skimage.measure import marching_cubes

from .atomic import atomic_path, write_bytes_atomic
from .errors import MeshError, OptionsError
from .mesh import merge_equal_vertices

# --------------------------------------------------------------------------
# Critter geometry: plain data
# --------------------------------------------------------------------------

_LEG_Z = 0.085  # half the distance between the left and right legs
_FRONT_X, _BACK_X = 0.16, -0.17



def _leg_joints() -> dict[str, tuple[float, float, float]]:
    """Shoulder/hip, knee and ankle positions of the four legs (``fl``, ``fr``, ``bl``, ``br``)."""
    joints = {}
    for side, z in (("l", -_LEG_Z), ("r", _LEG_Z)):
        joints |= {
            f"shoulder_f{side}": (_FRONT_X, 0.00, z),
            f"knee_f{side}": (_FRONT_X + 0.015, -0.17, z),
            f"ankle_f{side}": (_FRONT_X, -0.315, z),
            f"hip_b{side}": (_BACK_X, 0.00, z),
            f"knee_b{side}": (_BACK_X - 0.02, -0.17, z),
            f"ankle_b{side}": (_BACK_X, -0.315, z),
        }
    return joints


#: Named joint positions of the critter, ``name -> (x, y, z)``.
_JOINTS: dict[str, tuple[float, float, float]] = {
    "pelvis": (-0.20, 0.06, 0.0),
    "chest": (0.17, 0.09, 0.0),
    "skull": (0.30, 0.25, 0.0),
    "snout": (0.46, 0.24, 0.0),
    "tail_root": (-0.23, 0.09, 0.0),
    "tail_mid": (-0.36, 0.17, 0.0),
    "tail_end": (-0.44, 0.31, 0.0),
    **_leg_joints(),
}
_LEGS = ("fl", "fr", "bl", "br")
_LEG_TOP = {"fl": "shoulder_fl", "fr": "shoulder_fr", "bl": "hip_bl", "br": "hip_br"}
_HEAD_CENTER = (0.34, 0.29, 0.0)
_HEAD_RADII = (0.10, 0.08, 0.075)
_FOOT_RADII = (0.06, 0.03, 0.045)
_FOOT_DX, _FOOT_DY = 0.03, -0.025  # foot centre relative to the ankle


def _foot_center(leg: str) -> tuple[float, float, float]:
    x, y, z = _JOINTS[f"ankle_{leg}"]
    return (x + _FOOT_DX, y + _FOOT_DY, z)


#: Anchor points of the handle regions, ``name -> (x, y, z)``: the four foot
#: centres (front/back, left/right), the head centre and the tail tip.
CRITTER_PARTS: dict[str, tuple[float, float, float]] = {
    **{f"foot_{leg}": _foot_center(leg) for leg in _LEGS},
    "head": _HEAD_CENTER,
    "tail": _JOINTS["tail_end"],
}

#: Bones for posing, parents before children: ``name``, ``parent`` (``None``
#: for the root), and the ``head`` and ``tail`` joint positions ``(x, y, z)``.
CRITTER_SKELETON: tuple[dict, ...] = (
    {"name": "spine", "parent": None, "head": _JOINTS["pelvis"], "tail": _JOINTS["chest"]},
    {"name": "neck", "parent": "spine", "head": _JOINTS["chest"], "tail": _JOINTS["skull"]},
    {"name": "head", "parent": "neck", "head": _JOINTS["skull"], "tail": _JOINTS["snout"]},
    {"name": "tail_base", "parent": "spine", "head": _JOINTS["tail_root"], "tail": _JOINTS["tail_mid"]},
    {"name": "tail_tip", "parent": "tail_base", "head": _JOINTS["tail_mid"], "tail": _JOINTS["tail_end"]},
    *({"name": f"upper_leg_{leg}", "parent": "spine",
       "head": _JOINTS[_LEG_TOP[leg]], "tail": _JOINTS[f"knee_{leg}"]} for leg in _LEGS),
    *({"name": f"lower_leg_{leg}", "parent": f"upper_leg_{leg}",
       "head": _JOINTS[f"knee_{leg}"], "tail": _JOINTS[f"ankle_{leg}"]} for leg in _LEGS),
)


def critter_bone(name: str) -> dict:
    """Return the bone record of :data:`CRITTER_SKELETON` called ``name``."""
    for bone in CRITTER_SKELETON:
        if bone["name"] == name:
            return bone
    raise OptionsError(f"critter_bone: unknown bone {name!r}; valid bones are "
                       f"{', '.join(b['name'] for b in CRITTER_SKELETON)}")


#: The implicit critter, folded in order with a smooth minimum: entries are
#: ``("ellipsoid", centre, radii, k)`` or ``("cone", a, b, r_a, r_b, k)`` where
#: ``k`` is the blend width with everything before it.
_PRIMITIVES: tuple[tuple, ...] = (
    ("ellipsoid", (-0.01, 0.05, 0.0), (0.27, 0.13, 0.14), 0.0),
    ("cone", _JOINTS["chest"], _JOINTS["skull"], 0.065, 0.055, 0.06),
    ("ellipsoid", _HEAD_CENTER, _HEAD_RADII, 0.04),
    ("cone", (0.36, 0.27, 0.0), _JOINTS["snout"], 0.05, 0.035, 0.03),
    ("cone", _JOINTS["tail_root"], _JOINTS["tail_mid"], 0.045, 0.035, 0.04),
    ("cone", _JOINTS["tail_mid"], _JOINTS["tail_end"], 0.035, 0.022, 0.03),
    *(prim for leg in _LEGS for prim in (
        ("cone", _JOINTS[_LEG_TOP[leg]], _JOINTS[f"knee_{leg}"], 0.055, 0.045, 0.06),
        ("cone", _JOINTS[f"knee_{leg}"], _JOINTS[f"ankle_{leg}"], 0.045, 0.038, 0.03),
        ("ellipsoid", _foot_center(leg), _FOOT_RADII, 0.03),
    )),
)
_FAR = 1e3  # value of the field where no primitive counts (outside)
_REACH = 0.14  # a primitive counts within this distance of its bounding box

#: Face counts of the named resolutions.
CRITTER_RESOLUTIONS: dict[str, int] = {"coarse": 3_000, "medium": 20_000, "fine": 100_000, "huge": 400_000}
_MIN_FACES, _MAX_FACES = 1_000, 1_000_000
#: Below about 1,640 faces the marching-cubes grid is coarser than the tail is thick: the tail loses its tip
#: (and the nose shortens), so the tail's handle region is empty; measured from 1,000 to 6,000 faces.
MIN_FACES_WHOLE = 2_000
#: Median distance of a mesh's vertices from the critter's surface (:func:`critter_field`) up to which it is taken
#: for a triangulation of the critter. Measured: 1e-16 for the critter's own meshes, 2e-4-1e-3 decimated to a quarter,
#: 2e-3 (95th percentile) subdivided; 0.089 for libigl's armadillo, which lies in the same frame.
_ON_CRITTER = 0.01
_FACES_H2 = 2.88  # measured: the cleaned critter mesh has about _FACES_H2 / h**2 faces
_BLOCK_EDGE = 0.06  # narrow-band blocks are at most this wide (unless one cell is wider)
_CLAMP = 0.25  # grid values are kept at least this many spacings from zero
_WELD = 1e-9  # vertices closer than this are merged
_SMOOTH_ITERS = 4
_GRAD_STEP = 1e-6


# --------------------------------------------------------------------------
# Implicit function
# --------------------------------------------------------------------------

def _round_cone(P: np.ndarray, a, b, ra: float, rb: float) -> np.ndarray:
    """Exact signed distance to the hull of spheres ``(a, ra)`` and ``(b, rb)``.

    Parameters
    ----------
    P : (..., 3) float ndarray
        Query points.
    a, b : (3,) array_like
        End centres.
    ra, rb : float
        End radii.

    Returns
    -------
    (...,) float ndarray
    """
    a, b = np.asarray(a, float), np.asarray(b, float)
    ba = b - a
    l2 = ba @ ba
    dr = ra - rb
    a2 = l2 - dr * dr
    pa = P - a
    y = pa @ ba
    z = y - l2
    x2 = np.sum((pa * l2 - y[..., None] * ba) ** 2, axis=-1)
    y2, z2 = y * y * l2, z * z * l2
    k = np.sign(dr) * dr * dr * x2
    side = (np.sqrt(x2 * a2 / l2) + y * dr) / l2 - ra
    d = np.where(np.sign(y) * a2 * y2 < k, np.sqrt(x2 + y2) / l2 - ra, side)
    return np.where(np.sign(z) * a2 * z2 > k, np.sqrt(x2 + z2) / l2 - rb, d)


def _ellipsoid(P: np.ndarray, c, r) -> np.ndarray:
    """Approximate signed distance to an axis-aligned ellipsoid (exact on its axes).

    Parameters
    ----------
    P : (..., 3) float ndarray
        Query points.
    c, r : (3,) array_like
        Centre and semi-axes.

    Returns
    -------
    (...,) float ndarray
    """
    r = np.asarray(r, float)
    q = (P - np.asarray(c, float)) / r
    k0 = np.linalg.norm(q, axis=-1)
    k1 = np.linalg.norm(q / r, axis=-1)
    return k0 * (k0 - 1.0) / k1


def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum of width ``k`` (plain minimum where ``|a - b| >= k``)."""
    if k == 0.0:
        return np.minimum(a, b)
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - 0.25 * k * h * h


def _distance(P: np.ndarray, prim: tuple) -> np.ndarray:
    """Signed distance of points ``P`` (..., 3) to one entry of :data:`_PRIMITIVES`."""
    if prim[0] == "ellipsoid":
        return _ellipsoid(P, prim[1], prim[2])
    return _round_cone(P, *prim[1:5])


def _reach_box(prim: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Box ``(lo, hi)``, each (3,), outside which a primitive is ignored.

    It is the primitive's bounding box grown by ``_REACH``. Outside it the
    primitive is more than ``_REACH`` away, over twice every blend width, so
    ignoring it keeps every sign and leaves the field on and just around the
    zero level as the full smooth union has it (a smooth minimum ignores a
    value more than its width above the other).
    """
    if prim[0] == "ellipsoid":
        c, r = np.asarray(prim[1]), np.asarray(prim[2])
        lo, hi = c - r, c + r
    else:
        a, b, ra, rb = np.asarray(prim[1]), np.asarray(prim[2]), prim[3], prim[4]
        lo, hi = np.minimum(a - ra, b - rb), np.maximum(a + ra, b + rb)
    return lo - _REACH, hi + _REACH


_BOXES = tuple(_reach_box(prim) for prim in _PRIMITIVES)


def critter_field(P: np.ndarray) -> np.ndarray:
    """The critter's implicit function: negative inside, zero on the surface.

    It is the smooth union of :data:`_PRIMITIVES`, each counted only inside
    its reach box; near the surface it is close to a signed distance (gradient
    norm about 1), farther out only its sign is meaningful.

    Parameters
    ----------
    P : (..., 3) float ndarray
        Query points.

    Returns
    -------
    (...,) float64 ndarray
    """
    P = np.asarray(P, float)
    f = np.full(P.shape[:-1], _FAR)
    for prim, (lo, hi) in zip(_PRIMITIVES, _BOXES):
        near = np.all((P >= lo) & (P <= hi), axis=-1)
        f[near] = _smin(f[near], _distance(P[near], prim), prim[-1])
    return f


def _field_and_gradient(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Field values (n,) and gradients (n, 3) at points ``P`` (n, 3).

    The gradient uses the four-point tetrahedral difference.
    """
    tet = np.array([[1, -1, -1], [-1, -1, 1], [-1, 1, -1], [1, 1, 1]], float)
    samples = critter_field(P[None] + _GRAD_STEP * tet[:, None])  # (4, n)
    return critter_field(P), np.einsum("kn,kd->nd", samples, tet) / (4.0 * _GRAD_STEP)


def _project(P: np.ndarray, f: np.ndarray, g: np.ndarray) -> np.ndarray:
    """One Newton step of ``P`` (n, 3) towards the zero level, given ``f`` (n,) and ``g`` (n, 3)."""
    return P - (f / np.maximum(np.sum(g * g, axis=1), 1e-12))[:, None] * g


def _critter_volume(h: float) -> tuple[np.ndarray, np.ndarray]:
    """Sample :func:`critter_field` on a grid of spacing ``h``, in a narrow band.

    The field is first sampled at the centres of blocks of ``b**3`` cells
    (``b`` up to 4, blocks at most ``_BLOCK_EDGE`` wide, well within the
    primitives' reach). A block whose centre value exceeds, in magnitude,
    1.5 times the block's half-diagonal plus a quarter blend width cannot
    hold the zero level (the field changes about as fast as a distance), so
    only the other blocks and their neighbours are sampled node by node; the
    remaining nodes get their block's sign times ``_FAR``. Every edge the zero
    level crosses thus has sampled ends. Sampled values are then kept at
    least ``_CLAMP * h`` away from zero, with their sign (zero counts as
    outside), so that no marching-cubes vertex lands on or next to a grid
    node, which is what makes slivers and zero-area triangles.

    Parameters
    ----------
    h : float
        Grid spacing.

    Returns
    -------
    volume : (nx, ny, nz) float32 ndarray
        Field values, indexed ``[ix, iy, iz]``, positive on the grid border.
    origin : (3,) float64 ndarray
        Position of node ``[0, 0, 0]``.
    """
    origin = np.min([lo for lo, _ in _BOXES], axis=0)
    shape = np.floor((np.max([hi for _, hi in _BOXES], axis=0) - origin) / h).astype(int) + 1
    b = int(np.clip(_BLOCK_EDGE / h, 1, 4))
    blocks = -(-shape // b)
    centres = origin + b * h * (np.stack(np.meshgrid(*map(np.arange, blocks), indexing="ij"), axis=-1) + 0.5)
    coarse = critter_field(centres)
    threshold = 1.5 * b * h * np.sqrt(3.0) / 2.0 + 0.25 * max(prim[-1] for prim in _PRIMITIVES)
    band = binary_dilation(np.abs(coarse) < threshold, structure=np.ones((3, 3, 3), bool))
    far = np.where(coarse < 0.0, -_FAR, _FAR).astype(np.float32)
    volume = np.ascontiguousarray(far.repeat(b, 0).repeat(b, 1).repeat(b, 2)[: shape[0], : shape[1], : shape[2]])
    offsets = np.stack(np.meshgrid(*[np.arange(b)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    nodes = (np.argwhere(band)[:, None] * b + offsets).reshape(-1, 3)
    nodes = nodes[np.all(nodes < shape, axis=1)]
    values = critter_field(origin + h * nodes)
    values = np.where(np.abs(values) < _CLAMP * h, np.where(values < 0.0, -_CLAMP * h, _CLAMP * h), values)
    volume[tuple(nodes.T)] = values
    return volume, origin


# --------------------------------------------------------------------------
# Mesh clean-up and relaxation
# --------------------------------------------------------------------------

def _weld(V: np.ndarray, F: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices that round to the same ``eps`` cell, keeping first-seen order.

    Parameters
    ----------
    V : (n, 3) float ndarray
    F : (m, 3) int ndarray
    eps : float
        Weld distance.

    Returns
    -------
    V : (k, 3) float64 ndarray
    F : (m, 3) int64 ndarray
        Faces with indices remapped to the welded vertices.
    """
    keys = np.round(V / eps).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)  # unique groups in order of first appearance
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return V[first[order]], rank[inverse.ravel()][F]


def _drop_bad_faces(F: np.ndarray) -> np.ndarray:
    """Remove faces (m, 3) with a repeated vertex and every copy of a repeated face."""
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 2] != F[:, 0])]
    _, inverse, counts = np.unique(np.sort(F, axis=1), axis=0, return_inverse=True, return_counts=True)
    return F[counts[inverse.ravel()] == 1]


def _largest_component(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keep the connected component with the most faces and drop unused vertices.

    Parameters
    ----------
    V : (n, 3) float ndarray
    F : (m, 3) int ndarray

    Returns
    -------
    V : (k, 3) float64 ndarray
    F : (l, 3) int64 ndarray
    """
    _, labels = connected_components(_adjacency(F, len(V)), directed=False)
    face_labels = labels[F[:, 0]]
    F = F[face_labels == np.argmax(np.bincount(face_labels))]
    used = np.unique(F)
    remap = np.full(len(V), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return V[used], remap[F]


def _adjacency(F: np.ndarray, n: int) -> sp.csr_matrix:
    """Symmetric 0/1 vertex adjacency (n, n) of faces ``F`` (m, 3)."""
    i = F[:, [0, 1, 2, 1, 2, 0]].ravel()
    j = F[:, [1, 2, 0, 0, 1, 2]].ravel()
    A = sp.csr_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    A.data[:] = 1.0
    return A


def _relax(V: np.ndarray, F: np.ndarray, iterations: int) -> np.ndarray:
    """Tangential Laplacian smoothing, each step projected back onto the zero level.

    Each step takes one Newton step onto the zero level, then moves every
    vertex to the centroid of its neighbours with the component along the
    surface normal (the normalised field gradient) removed; three Newton
    steps finish.

    Parameters
    ----------
    V : (n, 3) float64 ndarray
        Vertices near the zero level of :func:`critter_field`.
    F : (m, 3) int64 ndarray
    iterations : int

    Returns
    -------
    (n, 3) float64 ndarray
    """
    A = _adjacency(F, len(V))
    mean = sp.diags(1.0 / np.asarray(A.sum(axis=1)).ravel()) @ A
    for _ in range(iterations):
        f, g = _field_and_gradient(V)
        V = _project(V, f, g)
        n = g / np.linalg.norm(g, axis=1, keepdims=True)
        D = mean @ V - V
        V = V + D - np.sum(D * n, axis=1, keepdims=True) * n
    for _ in range(3):
        V = _project(V, *_field_and_gradient(V))
    return V


# --------------------------------------------------------------------------
# Critter
# --------------------------------------------------------------------------

def critter(resolution: str = "coarse", target_faces: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Mesh the four-legged critter: body, head on a neck, tail, four legs with feet.

    The mesh is closed, manifold, one component, genus 0 and oriented outward.
    All resolutions sample the same implicit surface (:func:`critter_field`).

    Parameters
    ----------
    resolution : {"coarse", "medium", "fine", "huge"}
        About 3K, 20K, 100K or 400K triangles (see :data:`CRITTER_RESOLUTIONS`).
    target_faces : int, optional
        Ask for about this many triangles instead (1,000 to 1,000,000; within
        a few percent). Overrides ``resolution``. Below :data:`MIN_FACES_WHOLE` the
        tail may lose its tip: fine for UV patches, not for the critter's handles.

    Raises
    ------
    OptionsError
        For an unknown resolution or a target outside the range.

    Returns
    -------
    V : (n, 3) float64 ndarray
    F : (m, 3) int64 ndarray
    """
    if target_faces is None:
        if resolution not in CRITTER_RESOLUTIONS:
            raise OptionsError(f"critter: unknown resolution {resolution!r}; valid resolutions are "
                               f"{', '.join(CRITTER_RESOLUTIONS)}")
        target_faces = CRITTER_RESOLUTIONS[resolution]
    if not isinstance(target_faces, (int, np.integer)) or not _MIN_FACES <= target_faces <= _MAX_FACES:
        raise OptionsError(f"critter: target_faces must be between {_MIN_FACES} and {_MAX_FACES}, "
                           f"got {target_faces!r}")
    h = float(np.sqrt(_FACES_H2 / target_faces))
    volume, origin = _critter_volume(h)
    V, F, _, _ = marching_cubes(volume, 0.0, spacing=(h, h, h))  # faces wound outward for inside < 0
    V, F = _weld(V.astype(np.float64) + origin, F.astype(np.int64), _WELD)
    V, F = _largest_component(V, _drop_bad_faces(F))
    return np.ascontiguousarray(_relax(V, F, _SMOOTH_ITERS)), np.ascontiguousarray(F)


def require_critter(V: np.ndarray, what: str) -> np.ndarray:
    """``V`` (n, 3) as float64 if it lies on the critter's surface, as any triangulation of it does.

    The critter's handles and skeleton are positions in its frame; on another mesh in the same frame they
    pick vertices wherever these happen to lie (libigl's armadillo got six "critter" handles).

    Raises
    ------
    MeshError
        ``"<what>: not the critter (...)"`` if the median of :func:`critter_field` over its vertices (10K of
        them at most; 12 ms) is above :data:`_ON_CRITTER`.
    """
    V = np.asarray(V, dtype=np.float64)
    off = float(np.median(np.abs(critter_field(V[:: max(1, len(V) // 10_000)])))) if len(V) else np.inf
    if not off <= _ON_CRITTER:
        where = "far" if off >= _FAR else f"a median {off:.3g}"  # the field is _FAR beyond every primitive's reach
        raise MeshError(f"{what}: not the critter (its vertices lie {where} from the critter's surface, a "
                        f"triangulation of it within {_ON_CRITTER})")
    return V


def critter_handle_regions(V: np.ndarray, radius: float = 0.1) -> dict[str, np.ndarray]:
    """Vertices of a critter mesh near each anchor of :data:`CRITTER_PARTS`.

    A vertex within ``radius`` of several anchors goes to the nearest, so the
    regions are disjoint.

    Parameters
    ----------
    V : (n, 3) float ndarray
        Vertices of a mesh from :func:`critter` (any resolution).
    radius : float
        Selection radius around each anchor.

    Returns
    -------
    dict of str to (k,) int64 ndarray
        Sorted vertex indices per part name, each non-empty.

    Raises
    ------
    MeshError
        If ``V`` is not on the critter's surface (:func:`require_critter`), or some anchor has no vertex
        within ``radius``.
    """
    V = require_critter(V, "critter_handle_regions")
    names = list(CRITTER_PARTS)
    anchors = np.array([CRITTER_PARTS[name] for name in names])
    dist = np.linalg.norm(V[:, None, :] - anchors[None], axis=2)  # (n, parts)
    nearest = np.argmin(dist, axis=1)
    inside = dist[np.arange(len(dist)), nearest] <= radius
    regions = {name: np.flatnonzero(inside & (nearest == i)).astype(np.int64) for i, name in enumerate(names)}
    empty = [name for name, idx in regions.items() if idx.size == 0]
    if empty:
        raise MeshError(f"critter_handle_regions: no vertex within {radius} of {', '.join(empty)}; is this the "
                        f"critter mesh, of at least {MIN_FACES_WHOLE:,} triangles (fewer lose the tail's tip)?")
    return regions


# --------------------------------------------------------------------------
# Disk patches, spheres
# --------------------------------------------------------------------------

#: Kinds of :func:`patch`.
PATCH_KINDS = ("bumpy", "cap", "saddle")
_PATCH_RADIUS = 0.5


def _ring_strip(inner: int, a: int, outer: int, b: int) -> np.ndarray:
    """Triangles (a + b, 3), or (b, 3) when ``a == 1``, joining two concentric rings.

    Ring vertices are consecutive indices in counter-clockwise order, both
    rings starting at angle 0. The strip merges the two rings' angular steps
    in order: an inner step makes ``(inner_i, outer_j, inner_i+1)``, an outer
    step ``(inner_i, outer_j, outer_j+1)``, both counter-clockwise.

    Parameters
    ----------
    inner, a : int
        First index and vertex count of the inner ring (``a == 1``: the centre).
    outer, b : int
        First index and vertex count of the outer ring.
    """
    steps_in = np.arange(1, a + 1) / a if a > 1 else np.empty(0)
    steps_out = np.arange(1, b + 1) / b
    is_out = np.repeat([False, True], [len(steps_in), b])
    is_out = is_out[np.argsort(np.concatenate([steps_in, steps_out]), kind="stable")]
    i = np.cumsum(~is_out) - ~is_out  # inner position before each step
    j = np.cumsum(is_out) - is_out
    third = np.where(is_out, outer + (j + 1) % b, inner + (i + 1) % a)
    return np.stack([inner + i % a, outer + j % b, third], axis=1)


def _disk(n_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Concentric-ring triangulation of the unit disk with about ``n_faces`` triangles.

    Ring ``r`` of ``R`` has ``6 r`` evenly spaced vertices at radius ``r / R``,
    which gives ``6 R**2`` nearly equilateral triangles, counter-clockwise in
    the plane.

    Returns
    -------
    P : (n, 2) float64 ndarray
        Planar vertex positions; the last ``6 R`` form the boundary.
    F : (6 R**2, 3) int64 ndarray
    """
    rings = max(1, int(round(np.sqrt(n_faces / 6.0))))
    counts = np.concatenate([[1], 6 * np.arange(1, rings + 1)])
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    ring = np.repeat(np.arange(rings + 1), counts)
    angle = 2.0 * np.pi * (np.arange(counts.sum()) - starts[ring]) / counts[ring]
    P = (ring / rings)[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    F = np.concatenate([_ring_strip(starts[r], counts[r], starts[r + 1], counts[r + 1]) for r in range(rings)])
    return P, F.astype(np.int64)


#: The most triangles :func:`patch` makes (10**12 ran out of memory).
MAX_PATCH_FACES = 4_000_000


def patch_problem(kind, n, seed) -> str | None:
    """What :func:`patch` would refuse in these arguments (checked before anything is built), or ``None``."""
    if kind not in PATCH_KINDS:
        return f"unknown kind {kind!r}; valid kinds are {', '.join(PATCH_KINDS)}"
    if not (isinstance(n, (int, np.integer)) and 1 <= n <= MAX_PATCH_FACES):
        return f"n must be a number of faces from 1 to {MAX_PATCH_FACES:,}, got {n!r}"
    if not (isinstance(seed, (int, np.integer)) and 0 <= seed < 2**64):  # numpy's seeds
        return f"seed must be an integer from 0 to 2**64 - 1, got {seed!r}"
    return None


def patch(kind: str = "bumpy", n: int = 2000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A disk-topology surface patch (one boundary loop) for UV experiments.

    The patch is a concentric-ring triangulation of a disk of radius 0.5 in
    the ``xz`` plane, lifted along ``+y``; faces are oriented so normals point
    up (``+y``).

    Parameters
    ----------
    kind : {"bumpy", "cap", "saddle"}
        ``"bumpy"``: a height field of eight random Gaussian bumps and dents;
        ``"cap"``: a spherical cap of half-angle 60 degrees;
        ``"saddle"``: the height field ``y = x**2 - z**2``.
    n : int
        About this many triangles: ``6 R**2`` for the nearest ring count
        ``R >= 1``.
    seed : int
        Seed of the bumps (``"bumpy"`` only).

    Returns
    -------
    V : (k, 3) float64 ndarray
    F : (m, 3) int64 ndarray
    """
    problem = patch_problem(kind, n, seed)
    if problem:
        raise OptionsError(f"patch: {problem}")
    P, F = _disk(n)
    if kind == "cap":
        half_angle = np.pi / 3.0
        rho = _PATCH_RADIUS / np.sin(half_angle)
        theta = half_angle * np.linalg.norm(P, axis=1)
        phi = np.arctan2(P[:, 1], P[:, 0])
        V = rho * np.stack([np.sin(theta) * np.cos(phi), np.cos(theta) - np.cos(half_angle),
                            -np.sin(theta) * np.sin(phi)], axis=1)
        return V, F
    x, z = _PATCH_RADIUS * P[:, 0], -_PATCH_RADIUS * P[:, 1]  # (u, v) -> (x, -z) keeps normals at +y
    if kind == "saddle":
        y = x * x - z * z
    else:
        rng = np.random.default_rng(seed)
        r, t = 0.7 * _PATCH_RADIUS * np.sqrt(rng.random(8)), 2.0 * np.pi * rng.random(8)
        amp = rng.choice([-1.0, 1.0], 8) * rng.uniform(0.04, 0.1, 8)
        width = rng.uniform(0.06, 0.14, 8)
        d2 = (x[:, None] - r * np.cos(t)) ** 2 + (z[:, None] - r * np.sin(t)) ** 2  # (k, 8)
        y = np.exp(-d2 / (2.0 * width**2)) @ amp
    return np.stack([x, y, z], axis=1), F


def sphere(subdivisions: int = 3, radius: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """An icosphere centred at the origin, oriented outward.

    Parameters
    ----------
    subdivisions : int
        Loop subdivisions of the icosahedron: ``20 * 4**subdivisions`` faces.
    radius : float

    Returns
    -------
    V : (10 * 4**subdivisions + 2, 3) float64 ndarray
    F : (20 * 4**subdivisions, 3) int64 ndarray
    """
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.array(mesh.vertices, dtype=np.float64), np.array(mesh.faces, dtype=np.int64)


def two_spheres(subdivisions: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Two disjoint icospheres of radius 0.25 centred at ``x = -0.3`` and ``x = +0.3``.

    A small two-component mesh for tests of multi-component support.

    Parameters
    ----------
    subdivisions : int
        Subdivisions of each sphere (see :func:`sphere`).

    Returns
    -------
    V : (2 k, 3) float64 ndarray
        The first ``k`` vertices are the ``-x`` sphere's.
    F : (2 m, 3) int64 ndarray
    """
    V, F = sphere(subdivisions, radius=0.25)
    offset = np.array([0.3, 0.0, 0.0])
    return np.concatenate([V - offset, V + offset]), np.concatenate([F, F + len(V)])


# --------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------

def mesh_file_type(path, uv: bool = False) -> str:
    """``"obj"`` or ``"ply"``: the format :func:`save_mesh` writes to ``path`` (its suffix), checked before any work.

    Raises
    ------
    MeshError
        A folder, another suffix, or a ``.ply`` for a mesh with texture coordinates (``uv``).
    """
    if Path(path).is_dir():  # "predict --out results/" said "cannot write this mesh format"
        raise MeshError(f"{path}: is a folder; give a file name ending in {'.obj' if uv else '.obj or .ply'}")
    file_type = Path(path).suffix.lower().lstrip(".")
    if file_type not in ("obj", "ply"):
        raise MeshError(f"{path}: cannot write this mesh format; use .obj or .ply")
    if uv and file_type == "ply":
        raise MeshError(f"{path}: UV coordinates are written to .obj files, not .ply")
    return file_type


def save_mesh(path: str | os.PathLike, V: np.ndarray, F: np.ndarray, UV: np.ndarray | None = None) -> None:
    """Write a triangle mesh to an ``.obj`` or ``.ply`` file, atomically.

    Vertices and faces are written as given (no merging or reordering), every coordinate exactly:
    PLY as binary little-endian doubles, OBJ with each number's shortest exact decimal form. Both
    are written here, deliberately not with trimesh's exporters: its OBJ rounds to 8 decimals (a mesh
    1e-8 across came back as zero-area faces, a millimetre part in metres kept 5 digits) and its PLY
    stores float32.

    Parameters
    ----------
    path : path-like
        Destination; its suffix picks the format.
    V : (n, 3) float ndarray
    F : (m, 3) int ndarray
    UV : (n, 2) or (m, 3, 2) float ndarray, optional
        Texture coordinates per vertex (``f a/a b/b c/c``) or per face corner, seams included, written as the
        ``vt`` of an ``.obj``: per corner, one ``vt`` line for each distinct value in order of first use (spot.obj's
        3,225 came back as 17,568, one per corner).

    Raises
    ------
    MeshError
        If the suffix is neither ``.obj`` nor ``.ply``, or UV coordinates are to go to a ``.ply``.
    """
    file_type = mesh_file_type(path, UV is not None)
    V, F = np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64)
    if file_type == "ply":
        header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(V)}\nproperty double x\n"
                  f"property double y\nproperty double z\nelement face {len(F)}\n"
                  "property list uchar int vertex_indices\nend_header\n")
        faces = np.empty(len(F), dtype=[("n", "u1"), ("vertex_indices", "<i4", (3,))])
        faces["n"], faces["vertex_indices"] = 3, F
        write_bytes_atomic(path, header.encode("ascii") + V.astype("<f8").tobytes() + faces.tobytes())
        return
    rows = [f"v {x!r} {y!r} {z!r}" for x, y, z in V.tolist()]
    if UV is None:
        rows += [f"f {a} {b} {c}" for a, b, c in (F + 1).tolist()]
    else:  # trimesh's OBJ export of texture coordinates names a material file it does not write
        UV = np.asarray(UV, dtype=np.float64)
        if UV.ndim == 3:
            UV, T = merge_equal_vertices(UV.reshape(-1, 2), np.arange(3 * len(F)).reshape(-1, 3))
            T = T + 1
        else:
            T = F + 1
        rows += [f"vt {u!r} {v!r}" for u, v in UV.tolist()]
        rows += [f"f {a}/{ta} {b}/{tb} {c}/{tc}" for (a, b, c), (ta, tb, tc) in zip((F + 1).tolist(), T.tolist())]
    with atomic_path(path) as tmp:
        Path(tmp).write_text("\n".join(rows) + "\n")
