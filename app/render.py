"""``python main.py render PRESET --out DIR``: a preset's figure, rendered headless (EGL), one command.

Everything is computed before anything is drawn (:func:`compute`): the mesh, each
model's prediction for each configuration (fp32, placed in the world frame as the
viewer places it, :func:`njf.evaluate.place`), the ARAP ground truth where a method
or the overlay asks for it, and the overlay values. A missing file, a configuration
that does not fit a model or a solve that fails therefore stops the command before
a single file is written (:func:`app.preset.load_preset` checks the files first of all).

Then, with the scene extents fixed to the box around every shape (:func:`app.views.fix_extents`,
so every method is framed, clipped and grounded identically), it writes into ``DIR``:

* ``{view}_{configuration}_{method}.png`` for every view x configuration x method;
* ``{view}_{configuration}_composite.png``: the methods side by side, labelled;
* ``colorbar.png`` when the preset has an overlay: matplotlib, with the colours read
  from the same colormap file polyscope draws with and the overlay's range, as wide
  as one image (at least 800 px);
* ``turntable/{configuration}_{method}/NNNN.png`` (and ``.mp4`` with ``--mp4``, which
  needs the ``video`` extra, imageio-ffmpeg): the first view orbiting the scene's
  vertical axis.

UV presets draw each method as the 3D patch (on its least-squares plane) with a
checkerboard of its UV map, and the flat 2D layout beside it, both in the same image.

Every file is written atomically; each one is printed as it is written.
Images are at most :data:`MAX_RENDER` pixels per side after supersampling: Mesa's llvmpipe
(the CPU OpenGL behind EGL here) refuses a 16385-pixel framebuffer. Measured on the 2-core
machine with the 20K-triangle critter, per 4096 x 3072 image: 3 s at 1x, 23 s at 2x, 109 s at
4x supersampling (2.8 GB peak memory); 8192 x 6144 at 2x: 80 s, 5.1 GB.
"""
from __future__ import annotations

import contextlib
import io
import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from njf.atomic import check_destination
from njf.cli import DefaultsHelpFormatter
from njf.errors import NJFError, OptionsError
from njf.operators import bbox_diagonal

from . import overlays, require_checkout, views
from .camera import box_corners, camera_basis, ortho_half_height
from .preset import COMPOSITE, GROUND_TRUTH, TRANSPARENT, Method, Preset, label_font, load_preset, model_kind
from .screenshots import straight_alpha
from .shaders import colormap_colors, write_png

#: Largest rendered side in pixels, supersampling included (Mesa llvmpipe's framebuffer limit).
MAX_RENDER = 16384
#: A shape reaching farther from the mesh's centre than this many diagonals (a handle target absurdly far) is
#: refused: no view frames it.
MAX_SPAN = 100.0
SHAPE, LAYOUT, LAYOUT_FLIPPED = "shape", "layout", "layout (flipped)"
DEFAULT_VIEW = "default"
_LABEL_COLOR, _LABEL_COLOR_ON_DARK = (38, 38, 38), (225, 225, 225)
#: The smallest a composite's label is drawn to fit under its image (22-pixel bands draw labels of 12).
MIN_LABEL_PX = 12
_CHECKERS = 16  # checkerboard squares across the patch
_CHECKER_COLORS = ((0.96, 0.96, 0.96), (0.45, 0.52, 0.66))
#: A colorbar image is 5:1, at 200 dpi when 1200 px wide (its text scales with it), and at least
#: ``_COLORBAR_MIN_WIDTH`` px wide so its 6-point tick labels stay legible (9 px tall there).
_COLORBAR_ASPECT, _COLORBAR_DPI_PER_PX, _COLORBAR_MIN_WIDTH = 5, 200 / 1200, 800
#: What a colorbar says it shows, per overlay.
COLORBAR_LABELS = {"distortion": "distortion max(σ1, 1/σ2)", "inverted": "folded triangles (1: folded)",
                   "jacobian error": "jacobian error ‖J − J_gt‖_F per triangle",
                   "vertex error": "vertex error (% of the ground truth's radius)"}
#: Where the bar sits in the colorbar image: left, bottom, width, height (figure fractions).
_COLORBAR_AXES = (0.05, 0.5, 0.9, 0.28)


@dataclass(frozen=True, eq=False)
class Shape:
    """One method's result for one configuration, ready to draw.

    Attributes
    ----------
    method : Method
    configuration : str
    X : (n, 3) float64
        Vertex positions drawn (the deformed mesh, or the UV patch on its plane).
    F : (m, 3) int64
    overlay : app.overlays.Overlay or None
        With the preset's colormap and range.
    uv : (n, 2) float64 or None
        The UV map (UV presets), scaled so the patch is about one unit wide.
    layout : (n, 3) float64 or None
        The flat 2D layout drawn beside the patch (UV presets).
    note : str
        One line for the console (the overlay's summary, ARAP's iteration count).
    """

    method: Method
    configuration: str
    X: np.ndarray
    F: np.ndarray
    overlay: overlays.Overlay | None = None
    uv: np.ndarray | None = None
    layout: np.ndarray | None = None
    note: str = ""


