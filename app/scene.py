"""What the viewer has open: a prepared mesh, a live predictor, and what the model's code means.

:func:`open_scene` builds a :class:`Scene` from a mesh file, a model file, both, or
neither:

* model only: the model's training mesh (stored in the model file);
* mesh and model: the model applied to another mesh; handle regions are carried
  over by closest point (:func:`njf.evaluate.regions_on`);
* neither (a fresh machine, nothing trained yet): the procedural critter with its six
  default handle regions (:func:`njf.shapes.critter_handle_regions`) and an
  *untrained* :class:`njf.model.JacobianMLP`, which predicts the identity map,
  so the ground truth and the whole interface still work;
* mesh only: the same untrained model on that mesh (a critter-shaped mesh, for the
  default handle regions);
* ``uv=`` (``"file"``, ``"slim"``, ``"lscm"``) or a UV model (its code is ``pointnet``): a
  *UV scene* of a disk-like mesh, no deformation, its UV maps inspected (:mod:`app.uvstate`).

:func:`retriangulated` reopens a scene on another triangulation of the same surface (the
critter's other resolutions, a decimated or subdivided mesh) with the same model, for the
viewer's triangulation swap.

Every failure is an :class:`njf.NJFError` with one line; nothing here imports polyscope.
"""
from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from njf.errors import ModelFileError, NJFError
from njf.inference import InferenceOptions, Predictor
from njf.operators import bbox_diagonal
from njf.preprocess import PreparedMesh

from .uvstate import SOURCE_LABELS, UV_SOURCES, UVInputs

#: The kinds of code the viewer can drive (:mod:`njf.checkpoint`'s ``z`` description).
MODES = ("handles", "pose")
#: The ``z`` kind of UV models (:mod:`njf.uvmodel`), whose scenes are UV scenes.
UV_MODEL_KIND = "pointnet"
#: ``uv=`` choices of :func:`open_scene` (a model's prediction comes with the model file).
UV_CHOICES = tuple(s for s in UV_SOURCES if s != "model")
#: Triangulation swaps of :func:`retriangulated` for any mesh (the critter also offers its resolutions).
DECIMATED, SUBDIVIDED = "decimated (1/4 of the triangles)", "subdivided (4x the triangles)"
#: Subdivision is offered up to this many resulting triangles, decimation down to this many.
MAX_SUBDIVIDED, MIN_DECIMATED = 120_000, 500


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
    predictor : Predictor or None
        The live path ``z -> vertices`` (``None`` in UV scenes).
    z_spec : dict
        The model's ``z`` description (``{"kind": "handles", ...}`` or ``{"kind": "pose", ...}``;
        ``{"kind": "uv"}`` in UV scenes).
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
    uv : UVInputs or None
        What a UV scene inspects (the file's map, a UV model); ``None`` otherwise.
    resolution : str or None
        The critter's resolution when the mesh is the procedural critter.
    mesh_label : str
        What the interface calls the mesh alone (its file name, the critter, the training mesh).
    handle_reach : float or None
        The farthest handle move the model was trained on, in mesh units
        (:func:`njf.evaluate.handle_reach`); ``None`` when the model records none.
    repaired : bool
        The mesh file was repaired on opening (it opens again only with repair).
    ground_truth_options : njf.datagen.ArapEnergyOptions or njf.datagen.PoseOptions, optional
        The ARAP settings of the model's training data, which the ground truth uses
        (:func:`njf.evaluate.ground_truth_options`); ``None`` (an untrained model): the generators' defaults with
        the spokes energy (:class:`app.groundtruth.Problem`).
    """

    label: str
    mesh: PreparedMesh
    predictor: Predictor | None
    z_spec: dict
    handles: tuple[Handle, ...]
    parameters: tuple[Parameter, ...]
    untrained: bool
    mesh_path: str | None
    model_path: str | None
    notes: tuple[str, ...] = ()
    uv: UVInputs | None = None
    resolution: str | None = None
    mesh_label: str = "the mesh"
    handle_reach: float | None = None
    repaired: bool = False
    ground_truth_options: object = None

    @property
    def mode(self) -> str:
        """``"handles"``, ``"pose"`` or ``"uv"``."""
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
    """The live path's settings: the fastest (bf16 where native, compiled in the background so that the mesh
    shows at once, eager until then), or plain fp32 eager."""
    return dataclasses.replace(Predictor.fastest_options(), background=True) if compile else InferenceOptions()



@dataclass(frozen=True, eq=False)
class Surface:
    """A mesh given as arrays rather than a file: another triangulation of an open scene's surface.

    Attributes
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    label : str
        What the interface calls it.
    """

    V: np.ndarray
    F: np.ndarray
    label: str


@dataclass(frozen=True, eq=False)
class _Mesh:
    """The mesh a scene is built on, with what the interface says about it."""

    V: np.ndarray
    F: np.ndarray
    label: str
    notes: tuple[str, ...] = ()
    path: str | None = None
    repaired: object = None  # njf.mesh.RepairReport of a repaired file
    resolution: str | None = None

    @property
    def name(self) -> str:
        """The mesh's name in messages: its file, or its label."""
        return self.path or self.label


