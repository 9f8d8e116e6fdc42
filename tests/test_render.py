"""``render``: every shipped preset rendered headless (EGL) at 160 x 120 in a subprocess, and the files checked.

Shipped presets whose model files are not trained yet are rendered with tiny stand-ins (see
:func:`test_presets.filled_in`), so every shipped preset's schema, configurations and views are exercised.
One subprocess renders everything (polyscope initializes once per process); a second renders one preset
again to show that two runs write identical bytes. Skipped where EGL cannot start.
"""
from __future__ import annotations

import json
import re
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from app import overlays, render, shaders
from app.preset import COMPOSITE, MeshSource, Overlay, Preset, Turntable, load_preset
from njf.errors import NJFError, OptionsError
from njf.shapes import critter, sphere
from test_presets import SHIPPED, filled_in, tiny, write_json  # noqa: F401 - the fixture is used here

ROOT = Path(__file__).resolve().parents[1]
W, H = 160, 120
BACKGROUND = np.array([255, 255, 255])

#: Runs the jobs ``[[preset folder, out folder, {with_overrides keywords}], ...]`` given as JSON in argv[1].
SCRIPT = textwrap.dedent("""
    import json, sys
    import torch
    from app import render
    from app.preset import load_preset
    from njf.errors import NJFError

    torch.set_num_threads(1)
    try:
        render.start_headless()
    except NJFError as e:
        print(e)
        sys.exit(77)
    for folder, out, overrides in json.loads(sys.argv[1]):
        render.render(render.with_overrides(load_preset(folder), **overrides), out, say=lambda line: None)
""")


def run_jobs(jobs, tmp_path) -> None:
    run = subprocess.run([sys.executable, "-c", SCRIPT, json.dumps([[str(a), str(b), c] for a, b, c in jobs])],
                         cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env={**os.environ, "NJF_CACHE_DIR": str(tmp_path / "cache"), "PYTHONPATH": str(ROOT)})
    if run.returncode == 77:
        pytest.skip(f"EGL unavailable: {run.stdout.strip()[-200:]}")
    assert run.returncode == 0, run.stderr[-3000:]


@pytest.fixture(scope="module")
def rendered(tmp_path_factory, tiny):
    """Every shipped preset at 160 x 120, compare-arap also transparent with the flat material, uv-patches
    also as a turntable with an MP4 where imageio-ffmpeg is installed; ``name -> (preset, out)``."""
    root = tmp_path_factory.mktemp("render")
    small = {"width": W, "height": H, "supersample": 1}
    jobs, out = [], {}
    for name in SHIPPED:
        folder, _ = filled_in(name, tiny, root / "presets")
        out[name] = (load_preset(folder), root / name)
        jobs.append((folder, root / name, small))
    d = json.loads((out["compare-arap"][0].path.parent / "preset.json").read_text())
    flat = write_json(root / "presets" / "flat" / "preset.json", {**d, "material": "flat"}).parent
    jobs.append((flat, root / "flat", {**small, "transparent": True}))
    out["flat"] = (load_preset(flat), root / "flat")
    try:
        render._require_video()
        video = True
    except NJFError:
        video = False
    uv = out["uv-patches"][0].path.parent
    jobs.append((uv, root / "turntable", {**small, "turntable": 3, "mp4": video}))
    out["turntable"] = (load_preset(uv), root / "turntable")
    run_jobs(jobs, root)
    return out, root, video


def png(path: Path) -> np.ndarray:
    return shaders.read_png(path)


