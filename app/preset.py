"""Presets: a figure's scene in one human-editable JSON file, ``presets/NAME/preset.json``.

A preset names everything one figure needs: the mesh, the methods to compare, the
handle or pose configurations, the camera views, an overlay with its colormap range,
and the look (material, colour, ground, background, resolution, supersampling,
turntable). ``python main.py render NAME --out DIR`` renders it (:mod:`app.render`);
``python main.py view --preset NAME`` opens it in the viewer, whose panel saves the
current scene as a preset again.

The schema (every key is checked; an unknown key is an error that lists the valid ones)::

    {
      "format": "njf-preset", "version": 1,
      "description": "free text",
      "mesh": {"critter": "medium"} | {"file": "mesh.obj", "repair": false}
              | {"patch": {"kind": "bumpy", "n": 2000, "seed": 0}} | {"training": true},
      "methods": [{"name": "njf", "label": "NJF", "model": "model.safetensors"},
                  {"name": "arap", "label": "ARAP", "model": "ground-truth"}],
      "configurations": {"rest": {}, "lift": {"head": [0.34, 0.45, 0.0]}},
      "views": {"front": {"eye": [x, y, z], "target": [x, y, z], "fov": 30},
                "framed": {"direction": [x, y, z], "fov": 30},
                "side": {"eye": [x, y, z], "target": [x, y, z], "ortho_height": 1.2},
                "saved": {"polyscope": {...polyscope's view JSON...}, "fov": 45}},
      "overlay": {"name": "vertex error", "colormap": "njf-reds", "range": [0, 5]} | null,
      "material": "njf-figure", "color": [0.86, 0.82, 0.75], "smooth": true, "edge_width": 0,
      "ground": "none" | "tile" | "tile_reflection" | "shadow_only",
      "background": [1, 1, 1] | "transparent",
      "resolution": [1600, 1200], "supersample": 2,
      "turntable": {"frames": 0, "mp4": false, "fps": 24, "degrees": 360},
      "extents": {"low": [x, y, z], "high": [x, y, z]} | null
    }

* Paths are relative to the preset's folder. ``{"training": true}`` is the training mesh
  stored in the first model's file (the global-MLP baseline runs on no other).
* A method's ``model`` is a model file, or ``"ground-truth"``: libigl ARAP run to
  convergence for the same handles or pose (:mod:`app.groundtruth`); for UV models SLIM
  (or ``"lscm"``). Its handles come from the first model file.
* A configuration maps handle names to target positions (``predict --handles``: unnamed
  handles stay at rest) or pose parameters to values (``predict --pose``); without any,
  one configuration ``default`` (rest pose) is rendered. UV presets take none.
* A ``direction`` view is framed automatically around every rendered shape; without views,
  the renderer uses one such view, ``default``. A view with ``ortho_height`` is orthographic:
  its image spans that many world units from bottom to top (see :class:`app.views.View`).
* Names of methods, configurations and views make file names: letters, digits, ``-``,
  ``_`` and ``.``; ``composite`` is reserved.
* ``extents`` pins the scene box for clip and ground planes; by default the renderer
  takes the box around every shape it renders.

:func:`load_preset` checks all of it, and that every file exists and every model's code
fits the configurations, before anything is rendered. :func:`preset_from_state` and
:func:`apply_preset` take a live :class:`app.state.ViewerState` to a preset and back.
"""
from __future__ import annotations

import functools
import json
import os
import re
import weakref
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from njf.atomic import write_bytes_atomic
from njf.errors import NJFError, OptionsError
from njf.files import existing_name, read_json, typed_path, what_is_at
from njf.options import check_keys, finite_number, finite_numbers, one_of, options_from_dict

from . import ROOT, overlays
from .shaders import colormap_names, material_kinds
from .views import View

FORMAT, VERSION = "njf-preset", 1
#: The shipped presets, one folder each.
PRESETS = ROOT / "presets"
FILE_NAME = "preset.json"
#: The reference methods: ARAP for deformation models, SLIM for UV models; LSCM for UV models.
GROUND_TRUTH, LSCM = "ground-truth", "lscm"
GROUNDS = ("none", "tile", "tile_reflection", "shadow_only")
TRANSPARENT = "transparent"
DEFAULT_CONFIGURATION = "default"
#: Reserved: composites are ``{view}_{configuration}_composite.png``.
COMPOSITE = "composite"
#: Overlays of UV maps (drawn on the 3D patch and its 2D layout).
UV_OVERLAYS = ("distortion", "inverted")
MAX_RESOLUTION = 8192
#: A turntable is a figure's orbit, not a film: a minute at 60 frames a second at most.
MAX_TURNTABLE_FRAMES = 3600
MAX_FPS = 240
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_TOP_KEYS = ("format", "version", "description", "mesh", "methods", "configurations", "views", "overlay",
             "material", "color", "smooth", "edge_width", "ground", "background", "resolution", "supersample",
             "turntable", "extents")