@dataclass(frozen=True, eq=False)
class Figure:
    """Every shape of a preset and the scene box they share.

    Attributes
    ----------
    preset : Preset
    shapes : dict of (str, str) to Shape
        ``(configuration, method name) -> Shape``.
    low, high : (3,) float64
        The scene extents.
    """

    preset: Preset
    shapes: dict
    low: np.ndarray
    high: np.ndarray

    def shape(self, configuration: str, method: Method) -> Shape:
        return self.shapes[(configuration, method.name)]


# ---------------------------------------------------------------------------
# Computing the shapes


def source_mesh(preset: Preset, first_model: tuple) -> tuple[np.ndarray, np.ndarray]:
    """``(V, F)`` of the preset's mesh source; ``first_model`` is ``load_model`` of its first model file."""
    m = preset.mesh
    if m.critter is not None:
        from njf.shapes import critter

        return critter(m.critter)
    if m.patch is not None:
        from njf.shapes import patch

        return patch(m.patch.kind, m.patch.n, m.patch.seed)
    if m.file is not None:
        from njf.mesh import load_checked

        V, F, _, _ = load_checked(m.file, repair=m.repair, repair_option='"repair": true in the preset\'s mesh')
        return V, F
    from njf.checkpoint import training_mesh

    return training_mesh(preset.models[0].model, first_model[2], "give the preset another mesh than training")


def _styled(overlay: overlays.Overlay, preset: Preset) -> overlays.Overlay:
    return replace(overlay, vminmax=preset.overlay.vminmax(), cmap=preset.overlay.colormap)


def _deformation_overlay(preset: Preset, mesh, X: np.ndarray, truth) -> overlays.Overlay | None:
    """The preset's overlay of the map ``X``; error overlays compare the *map*'s jacobians, as ``eval`` does."""
    spec = preset.overlay
    if spec is None:
        return None
    if spec.name == "distortion":
        shown = overlays.distortion(mesh, X, spec.vminmax()[1])
    elif spec.name == "inverted":
        shown = overlays.inverted(mesh, X)
    elif spec.name == "jacobian error":
        shown = overlays.jacobian_error(mesh, X, truth.X)
    else:
        shown = overlays.vertex_error(mesh, X, truth.X)
    return _styled(shown, preset)


def _settings_shown(options, other) -> str:
    """The fields of ``options`` that differ from ``other``'s, ``"energy spokes, tolerance 0.01"``."""
    return ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in vars(options).items() if getattr(other, k, None) != v)


@contextlib.contextmanager
def _naming_method(preset: Preset, method):
    """Put the preset's file and the method in front of an :class:`NJFError` about one method's model: "the critter
    (medium): the global-MLP baseline applies only to ..." named neither the preset nor the method."""
    try:
        yield
    except NJFError as e:
        raise type(e)(f"{_in_file(preset)}method {method.name!r}: {e}") from None


def _in_file(preset: Preset) -> str:
    """``"<preset.json>: "``, what a message about the preset starts with (nothing for a preset made in code)."""
    return f"{preset.path}: " if preset.path is not None else ""


def _deformation_shapes(preset: Preset, models: dict, V: np.ndarray, F: np.ndarray, kind: str, say) -> dict:
    from njf.evaluate import (code_from, ground_truth_options, live_predictor, outside_training, place, prepare_for,
                              regions_on)
    from njf.mesh import mesh_hash

    from .groundtruth import GroundTruthSolver, Problem

    # Every model's regions first: they refuse a mesh that is not a triangulation of the training surface,
    # which should not wait for the mesh's preparation (20 s for a 270K-triangle scan).
    hash_ = mesh_hash(V, F)
    regions = {}
    for m in preset.models:
        with _naming_method(preset, m):
            regions[m.name] = regions_on(models[m.name][1], models[m.name][2], V, hash_, preset.mesh.label,
                                         str(m.model))
    prepared, runs = {}, {}
    for m in preset.models:
        model, desc, _ = models[m.name]
        key = json.dumps(desc["features"], sort_keys=True)
        if key not in prepared:
            say(f"preparing the mesh ({len(F):,} triangles)")
            prepared[key] = prepare_for(desc, V, F)
        mesh = prepared[key]
        with _naming_method(preset, m):
            runs[m.name] = (live_predictor(model, desc, mesh, preset.mesh.label), desc, mesh, regions[m.name])
    _, ref_desc, ref_mesh, ref_regions = runs[preset.models[0].name]
    ref_spec = ref_desc["z"]
    need_truth = (any(m.model == GROUND_TRUTH for m in preset.methods)
                  or (preset.overlay is not None and preset.overlay.name in overlays.NEEDS_GROUND_TRUTH))
    solver = None
    if need_truth:
        rests = np.array([h["rest"] for h in ref_spec.get("handles", ())], dtype=np.float64).reshape(-1, 3)
        names = tuple(p["name"] for p in ref_spec.get("parameters", ()))
        settings = {m.name: ground_truth_options(runs[m.name][1], m.name) for m in preset.models}
        first = preset.models[0].name
        for other, s in settings.items():
            if s != settings[first]:
                say(f"note: the ground truth uses {first}'s ARAP settings ({_settings_shown(settings[first], s)}); "
                    f"{other} was trained on {_settings_shown(s, settings[first])}")
        solver = GroundTruthSolver(Problem(V, F, kind, ref_regions if kind == "handles" else {}, rests, names,
                                           settings[first]))
    shapes = {}
    for config, values in preset.configurations.items():
        truth = None
        if solver is not None:
            say(f"{config}: ARAP ground truth")
            truth = solver.solve(code_from(ref_spec, ref_desc["z_dim"], **{kind: values}))
            if not truth.converged:
                say(f"warning: {config}: ARAP stopped after {truth.iterations} iterations without converging")
        for m in preset.methods:
            if m.reference:
                X, mesh, note = truth.X, ref_mesh, f"ARAP, {truth.iterations} iterations"
            else:
                predictor, desc, mesh, regions = runs[m.name]
                z = code_from(desc["z"], desc["z_dim"], **{kind: values})
                for line in outside_training(desc, models[m.name][2], z):
                    say(f"note: {config}, {m.name}: {line}")
                X, note = place(predictor.predict(z), mesh, desc["z"], z, regions), ""
            shown = _deformation_overlay(preset, mesh, X, truth)
            if shown is not None:
                note = f"{note}; {shown.summary}" if note else shown.summary
            shapes[(config, m.name)] = Shape(m, config, X, F, shown, note=note)
    return shapes


