"""The polyscope window, headless: injected mouse and key events pick and drag a real handle.

The in-process tests use polyscope's ``openGL_mock`` backend (no rendering); one test renders
a real screenshot through EGL in a subprocess (one backend per process) and is skipped where
EGL cannot start.
"""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

ps = pytest.importorskip("polyscope")
psim = pytest.importorskip("polyscope.imgui")

from app import overlays, viewer  # noqa: E402
from app.camera import label_anchors, spread_labels  # noqa: E402
from app.scene import inference_options, open_scene  # noqa: E402
from app.state import ERROR, ViewerState  # noqa: E402
from njf.shapes import critter  # noqa: E402
from test_app_state import _one_torch_thread, write_model  # noqa: E402,F401 - the fixture applies here too
from conftest import EGL_WINDOW, module_folder  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def window():
    viewer.init("openGL_mock")
    ps.set_frame_tick_limit_fps_mode("ignore_limits")
    ps.set_window_size(1280, 800)
    yield
    ps.clear_user_callback()
    ps.remove_all_structures()


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A handle model with random weights on the coarse critter, opened (one torch thread, as in test_app_state)."""
    with module_folder(tmp_path_factory, "viewer") as root:
        write_model(root / "handles.safetensors", *critter("coarse"))
        return open_scene(model_path=root / "handles.safetensors", inference=inference_options(False))


@pytest.fixture
def app(window, scene):
    state = ViewerState(scene)
    v = viewer.Viewer(state)
    ps.set_user_callback(v.callback)
    ticks(3)
    state.wait()
    ticks(1)
    yield state, v
    ps.clear_user_callback()
    state.close()


def ticks(n: int) -> None:
    for _ in range(n):
        ps.frame_tick()


def uploaded(name: str = viewer.MESH) -> np.ndarray:
    """The vertex positions polyscope holds for the prediction (or the mesh ``name``)."""
    buffer = ps.get_surface_mesh(name).get_buffer("vertexPositions")
    return np.array([buffer.get_value(i).as_tuple() for i in range(buffer.size())])


def drag(x0, y0, x1, y1, steps: int = 8, shift: bool = False) -> None:
    """Press at (x0, y0), move to (x1, y1) in ``steps`` frames, release."""
    io = psim.GetIO()
    io.AddMousePosEvent(x0, y0)
    ticks(1)
    if shift:
        io.AddKeyEvent(psim.ImGuiMod_Shift, True)
    io.AddMouseButtonEvent(0, True)
    ticks(1)
    for s in np.linspace(0.0, 1.0, steps + 1)[1:]:
        io.AddMousePosEvent(x0 + s * (x1 - x0), y0 + s * (y1 - y0))
        ticks(1)
    io.AddMouseButtonEvent(0, False)
    if shift:
        io.AddKeyEvent(psim.ImGuiMod_Shift, False)
    ticks(1)


@pytest.mark.parametrize("size", [(1280, 720), (1920, 1080), (1280, 800)])
def test_a_new_scene_is_framed_between_the_panels(app, size):
    """The whole mesh is in view and clear of both panels, at polyscope's default window size too (the fit
    centred on the window put the critter's nose under the NJF panel there)."""
    state, v = app
    V = state.scene.mesh.V  # the rest mesh (this model's weights are random)
    ps.set_window_size(*size)
    try:
        viewer.frame_view([V])
        px, depth = viewer.camera().project(V)
    finally:
        ps.set_window_size(1280, 800)
        viewer.frame_view([V])  # the camera the other tests start from
    assert (depth > 0).all()
    assert px[:, 0].min() > viewer._POLYSCOPE_PANEL_WIDTH + 10 and px[:, 0].max() < size[0] - viewer.PANEL_WIDTH - 20
    assert px[:, 1].min() > 0 and px[:, 1].max() < size[1]


def test_a_presets_view_keeps_its_direction_and_is_fitted_between_the_panels(app):
    """The default preset's view (made for 1600x1200 renders) put the critter's nose under the NJF panel."""
    from app import views

    state, v = app
    V = state.scene.mesh.V
    view = views.View(30.0, eye=(0.83, 0.74, 2.33), target=(0.02, 0.035, 0.0))  # presets/critter-arap's first
    ps.set_window_size(1280, 720)
    try:
        views.request(view)
        ticks(1)
        cam = viewer.camera()
        px, depth = cam.project(V)
    finally:
        ps.set_window_size(1280, 800)
        viewer.frame_view([V])  # the camera the other tests start from
    direction = np.subtract(view.target, view.eye)
    np.testing.assert_allclose(cam.look, direction / np.linalg.norm(direction), atol=1e-6)
    assert ps.get_vertical_fov_degrees() == 30.0
    assert (depth > 0).all()
    assert px[:, 0].min() > viewer._POLYSCOPE_PANEL_WIDTH + 10 and px[:, 0].max() < 1280 - viewer.PANEL_WIDTH - 20
    assert px[:, 1].min() > 0 and px[:, 1].max() < 720


def test_a_resized_window_refits_the_mesh_between_the_panels_keeping_the_direction(app):
    """Shrinking the window to 900x600 left the head under the NJF panel and the tail under polyscope's."""
    state, v = app
    V = state.scene.mesh.V
    look = viewer.camera().look
    try:
        ps.set_window_size(900, 600)
        ticks(1)
        cam = viewer.camera()
        px, depth = cam.project(V)
    finally:
        ps.set_window_size(1280, 800)
        ticks(1)
    np.testing.assert_allclose(cam.look, look, atol=1e-9)
    assert (depth > 0).all()
    assert px[:, 0].min() > viewer._POLYSCOPE_PANEL_WIDTH + 10 and px[:, 0].max() < 900 - viewer.PANEL_WIDTH - 20
    assert px[:, 1].min() > 0 and px[:, 1].max() < 600


def test_drag_a_handle_moves_the_mesh(app):
    state, v = app
    before = uploaded()
    np.testing.assert_allclose(before, state.frame.X, atol=1e-6)
    view0 = np.array(ps.get_camera_view_matrix())
    cam = viewer.camera()
    (x, y), = cam.project(state.targets[4])[0]
    rest = state.targets[4].copy()
    drag(x, y, x + 60, y - 40)
    assert not v.dragging and state.selected == 4 and state.can_undo
    np.testing.assert_array_equal(np.array(ps.get_camera_view_matrix()), view0)  # the camera stood still
    moved = state.targets[4] - rest
    assert abs(moved @ cam.look) < 1e-9 * state.scene.diagonal  # in the plane facing the camera
    (x2, y2), = cam.project(state.targets[4])[0]
    assert np.hypot(x2 - x - 60, y2 - y + 40) < 1.0  # the handle followed the mouse
    state.wait()
    ticks(1)
    after = uploaded()
    np.testing.assert_allclose(after, state.frame.X, atol=1e-6)
    assert np.abs(after - before).max() > 0.01 * state.scene.diagonal
    np.testing.assert_allclose(state.frame.z[12:15], state.targets[4])