_MESH_KINDS = ("critter", "file", "patch", "training")


@dataclass(frozen=True)
class Patch:
    """A procedural disk patch (:func:`njf.shapes.patch`)."""

    kind: str = "bumpy"
    n: int = 2000
    seed: int = 0


@dataclass(frozen=True)
class MeshSource:
    """Where the mesh comes from: exactly one of ``critter``, ``file``, ``patch`` or ``training``.

    Attributes
    ----------
    critter : str or None
        A resolution of :func:`njf.shapes.critter`.
    file : Path or None
        A mesh file (absolute once loaded).
    repair : bool
        Repair the file's blocking problems (:func:`njf.mesh.load_checked`).
    patch : Patch or None
    training : bool
        The training mesh stored in the first model file.
    """

    critter: str | None = None
    file: Path | None = None
    repair: bool = False
    patch: Patch | None = None
    training: bool = False

    @property
    def kind(self) -> str:
        return next(k for k in _MESH_KINDS if getattr(self, k) not in (None, False))

    @property
    def label(self) -> str:
        """The mesh's name in messages."""
        return {"critter": f"the critter ({self.critter})", "file": str(self.file),
                "patch": f"the {self.patch.kind if self.patch else ''} patch", "training": "the training mesh"}[self.kind]


@dataclass(frozen=True)
class Method:
    """One column of a comparison: a model file or a reference solver.

    Attributes
    ----------
    name : str
        Used in file names.
    label : str
        Printed under the image in composites.
    model : Path or str
        A model file (absolute once loaded), or :data:`GROUND_TRUTH` / :data:`LSCM`.
    color : (3,) tuple of float or None
        Surface colour of this method (default: the preset's).
    """

    name: str
    label: str
    model: Path | str
    color: tuple[float, float, float] | None = None

    @property
    def reference(self) -> bool:
        """A solver, not a model file."""
        return isinstance(self.model, str)


@dataclass(frozen=True)
class Overlay:
    """A per-face or per-vertex quantity drawn with a fixed colormap range (see :mod:`app.overlays`).

    ``range`` defaults to the overlay's own fixed range; for ``distortion`` its upper end is the threshold.
    """

    name: str
    colormap: str = "njf-reds"
    range: tuple[float, float] | None = None

    def vminmax(self) -> tuple[float, float]:
        """The colormap range."""
        if self.range is not None:
            return self.range
        return {"distortion": (1.0, 10.0), "inverted": (0.0, 1.0), "jacobian error": overlays.JACOBIAN_ERROR_RANGE,
                "vertex error": overlays.VERTEX_ERROR_RANGE}[self.name]

    def ticks(self) -> tuple[float, ...] | None:
        """The colorbar's ticks: a 0/1 overlay's two values (it had ticks at 0.2 to 0.8, values it never takes);
        ``None``, matplotlib's."""
        return self.vminmax() if self.name == "inverted" else None


@dataclass(frozen=True)
class Turntable:
    """Frames of the camera orbiting the scene's vertical axis, optionally an MP4 of them."""

    frames: int = 0
    mp4: bool = False
    fps: int = 24
    degrees: float = 360.0


@dataclass(frozen=True)
class Preset:
    """A loaded, validated preset (paths absolute). See the module docstring for the file format.

    Attributes
    ----------
    path : Path or None
        The ``preset.json`` it was read from.
    mesh : MeshSource
    methods : tuple of Method
    configurations : dict of str to dict
        Name -> handle targets ``{name: [x, y, z]}`` or pose values ``{name: value}``.
    views : dict of str to View
        Empty: the renderer frames the scene itself (view ``default``).
    overlay : Overlay or None
    material : str
    color : (3,) tuple of float
    smooth : bool
    edge_width : float
        Wireframe width (0: none).
    ground : str
        One of :data:`GROUNDS`.
    background : (3,) tuple of float or "transparent"
    resolution : (int, int)
        Width and height in pixels.
    supersample : int
        Rendered at this many times the resolution per axis, then downsampled.
    turntable : Turntable
    extents : ((3,), (3,)) tuple or None
    description : str
    """

    mesh: MeshSource
    methods: tuple[Method, ...]
    configurations: dict = field(default_factory=lambda: {DEFAULT_CONFIGURATION: {}})
    views: dict = field(default_factory=dict)
    overlay: Overlay | None = None
    material: str = "njf-figure"
    color: tuple[float, float, float] = (0.86, 0.82, 0.75)
    smooth: bool = True
    edge_width: float = 0.0
    ground: str = "shadow_only"
    background: tuple[float, float, float] | str = (1.0, 1.0, 1.0)
    resolution: tuple[int, int] = (1600, 1200)
    supersample: int = 2
    turntable: Turntable = Turntable()
    extents: tuple | None = None
    description: str = ""
    path: Path | None = field(default=None, compare=False)

    @property
    def folder(self) -> Path | None:
        return None if self.path is None else self.path.parent

    @property
    def models(self) -> tuple[Method, ...]:
        """The methods with a model file, in order."""
        return tuple(m for m in self.methods if not m.reference)

    @property
    def transparent(self) -> bool:
        return self.background == TRANSPARENT


