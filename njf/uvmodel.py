"""UV models (§4.1): a PointNet code of a disk patch drives the jacobian MLP, and the Poisson solve gives its UV map.

A ``uv`` data set (:mod:`njf.dataset`) holds, per sample, a patch moved onto the
``xy`` plane (:func:`njf.uvdata.align_to_plane`), its SLIM map aligned to the
projection by 2D Procrustes, and PointNet input points sampled on the patch.

As in the paper (§4.1), "we treat the output as 2-dimensional and ignore the
output z-coordinate": the network and the Poisson solve are those of a
deformation model, the loss and every number see only the first two
coordinates of the solve (:func:`uv_of`) and of the jacobians.

Scale: patches come in every size (0.1-0.3 of their source's diagonal, in its
units), and the centroid positions the network sees scale with them. Every patch
is therefore scaled to a unit bounding-box diagonal before it is prepared
(:func:`unit_scale`), its SLIM target and PointNet points with it
(:func:`scale_points`), and predictions are scaled back. The wave-kernel
signatures need no scaling: they are computed with masses normalized to unit
area (:mod:`njf.features`). Flips, distortion, L2-V (relative to the ground
truth's radius) and L2-J do not change under this scaling.

Numbers (:func:`evaluate_uv`; Table 1 of the paper):

* ``L2-V``, ``L2-J``: of the predicted ``(u, v)`` against SLIM's, as for deformations
  (:mod:`njf.metrics`, translation removed);
* ``flips_avg``: inverted triangles (negative jacobian determinant in the oriented
  triangle frames) per patch; ``flips_pct``: percentage of patches with at least one;
* ``distortion_gt10_avg``, ``distortion_gt10_median``: triangles with ``max(σ1, 1/σ2) > 10`` per patch,
  mean and median over the patches (Table 1's "D>10" and "med. D>10");
* the same for SLIM itself (``ground_truth``: zero flips by construction, samples
  with flips are dropped by the generator) and for the plain projection of the
  patch onto its plane (``no_deformation``).
"""
from __future__ import annotations

import time

import numpy as np
import torch

from .errors import ModelFileError, NJFError
from .features import FeatureOptions, sample_surface, vertex_wks
from .inference import outside_compilation
from .metrics import distortion_stats, l2_j, l2_v
from .model import NJF
from .operators import bbox_diagonal
from .options import options_from_dict
from .preprocess import PreparedMesh
from .uvdata import align_to_plane, disk_problems

DISTORTION_THRESHOLD = 10.0


def uv_of(X: np.ndarray) -> np.ndarray:
    """The UV map ``(n, 2)`` of a predicted ``(n, 3)`` map: its first two coordinates."""
    return np.ascontiguousarray(X[:, :2])


def unit_scale(V: np.ndarray) -> float:
    """The factor that gives a patch ``V (n, 3)`` a bounding-box diagonal of 1."""
    return 1.0 / bbox_diagonal(V)


def scale_points(points: np.ndarray, scale: float) -> np.ndarray:
    """PointNet points ``(P, 6 + w)`` of a patch scaled by ``scale``: positions times it; normals and
    wave-kernel signatures (unit-area normalized) are scale invariant."""
    out = np.array(points, dtype=np.float32, copy=True)
    out[:, :3] *= scale
    return out


def is_uv_model(description: dict) -> bool:
    """Whether a model file's description is that of a UV model (a PointNet code)."""
    return (description.get("z") or {}).get("kind") == "pointnet"


def uv_metrics(mesh: PreparedMesh, UV: np.ndarray, UV_gt: np.ndarray | None = None) -> dict:
    """Numbers of one UV map on ``mesh`` (a patch on the ``xy`` plane).

    Parameters
    ----------
    mesh : PreparedMesh
    UV : (n, 2) float
    UV_gt : (n, 2) float, optional
        The reference map; without it only the Table 1 numbers are computed.

    Returns
    -------
    dict
        ``flips``, ``flipped`` (0 or 1), ``distortion_gt10``, ``distortion_max`` and, with
        ``UV_gt``, ``L2-V`` and ``L2-J``.
    """
    J = mesh.solver.jacobians(UV)
    stats = distortion_stats(J, DISTORTION_THRESHOLD)
    out = {"flips": stats["flips"], "flipped": float(stats["flips"] > 0), "distortion_gt10": stats["distortion_gt"],
           "distortion_max": stats["distortion_max"]}
    if UV_gt is not None:
        out["L2-V"] = l2_v(UV, UV_gt, mesh.ops.masses)
        out["L2-J"] = l2_j(J, mesh.solver.jacobians(UV_gt), mesh.ops.areas)
    return out