def test_a_quick_drag_ends_where_the_mouse_was_released(app):
    """Dear ImGui hands a frame every move and the release that arrived since the last one: a quick flick (the
    moves and the release within one slow frame) ended the drag without the last position, the handle 60 px short
    of the release point (seen under Xvfb)."""
    state, v = app
    cam = viewer.camera()
    (x, y), = cam.project(state.targets[4])[0]
    io = psim.GetIO()
    io.AddMousePosEvent(x, y)
    ticks(1)
    io.AddMouseButtonEvent(0, True)
    ticks(1)
    for k in range(1, 6):
        io.AddMousePosEvent(x + 16 * k, y)
    io.AddMouseButtonEvent(0, False)
    ticks(1)
    assert not v.dragging and state.selected == 4
    (x2, y2), = cam.project(state.targets[4])[0]
    assert np.hypot(x2 - x - 80, y2 - y) < 1.0


def test_the_last_warning_shows_at_the_top_of_the_panel(app, monkeypatch):
    """At 1280 x 720 the Messages section is below the fold: a refused value changed nothing visible (only errors
    were repeated at the top). A warning is now, counted when it repeats."""
    state, v = app
    for _ in range(3):
        state.set_threshold(float("nan"))
    drawn = []
    real = psim.TextColored
    monkeypatch.setattr(psim, "TextColored", lambda color, text: (drawn.append(text), real(color, text)))
    ticks(1)
    line = "threshold: nan is not finite; kept the previous value (x3)"
    assert drawn.count(line) == 2  # at the top, and in Messages
    state.say("done")
    drawn.clear()
    ticks(1)
    assert drawn.count("done") == 1  # an info line only in Messages


def test_the_overlay_panel_draws_its_colorbar_with_the_range_and_unit(app, monkeypatch):
    """The panel said only "colours fixed on [0, 5]": nothing on screen told a colour's value."""
    from app.shaders import colormap_colors

    state, v = app
    assert set(viewer._OVERLAY_UNITS) == set(overlays.OVERLAYS)
    state.set_overlay("distortion")
    state.wait()
    ticks(2)
    texts, rects = [], []
    real_text, real_list = psim.Text, psim.GetWindowDrawList

    class Recorder:
        def __init__(self):
            self.real = real_list()

        def AddRectFilledMultiColor(self, *args):
            rects.append(args)
            self.real.AddRectFilledMultiColor(*args)

        def __getattr__(self, name):
            return getattr(self.real, name)

    monkeypatch.setattr(psim, "Text", lambda text: (texts.append(text), real_text(text)))
    monkeypatch.setattr(psim, "GetWindowDrawList", Recorder)
    ticks(1)
    assert "1 to 10: max(s1, 1/s2) (fixed)" in texts
    assert len(rects) == viewer._COLORBAR_STEPS
    first = np.round(255 * colormap_colors(state.frame.overlay.cmap)[0]).astype(int)
    assert psim.ColorConvertU32ToFloat4(rects[0][2])[:3] == pytest.approx(first / 255, abs=1 / 255)  # its low end
    state.set_overlay(None)
    state.wait()
    ticks(1)


@pytest.fixture
def drawn_texts(monkeypatch) -> list:
    """The texts the viewer draws into ImGui's background list, recorded as ``(position, colour (4,), text)``."""
    texts = []
    real_list = psim.GetBackgroundDrawList

    class Recorder:
        def __init__(self):
            self.real = real_list()

        def AddText(self, pos, col, text):
            texts.append((pos, psim.ColorConvertU32ToFloat4(col), text))
            self.real.AddText(pos, col, text)

    monkeypatch.setattr(psim, "GetBackgroundDrawList", Recorder)
    return texts


def test_every_widget_of_the_panel_fits_in_it(app, monkeypatch):
    """Every section open: at ImGui's default widths "screenshot folder" ran off the panel's edge and the "Save
    view" button beside "view name" showed as "Sa" (seen under Xvfb)."""
    state, v = app
    drawn = []

    def recording(real):
        def widget(label, *args, **kwargs):
            out = real(label, *args, **kwargs)
            edge = psim.GetWindowPos()[0] + psim.GetWindowWidth() - psim.GetStyle().ScrollbarSize
            drawn.append((label, psim.GetItemRectMax()[0], edge))
            return out
        return widget

    for name in ("Button", "SmallButton", "InputText", "SliderFloat", "Checkbox", "RadioButton"):
        monkeypatch.setattr(psim, name, recording(getattr(psim, name)))
    monkeypatch.setattr(psim, "CollapsingHeader", lambda label, *args: True)
    ticks(2)
    mine = [d for d in drawn if "Save view" in d[0] or "folder" in d[0]]
    assert len(mine) >= 6  # two frames of the Presets section's three
    assert not [d for d in drawn if d[1] > d[2] + 0.5], [d for d in drawn if d[1] > d[2] + 0.5]


def test_each_handle_is_named_beside_its_sphere(app, drawn_texts):
    """The spheres of six handles looked alike: only the panel said which was which."""
    state, v = app
    texts = drawn_texts
    state.select(2)
    ticks(1)
    names = [h.name for h in state.scene.handles]
    anchors, shown = label_anchors(viewer.camera(), state.targets, state.options.handle_radius * state.scene.diagonal)
    assert shown.all()
    half = 0.5 * psim.GetTextLineHeight()
    drawn = texts[1::2]  # each name after its shadow
    assert [t for _, _, t in drawn] == names and [t for _, _, t in texts[0::2]] == names
    for (pos, color, _), anchor in zip(drawn, anchors):
        assert pos == pytest.approx((anchor[0], anchor[1] - half), abs=1e-3)
    colors = [viewer._SELECTED_COLOR if i == 2 else viewer._NAME_COLOR for i in range(len(names))]
    assert [c[:3] for _, c, _ in drawn] == [pytest.approx(c, abs=1 / 255) for c in colors]  # the selected one orange
    texts.clear()
    v.handle_names = False
    ticks(1)
    assert texts == []
    v.handle_names = True


def test_shift_drag_moves_in_depth_and_ctrl_z_undoes(app):
    state, v = app
    cam = viewer.camera()
    (x, y), = cam.project(state.targets[0])[0]
    rest = state.targets[0].copy()
    drag(x, y, x + 30, y - 50, shift=True)
    moved = state.targets[0] - rest
    assert moved @ cam.look > 0 and np.linalg.norm(np.cross(moved, cam.look)) < 1e-9  # straight away from the camera
    io = psim.GetIO()
    io.AddKeyEvent(psim.ImGuiMod_Ctrl, True)
    io.AddKeyEvent(psim.ImGuiKey_Z, True)
    ticks(1)
    io.AddKeyEvent(psim.ImGuiKey_Z, False)
    io.AddKeyEvent(psim.ImGuiMod_Ctrl, False)
    ticks(1)
    np.testing.assert_array_equal(state.targets[0], rest)
    assert not state.can_undo and state.can_redo


def test_a_click_on_a_handle_region_grabs_its_handle(app):
    state, v = app
    cam = viewer.camera()
    region = state.scene.handles[5].region
    px = cam.project(state.frame.X[region])[0]
    (cx, cy), = cam.project(state.targets[5])[0]
    w, _ = ps.get_window_size()
    free = (px[:, 0] > viewer._POLYSCOPE_PANEL_WIDTH + 5) & (px[:, 0] < w - viewer.PANEL_WIDTH - 15)  # not under panels
    far = np.where(free, np.hypot(*(px - [cx, cy]).T), -1.0)
    x, y = px[np.argmax(far)]  # the region's vertex farthest from the sphere on screen
    assert np.hypot(x - cx, y - cy) > 20
    drag(x, y, x - 30, y - 30)
    assert state.selected == 5 and state.can_undo