# ---------------------------------------------------------------------------
# Parsing


def _color(value, what: str) -> tuple[float, float, float]:
    c = finite_numbers(value, 3, what)
    if not all(0.0 <= v <= 1.0 for v in c):
        raise OptionsError(f"{what} must hold 3 numbers in [0, 1], got {value!r}")
    return c


def _name(value, what: str) -> str:
    if not isinstance(value, str) or not _NAME.match(value):
        raise OptionsError(f"{what} must be a name of letters, digits, '-', '_' or '.', got {value!r}")
    return value


def _object(value, what: str) -> dict:
    if not isinstance(value, dict):
        raise OptionsError(f"{what} must be a JSON object, got {value!r}")
    return value


def _file(value, folder: Path, what: str) -> Path:
    if not isinstance(value, str) or not value:
        raise OptionsError(f"{what} must be a file name, got {value!r}")
    try:
        path = (folder / existing_name(value)).resolve()
    except FileNotFoundError as e:
        raise OptionsError(f"{what}: no such file {value!r} ({e.strerror})") from None
    if (kind := what_is_at(path)) is not None:  # a folder or /dev/zero read as "no such file"
        raise OptionsError(f"{what}: {value} is {kind}, not a file (looked for {path})")
    if not path.is_file():
        raise OptionsError(f"{what}: no such file {value} (looked for {path})")
    return path


def _mesh(d, folder: Path) -> MeshSource:
    from njf.shapes import CRITTER_RESOLUTIONS, patch_problem

    d = _object(d, "mesh")
    check_keys(d, (*_MESH_KINDS, "repair"), "mesh")
    kinds = [k for k in _MESH_KINDS if k in d]
    if len(kinds) != 1:
        raise OptionsError(f"mesh must name exactly one of {', '.join(_MESH_KINDS)}, got {', '.join(kinds) or 'none'}")
    if "repair" in d and kinds != ["file"]:
        raise OptionsError("mesh: 'repair' applies to a mesh file only")
    kind = kinds[0]
    if kind == "critter":
        return MeshSource(critter=one_of(d["critter"], CRITTER_RESOLUTIONS, "mesh.critter"))
    if kind == "file":
        repair = d.get("repair", False)
        if not isinstance(repair, bool):
            raise OptionsError(f"mesh.repair must be true or false, got {repair!r}")
        return MeshSource(file=_file(d["file"], folder, "mesh.file"), repair=repair)
    if kind == "patch":
        patch = options_from_dict(Patch, _object(d["patch"], "mesh.patch"), "mesh.patch")
        problem = patch_problem(patch.kind, patch.n, patch.seed)  # a seed of -1 was numpy's traceback in render
        if problem:
            raise OptionsError(f"mesh.patch: {problem}")
        return MeshSource(patch=patch)
    if d["training"] is not True:
        raise OptionsError(f"mesh.training must be true, got {d['training']!r}")
    return MeshSource(training=True)


def label_font() -> str:
    """The file of the figures' label font: matplotlib's DejaVu Sans, which the colorbars use too (PIL's built-in
    font drew σ, é, ≤, — and ₁ as boxes)."""
    from matplotlib import font_manager

    return font_manager.findfont(font_manager.FontProperties(family="DejaVu Sans"), fallback_to_default=True)


@functools.lru_cache(maxsize=1)
def _label_glyphs() -> frozenset:
    from matplotlib.ft2font import FT2Font

    return frozenset(FT2Font(label_font()).get_charmap())


def _label(value, what: str) -> str:
    """A method's label: one line of characters the label font draws (others came out as boxes, a newline cut the
    second line off)."""
    if not isinstance(value, str):
        raise OptionsError(f"{what} must be a string, got {value!r}")
    if any(not ch.isprintable() for ch in value):
        raise OptionsError(f"{what} must be one line of printable characters, got {value!r}")
    missing = sorted({ch for ch in value if ord(ch) not in _label_glyphs()})
    if missing:
        raise OptionsError(f"{what}: the label font (DejaVu Sans) has no glyph for {', '.join(map(repr, missing))}, "
                           f"which would show as boxes; got {value!r}")
    return value


