"""Evaluation metrics: Table 2 (L2-V, L2-J, L2-N) and Table 1 (distortion, flips).

Definitions (the paper leaves some choices open; these are ours, stated once):

* **L2-V** = 100 · mean over vertices of ``‖Φ̂_j − Ψ̂_j‖`` where each map is
  centered at its own lumped-mass centroid (translation is undetermined; per
  connected component, whose placement the Poisson solve leaves open too) and
  both are divided by :func:`unit_radius` of the ground truth, the largest
  distance of its vertices from its centroid, of the whole mesh ("normalized to
  the unit sphere"; one common scale, so a wrongly scaled prediction is not forgiven).
* **L2-J** = 10 · area-weighted mean over triangles of ``‖J_i(Φ) − J_i(Ψ)‖_F``, the
  jacobians of the solved map against the ground truth's (not the network's ``R_i``:
  see :func:`njf.evaluate.map_metrics`).
* **L2-N** = area-weighted mean angle in degrees between predicted and ground-truth face normals; a
  triangle that either map collapses to a segment or a point has no normal and counts as 90°, the mean
  angle to a random direction (it made the whole number NaN).
* **distortion** = ``max(σ1, 1/σ2)`` of each triangle's jacobian (σ1 ≥ σ2).
* **inverted**: 2D maps, ``det J_i < 0`` in the oriented frame. 3D maps: a
  triangle whose normal agrees with its edge neighbours' on the source but
  opposes them after the map (it folded over). A surface turned or mirrored
  as a whole is locally a rotation of every triangle, so comparing with the
  source's normals directly would count rotations as flips; the neighbour
  test is invariant to rotations (and reflections) of the whole map.
"""
from __future__ import annotations

import numpy as np

from .operators import scaled_face_normals


def centered(X: np.ndarray, masses: np.ndarray, components: np.ndarray | None) -> np.ndarray:
    comp = np.zeros(len(X), dtype=np.int64) if components is None else components
    tot = np.bincount(comp, weights=masses)
    mean = np.stack([np.bincount(comp, weights=masses * X[:, c]) for c in range(X.shape[1])], axis=1) / tot[:, None]
    return X - mean[comp]


def unit_radius(X_gt: np.ndarray, masses: np.ndarray) -> float:
    """The scale that takes the ground truth ``X_gt (n, d)`` to the unit sphere: its vertices' largest distance
    from its lumped-mass centroid, over the whole mesh.

    Of the whole mesh, not of each component's own centering: on two unit spheres the latter is one sphere's
    radius, and the same error read 2.2x larger than against the pair's.
    """
    return float(np.linalg.norm(centered(X_gt, masses, None), axis=1).max())


def l2_v(X: np.ndarray, X_gt: np.ndarray, masses: np.ndarray, components: np.ndarray | None = None) -> float:
    """L2-V (×100) of one prediction ``X (n, d)`` against ``X_gt (n, d)``, each centered per component of
    ``components`` ``(n,)`` (one component if ``None``), divided by :func:`unit_radius`."""
    A, B = centered(X, masses, components), centered(X_gt, masses, components)
    return float(100.0 * np.linalg.norm(A - B, axis=1).mean() / unit_radius(X_gt, masses))


def l2_j(R: np.ndarray, J_gt: np.ndarray, areas: np.ndarray) -> float:
    """L2-J (×10) of one map's jacobians ``(m, d, k)`` in the same frames (``areas (m,)``).

    Raises
    ------
    ValueError
        ``R`` and ``J_gt`` are not both ``(m, d, k)`` with ``m = len(areas)`` (a batch would mix its samples'
        rows: average per-sample values instead).
    """
    if np.ndim(R) != 3 or np.shape(R) != np.shape(J_gt) or len(R) != len(areas):
        raise ValueError(f"l2_j takes one map's jacobians, (m, d, k) with m = {len(areas)} and the ground truth's "
                         f"shape, got {np.shape(R)} and {np.shape(J_gt)}")
    err = np.linalg.norm((R - J_gt).reshape(len(areas), -1), axis=1)
    return float(10.0 * (areas * err).sum() / areas.sum())