def test_the_window_builds_polyscopes_panels_but_not_its_selection_window(app, monkeypatch):
    """polyscope's "Selection" window opened over the NJF panel on every click on the mesh (seen under Xvfb:
    Face #1327 covering the Open and Triangulation headers) and took the panel's clicks. Its default panels
    are off (viewer.init) and the callback builds them all but that one."""
    built = []
    for name in ("build_polyscope_gui", "build_structure_gui", "build_pick_gui"):
        monkeypatch.setattr(ps, name, lambda name=name: built.append(name))
    ticks(2)
    assert built == ["build_polyscope_gui", "build_structure_gui"] * 2


def test_a_click_off_the_handles_grabs_nothing(app):
    state, v = app
    targets = state.targets.copy()
    drag(20, 780, 200, 700)
    assert not state.can_undo
    np.testing.assert_array_equal(state.targets, targets)


def test_overlays_ground_truth_and_a_bad_file_in_the_window(app, tmp_path, monkeypatch):
    """Each overlay reaches polyscope with the frame's own values (values drawn as zeros passed every other test)."""
    state, v = app
    drawn = {}
    add = ps.SurfaceMesh.add_scalar_quantity

    def recording(mesh, name, values, *args, **kwargs):
        if mesh.get_name() == viewer.MESH:
            drawn[name] = np.array(values)
        return add(mesh, name, values, *args, **kwargs)

    monkeypatch.setattr(ps.SurfaceMesh, "add_scalar_quantity", recording)
    state.move_handle(5, [0.0, 0.05, 0.0])
    state.set_ground_truth(True)
    for name in ("distortion", "vertex error", None):
        state.set_overlay(name)
        state.wait()
        ticks(2)
        if name is not None:
            assert state.frame.overlay.name == name and np.ptp(state.frame.overlay.values) > 0
            np.testing.assert_array_equal(drawn.pop(name), state.frame.overlay.values)
    assert ps.has_surface_mesh(viewer.TRUTH)
    scene, frame = state.scene, state.frame
    state.open_path(str(tmp_path / "nowhere.obj"))
    state.wait()
    ticks(2)
    assert state.scene is scene and state.frame is frame and state.messages[-1].level == ERROR
    state.set_ground_truth(False)
    ticks(1)
    assert not ps.has_surface_mesh(viewer.TRUTH)


def test_the_screenshot_button_writes_numbered_pngs_atomically(app, tmp_path, monkeypatch):
    """polyscope's own button writes screenshot_000000.png into the working folder with a plain write."""
    from app.screenshots import file_stem, next_path
    from app.shaders import read_png

    state, v = app
    monkeypatch.setenv("HOME", str(tmp_path))
    v.screenshots.folder = "~/shots"  # typed into the panel: no shell expands "~" (it made a folder named "~")
    first = v.screenshot()
    v.screenshots.transparent = True
    second = v.screenshot()
    stem = file_stem(state.scene.label)
    assert stem == "handles.safetensors" and state.messages[-1].text == f"saved {second}"
    assert (first.parent, first.name, second.name) == (tmp_path / "shots", f"{stem}-0001.png", f"{stem}-0002.png")
    scene = state.scene
    state.open_path("~/nowhere.obj")  # the Open field too
    state.wait()
    assert state.scene is scene and state.messages[-1].text == f"{tmp_path / 'nowhere.obj'}: no such file"
    assert read_png(first).shape == (800, 1280, 3) and read_png(second).shape == (800, 1280, 4)
    (tmp_path / "shots" / f"{stem}-0041.png").write_bytes(b"")  # numbering goes on past the highest
    assert next_path(tmp_path / "shots", state.scene.label).name == f"{stem}-0042.png"
    assert sorted(p.name for p in (tmp_path / "shots").iterdir()) == [f"{stem}-0001.png", f"{stem}-0002.png",
                                                                      f"{stem}-0041.png"]  # no temporaries
    assert file_stem("  ..//  ") == "njf" and file_stem("A b (C)") == "a-b-c"
    v.screenshots.folder = str(first)  # a file: one message, no file, the viewer goes on
    assert v.screenshot() is None and state.messages[-1].level == ERROR
    assert state.messages[-1].text == f"{first}/{stem}-0001.png: cannot write ({first} is a file, not a folder)"
    long = tmp_path / ("x" * 300)  # listing it raised "[Errno 36] File name too long" in the panel line
    v.screenshots.folder = str(long)
    assert v.screenshot() is None and state.messages[-1].text == f"{long}: cannot write (File name too long)"
    v.mesh_folder = str(long)
    v.save_mesh()
    assert state.messages[-1].text == f"{long}: cannot write (File name too long)"


def test_the_save_mesh_button_writes_the_prediction(app, tmp_path, monkeypatch):
    from njf.mesh import load_checked

    state, v = app
    monkeypatch.setenv("HOME", str(tmp_path))
    v.mesh_folder, v.mesh_type = "~/meshes", "ply"
    [path] = v.save_mesh()
    assert path == tmp_path / "meshes" / "handles.safetensors-0001.ply" and state.messages[-1].text == f"saved {path}"
    np.testing.assert_array_equal(load_checked(path)[0], state.frame.X)
    v.mesh_folder = str(path)  # a file: one message, the viewer goes on
    assert v.save_mesh() == [] and state.messages[-1].level == ERROR and str(path) in state.messages[-1].text


SCREENSHOT = EGL_WINDOW + textwrap.dedent("""
    import torch
    from app.scene import inference_options, open_scene
    from app.state import ViewerState

    torch.set_num_threads(1)
    state = ViewerState(open_scene(resolution="coarse", inference=inference_options(False)))
    v = viewer.Viewer(state)
    ps.set_user_callback(v.callback)
    ps.frame_tick()
    state.wait()
    ps.frame_tick()
    (x, y), = viewer.camera().project(state.targets[4])[0]
    io = psim.GetIO()
    io.AddMousePosEvent(x, y); ps.frame_tick()
    io.AddMouseButtonEvent(0, True); ps.frame_tick()
    for k in range(1, 6):
        io.AddMousePosEvent(x + 10 * k, y - 8 * k); ps.frame_tick()
    io.AddMouseButtonEvent(0, False); ps.frame_tick()
    assert state.can_undo
    state.wait()
    ps.frame_tick()
    # A click (no drag) on the body reads the overlay there, what polyscope's Selection window listed.
    state.set_overlay("distortion")
    state.wait()
    ps.frame_tick()
    X, F = state.frame.X, state.scene.mesh.F
    px = viewer.camera().project(X)[0]
    x, y = (px.min(axis=0) + px.max(axis=0)) / 2  # the middle of the body, away from every handle
    assert ps.pick(screen_coords=(x, y)).structure_name == viewer.MESH
    io.AddMousePosEvent(x, y); ps.frame_tick()
    io.AddMouseButtonEvent(0, True); ps.frame_tick()
    io.AddMouseButtonEvent(0, False); ps.frame_tick()
    face = int(v.picked.split()[1].rstrip(":"))
    assert v.picked == f"face {face}: distortion {state.frame.overlay.values[face]:.4g}", v.picked
    assert not state.in_gesture and not v.dragging
    ps.screenshot(sys.argv[1], transparent_bg=False, include_UI=True)
    background = ps.get_background_color()
    v.screenshots.folder, v.screenshots.transparent = sys.argv[2], True
    assert v.screenshot() is not None and np.array_equal(ps.get_background_color(), background)
    state.close()
""")


