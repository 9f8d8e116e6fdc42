"""The polyscope window over a :class:`app.state.ViewerState`; every polyscope call is on the main thread.

One user callback (``ps.set_user_callback``) per frame: take finished background work
(:meth:`ViewerState.poll`), upload what changed (prediction vertices, overlay, handle
spheres, ground truth), handle the mouse and keys, and draw the panel.

Picking and dragging (:mod:`app.camera`): a left click within a few pixels of a handle
sphere's outline on screen grabs it (the nearest to the camera wins), and so does a click
on its coloured region (the spheres sit at the regions' centroids, often inside the
surface; occlusion is not tested, the region nearest to the camera wins); polyscope's
camera motion is suspended until the button is released, and the handle follows the
mouse in the plane through it facing the camera; holding Shift moves it towards or
away from the camera instead. Each drag is one undo step (Ctrl+Z / Ctrl+Y, or the
buttons). Clicks on the panel never reach the scene (ImGui's ``WantCaptureMouse``).

UV scenes are drawn by :class:`app.uvview.UVView` (a click selects a triangle in every view);
mesh and model files dropped onto the window open through ``ps.set_files_dropped_callback``.
A new scene's mesh stays hidden until its first prediction is uploaded, so it is built and
rasterized once, with the predicted vertices, not once at rest and again when they arrive.
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
import polyscope as ps
import polyscope.imgui as psim
import torch

from njf.errors import NJFError
from njf.files import typed_path

from . import overlays, views
from .views import camera
from .shaders import colormap_colors
from .camera import Drag, fit_ortho_view, fit_view, label_anchors, pick, spread_labels
from .options import GROUND_TRUTH_LAYOUTS
from .scene import UV_CHOICES, triangulations
from .screenshots import ScreenshotSettings, save_screenshot, straight_alpha
from .state import ERROR, MESH_FILE_TYPES, MESH_FOLDER, WARNING, ViewerState
from .uvstate import SOURCE_LABELS
from .uvview import UVView

MESH, HANDLES, TRUTH = "prediction", "handles", "ground truth"
REGIONS = "handle regions"
PANEL_WIDTH = 380
_PANEL_MARGIN = 10  # pixels between the NJF panel and the window's right edge
_POLYSCOPE_PANEL_WIDTH = 320
_SURFACE_COLOR, _REGION_COLOR, _TRUTH_COLOR = (0.86, 0.82, 0.75), (0.55, 0.7, 0.95), (0.6, 0.85, 0.6)
_HANDLE_COLOR, _SELECTED_COLOR = (0.15, 0.45, 0.95), (1.0, 0.55, 0.05)
_NAME_COLOR = (1.0, 1.0, 1.0)
# The names' colours as ImGui draws them: the selected one's, the others', the shadow's (converted once, not per frame).
_NAME_U32 = tuple(psim.ColorConvertFloat4ToU32(c) for c in ((*_SELECTED_COLOR, 1.0), (*_NAME_COLOR, 1.0),
                                                             (0.0, 0.0, 0.0, 0.8)))
_MESSAGE_COLORS = {ERROR: (1.0, 0.4, 0.35, 1.0), WARNING: (1.0, 0.8, 0.3, 1.0)}
_INFO_COLOR = (0.9, 0.9, 0.9, 1.0)
_UNTRAINED_COLOR = (1.0, 0.8, 0.3, 1.0)
#: The overlay colorbar in the panel: segments, pixels tall, and what the values are (ASCII: the panel's font has
#: no Greek letters; ``render``'s colorbars say the same in full).
_COLORBAR_STEPS, _COLORBAR_HEIGHT = 16, 12
_OVERLAY_UNITS = {"distortion": "max(s1, 1/s2)", "inverted": "1 = folded", "jacobian error": "|J - J_gt| per triangle",
                  "vertex error": "% of the ground truth's radius"}
_MESSAGES_SHOWN = 8
MAX_FPS = 60
#: Seconds the main loop sleeps after each ``frame_tick``, releasing the GIL to the workers.
YIELD_SECONDS = 0.002


#: From the scene's centre towards the camera: the front, a little above.
FRONT = (0.0, 0.25, 1.0)


def fitted(meshes: list[np.ndarray], direction=FRONT) -> tuple[np.ndarray, np.ndarray, float]:
    """The ``eye, target`` (3,) and field of view that show the vertex sets ``meshes`` from ``direction`` (towards
    the camera), fitted between the two panels: perspective, at the current field of view
    (:func:`app.camera.fit_view`); orthographic, at the field of view that zooms them in
    (:func:`app.camera.fit_ortho_view`)."""
    (w, h), fov = ps.get_window_size(), float(ps.get_vertical_fov_degrees())
    points, panels = np.concatenate(meshes), (_POLYSCOPE_PANEL_WIDTH, PANEL_WIDTH + _PANEL_MARGIN)
    if ps.get_view_projection_mode() == "orthographic":
        eye, target, half = fit_ortho_view(points, direction, w, h, *panels)
        return eye, target, views.ortho_fov_for(half)
    return (*fit_view(points, direction, fov, w, h, *panels), fov)


def _camera_now() -> np.ndarray:
    """Polyscope's camera as numbers ``(17,)``: the view matrix, then the field of view (an orthographic view zooms
    by its field of view, the camera standing still)."""
    return np.append(np.ravel(ps.get_camera_view_matrix()), ps.get_vertical_fov_degrees())


def frame_view(meshes: list[np.ndarray], direction=FRONT) -> None:
    """Look at the vertex sets ``meshes`` from ``direction`` (towards the camera), as :func:`fitted` says."""
    eye, target, fov = fitted(meshes, direction)
    ps.look_at(eye, target)
    ps.set_vertical_fov_degrees(fov)


class Viewer:
    """The window's per-frame logic.

    Parameters
    ----------
    state : ViewerState
    """

    def __init__(self, state: ViewerState):
        self.state = state
        self._scene = None
        self._frame = None
        self._truth = None
        # The ground truth beside: its shift along x, for which frame, its own left end, the rest shape's x extent.
        self._truth_shift, self._cleared, self._truth_left, self._rest_x = 0.0, None, 0.0, (0.0, 0.0)
        self._transparency = "none"  # polyscope's transparency mode (see init)
        self._targets: np.ndarray | None = None
        self._selected: int | None = None
        self._drag: Drag | None = None
        self._path = ""
        self._repair = False
        self._layout: str | None = None
        self._overlay_shown: str | None = None
        self._region_colors: np.ndarray | None = None
        self._region_vertices: np.ndarray | None = None
        self._region_owners: np.ndarray | None = None
        self._uv = UVView()
        # What the camera was last fitted to; None stands for the prediction as drawn at the time of fitting.
        self._framed: list[np.ndarray | None] = []
        self._colormaps: dict[str, list[int]] = {}  # the overlay colorbar's colours, per colormap
        self._beside: list[np.ndarray | None] | None = None  # what it was fitted to before the ground truth came beside
        self._pair_camera: np.ndarray | None = None  # the camera right after fitting the pair (_camera_now)
        self._window: tuple[int, int, str] | None = None  # the window size and projection the camera was fitted for
        self._press: tuple[float, float] | None = None  # where a click (not a drag) started
        self._picked: tuple[int, np.ndarray] | None = None  # the prediction's face clicked, barycentric point
        self._open_uv: str | None = None  # how meshes open (ViewerState.open_path's uv): like this scene
        self._triangulation = 0
        self.handle_names = True  # each handle's name beside its sphere (the Handles section's checkbox)
        self.screenshots = ScreenshotSettings()
        self.mesh_folder, self.mesh_type = MESH_FOLDER, MESH_FILE_TYPES[0]  # what "Save mesh" writes

    def _saved(self, write: Callable[[], list[Path]]) -> list[Path]:
        """Run ``write`` and say which files it wrote (if any), or why it could not (an error message, nothing
        raised)."""
        try:
            paths = write()
        except (NJFError, OSError) as e:
            self.state.say(str(e), ERROR)
            return []
        if paths:
            self.state.say(f"saved {', '.join(map(str, paths))}")
        return paths

    def save_mesh(self) -> list[Path]:
        """Write the shown prediction (and ground truth) or UV map as the next mesh file of :attr:`mesh_folder`;
        says where, or why not."""
        file_type = "obj" if self.state.uv is not None else self.mesh_type
        return self._saved(lambda: self.state.save_mesh(self.mesh_folder, file_type))

    def screenshot(self) -> Path | None:
        """Write the 3D view (no interface) as the next PNG of :attr:`screenshots`; says where, or why not."""
        settings = self.screenshots

        def write():
            if not settings.transparent:
                pixels = ps.screenshot_to_buffer(transparent_bg=False, vertical_flip=True)
            else:  # over transparent black, as render does: see app.screenshots.straight_alpha
                background = tuple(ps.get_background_color())
                ps.set_background_color((0.0, 0.0, 0.0, 0.0))
                try:
                    pixels = straight_alpha(ps.screenshot_to_buffer(transparent_bg=True, vertical_flip=True))
                finally:
                    ps.set_background_color(background)
            return [save_screenshot(settings, self.state.scene.label, pixels)]

        return next(iter(self._saved(write)), None)

    def files_dropped(self, paths) -> None:
        """Polyscope's files-dropped callback: open the mesh and/or model files dropped onto the window,
        or one preset (its ``preset.json`` or its folder)."""
        paths = [str(p) for p in paths]
        if len(paths) == 1 and _is_preset(paths[0]):
            self._open_preset(paths[0])
        else:
            self.state.open_dropped(paths, self._repair)

    def _open_preset(self, path: str) -> None:
        """Open the preset ``path`` (a shipped name, a folder or its ``preset.json``); a failure is a message."""
        from . import preset

        try:
            preset.session(self.state).open(self.state, path)
        except NJFError as e:
            self.state.say(str(e), ERROR)

    # ------------------------------------------------------------------ frame

    def callback(self) -> None:
        """Polyscope's user callback: one interface frame."""
        t = time.perf_counter()
        ps.build_polyscope_gui()  # the default panels but the pick window (see init)
        ps.build_structure_gui()
        self.state.stats.tick("frame", t)
        self.state.poll()
        self._sync()
        self._refit_on_resize()
        self._mouse()
        self._keys()
        self._names()
        self._panel()
        self.state.stats.record("callback", time.perf_counter() - t)

    def _sync(self) -> None:
        """Bring polyscope's structures up to date with the state."""
        state = self.state
        if state.scene is not self._scene:
            self._register(state.scene)
        if state.mode == "uv":
            if self._uv.sync(state.uv, state.threshold):
                self._frame_view(self._uv.extent())
            return
        if state.frame is not None and state.frame is not self._frame:
            t = time.perf_counter()
            mesh = ps.get_surface_mesh(MESH)
            mesh.update_vertex_positions(state.frame.X)
            mesh.set_enabled(True)
            self._show_overlay(mesh, state.frame.overlay)
            self._frame = state.frame
            state.stats.record("upload", time.perf_counter() - t)
        if state.mode == "handles":
            self._sync_handles()
        self._sync_truth()

    def _refit_on_resize(self) -> None:
        """A resized window (not a minimized one) fits the framed meshes into the new band between the panels,
        keeping the view's direction: at 900x600 the critter's head was under the NJF panel. So does a switch
        between perspective and orthographic projection (polyscope's View menu): an orthographic view kept the
        perspective field of view, which zooms it by the scene's length scale, not by what is framed."""
        size = (*ps.get_window_size(), ps.get_view_projection_mode())
        if size != self._window and min(size[:2]) > 0:
            if self._window is not None:
                untouched = self._camera_untouched()
                self._refit()
                if untouched:  # still the pair's fit: a new ground truth refits it (see _frame_beside)
                    self._pair_camera = _camera_now()
            self._window = size

    def _refit(self) -> None:
        """Fit the camera to what it framed last, keeping its direction."""
        if self._framed:
            frame_view(self._resolved(self._framed), direction=-camera().look)

    def _frame_beside(self, X: np.ndarray) -> None:
        """Fit the camera to the prediction and the ground truth ``X`` beside it, remembering what it framed before.

        A new ground truth refits the pair while the camera is where the last fit put it (a large move's ground
        truth slid under the NJF panel, fitted once to the rest shape's); a camera the user moved stays theirs."""
        first = self._beside is None
        if first:
            self._beside = self._framed
        # Not while a handle is dragged: the drag maps the mouse through the camera it started with.
        if first or (self._drag is None and self._camera_untouched()):
            self._frame_view([None, X])
            self._pair_camera = _camera_now()

    def _shown(self) -> np.ndarray:
        """The prediction as drawn ``(n, 3)`` (the rest shape before the first one)."""
        return self._frame.X if self._frame is not None else self._scene.mesh.V

    def _resolved(self, meshes: list[np.ndarray | None]) -> list[np.ndarray]:
        """``meshes`` with the prediction as drawn now in place of ``None``: a refit (hiding the ground truth, a
        resize, a projection switch) fits the handles' latest move, not the rest shape of the scene's first fit
        (a head moved far up ended under the window's top edge)."""
        return [self._shown() if m is None else m for m in meshes]

    def _camera_untouched(self) -> bool:
        """Whether the camera is still where fitting the pair put it (polyscope stores it in float32)."""
        return self._pair_camera is not None and np.allclose(_camera_now(), self._pair_camera, rtol=0.0, atol=1e-5)

    def _unframe_beside(self) -> None:
        """Fit the camera to what it framed before the ground truth came beside, keeping its direction (switched to
        the overlay or hidden, the prediction stayed in the left half of a view fitted to both) unless the user has
        moved the camera since: then it stays theirs."""
        if self._beside is not None:
            untouched = self._camera_untouched()
            self._framed, self._beside = self._beside, None
            if untouched:
                self._refit()

    def preset_view(self) -> views.View:
        """The camera a preset or a named view saves: with the ground truth beside, the camera moved sideways from
        the pair's centre to the prediction's, keeping its direction and zoom (``render`` draws each method in an
        image of its own, and the pair's framing put each off-centre); fitted to the prediction alone if the
        user has not moved it since the pair was framed."""
        if not self._beside:
            return views.capture()
        now, fov = ps.get_view_as_json(), ps.get_vertical_fov_degrees()
        try:
            cam = camera()
            if self._camera_untouched():
                frame_view(self._resolved(self._beside), direction=-cam.look)
            else:
                (_, pair, _), (_, alone, _) = (fitted(self._resolved(m), -cam.look)
                                               for m in (self._framed, self._beside))
                eye = cam.position + alone - pair
                ps.look_at(eye, eye + cam.look)
            return views.capture()
        finally:
            ps.set_view_from_json(now)
            ps.set_vertical_fov_degrees(fov)  # which polyscope's view JSON does not restore (an orthographic fit zooms)

    def _frame_view(self, meshes: list[np.ndarray | None]) -> None:
        """:func:`frame_view` from the front, remembering ``meshes`` (``None``: the prediction, see :meth:`_resolved`)
        for refits and a preset's view."""
        self._framed = meshes
        frame_view(self._resolved(meshes))

    def _register(self, scene) -> None:
        """A new scene: replace every structure and frame the camera on it (another triangulation of the same
        surface keeps the camera, and with the ground truth beside the pair's framing too)."""
        self._end_drag()
        swapped = self.state.swapped  # what the camera was fitted to stays, as the camera does
        if not swapped:
            self._beside = None
        ps.remove_all_structures()
        shadow = scene.mesh.ops.n_faces <= self.state.options.shadow_faces
        ps.set_ground_plane_mode("shadow_only" if shadow else "none")
        if scene.mode == "uv":
            self._scene, self._frame, self._truth, self._overlay_shown = scene, None, None, None
            self._frame_view(self._uv.register(self.state.uv))
            return
        V, F = scene.mesh.V, scene.mesh.F
        self._rest_x = (float(V[:, 0].min()), float(V[:, 0].max()))
        # Hidden until its first prediction: drawing the rest shape first would build and render the
        # mesh twice (at 100K triangles under llvmpipe, ~0.35 s of the interface's time each).
        mesh = ps.register_surface_mesh(MESH, V, F, color=_SURFACE_COLOR, smooth_shade=True,
                                        enabled=self.state.frame is not None)
        mesh.set_selection_mode("faces_only")  # a click reads the overlay there (see _probe)
        self._picked = None
        self._region_vertices = np.concatenate([h.region for h in scene.handles] or [np.zeros(0, np.int64)])
        self._region_owners = np.repeat(np.arange(len(scene.handles)), [len(h.region) for h in scene.handles])
        self._region_colors = np.tile(_SURFACE_COLOR, (len(V), 1))
        self._region_colors[self._region_vertices] = _REGION_COLOR
        if scene.handles:
            mesh.add_color_quantity(REGIONS, self._region_colors, defined_on="vertices", enabled=True)
            cloud = ps.register_point_cloud(HANDLES, np.array([h.rest for h in scene.handles]))
            cloud.set_radius(self.state.options.handle_radius * scene.diagonal, relative=False)
        self._scene, self._frame, self._truth, self._targets, self._selected = scene, None, None, None, -1
        self._overlay_shown = None
        if not swapped:  # the same surface keeps its camera (it went back to the front view)
            self._frame_view([None])

    def _show_overlay(self, mesh, overlay: overlays.Overlay | None) -> None:
        """Draw the frame's overlay with its fixed range, or go back to the handle-region colours."""
        name = None if overlay is None else overlay.name
        if self._overlay_shown not in (None, name):
            mesh.remove_quantity(self._overlay_shown)
        if overlay is not None:
            mesh.add_scalar_quantity(overlay.name, overlay.values, defined_on=overlay.defined_on,
                                     vminmax=overlay.vminmax, cmap=overlay.cmap, enabled=True)
        elif self._overlay_shown is not None and self._scene.handles:
            mesh.add_color_quantity(REGIONS, self._region_colors, defined_on="vertices", enabled=True)
        self._overlay_shown = name

    def _sync_handles(self) -> None:
        state = self.state
        cloud = ps.get_point_cloud(HANDLES)
        if self._targets is None or not np.array_equal(self._targets, state.targets):
            cloud.update_point_positions(state.targets)
            self._targets = state.targets.copy()
        if state.selected != self._selected:
            colors = np.tile(_HANDLE_COLOR, (len(state.targets), 1))
            if state.selected is not None:
                colors[state.selected] = _SELECTED_COLOR
            cloud.add_color_quantity("selection", colors, enabled=True)
            self._selected = state.selected

    def _names(self) -> None:
        """Each handle's name beside its sphere, behind the panels (the selected one in its colour)."""
        state = self.state
        if not (self.handle_names and state.mode == "handles" and state.scene.handles):
            return
        anchors, shown = label_anchors(camera(), state.targets, state.options.handle_radius * self._scene.diagonal)
        shown = np.flatnonzero(shown)
        names = [state.scene.handles[i].name for i in shown]
        sizes = np.array([psim.CalcTextSize(name) for name in names]).reshape(-1, 2)
        corners = spread_labels(anchors[shown] - np.stack([np.zeros(len(shown)), 0.5 * sizes[:, 1]], axis=1), sizes)
        draw, (selected, other, shadow) = psim.GetBackgroundDrawList(), _NAME_U32
        for i, name, (x, y) in zip(shown, names, corners.tolist()):
            draw.AddText((x + 1.0, y + 1.0), shadow, name)  # legible on white
            draw.AddText((x, y), selected if i == state.selected else other, name)

    def _sync_truth(self) -> None:
        """Show the ground truth beside the prediction (its left end a fifth of the rest shape's width right of
        the prediction's and the rest shape's right ends) or over it."""
        state = self.state
        shown = state.show_ground_truth and state.ground_truth is not None
        mode = "pretty" if shown and self.layout != "beside" else "none"
        if mode != self._transparency:
            ps.set_transparency_mode(mode)
            self._transparency = mode
        if not shown:
            if ps.has_surface_mesh(TRUTH):
                ps.remove_surface_mesh(TRUTH)
            self._truth = None
            if not (state.show_ground_truth and state.swapped):  # a swapped scene's is on its way: the pair stays
                self._unframe_beside()
            return
        key = (state.ground_truth, self.layout)
        if key == self._truth:
            self._keep_clear()
            return
        X, layout = state.ground_truth.X, self.layout
        if layout != "beside":
            self._unframe_beside()
        if layout == "beside":  # clear of the prediction however far it was moved (a fixed 1.2 widths was not)
            self._truth_left = float(X[:, 0].min())
            self._truth_shift, self._cleared = self._clearance(), self._frame
            X = X + np.array([self._truth_shift, 0.0, 0.0])
        if ps.has_surface_mesh(TRUTH):
            truth = ps.get_surface_mesh(TRUTH)
            truth.update_vertex_positions(X)
        else:
            truth = ps.register_surface_mesh(TRUTH, X, self._scene.mesh.F, color=_TRUTH_COLOR, smooth_shade=True)
        if layout == "beside":  # shown beside now, or again after the overlay
            self._frame_beside(X)
        truth.set_transparency(1.0 if layout == "beside" else 0.45)
        self._truth = key

    def _clearance(self) -> float:
        """The shift along x that puts the ground truth's left end (:attr:`_truth_left`) a fifth of the rest width
        past the right end of the prediction as drawn or of the rest shape, whichever lies farther right; one
        reduction over the prediction, the rest shape's extent being the scene's (:attr:`_rest_x`)."""
        low, high = self._rest_x
        return max(high, float(self._shown()[:, 0].max())) - self._truth_left + 0.2 * (high - low)

    def _keep_clear(self) -> None:
        """While the same ground truth stays beside (a drag, a solve running), move it farther right when a new
        prediction stretches into it, and only then (an upload per frame would cost the live path): a tail dragged
        out ran into it."""
        if self.layout != "beside" or self._frame is self._cleared:
            return
        self._cleared = self._frame
        shift = self._clearance()
        if shift > self._truth_shift:
            ps.get_surface_mesh(TRUTH).update_vertex_positions(self.state.ground_truth.X + np.array([shift, 0.0, 0.0]))
            self._truth_shift = shift

    # ------------------------------------------------------------------ input

    def _mouse(self) -> None:
        io = psim.GetIO()
        x, y = io.MousePos
        if self._drag is not None:
            # The release frame's position too: Dear ImGui hands a frame every move and the release that arrived
            # since the last one, and a quick flick's last moves came with its release (the handle stopped short).
            target = self._drag.move(x, y, io.KeyShift)
            if not np.array_equal(target, self.state.targets[self.state.selected]):
                self.state.drag_to(target)
            if not psim.IsMouseDown(0):
                self._end_drag()
            return
        if psim.IsMouseClicked(0) and not io.WantCaptureMouse and self.state.mode == "handles" \
                and self._grab(x, y, io.KeyShift):
            return
        if not self._clicked(x, y, io.WantCaptureMouse):
            return
        if self.state.mode == "uv":  # a triangle selected in every view
            face = self._uv.pick(x, y)
            if face is not None:
                self.state.uv.select_face(face)
        else:
            self._probe(x, y)

    def _grab(self, x: float, y: float, shift: bool) -> bool:
        """Start dragging the handle (sphere or region) under ``(x, y)``; ``False`` if there is none."""
        view, slack = camera(), self.state.options.pick_pixels
        i = pick(view, self.state.targets, self.state.options.handle_radius * self._scene.diagonal, x, y, slack)
        if i is None and self._frame is not None:  # a sphere inside the surface: its coloured region works too
            i = pick(view, self._frame.X[self._region_vertices], 0.0, x, y, slack, self._region_owners)
        if i is None:
            return False
        self.state.begin_drag(i)
        self._drag = Drag(view, self.state.targets[i], x, y, shift)
        ps.set_do_default_mouse_interaction(False)
        return True

    def _clicked(self, x: float, y: float, captured: bool) -> bool:
        """``True`` at the release of a click: press and release within ``pick_pixels`` (a drag turns the camera)."""
        if psim.IsMouseClicked(0):
            self._press = None if captured else (x, y)
        elif psim.IsMouseReleased(0) and self._press is not None:
            (x0, y0), self._press = self._press, None
            return bool(np.hypot(x - x0, y - y0) <= self.state.options.pick_pixels)
        return False

    def _probe(self, x: float, y: float) -> None:
        """Remember the prediction's face under ``(x, y)`` (nothing there: forget it); the Overlays section shows
        the overlay's value there, what polyscope's Selection window listed (see init)."""
        hit = ps.pick(screen_coords=(x, y))
        data = hit.structure_data if hit.is_hit and hit.structure_name == MESH else {}
        self._picked = (int(data["index"]), np.asarray(data["bary_coords"], dtype=np.float64)) \
            if data.get("element_type") == "face" else None

    @property
    def picked(self) -> str | None:
        """The Overlays section's line for the clicked point (``None``: no click on the mesh, or no overlay)."""
        frame = self.state.frame
        if self._picked is None or frame is None or frame.overlay is None:
            return None
        return overlays.value_at(frame.overlay, self._scene.mesh.F, *self._picked)

    def _end_drag(self) -> None:
        if self._drag is not None:
            self._drag = None
            self.state.end_drag()
            ps.set_do_default_mouse_interaction(True)

    @property
    def dragging(self) -> bool:
        return self._drag is not None

    def _keys(self) -> None:
        io = psim.GetIO()
        if io.WantCaptureKeyboard or not io.KeyCtrl:
            return
        if psim.IsKeyPressed(psim.ImGuiKey_Z, False):
            self.state.redo() if io.KeyShift else self.state.undo()
        elif psim.IsKeyPressed(psim.ImGuiKey_Y, False):
            self.state.redo()

    # ------------------------------------------------------------------ panel

    def _panel(self) -> None:
        w, _ = ps.get_window_size()
        psim.SetNextWindowPos((w - PANEL_WIDTH - _PANEL_MARGIN, 10), psim.ImGuiCond_Always)  # docked at the right edge
        psim.SetNextWindowSize((PANEL_WIDTH, 0), psim.ImGuiCond_Always)
        if psim.Begin("NJF Viewer"):
            self._scene_section()
            self._triangulation_section()
            if self.state.mode == "uv":
                self._uv.section(self.state)
            elif self.state.mode == "handles":
                self._handles_section()
            else:
                self._pose_section()
            if self.state.mode != "uv":
                self._overlay_section()
                self._truth_section()
            self._preset_section()
            self._stats_section()
            self._messages_section()
        psim.End()

    def _scene_section(self) -> None:
        state, scene = self.state, self.state.scene
        psim.TextWrapped(scene.label)
        psim.Text(f"{scene.mesh.ops.n_vertices:,} vertices, {scene.mesh.ops.n_faces:,} triangles")
        if scene.untrained:
            psim.TextColored(_UNTRAINED_COLOR, "untrained model: predicts the identity map")
        if state.loading is not None:
            psim.TextColored(_UNTRAINED_COLOR, f"opening... {state.loading}")
        # The messages panel may be scrolled away (at 1280 x 720 it is below the fold): the last error or warning
        # shows here too (a refused slider value changed nothing visible).
        if state.messages and state.messages[-1].level in (ERROR, WARNING):
            self._message(state.messages[-1])
        if psim.CollapsingHeader("Open"):
            _, self._path = psim.InputText("file", self._path)
            _, self._repair = psim.Checkbox("repair mesh problems", self._repair)
            if psim.BeginCombo("open as", _open_as_label(self._open_uv)):
                for choice in (None, "deformation", *UV_CHOICES):
                    if psim.Selectable(_open_as_label(choice), self._open_uv == choice):
                        self._open_uv = choice
                psim.EndCombo()
            if psim.Button("Open##file"):  # "Open" alone is the header's ID: the header took the button's clicks
                if _is_preset(self._path):
                    self._open_preset(self._path)
                else:
                    state.open_path(self._path, self._repair, self._open_uv)
            psim.SameLine()
            if psim.Button("Default critter"):
                state.open(resolution=state.options.resolution)
            for k, path in enumerate(state.recent):
                if psim.Selectable(f"{Path(path).name}##recent{k}"):
                    self._path = path
                    state.open_path(path, self._repair, self._open_uv)
                if psim.IsItemHovered():
                    psim.SetTooltip(path)
            psim.PushTextWrapPos(0.0)  # TextDisabled does not wrap: "...onto the wi" ran off the panel
            psim.TextDisabled("or drop mesh and model files, or a preset, onto the window")
            psim.PopTextWrapPos()

    def _triangulation_section(self) -> None:
        """Swap the mesh for another triangulation of its surface, keeping the model and the handles or pose."""
        state = self.state
        choices = triangulations(state.scene)
        if not choices or not psim.CollapsingHeader("Triangulation"):
            return
        psim.TextWrapped("The same model on another triangulation of this surface: the prediction should not change.")
        self._triangulation = min(self._triangulation, len(choices) - 1)
        _, self._triangulation = psim.Combo("mesh##triangulation", self._triangulation, list(choices))
        psim.BeginDisabled(state.loading is not None)
        if psim.Button("Swap"):
            state.retriangulate(choices[self._triangulation])
        psim.EndDisabled()

    def _history_buttons(self) -> None:
        state = self.state
        if psim.Button("Reset all"):
            state.reset()
        psim.SameLine()
        psim.BeginDisabled(not state.can_undo)
        if psim.Button("Undo (Ctrl+Z)"):
            state.undo()
        psim.EndDisabled()
        psim.SameLine()
        psim.BeginDisabled(not state.can_redo)
        if psim.Button("Redo (Ctrl+Y)"):
            state.redo()
        psim.EndDisabled()

    def _handles_section(self) -> None:
        state = self.state
        if not psim.CollapsingHeader("Handles", psim.ImGuiTreeNodeFlags_DefaultOpen):
            return
        psim.TextWrapped("Drag a sphere (or its blue region) to move it; hold Shift to move it towards or away "
                         "from you.")
        _, self.handle_names = psim.Checkbox("names in the view", self.handle_names)
        for i, h in enumerate(state.scene.handles):
            if psim.RadioButton(f"{h.name}##select{i}", state.selected == i):
                state.select(i)
            psim.SameLine(150)
            distance, fraction = state.handle_move(i)
            if fraction is None:
                psim.Text(f"moved {distance:.3f}")
            else:  # the share of the farthest training move; past it the model extrapolates
                shown = f"moved {distance:.3f} ({fraction:.0%})"
                if fraction > 1.0:
                    psim.TextColored(_UNTRAINED_COLOR, shown)
                else:
                    psim.Text(shown)
                if psim.IsItemHovered():
                    psim.SetTooltip(f"{fraction:.0%} of the farthest move the model was trained on "
                                    f"({state.scene.handle_reach:.3f})")
            psim.SameLine(290)
            if psim.Button(f"reset##handle{i}"):
                state.reset_handle(i)
        self._history_buttons()

    def _pose_section(self) -> None:
        state = self.state
        if not psim.CollapsingHeader("Pose", psim.ImGuiTreeNodeFlags_DefaultOpen):
            return
        widest = max((p.name for p in state.scene.parameters), key=lambda name: psim.CalcTextSize(name)[0], default="")
        for i, p in enumerate(state.scene.parameters):
            _fit_next_item(widest)  # one width for every slider, the longest name's
            changed, value = psim.SliderFloat(f"{p.name}##pose{i}", float(state.values[i]), p.min, p.max)
            if psim.IsItemActivated():
                state.begin_gesture()
            if changed:
                state.set_parameter(i, value)
            if psim.IsItemDeactivated():
                state.end_gesture()
        self._history_buttons()

    def _overlay_section(self) -> None:
        state = self.state
        if not psim.CollapsingHeader("Overlays", psim.ImGuiTreeNodeFlags_DefaultOpen):
            return
        for name in (None, *overlays.OVERLAYS):
            if psim.RadioButton(name or "none", state.overlay == name):
                state.set_overlay(name)
        changed, t = psim.SliderFloat("threshold", state.threshold, 2.0, 50.0, "%.1f")
        if changed:
            state.set_threshold(t)
        frame = state.frame
        if frame is not None and frame.overlay is not None:
            psim.Text(f"{frame.overlay.summary}")
            self._colorbar(frame.overlay)
            psim.Text(f"clicked: {self.picked or 'click the mesh to read the value there'}")
        elif state.overlay in overlays.NEEDS_GROUND_TRUTH:
            # The ground truth on hand, the overlay still to be measured against it: "waiting for the ground
            # truth..." stood above the section that said "converged" (seen under Xvfb, for seconds)
            psim.Text("measuring against the ground truth..." if state.ground_truth_current
                      else "waiting for the ground truth...")
        psim.Text(f"inverted triangles: {'counting...' if state.flips is None else state.flips}")

    def _colorbar(self, overlay: overlays.Overlay) -> None:
        """The overlay's colormap from its fixed low to its high end, the two values and the unit under it (the panel
        said only "colours fixed on [0, 5]": nothing on screen told a colour's value)."""
        if overlay.cmap not in self._colormaps:  # read once: the panel draws it every frame
            self._colormaps[overlay.cmap] = [psim.ColorConvertFloat4ToU32((*c, 1.0)) for c in
                                             colormap_colors(overlay.cmap)[np.linspace(0, 255, _COLORBAR_STEPS + 1)
                                                                          .round().astype(int)]]
        colors = self._colormaps[overlay.cmap]
        (x, y), width = psim.GetCursorScreenPos(), psim.GetContentRegionAvail()[0]
        draw = psim.GetWindowDrawList()
        for k in range(_COLORBAR_STEPS):
            left, right = x + width * k / _COLORBAR_STEPS, x + width * (k + 1) / _COLORBAR_STEPS
            draw.AddRectFilledMultiColor((left, y), (right, y + _COLORBAR_HEIGHT), colors[k], colors[k + 1],
                                         colors[k + 1], colors[k])
        psim.Dummy((width, _COLORBAR_HEIGHT))
        lo, hi = overlay.vminmax
        psim.Text(f"{lo:g} to {hi:g}: {_OVERLAY_UNITS[overlay.name]} (fixed)")

    def _truth_section(self) -> None:
        state = self.state
        if not psim.CollapsingHeader("Ground truth (ARAP)", psim.ImGuiTreeNodeFlags_DefaultOpen):
            return
        changed, on = psim.Checkbox("show ground truth", state.show_ground_truth)
        if changed:
            state.set_ground_truth(on)
        for layout in GROUND_TRUTH_LAYOUTS:
            psim.SameLine()
            if psim.RadioButton(layout, self.layout == layout):
                self._layout = layout
        truth = state.ground_truth
        if not state.show_ground_truth:
            return
        if state.ground_truth_current:
            verdict = "converged" if truth.converged else "not converged"
            psim.Text(f"{verdict}: {truth.iterations} iterations, {truth.seconds:.2f} s")
        elif state.in_gesture:
            psim.Text("solves when the gesture ends")
        else:
            psim.Text("solving..." + (" (showing an older one)" if truth is not None else ""))

    @property
    def layout(self) -> str:
        """Where the ground truth is drawn (starts as the options say, the panel changes it)."""
        return self._layout or self.state.options.ground_truth_layout

    def _preset_section(self) -> None:
        """Presets (:mod:`app.preset`): save the scene as one, open one; named camera views (:mod:`app.views`)."""
        from . import preset

        state, session = self.state, preset.session(self.state)
        session.poll(state)  # a preset opened from here: apply it once its scene is shown
        # After _sync framed a new scene. A preset's view is made for its renders (their size, no panels): keep
        # its direction and field of view, fitted to the band between the panels. The view buttons restore exactly.
        if views.take_request():
            self._refit()
        if not psim.CollapsingHeader("Presets and views"):
            return
        _, session.path = psim.InputText("preset##path", session.path)
        psim.BeginDisabled(session.opening)
        if psim.Button("Open preset"):
            self._open_preset(session.path)
        psim.EndDisabled()
        psim.SameLine()
        if psim.Button("Save scene as preset"):
            self._saved(lambda: [p for p in [session.save(state, session.path or "presets/saved", self.preset_view())]
                                 if p is not None])
            if session.confirming is not None:
                state.say(f"{session.confirming} exists: press Save scene as preset again to replace it", WARNING)
        _fit_next_item("view name", beside="Save view")
        _, session.view_name = psim.InputText("view name", session.view_name)
        psim.SameLine()
        if psim.Button("Save view"):
            try:
                session.save_view(session.view_name, self.preset_view())
            except NJFError as e:
                state.say(str(e), ERROR)
        for k, name in enumerate(list(session.views)):
            if psim.Button(f"{name}##view{k}"):
                views.restore(session.views[name])
            psim.SameLine()
            if psim.SmallButton(f"forget##view{k}"):
                del session.views[name]
        shots = self.screenshots
        _fit_next_item("screenshot folder")
        _, shots.folder = psim.InputText("screenshot folder", shots.folder)
        if psim.Button("Screenshot"):
            self.screenshot()
        psim.SameLine()
        _, shots.transparent = psim.Checkbox("transparent background", shots.transparent)
        _fit_next_item("mesh folder")
        _, self.mesh_folder = psim.InputText("mesh folder", self.mesh_folder)
        if psim.Button("Save mesh"):
            self.save_mesh()
        if state.uv is None:  # a UV map goes into an .obj's texture coordinates
            for file_type in MESH_FILE_TYPES:
                psim.SameLine()
                if psim.RadioButton(f".{file_type}", self.mesh_type == file_type):
                    self.mesh_type = file_type

    def _stats_section(self) -> None:
        state = self.state
        if not psim.CollapsingHeader("Stats", psim.ImGuiTreeNodeFlags_DefaultOpen):
            return
        predictor = state.scene.predictor
        if predictor is not None:
            how = "compiled" if predictor.compiled else "eager, compiling..." if predictor.compiling else "eager"
            psim.Text(f"live path: {predictor.options.dtype}, {how}, {torch.get_num_threads()} torch thread(s)")
        for line in state.stats.lines():
            psim.Text(line)

    def _messages_section(self) -> None:
        state = self.state
        if not psim.CollapsingHeader("Messages", psim.ImGuiTreeNodeFlags_DefaultOpen):
            return
        for m in state.messages[-_MESSAGES_SHOWN:]:
            self._message(m)
        if state.messages and psim.Button("Clear messages"):
            state.messages.clear()

    @staticmethod
    def _message(m) -> None:
        psim.PushTextWrapPos(0.0)
        psim.TextColored(_MESSAGE_COLORS.get(m.level, _INFO_COLOR), m.shown)
        psim.PopTextWrapPos()