def _methods(items, folder: Path) -> tuple[Method, ...]:
    if not isinstance(items, list) or not items:
        raise OptionsError(f"methods must be a non-empty list of {{name, label, model}} objects, got {items!r}")
    methods = []
    for k, d in enumerate(items):
        what = f"methods[{k}]"
        d = _object(d, what)
        check_keys(d, ("name", "label", "model", "color"), what)
        name = _name(d.get("name"), f"{what}.name")
        if name == COMPOSITE:
            raise OptionsError(f"{what}.name: {COMPOSITE!r} is reserved for the composite images")
        label = _label(d.get("label", name), f"{what}.label")
        model = d.get("model")
        if model not in (GROUND_TRUTH, LSCM):
            model = _file(model, folder, f"{what}.model")
        color = None if d.get("color") is None else _color(d["color"], f"{what}.color")
        methods.append(Method(name, label, model, color))
    names = [m.name for m in methods]
    if len(set(names)) != len(names):
        raise OptionsError(f"methods: names must be unique, got {', '.join(names)}")
    return tuple(methods)


def _configurations(d) -> dict:
    if d is None:
        return {DEFAULT_CONFIGURATION: {}}
    d = _object(d, "configurations")
    if not d:
        raise OptionsError("configurations must name at least one configuration (or be left out)")
    for name, values in d.items():
        _name(name, "a configuration name")
        _object(values, f"configurations.{name}")
    return dict(d)


def _views(d) -> dict:
    d = _object(d or {}, "views")
    return {_name(name, "a view name"): View.from_dict(v, f"views.{name}") for name, v in d.items()}


def _overlay(d) -> Overlay | None:
    if d is None:
        return None
    d = _object(d, "overlay")
    check_keys(d, ("name", "colormap", "range"), "overlay")
    name = one_of(d.get("name"), overlays.OVERLAYS, "overlay.name")
    colormap = one_of(d.get("colormap", Overlay.colormap), colormap_names(), "overlay.colormap",
                      " (the colorbar reads the same file)")
    rng = None
    if d.get("range") is not None:
        rng = finite_numbers(d["range"], 2, "overlay.range")
        if not rng[0] < rng[1]:
            raise OptionsError(f"overlay.range must be [low, high] with low < high, got {d['range']!r}")
        if name == "distortion" and rng[0] != 1.0:  # render drew [2, 5] where the viewer showed and saved [1, 5]
            raise OptionsError(f"overlay.range of distortion must be [1, threshold] (max(s1, 1/s2) is at least 1, "
                               f"and the viewer draws it from 1), got {d['range']!r}")
    return Overlay(name, colormap, rng)


def check_turntable(turntable: Turntable) -> Turntable:
    """``turntable`` if its numbers are in range (a preset's, or one with ``render``'s overrides).

    Raises
    ------
    OptionsError
        Frames outside 0..3,600 (fewer than 2 for an MP4), fps outside 1..240, non-finite degrees.
    """
    if (not 0 <= turntable.frames <= MAX_TURNTABLE_FRAMES or not 1 <= turntable.fps <= MAX_FPS
            or (turntable.mp4 and turntable.frames < 2)):
        raise OptionsError(f"turntable: frames must be 0 to {MAX_TURNTABLE_FRAMES:,} (at least 2 for an mp4; "
                           f"render --turntable N sets them) and fps 1 to {MAX_FPS}, got {turntable.frames} frames "
                           f"at {turntable.fps} fps{' (mp4)' if turntable.mp4 else ''}")
    finite_number(turntable.degrees, "turntable.degrees")
    return turntable


def parse_resolution(value, what: str = "resolution") -> tuple[int, int]:
    if (not isinstance(value, list) or len(value) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and 16 <= v <= MAX_RESOLUTION for v in value)):
        raise OptionsError(f"{what} must be [width, height] in pixels, each 16 to {MAX_RESOLUTION}, got {value!r}")
    return tuple(value)


def _extents(d):
    if d is None:
        return None
    d = _object(d, "extents")
    check_keys(d, ("low", "high"), "extents")
    low, high = finite_numbers(d.get("low"), 3, "extents.low"), finite_numbers(d.get("high"), 3, "extents.high")
    if not all(a < b for a, b in zip(low, high)):
        raise OptionsError(f"extents: low must be below high on every axis, got {low} and {high}")
    return low, high