def _mesh(mesh_path, resolution, surface: Surface | None, repair: bool, say) -> _Mesh | None:
    """The mesh file, the critter at ``resolution``, or ``surface``; ``None`` when none is given."""
    if surface is not None:
        return _Mesh(surface.V, surface.F, surface.label)
    if mesh_path is not None:
        from njf.mesh import load_checked

        say("reading mesh")
        V, F, _, repaired = load_checked(mesh_path, repair=repair,
                                         repair_option='--repair (in the Open panel: "repair mesh problems")')
        changed = repaired is not None and repaired.changed
        notes = (f"{Path(mesh_path).name}: {repaired.message()}",) if changed else ()
        return _Mesh(V, F, Path(mesh_path).name, notes, str(mesh_path), repaired if changed else None)
    if resolution is not None:
        from njf.shapes import critter

        say(f"meshing the critter ({resolution})")
        V, F = critter(resolution)
        return _Mesh(V, F, f"the critter ({resolution})", resolution=resolution)
    return None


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
        raise ModelFileError(f"{path}: the viewer drives handle, pose or UV models; this model's code is {kind!r}")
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
    say("compiling the live path" if inference.compile and not inference.background else "building the live path")
    return Predictor(net, mesh, inference)


def cache_note(mesh: PreparedMesh) -> tuple[str, ...]:
    """The warning for preprocessing that could not be stored in the on-disk cache (so reopening recomputes it)."""
    return () if mesh.cache_note is None else (mesh.cache_note,)


def compile_note(predictor: Predictor) -> tuple[str, ...]:
    """The warning for a live path whose compilation failed (none while it is still compiling)."""
    if predictor.compile_error is None:
        return ()
    return (f"torch.compile failed, running eager (slower): {predictor.compile_error}",)


def _model_scene(model_path, source: _Mesh | None, inference, say) -> Scene:
    from njf.checkpoint import load_model, training_mesh
    from njf.evaluate import ground_truth_options, handle_reach, prepare_for, regions_on
    from njf.mesh import mesh_hash

    say("reading model")
    model, desc, extras = load_model(model_path)
    z_spec = desc.get("z") or {"kind": "raw"}
    _check_spec(z_spec, desc["z_dim"], model_path)
    if source is not None:
        V, F, name = source.V, source.F, source.name
        label = f"{Path(model_path).name} on {source.label}"
    else:
        V, F = training_mesh(model_path, extras, "open a mesh with it")
        label = name = Path(model_path).name
    if z_spec["kind"] == "handles":
        say("handle regions")
    # Before preprocessing, so that a mesh of another surface is refused at once (pose models too).
    regions = regions_on(desc, extras, V, mesh_hash(V, F), name, str(model_path))
    say("preparing the mesh")
    mesh = prepare_for(desc, V, F)
    if desc.get("feature_dim", mesh.features.shape[1]) != mesh.features.shape[1]:
        raise ModelFileError(f"{model_path}: the network takes {desc['feature_dim']} features per triangle, its "
                             f"feature settings make {mesh.features.shape[1]}")
    handles = _handles(z_spec, regions, mesh.ops.n_vertices, name) if z_spec["kind"] == "handles" else ()
    predictor = _predictor(model.net, mesh, inference, say)
    parameters = _parameters(z_spec) if z_spec["kind"] == "pose" else ()
    return Scene(label, mesh, predictor, z_spec, handles, parameters, False, source and source.path,
                 str(model_path), (source.notes if source else ()) + cache_note(mesh) + compile_note(predictor),
                 resolution=source and source.resolution,
                 mesh_label=source.label if source else f"the training mesh of {Path(model_path).name}",
                 handle_reach=handle_reach(desc, extras), repaired=bool(source and source.repaired is not None),
                 ground_truth_options=ground_truth_options(desc, str(model_path)))