def _is_preset(path: str) -> bool:
    """Whether a dropped or typed path names a preset: a ``.json`` file, or a folder holding ``preset.json``."""
    from .preset import FILE_NAME

    p = typed_path(path)
    return p.suffix.lower() == ".json" or (p / FILE_NAME).is_file()


def check_display(backend: str = "auto") -> None:
    """Fail at once where no window can open: on Linux without ``DISPLAY`` or ``WAYLAND_DISPLAY``.

    Called before the scene is prepared, so that a session without a display (ssh without X
    forwarding) is told in a moment, not after the mesh's preprocessing and compilation.

    Raises
    ------
    NJFError
        No display to open a window on.
    """
    if backend == "auto" and sys.platform.startswith("linux") and \
            not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise NJFError("cannot open the viewer window (no display: neither DISPLAY nor WAYLAND_DISPLAY is set; "
                       "run it in a desktop session or under xvfb-run)")


def init(backend: str = "auto") -> None:
    """Set polyscope's options and initialize it (once per process).

    Raises
    ------
    NJFError
        No window could be opened (no display).
    """
    ps.set_program_name("NJF Viewer")
    ps.set_up_dir("y_up")
    ps.set_ground_plane_mode("shadow_only")
    # "none": polyscope's "simple" mode blends every surface without depth order, so opaque meshes showed their back
    # faces and the flip and selection highlights came out as faint tints of the checkerboard beneath them (measured
    # (145, 105, 162) where the flip colour is drawn (70, 130, 205)). The overlaid ground truth switches to "pretty"
    # (depth peeling) while it is shown (Viewer._sync_truth).
    ps.set_transparency_mode("none")
    ps.set_open_imgui_window_for_user_callback(False)
    # polyscope's own panels are built by Viewer.callback, without its "Selection" window: that opened over the
    # NJF panel on every click on the mesh (a UV scene's triangle selection too) and took the panel's clicks.
    ps.set_build_default_gui_panels(False)
    ps.set_use_prefs_file(False)  # no .polyscope.ini in the working folder
    ps.set_enable_vsync(False)  # a blocking buffer swap would hold the GIL (see loop)
    ps.set_max_fps(MAX_FPS)
    ps.set_frame_tick_limit_fps_mode("skip_frames_to_hit_target")
    try:
        ps.init(backend)
    except Exception as e:  # noqa: BLE001 - polyscope raises plain RuntimeErrors for a missing display
        # polyscope's own exit hook raises "not initialized" and aborts the interpreter; the
        # windowless mock backend always initializes, so the hook then shuts down cleanly.
        ps.init("openGL_mock")
        detail = " ".join(str(e).split()).replace("[polyscope] [EXCEPTION] ", "")[:160]
        raise NJFError(f"cannot open the viewer window (no display? run it in a desktop session or under "
                       f"xvfb-run): {detail}") from None
    from . import shaders

    shaders.load()  # the figure materials and colormaps (shaders/)