def from_dict(d: dict, folder: Path) -> Preset:
    """Build a :class:`Preset` from its JSON object; relative paths are resolved against ``folder``.

    Raises
    ------
    OptionsError
        An unknown key (listing the valid ones), a missing file, a malformed value.
    """
    d = _object(d, "the preset")
    check_keys(d, _TOP_KEYS, "preset")
    if d.get("format") != FORMAT:
        raise OptionsError(f"not a preset: format is {d.get('format')!r}, expected {FORMAT!r}")
    if type(d.get("version")) is not int or d["version"] != VERSION:  # true == 1 in Python
        raise OptionsError(f"preset version {d.get('version')!r} is not supported (this version reads {VERSION})")
    for key in ("mesh", "methods"):
        if key not in d:
            raise OptionsError(f"preset: {key!r} is required")
    kinds = material_kinds()
    material = one_of(d.get("material", Preset.material), kinds, "material")
    ground = one_of(d.get("ground", Preset.ground), GROUNDS, "ground")
    background = d.get("background", list(Preset.background))
    background = TRANSPARENT if background == TRANSPARENT else _color(background, "background (or \"transparent\")")
    supersample = d.get("supersample", Preset.supersample)
    if isinstance(supersample, bool) or not isinstance(supersample, int) or not 1 <= supersample <= 4:
        raise OptionsError(f"supersample must be an integer from 1 to 4, got {supersample!r}")
    turntable = options_from_dict(Turntable, _object(d.get("turntable", {}), "turntable"), "turntable")
    check_turntable(turntable)
    smooth = d.get("smooth", True)
    if not isinstance(smooth, bool):
        raise OptionsError(f"smooth must be true or false, got {smooth!r}")
    description = d.get("description", "")
    if not isinstance(description, str):
        raise OptionsError(f"description must be a string, got {description!r}")
    edge_width = finite_number(d.get("edge_width", 0.0), "edge_width")
    if edge_width < 0:  # it was clamped to 0 without a word: no edges drawn
        raise OptionsError(f"edge_width must be at least 0 (0: no edges), got {edge_width!r}")
    preset = Preset(
        mesh=_mesh(d["mesh"], folder), methods=_methods(d["methods"], folder),
        configurations=_configurations(d.get("configurations")), views=_views(d.get("views")),
        overlay=_overlay(d.get("overlay")), material=material,
        color=_color(d.get("color", list(Preset.color)), "color"), smooth=smooth, edge_width=edge_width,
        ground=ground, background=background, resolution=parse_resolution(d.get("resolution", list(Preset.resolution))),
        supersample=supersample, turntable=turntable, extents=_extents(d.get("extents")), description=description)
    if preset.overlay is not None and kinds[material] != "blendable":
        raise OptionsError(f"material {material!r} is a single-image matcap, which drops the overlay's colours; "
                           f"use a blendable one ({', '.join(k for k, v in kinds.items() if v == 'blendable')})")
    return preset


def to_dict(preset: Preset, folder) -> dict:
    """The JSON object of ``preset`` with paths relative to ``folder`` (:func:`from_dict` reads it back)."""
    folder = Path(folder).resolve()
    rel = lambda p: Path(os.path.relpath(p, folder)).as_posix()  # noqa: E731
    m = preset.mesh
    mesh = {"critter": {"critter": m.critter}, "file": {"file": rel(m.file) if m.file else None, "repair": m.repair},
            "patch": {"patch": asdict(m.patch) if m.patch else None}, "training": {"training": True}}[m.kind]
    methods = [{"name": x.name, "label": x.label, "model": x.model if x.reference else rel(x.model),
                **({"color": list(x.color)} if x.color else {})} for x in preset.methods]
    ov = preset.overlay
    return {
        "format": FORMAT, "version": VERSION, "description": preset.description, "mesh": mesh, "methods": methods,
        "configurations": preset.configurations, "views": {k: v.to_dict() for k, v in preset.views.items()},
        "overlay": None if ov is None else {"name": ov.name, "colormap": ov.colormap,
                                            "range": None if ov.range is None else list(ov.range)},
        "material": preset.material, "color": list(preset.color), "smooth": preset.smooth,
        "edge_width": preset.edge_width, "ground": preset.ground,
        "background": preset.background if preset.transparent else list(preset.background),
        "resolution": list(preset.resolution), "supersample": preset.supersample,
        "turntable": asdict(preset.turntable),
        "extents": None if preset.extents is None else {"low": list(preset.extents[0]),
                                                        "high": list(preset.extents[1])},
    }


# ---------------------------------------------------------------------------
# Files


def preset_file(path_or_name) -> Path:
    """``preset.json`` of a shipped preset's name, a preset folder, or the file itself."""
    p = Path(path_or_name)
    if p.suffix.lower() == ".json":
        return p
    if p.is_dir():
        return p / FILE_NAME
    if len(p.parts) == 1 and (PRESETS / p).is_dir():
        return PRESETS / p / FILE_NAME
    return p / FILE_NAME


