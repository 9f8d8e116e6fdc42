"""Evaluation metrics: Table 2 (L2-V, L2-J, L2-N) and Table 1 (distortion, flips).

Definitions (the paper leaves some choices open; these are ours, stated once):

* **L2-V** = 100 · mean over vertices of ``‖Φ̂_j − Ψ̂_j‖`` where each map is
  centered at its own lumped-mass centroid (translation is undetermined) and
  both are divided by the ground truth's bounding-sphere radius about that
  centroid ("normalized to the unit sphere"; one common scale, so a wrongly
  scaled prediction is not forgiven).
* **L2-J** = 10 · area-weighted mean over triangles of ``‖R_i − J_i‖_F``.
* **L2-N** = area-weighted mean angle in degrees between predicted and ground-truth face normals.
* **distortion** = ``max(σ1, 1/σ2)`` of each triangle's jacobian (σ1 ≥ σ2).
* **inverted**: 2D maps, ``det J_i < 0`` in the oriented frame; 3D maps, the
  deformed face normal points against the reference's (the source by default;
  pass the ground truth for deformations that turn triangles by > 90°).
"""
from __future__ import annotations

import numpy as np

from .operators import face_normals


def _centered(X: np.ndarray, masses: np.ndarray, components: np.ndarray | None) -> np.ndarray:
    comp = np.zeros(len(X), dtype=np.int64) if components is None else components
    tot = np.bincount(comp, weights=masses)
    mean = np.stack([np.bincount(comp, weights=masses * X[:, c]) for c in range(X.shape[1])], axis=1) / tot[:, None]
    return X - mean[comp]


def l2_v(X: np.ndarray, X_gt: np.ndarray, masses: np.ndarray, components: np.ndarray | None = None) -> float:
    """L2-V (×100) of one prediction ``X (n, d)`` against ``X_gt (n, d)``."""
    A, B = _centered(X, masses, components), _centered(X_gt, masses, components)
    radius = np.linalg.norm(B, axis=1).max()
    return float(100.0 * np.linalg.norm(A - B, axis=1).mean() / radius)


def l2_j(R: np.ndarray, J_gt: np.ndarray, areas: np.ndarray) -> float:
    """L2-J (×10) of jacobians ``(m, d, k)`` in the same frames."""
    err = np.linalg.norm((R - J_gt).reshape(len(areas), -1), axis=1)
    return float(10.0 * (areas * err).sum() / areas.sum())


def l2_n(F: np.ndarray, X: np.ndarray, X_gt: np.ndarray, areas: np.ndarray) -> float:
    """L2-N: area-weighted mean angle (degrees) between face normals of ``X`` and ``X_gt`` ``(n, 3)``."""
    cos = np.einsum("ij,ij->i", face_normals(X, F), face_normals(X_gt, F))
    return float(np.degrees((areas * np.arccos(np.clip(cos, -1.0, 1.0))).sum() / areas.sum()))


def singular_values(J: np.ndarray) -> np.ndarray:
    """Singular values ``(m, 2)`` (descending) of jacobians ``(m, d, 2)``."""
    return np.linalg.svd(J, compute_uv=False)


def distortion(J: np.ndarray) -> np.ndarray:
    """Per-triangle distortion ``max(σ1, 1/σ2)`` ``(m,)`` of jacobians ``(m, d, 2)`` (inf if σ2 = 0)."""
    s = singular_values(J)
    with np.errstate(divide="ignore"):
        return np.maximum(s[:, 0], 1.0 / s[:, 1])


def inverted_2d(J: np.ndarray) -> np.ndarray:
    """Boolean ``(m,)``: UV jacobians ``(m, 2, 2)`` (in oriented frames) with negative determinant."""
    return np.linalg.det(J) < 0


def inverted_3d(F: np.ndarray, X: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Boolean ``(m,)``: faces of ``X (n, 3)`` whose normal opposes that of ``reference (n, 3)``."""
    return np.einsum("ij,ij->i", face_normals(X, F), face_normals(reference, F)) < 0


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