def _fit_next_item(label: str, beside: str = "") -> None:
    """Size the next widget so that its ``label``, and a button labelled ``beside`` on the same line, fit in the
    panel: at ImGui's default of 65% of the panel's width, "screenshot folder" and "view name" with its Save view
    button ran off the panel's edge (the button showed as "Sa"), and so did long pose parameter names."""
    style = psim.GetStyle()
    room = psim.GetContentRegionAvail()[0] - psim.CalcTextSize(label)[0] - style.ItemInnerSpacing[0]
    if beside:
        room -= psim.CalcTextSize(beside)[0] + 2 * style.FramePadding[0] + style.ItemSpacing[0]
    psim.SetNextItemWidth(max(room, 4 * psim.GetFrameHeight()))


def _open_as_label(choice: str | None) -> str:
    """The Open panel's name for a ``ViewerState.open_path`` ``uv`` choice."""
    if choice is None:
        return "like this scene"
    return "deformation" if choice == "deformation" else f"UV inspection ({SOURCE_LABELS[choice]})"


def loop(stop: Callable[[], bool]) -> None:
    """Run interface frames until ``stop()``, sleeping briefly after each so the worker threads can run.

    polyscope holds the GIL while it renders and ``ps.show()``'s own loop never lets it go: a
    Python thread got 2% of its solo speed under ``ps.show()`` and 76% under this loop (measured).
    """
    while not stop():
        ps.frame_tick()
        time.sleep(YIELD_SECONDS)


def run(state: ViewerState) -> None:
    """Run the window opened by :func:`init` until it is closed."""
    viewer = Viewer(state)
    ps.set_user_callback(viewer.callback)
    ps.set_files_dropped_callback(viewer.files_dropped)
    try:
        loop(ps.window_requests_close)
    finally:
        ps.clear_user_callback()
        ps.clear_files_dropped_callback()
        state.close()