def _uv_overlay(preset: Preset, mesh, UV: np.ndarray) -> overlays.Overlay | None:
    from njf.metrics import inverted_2d

    spec = preset.overlay
    if spec is None:
        return None
    if spec.name == "distortion":
        return _styled(overlays.distortion(mesh, UV, spec.vminmax()[1]), preset)
    flips = inverted_2d(mesh.solver.jacobians(UV))
    return _styled(overlays.Overlay("inverted", flips.astype(np.float64), "faces", (0.0, 1.0), "",
                                    f"{int(flips.sum())} inverted triangles"), preset)


def _reference_uv(method: Method, Va: np.ndarray, F: np.ndarray, areas: np.ndarray) -> np.ndarray:
    """SLIM (``ground-truth``, the UV data's own reference) or LSCM (:func:`njf.uvmap.reference_uv`),
    rotated onto the patch's projection; LSCM, whose scale is arbitrary, is scaled to the patch's area."""
    from njf.uvdata import procrustes_2d
    from njf.uvmap import reference_uv

    UV = reference_uv(Va, F, "slim" if method.model == GROUND_TRUTH else "lscm", str(method.name))
    if method.model != GROUND_TRUTH:
        e1, e2 = UV[F[:, 1]] - UV[F[:, 0]], UV[F[:, 2]] - UV[F[:, 0]]
        UV = UV * np.sqrt(areas.sum() / (0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()))
    return procrustes_2d(Va[:, :2], UV)


def _uv_shapes(preset: Preset, models: dict, V: np.ndarray, F: np.ndarray, say) -> dict:
    from njf.uvmodel import UVPredictor

    uvs, meshes, scales = {}, {}, {}
    for m in preset.models:
        model, desc, _ = models[m.name]
        say(f"{m.name}: preparing the patch and predicting its UV map")
        predictor = UVPredictor(model, desc, V, F, name=preset.mesh.label)
        uvs[m.name], meshes[m.name], scales[m.name] = predictor.predict(), predictor.mesh, predictor.scale
    first = preset.models[0].name  # every model sees the same patch on the same plane
    mesh = meshes[first]
    # The prepared patch is scaled to unit size; predictions come back in the patch's own units, and so
    # must the patch and the reference maps drawn beside them.
    Va = mesh.ops.V / scales[first]
    for m in preset.methods:
        if m.reference:
            say(f"{m.name}: {'SLIM' if m.model == GROUND_TRUTH else 'LSCM'} reference")
            uvs[m.name], meshes[m.name] = _reference_uv(m, Va, F, mesh.ops.areas / scales[first] ** 2), mesh
    width = float(np.ptp(Va[:, 0]))
    lowest = min(float(uv[:, 0].min()) for uv in uvs.values())
    shift = np.array([Va[:, 0].max() + 0.15 * width - lowest, 0.0, 0.0])  # one offset for every method
    config = next(iter(preset.configurations))
    shapes = {}
    for m in preset.methods:
        UV = uvs[m.name]
        shown = _uv_overlay(preset, meshes[m.name], scales[first] * UV)  # the prepared (unit-size) patch's map
        layout = np.concatenate([UV, np.zeros((len(UV), 1))], axis=1) + shift
        shapes[(config, m.name)] = Shape(m, config, Va, F, shown, UV / width, layout,
                                         "" if shown is None else shown.summary)
    return shapes