def load_preset(path_or_name) -> Preset:
    """Read and validate a preset: its schema, that every file exists, that the configurations fit every model.

    Parameters
    ----------
    path_or_name : path-like or str
        A shipped preset's name (``critter-arap``), a preset folder, or a ``.json`` file.

    Raises
    ------
    NJFError
        One line naming the file and the problem.
    """
    path = preset_file(path_or_name)
    if (what := what_is_at(path)) is not None:  # a named pipe read as "no such preset"
        raise NJFError(f"{path}: not a preset file ({what})")
    if not path.is_file():
        shipped = sorted(p.name for p in PRESETS.iterdir() if (p / FILE_NAME).is_file()) if PRESETS.is_dir() else []
        raise NJFError(f"{path}: no such preset (shipped presets: {', '.join(shipped) or 'none'})")
    d = read_json(path, NJFError)
    try:
        preset = replace(from_dict(d, path.parent.resolve()), path=path.resolve())
        check_models(preset)
    except NJFError as e:
        raise NJFError(f"{path}: {e}") from None
    return preset


def save_preset(path, preset: Preset) -> Path:
    """Write ``preset`` atomically to ``path`` (a ``.json`` file, or a folder for ``folder/preset.json``).

    Paths inside are written relative to the file's folder. Returns the file written.
    """
    path = _written_file(path)
    try:
        text = json.dumps(to_dict(preset, path.parent), indent=2, allow_nan=False) + "\n"
    except ValueError:  # NaN or infinity: Python would write them, no JSON reader takes them back
        raise NJFError(f"{path}: not saved, the preset holds a number that is not finite") from None
    write_bytes_atomic(path, text.encode())
    return path


def _written_file(path) -> Path:
    """The file saving to ``path`` writes: ``path`` itself if it ends in ``.json``, else ``path/preset.json``
    (never a shipped preset's by its bare name, unlike :func:`preset_file`)."""
    path = Path(path)
    return path if path.suffix.lower() == ".json" else path / FILE_NAME


def descriptions(preset: Preset) -> dict[str, dict]:
    """Method name -> model description (:func:`njf.checkpoint.read_description`) of every model method."""
    from njf.checkpoint import read_description

    return {m.name: read_description(m.model) for m in preset.models}


def model_kind(preset: Preset) -> str:
    """``"handles"``, ``"pose"`` or ``"pointnet"`` (UV): the code of the preset's models (all the same)."""
    kinds = {name: (d.get("z") or {}).get("kind", "raw") for name, d in descriptions(preset).items()}
    if not kinds:
        raise OptionsError("methods: at least one method needs a model file: a deformation model, whose handles or "
                           "pose the ARAP reference takes, or a UV model for SLIM and LSCM to be compared with")
    if len(set(kinds.values())) > 1:
        raise OptionsError(f"methods: the models' codes differ ({', '.join(f'{k}: {v}' for k, v in kinds.items())})")
    return next(iter(kinds.values()))


def check_models(preset: Preset) -> None:
    """Every model file readable and of one kind, every configuration a valid code for each, references that fit.

    Raises
    ------
    NJFError
    """
    from njf.evaluate import code_from

    kind = model_kind(preset)
    if kind not in ("handles", "pose", "pointnet"):
        raise OptionsError(f"methods: models with a {kind!r} code cannot be rendered (handles, pose or UV models)")
    uv = kind == "pointnet"
    for m in preset.methods:
        if m.model == LSCM and not uv:
            raise OptionsError(f"methods.{m.name}: {LSCM!r} is a reference for UV models only")
    if uv:
        if preset.configurations != {DEFAULT_CONFIGURATION: {}}:
            raise OptionsError("configurations: UV models take no handles or pose; leave configurations out")
        if preset.overlay is not None and preset.overlay.name not in UV_OVERLAYS:
            raise OptionsError(f"overlay.name: UV presets show {', '.join(UV_OVERLAYS)}, got {preset.overlay.name!r}")
        return
    for name, desc in descriptions(preset).items():
        for config, values in preset.configurations.items():
            try:
                code_from(desc["z"], desc["z_dim"], **{kind: values})
            except NJFError as e:
                raise OptionsError(f"configurations.{config} for method {name}: "
                                   f"{str(e).replace(f'--{kind}', kind)}") from None


# ---------------------------------------------------------------------------
# The viewer


def scene_mesh(scene) -> MeshSource:
    """The mesh source of an open :class:`app.scene.Scene`: its file, the critter, or the model's training mesh.

    Raises
    ------
    NJFError
        A mesh that exists only in the viewer (another triangulation made there).
    """
    from njf.checkpoint import read_description

    if scene.mesh_path is not None:
        return MeshSource(file=Path(scene.mesh_path).resolve(), repair=scene.repaired)
    if scene.resolution is not None:
        return MeshSource(critter=scene.resolution)
    if scene.model_path is not None and read_description(scene.model_path).get("mesh_hash") == scene.mesh.hash:
        return MeshSource(training=True)
    raise NJFError(f"{scene.mesh_label} exists only in the viewer; a preset needs a mesh file, the critter or "
                   f"the model's training mesh")