def test_egl_screenshot_after_a_drag(tmp_path):
    out = tmp_path / "viewer.png"
    shots = tmp_path / "shots"
    run = subprocess.run([sys.executable, "-c", SCREENSHOT, str(out), str(shots)], cwd=ROOT, capture_output=True,
                         text=True, timeout=120, env={**os.environ, "NJF_CACHE_DIR": str(tmp_path / "cache")})
    if run.returncode == 77:
        pytest.skip(f"EGL unavailable: {run.stdout.strip()[-200:]}")
    assert run.returncode == 0, run.stderr[-2000:]
    from PIL import Image

    pixels = np.asarray(Image.open(out).convert("RGB"), dtype=np.float64)
    assert pixels.shape == (800, 1280, 3) and pixels.std() > 10  # something drawn, not a blank frame
    [shot] = shots.iterdir()
    pixels = np.asarray(Image.open(shot))
    alpha = pixels[..., 3]
    assert pixels.shape == (800, 1280, 4) and alpha[0, 0] == 0 and 0.03 < (alpha == 255).mean() < 0.6
    shadow = (alpha > 0) & (alpha < 255)
    # The ground's shadow, dark in straight alpha: the viewer's button wrote it near-white (RGB 234-255, taken over
    # the window's white background), a light band over any darker page (render's images were already right).
    assert shadow.sum() > 1000 and pixels[shadow][:, :3].mean() < 30


@pytest.fixture(scope="module")
def other_scenes(tmp_path_factory):
    """A pose model's scene and a UV scene (SLIM on a disk patch), for the panels a handle model does not draw."""
    from njf.shapes import patch, save_mesh

    with module_folder(tmp_path_factory, "viewer-kinds") as root:
        write_model(root / "pose.safetensors", *critter("coarse"), kind="pose")
        save_mesh(root / "patch.obj", *patch("bumpy", 300))
        return {"pose": open_scene(model_path=root / "pose.safetensors", inference=inference_options(False)),
                "uv": open_scene(str(root / "patch.obj"), uv="slim")}


@pytest.mark.parametrize("kind", ["handles", "pose", "uv"])
def test_every_widget_of_the_panel_has_its_own_id(app, other_scenes, monkeypatch, kind):
    """Dear ImGui tells widgets apart by their labels: the "Open" header and the "Open" button shared an ID, the
    header took the button's clicks, and a typed file could not be opened (ImGui's "2 visible items with
    conflicting ID" tooltip, seen under Xvfb). Every section is drawn open, and no two widgets share a label, in
    the panels of handle models, pose models and UV inspection alike (the test covered the first only)."""
    state = None
    if kind != "handles":
        state = ViewerState(other_scenes[kind])
        ps.set_user_callback(viewer.Viewer(state).callback)
        ticks(3)
        state.wait()
        ticks(1)
    try:
        _check_widget_ids(monkeypatch)
    finally:
        if state is not None:
            state.close()


def _check_widget_ids(monkeypatch) -> None:
    seen = []
    for name in ("Button", "SmallButton", "CollapsingHeader", "InputText", "RadioButton", "Checkbox", "SliderFloat",
                 "Selectable", "Combo", "BeginCombo"):
        real = getattr(psim, name)

        def recorded(label, *args, real=real, name=name, **kwargs):
            seen.append(label)
            result = real(label, *args, **kwargs)
            return True if name == "CollapsingHeader" else result  # every section drawn

        monkeypatch.setattr(psim, name, recorded)
    ticks(1)
    seen.clear()
    ticks(1)
    assert len(seen) > 25  # the panel was drawn (the UV panel has 30 widgets)
    assert sorted(label for label in set(seen) if seen.count(label) > 1) == []


def test_a_new_ground_truth_beside_is_refitted_into_view_and_clear_of_the_prediction(app):
    """Beside, the camera was fitted once, to the rest shape and the first ground truth, which was drawn a fixed 1.2
    rest widths to the right: after a large move the new ground truth's head slid under the NJF panel (seen under
    Xvfb at 1280 x 720, a resize did not bring it back). A camera the user moved stays theirs."""
    state, v = app
    v._layout = "beside"

    def drawn(name):
        buffer = ps.get_surface_mesh(name).get_buffer("vertexPositions")
        return np.array([buffer.get_value(i).as_tuple() for i in range(buffer.size())])

    def check_in_view():
        w, h = ps.get_window_size()
        truth, shown = drawn(viewer.TRUTH), uploaded()
        assert truth[:, 0].min() > shown[:, 0].max()  # clear of the prediction
        for X in (truth, shown):
            px, depth = viewer.camera().project(X)
            assert (depth > 0).all() and px[:, 1].min() > 0 and px[:, 1].max() < h
            assert px[:, 0].min() > viewer._POLYSCOPE_PANEL_WIDTH and px[:, 0].max() < w - viewer.PANEL_WIDTH

    state.set_ground_truth(True)
    for k, move in enumerate(([0.0, 0.25, 0.2], [0.3, 0.1, 0.0])):  # the head far up and forward, then the tail out
        state.move_handle(4 if k == 0 else 5, np.array(move) * state.scene.diagonal)
        assert state.wait(60)
        ticks(3)
        check_in_view()
    # While the same ground truth stays beside (a drag, a solve running), a prediction stretched into it pushes it
    # right (a tail dragged out ran into it), and only a prediction that needs it moves it.
    from types import SimpleNamespace

    frame, truth = v._frame, drawn(viewer.TRUTH)
    stretched = frame.X + (frame.X[:, 0] > 0)[:, None] * np.array([0.4 * state.scene.diagonal, 0.0, 0.0])
    v._frame = SimpleNamespace(X=stretched)
    v._sync_truth()
    moved = drawn(viewer.TRUTH)
    assert moved[:, 0].min() > stretched[:, 0].max() and np.allclose((moved - truth)[:, 1:], 0)
    v._frame = SimpleNamespace(X=frame.X)  # back: it stays where it is
    v._sync_truth()
    np.testing.assert_array_equal(drawn(viewer.TRUTH), moved)
    v._frame = frame
    # A ground truth landing while a handle is dragged does not refit: the drag maps the mouse through its camera.
    before = np.array(ps.get_camera_view_matrix())
    v._drag = object()
    try:
        v._frame_beside(drawn(viewer.TRUTH) + np.array([0.0, 0.3, 0.0]))
    finally:
        v._drag = None
    np.testing.assert_array_equal(np.array(ps.get_camera_view_matrix()), before)
    cam = viewer.camera()
    ps.look_at(cam.position + 0.2 * cam.look, cam.position + 1.2 * cam.look)  # the user zooms in
    mine = np.array(ps.get_camera_view_matrix())
    state.move_handle(5, np.array([0.0, -0.05, 0.0]) * state.scene.diagonal)
    assert state.wait(60)
    ticks(3)
    np.testing.assert_array_equal(np.array(ps.get_camera_view_matrix()), mine)
    state.set_ground_truth(False)
    ticks(1)


