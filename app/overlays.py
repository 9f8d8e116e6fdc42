"""Per-face and per-vertex diagnostics drawn on the prediction, each with a fixed colormap range.

Every number is computed by :mod:`njf.metrics`, so what the viewer shows is what
``eval`` reports:

* ``distortion``: ``max(σ1, 1/σ2)`` of the predicted *map*'s jacobians
  (:func:`njf.metrics.distortion` of ``solver.jacobians(X)``), range ``[1, threshold]``:
  every triangle above the threshold has the top colour and is counted;
* ``inverted``: 3D fold-overs against the rest shape (:func:`njf.metrics.inverted_3d`), 0/1;
* ``jacobian error`` (needs the ground truth): ``‖J_i − J_i(gt)‖_F`` per triangle, ``J_i`` the
  jacobians of the predicted map (after the Poisson solve, as ``eval`` measures every method,
  the global-MLP baseline too), ``J_i(gt)`` those of the ARAP map; their area-weighted mean
  ×10 is :func:`njf.metrics.l2_j`, ``eval``'s L2-J;
* ``vertex error`` (needs the ground truth): per vertex ``100 ‖Φ̂_j − Ψ̂_j‖ / r`` after centering
  both maps at their mass centroids (per connected component), ``r`` the ground truth's
  :func:`njf.metrics.unit_radius`; their mean is :func:`njf.metrics.l2_v`.

Ranges are fixed (not fitted to the data) so colours compare across frames.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from njf import metrics
from njf.preprocess import PreparedMesh

#: Overlay names, in the order the interface lists them.
OVERLAYS = ("distortion", "inverted", "jacobian error", "vertex error")
#: The overlays that compare with the ground truth.
NEEDS_GROUND_TRUTH = ("jacobian error", "vertex error")
JACOBIAN_ERROR_RANGE = (0.0, 0.5)
VERTEX_ERROR_RANGE = (0.0, 5.0)
#: The overlays' colormap: the file in shaders/ that :func:`app.shaders.load` registers and the figure
#: colorbars read, so the viewer, the renders and the colorbars agree.
CMAP = "njf-reds"


@dataclass(frozen=True, eq=False)
class Overlay:
    """One diagnostic ready to draw.

    Attributes
    ----------
    name : str
    values : (m,) or (n,) float64
    defined_on : {"faces", "vertices"}
    vminmax : (float, float)
        Fixed colormap range.
    cmap : str
        Polyscope colormap name.
    summary : str
        One line for the interface (counts, the metric's value).
    """

    name: str
    values: np.ndarray
    defined_on: str
    vminmax: tuple[float, float]
    cmap: str
    summary: str


def distortion(mesh: PreparedMesh, X: np.ndarray, threshold: float) -> Overlay:
    """Distortion of the map ``X`` (n, 3), colours fixed on ``[1, threshold]``."""
    d = metrics.distortion(mesh.solver.jacobians(X))
    above = int((d > threshold).sum())
    return Overlay("distortion", d, "faces", (1.0, float(threshold)), CMAP,
                   f"{above} triangles above {threshold:g} (max {d.max():.3g})")


def inverted(mesh: PreparedMesh, X: np.ndarray) -> Overlay:
    """Fold-overs of ``X`` against the rest shape, 1 for a folded triangle."""
    flips = metrics.inverted_3d(mesh.F, X, mesh.V)
    return Overlay("inverted", flips.astype(np.float64), "faces", (0.0, 1.0), CMAP,
                   f"{int(flips.sum())} inverted triangles ({100.0 * flips.mean():.2f}%)")


def jacobian_error(mesh: PreparedMesh, X: np.ndarray, X_gt: np.ndarray) -> Overlay:
    """``‖J_i − J_i(gt)‖_F`` of the map ``X``'s jacobians against the ground truth's ``X_gt`` (n, 3).

    Deliberately the solved map's jacobians, not the network's ``R_i = P_i B_i``: labelled L2-J, it showed
    0.81 where ``eval`` reported 0.67 for the same pose (measured on the shipped pose model).
    """
    J, J_gt = mesh.solver.jacobians(X), mesh.solver.jacobians(X_gt)
    err = np.linalg.norm((J - J_gt).reshape(len(J), -1), axis=1)
    return Overlay("jacobian error", err, "faces", JACOBIAN_ERROR_RANGE, CMAP,
                   f"L2-J {metrics.l2_j(J, J_gt, mesh.ops.areas):.4g} (10 x the area-weighted mean |J - J_gt|; "
                   f"max {err.max():.3g})")


def vertex_error(mesh: PreparedMesh, X: np.ndarray, X_gt: np.ndarray) -> Overlay:
    """Per-vertex error of ``X`` against ``X_gt`` (n, 3) in percent of the ground truth's radius."""
    ops = mesh.ops
    labels = ops.components if ops.n_components > 1 else None
    # njf.metrics' own centering and scale, so the mean is L2-V (metrics.l2_v would center both maps again).
    A, B = (metrics.centered(Y, ops.masses, labels) for Y in (X, X_gt))
    err = 100.0 * np.linalg.norm(A - B, axis=1) / metrics.unit_radius(X_gt, ops.masses)
    return Overlay("vertex error", err, "vertices", VERTEX_ERROR_RANGE, CMAP,
                   f"L2-V {err.mean():.4g} (max {err.max():.3g}%)")


def value_at(overlay: Overlay, F: np.ndarray, face: int, bary: np.ndarray) -> str:
    """What ``overlay`` shows at a clicked point of face ``face`` (barycentric ``bary`` (3,)), for the panel:
    ``"face 12: distortion 1.23"``, or for a per-vertex overlay the value at the face's nearest corner,
    ``"vertex 7: vertex error 0.5"``. ``F`` (m, 3) are the mesh's faces."""
    if overlay.defined_on == "faces":
        return f"face {face}: {overlay.name} {overlay.values[face]:.4g}"
    vertex = int(F[face][int(np.argmax(bary))])
    return f"vertex {vertex}: {overlay.name} {overlay.values[vertex]:.4g}"
