"""What the viewer has open: a prepared mesh, a live predictor, and what the model's code means.

:func:`open_scene` builds a :class:`Scene` from a mesh file, a model file, both, or
neither:

* model only: the model's training mesh (stored in the model file);
* mesh and model: the model applied to another mesh; handle regions are carried
  over by closest point (:func:`njf.evaluate.handle_regions`);
* neither (a fresh machine, nothing trained yet): the procedural critter with its six
  default handle regions (:func:`njf.shapes.critter_handle_regions`) and an
  *untrained* :class:`njf.model.JacobianMLP`, which predicts the identity map,
  so the ground truth and the whole interface still work;
* mesh only: the same untrained model on that mesh (a critter-shaped mesh, for the
  default handle regions).

Every failure is an :class:`njf.NJFError` with one line; nothing here imports polyscope.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from njf.errors import ModelFileError, NJFError
from njf.inference import InferenceOptions, Predictor
from njf.operators import bbox_diagonal
from njf.preprocess import PreparedMesh

#: The kinds of code the viewer can drive (:mod:`njf.checkpoint`'s ``z`` description).
MODES = ("handles", "pose")


@dataclass(frozen=True, eq=False)
class Handle:
    """One handle of a handle-driven model.

    Attributes
    ----------
    name : str
    region : (k,) int64
        Vertices of this mesh that move with the handle.
    rest : (3,) float64
        The handle's rest position as the model file states it (``z`` holds it when unmoved).
    """

    name: str
    region: np.ndarray
    rest: np.ndarray


@dataclass(frozen=True)
class Parameter:
    """One pose parameter (a slider), with its range and default from the model file."""

    name: str
    min: float
    max: float
    default: float


@dataclass(frozen=True, eq=False)
class Scene:
    """A mesh and a model ready for interaction.

    Attributes
    ----------
    label : str
        What the interface calls it (file names, or the critter's resolution).
    mesh : PreparedMesh
    predictor : Predictor
        The live path ``z -> vertices``.
    z_spec : dict
        The model's ``z`` description (``{"kind": "handles", ...}`` or ``{"kind": "pose", ...}``).
    handles : tuple of Handle
        In the model's ``z`` order (empty for pose models).
    parameters : tuple of Parameter
        In the model's ``z`` order (empty for handle models).
    untrained : bool
        The model is the untrained default (identity map).
    mesh_path, model_path : str or None
        The files it was opened from.
    notes : tuple of str
        One-line remarks for the messages panel (repairs, compilation fallback).
    """

    label: str
    mesh: PreparedMesh
    predictor: Predictor
    z_spec: dict
    handles: tuple[Handle, ...]
    parameters: tuple[Parameter, ...]
    untrained: bool
    mesh_path: str | None
    model_path: str | None
    notes: tuple[str, ...] = ()

    @property
    def mode(self) -> str:
        """``"handles"`` or ``"pose"``."""
        return self.z_spec["kind"]

    @property
    def regions(self) -> dict[str, np.ndarray]:
        """Handle name -> region vertices (empty for pose models)."""
        return {h.name: h.region for h in self.handles}

    @functools.cached_property
    def diagonal(self) -> float:
        """Bounding-box diagonal of the rest shape (computed once; picking asks every frame)."""
        return bbox_diagonal(self.mesh.V)

    def rest_code(self) -> np.ndarray:
        """The code of the unmoved handles or the default pose."""
        if self.mode == "handles":
            return np.concatenate([h.rest for h in self.handles])
        return np.array([p.default for p in self.parameters], dtype=np.float64)


def inference_options(compile: bool) -> InferenceOptions:
    """The live path's settings: the fastest (bf16 where native, compiled), or plain fp32 eager."""
    return Predictor.fastest_options() if compile else InferenceOptions()


def _read_mesh(path, repair: bool, say) -> tuple[np.ndarray, np.ndarray, list[str]]:
    from njf.mesh import load_checked

    say("reading mesh")
    V, F, _, repaired = load_checked(path, repair=repair)
    notes = [f"{Path(path).name}: {repaired.message()}"] if repaired is not None and repaired.changed else []
    return V, F, notes


def _handles(z_spec: dict, regions: dict[str, np.ndarray], n: int, name: str) -> tuple[Handle, ...]:
    """Handles in ``z`` order; every one needs a non-empty region of valid vertex indices on this mesh."""
    handles = []
    for h in z_spec["handles"]:
        region = np.asarray(regions.get(h["name"], ()), dtype=np.int64)
        if len(region) == 0:
            raise NJFError(f"{name}: handle {h['name']!r} has no vertex on this mesh")
        if region.min() < 0 or region.max() >= n:
            raise NJFError(f"{name}: handle {h['name']!r} names vertices outside 0..{n - 1}")
        handles.append(Handle(h["name"], region, np.asarray(h["rest"], dtype=np.float64)))
    return tuple(handles)


def _parameters(z_spec: dict) -> tuple[Parameter, ...]:
    return tuple(Parameter(p["name"], float(p["min"]), float(p["max"]), float(p["default"]))
                 for p in z_spec["parameters"])


def _check_spec(z_spec: dict, z_dim: int, path) -> None:
    """The code description must be one the viewer drives, well formed, and fit the network's input."""
    kind = z_spec.get("kind")
    if kind not in MODES:
        raise ModelFileError(f"{path}: the viewer drives handle or pose models; this model's code is {kind!r}")
    try:
        if kind == "handles":
            count, size = len(z_spec["handles"]), 3 * len(z_spec["handles"])
            ok = all(isinstance(h["name"], str) and np.asarray(h["rest"], dtype=np.float64).shape == (3,)
                     for h in z_spec["handles"])
        else:
            count = size = len(z_spec["parameters"])
            ok = all(p.min <= p.default <= p.max for p in _parameters(z_spec))
    except (KeyError, TypeError, ValueError) as e:
        raise ModelFileError(f"{path}: broken {kind} description in the model file ({type(e).__name__}: {e})") from None
    if not ok:
        what = "a handle without a name or a 3D rest position" if kind == "handles" else "a default outside its range"
        raise ModelFileError(f"{path}: broken {kind} description in the model file ({what})")
    if size != z_dim:
        raise ModelFileError(f"{path}: the model's {count} {kind if kind == 'handles' else 'pose parameters'} make a "
                             f"code of length {size}, but the network takes {z_dim}")


def _predictor(net, mesh: PreparedMesh, inference: InferenceOptions, say) -> Predictor:
    say("compiling the live path" if inference.compile else "building the live path")
    return Predictor(net, mesh, inference)


def _compile_note(predictor: Predictor) -> tuple[str, ...]:
    if predictor.compile_error is None:
        return ()
    return (f"torch.compile failed, running eager (slower): {predictor.compile_error}",)


def _critter(resolution: str, say) -> tuple[np.ndarray, np.ndarray]:
    from njf.shapes import critter

    say(f"meshing the critter ({resolution})")
    return critter(resolution)


def _model_scene(model_path, mesh_path, resolution, repair, inference, say) -> Scene:
    from njf.checkpoint import load_model
    from njf.evaluate import handle_regions, prepare_for

    say("reading model")
    model, desc, extras = load_model(model_path)
    z_spec = desc.get("z") or {"kind": "raw"}
    _check_spec(z_spec, desc["z_dim"], model_path)
    notes: list[str] = []
    if mesh_path is not None:
        V, F, notes = _read_mesh(mesh_path, repair, say)
        label = f"{Path(model_path).name} on {Path(mesh_path).name}"
    elif resolution is not None:
        V, F = _critter(resolution, say)
        label = f"{Path(model_path).name} on the critter ({resolution})"
    elif "source_vertices" in extras and "source_faces" in extras:
        V, F = extras["source_vertices"].astype(np.float64), extras["source_faces"].astype(np.int64)
        label = Path(model_path).name
    else:
        raise ModelFileError(f"{model_path}: the model file holds no training mesh; open a mesh with it")
    name = str(mesh_path or model_path)
    say("preparing the mesh")
    mesh = prepare_for(desc, V, F)
    if desc.get("feature_dim", mesh.features.shape[1]) != mesh.features.shape[1]:
        raise ModelFileError(f"{model_path}: the network takes {desc['feature_dim']} features per triangle, its "
                             f"feature settings make {mesh.features.shape[1]}")
    handles: tuple[Handle, ...] = ()
    if z_spec["kind"] == "handles":
        # Regions are extra arrays of the model file, or (dataset-style descriptions) lists inside the handles.
        extras = {**{f"region.{h['name']}": np.asarray(h["region"], dtype=np.int64)
                     for h in z_spec["handles"] if "region" in h}, **extras}
        if mesh.hash != desc.get("mesh_hash") and "source_vertices" not in extras:
            raise ModelFileError(f"{model_path}: the model file holds no training mesh to carry its handle "
                                 f"regions over to {Path(name).name}")
        say("handle regions")
        handles = _handles(z_spec, handle_regions(desc, extras, mesh, name), mesh.ops.n_vertices, name)
    predictor = _predictor(model.net, mesh, inference, say)
    parameters = _parameters(z_spec) if z_spec["kind"] == "pose" else ()
    return Scene(label, mesh, predictor, z_spec, handles, parameters, False,
                 None if mesh_path is None else str(mesh_path), str(model_path),
                 tuple(notes) + _compile_note(predictor))


def _untrained_scene(mesh_path, resolution, repair, inference, say) -> Scene:
    from njf import prepare
    from njf.datagen import HandleProblem
    from njf.errors import MeshError
    from njf.model import JacobianMLP
    from njf.shapes import critter_handle_regions

    if mesh_path is not None:
        V, F, notes = _read_mesh(mesh_path, repair, say)
        label = f"{Path(mesh_path).name} (untrained model)"
    else:
        V, F = _critter(resolution, say)
        notes, label = [], f"critter ({resolution}), untrained model"
    try:
        regions = critter_handle_regions(V)
    except MeshError as e:
        raise NJFError(f"{mesh_path}: without a model the viewer uses the critter's handle regions, "
                       f"which do not fit this mesh ({e})") from None
    z_spec = HandleProblem(V, regions, 0.0).z_spec
    say("preparing the mesh")
    mesh = prepare(V, F, progress=say)
    predictor = _predictor(JacobianMLP(mesh.features.shape[1], 3 * len(regions)), mesh, inference, say)
    return Scene(label, mesh, predictor, z_spec, _handles(z_spec, regions, len(V), label), (), True,
                 None if mesh_path is None else str(mesh_path), None, tuple(notes) + _compile_note(predictor))


def open_scene(mesh_path=None, model_path=None, resolution: str | None = None, repair: bool = False,
               inference: InferenceOptions | None = None, progress: Callable[[str], None] | None = None) -> Scene:
    """Open a scene (see the module docstring for what each combination opens).

    Parameters
    ----------
    mesh_path : path-like, optional
    model_path : path-like, optional
        A model file (:mod:`njf.checkpoint`) whose code is ``handles`` or ``pose``.
    resolution : str, optional
        Use the critter at this resolution as the mesh (no ``mesh_path``); without a model
        the default is ``"medium"``, with one the model's training mesh.
    repair : bool
        Repair a mesh file's blocking problems (reported in :attr:`Scene.notes`) instead of refusing it.
    inference : InferenceOptions, optional
        Live-path settings (default: :func:`inference_options` ``(True)``).
    progress : callable(str), optional
        Called with the name of each stage as it starts.

    Returns
    -------
    Scene

    Raises
    ------
    NJFError
        A missing or broken file, a model whose code the viewer cannot drive or that does not
        fit its network, handle regions that do not transfer.
    """
    if mesh_path is not None and resolution is not None:
        raise NJFError("open a mesh file or the critter at a resolution, not both")
    inference = inference or inference_options(True)
    say = progress or (lambda stage: None)
    if model_path is not None:
        return _model_scene(model_path, mesh_path, resolution, repair, inference, say)
    return _untrained_scene(mesh_path, resolution or "medium", repair, inference, say)