def compute(preset: Preset, say=print) -> Figure:
    """Every shape of ``preset`` and the scene box around them (or the preset's ``extents``).

    Raises
    ------
    NJFError
        A model or mesh that does not load, handle regions that do not transfer, a failed solve.
    """
    from njf.checkpoint import load_model

    models = {m.name: load_model(m.model) for m in preset.models}
    V, F = source_mesh(preset, models[preset.models[0].name])
    within = _within_reach(V)
    if preset.extents is not None:  # extents of 1e300 made every image blank, with exit status 0
        within(np.array(preset.extents, dtype=np.float64), "extents reach", "them")
    kind = model_kind(preset)
    if kind == "pointnet":
        shapes = _uv_shapes(preset, models, V, F, say)
    else:
        shapes = _deformation_shapes(preset, models, V, F, kind, say)
    for (config, name), shape in shapes.items():  # NaN too: polyscope's lookAt fails, every image is blank
        within(shape.X, f"configuration {config!r}, method {name!r}: the shape reaches", "it")
    if preset.extents is not None:
        low, high = (np.array(e, dtype=np.float64) for e in preset.extents)
    else:
        P = np.concatenate([p for s in shapes.values() for p in (s.X, s.layout) if p is not None])
        low, high = P.min(axis=0), P.max(axis=0)
    return Figure(preset, shapes, low, high)


def _within_reach(V: np.ndarray):
    """A check that points ``(k, 3)`` lie within :data:`MAX_SPAN` diagonals of the mesh ``V``'s centre: called with
    the points, the start of the message and what the view cannot frame, it raises :class:`NJFError` if they do not."""
    center, diagonal = (V.min(axis=0) + V.max(axis=0)) / 2.0, bbox_diagonal(V)

    def within(P: np.ndarray, what: str, them: str) -> None:
        reach = float(np.abs(P - center).max())
        if not reach <= MAX_SPAN * diagonal:
            raise NJFError(f"{what} {reach:.3g} from the mesh's centre, more than {MAX_SPAN:g} times its diagonal "
                           f"({diagonal:.3g}); no view can frame {them}")
    return within


# ---------------------------------------------------------------------------
# Drawing


def start_headless() -> None:
    """Initialize polyscope on EGL without a window (once per process) and load the shaders.

    Raises
    ------
    NJFError
        EGL cannot start (no GPU driver or Mesa's EGL).
    """
    import polyscope as ps

    from . import shaders

    if not ps.is_initialized():
        ps.set_allow_headless_backends(True)
        ps.set_use_prefs_file(False)
        ps.set_program_name("NJF render")
        ps.set_up_dir("y_up")
        ps.set_front_dir("z_front")
        try:
            ps.init("openGL3_egl")
        except Exception as e:  # noqa: BLE001 - polyscope raises plain RuntimeErrors
            detail = " ".join(str(e).split()).replace("[polyscope] [EXCEPTION] ", "")[:160]
            raise NJFError(f"cannot start headless rendering (EGL): {detail}") from None
    shaders.load()


def _setup(preset: Preset, figure: Figure) -> None:
    import polyscope as ps

    ps.set_ground_plane_mode(preset.ground)
    ps.set_ground_plane_height_mode("automatic")
    # Every frame is rendered over transparent black, so what blends with it comes out premultiplied: _screenshot
    # turns it into straight alpha, or lays it over the background colour. polyscope's own background is tone-mapped
    # (0.1 grey came out as 93 of 255, where the composite's band drew 26), and its shadow darkened it more lightly
    # than the same shadow rendered transparent darkened a white page (by up to 42 levels): an opaque image is now
    # exactly the transparent one laid over its colour.
    ps.set_background_color((0.0, 0.0, 0.0, 0.0))
    ps.set_transparency_mode("none")  # "simple" also hides the ground plane and its shadows (polyscope 2.6.1)
    # Supersampled here, not by polyscope: its SSAA factor leaves headless (EGL) screenshots as they are (1x and 4x
    # gave byte-identical images; polyscope issue #340), so the frame is rendered `supersample` times larger and
    # each block of pixels averaged (_screenshot).
    ps.set_SSAA_factor(1)
    try:
        ps.set_window_size(*(side * preset.supersample for side in preset.resolution))
    except Exception as e:  # noqa: BLE001 - an OpenGL error: a framebuffer this driver cannot allocate
        raise NJFError(f"cannot render {preset.resolution[0]} x {preset.resolution[1]} pixels here "
                       f"({' '.join(str(e).split())[:120]})") from None
    views.fix_extents(figure.low, figure.high)