def _untrained_scene(source: _Mesh, inference, say) -> Scene:
    from njf import prepare
    from njf.datagen import HandleProblem
    from njf.errors import MeshError
    from njf.model import JacobianMLP
    from njf.shapes import critter_handle_regions

    V, F = source.V, source.F
    label = f"{source.label} (untrained model)" if source.resolution is None else \
        f"critter ({source.resolution}), untrained model"
    try:
        regions = critter_handle_regions(V)
    except MeshError as e:
        raise NJFError(f"{source.name}: without a model the viewer uses the critter's handle regions, which do "
                       f"not fit this mesh ({e}); open it with a model trained on it (--model)") from None
    z_spec = HandleProblem(V, regions, 0.0).z_spec
    say("preparing the mesh")
    mesh = prepare(V, F, progress=say)
    predictor = _predictor(JacobianMLP(mesh.features.shape[1], 3 * len(regions)), mesh, inference, say)
    return Scene(label, mesh, predictor, z_spec, _handles(z_spec, regions, len(V), label), (), True,
                 source.path, None, source.notes + cache_note(mesh) + compile_note(predictor),
                 resolution=source.resolution, mesh_label=source.label, repaired=source.repaired is not None)


def _uv_model(model_path, source: _Mesh, say):
    """A UV model on the scene's mesh (``njf.uvmodel.UVPredictor``)."""
    from njf.checkpoint import load_model

    try:
        from njf.uvmodel import UVPredictor
    except ImportError:
        raise ModelFileError(f"{model_path}: a UV model, but this version cannot run UV models "
                             "(no njf.uvmodel)") from None
    say("reading model")
    model, desc, _ = load_model(model_path)
    say("preparing the UV model's input")
    return UVPredictor(model, desc, source.V, source.F, name=source.name)


def _uv_scene(model_path, source: _Mesh | None, uv: str | None, say, uv_fallback: str | None = None) -> Scene:
    """A UV scene: the mesh, its file's texture coordinates if any, a UV model's prediction if given
    (``uv_fallback``: see :func:`open_scene`)."""
    from njf import prepare
    from njf.errors import MeshError
    from njf.uvmap import REFERENCE_METHODS, read_uv, require_disk

    if source is None:
        what = f"{model_path}: a UV model needs" if model_path is not None else "UV inspection needs"
        raise NJFError(f"{what} a disk-like mesh to parameterize: open a mesh file with it (--mesh)")
    file_map, strict, notes = None, uv == "file" and uv_fallback is None, ()
    if source.path is not None and Path(source.path).suffix.lower() == ".obj":
        try:
            file_map = read_uv(source.path)
        except MeshError:
            if strict:
                raise
        if file_map is not None and source.repaired is not None:
            file_map = file_map.faces(source.repaired.face_map, source.F, len(source.V))
    if uv == "file" and file_map is None:
        if strict:
            raise MeshError(f"{source.name}: no texture coordinates (only OBJ files carry them)")
        uv, notes = uv_fallback, (f"{source.label}: no texture coordinates to show; showing "
                                  f"{SOURCE_LABELS[uv_fallback]}'s map",)
    if uv in REFERENCE_METHODS:  # refused as a UV model or a file without vt is, not a scene with nothing to show
        require_disk(source.F, len(source.V), uv, source.name)
    predictor = _uv_model(model_path, source, say) if model_path is not None else None
    say("preparing the mesh")
    mesh = prepare(source.V, source.F, progress=say)
    inputs = UVInputs(file_map, predictor, uv or "model")
    label = f"{Path(model_path).name} on {source.label}" if model_path is not None else source.label
    return Scene(f"{label}: UV inspection", mesh, None, {"kind": "uv"}, (), (), False, source.path,
                 None if model_path is None else str(model_path), source.notes + notes + cache_note(mesh),
                 uv=inputs, resolution=source.resolution, mesh_label=source.label,
                 repaired=source.repaired is not None)