def test_leaving_the_pair_fits_the_prediction_as_moved_not_the_rest_shape(app):
    """Hiding the ground truth beside (or a resize, or a projection switch) refitted the camera to what it framed
    before the pair, the rest shape of the scene's first fit: with the head moved far up, the prediction's head
    ended above the window (seen under Xvfb)."""
    state, v = app
    v._layout = "beside"
    state.set_ground_truth(True)
    state.move_handle(4, np.array([0.0, 0.5, 0.2]) * state.scene.diagonal)  # the head far up
    assert state.wait(60)
    ticks(3)
    for leave in ("hide", "resize"):
        if leave == "hide":
            state.set_ground_truth(False)
        else:
            ps.set_window_size(1000, 700)
        ticks(3)
        w, h = ps.get_window_size()
        px, depth = viewer.camera().project(uploaded())
        assert (depth > 0).all() and px[:, 1].min() > 0 and px[:, 1].max() < h
        assert px[:, 0].min() > viewer._POLYSCOPE_PANEL_WIDTH and px[:, 0].max() < w - viewer.PANEL_WIDTH
    ps.set_window_size(1280, 800)
    ticks(1)


def test_a_triangulation_swap_keeps_the_camera_with_the_ground_truth_beside(app):
    """With the ground truth beside, the new scene's ground truth came as the first of a pair (the pair's memory was
    reset with the scene) and was fitted from the front."""
    from app.scene import DECIMATED

    state, v = app
    v._layout = "beside"
    state.set_ground_truth(True)
    assert state.wait(60)
    ticks(3)
    cam = viewer.camera()
    ps.look_at(cam.position + np.array([0.5, 0.3, 0.0]), cam.position + cam.look)  # the user's own view
    ticks(1)
    mine = np.array(ps.get_camera_view_matrix())
    state.retriangulate(DECIMATED)
    assert state.loading_worker.wait(120)
    ticks(2)
    assert state.wait(120)
    ticks(3)
    assert state.swapped and state.ground_truth_current
    np.testing.assert_allclose(np.array(ps.get_camera_view_matrix()), mine, atol=1e-6)
    state.set_ground_truth(False)
    ticks(1)


def test_the_overlay_section_says_what_it_waits_for(app, monkeypatch):
    """With the ground truth on hand and the overlay not yet measured against it, the section said "waiting for the
    ground truth..." above the ground-truth section's "converged"."""
    import dataclasses

    state, v = app
    state.set_overlay("vertex error")
    assert state.wait(60)
    ticks(2)
    said = []
    real = psim.Text
    monkeypatch.setattr(psim, "Text", lambda text, *a: said.append(text) or real(text, *a))
    state.frame = dataclasses.replace(state.frame, overlay=None)  # the measured frame not back yet
    ticks(1)
    assert state.ground_truth_current and "measuring against the ground truth..." in said
    state.ground_truth, said[:] = None, []
    ticks(1)
    assert "waiting for the ground truth..." in said
    state.set_overlay(None)
    state.set_ground_truth(False)
    ticks(1)


def test_a_triangulation_swap_keeps_the_camera(app):
    """Swapping the mesh for another triangulation of its surface put the camera back at the front view, losing the
    one the user (or a preset) had chosen; a new scene still frames itself from the front."""
    from app.scene import DECIMATED

    state, v = app
    cam = viewer.camera()
    ps.look_at(cam.position + np.array([0.5, 0.3, 0.0]), cam.position + cam.look)  # the user's own view
    ticks(1)
    mine, faces = np.array(ps.get_camera_view_matrix()), state.scene.mesh.ops.n_faces
    state.retriangulate(DECIMATED)
    assert state.loading_worker.wait(120)
    ticks(2)
    assert state.swapped and v._scene is state.scene and state.scene.mesh.ops.n_faces <= faces // 4 + 1
    np.testing.assert_allclose(np.array(ps.get_camera_view_matrix()), mine, atol=1e-6)
    state.open(resolution="coarse")
    assert state.loading_worker.wait(120)
    ticks(2)
    assert not state.swapped and np.abs(np.array(ps.get_camera_view_matrix()) - mine).max() > 1e-3


def test_switching_the_projection_refits_the_view(app):
    """Switched to orthographic (polyscope's View menu), the view kept the perspective field of view, which zooms an
    orthographic view by the scene's length scale: the mesh came out at whatever size that gave."""
    state, v = app
    fov0 = ps.get_vertical_fov_degrees()
    w, h = ps.get_window_size()
    left, right = viewer._POLYSCOPE_PANEL_WIDTH, w - viewer.PANEL_WIDTH - viewer._PANEL_MARGIN
    try:
        for mode in ("orthographic", "perspective"):
            ps.set_view_projection_mode(mode)
            ticks(1)
            cam = viewer.camera()
            px, depth = cam.project(np.concatenate(v._resolved(v._framed)))  # what the view was fitted to
            assert cam.orthographic == (mode == "orthographic") and (depth > 0).all()
            assert px[:, 0].min() > left and px[:, 0].max() < right and px[:, 1].min() > 0 and px[:, 1].max() < h
            assert max(np.ptp(px[:, 0]) / (right - left), np.ptp(px[:, 1]) / h) > 0.85
    finally:
        ps.set_view_projection_mode("perspective")
        ps.set_vertical_fov_degrees(fov0)
        ticks(1)
        viewer.frame_view([state.scene.mesh.V])  # the camera the other tests start from


def test_an_orthographic_view_is_fitted_beside_and_its_zoom_stays_the_users(app):
    """The pair beside, a resize and the way back were fitted for perspective views only: an orthographic view kept
    whatever zoom it had. Orthographic, the fit zooms by the field of view, and a zoom of the user's (polyscope's
    orthographic zoom changes the field of view, the camera stands still) counts as moving the camera."""
    state, v = app
    fov0, rest = ps.get_vertical_fov_degrees(), state.targets[4].copy()
    v._layout = "beside"
    ps.set_view_projection_mode("orthographic")
    try:
        state.move_handle(4, np.array([0.0, 0.1, 0.0]) * state.scene.diagonal)
        state.set_ground_truth(True)
        assert state.wait(60)
        ticks(3)
        w, h = ps.get_window_size()
        cam = viewer.camera()
        px = np.concatenate([cam.project(X)[0] for X in (uploaded(viewer.TRUTH), uploaded())])
        depth = np.concatenate([cam.project(X)[1] for X in (uploaded(viewer.TRUTH), uploaded())])
        left, right = viewer._POLYSCOPE_PANEL_WIDTH, w - viewer.PANEL_WIDTH - viewer._PANEL_MARGIN
        assert cam.orthographic and (depth > 0).all()
        assert px[:, 0].min() > left and px[:, 0].max() < right and px[:, 1].min() > 0 and px[:, 1].max() < h
        # zoomed to fill the band (less the fit's margins) in width or in height
        assert max(np.ptp(px[:, 0]) / (right - left), np.ptp(px[:, 1]) / h) > 0.85
        # A preset saved now frames the prediction alone, zoomed in further, and the window keeps its camera (its
        # field of view too, which polyscope's view JSON does not restore).
        window = viewer._camera_now()
        saved = v.preset_view()
        np.testing.assert_array_equal(viewer._camera_now(), window)
        assert saved.orthographic and saved.ortho_height < 0.9 * 2 * cam.ortho_half_height
        ps.set_vertical_fov_degrees(0.7 * ps.get_vertical_fov_degrees())  # the user zooms in
        mine = viewer._camera_now()
        state.set_ground_truth(False)
        ticks(2)
        np.testing.assert_allclose(viewer._camera_now(), mine, atol=1e-5)  # the camera stays theirs
    finally:
        ps.set_view_projection_mode("perspective")
        ps.set_vertical_fov_degrees(fov0)
        state.set_ground_truth(False)
        state.move_handle(4, rest - state.targets[4])
        state.wait(60)
        ticks(2)
        viewer.frame_view([state.scene.mesh.V])  # the camera the other tests start from