def _draw(shape: Shape, preset: Preset) -> None:
    """Register ``shape`` (and its layout) as the only structures."""
    import polyscope as ps

    ps.remove_all_structures()
    color = shape.method.color or preset.color
    style = dict(color=color, material=preset.material, edge_width=preset.edge_width * preset.supersample,
                 edge_color=(0.15, 0.15, 0.15),
                 back_face_policy="identical")
    meshes = [(ps.register_surface_mesh(SHAPE, shape.X, shape.F, smooth_shade=preset.smooth, **style), None)]
    if shape.layout is not None:
        # The 2D layout is a diagram: flat shading shows its checkerboard (or overlay) colours exactly.
        flat = {**style, "material": "flat"}
        meshes.append((ps.register_surface_mesh(LAYOUT, shape.layout, shape.F, smooth_shade=False, **flat), None))
        P = shape.layout[shape.F]
        flipped = np.flatnonzero(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])[:, 2] < 0)
        if len(flipped):
            # A folded layout overlaps itself in one plane, and its flipped and unflipped triangles z-fought in
            # stripes; the flipped ones are drawn again just in front, as the viewer lifts them (LAYOUT_FLIPPED).
            from .uvview import lifted_triangles

            lift = np.tile([0.0, 0.0, 1e-3 * float(np.ptp(shape.layout[:, 0]))], (len(flipped), 1))
            corners, T = lifted_triangles(shape.layout, shape.F[flipped], lift)
            meshes.append((ps.register_surface_mesh(LAYOUT_FLIPPED, corners, T, smooth_shade=False, **flat),
                           flipped))
    for mesh, faces in meshes:
        if shape.uv is not None:
            uv = shape.uv if faces is None else shape.uv[shape.F[faces]].reshape(-1, 2)
            mesh.add_parameterization_quantity("uv", uv, coords_type="unit", viz_style="checker",
                                               checker_size=1.0 / _CHECKERS, checker_colors=_CHECKER_COLORS,
                                               enabled=shape.overlay is None)
        o = shape.overlay
        if o is not None:
            values = o.values if faces is None else (o.values[faces] if o.defined_on == "faces" else
                                                     o.values[shape.F[faces]].reshape(-1))
            mesh.add_scalar_quantity(o.name, values, defined_on=o.defined_on, vminmax=o.vminmax, cmap=o.cmap,
                                     enabled=True)


def _screenshot(preset: Preset) -> np.ndarray:
    """The current frame ``(h, w, 4)`` (transparent, straight alpha) or ``(h, w, 3)`` uint8 (over the preset's
    background colour, exactly)."""
    import polyscope as ps

    try:
        pixels = ps.screenshot_to_buffer(transparent_bg=True, vertical_flip=True)
    except Exception as e:  # noqa: BLE001 - an OpenGL error: most likely a framebuffer too large
        w, h = preset.resolution
        raise NJFError(f"rendering {w} x {h} at {preset.supersample}x supersampling failed "
                       f"({' '.join(str(e).split())[:120]})") from None
    pixels = _downsampled(pixels, preset.supersample)
    if preset.transparent:
        return straight_alpha(pixels)
    alpha = pixels[..., 3:].astype(np.float64) / 255.0
    return _over(pixels[..., :3], alpha, preset.background)


def _over(premultiplied: np.ndarray, alpha: np.ndarray, background) -> np.ndarray:
    """Premultiplied colours ``(h, w, 3)`` (0-255) of coverage ``alpha`` ``(h, w, 1)`` (0-1) laid over the
    ``background`` colour (3 floats, 0-1): ``P + (1 - a) B`` as ``(h, w, 3)`` uint8."""
    rgb = premultiplied + (1.0 - alpha) * (255.0 * np.asarray(background, dtype=np.float64))
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


