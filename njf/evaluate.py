"""``eval`` and ``predict``: Table 1-2 numbers of a trained model, and maps from named handles or pose values.

Per-sample numbers (definitions in :mod:`njf.metrics`), averaged over the samples:

* ``L2-V``, ``L2-N``: of the predicted vertex positions against the ground truth;
* ``L2-J``: the jacobians of the predicted *map* (``solver.jacobians(X_pred)``, what
  the user sees after the Poisson solve) against those of the ground truth. Table 2
  reports L2-J for methods that predict no jacobians at all, so it is a property
  of the map, not of the network's raw ``R_i``;
* ``flips``: 3D fold-overs, :func:`njf.metrics.inverted_3d` against the source;
  ``flips_pct`` = 100 · flips / triangles;
* ``distortion_gt10``: triangles of the predicted map with ``max(σ1, 1/σ2) > 10``.

The same numbers for "no deformation" (predicting the rest shape) are reported
beside them as a reference. Inference speed (``hz``) is measured on the live
path, :class:`njf.inference.Predictor`, one code at a time after one warm-up call
(the global-MLP baseline, which the live path does not take, runs ``NJF.forward``).

Another triangulation of the training surface (``eval --mesh``, §4.5): each of
its vertices is projected to the closest point of the training source (libigl
``point_mesh_squared_distance``); its ground-truth position is the barycentric
interpolation, at that point, of the source's ground-truth positions, and its
handle region is that of the closest point's nearest corner (handle regions
follow the same rule in ``predict``). Ground-truth jacobians are then those of
the transferred map on the other mesh. A mesh whose vertices lie more than
:data:`MAX_TRANSFER_DISTANCE` of the source's bounding-box diagonal away is refused.

The network only predicts a map up to one translation per component (the solve
centers it). ``predict`` places the result so that the handle regions best
match their targets (least squares; a region moves with its handle, rigidly,
as in the handle-driven datasets), or, without handles, so that each
component's mass centroid stays where the source's is.
"""
from __future__ import annotations

import errno
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .checkpoint import load_model, training_mesh
from .cli import DefaultsHelpFormatter, say
from .dataset import comparable
from .errors import ModelFileError, NJFError, OptionsError
from .features import FeatureOptions
from .files import NotARegularFile, parse_json, read_regular
from .inference import Predictor, finite_prediction, outside_compilation
from .metrics import distortion_stats, inverted_3d, l2_j, l2_n, l2_v
from .model import NJF, JacobianMLP
from .operators import bbox_diagonal
from .options import FLOAT32_MAX, check_keys, finite_number, finite_numbers, options_from_dict
from .preprocess import PreparedMesh, prepare

DISTORTION_THRESHOLD = 10.0
MAX_TRANSFER_DISTANCE = 0.05  # of the source's bounding-box diagonal
SPLITS = ("all", "val", "train")
AVERAGED = ("L2-V", "L2-J", "L2-N", "flips", "flips_pct", "distortion_gt10")
_SUMMARY_NAMES = {"flips": "flips_avg", "distortion_gt10": "distortion_gt10_avg"}


# ---------------------------------------------------------------------------
# Metrics of one map


def map_metrics(mesh: PreparedMesh, X: np.ndarray, X_gt: np.ndarray, J_gt: np.ndarray, full: bool = True) -> dict:
    """The numbers of one predicted map (see the module docstring).

    Parameters
    ----------
    mesh : PreparedMesh
        The mesh ``X`` lives on.
    X, X_gt : (n, 3) float arrays
        Predicted and ground-truth vertex positions (any translation).
    J_gt : (m, 3, 2) float array
        Ground-truth jacobians in the triangle frames.
    full : bool
        ``False``: only ``L2-V`` and ``L2-J`` (what training validates with).

    Returns
    -------
    dict of str to float
        ``L2-V``, ``L2-J`` and, when ``full``, ``L2-N``, ``flips``, ``flips_pct``, ``distortion_gt10``.
    """
    ops = mesh.ops
    J = mesh.solver.jacobians(X)
    labels = ops.components if ops.n_components > 1 else None
    out = {"L2-V": l2_v(X, X_gt, ops.masses, labels), "L2-J": l2_j(J, J_gt, ops.areas)}
    if full:
        stats = distortion_stats(J, DISTORTION_THRESHOLD, inverted=inverted_3d(ops.F, X, ops.V))
        out |= {"L2-N": l2_n(ops.F, X, X_gt, ops.areas), "flips": stats["flips"],
                "flips_pct": 100.0 * stats["flips"] / ops.n_faces, "distortion_gt10": stats["distortion_gt"]}
    return out


def summarize(per_sample: list[dict]) -> dict:
    """Means of :data:`AVERAGED` over samples, named as ``eval --json`` prints them (``flips_avg``, ...)."""
    return {_SUMMARY_NAMES.get(k, k): float(np.mean([s[k] for s in per_sample])) for k in AVERAGED}


# ---------------------------------------------------------------------------
# Moving data between triangulations of one surface