def preset_from_state(state, views: dict[str, View], base: Preset | None = None,
                      configuration: str = "current") -> Preset:
    """The scene on screen as a preset: its mesh and model, the current handles or pose, overlay and views.

    Parameters
    ----------
    state : app.state.ViewerState
    views : dict of str to View
        Named views to store (at least the current camera).
    base : Preset, optional
        Look settings (material, ground, resolution, ...) to keep, e.g. of the preset the scene came from.
    configuration : str
        Name of the stored configuration.

    Raises
    ------
    NJFError
        The scene's model is the untrained default (no file to refer to).
    """
    scene = state.scene
    if state.mode not in ("handles", "pose"):  # first: a UV scene without a model was told to open "a model"
        raise NJFError("UV scenes are not saved from the viewer; write the preset by hand (see presets/uv-patches)")
    if scene.model_path is None:
        raise NJFError("the untrained default model has no file for a preset to name; open a model first")
    methods = [Method("njf", "NJF", Path(scene.model_path).resolve())]
    if state.show_ground_truth:
        methods.append(Method("arap", "ARAP (ground truth)", GROUND_TRUTH))
    if state.mode == "handles":
        values = {h.name: state.targets[i].tolist() for i, h in enumerate(scene.handles)}
    else:
        values = {p.name: float(state.values[i]) for i, p in enumerate(scene.parameters)}
    overlay = None
    if state.overlay is not None:
        rng = (1.0, float(state.threshold)) if state.overlay == "distortion" else state.overlay_range
        overlay = Overlay(state.overlay, state.overlay_cmap, rng)
    kept = base or Preset(MeshSource(critter="medium"), ())
    material = kept.material
    if overlay is not None and material_kinds()[material] != "blendable":
        material = Preset.material  # a static matcap would hide the overlay
    # The base preset's description told its own configurations and mesh, which this one replaces ("The pose model
    # on the medium critter..." stayed on a preset of the coarse critter in another pose).
    description = f"Saved from the viewer: {scene.label}, configuration {configuration!r}."
    return replace(kept, mesh=scene_mesh(scene), methods=tuple(methods), configurations={configuration: values},
                   views=dict(views), overlay=overlay, material=material, path=None, description=description)


def scene_arguments(preset: Preset) -> dict:
    """The :func:`app.scene.open_scene` arguments (``mesh_path``, ``model_path``, ``resolution``, ``repair``)
    of a preset's first model on its mesh.

    Raises
    ------
    NJFError
        A procedural patch (the viewer opens the critter, files and training meshes), or no model.
    """
    if not preset.models:
        raise NJFError("this preset names no model file for the viewer to open")
    m = preset.mesh
    if m.patch is not None:
        raise NJFError("the viewer opens presets on the critter, a mesh file or a model's training mesh; "
                       "render this one with python main.py render")
    return {"mesh_path": m.file, "model_path": preset.models[0].model, "resolution": m.critter, "repair": m.repair}


def apply_preset(state, preset: Preset, configuration: str | None = None) -> None:
    """Set the state's handles or pose (one undo step), overlay and ground truth from ``preset``.

    The state must show the preset's scene (:func:`scene_arguments`).

    Parameters
    ----------
    state : app.state.ViewerState
    preset : Preset
    configuration : str, optional
        Which configuration (default: the first).

    Raises
    ------
    NJFError
        An unknown configuration, or one that does not fit the open model.
    """
    from njf.evaluate import code_from

    from .state import WARNING

    ov = preset.overlay
    if ov is not None and ov.name == "distortion":  # its range's top is the threshold, in every scene
        state.set_threshold(ov.vminmax()[1])
    if state.mode == "uv":
        _apply_uv(state, preset)
        return
    name = configuration or next(iter(preset.configurations))
    if name not in preset.configurations:
        raise OptionsError(f"unknown configuration {name!r}; valid configurations are "
                           f"{', '.join(preset.configurations)}")
    scene, values = state.scene, preset.configurations[name]
    z = code_from(scene.z_spec, len(scene.rest_code()), **{state.mode: values})
    state.begin_gesture()
    if state.mode == "handles":
        selected = state.selected
        for i, target in enumerate(np.asarray(z).reshape(-1, 3)):
            state.select(i)
            state.drag_to(target)
        state.select(selected)
    else:
        for i, value in enumerate(z):
            p = scene.parameters[i]
            if not p.min <= value <= p.max:  # render predicts it as given: say that the viewer's slider cannot
                state.say(f"{name}: pose {p.name!r} = {value:.4g} is outside its slider range [{p.min:.4g}, "
                          f"{p.max:.4g}]; shown at {min(max(value, p.min), p.max):.4g}", WARNING)
            state.set_parameter(i, float(value))
    state.end_gesture()
    state.set_ground_truth(any(m.model == GROUND_TRUTH for m in preset.methods))
    if ov is None:
        state.set_overlay(None)
    else:  # the threshold is distortion's range
        state.set_overlay(ov.name, ov.colormap, None if ov.name == "distortion" else ov.range)