def _downsampled(pixels: np.ndarray, factor: int) -> np.ndarray:
    """``(h * factor, w * factor, c)`` uint8 pixels averaged over ``factor x factor`` blocks -> ``(h, w, c)``.

    Transparent frames are averaged premultiplied (as rendered, over transparent black), so an edge pixel half
    covered by the mesh is half its colour at half alpha; the average is taken in display values, not in linear
    light as a renderer's own supersampling would (edges come out a little darker).
    """
    if factor == 1:
        return pixels
    h, w, c = pixels.shape
    blocks = pixels.reshape(h // factor, factor, w // factor, factor, c).astype(np.float64)
    return np.rint(blocks.mean(axis=(1, 3))).astype(np.uint8)


def shoot(shape: Shape, preset: Preset, view: views.View) -> np.ndarray:
    """Draw ``shape`` from ``view`` and return the pixels (see :func:`_screenshot`)."""
    import polyscope as ps

    _draw(shape, preset)
    views.restore(view)
    views.fit_near_clip(*ps.get_bounding_box())  # the figure's box (views.fix_extents)
    return _screenshot(preset)


# ---------------------------------------------------------------------------
# Composites, colorbars, videos


def _font(size: int):
    from PIL import ImageFont

    return ImageFont.truetype(label_font(), size)


def label_band(height: int) -> int:
    """Pixels below images ``height`` tall that hold their labels (the font is 55% of it): at least 22, so a
    label stays legible on a small figure (a 320x160 UV composite's labels were 8 pixels tall)."""
    return max(22, height // 10)


def composite(images: list[np.ndarray], labels: list[str], background) -> np.ndarray:
    """The images side by side with a label centred under each.

    Parameters
    ----------
    images : list of (h, w, c) uint8
        All the same shape (c = 3, or 4 for a transparent background).
    labels : list of str
    background : (3,) float in [0, 1], or "transparent"

    Returns
    -------
    (h + band, n w + (n - 1) gap, c) uint8
    """
    from PIL import Image, ImageDraw

    h, w, c = images[0].shape
    gap, band = max(2, w // 40), label_band(h)
    fill = (0, 0, 0, 0) if background == TRANSPARENT else tuple(int(round(255 * v)) for v in background)
    # Dark grey on a light band, light grey on a dark one (the labels vanished on a dark background).
    dark = background != TRANSPARENT and 0.2126 * background[0] + 0.7152 * background[1] + 0.0722 * background[2] < 0.5
    ink = (_LABEL_COLOR_ON_DARK if dark else _LABEL_COLOR) + ((255,) if c == 4 else ())
    canvas = Image.new("RGBA" if c == 4 else "RGB", (len(images) * w + (len(images) - 1) * gap, h + band), fill)
    draw = ImageDraw.Draw(canvas)
    for k, (img, label) in enumerate(zip(images, labels)):
        x = k * (w + gap)
        canvas.paste(Image.fromarray(img), (x, 0))
        text, font = _fitted_label(draw, label, int(band * 0.55), w - 2 * gap)
        draw.text((x + w / 2, h + band / 2), text, fill=ink, font=font, anchor="mm")
    return np.asarray(canvas)


def _fitted_label(draw, label: str, size: int, width: float):
    """``(text, font)`` of ``label`` at ``size`` pixels, or smaller down to :data:`MIN_LABEL_PX`, to fit ``width``
    pixels; still too wide there, cut with an ellipsis (a long label ran off the composite and under the next
    image's)."""
    for px in range(size, min(size, MIN_LABEL_PX) - 1, -1):
        font = _font(px)
        if draw.textlength(label, font=font) <= width:
            return label, font
    cut = label
    while cut and draw.textlength(cut + "…", font=font) > width:
        cut = cut[:-1]
    return cut.rstrip() + "…", font


def colorbar(path, colormap: str, vminmax: tuple[float, float], label: str, transparent: bool = False,
             width: int = 1200, ticks: tuple[float, ...] | None = None):
    """A horizontal colorbar PNG, written atomically, with exactly the colours of ``colormap``'s file.

    Parameters
    ----------
    path : path-like
    colormap : str
        One of :func:`app.shaders.colormap_names`.
    vminmax : (float, float)
    label : str
    transparent : bool
    width : int
        Pixels across (at least 800: smaller is raised to it); the height is a fifth of it.
    ticks : tuple of float, optional
        The values marked (default: matplotlib's).

    Returns
    -------
    path : Path
    box : (int, int, int, int)
        The bar's pixels ``(left, top, right, bottom)``, right and bottom exclusive.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import ListedColormap, Normalize
    from matplotlib.figure import Figure as MplFigure

    from njf.atomic import write_bytes_atomic

    w = max(int(width), _COLORBAR_MIN_WIDTH)
    h, dpi = round(w / _COLORBAR_ASPECT), w * _COLORBAR_DPI_PER_PX
    fig = MplFigure(figsize=(w / dpi, h / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    left, bottom, width, height = _COLORBAR_AXES
    ax = fig.add_axes((left, bottom, width, height))
    mappable = ScalarMappable(Normalize(*vminmax), ListedColormap(colormap_colors(colormap)))
    bar = fig.colorbar(mappable, cax=ax, orientation="horizontal")
    if ticks is not None:
        bar.set_ticks(list(ticks))
    bar.set_label(label, fontsize=7)
    bar.ax.tick_params(labelsize=6, length=2)
    bar.outline.set_linewidth(0.5)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi, transparent=transparent, metadata={"Software": None})
    write_bytes_atomic(path, buffer.getvalue())
    box = (round(left * w), round((1 - bottom - height) * h), round((left + width) * w), round((1 - bottom) * h))
    return Path(path), box


def _require_video() -> None:
    """imageio-ffmpeg (the ``video`` extra) must be installed for ``--mp4``."""
    try:
        import imageio.v2  # noqa: F401
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        raise NJFError("--mp4 needs imageio-ffmpeg: pip install -e \".[video]\" (or pip install imageio-ffmpeg)") \
            from None


def write_mp4(path, frames: list[np.ndarray], fps: int) -> Path:
    """Encode ``frames`` (h, w, 3) uint8 as an H.264 MP4, atomically (odd sizes are cropped to even)."""
    import imageio.v2 as imageio

    from njf.atomic import atomic_path

    h, w = (frames[0].shape[0] // 2) * 2, (frames[0].shape[1] // 2) * 2
    with atomic_path(path, suffix=".mp4") as tmp:
        writer = imageio.get_writer(str(tmp), fps=fps, codec="libx264", macro_block_size=1,
                                    ffmpeg_log_level="error", output_params=["-pix_fmt", "yuv420p"])
        try:
            for frame in frames:
                writer.append_data(np.ascontiguousarray(frame[:h, :w, :3]))
        finally:
            writer.close()
    return Path(path)


def _opaque(pixels: np.ndarray) -> np.ndarray:
    """RGBA over white as RGB (video frames); RGB unchanged."""
    if pixels.shape[2] == 3:
        return pixels
    a = pixels[..., 3:].astype(np.float64) / 255.0
    return _over(pixels[..., :3] * a, a, (1.0, 1.0, 1.0))


# ---------------------------------------------------------------------------
# The command


def figure_views(preset: Preset, figure: Figure) -> dict[str, views.View]:
    """The preset's views (direction views framed on the scene box), or one ``default`` view framing it."""
    w, h = preset.resolution
    named = preset.views or {DEFAULT_VIEW: views.View(30.0, direction=views.DEFAULT_DIRECTION)}
    return {name: view.resolved(figure.low, figure.high, w / h) for name, view in named.items()}


#: Share of the image's half-width and half-height the scene box may fill in a turntable frame (as
#: :func:`app.views.framing`'s default).
_ORBIT_FILL = 0.85


def _orbit(turntable, first: views.View, figure, aspect: float) -> list[views.View]:
    """The turntable's views: ``first`` turned about the vertical through the scene's centre, one per frame, all at
    one distance from it, the first view's or farther where the scene box would leave some frame.

    The first view is fitted to the box from one side: a wide pair (a UV patch beside its layout) ran off the
    bottom of the frames where it turned towards the camera. The distance is the exact pinhole bound for the box's
    corners in every frame, within :data:`_ORBIT_FILL` of the image (``aspect`` is its width over height).

    Raises
    ------
    NJFError
        A frame would look straight down or up (its eye above the centre): polyscope has no image plane there.
    """
    center = (figure.low + figure.high) / 2.0
    try:
        frames = [first.orbit(turntable.degrees * k / turntable.frames, center) for k in range(turntable.frames)]
    except OptionsError as e:
        raise NJFError(f"turntable of the first view: {e}") from None
    if not frames:
        return frames
    corners = box_corners(figure.low, figure.high) - center
    tan_y = np.tan(np.radians(first.fov) / 2.0) * _ORBIT_FILL
    tan_x = tan_y * aspect
    distance = needed = float(np.linalg.norm(np.subtract(frames[0].eye, center)))
    for view in frames:
        back = (np.asarray(view.eye) - center) / distance  # from the centre towards the eye
        right, up = camera_basis(back)
        depth = corners @ back  # how far each corner sits towards the camera
        needed = max(needed, float(np.max(depth + np.abs(corners @ right) / tan_x)),
                     float(np.max(depth + np.abs(corners @ up) / tan_y)))
    scale = needed / distance
    # An orthographic polyscope view (projectionMode, no ortho_height) spans the height its field of view gives at
    # the scene's length scale, the box's diagonal here (views.fix_extents); its frames turned perspective.
    ortho = first.ortho_height
    if ortho is None and first.orthographic:
        ortho = 2.0 * ortho_half_height(float(np.linalg.norm(figure.high - figure.low)), first.fov)
    return [views.View(v.fov, eye=tuple((center + scale * (np.asarray(v.eye) - center)).tolist()), target=v.target,
                       ortho_height=ortho) for v in frames]


def _still_name(view: str, config: str, method: str) -> str:
    return f"{view}_{config}_{method}.png"


def _turntable_name(config: str, method: str) -> str:
    return f"turntable/{config}_{method}"


def check_file_names(preset: Preset) -> None:
    """Refuse a preset two of whose files would get one name: names may hold ``_``, which also joins them, and
    views ``a`` and ``a_b`` with configurations ``b_c`` and ``c`` both wrote ``a_b_c_njf.png``, the second
    over the first without a word; so would ``A`` and ``a`` on a file system that ignores case. Turntable
    folders and videos, ``{configuration}_{method}[.mp4]``, collide only where these do.

    Raises
    ------
    NJFError
        Naming the file and the two images.
    """
    methods = [m.name for m in preset.methods] + ([COMPOSITE] if len(preset.methods) > 1 else [])
    names = [(_still_name(v, c, m), f"view {v!r}, configuration {c!r}, " +
              ("the composite" if m == COMPOSITE else f"method {m!r}"))
             for v in (preset.views or {DEFAULT_VIEW: None}) for c in preset.configurations for m in methods]
    seen: dict[str, str] = {}
    for name, what in names:
        key = name.casefold()  # one file on macOS's and Windows' file systems
        if key in seen:
            raise NJFError(f"{_in_file(preset)}{name}: {seen[key]} and {what} would both be written there (names are "
                           f"joined with '_', and case is not told apart everywhere); rename one of them in the preset")
        seen[key] = what


def render(preset: Preset, out, say=print) -> list[Path]:
    """Render every view x configuration x method of ``preset`` into ``out`` (see the module docstring).

    Returns
    -------
    list of Path
        Every file written, in order.
    """
    if preset.turntable.mp4:
        _require_video()
    check_destination(out, folder=True)  # before the shapes are computed, not after
    check_file_names(preset)
    t0 = time.perf_counter()
    figure = compute(preset, say)
    start_headless()
    _setup(preset, figure)
    out = Path(out)
    written: list[Path] = []

    def wrote(path: Path, note: str = "") -> None:
        written.append(path)
        say(f"wrote {path}" + (f" ({note})" if note else ""))

    shown = figure_views(preset, figure)
    # before any still: a bad orbit fails first
    orbit = _orbit(preset.turntable, next(iter(shown.values())), figure, preset.resolution[0] / preset.resolution[1])
    for view_name, view in shown.items():
        for config in preset.configurations:
            images = []
            for m in preset.methods:
                shape = figure.shape(config, m)
                images.append(shoot(shape, preset, view))
                wrote(write_png(out / _still_name(view_name, config, m.name), images[-1]), shape.note)
            if len(images) > 1:
                pixels = composite(images, [m.label for m in preset.methods], preset.background)
                wrote(write_png(out / _still_name(view_name, config, COMPOSITE), pixels))
    if preset.overlay is not None:
        spec = preset.overlay
        wrote(colorbar(out / "colorbar.png", spec.colormap, spec.vminmax(), COLORBAR_LABELS[spec.name],
                       preset.transparent, preset.resolution[0], spec.ticks())[0])
    turntable = preset.turntable
    if turntable.frames:
        for config in preset.configurations:
            for m in preset.methods:
                folder, frames = out / _turntable_name(config, m.name), []
                for k, view in enumerate(orbit):
                    frames.append(shoot(figure.shape(config, m), preset, view))
                    written.append(write_png(folder / f"{k:04d}.png", frames[-1]))
                say(f"wrote {turntable.frames} frames to {folder}/")
                if turntable.mp4:
                    # not folder.with_suffix: a configuration "v1.0" made turntable/v1.mp4, "v1.5" the same file
                    wrote(write_mp4(folder.parent / f"{folder.name}.mp4", [_opaque(f) for f in frames], turntable.fps))
    say(f"{len(written)} files in {time.perf_counter() - t0:.1f} s")
    return written


def with_overrides(preset: Preset, width=None, height=None, supersample=None, transparent=False,
                   turntable=None, mp4=False) -> Preset:
    """``preset`` with the command line's settings; a width or height alone keeps the aspect ratio.

    Raises
    ------
    NJFError
        A size out of range (including after supersampling), ``--mp4`` without turntable frames.
    """
    from .preset import MAX_RESOLUTION, check_turntable, parse_resolution

    for flag, value in (("--width", width), ("--height", height)):  # named alone: [0, 16] quoted a height not typed
        if value is not None and not 16 <= value <= MAX_RESOLUTION:
            raise NJFError(f"{flag} must be 16 to {MAX_RESOLUTION} pixels, got {value}")
    w, h = preset.resolution
    if width is not None and height is None:
        w, h = width, max(16, round(width * h / w))
    elif height is not None and width is None:
        w, h = max(16, round(height * w / h)), height
    elif width is not None:
        w, h = width, height
    if max(w, h) > MAX_RESOLUTION:  # only a side computed from the other can be: say from which
        flag, side = ("--width", "height") if height is None else ("--height", "width")
        pw, ph = preset.resolution
        raise NJFError(f"{flag} {width if height is None else height} makes the {side} {max(w, h)} at the preset's "
                       f"aspect ratio ({pw} x {ph}), more than {MAX_RESOLUTION}; give both --width and --height")
    resolution = parse_resolution([int(w), int(h)], "--width/--height")
    ss = preset.supersample if supersample is None else supersample
    if not 1 <= ss <= 4:
        raise NJFError(f"--supersample must be 1 to 4, got {ss}")
    if max(resolution) * ss > MAX_RENDER:
        raise NJFError(f"{resolution[0]} x {resolution[1]} at {ss}x supersampling exceeds {MAX_RENDER} pixels per "
                       f"side; lower --supersample")
    tt = preset.turntable if turntable is None else replace(preset.turntable, frames=turntable)
    if mp4:
        tt = replace(tt, mp4=True)
    if tt.mp4 and tt.frames < 2:
        raise NJFError("--mp4 needs turntable frames: add --turntable N (N >= 2)")
    check_turntable(tt)
    return replace(preset, resolution=resolution, supersample=ss, turntable=tt,
                   background=TRANSPARENT if transparent else preset.background)


def _cmd_render(args) -> int:
    from njf.cli import say
    from njf.runtime import set_threads

    require_checkout()
    set_threads(args.threads)
    preset = with_overrides(load_preset(args.preset), args.width, args.height, args.supersample, args.transparent,
                            args.turntable, args.mp4)
    render(preset, args.out, say)  # one escaped line each, long numbers shortened (as every command prints)
    return 0


def add_parser(subparsers) -> None:
    """Register the ``render`` command on an ``argparse`` subparsers object."""
    r = subparsers.add_parser("render", help="render a preset's figure headless: every view x configuration x "
                                             "method, composites, colorbar, turntable",
                              formatter_class=DefaultsHelpFormatter)
    r.add_argument("preset", help="a shipped preset's name (presets/NAME), a preset folder or its preset.json")
    r.add_argument("--out", required=True, help="folder for the images")
    r.add_argument("--width", type=int, help="image width in pixels (default: the preset's)")
    r.add_argument("--height", type=int, help="image height in pixels (default: the preset's)")
    r.add_argument("--supersample", type=int,
                   help="render at this many times the size per axis, then downsample (default: the preset's)")
    r.add_argument("--transparent", action="store_true", help="transparent background (PNG alpha)")
    r.add_argument("--turntable", type=int, help="frames of a turntable of the first view (default: the preset's)")
    r.add_argument("--mp4", action="store_true", help="also encode the turntable as MP4 (needs imageio-ffmpeg)")
    r.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's choice)")
    r.set_defaults(func=_cmd_render)