@dataclass(frozen=True)
class SurfaceTransfer:
    """Closest points of query points on a source surface, to carry per-vertex data across triangulations.

    Attributes
    ----------
    corners : (k, 3) int64
        Source vertices of the triangle holding each closest point.
    bary : (k, 3) float64
        Barycentric coordinates of the closest point in that triangle.
    distance : (k,) float64
        Distance of each query point to the source surface.
    n_source : int
        Vertices of the source mesh.
    """

    corners: np.ndarray
    bary: np.ndarray
    distance: np.ndarray
    n_source: int

    @classmethod
    def build(cls, V_src: np.ndarray, F_src: np.ndarray, P: np.ndarray) -> "SurfaceTransfer":
        """Project points ``P (k, 3)`` onto the mesh ``(V_src (n, 3), F_src (m, 3))``."""
        import igl

        V_src = np.ascontiguousarray(V_src, dtype=np.float64)
        F_src = np.ascontiguousarray(F_src, dtype=np.int64)
        sq, face, C = igl.point_mesh_squared_distance(np.ascontiguousarray(P, dtype=np.float64), V_src, F_src)
        tri = F_src[face]
        bary = igl.barycentric_coordinates(C, *(np.ascontiguousarray(V_src[tri[:, j]]) for j in range(3)))
        return cls(corners=tri, bary=bary, distance=np.sqrt(sq), n_source=len(V_src))

    def values(self, X: np.ndarray) -> np.ndarray:
        """Interpolate source per-vertex values ``(n_src, d)`` at the query points -> ``(k, d)``."""
        return np.einsum("kj,kjd->kd", self.bary, np.asarray(X, dtype=np.float64)[self.corners])

    def regions(self, regions: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Vertex regions of the source -> of the query points (the label of each closest point's nearest corner)."""
        label = np.full(self.n_source, -1, dtype=np.int64)
        for i, idx in enumerate(regions.values()):
            label[idx] = i
        nearest = label[self.corners[np.arange(len(self.corners)), np.argmax(self.bary, axis=1)]]
        return {name: np.flatnonzero(nearest == i) for i, name in enumerate(regions)}


#: Vertices of a large mesh projected first, to refuse another surface quickly (:func:`transfer_to`).
_TRANSFER_PROBE = 2048


def transfer_to(V_src: np.ndarray, F_src: np.ndarray, V: np.ndarray, name: str) -> SurfaceTransfer:
    """:meth:`SurfaceTransfer.build` of the vertices ``V`` of mesh ``name``, refusing another surface.

    A large mesh is first probed with an evenly spaced sample of its vertices: far from the source,
    each closest-point query visits most of the source's bounding boxes, so refusing a 134K-vertex
    scan against a 162-vertex sphere took 4.5 s from all of its vertices and takes milliseconds so.
    """
    diag = bbox_diagonal(V_src)
    if len(V) > _TRANSFER_PROBE:
        sample = np.linspace(0, len(V) - 1, _TRANSFER_PROBE).astype(np.int64)
        _refuse_far(SurfaceTransfer.build(V_src, F_src, V[sample]), diag, name)
    transfer = SurfaceTransfer.build(V_src, F_src, V)
    _refuse_far(transfer, diag, name)
    return transfer


def _refuse_far(transfer: SurfaceTransfer, diag: float, name: str) -> None:
    worst = float(transfer.distance.max()) / diag
    if worst > MAX_TRANSFER_DISTANCE:
        raise NJFError(f"{name}: not a triangulation of the training surface (a vertex lies {100 * worst:.1f}% of "
                       f"the source's diagonal away, more than {100 * MAX_TRANSFER_DISTANCE:.0f}%)")


# ---------------------------------------------------------------------------
# A model applied to one mesh


class _ForwardPredictor:
    """``NJF.forward`` without gradients, for nets the live :class:`Predictor` does not take (global MLP)."""

    def __init__(self, model: NJF, mesh: PreparedMesh):
        self.model, self.mesh = model, mesh
        self.timings: dict[str, float] = {}

    def predict(self, z) -> np.ndarray:
        """Vertex positions ``(n, 3)`` float64 for one code ``z (z_dim,)``."""
        t = time.perf_counter()
        with torch.no_grad(), outside_compilation():
            X, _ = self.model(self.mesh, torch.as_tensor(np.asarray(z, dtype=np.float32))[None])
        self.timings = {"total": time.perf_counter() - t}
        return finite_prediction(X[0].double().numpy())


def prepare_for(description: dict, V: np.ndarray, F: np.ndarray, progress=None, note=None) -> PreparedMesh:
    """``(V, F)`` prepared (:func:`njf.prepare`, ``progress`` as there) with the feature settings of a model's
    description; ``note`` (callable(str), optional) hears :attr:`PreparedMesh.cache_note` if there is one."""
    mesh = prepare(V, F, options_from_dict(FeatureOptions, description["features"], "model features"),
                   progress=progress)
    if note is not None and mesh.cache_note:
        note(mesh.cache_note)
    return mesh


def live_predictor(model: NJF, description: dict, mesh: PreparedMesh, name: str):
    """The fastest predictor of ``model`` on ``mesh``: :class:`Predictor`, or ``NJF.forward`` for the global MLP.

    Parameters
    ----------
    model, description
        From :func:`njf.checkpoint.load_model`.
    mesh : PreparedMesh
        From :func:`prepare_for`.
    name : str
        The mesh's name for messages.

    Returns
    -------
    Predictor or _ForwardPredictor
        ``predict(z) -> (n, 3)`` float64, centered per component; stage seconds in ``timings``.

    Raises
    ------
    ModelFileError
        A global-MLP baseline asked to run on a triangulation other than its own.
    """
    if description["arch"] == "global-mlp" and mesh.hash != description.get("mesh_hash"):
        raise ModelFileError(f"{name}: the global-MLP baseline applies only to the one triangulation it was "
                             f"trained on ({description['n_faces']} faces), not to another mesh "
                             f"({mesh.ops.n_faces} faces)")
    return Predictor(model.net, mesh) if isinstance(model.net, JacobianMLP) else _ForwardPredictor(model, mesh)


def regions_on(description: dict, extras: dict, V: np.ndarray, hash_: str, name: str,
               model: str) -> dict[str, np.ndarray]:
    """A model's handle regions (``extra.region.<name>``) on the mesh with vertices ``V (n, 3)`` and
    :func:`njf.mesh.mesh_hash` ``hash_``, carried over by closest point if it is not the training mesh.

    Called before the mesh is prepared, so that a mesh of another surface is refused at once. ``name`` is the
    mesh's name and ``model`` the model file's, for messages.

    Returns
    -------
    dict of str to (k,) int64
        Vertex indices per handle name, in the order of the model's code ``z`` (a model file stores its
        arrays sorted by name, so ``extras`` come in another order when the names are not); empty for
        models without handle regions.

    Raises
    ------
    NJFError
        ``V`` is not a triangulation of the training surface (see :func:`transfer_to`; checked for
        every model that holds its training mesh, pose models too: their joint angles mean nothing on
        another shape), covers too little of it to hold a vertex of every handle, or the model file
        holds no training mesh to carry its regions over with, or its regions index vertices past those
        of its training mesh ``V`` (which loading cannot bound in a file that holds no training mesh).
    """
    stored = {k[len("region."):]: v for k, v in extras.items() if k.startswith("region.")}
    order = [h["name"] for h in (description.get("z") or {}).get("handles", ()) if h["name"] in stored]
    regions = {name: stored[name] for name in [*order, *(n for n in stored if n not in order)]}
    if hash_ == description.get("mesh_hash"):
        _check_regions_fit(regions, len(V), name, model)
        return regions
    if "source_vertices" not in extras:
        if regions:
            raise ModelFileError(f"{name}: the model file holds no training mesh to carry its handle regions over "
                                 "to this mesh")
        return regions
    return carried_regions(transfer_to(extras["source_vertices"], extras["source_faces"], V, name), regions, name)


def carried_regions(transfer: SurfaceTransfer, regions: dict[str, np.ndarray], name: str) -> dict[str, np.ndarray]:
    """Handle regions (vertex indices of the source) carried to the mesh ``name`` by ``transfer``.

    Raises
    ------
    NJFError
        A handle gets no vertex there: its moves would be dropped without a word (a mesh of one of two training
        components, or one too coarse for a small region).
    """
    carried = transfer.regions(regions)
    for handle, idx in carried.items():
        if len(idx) == 0:
            raise NJFError(f"{name}: handle {handle!r} gets no vertex of this mesh (it has {len(regions[handle])} "
                           "on the training mesh): this mesh covers too little of the training surface, or is too "
                           "coarse, to hold a vertex of that handle's region")
    return carried


def _check_regions_fit(regions: dict[str, np.ndarray], n: int, name: str, model: str) -> None:
    """Raise :class:`ModelFileError` naming ``model`` unless every region indexes the ``n`` vertices of the mesh
    ``name`` it is applied to."""
    for handle, idx in regions.items():
        last = int(np.max(idx, initial=-1))
        if last >= n:
            raise ModelFileError(f"{model}: handle region {handle!r} holds vertex {last:,}, but {name}, the "
                                 f"training mesh by its hash, has {n:,} vertices")


# ---------------------------------------------------------------------------
# Evaluation


def dataset_identity(dataset) -> dict:
    """The ``dataset.json`` fields that tell datasets apart (recorded by training, checked by ``--split``).

    A ``uv`` set's include how its patches lie in the plane (:data:`njf.dataset.UV_ALIGNMENT`).
    """
    own = ("sources", "alignment") if dataset.kind == "uv" else ("mesh_hash",)
    return {k: dataset.spec[k] for k in ("kind", *own, "params", "seed", "count")}


def same_dataset(recorded, dataset) -> bool:
    """Whether ``recorded`` (a :func:`dataset_identity` an earlier run wrote down) is that of ``dataset``, as
    :func:`njf.dataset.comparable` compares them (a procedural UV source by its label, not its CPU-dependent hash)."""
    return comparable(recorded) == comparable(dataset_identity(dataset))


def split_indices(dataset, description: dict, split: str, name: str) -> list[int]:
    """Sample indices of ``split`` ("all", or the model's own "val"/"train" split of this dataset).

    ``description`` is one :func:`njf.checkpoint.load_model` accepted (its training record's split settings
    checked), ``name`` its file's name for messages.

    Raises
    ------
    NJFError
        An unknown split, a data set the model was not trained on, or a training record without the
        split's settings (``training.options.val`` and ``.seed``).
    """
    if split not in SPLITS:
        raise NJFError(f"unknown split {split!r}; valid splits are {', '.join(SPLITS)}")
    if split == "all":
        return [int(k) for k in dataset.indices()]
    training = description.get("training") or {}
    if not same_dataset(training.get("dataset"), dataset):
        raise NJFError(f"--split {split}: this model was not trained on this dataset; use --split all")
    options = training.get("options") or {}
    if not {"val", "seed"} <= set(options):
        raise ModelFileError(f"{name}: its training record holds no split of the data set (training.options.val "
                             "and training.options.seed); use --split all")
    train, val = dataset.split(options["val"], options["seed"])
    return [int(k) for k in (val if split == "val" else train)]


def evaluate_model(mesh: PreparedMesh, predictor, dataset, indices, transfer: SurfaceTransfer | None = None,
                   progress: bool = False) -> dict:
    """Evaluate a model's predictor on a mesh (see :func:`live_predictor`) on dataset samples.

    Parameters
    ----------
    mesh : PreparedMesh
    predictor : Predictor or _ForwardPredictor
    dataset : njf.dataset.Dataset
    indices : sequence of int
        Samples to evaluate (at least one).
    transfer : SurfaceTransfer, optional
        From the dataset's source to ``mesh`` when that is another triangulation.
    progress : bool
        Show a progress bar.

    Returns
    -------
    dict
        The averages (``L2-V``, ``L2-J``, ``L2-N``, ``flips_avg``, ``flips_pct``,
        ``distortion_gt10_avg``), ``hz`` and ``ms_per_frame`` of the predictor,
        ``samples``, ``vertices``, ``faces``, ``no_deformation`` (the same
        averages for the rest shape) and ``per_sample`` (index and numbers).
    """
    from tqdm import tqdm

    if len(indices) == 0:
        raise NJFError("nothing to evaluate: the split holds no samples")
    per_sample, reference, seconds = [], [], 0.0
    for i, k in enumerate(tqdm(indices, desc="evaluating", disable=not progress, leave=False)):
        sample = dataset.sample(k)
        X_gt = sample["X"] if transfer is None else transfer.values(sample["X"])
        J_gt = mesh.solver.jacobians(X_gt)
        if i == 0:
            predictor.predict(sample["z"])  # warm-up: first-call allocations stay out of the timing
        t = time.perf_counter()
        X = predictor.predict(sample["z"])
        seconds += time.perf_counter() - t
        per_sample.append({"index": int(k), **map_metrics(mesh, X, X_gt, J_gt)})
        reference.append(map_metrics(mesh, mesh.V, X_gt, J_gt))
    return {**summarize(per_sample), "hz": len(indices) / seconds, "ms_per_frame": 1000.0 * seconds / len(indices),
            "samples": len(indices), "vertices": mesh.ops.n_vertices, "faces": mesh.ops.n_faces,
            "no_deformation": summarize(reference), "per_sample": per_sample}


def evaluate(model_path, data, mesh_path=None, split: str = "all", progress: bool = False, note=None) -> dict:
    """``eval``: load a model and a dataset, optionally another triangulation, and evaluate.

    Parameters
    ----------
    model_path : path-like
    data : path-like
        Dataset folder (see :mod:`njf.dataset`).
    mesh_path : path-like, optional
        Another triangulation of the dataset's source surface (ground truth is transferred).
    split : {"all", "val", "train"}
    progress : bool
    note : callable(str), optional
        Called with :meth:`njf.dataset.Dataset.unfinished_note` when the set is not finished, and with
        :attr:`PreparedMesh.cache_note` when the mesh's preprocessing could not be cached.

    Returns
    -------
    dict
        See :func:`evaluate_model`; also ``model``, ``data``, ``mesh`` and ``split``.
    """
    from .dataset import Dataset

    from .uvmodel import evaluate_uv, is_uv_model

    model, desc, extras = load_model(model_path)
    dataset = Dataset(data)
    unfinished = dataset.unfinished_note() if note is not None else None
    if unfinished:
        note(unfinished)
    indices = split_indices(dataset, desc, split, str(model_path))
    if not indices:
        finished = len(dataset.indices())
        if split == "all" or not finished:
            raise NJFError(f"{data}: no finished samples")
        # A model trained with --val 0, or on a small set whose held-out draws were all dropped.
        raise NJFError(f"{data}: this model's {split} split of the set holds no finished sample (its "
                       f"{finished} finished samples are all in the other split); use --split all")
    if is_uv_model(desc) != (dataset.kind == "uv"):
        raise NJFError(f"{data}: a {dataset.kind!r} data set, but {model_path} is "
                       f"{'a UV model' if is_uv_model(desc) else 'a ' + repr(desc['z'].get('kind')) + ' model'}")
    if dataset.kind == "uv":
        if mesh_path is not None:
            raise NJFError(f"--mesh {mesh_path}: a UV model is evaluated on each patch of the data set itself")
        theirs, mine = dataset.z_spec.get("points"), (desc.get("z") or {}).get("points")
        if note is not None and theirs != mine:  # the PointNet's max pooling takes any count; train --init refuses
            note(f"{data}: its samples hold {theirs} PointNet points per patch, the model was trained on {mine}; "
                 "evaluated on the samples' points as they are")
        return {"model": str(model_path), "data": str(data), "mesh": None, "split": split,
                **evaluate_uv(model, desc, dataset, indices, progress)}
    if desc["z_dim"] != dataset.z_dim:
        raise ModelFileError(f"{model_path}: the model takes codes of length {desc['z_dim']}, the samples of {data} "
                             f"have codes of length {dataset.z_dim}")
    mine, theirs = _code_meaning(desc.get("z") or {}), _code_meaning(dataset.z_spec)
    if mine[0] in ("handles", "pose") and mine != theirs:  # e.g. 18 handle coordinates against 18 joint angles
        raise ModelFileError(f"{model_path}: the model's code is {mine[0]} ({', '.join(mine[1])}), the samples of "
                             f"{data} have {theirs[0]} codes ({', '.join(theirs[1])})")
    source = dataset.source()
    # The samples' surface must be the model's: a knight model's handles "a" and "b" scored spot's samples of two
    # handles so named, where predict and eval --mesh refuse spot for it.
    regions_on(desc, extras, source[0], dataset.spec["mesh_hash"], f"{Path(data) / dataset.spec['source']} (the "
               "data set's source)", str(model_path))  # its hash checked by Dataset.source
    V, F, transfer = other_mesh(dataset, mesh_path, source)
    mesh = prepare_for(desc, V, F, note=note)
    predictor = live_predictor(model, desc, mesh, str(mesh_path or Path(data) / "source"))
    result = evaluate_model(mesh, predictor, dataset, indices, transfer, progress)
    return {"model": str(model_path), "data": str(data), "mesh": None if mesh_path is None else str(mesh_path),
            "split": split, **result}


def other_mesh(dataset, mesh_path=None, source=None) -> tuple[np.ndarray, np.ndarray, SurfaceTransfer | None]:
    """``(V, F, transfer)`` of the mesh to evaluate on: the dataset's source (``source``, its ``(V, F)`` if read
    already), or ``mesh_path`` with its transfer."""
    from .mesh import load_checked

    V_src, F_src = dataset.source() if source is None else source
    if mesh_path is None:
        return V_src, F_src, None
    V, F, _, _ = load_checked(mesh_path)
    return V, F, transfer_to(V_src, F_src, V, str(mesh_path))


# ---------------------------------------------------------------------------
# Codes from names, placement, predict


def _code_meaning(z_spec: dict) -> tuple[str, tuple[str, ...]]:
    """What a code means: its kind and its handle or pose parameter names, in order."""
    items = z_spec.get("handles") or z_spec.get("parameters") or ()
    return z_spec.get("kind", "raw"), tuple(item["name"] for item in items)  # validated when the file was read


def _numbers(value, count: int, what: str) -> np.ndarray:
    """``value`` (a number, or a list of ``count`` numbers) as a float64 array, or a one-line error.

    The numbers must be finite in float32, the precision the model computes in.
    """
    if count == 1:
        one = value[0] if isinstance(value, list) and len(value) == 1 else value
        return np.array([finite_number(one, what, FLOAT32_MAX)])
    return np.array(finite_numbers(value, count, what, FLOAT32_MAX))


def code_from(z_spec: dict, z_dim: int, z=None, handles: dict | None = None, pose: dict | None = None) -> np.ndarray:
    """The code ``(z_dim,)`` float64 from a raw list, named handle targets or named pose values.

    Parameters
    ----------
    z_spec : dict
        The model's z description (``handles``, ``pose`` or ``raw``).
    z_dim : int
    z : list of float, optional
        The raw code.
    handles : dict of str to [x, y, z], optional
        Target positions; handles not named stay at rest.
    pose : dict of str to float, optional
        Parameter values; parameters not named keep their default.

    Raises
    ------
    NJFError
        More than one input, an input of the wrong kind for this model, an unknown name
        (the message lists the valid ones), or a malformed value.
    """
    given = [flag for flag, v in (("--z", z), ("--handles", handles), ("--pose", pose)) if v is not None]
    if len(given) > 1:
        raise NJFError(f"give one of --z, --handles, --pose, not {' and '.join(given)}")
    kind = z_spec.get("kind", "raw")
    if z is not None:
        return _numbers(z, z_dim, "--z")
    if (handles is not None and kind != "handles") or (pose is not None and kind != "pose"):
        use = {"handles": "--handles or --z", "pose": "--pose or --z"}.get(kind, "--z")
        raise NJFError(f"{given[0]}: this model's code is {kind!r}; use {use}")
    if kind == "handles":
        names = [h["name"] for h in z_spec["handles"]]
        targets = {h["name"]: np.asarray(h["rest"], dtype=np.float64) for h in z_spec["handles"]}
        if handles is not None:
            if not isinstance(handles, dict):
                raise NJFError(f"--handles must be a JSON object mapping handle names to [x, y, z], got {handles!r}")
            check_keys(handles, names, "--handles", "handle")
            targets |= {name: _numbers(v, 3, f"--handles {name!r}") for name, v in handles.items()}
        return np.concatenate([targets[name] for name in names])
    if kind == "pose":
        names = [p["name"] for p in z_spec["parameters"]]
        values = {p["name"]: float(p["default"]) for p in z_spec["parameters"]}
        if pose is not None:
            if not isinstance(pose, dict):
                raise NJFError(f"--pose must be a JSON object mapping parameter names to numbers, got {pose!r}")
            check_keys(pose, names, "--pose", "pose parameter")
            values |= {name: finite_number(v, f"--pose {name!r}", FLOAT32_MAX) for name, v in pose.items()}
        return np.array([values[name] for name in names])
    raise NJFError("this model takes a raw code: give --z")


def training_params(description: dict) -> dict:
    """The generator parameters (``params``) of the data set a model was trained on; empty where the description
    records none (:func:`njf.checkpoint.load_model` checked the record's types)."""
    return ((description.get("training") or {}).get("dataset") or {}).get("params") or {}


def ground_truth_options(description: dict, name: str):
    """The ARAP settings a model's training data was solved with: the viewer's and ``render``'s ground truth use them.

    The energy (``"spokes"`` where none is recorded, as in every set made before the option existed), the
    tolerance and the iteration cap, and for pose models the bone cores: a set made with ``--core-radius 0.2`` was
    shown against the default cores' ARAP, up to 1.5% of the diagonal away from its own samples.

    Returns
    -------
    njf.datagen.PoseOptions or njf.datagen.ArapEnergyOptions
        For pose codes, else (handle codes) what an ARAP solve takes; the generators' defaults where nothing is
        recorded.

    Raises
    ------
    ModelFileError
        ``name``'s description records settings the generators do not take (a hand-edited file).
    """
    import dataclasses

    from .datagen import ARAP_ENERGIES, ArapEnergyOptions, PoseOptions

    params = training_params(description)
    kind = PoseOptions if (description.get("z") or {}).get("kind") == "pose" else ArapEnergyOptions
    energy = params.get("energy", "spokes")
    if not isinstance(energy, str) or energy not in ARAP_ENERGIES:
        raise ModelFileError(f"{name}: its training data records the ARAP energy {energy!r}; valid energies are "
                             f"{', '.join(ARAP_ENERGIES)}")
    recorded = {f.name: params[f.name] for f in dataclasses.fields(kind) if f.name in params}
    try:
        return kind(**{**recorded, "energy": energy})
    except (OptionsError, TypeError) as e:
        raise ModelFileError(f"{name}: its training data records settings the generators do not take ({e})") from None


def handle_reach(description: dict, extras: dict) -> float | None:
    """How far a handle-code model's training moved its handles, in the training mesh's units.

    Parameters
    ----------
    description, extras : dict
        Of :func:`njf.checkpoint.load_model`.

    Returns
    -------
    float or None
        The ``arap`` data set's ``max_displacement`` times the training mesh's bounding-box diagonal;
        ``None`` for other codes, or a model that records neither.
    """
    params = training_params(description)
    if (description.get("z") or {}).get("kind") != "handles" or "max_displacement" not in params \
            or "source_vertices" not in extras:
        return None
    return float(params["max_displacement"]) * bbox_diagonal(np.asarray(extras["source_vertices"]))


def outside_training(description: dict, extras: dict, z: np.ndarray) -> list[str]:
    """One line per part of a code outside what the model was trained on (its prediction extrapolates).

    Pose codes: a parameter outside its ``[min, max]``. Handle codes: a handle moved farther from its
    rest position than :func:`handle_reach`.

    Parameters
    ----------
    description, extras : dict
        Of :func:`njf.checkpoint.load_model`.
    z : (z_dim,) float array

    Returns
    -------
    list of str
        Empty when every part is inside the training range, or when the model records no range.
    """
    spec, z = description.get("z") or {}, np.asarray(z, dtype=np.float64).reshape(-1)
    if spec.get("kind") == "pose":
        return [f"pose {p['name']!r} = {v:.4g} is outside its trained range [{p['min']:.4g}, {p['max']:.4g}]"
                for p, v in zip(spec["parameters"], z) if not p["min"] <= v <= p["max"]]
    reach = handle_reach(description, extras)
    if reach is None:
        return []
    moved = {h["name"]: float(np.linalg.norm(target - np.asarray(h["rest"])))
             for h, target in zip(spec["handles"], z.reshape(-1, 3))}
    return [f"handle {name!r} moved {d:.4g}, {d / reach:.0%} of the farthest move it was trained on ({reach:.4g})"
            for name, d in moved.items() if d > reach * (1 + 1e-9)]


def place(X: np.ndarray, mesh: PreparedMesh, z_spec: dict, z: np.ndarray, regions: dict) -> np.ndarray:
    """Translate a prediction (centered per component) into the source's world frame.

    Per component, the translation is the mass-weighted least-squares fit of the
    component's handle-region vertices onto their rest positions moved by their
    handle's offset (``target - rest``); a component without handle vertices
    keeps the source's mass centroid.

    Parameters
    ----------
    X : (n, 3) float array
    mesh : PreparedMesh
    z_spec : dict
    z : (z_dim,) float array
        The code ``X`` was predicted from (handle targets, for handle codes).
    regions : dict of str to (k,) int
        Handle regions on ``mesh``.

    Returns
    -------
    (n, 3) float64
    """
    ops = mesh.ops
    goal = ops.V.copy()
    use = np.ones(ops.n_vertices, dtype=bool)
    if z_spec.get("kind") == "handles" and regions:
        rest = {h["name"]: np.asarray(h["rest"], dtype=np.float64) for h in z_spec["handles"]}
        target = dict(zip(rest, np.asarray(z, dtype=np.float64).reshape(-1, 3)))
        in_region = np.zeros(ops.n_vertices, dtype=bool)
        for name, idx in regions.items():
            goal[idx] += target[name] - rest[name]
            in_region[idx] = True
        has_handles = np.bincount(ops.components[in_region], minlength=ops.n_components) > 0
        use = in_region | ~has_handles[ops.components]
    w = ops.masses * use
    shift = np.stack([np.bincount(ops.components, weights=w * (goal - X)[:, c], minlength=ops.n_components)
                      for c in range(3)], axis=1) / np.bincount(ops.components, weights=w)[:, None]
    return X + shift[ops.components]


def predict(model_path, mesh_path, out, z=None, handles: dict | None = None, pose: dict | None = None,
            note=None) -> np.ndarray:
    """``predict``: apply a model to a mesh for one code and write the result atomically.

    Parameters
    ----------
    model_path, mesh_path, out : path-like
        ``mesh_path`` None: the model's training mesh (stored in the file); ``out`` is an ``.obj`` or ``.ply`` file.
    z, handles, pose
        See :func:`code_from` (none of them: the rest/default code).
    note : callable(str), optional
        Called with each line of :func:`outside_training` for the code, and with
        :attr:`PreparedMesh.cache_note` when the mesh's preprocessing could not be cached.

    Returns
    -------
    (n, 3) float64
        The written vertex positions; for a UV model, ``(n, 2)`` the UV map written as the
        ``vt`` of ``out`` (an ``.obj``) beside the mesh's own vertices.
    """
    from .mesh import load_checked, mesh_hash
    from .shapes import mesh_file_type, save_mesh

    from .uvmodel import UVPredictor, is_uv_model

    model, desc, extras = load_model(model_path)
    mesh_file_type(out, is_uv_model(desc))  # before the work: a UV model's .ply was refused after its prediction
    if mesh_path is None:  # as the viewer opens a model alone
        V, F = training_mesh(model_path, extras, "give --mesh")
        mesh_path = f"the training mesh of {model_path}"
    else:
        V, F, _, _ = load_checked(mesh_path)
    if is_uv_model(desc):
        if z is not None or handles is not None or pose is not None:
            raise NJFError(f"{model_path}: a UV model takes no --z, --handles or --pose (its code is the mesh's own)")
        UV = UVPredictor(model, desc, V, F, name=str(mesh_path)).predict()
        save_mesh(out, V, F, UV)
        return UV
    z_spec = desc.get("z") or {"kind": "raw"}
    code = code_from(z_spec, desc["z_dim"], z, handles, pose)
    for line in outside_training(desc, extras, code) if note else ():
        note(line)
    regions = regions_on(desc, extras, V, mesh_hash(V, F), str(mesh_path), str(model_path))  # before preprocessing
    mesh = prepare_for(desc, V, F, note=note)
    predictor = live_predictor(model, desc, mesh, str(mesh_path))
    X = place(predictor.predict(code), mesh, z_spec, code, regions)
    save_mesh(out, X, F)
    return X


# ---------------------------------------------------------------------------
# Command line


def _json_arg(text: str | None, flag: str):
    """Parse a JSON command-line value given inline or as a file name."""
    if text is None:
        return None
    from_file = False
    try:
        source, from_file = read_regular(text), True
    except (FileNotFoundError, NotADirectoryError):
        if text.strip().lower().endswith(".json"):  # a file name, not inline JSON
            raise NJFError(f"{flag} {text}: no such file") from None
        source = text  # not a file name: inline JSON
    except OSError as err:
        if err.errno == errno.ENAMETOOLONG:  # an inline value too long to be a file name
            source = text
        else:
            raise NJFError(f"{flag} {text}: {err if isinstance(err, NotARegularFile) else err.strerror}") from None
    try:
        value = parse_json(source)
    except json.JSONDecodeError as e:
        what = e.msg.removesuffix(" at")  # some of json's messages end in "at" already ("Invalid control character at")
        if from_file:  # said "neither a JSON file nor valid JSON" of a file it had read, and named no file
            raise NJFError(f"{flag} {text}: not readable JSON ({e})") from None  # as generate --handles says it
        if text.strip()[:1] not in tuple('{["-0123456789tfnNI'):  # no JSON starts so: a mistyped file name
            raise NJFError(f"{flag} {text}: no such file (nor inline JSON)") from None
        raise NJFError(f"{flag}: neither a JSON file nor valid JSON ({what} at character {e.pos})") from None
    except UnicodeDecodeError:
        raise NJFError(f"{flag} {text}: not a JSON file (not UTF-8 text)") from None
    if value is None:  # would read as the flag not given: the rest pose, silently
        raise NJFError(f"{flag}: got null; give a JSON {'list of numbers' if flag == '--z' else 'object'}")
    return value


def _table(results: dict) -> str:
    """The human-readable form of :func:`evaluate`'s result."""
    keys = [k for k in ("L2-V", "L2-J", "L2-N", "flips_avg", "flips_pct", "distortion_gt10_avg",
                        "distortion_gt10_median") if k in results]
    width = max(12, *map(len, keys)) + 2  # "distortion_gt10_median" ran into its neighbour at a fixed 21
    rows = [" " * 16 + "".join(f"{k:>{width}s}" for k in keys)]
    references = [("ground truth", results.get("ground_truth")), ("no deformation", results["no_deformation"])]
    for label, numbers in [("model", results)] + [r for r in references if r[1]]:
        rows.append(f"{label:16s}" + "".join(f"{numbers[k]:{width}.4g}" for k in keys))
    size = (f"{results['vertices']} vertices, {results['faces']} faces" if "vertices" in results else
            f"patches of {results['faces']:.0f} faces on average (no deformation: projection to the plane)")
    return "\n".join([f"{results['samples']} sample(s) ({results['split']}) on {results['mesh'] or 'the source'}: "
                      f"{size}", *rows,
                      f"live inference: {results['hz']:.1f} Hz ({results['ms_per_frame']:.2f} ms per frame)"])


def _cmd_eval(args) -> int:
    from .runtime import set_threads

    set_threads(args.threads)
    results = evaluate(args.model, args.data, args.mesh, args.split, progress=not args.json,
                       note=lambda line: say(f"note: {line}", file=sys.stderr))
    print(json.dumps(results) if args.json else _table(results))
    return 0


def _cmd_predict(args) -> int:
    t = time.perf_counter()
    X = predict(args.model, args.mesh, args.out, _json_arg(args.z, "--z"), _json_arg(args.handles, "--handles"),
                _json_arg(args.pose, "--pose"), note=lambda line: say(f"note: {line}", file=sys.stderr))
    say(f"wrote {args.out} ({len(X)} vertices, {1000 * (time.perf_counter() - t):.0f} ms)")
    return 0


def add_parser(subparsers) -> None:
    """Register the ``eval`` and ``predict`` commands on an ``argparse`` subparsers object."""
    e = subparsers.add_parser("eval", help="L2-V/J/N, fold-overs, distortion and live Hz of a model on a dataset",
                              formatter_class=DefaultsHelpFormatter)
    e.add_argument("--model", required=True, help="model file from train")
    e.add_argument("--data", required=True, help="dataset folder")
    e.add_argument("--mesh", help="another triangulation of the source surface (ground truth is transferred)")
    e.add_argument("--split", default="all", choices=SPLITS,
                   help="samples: all, or the model's own validation/training split of this dataset")
    e.add_argument("--json", action="store_true", help="print one JSON object")
    e.add_argument("--threads", type=int, default=0,
                   help="torch CPU threads (0: torch's choice; 1 is faster while another process holds a core)")
    e.set_defaults(func=_cmd_eval)

    p = subparsers.add_parser("predict", help="apply a model to a mesh for one code and write the mesh")
    p.add_argument("--model", required=True, help="model file from train")
    p.add_argument("--mesh", help="mesh to deform: a triangulation of the training surface (another surface is "
                                  "refused), or for a UV model any disk-like patch (default: the training mesh the "
                                  "model file holds)")
    p.add_argument("--z", help="raw code: JSON list (inline or a file)")
    p.add_argument("--handles", help='JSON object (inline or a file) {"name": [x, y, z]}; unnamed handles stay at rest')
    p.add_argument("--pose", help='JSON object (inline or a file) {"name": value}; unnamed parameters keep default')
    p.add_argument("--out", required=True, help="output .obj or .ply, written atomically")
    p.set_defaults(func=_cmd_predict)