def test_the_ground_truth_beside_and_back_and_the_view_a_preset_saves(app):
    """Beside, the camera is fitted to both meshes; switched to the overlay or hidden, the prediction stayed in the
    left half of that view; and a preset saved the pair's framing, so render drew each method off-centre."""
    import json

    state, v = app
    state.move_handle(5, [0.0, 0.05, 0.0])
    v._layout = "beside"

    def view_matrix(view=None):
        return np.array(view.polyscope["viewMat"] if view else json.loads(ps.get_view_as_json())["viewMat"]).reshape(4, 4)

    state.wait()
    ticks(2)
    v._refit()  # fitted to the moved prediction, as leaving the pair fits it (not the rest shape of the first fit)
    alone = view_matrix()
    for leave in ("overlay", "hide"):
        state.set_ground_truth(True)
        state.wait()
        ticks(2)
        pair = view_matrix()
        assert np.abs(pair - alone).max() > 0.05  # fitted to both
        np.testing.assert_allclose(view_matrix(v.preset_view()), alone, atol=1e-5)
        np.testing.assert_allclose(view_matrix(), pair)  # the window keeps its camera
        if leave == "overlay":
            v._layout = "overlay"
        else:
            state.set_ground_truth(False)
        ticks(2)
        np.testing.assert_allclose(view_matrix(), alone, atol=1e-5)
        if leave == "overlay":  # and back beside: the pair is fitted again (it stayed hidden under the panel)
            v._layout = "beside"
            ticks(2)
            np.testing.assert_allclose(view_matrix(), pair, atol=1e-5)
        v._layout = "beside"
        state.set_ground_truth(False)
        ticks(1)
    # A camera the user moved while beside stays theirs when the ground truth leaves; a preset saved meanwhile
    # keeps its direction and zoom, moved sideways onto the prediction.
    state.set_ground_truth(True)
    state.wait()
    ticks(2)
    cam = viewer.camera()
    ps.look_at(cam.position + 0.3 * cam.look, cam.position + 1.3 * cam.look)  # zoomed in
    zoomed = view_matrix()
    saved = view_matrix(v.preset_view())
    np.testing.assert_allclose(saved[:3, :3], zoomed[:3, :3], atol=1e-6)  # same direction
    shift = np.linalg.solve(saved[:3, :3], saved[:3, 3]) - np.linalg.solve(zoomed[:3, :3], zoomed[:3, 3])
    assert shift[0] > 0.05 and np.abs(shift[1:]).max() < 0.2 * shift[0]  # the camera moved to -x, to the prediction
    state.set_ground_truth(False)
    ticks(2)
    np.testing.assert_allclose(view_matrix(), zoomed, atol=1e-6)


def keys(*names: str) -> None:
    """Press and release ``names`` (``"Ctrl"``, ``"Shift"``, ``"Z"``, ...) together, one frame each way."""
    io = psim.GetIO()
    codes = [getattr(psim, f"ImGuiMod_{n}" if n in ("Ctrl", "Shift") else f"ImGuiKey_{n}") for n in names]
    for code in codes:
        io.AddKeyEvent(code, True)
    ticks(1)
    for code in reversed(codes):
        io.AddKeyEvent(code, False)
    ticks(1)


def test_ctrl_shift_z_and_ctrl_y_redo_and_z_alone_does_nothing(app):
    """Only Ctrl+Z was tried: the redo keys the module names (Ctrl+Y, Ctrl+Shift+Z) and a bare Z (typed while no
    field has the keyboard) went untested."""
    state, v = app
    rest = state.targets[4].copy()
    state.move_handle(4, [0.0, 0.05, 0.0])
    moved = state.targets[4].copy()
    keys("Z")
    np.testing.assert_array_equal(state.targets[4], moved)
    for redo in (("Ctrl", "Shift", "Z"), ("Ctrl", "Y")):
        keys("Ctrl", "Z")
        np.testing.assert_array_equal(state.targets[4], rest)
        keys(*redo)
        np.testing.assert_array_equal(state.targets[4], moved)
        assert state.can_undo and not state.can_redo


def test_a_handle_is_dragged_and_named_in_an_orthographic_view(app, drawn_texts):
    """Dragging was refused in orthographic views ("handles can be dragged in the perspective view only"), and the
    names were not drawn there: :class:`app.camera.Camera` was a perspective camera."""
    state, v = app
    texts = drawn_texts
    ps.set_view_projection_mode("orthographic")
    try:
        ticks(1)
        cam = viewer.camera()
        anchors, shown = label_anchors(cam, state.targets, state.options.handle_radius * state.scene.diagonal)
        (x, y), = cam.project(state.targets[4])[0]
        rest = state.targets[4].copy()
        drag(x, y, x + 60, y - 40)
    finally:
        ps.set_view_projection_mode("perspective")
    assert cam.orthographic and cam.ortho_half_height == pytest.approx(
        2 * ps.get_length_scale() * np.tan(np.radians(ps.get_vertical_fov_degrees()) / 2))
    assert shown.all()
    half = 0.5 * psim.GetTextLineHeight()
    names = [h.name for h in state.scene.handles]
    assert [t for _, _, t in texts[1:2 * len(names):2]] == names  # each name after its shadow, in the first frame
    sizes = np.array([psim.CalcTextSize(name) for name in names])
    corners = spread_labels(anchors - np.stack([np.zeros(len(names)), np.full(len(names), half)], axis=1), sizes)
    for (pos, _, _), corner in zip(texts[1:2 * len(names):2], corners):
        assert pos == pytest.approx(tuple(corner), abs=1e-3)
    assert not v.dragging and state.selected == 4 and state.can_undo
    moved = state.targets[4] - rest
    assert abs(moved @ cam.look) < 1e-9 * state.scene.diagonal  # in the plane facing the camera
    (x2, y2), = cam.project(state.targets[4])[0]
    assert np.hypot(x2 - x - 60, y2 - y + 40) < 1.0  # the handle followed the mouse
    # 100 pixels of the window's height are 100 / height of the view's world height, at any depth
    assert np.linalg.norm(moved) == pytest.approx(np.hypot(60, 40) * 2 * cam.ortho_half_height / cam.height, rel=1e-6)
    state.undo()