def expected_files(preset) -> set[str]:
    views = preset.views or {render.DEFAULT_VIEW: None}
    names = {f"{v}_{c}_{m.name}.png" for v in views for c in preset.configurations for m in preset.methods}
    if len(preset.methods) > 1:
        names |= {f"{v}_{c}_{COMPOSITE}.png" for v in views for c in preset.configurations}
    return names | ({"colorbar.png"} if preset.overlay is not None else set())


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_preset_renders_its_files_at_the_requested_size(rendered, name):
    out, _, _ = rendered
    preset, folder = out[name]
    assert {p.name for p in folder.iterdir()} == expected_files(preset)
    for m in preset.methods:
        for path in folder.glob(f"*_{m.name}.png"):
            pixels = png(path)
            assert pixels.shape == (H, W, 3)
            np.testing.assert_array_equal(pixels[0, 0], BACKGROUND)
            covered = (np.abs(pixels.astype(int) - BACKGROUND).sum(axis=2) > 24).mean()
            assert 0.03 < covered < 0.6, (path.name, covered)  # the mesh fills a plausible part of the frame
    for path in folder.glob(f"*_{COMPOSITE}.png"):
        n, gap, band = len(preset.methods), max(2, W // 40), render.label_band(H)
        assert png(path).shape == (H + band, n * W + (n - 1) * gap, 3)


def test_the_background_is_transparent_where_asked(rendered):
    out, _, _ = rendered
    preset, folder = out["flat"]
    for m in preset.methods:
        pixels = png(next(folder.glob(f"*_{m.name}.png")))
        assert pixels.shape == (H, W, 4)
        alpha = pixels[..., 3]
        assert alpha[0, 0] == 0 and alpha[:, 0].max() == 0
        assert 0.03 < (alpha == 255).mean() < 0.6  # the mesh is opaque
        shadow = (alpha > 0) & (alpha < 255)
        assert shadow.sum() > 20  # the shadow-only ground: partly transparent shadow
        # dark, in straight alpha: it was near-white (RGB 235-249), a light halo over any darker background
        assert pixels[shadow][:, :3].mean() < 30
    opaque = png(next(out["compare-arap"][1].glob("*_njf.png")))
    clear = png(next(folder.glob("*_njf.png")))[..., 3] == 0
    np.testing.assert_array_equal(opaque[clear], 255)  # where nothing is drawn, the opaque image is background


def test_composite_labels_stay_legible_on_small_figures():
    """`render uv-patches --width 320` (images 320x160) drew its labels 8 pixels tall."""
    images = [np.full((160, 320, 3), 255, np.uint8)] * 3
    pixels = render.composite(images, ["SLIM", "NJF", "LSCM"], (1.0, 1.0, 1.0))
    ink = (pixels[160:] < 128).any(axis=2)
    rows = np.flatnonzero(ink.any(axis=1))
    assert rows.max() - rows.min() + 1 >= 9  # the capitals' height in pixels


def test_composite_labels_draw_the_characters_of_figure_labels():
    """PIL's built-in font drew é, —, σ, ≤ and ₁ as the same missing-glyph box: labels like "Tutte–Floater" or
    "σ₁ ≤ 10" came out broken. Each of them now draws differently from the others and from a box."""
    from app.preset import _label

    inks = {}
    for ch in "éσ≤—₁?":
        _label(f"a {ch}", "label")  # the preset takes it
        pixels = render.composite([np.full((200, 400, 3), 255, np.uint8)], [ch], (1.0, 1.0, 1.0))
        inks[ch] = (pixels[200:] < 128).any(axis=2).tobytes()
    assert len(set(inks.values())) == len(inks)


def test_two_renders_write_identical_files(rendered, tmp_path):
    out, root, _ = rendered
    preset, first = out["uv-patches"]
    again = tmp_path / "again"
    run_jobs([(preset.path.parent, again, {"width": W, "height": H, "supersample": 1})], root)
    names = sorted(p.name for p in first.iterdir())
    assert names == sorted(p.name for p in again.iterdir())
    for name in names:
        assert (first / name).read_bytes() == (again / name).read_bytes(), name


def test_a_zero_one_colorbar_marks_only_its_two_values(tmp_path):
    """The fold-over overlay's values are 0 and 1; its colorbar was marked 0.0, 0.2, ..., 1.0."""
    spec_cmap = shaders.colormap_names()[0]
    marked = {}
    for name, ticks in (("default", None), ("two", (0.0, 1.0))):
        _, (left, top, right, bottom) = render.colorbar(tmp_path / f"{name}.png", spec_cmap, (0.0, 1.0), "folded",
                                                        ticks=ticks)
        pixels = png(tmp_path / f"{name}.png")[..., :3].astype(int).sum(axis=2)
        below = pixels[bottom + 2: bottom + (bottom - top)]  # the tick labels' rows
        at = [left + round(f * (right - left)) for f in (0.0, 0.2, 1.0)]
        marked[name] = [bool((below[:, x - 6: x + 6] < 300).any()) for x in at]
    assert marked == {"default": [True, True, True], "two": [True, False, True]}


def test_the_colorbar_shows_the_overlay_colormap_and_range(rendered, tmp_path):
    out, _, _ = rendered
    preset, folder = out["compare-arap"]
    spec = preset.overlay
    assert spec.vminmax() == (0.0, 5.0)
    colors = np.round(255 * shaders.colormap_colors(spec.colormap)).astype(int)
    _, (left, top, right, bottom) = render.colorbar(tmp_path / "bar.png", spec.colormap, spec.vminmax(),
                                                    render.COLORBAR_LABELS[spec.name], width=W)
    assert (tmp_path / "bar.png").read_bytes() == (folder / "colorbar.png").read_bytes()
    pixels = png(folder / "colorbar.png")[..., :3].astype(int)
    assert pixels.shape[:2] == (160, 800)  # a 160 px render's colorbar is raised to 800 px, legible
    render.colorbar(tmp_path / "wide.png", spec.colormap, spec.vminmax(), "x", width=2400)
    assert png(tmp_path / "wide.png").shape[:2] == (480, 2400)  # it followed --width (it was always 1200 x 240)
    row = pixels[(top + bottom) // 2]
    np.testing.assert_array_equal(row[left + 2], colors[0])  # the low end is the colormap's first colour
    np.testing.assert_array_equal(row[right - 3], colors[-1])  # the high end its last
    middle = row[(left + right) // 2]
    assert np.abs(colors - middle).sum(axis=1).min() <= 3  # and the middle is one of its colours


def test_overlay_colours_are_the_colormap_colours(rendered):
    """Flat shading draws the overlay's colours exactly: every opaque mesh pixel is a colour of the colormap, and
    the prediction's pixels spread over the colormap as its error does."""
    out, _, _ = rendered
    preset, folder = out["flat"]
    colors = np.round(255 * shaders.colormap_colors(preset.overlay.colormap)).astype(int)
    pixels = png(next(folder.glob("*_njf.png"))).astype(int)
    inside = pixels[..., 3] == 255
    inside[1:-1, 1:-1] &= inside[:-2, 1:-1] & inside[2:, 1:-1] & inside[1:-1, :-2] & inside[1:-1, 2:]
    distance = np.abs(pixels[inside][:, None, :3] - colors[None]).sum(axis=2)
    index = distance.argmin(axis=1)
    distance = distance.min(axis=1)
    assert inside.sum() > 300 and np.mean(distance <= 6) > 0.95, np.percentile(distance, [50, 90, 99])
    # The colours follow the values: the tiny model's prediction is off the ARAP ground truth nearly everywhere
    # (10th-90th percentile of the drawn colours 27-79 of 256); values drawn as zeros passed the check above.
    assert np.mean(index == 0) < 0.5 and len(np.unique(index)) >= 20, (np.mean(index == 0), np.unique(index))
    gt = png(next(folder.glob("*_arap.png"))).astype(int)
    inside = gt[..., 3] == 255
    assert np.abs(gt[inside][:, :3] - colors[0]).sum(axis=1).max() <= 6  # ground truth: zero error everywhere


def test_turntable_frames_and_video(rendered):
    out, _, video = rendered
    preset, folder = out["turntable"]
    for m in preset.methods:
        frames = sorted((folder / "turntable" / f"default_{m.name}").iterdir())
        assert [p.name for p in frames] == ["0000.png", "0001.png", "0002.png"]
        first, second = png(frames[0]), png(frames[1])
        assert first.shape == (H, W, 3) and np.abs(first.astype(int) - second).max() > 50  # the camera moved
        mp4 = folder / "turntable" / f"default_{m.name}.mp4"
        assert mp4.is_file() == video and (not video or mp4.stat().st_size > 1000)
    if video:
        import imageio.v2 as imageio

        reader = imageio.get_reader(str(mp4))
        assert reader.count_frames() == 3 and reader.get_meta_data()["size"] == (W, H)
        reader.close()


def test_a_missing_file_fails_before_anything_is_written(tmp_path, tiny):
    d = json.loads((ROOT / "presets" / "compare-arap" / "preset.json").read_text())
    d["methods"][1]["model"] = "gone.safetensors"
    folder = write_json(tmp_path / "bad" / "preset.json", d).parent
    out = tmp_path / "out"
    run = subprocess.run([sys.executable, "main.py", "render", str(folder), "--out", str(out)], cwd=ROOT,
                         capture_output=True, text=True, timeout=120,
                         env={**os.environ, "NJF_CACHE_DIR": str(tmp_path / "cache")})
    assert run.returncode == 2 and not out.exists()
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in run.stderr
    assert lines[0].startswith(f"error: {folder / 'preset.json'}: methods[1].model: no such file gone.safetensors")


def test_a_mesh_of_another_surface_is_refused_before_it_is_prepared(tiny, tmp_path, monkeypatch):
    """The handle regions' transfer refuses another surface; render must not first spend the mesh's
    preparation (WKS, factorization: 20 s for the 270K-triangle Igea scan) on it."""
    from njf import evaluate
    from njf.checkpoint import load_model
    from njf.shapes import sphere

    folder, _ = filled_in("critter-arap", tiny, tmp_path)
    preset = load_preset(folder)
    models = {m.name: load_model(m.model) for m in preset.models}
    prepared = []
    monkeypatch.setattr(evaluate, "prepare_for", lambda *a, **k: prepared.append(1))
    with pytest.raises(NJFError, match="not a triangulation of the training surface"):
        render._deformation_shapes(preset, models, *sphere(3), "handles", say=lambda line: None)
    assert prepared == []


def test_sizes_beyond_the_renderer_are_refused(tiny, tmp_path):
    folder, _ = filled_in("critter-arap", tiny, tmp_path)
    preset = load_preset(folder)
    assert render.with_overrides(preset, width=4096, supersample=4).resolution == (4096, 3072)
    assert render.with_overrides(preset, height=120).resolution == (160, 120)
    with pytest.raises(NJFError, match="exceeds 16384 pixels per side"):
        render.with_overrides(preset, width=8192, supersample=3)
    with pytest.raises(NJFError, match=r"^--width must be 16 to 8192 pixels, got 9000$"):
        render.with_overrides(preset, width=9000, height=100)
    for flag, value in (("width", 0), ("height", 100000)):  # "got [0, 16]", a height nobody typed
        with pytest.raises(NJFError, match=rf"^--{flag} must be 16 to 8192 pixels, got {value}$"):
            render.with_overrides(preset, **{flag: value})
    with pytest.raises(NJFError, match=r"^--height 8000 makes the width 10667 at the preset's aspect ratio \(1600 x "
                                       r"1200\), more than 8192; give both --width and --height$"):
        render.with_overrides(preset, height=8000)  # "got [10667, 8000]"

    # at the limits: 16 pixels (a side computed below it is raised to it) and 8192 (one computed there is taken)
    assert render.with_overrides(preset, width=16).resolution == (16, 16)
    assert render.with_overrides(preset, height=16).resolution == (21, 16)
    assert render.with_overrides(preset, width=8192).resolution == (8192, 6144)
    assert render.with_overrides(preset, height=6144).resolution == (8192, 6144)
    with pytest.raises(NJFError, match=r"^--width must be 16 to 8192 pixels, got 15$"):
        render.with_overrides(preset, width=15)

    with pytest.raises(NJFError, match="--mp4 needs turntable frames"):
        render.with_overrides(preset, mp4=True)
    with pytest.raises(NJFError, match=r"^--mp4 needs turntable frames: add --turntable N \(N >= 2\)$"):
        render.with_overrides(preset, turntable=1, mp4=True)
    assert render.with_overrides(preset, turntable=2, mp4=True).turntable == Turntable(2, True, 24, 360.0)
    assert render.with_overrides(preset, turntable=3600).turntable.frames == 3600
    for frames in (-5, 3601):  # -5 used to say 'wrote -5 frames' and render none; 10**6, for days
        with pytest.raises(NJFError, match=rf"frames must be 0 to 3,600 .*, got {frames} frames at 24 fps$"):
            render.with_overrides(preset, turntable=frames)  # was "got Turntable(frames=-5, mp4=False, ...)"


def test_an_output_folder_that_cannot_be_written_is_refused_before_any_shape_is_computed(tiny, tmp_path, monkeypatch):
    """``--out notes.txt`` (a file) prepared the mesh and rendered every still (19 s), then failed to write."""
    folder, _ = filled_in("critter-arap", tiny, tmp_path)
    (tmp_path / "notes.txt").write_text("mine")
    monkeypatch.setattr(render, "compute", lambda *a, **k: pytest.fail("computed before the folder was checked"))
    with pytest.raises(NJFError, match=rf"^{tmp_path / 'notes.txt'}/x: cannot write \({tmp_path / 'notes.txt'} is a "
                                       rf"file, not a folder\)$"):
        render.render(load_preset(folder), tmp_path / "notes.txt" / "x")


def test_a_handle_target_too_far_to_frame_is_refused(tiny, tmp_path):
    """A target at 1e30 rendered blank images with exit status 0 (polyscope: "lookAt() yielded an invalid view")."""
    folder, _ = filled_in("critter-arap", tiny, tmp_path)
    d = json.loads((folder / "preset.json").read_text())
    d["configurations"] = {"far": {"head": [1e30, 0.0, 0.0]}}
    d["methods"] = d["methods"][:1]
    preset = load_preset(write_json(folder / "preset.json", d))
    with pytest.raises(NJFError, match=r"^configuration 'far', method 'njf': the shape reaches .* from the mesh's "
                                       r"centre, more than 100 times its diagonal \(.*\); no view can frame it$"):
        render.compute(preset, say=lambda line: None)


def test_extents_too_far_to_frame_are_refused_before_any_shape_is_computed(tiny, tmp_path, monkeypatch):
    """Extents of +-1e300 rendered all-white images with exit status 0 (and overflow warnings)."""
    folder, _ = filled_in("critter-arap", tiny, tmp_path)
    d = json.loads((folder / "preset.json").read_text())
    d["methods"] = d["methods"][:1]
    for far, refused in ((1e300, True), (10.0, False)):
        d["extents"] = {"low": [-far] * 3, "high": [far] * 3}
        preset = load_preset(write_json(folder / "preset.json", d))
        monkeypatch.setattr(render, "_deformation_shapes", lambda *a, **k: pytest.fail("computed first"))
        if refused:
            with pytest.raises(NJFError, match=r"^extents reach 1e\+300 from the mesh's centre, more than 100 "
                                               r"times its diagonal \(.*\); no view can frame them$"):
                render.compute(preset, say=lambda line: None)
        else:  # within 100 diagonals of the critter (about 1.2): goes on to compute the shapes
            with pytest.raises(pytest.fail.Exception, match="computed first"):
                render.compute(preset, say=lambda line: None)


def test_render_prints_one_line_each_with_long_numbers_shortened(tiny, tmp_path, capsys):
    """render printed its lines with print: a handle moved 1e30 gave a note with a 33-digit percentage."""
    from types import SimpleNamespace

    folder, _ = filled_in("critter-arap", tiny, tmp_path)
    d = json.loads((folder / "preset.json").read_text())
    d["configurations"], d["methods"] = {"far": {"head": [0.0, 1e30, 0.0]}}, d["methods"][:1]
    write_json(folder / "preset.json", d)
    args = SimpleNamespace(preset=str(folder), out=str(tmp_path / "fig"), threads=1, width=None, height=None,
                           supersample=None, transparent=False, turntable=None, mp4=False)
    with pytest.raises(NJFError, match="no view can frame it"):
        render._cmd_render(args)
    notes = [line for line in capsys.readouterr().out.splitlines() if line.startswith("note: far, njf: ")]
    assert len(notes) == 1 and re.search(r"moved 1e\+30, \d{8}\.\.\. \(33 digits\)% of the farthest", notes[0])


def test_a_shape_that_is_not_finite_is_refused_like_one_too_far():
    """polyscope's lookAt fails on a NaN scene box and every image comes out blank: NaN is not within reach."""
    V, _ = critter("coarse")
    within = render._within_reach(V)
    within(V * 50.0, "the shape reaches", "it")  # well within 100 diagonals
    with pytest.raises(NJFError, match=r"^the shape reaches nan from the mesh's centre, more than 100 times its "
                                       r"diagonal \(.*\); no view can frame it$"):
        within(np.array([[np.nan, 0.0, 0.0]]), "the shape reaches", "it")


def test_figure_views_frame_the_scene_box_at_the_image_aspect():
    """Direction views are fitted to the box at the preset's width over height; other views are kept; no views:
    one ``default`` view framing the box."""
    from types import SimpleNamespace

    from app.views import DEFAULT_DIRECTION, View, framing

    box = SimpleNamespace(low=np.array([-1.0, -0.5, -0.2]), high=np.array([1.0, 0.5, 0.2]))
    eye = View(20.0, eye=(0.0, 1.0, 4.0), target=(0.0, 0.0, 0.0))
    preset = Preset(MeshSource(critter="coarse"), (), resolution=(1600, 800),
                    views={"side": View(25.0, direction=(1.0, 0.2, 0.1)), "eye": eye})
    assert render.figure_views(preset, box) == {"side": framing(box.low, box.high, 25.0, 2.0, (1.0, 0.2, 0.1)),
                                                "eye": eye}
    assert render.figure_views(Preset(preset.mesh, (), resolution=(1600, 800)), box) == {
        render.DEFAULT_VIEW: framing(box.low, box.high, 30.0, 2.0, DEFAULT_DIRECTION)}


@pytest.mark.parametrize("aspect", [0.25, 0.5, 0.75, 1.0, 4.0 / 3.0, 4.0])
def test_a_direction_view_fits_the_scene_box_in_portrait_images_too(aspect):
    """The box's corners lie in the middle 85% of the image at any aspect: given the aspect as a width of pixels,
    a side under one pixel counted as one, so every portrait image was framed as a square (a 200 x 800 render cut
    off the critter's head and tail)."""
    from app.camera import box_corners
    from app.views import DEFAULT_DIRECTION, framing

    low, high = np.array([-0.46, -0.37, -0.14]), np.array([0.49, 0.37, 0.14])
    view = framing(low, high, 30.0, aspect, DEFAULT_DIRECTION)
    eye, target = np.array(view.eye), np.array(view.target)
    f = (target - eye) / np.linalg.norm(target - eye)
    r = np.cross(f, [0.0, 1.0, 0.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    v = box_corners(low, high) - eye
    t = np.tan(np.radians(30.0) / 2)
    x, y = (v @ r) / (v @ f) / (t * aspect), (v @ u) / (v @ f) / t  # normalized device coordinates
    assert max(np.abs(x).max(), np.abs(y).max()) == pytest.approx(0.85, abs=1e-3)  # the tighter side fills 85%
    assert np.abs(x).max() <= 0.851 and np.abs(y).max() <= 0.851


def test_a_turntable_that_would_look_straight_down_is_refused_before_any_still():
    """A first view whose eye is above the scene's centre (looking elsewhere) is valid, its orbit is not: the
    error came after every still had been rendered; render() computes the orbit first."""
    from types import SimpleNamespace

    from app.preset import Turntable
    from app.views import View

    box = SimpleNamespace(low=np.array([-0.1, -0.1, -0.1]), high=np.array([0.1, 0.1, 0.1]))
    first = View(30.0, eye=(0.0, 0.0, 3.0), target=(0.5, 0.0, 0.0))
    orbit = render._orbit(Turntable(4, False, 24, 360.0), first, box, 4 / 3)
    np.testing.assert_allclose([v.eye for v in orbit], [[0, 0, 3], [3, 0, 0], [0, 0, -3], [-3, 0, 0]], atol=1e-12)
    with pytest.raises(NJFError, match="turntable of the first view: .* cannot be vertical"):
        render._orbit(Turntable(4, False, 24, 360.0), View(30.0, eye=(0.0, 3.0, 0.0), target=(0.5, 0.0, 0.0)), box,
                      4 / 3)


def test_a_turntable_of_an_orthographic_polyscope_view_stays_orthographic_at_its_zoom():
    """A first view of polyscope's JSON with ``projectionMode`` Orthographic (no ``ortho_height``) orbited into
    perspective frames (a still 111 pixels wide, its turntable frames 93). The frames span the height the view's
    field of view gives at the scene's length scale, the box's diagonal."""
    from types import SimpleNamespace

    from app.camera import ortho_half_height
    from app.preset import Turntable
    from app.views import View

    vm = [1, 0, 0, -0.02, 0, 1, 0, 0, 0, 0, 1, -3, 0, 0, 0, 1]
    first = View.from_dict({"polyscope": {"viewMat": vm, "projectionMode": "Orthographic"}, "fov": 45})
    box = SimpleNamespace(low=np.array([-0.5, -0.4, -0.2]), high=np.array([0.5, 0.4, 0.2]))
    frames = render._orbit(Turntable(frames=3, degrees=90), first, box, 4 / 3)
    height = 2.0 * ortho_half_height(float(np.linalg.norm(box.high - box.low)), 45.0)
    assert [v.orthographic for v in frames] == [True] * 3 and {v.ortho_height for v in frames} == {height}
    with pytest.raises(OptionsError, match=r"polyscope.projectionMode must be 'Perspective' or 'Orthographic', "
                                           r"got 'Ortho'"):  # polyscope drew it in perspective without a word
        View.from_dict({"polyscope": {"viewMat": vm, "projectionMode": "Ortho"}, "fov": 30})


def test_every_turntable_frame_shows_the_whole_scene_box():
    """The orbit kept the first view's distance, fitted to a wide pair (a UV patch beside its layout) from the front:
    turned a quarter, the nearer end ran off the bottom of the frame. Every frame now holds the box's corners."""
    from types import SimpleNamespace

    from app.preset import Turntable
    from app.views import framing

    box = SimpleNamespace(low=np.array([-2.0, -0.5, -0.2]), high=np.array([2.0, 0.5, 0.2]))
    aspect = 2.0
    first = framing(box.low, box.high, 30.0, aspect, direction=(0.0, 0.4, 1.0))  # a still fitted to the pair
    orbit = render._orbit(Turntable(12, False, 24, 360.0), first, box, aspect)
    corners = np.array(np.meshgrid(*zip(box.low, box.high))).reshape(3, -1).T
    tan_y = np.tan(np.radians(30.0) / 2)
    worst = 0.0
    for view in orbit:
        eye, target = np.array(view.eye), np.array(view.target)
        forward = (target - eye) / np.linalg.norm(target - eye)
        right = np.cross(forward, [0.0, 1.0, 0.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        Q = corners - eye
        depth = Q @ forward
        worst = max(worst, np.max(np.abs(Q @ right) / depth / (tan_y * aspect)), np.max(np.abs(Q @ up) / depth / tan_y))
    assert 0.8 < worst <= 0.85 + 1e-9  # within the fill, and tight at its widest frame
    assert len({round(float(np.linalg.norm(np.subtract(v.eye, v.target))), 9) for v in orbit}) == 1  # one distance


@pytest.mark.parametrize("name", sorted(overlays.NEEDS_GROUND_TRUTH))
def test_error_overlays_of_a_figure_measure_the_map_against_the_ground_truth(name):
    """The jacobian error overlay failed every render (it was handed the jacobians where it takes the map)."""
    from types import SimpleNamespace

    from app.preset import Overlay
    from njf import metrics, prepare
    from njf.shapes import sphere

    V, F = sphere(2)
    mesh = prepare(V, F, cache_dir=False)
    X_gt = V * np.array([1.0, 1.5, 0.7])
    X = X_gt + 0.01 * np.sin(7.0 * V)
    shown = render._deformation_overlay(SimpleNamespace(overlay=Overlay(name)), mesh, X, SimpleNamespace(X=X_gt))
    if name == "jacobian error":
        J, J_gt = mesh.solver.jacobians(X), mesh.solver.jacobians(X_gt)
        np.testing.assert_allclose(shown.values, np.linalg.norm((J - J_gt).reshape(len(F), -1), axis=1))
        assert shown.summary.startswith(f"L2-J {metrics.l2_j(J, J_gt, mesh.ops.areas):.4g} ")
        # The max is per triangle, the colorbar's unit; L2-J is 10x the mean: "L2-J 2.274 (max 2.67)" read as if the
        # largest error were barely above the mean. A uniform 10% stretch errs by 0.1 sqrt(2) on every triangle.
        stretched = render._deformation_overlay(SimpleNamespace(overlay=Overlay(name)), mesh, 1.1 * V,
                                                SimpleNamespace(X=V))
        assert stretched.summary == "L2-J 1.414 (10 x the area-weighted mean |J - J_gt|; max 0.141)"
    else:
        assert shown.summary.startswith(f"L2-V {metrics.l2_v(X, X_gt, mesh.ops.masses):.4g} ")
    assert shown.values.min() >= 0 and shown.values.max() > 0


@pytest.mark.parametrize("name", overlays.OVERLAYS)
def test_a_figure_overlay_has_the_preset_colormap_and_range_and_counts_what_it_says(name):
    """The preset's colormap and range are the drawn overlay's; distortion counts the triangles above the range's
    top (its threshold), inverted its folds in percent."""
    from types import SimpleNamespace

    from njf import metrics, prepare

    V, F = sphere(2)
    mesh = prepare(V, F, cache_dir=False)
    X = V * np.array([1.0, 1.5, 0.7])
    X[0] *= -0.5  # folds the triangles around vertex 0
    shown = render._deformation_overlay(SimpleNamespace(overlay=Overlay(name, "njf-viridis", (1.0, 1.45))), mesh, X,
                                        SimpleNamespace(X=V))
    assert (shown.name, shown.cmap, shown.vminmax) == (name, "njf-viridis", (1.0, 1.45))
    if name == "distortion":
        d = metrics.distortion(mesh.solver.jacobians(X))
        above = int((d > 1.45).sum())
        assert 0 < above < int((d > 1.0).sum()) and shown.summary == f"{above} triangles above 1.45 (max {d.max():.3g})"
    elif name == "inverted":
        flips = metrics.inverted_3d(F, X, V)
        assert shown.summary == f"{int(flips.sum())} inverted triangles ({100.0 * flips.mean():.2f}%)"
        assert flips.sum() == 3 and shown.summary.endswith(f"({100 * 3 / len(F):.2f}%)")


def test_distortion_counts_the_triangles_strictly_above_the_threshold():
    """A triangle at the threshold has the top colour but is not counted as above it."""
    from types import SimpleNamespace

    J = np.array([[[2.0, 0.0], [0.0, 1.0], [0.0, 0.0]], [[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]],
                  [[3.0, 0.0], [0.0, 1.0], [0.0, 0.0]]])  # distortions 2, 1, 3
    mesh = SimpleNamespace(solver=SimpleNamespace(jacobians=lambda X: J))
    shown = overlays.distortion(mesh, None, 2.0)
    np.testing.assert_array_equal(shown.values, [2.0, 1.0, 3.0])
    assert (shown.vminmax, shown.summary) == ((1.0, 2.0), "1 triangles above 2 (max 3)")


@pytest.mark.parametrize("width, gap", [(40, 2), (79, 2), (80, 2), (160, 4)])
def test_composite_images_are_apart_by_a_gap_of_background(width, gap):
    images = [np.zeros((30, width, 3), np.uint8)] * 3
    pixels = render.composite(images, ["a", "b", "c"], (1.0, 1.0, 1.0))
    assert pixels.shape == (30 + render.label_band(30), 3 * width + 2 * gap, 3)
    for k in (1, 2):  # the gap before image k is white, the images themselves black
        x = k * (width + gap)
        assert (pixels[:30, x - gap:x] == 255).all() and (pixels[:30, x:x + width] == 0).all()


def test_composite_labels_are_legible_on_dark_backgrounds_and_fit_under_their_image():
    """Labels were always dark grey, invisible on a dark background; a label wider than its image ran off the
    composite's edge and under the next image's label. Long labels shrink to 12 pixels, then end in an ellipsis."""
    dark = render.composite([np.full((120, 160, 3), 26, np.uint8)] * 2, ["NJF", "ARAP"], (0.1, 0.1, 0.12))
    band = dark[120:].astype(int).sum(axis=2)
    assert np.abs(band - band[0, 0]).max() > 450  # light ink on the dark band
    light = render.composite([np.full((120, 160, 3), 230, np.uint8)] * 2, ["NJF", "ARAP"], (1.0, 1.0, 1.0))
    assert light[120:].astype(int).sum(axis=2).min() < 200  # dark ink on white, as before
    label = "NJF trained on the full bumpy height-field set, 200 epochs"
    out = render.composite([np.full((160, 320, 3), 200, np.uint8)] * 2, [label, "ARAP"], (1, 1, 1))
    gap = max(2, 320 // 40)
    ink = out[160:].astype(int).sum(axis=2) < 600
    cols = np.flatnonzero(ink.any(axis=0))
    assert cols.min() >= gap and cols[cols < 320 + gap].max() < 320 - gap + 2  # inside its own image's width
    from PIL import Image, ImageDraw
    text, font = render._fitted_label(ImageDraw.Draw(Image.new("RGB", (1, 1))), label, 30, 320 - 2 * gap)
    assert font.size == render.MIN_LABEL_PX and text.endswith("…") and label.startswith(text[:-1].rstrip())
    text, font = render._fitted_label(ImageDraw.Draw(Image.new("RGB", (1, 1))), "NJF", 30, 300)
    assert (text, font.size) == ("NJF", 30)


def test_an_opaque_image_is_the_transparent_one_over_its_background(tiny, tmp_path):
    """polyscope tone-maps its background: 0.1 grey came out as 93 of 255 where the composite's band drew 26, and
    a transparent render's shadow laid over white was up to 42 levels darker than the opaque render's. Every frame is
    now rendered transparent, and an opaque one laid over the background colour exactly."""
    folder, _ = filled_in("critter-arap", tiny, tmp_path / "presets")
    d = json.loads((folder / "preset.json").read_text())
    dark = write_json(tmp_path / "presets" / "dark" / "preset.json", {**d, "background": [0.1, 0.1, 0.12]}).parent
    small = {"width": W, "height": H, "supersample": 1}
    run_jobs([(folder, tmp_path / "o", small), (folder, tmp_path / "t", {**small, "transparent": True}),
              (dark, tmp_path / "d", small)], tmp_path)
    name = sorted(p.name for p in (tmp_path / "o").glob("*.png") if "composite" not in p.name
                  and p.name != "colorbar.png")[0]
    from PIL import Image

    opaque, clear, on_dark = (np.asarray(Image.open(tmp_path / k / name)).astype(float) for k in "otd")
    a = clear[..., 3:] / 255.0
    assert (a < 1).any() and (a > 0).any()  # a background, and a mesh and its shadow over it
    np.testing.assert_allclose(clear[..., :3] * a + 255.0 * (1 - a), opaque, atol=1.01)
    np.testing.assert_allclose(on_dark[0, 0], np.rint([25.5, 25.5, 30.6]), atol=0)
    np.testing.assert_allclose(clear[..., :3] * a + np.array([25.5, 25.5, 30.6]) * (1 - a), on_dark, atol=1.01)


def test_the_near_plane_never_clips_the_scene_box():
    """polyscope's near plane is a ratio of the length scale (its far plane of the distance to the view centre): a
    ratio computed against the distance put the near plane past a flat layout seen wide-angle from 1 unit away,
    and the image came out blank."""
    script = textwrap.dedent("""
        import numpy as np, polyscope as ps
        from app import views
        ps.set_allow_headless_backends(True)
        ps.init('openGL3_egl'); ps.set_window_size(200, 150); ps.set_ground_plane_mode('none')
        ps.register_surface_mesh('m', np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float),
                                 np.array([[0, 1, 2], [0, 2, 3]]))
        views.fix_extents(np.array([-1, -1, -0.01]), np.array([1, 1, 0.01]))
        ps.set_background_color((0, 0, 0, 0))
        for eye, fov in (((0.0, 0.0, 1.0), 110.0), ((0.0, 0.0, 40.0), 3.0)):
            views.restore(views.View(fov, eye=eye, target=(0.0, 0.0, 0.0)))
            before = (ps.screenshot_to_buffer(transparent_bg=True)[..., 3] > 0).mean()
            views.fit_near_clip(*ps.get_bounding_box())
            after = (ps.screenshot_to_buffer(transparent_bg=True)[..., 3] > 0).mean()
            print(before, after)
    """)
    run = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    if run.returncode:
        pytest.skip(f"EGL unavailable: {run.stderr[-200:]}")
    for line in run.stdout.split("\n")[-3:-1]:
        before, after = map(float, line.split())
        assert before > 0.2 and after == pytest.approx(before, abs=0.01), run.stdout


def test_a_distant_eye_leaves_no_depth_noise(tiny, tmp_path):
    """polyscope's near plane is a fixed ratio of the length scale: an eye 80 units from the critter at a field of
    view of 1.2 degrees (a telephoto figure) speckled every silhouette with depth noise (162 noisy pixels, 6 from 8
    units away); the near plane now moves out to the scene box."""
    from PIL import Image
    from scipy import ndimage

    folder, _ = filled_in("critter-arap", tiny, tmp_path / "presets")
    d = json.loads((folder / "preset.json").read_text())
    d.update({"methods": d["methods"][:1], "configurations": {"rest": {}}, "ground": "none", "overlay": None,
              "views": {"tele": {"eye": [25, 22, 70], "target": [0.02, 0.035, 0.0], "fov": 1.2},
                        "mid": {"eye": [2.5, 2.2, 7.0], "target": [0.02, 0.035, 0.0], "fov": 12}}})
    d["methods"][0]["color"] = [0.2, 0.4, 0.8]
    tele = write_json(tmp_path / "presets" / "tele" / "preset.json", d).parent
    run_jobs([(tele, tmp_path / "out", {"width": 400, "height": 300, "supersample": 1})], tmp_path)
    noise = {}
    for view in ("tele", "mid"):
        a = np.asarray(Image.open(next((tmp_path / "out").glob(f"{view}_rest_*.png"))))[..., :3].astype(float).mean(2)
        inner = ndimage.binary_erosion(a < 240)
        assert inner.sum() > 2000  # the critter fills a good part of the image
        noise[view] = int(((np.abs(a - ndimage.median_filter(a, 3)) > 25) & inner).sum())
    assert noise["tele"] <= 2 * noise["mid"] + 10, noise


def test_supersampling_renders_larger_and_averages_blocks(tiny, tmp_path):
    """``--supersample`` and a preset's ``supersample`` changed nothing: polyscope's SSAA factor leaves headless
    screenshots as they are (1x and 4x wrote byte-identical PNGs). The frame is now rendered larger and averaged:
    the 2x image differs, and its silhouette has pixels between the background and the surface."""
    pixels = np.zeros((4, 6, 4), np.uint8)
    pixels[:2, :2] = [200, 100, 0, 255]  # one block fully covered, premultiplied over transparent black
    pixels[2, 2] = [100, 50, 0, 255]  # a quarter of another block
    np.testing.assert_array_equal(render._downsampled(pixels, 2)[..., 3], [[255, 0, 0], [0, 64, 0]])
    np.testing.assert_array_equal(render._downsampled(pixels, 2)[0, 0], [200, 100, 0, 255])
    np.testing.assert_array_equal(render._downsampled(pixels, 1), pixels)
    folder, _ = filled_in("critter-arap", tiny, tmp_path / "presets")
    run_jobs([(folder, tmp_path / f"x{s}", {"width": W, "height": H, "supersample": s}) for s in (1, 2)], tmp_path)
    name = sorted(p.name for p in (tmp_path / "x1").glob("*.png") if "composite" not in p.name)[0]
    from PIL import Image

    one, two = (np.asarray(Image.open(tmp_path / f"x{s}" / name)).astype(int) for s in (1, 2))
    assert one.shape == two.shape and not np.array_equal(one, two)

    # the same picture (framing, colours), only its edges blended: most pixels agree closely
    assert one.shape[:2] == (H, W) and np.median(np.abs(one - two)) <= 2 and np.abs(one - two).mean() < 8


def test_rendered_pixels_become_straight_alpha_and_video_frames_lie_over_white():
    """Premultiplied pixels (rendered over transparent black) to PNG's straight alpha, clipped where a blend left
    more colour than coverage; RGBA over white for MP4 frames."""
    from app.screenshots import straight_alpha

    premultiplied = np.array([[[100, 50, 0, 128], [200, 10, 0, 100], [0, 0, 0, 0], [50, 50, 50, 255]]], np.uint8)
    np.testing.assert_array_equal(straight_alpha(premultiplied),
                                  [[[199, 100, 0, 128], [255, 26, 0, 100], [0, 0, 0, 0], [50, 50, 50, 255]]])
    straight = np.array([[[200, 100, 0, 0], [200, 100, 0, 255], [100, 50, 0, 128]]], np.uint8)
    np.testing.assert_array_equal(render._opaque(straight), [[[255, 255, 255], [200, 100, 0], [177, 152, 127]]])
    rgb = straight[..., :3]
    assert render._opaque(rgb) is rgb


def test_a_methods_refusal_names_the_preset_and_the_method(tiny, tmp_path):
    """The global MLP on the medium critter said "the critter (medium): the global-MLP baseline applies only to
    ...", naming neither the preset's file nor the method, where every other preset error starts with the file."""
    folder, _ = filled_in("compare-arap", tiny, tmp_path)
    d = json.loads((folder / "preset.json").read_text())
    path = write_json(folder / "preset.json", {**d, "mesh": {"critter": "medium"}})
    with pytest.raises(NJFError, match=r"^" + re.escape(f"{path}: method 'global-mlp': ") + r".*global-MLP baseline "
                                       r"applies only to the one triangulation it was trained on"):
        render.compute(load_preset(path), say=lambda line: None)


def test_two_images_of_one_file_name_are_refused_before_anything_is_computed(tiny, tmp_path, monkeypatch):
    """Views `a` and `a_b` with configurations `b_c` and `c` both wrote a_b_c_njf.png: "17 files", 13 on disk."""
    folder, _ = filled_in("critter-arap", tiny, tmp_path)
    d = json.loads((folder / "preset.json").read_text())
    view = next(iter(d["views"].values()))
    d["views"], d["configurations"] = {"a": view, "a_b": view}, {"b_c": {}, "c": {}}
    preset = load_preset(write_json(folder / "preset.json", d))
    monkeypatch.setattr(render, "compute", lambda *a, **k: pytest.fail("computed before the names were checked"))
    named = re.escape(f"{folder / 'preset.json'}: ")  # the preset's file first, as every other preset error
    with pytest.raises(NJFError, match=r"^" + named + r"a_b_c_njf\.png: view 'a', configuration 'b_c', method "
                                       r"'njf' and view 'a_b', "
                                       r"configuration 'c', method 'njf' would both be written there \(names are "
                                       r"joined with '_', and case is not told apart everywhere\); rename one of "
                                       r"them in the preset$"):
        render.render(preset, tmp_path / "out")
    d["views"], d["configurations"] = {"a": view}, {"x_y": {}, "x": {}}
    d["methods"] = [{**d["methods"][0], "name": "y_njf"}, {**d["methods"][0], "name": "njf"}]
    with pytest.raises(NJFError, match=r"^" + named + r"a_x_y_njf\.png: view 'a', configuration 'x_y', method "
                                       r"'njf' and view 'a', "
                                       r"configuration 'x', method 'y_njf' would"):
        render.check_file_names(load_preset(write_json(folder / "preset.json", d)))
    d["configurations"] = {"x_y": {}, "z": {}}
    render.check_file_names(load_preset(write_json(folder / "preset.json", d)))  # no two alike
    d["configurations"] = {"Up": {}, "up": {}}  # one file where case is not told apart (macOS, Windows)
    with pytest.raises(NJFError, match=r"^" + named + r"a_up_y_njf\.png: view 'a', configuration 'Up', method "
                                       r"'y_njf' and"):
        render.check_file_names(load_preset(write_json(folder / "preset.json", d)))