def l2_n(F: np.ndarray, X: np.ndarray, X_gt: np.ndarray, areas: np.ndarray) -> float:
    """L2-N: area-weighted mean angle (degrees) between face normals of ``X`` and ``X_gt`` ``(n, 3)``; a
    triangle without a normal in either map (collapsed) counts as 90°."""
    a, b = scaled_face_normals(X, F), scaled_face_normals(X_gt, F)
    size = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
    cos = np.divide(np.einsum("ij,ij->i", a, b), size, out=np.zeros(len(F)), where=size > 0)
    return float(np.degrees((areas * np.arccos(np.clip(cos, -1.0, 1.0))).sum() / areas.sum()))


def singular_values(J: np.ndarray) -> np.ndarray:
    """Singular values ``(m, 2)`` (descending) of jacobians ``(m, d, 2)``."""
    return np.linalg.svd(J, compute_uv=False)


def distortion(J: np.ndarray) -> np.ndarray:
    """Per-triangle distortion ``max(σ1, 1/σ2)`` ``(m,)`` of jacobians ``(m, d, 2)`` (inf if σ2 = 0)."""
    s = singular_values(J)
    with np.errstate(divide="ignore"):
        return np.maximum(s[:, 0], 1.0 / s[:, 1])


#: ``|det J| / ‖J‖_F²`` below which a 2D map's triangle counts as collapsed, not flipped (1 for a rotation; a
#: triangle flattened to a segment in double precision leaves about 1e-16).
COLLAPSED = 1e-12


def inverted_2d(J: np.ndarray) -> np.ndarray:
    """Boolean ``(m,)``: UV jacobians ``(m, 2, 2)`` (in oriented frames) with negative determinant.

    A triangle the map collapses is not flipped: its determinant is rounding noise about 0 (``|det J|`` within
    :data:`COLLAPSED` of ``‖J‖_F²``), which counted half of a texture atlas's zero-area triangles as flips.
    """
    return np.linalg.det(J) < -COLLAPSED * np.einsum("mij,mij->m", J, J)


def _agrees_with_neighbours(F: np.ndarray, X: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """Sign test ``n_i · Σ_neighbours N_j > 0`` per face (``N_j``: area-weighted normals)."""
    N = scaled_face_normals(X, F)
    around = np.zeros_like(N)
    np.add.at(around, pairs[:, 0], N[pairs[:, 1]])
    return np.einsum("ij,ij->i", N, around) > 0


def edge_neighbour_pairs(F: np.ndarray) -> np.ndarray:
    """Ordered pairs ``(i, j)`` ``(p, 2)`` of distinct faces sharing an undirected edge."""
    m = len(F)
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    face = np.tile(np.arange(m), 3)
    order = np.lexsort((e[:, 1], e[:, 0]))
    e, face = e[order], face[order]
    same = (e[1:] == e[:-1]).all(axis=1)
    a, b = face[:-1][same], face[1:][same]  # consecutive faces on one edge (chains cover non-manifold fans)
    return np.concatenate([np.stack([a, b], 1), np.stack([b, a], 1)])


def inverted_3d(F: np.ndarray, X: np.ndarray, source: np.ndarray) -> np.ndarray:
    """Boolean ``(m,)``: faces that agree with their neighbours on ``source`` but fold over in ``X``.

    Parameters
    ----------
    F : (m, 3) int
    X : (n, 3) float
        The deformed vertices.
    source : (n, 3) float
        The rest shape.
    """
    pairs = edge_neighbour_pairs(F)
    return _agrees_with_neighbours(F, source, pairs) & ~_agrees_with_neighbours(F, X, pairs)


def distortion_stats(J: np.ndarray, threshold: float = 10.0, inverted: np.ndarray | None = None) -> dict:
    """Table 1 numbers of one map: triangles with distortion above ``threshold`` and inverted ones.

    Parameters
    ----------
    J : (m, d, 2) jacobians
    threshold : float
    inverted : (m,) bool, optional
        Defaults to :func:`inverted_2d` for ``d = 2``.
    """
    if inverted is None:
        inverted = inverted_2d(J) if J.shape[1] == 2 else np.zeros(len(J), dtype=bool)
    d = distortion(J)
    return {"distortion_gt": int((d > threshold).sum()), "flips": int(inverted.sum()),
            "distortion_max": float(d.max())}