PROJECTION = EGL_WINDOW + textwrap.dedent("""
    ps.set_ground_plane_mode("none")
    ps.set_SSAA_factor(1)
    P = np.array([[0.6, 0.4, 0.2], [-0.5, -0.3, 0.7], [0.1, -0.6, -0.4]])
    ps.register_point_cloud("frame", np.array([[1.0, 1.0, 1.0], [-1.0, -1.0, -1.0]]), radius=1e-5, color=(1, 1, 1))
    cloud = ps.register_point_cloud("dot", P[:1], radius=0.01, color=(1, 0, 0))
    ps.look_at((0.3, 0.8, 4.0), (0.1, 0.0, 0.0))
    errors = []
    for mode, fov in (("perspective", 45.0), ("orthographic", 20.0), ("orthographic", 50.0)):
        ps.set_view_projection_mode(mode)
        ps.set_vertical_fov_degrees(fov)
        for p in P:
            cloud.update_point_positions(p[None])
            img = ps.screenshot_to_buffer(transparent_bg=False)
            ys, xs = np.nonzero(img[..., :3].astype(int).sum(-1) < 600)
            (x, y), = viewer.camera().project(p)[0]
            errors.append(max(abs((xs.min() + xs.max() + 1) / 2 - x), abs((ys.min() + ys.max() + 1) / 2 - y)))
    print(max(errors))
""")


def test_the_cameras_projection_is_where_polyscope_draws(tmp_path):
    """A point drawn by polyscope (EGL) lies where :func:`app.viewer.camera` projects it, in perspective and in
    orthographic views of two zooms (an orthographic zoom changes the field of view, not the camera's position)."""
    run = subprocess.run([sys.executable, "-c", PROJECTION], cwd=ROOT, capture_output=True, text=True, timeout=120)
    if run.returncode == 77:
        pytest.skip(f"EGL unavailable: {run.stdout.strip()[-200:]}")
    assert run.returncode == 0, run.stderr[-2000:]
    assert float(run.stdout.split()[-1]) <= 1.0  # pixels: the drawn dot's centre against the projection


def test_a_click_reads_the_mesh_only_if_the_mouse_moved_at_most_pick_pixels(app, monkeypatch):
    """A press and release farther apart is a camera turn, not a click on the mesh."""
    state, v = app
    probes = []
    monkeypatch.setattr(v, "_probe", lambda x, y: probes.append((x, y)))
    px = viewer.camera().project(state.targets)[0]
    x, y = 700.0, 790.0  # below the critter, clear of every handle sphere and of the panels
    assert np.hypot(*(px - [x, y]).T).min() > 100
    slack = state.options.pick_pixels
    io = psim.GetIO()
    for dx in (slack + 2.0, slack):
        io.AddMousePosEvent(x, y)
        ticks(1)
        io.AddMouseButtonEvent(0, True)
        ticks(1)
        io.AddMousePosEvent(x + dx, y)
        io.AddMouseButtonEvent(0, False)
        ticks(1)
    assert probes == [(x + slack, y)] and not state.can_undo


def test_the_messages_panel_shows_the_last_eight_lines_oldest_first(app, monkeypatch):
    state, v = app
    for k in range(12):
        state.say(f"line {k}")
    drawn = []
    real = psim.TextColored
    monkeypatch.setattr(psim, "TextColored", lambda color, text: (drawn.append(text), real(color, text)))
    ticks(1)
    assert [t for t in drawn if t.startswith("line ")] == [f"line {k}" for k in range(4, 12)]


def test_a_write_that_wrote_nothing_says_nothing_and_a_refused_one_is_an_error_line(app):
    """``_saved`` runs the panel's writes: an empty result (a preset save waiting for its confirmation) said
    "saved " with no file; an OSError must become a message, not a traceback out of the frame."""
    state, v = app
    before = list(state.messages)
    assert v._saved(lambda: []) == [] and state.messages == before

    def full():
        raise OSError(28, "No space left on device", "/data/shot.png")

    assert v._saved(full) == []
    assert (state.messages[-1].level, state.messages[-1].text) == (
        ERROR, "[Errno 28] No space left on device: '/data/shot.png'")


@pytest.mark.parametrize("choice, label", [(None, "like this scene"), ("deformation", "deformation"),
                                           ("file", "UV inspection (file (vt))"), ("slim", "UV inspection (SLIM)"),
                                           ("lscm", "UV inspection (LSCM)")])
def test_the_open_as_choices_are_labelled(choice, label):
    assert viewer._open_as_label(choice) == label


@pytest.mark.parametrize("name, is_preset", [("look.json", True), ("LOOK.JSON", True), ("with-preset", True),
                                             ("without-preset", False), ("mesh.obj", False)])
def test_what_names_a_preset(tmp_path, name, is_preset):
    """A ``.json`` file (any case), or a folder holding ``preset.json``."""
    (tmp_path / "with-preset").mkdir()
    (tmp_path / "with-preset" / "preset.json").write_text("{}")
    (tmp_path / "without-preset").mkdir()
    assert viewer._is_preset(str(tmp_path / name)) is is_preset


def test_a_preset_dropped_with_other_files_is_not_opened_as_a_preset(app, monkeypatch, tmp_path):
    state, v = app
    presets, dropped = [], []
    monkeypatch.setattr(v, "_open_preset", presets.append)
    monkeypatch.setattr(state, "open_dropped", lambda paths, repair: dropped.append(paths))
    look, model = str(tmp_path / "look.json"), str(tmp_path / "m.safetensors")
    v.files_dropped([look, model])
    v.files_dropped([Path(look)])
    assert dropped == [[look, model]] and presets == [look]


def test_the_ground_shadow_and_the_handle_spheres_follow_the_options(window, scene, monkeypatch):
    """The shadow is drawn under meshes of at most ``shadow_faces`` triangles; the spheres' radius is
    ``handle_radius`` bounding-box diagonals, in scene units."""
    from app.options import ViewerOptions

    grounds = []
    monkeypatch.setattr(ps, "set_ground_plane_mode", grounds.append)
    n = scene.mesh.ops.n_faces
    for limit in (n, n - 1):
        state = ViewerState(scene, ViewerOptions(shadow_faces=limit, handle_radius=0.05), threaded=False)
        ps.set_user_callback(viewer.Viewer(state).callback)
        try:
            ticks(1)
            assert ps.get_point_cloud(viewer.HANDLES).get_radius() == pytest.approx(0.05 * scene.diagonal,
                                                                                     rel=1e-6)
        finally:
            ps.clear_user_callback()
            state.close()
    assert grounds == ["shadow_only", "none"]


def test_a_window_that_cannot_open_is_one_line_and_polyscope_is_left_initialized(window, monkeypatch):
    """polyscope's exit hook aborts the interpreter unless it initialized: a failed backend falls back to the
    windowless mock, and the error is one line of at most 160 characters of polyscope's message."""
    from app import shaders
    from njf.errors import NJFError

    backends, loaded = [], []

    def init(backend):
        backends.append(backend)
        if backend != "openGL_mock":
            raise RuntimeError("[polyscope] [EXCEPTION] GLFW could not\n  open a window: " + "x" * 300)

    monkeypatch.setattr(ps, "init", init)
    monkeypatch.setattr(shaders, "load", lambda: loaded.append(True))
    try:
        with pytest.raises(NJFError) as err:
            viewer.init("openGL3_glfw")
    finally:
        ps.set_frame_tick_limit_fps_mode("ignore_limits")  # as the window fixture leaves it
    detail = ("GLFW could not open a window: " + "x" * 300)[:160]
    assert str(err.value) == ("cannot open the viewer window (no display? run it in a desktop session or under "
                              f"xvfb-run): {detail}")
    assert backends == ["openGL3_glfw", "openGL_mock"] and loaded == []