def open_scene(mesh_path=None, model_path=None, resolution: str | None = None, repair: bool = False,
               inference: InferenceOptions | None = None, progress: Callable[[str], None] | None = None,
               uv: str | None = None, surface: Surface | None = None, uv_fallback: str | None = None) -> Scene:
    """Open a scene (see the module docstring for what each combination opens).

    Parameters
    ----------
    mesh_path : path-like, optional
    model_path : path-like, optional
        A model file (:mod:`njf.checkpoint`) whose code is ``handles``, ``pose`` or (a UV model) ``pointnet``.
    resolution : str, optional
        Use the critter at this resolution as the mesh (no ``mesh_path``); without a model
        the default is ``"medium"``, with one the model's training mesh.
    repair : bool
        Repair a mesh file's blocking problems (reported in :attr:`Scene.notes`) instead of refusing it.
    inference : InferenceOptions, optional
        Live-path settings (default: :func:`inference_options` ``(True)``).
    progress : callable(str), optional
        Called with the name of each stage as it starts.
    uv : {"file", "slim", "lscm"}, optional
        Open a UV scene showing this map first (a UV model's scene shows its prediction first).
    surface : Surface, optional
        The mesh as arrays, instead of ``mesh_path`` or ``resolution``.
    uv_fallback : {"slim", "lscm"}, optional
        With ``uv="file"``: show this map instead, with a note, where the mesh file holds no usable
        texture coordinates (without it, such a file is refused).

    Returns
    -------
    Scene

    Raises
    ------
    NJFError
        A missing or broken file, a model whose code the viewer cannot drive or that does not
        fit its network, handle regions that do not transfer, ``uv`` with a deformation model.
    """
    from njf.checkpoint import read_description

    if sum(x is not None for x in (mesh_path, resolution, surface)) > 1:
        raise NJFError("open a mesh file or the critter at a resolution, not both")
    if uv is not None and uv not in UV_CHOICES:
        raise NJFError(f"unknown UV map {uv!r}; valid maps are {', '.join(UV_CHOICES)}")
    inference = inference or inference_options(True)
    say = progress or (lambda stage: None)
    kind = None if model_path is None else (read_description(model_path).get("z") or {}).get("kind")
    if uv is not None and kind not in (None, UV_MODEL_KIND):
        raise NJFError(f"{model_path}: a {kind} model deforms meshes; UV inspection (--uv) takes a mesh "
                       "and optionally a UV model")
    source = _mesh(mesh_path, resolution, surface, repair, say)
    if uv is not None or kind == UV_MODEL_KIND:
        return _uv_scene(model_path, source, uv, say, uv_fallback)
    if model_path is not None:
        return _model_scene(model_path, source, inference, say)
    return _untrained_scene(source or _mesh(None, "medium", None, False, say), inference, say)


# --------------------------------------------------------------------------
# Another triangulation of the same surface


def triangulations(scene: Scene) -> tuple[str, ...]:
    """What :func:`retriangulated` can swap ``scene``'s mesh for: the critter's other resolutions, then
    :data:`DECIMATED` and :data:`SUBDIVIDED` where the result stays between
    :data:`MIN_DECIMATED` and :data:`MAX_SUBDIVIDED` triangles."""
    from .cli import RESOLUTIONS

    m = scene.mesh.ops.n_faces
    critters = tuple(f"critter ({r})" for r in RESOLUTIONS if scene.resolution is not None and r != scene.resolution)
    return critters + ((DECIMATED,) if m // 4 >= MIN_DECIMATED else ()) + \
        ((SUBDIVIDED,) if 4 * m <= MAX_SUBDIVIDED else ())


def _retriangulate(V: np.ndarray, F: np.ndarray, choice: str, name: str) -> tuple[np.ndarray, np.ndarray]:
    """libigl's decimation (shortest edge collapsed to its midpoint, a quarter of the faces) or midpoint
    subdivision (:func:`igl.upsample`: the same piecewise-linear surface, 4x the faces), checked."""
    import igl

    from njf.mesh import check_solvable

    if choice == SUBDIVIDED:
        U, G = igl.upsample(V, F)
    else:
        U, G, _, _ = igl.decimate(np.asfortranarray(V), np.asfortranarray(F, dtype=np.int32), len(F) // 4)
    U, G = np.ascontiguousarray(U, dtype=np.float64), np.ascontiguousarray(G, dtype=np.int64)
    check_solvable(U, G, f"{name}, {choice}")
    return U, G


def retriangulated(scene: Scene, choice: str, inference: InferenceOptions | None = None,
                   progress: Callable[[str], None] | None = None) -> Scene:
    """``scene``'s model (or UV maps) on another triangulation of its surface.

    Parameters
    ----------
    scene : Scene
    choice : str
        One of :func:`triangulations` ``(scene)``.
    inference, progress
        As for :func:`open_scene`.

    Returns
    -------
    Scene
        The same model file (handle regions carried over by closest point, as for any other
        mesh) or, for a UV scene, the same map sources (the file's map does not carry over:
        SLIM instead).

    Raises
    ------
    NJFError
        An unknown choice, a mesh libigl cannot decimate, a result a Poisson solve cannot use.
    """
    offered = triangulations(scene)
    if choice not in offered:
        raise NJFError(f"cannot swap this mesh for {choice!r}; offered: {', '.join(offered) or 'nothing'}")
    uv = None  # a UV model's scene shows the model first again
    if scene.mode == "uv" and scene.model_path is None:
        uv = "slim" if scene.uv.initial == "file" else scene.uv.initial
    if choice.startswith("critter ("):
        return open_scene(model_path=scene.model_path, resolution=choice[len("critter ("):-1], inference=inference,
                          progress=progress, uv=uv)
    (progress or (lambda stage: None))(f"making the {choice.split(' (')[0]} mesh")
    V, F = _retriangulate(scene.mesh.V, scene.mesh.F, choice, scene.mesh_label)
    return open_scene(model_path=scene.model_path, inference=inference, progress=progress, uv=uv,
                      surface=Surface(V, F, f"{scene.mesh_label}, {choice.split(' (')[0]}"))