class UVPredictor:
    """A UV model applied to one disk patch: prepare once, then :meth:`predict`.

    Parameters
    ----------
    model : NJF
        With a PointNet encoder (:func:`njf.checkpoint.load_model` of a UV model).
    description : dict
        Its description.
    V : (n, 3) float
    F : (m, 3) int
        The patch, anywhere in space: it is moved onto its least-squares plane first
        (:func:`njf.uvdata.align_to_plane`), as the training patches were.
    align : bool
        ``False``: the patch is on its plane already (a data set's sample); use it as it is.
    seed : int
        Seeds the PointNet sample points (fixed, so a patch's code is reproducible).
    points : (P, 6 + wks_dim) float32, optional
        The PointNet input itself instead (a data set's sample: what training saw).
    progress : callable(str), optional
        Called with each preprocessing stage's name.
    name : str
        What errors call the mesh (its file).

    Attributes
    ----------
    mesh : PreparedMesh
        The patch on the ``xy`` plane, scaled by ``scale``.
    rotation : (3, 3) float64
    translation : (3,) float64
        The rigid map from ``V`` to its plane (identity when not ``align``).
    scale : float
        :func:`unit_scale` of the patch: ``mesh.ops.V = scale * (V @ rotation.T + translation)``.
    points : (P, 6 + wks_dim) float32
    timings : dict of str to float
        Seconds of the last :meth:`predict`.

    Raises
    ------
    NJFError
        The mesh is not a topological disk (:func:`njf.uvdata.disk_problems`), or the model is no UV model.
    """

    def __init__(self, model: NJF, description: dict, V: np.ndarray, F: np.ndarray, align: bool = True,
                 seed: int = 0, points: np.ndarray | None = None, progress=None, name: str = "the patch"):
        from .evaluate import prepare_for

        if not is_uv_model(description) or model.encoder is None:
            raise ModelFileError(f"this model's code is {(description.get('z') or {}).get('kind')!r}, not a UV "
                                 f"model's PointNet code")
        spec = description["z"]
        V, F = np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64)
        problems = disk_problems(F, len(V))
        if problems:  # a closed or holed surface has no flat map without folds; the model saw disks only
            raise NJFError(f"{name}: a UV model maps disk-like patches, this mesh has {', '.join(problems)}")
        Va, self.rotation, self.translation = align_to_plane(V, F) if align else (V, np.eye(3), np.zeros(3))
        self.scale = unit_scale(Va)
        self.model, self.mesh = model, prepare_for(description, self.scale * Va, F, progress)
        if points is not None:
            points = scale_points(points, self.scale)
        else:
            point_features = options_from_dict(FeatureOptions, spec["features"], "model code features")
            wks = self.mesh.wks if point_features == self.mesh.options else vertex_wks(self.mesh.ops, point_features)
            points = sample_surface(self.mesh.ops, wks, int(spec["points"]), np.random.default_rng(seed))
        self.points = np.asarray(points, dtype=np.float32)
        if self.points.ndim != 2 or self.points.shape[1] != model.encoder.in_dim:
            raise ModelFileError(f"the model's PointNet takes {model.encoder.in_dim} numbers per point, got points "
                                 f"of shape {self.points.shape}")
        self.timings: dict[str, float] = {}

    def predict(self) -> np.ndarray:
        """The predicted UV map ``(n, 2)`` float64 of the patch (in its plane's coordinates and the patch's
        units, centered)."""
        t = time.perf_counter()
        with torch.no_grad(), outside_compilation():
            X, _ = self.model(self.mesh, torch.as_tensor(self.points)[None])
        self.timings = {"total": time.perf_counter() - t}
        return uv_of(X[0].double().numpy()) / self.scale


def evaluate_uv(model: NJF, description: dict, dataset, indices, progress: bool = False) -> dict:
    """Evaluate a UV model on samples of a ``uv`` data set (see the module docstring).

    Parameters
    ----------
    model, description
        From :func:`njf.checkpoint.load_model`.
    dataset : njf.dataset.Dataset
        Of kind ``uv``.
    indices : sequence of int
    progress : bool

    Returns
    -------
    dict
        ``L2-V``, ``L2-J``, ``flips_avg``, ``flips_pct``, ``distortion_gt10_avg``, ``distortion_gt10_median``, ``hz`` and
        ``ms_per_frame`` (network and solve of a prepared patch), ``samples``, ``faces`` (mean per
        patch), ``ground_truth`` and ``no_deformation`` (the same numbers for SLIM and for the
        projection onto the plane) and ``per_sample``.
    """
    from tqdm import tqdm

    if len(indices) == 0:
        raise NJFError("nothing to evaluate: the split holds no samples")
    if dataset.kind != "uv":
        raise NJFError(f"{dataset.path}: a UV model is evaluated on a 'uv' data set, not {dataset.kind!r}")
    per_sample, truth, flat, seconds, faces = [], [], [], 0.0, []
    for k in tqdm(indices, desc="evaluating", disable=not progress, leave=False):
        s = dataset.sample(k)
        with dataset.patch_of(k):
            predictor = UVPredictor(model, description, s["V"], s["F"], align=False, points=s["points"])
        mesh = predictor.mesh
        predictor.predict()  # warm-up: first-call allocations stay out of the timing
        t = time.perf_counter()
        UV = predictor.predict()
        seconds += time.perf_counter() - t
        c = predictor.scale  # the numbers do not depend on it; the prepared patch is scaled
        per_sample.append({"index": int(k), **uv_metrics(mesh, c * UV, c * s["UV"])})
        truth.append(uv_metrics(mesh, c * s["UV"], c * s["UV"]))
        flat.append(uv_metrics(mesh, c * s["V"][:, :2], c * s["UV"]))
        faces.append(len(s["F"]))
    return {**_summary(per_sample), "hz": len(indices) / seconds, "ms_per_frame": 1000.0 * seconds / len(indices),
            "samples": len(indices), "faces": float(np.mean(faces)), "ground_truth": _summary(truth),
            "no_deformation": _summary(flat), "per_sample": per_sample}


def _summary(rows: list[dict]) -> dict:
    return {"L2-V": float(np.mean([r["L2-V"] for r in rows])), "L2-J": float(np.mean([r["L2-J"] for r in rows])),
            "flips_avg": float(np.mean([r["flips"] for r in rows])),
            "flips_pct": 100.0 * float(np.mean([r["flipped"] for r in rows])),
            "distortion_gt10_avg": float(np.mean([r["distortion_gt10"] for r in rows])),
            "distortion_gt10_median": float(np.median([r["distortion_gt10"] for r in rows]))}