def test_run_gives_back_polyscopes_callbacks_and_stops_the_workers_when_the_loop_fails(window, scene, monkeypatch):
    """Ctrl+C in the window's loop: the state's worker threads must stop, or the interpreter waits on them."""
    state = ViewerState(scene, threaded=False)
    calls = []
    monkeypatch.setattr(state, "close", lambda: calls.append("close"))
    for name in ("clear_user_callback", "clear_files_dropped_callback"):
        monkeypatch.setattr(ps, name, lambda name=name: calls.append(name))

    def interrupted(stop):
        raise KeyboardInterrupt

    monkeypatch.setattr(viewer, "loop", interrupted)
    with pytest.raises(KeyboardInterrupt):
        viewer.run(state)
    assert calls == ["clear_user_callback", "clear_files_dropped_callback", "close"]
    monkeypatch.undo()
    ps.clear_user_callback()
    ps.clear_files_dropped_callback()
    state.close()


def test_the_stats_panel_rates_over_window_intervals_peaks_and_stage_order():
    """A rate over the last ``window`` intervals (``window + 1`` events), the largest sample as the peak (the
    window's last one passed the other test), two events at one instant as no rate (not a ZeroDivisionError in the
    frame), and the stages in the panel's order, not the order they were first timed."""
    from app.stats import Stats

    stats = Stats(window=2)
    for now in (0.0, 1.0, 1.2, 2.0):
        stats.tick("frame", now=now)
    assert stats.rate("frame") == pytest.approx(2.0, rel=1e-12)
    stats.tick("prediction", now=5.0)
    stats.tick("prediction", now=5.0)
    assert stats.rate("prediction") is None
    stats.record("callback", 0.004)
    for seconds in (0.003, 0.001):
        stats.record("mlp", seconds)
    assert stats.lines() == ["mlp           2.0 ms  (peak 3.0)", "callback      4.0 ms  (peak 4.0)",
                             "frames                2.0 Hz"]


@pytest.mark.parametrize("config, home, expected", [
    ("cfg", None, "cfg/recent.json"),  # NJF_CONFIG_DIR needs no home folder
    (None, "home", "home/.config/njf-viewer/recent.json"),
    (None, None, None)])  # kept in memory only
def test_where_the_recent_files_list_is_kept(tmp_path, monkeypatch, config, home, expected):
    from app import recent

    if config is None:
        monkeypatch.delenv("NJF_CONFIG_DIR")
    else:
        monkeypatch.setenv("NJF_CONFIG_DIR", str(tmp_path / config))
    monkeypatch.setattr(recent, "home_folder", lambda: None if home is None else tmp_path / home)
    assert recent.default_path() == (None if expected is None else tmp_path / expected)


@pytest.mark.parametrize("blob, detail", [
    (b'{"format": "njf-preset", "version": 1, "files": ["/a.obj"]}', "not a recent-files list"),
    (b'{"format": "njf-viewer-recent", "version": 1, "files": "/a.obj"}', "not a recent-files list"),
    (b"\xff\xfe", "'utf-8' codec can't decode byte 0xff in position 0: invalid start byte")])
def test_a_file_that_is_not_a_recent_files_list_is_ignored_with_one_line(tmp_path, blob, detail):
    from app import recent

    path = tmp_path / "recent.json"
    path.write_bytes(blob)
    assert recent.load(path) == ([], f"recent files: ignored {path} ({detail}); a new list starts")


def test_the_recent_files_list_of_a_scene_its_cap_and_its_file(scene, tmp_path):
    """A missing file is an empty list and no problem; ``recent=0`` keeps (and writes) nothing; a scene of a model
    on a mesh file puts both before the older entries, once each; the file holds the format, version and list."""
    import dataclasses
    import json

    from app import recent
    from app.options import ViewerOptions

    path = tmp_path / "recent.json"
    assert recent.load(path) == ([], None)
    mesh, model = str(tmp_path / "critter.obj"), str(tmp_path / "handles.safetensors")
    both = dataclasses.replace(scene, mesh_path=mesh, model_path=model)
    ViewerState(both, ViewerOptions(recent=0), threaded=False, recent_file=path).close()
    assert not path.exists()
    recent.save(path, ["/old.obj", mesh])
    state = ViewerState(both, ViewerOptions(recent=3), threaded=False, recent_file=path)
    state.close()
    assert sorted(state.recent[:2]) == sorted([mesh, model]) and state.recent[2:] == ["/old.obj"]
    assert json.loads(path.read_text()) == {"format": "njf-viewer-recent", "version": 1, "files": state.recent}


_VALID = ("arap_chunk, compile, distortion_threshold, ground_truth_layout, handle_radius, history, pick_pixels, "
          "recent, resolution, shadow_faces, threads")


@pytest.mark.parametrize("values, message", [
    ({"threads": 1025}, "viewer options: threads must be from 0 to 1024, got 1025"),
    ({"distortion_threshold": 1.0}, "viewer options: distortion_threshold must be > 1, got 1.0"),
    ({"handle_radius": 0.0}, "viewer options: handle_radius must be in (0, 1), got 0.0"),
    ({"handle_radius": 1.0}, "viewer options: handle_radius must be in (0, 1), got 1.0"),
    ({"pick_pixels": -0.5}, "viewer options: pick_pixels must be >= 0, got -0.5"),
    ({"arap_chunk": 0}, "viewer options: arap_chunk must be >= 1, got 0"),
    ({"history": 0}, "viewer options: history must be >= 1, got 0"),
    ({"recent": -1}, "viewer options: recent must be >= 0, got -1"),
    ({"shadow_faces": -1}, "viewer options: shadow_faces must be >= 0, got -1"),
    ({"resolution": "gigantic"}, "viewer options: resolution must be one of coarse, medium, fine, huge, got "
                                 "'gigantic'"),
    ({"compile": 1}, "view: option 'compile' must be true or false, got 1"),
    ({"threads": 1.5}, "view: option 'threads' must be an integer, got 1.5"),
    ({"distortion_threshold": 10**400}, f"view: option 'distortion_threshold' must be a float, got {10**400}"),
    ({"handle_size": 0.1, "colour": 1}, f"view: unknown option(s) 'colour', 'handle_size'; valid options are {_VALID}"),
])
def test_viewer_options_bounds_types_and_unknown_keys_in_one_line(values, message):
    from app.options import ViewerOptions
    from njf.errors import OptionsError
    from njf.options import options_from_dict

    with pytest.raises(OptionsError) as err:
        options_from_dict(ViewerOptions, values, "view")
    assert str(err.value) == message


def test_viewer_options_accept_their_bounds():
    from app.options import ViewerOptions
    from njf.options import options_from_dict

    edges = {"threads": 1024, "distortion_threshold": 1.0001, "handle_radius": 1e-6, "pick_pixels": 0, "arap_chunk": 1,
             "history": 1, "recent": 0, "shadow_faces": 0, "resolution": "huge", "ground_truth_layout": "overlay"}
    options = options_from_dict(ViewerOptions, edges, "view")
    assert {k: getattr(options, k) for k in edges} == edges and isinstance(options.pick_pixels, float)