def _apply_uv(state, preset: Preset) -> None:
    """A UV preset in a UV scene (it has no configurations): the first method's map is shown, compared with the
    second's (SLIM for ``ground-truth``, LSCM, or the model), coloured by distortion if the preset's overlay is."""
    uv, sources = state.uv, {GROUND_TRUTH: "slim", LSCM: "lscm"}
    shown = [s for s in (sources.get(m.model, "model") for m in preset.methods) if s in uv.sources]
    if shown:
        uv.set_source(shown[0])
        uv.set_compare(next((s for s in shown[1:] if s != shown[0]), None))
    if preset.overlay is not None and preset.overlay.name == "distortion":
        uv.set_style("distortion")


class PresetSession:
    """What the viewer's preset panel remembers for one :class:`app.state.ViewerState` (plain Python).

    Attributes
    ----------
    preset : Preset or None
        The preset the scene came from; saving keeps its look (material, ground, resolution, ...).
    views : dict of str to View
        Named views saved in this session (they go into a saved preset).
    path : str
        The panel's preset field.
    view_name : str
        The panel's view-name field.
    """

    def __init__(self):
        self.preset: Preset | None = None
        self.views: dict[str, View] = {}
        self.path = ""
        self.view_name = "view"
        self.confirming: Path | None = None
        self._pending: tuple[Preset, object, dict] | None = None

    def adopt(self, state, preset: Preset) -> View | None:
        """Take ``preset`` as the scene's preset and apply it to ``state`` (which shows its scene).

        Returns its first view, for the window to restore (``None``: it has none).
        """
        from .views import request

        apply_preset(state, preset)
        self.preset, self.views = preset, dict(preset.views)
        self.path = str(preset.folder or self.path)
        view = next(iter(preset.views.values()), None)
        if view is not None:
            request(view)
        return view

    def open(self, state, path) -> None:
        """Load a preset and start opening its scene in the background; :meth:`poll` applies it once open.

        Raises
        ------
        NJFError
            The preset does not load, or names a scene the viewer cannot open.
        """
        preset = load_preset(typed_path(path))
        args = scene_arguments(preset)
        state.open(args["mesh_path"], args["model_path"], args["resolution"], args["repair"])
        self._pending = (preset, state.scene, args)

    @property
    def opening(self) -> bool:
        return self._pending is not None

    def poll(self, state) -> Preset | None:
        """Once the scene asked for by :meth:`open` is shown, :meth:`adopt` the preset and return it.

        A scene that failed to open drops the request (the state's messages say why).
        """
        if self._pending is None:
            return None
        preset, before, args = self._pending
        if state.scene is before:
            if state.loading is None:
                self._pending = None
            return None
        if not _opened(state.scene, args):  # another scene came first (a swap started before): keep waiting
            self._pending = (preset, state.scene, args)
            return None
        self._pending = None
        self.adopt(state, preset)
        return preset

    def save_view(self, name: str, view: View) -> None:
        """Remember ``view`` as ``name`` (a file-name-safe name; an existing one is replaced)."""
        self.views[_name(name.strip(), "a view name")] = view

    def save(self, state, path, current: View) -> Path | None:
        """Save the scene as a preset at ``path`` (folder or ``.json``) with the session's views, or
        ``current`` (named ``current``) if none was saved; returns the file written.

        An existing preset file (the one the scene came from, say) is replaced only when the same path is
        saved twice in a row: the first call writes nothing, sets :attr:`confirming` and returns ``None``.
        """
        target = _written_file(typed_path(path))
        asked, self.confirming = self.confirming, None  # a failure below asks nothing
        preset = preset_from_state(state, self.views or {"current": current}, self.preset)
        if target.exists() and asked != target:
            self.confirming = target
            return None
        written = save_preset(target, preset)
        self.preset, self.path = replace(preset, path=written.resolve()), str(written.parent)
        return written


def _opened(scene, args: dict) -> bool:
    """``scene`` is what :func:`scene_arguments`' ``args`` open (model file, and mesh file or critter)."""
    def same(a, b) -> bool:
        return (a is None) == (b is None) and (a is None or Path(a).resolve() == Path(b).resolve())

    return same(scene.model_path, args["model_path"]) and same(scene.mesh_path, args["mesh_path"]) \
        and scene.resolution == args["resolution"]


_sessions: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def session(state) -> PresetSession:
    """The :class:`PresetSession` of a viewer state (created on first use, dropped with the state)."""
    if state not in _sessions:
        _sessions[state] = PresetSession()
    return _sessions[state]
