"""Presets without rendering: the schema, file checks, save/load round trips, the viewer's state to a preset and
back, named views (polyscope's mock backend), and the generated shaders.

The tiny model files here (random weights, each in a fraction of a second) stand in for the shipped ones
the lead trains; :func:`filled_in` makes a shipped preset's copy that uses them where a shipped file is missing.
"""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from app import preset as presets
from app import shaders
from app.preset import (GROUND_TRUTH, PRESETS, MeshSource, Method, Overlay, Patch, Preset, Turntable,
                        load_preset, preset_from_state, save_preset, scene_arguments, session)
from app.scene import inference_options, open_scene
from app.state import ViewerState
from app.views import View
from njf.atomic import WriteError
from njf.checkpoint import describe, load_model, save_model
from njf.errors import NJFError, OptionsError
from njf.features import FeatureOptions
from njf.model import NJF, GlobalMLP, JacobianMLP, PointNetEncoder
from njf.shapes import critter
from test_app_state import _one_torch_thread, write_model  # noqa: F401 - the fixture applies here too

#: Every preset folder of the checkout: one added is tested without being listed here.
SHIPPED = tuple(sorted(p.parent.name for p in PRESETS.glob("*/preset.json")))
CRITTER_ARAP = PRESETS / "critter-arap" / "model.safetensors"


# ---------------------------------------------------------------------------
# Tiny model files


def global_mlp_like(path: Path, reference: Path, seed: int = 0) -> Path:
    """A global-MLP baseline (random weights) on ``reference``'s training mesh, with its handles."""
    _, desc, extras = load_model(reference)
    torch.manual_seed(seed)
    net = GlobalMLP(desc["z_dim"], len(extras["source_faces"]), hidden=32, n_layers=3)
    torch.nn.init.normal_(net.last.weight, std=1e-3)
    model = NJF(net).eval()
    save_model(path, model, describe(model, FeatureOptions(**desc["features"]), z=desc["z"],
                                     mesh_hash=desc["mesh_hash"]), extras)
    return path


def uv_model(path: Path, seed: int = 0) -> Path:
    """A UV model (PointNet code) with random weights and small features."""
    features = FeatureOptions(wks_dim=8, n_eigen=16)
    torch.manual_seed(seed)
    model = NJF(JacobianMLP(features.dim, 32, hidden=32, n_layers=4), PointNetEncoder(features.dim, 32)).eval()
    torch.nn.init.normal_(model.net.last.weight, std=0.05)
    z = {"kind": "pointnet", "points": 64, "features": dataclasses.asdict(features)}
    save_model(path, model, describe(model, features, z=z))
    return path


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """``kind -> model file``: handles and pose models on the coarse critter, a global MLP on the shipped
    critter-arap model's training mesh (if shipped), a UV model."""
    root = tmp_path_factory.mktemp("tiny")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("NJF_CACHE_DIR", str(root / "cache"))
        V, F = critter("coarse")
        out = {"handles": root / "handles.safetensors", "pose": root / "pose.safetensors"}
        write_model(out["handles"], V, F, "handles")
        write_model(out["pose"], V, F, "pose")
        out["uv"] = uv_model(root / "uv.safetensors")
        reference = CRITTER_ARAP if CRITTER_ARAP.is_file() else out["handles"]
        out["global-mlp"] = global_mlp_like(root / "global-mlp.safetensors", reference)
        out["root"] = root
    return out


#: The kind of tiny model that stands in for each shipped model file, by preset and method.
STAND_INS = {("critter-arap", "njf"): "handles", ("compare-arap", "njf"): "handles",
             ("compare-arap", "global-mlp"): "global-mlp", ("critter-pose", "njf"): "pose",
             ("uv-patches", "njf"): "uv", ("critter-arap-volumetric", "volumetric"): "handles",
             ("critter-arap-volumetric", "surface"): "handles", ("compare-arap-volumetric", "njf"): "handles"}


def filled_in(name: str, tiny: dict, folder: Path) -> tuple[Path, list[str]]:
    """A copy of shipped preset ``name`` in ``folder`` whose missing model files are tiny stand-ins.

    Returns the copy's folder and the methods that were replaced (empty: the preset as shipped).
    """
    d = json.loads((PRESETS / name / "preset.json").read_text())
    replaced = []
    for m in d["methods"]:
        if m["model"] in (GROUND_TRUTH, presets.LSCM):
            continue
        if (PRESETS / name / m["model"]).is_file():
            m["model"] = str((PRESETS / name / m["model"]).resolve())
        else:  # the stand-in baseline is built on the training mesh of the (shipped or stand-in) NJF model
            m["model"] = str(tiny[STAND_INS[(name, m["name"])]])
            replaced.append(m["name"])
    (folder / name).mkdir(parents=True, exist_ok=True)
    (folder / name / "preset.json").write_text(json.dumps(d))
    return folder / name, replaced


def write_json(path: Path, d: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(d))
    return path


def minimal(model: Path, **more) -> dict:
    return {"format": "njf-preset", "version": 1, "mesh": {"critter": "coarse"},
            "methods": [{"name": "njf", "model": str(model)}], **more}


# ---------------------------------------------------------------------------
# Schema


@pytest.mark.parametrize("edit, key, valid", [
    (lambda d: d.update(resolutoin=[10, 10]), "'resolutoin'", "resolution"),
    (lambda d: d["methods"][0].update(modle="x"), "'modle'", "model"),
    (lambda d: d.update(mesh={"critter": "coarse", "smooth": True}), "'smooth'", "critter, file, patch, repair"),
    (lambda d: d.update(overlay={"name": "distortion", "colour": "red"}), "'colour'", "colormap, name, range"),
    (lambda d: d.update(turntable={"frame": 3}), "'frame'", "degrees, fps, frames, mp4"),
    (lambda d: d.update(views={"a": {"eye": [0, 0, 1], "target": [0, 0, 0], "zoom": 2}}), "'zoom'", "direction"),
])
def test_unknown_keys_are_refused_with_the_valid_ones(tmp_path, tiny, edit, key, valid):
    d = minimal(tiny["handles"])
    edit(d)
    path = write_json(tmp_path / "p" / "preset.json", d)
    with pytest.raises(NJFError) as err:
        load_preset(path)
    message = str(err.value)
    assert message.startswith(str(path)) and "\n" not in message
    assert f"unknown option(s) {key}" in message and valid in message


@pytest.mark.parametrize("edit, expected", [
    (lambda d: d.update(format="njf-model"), "not a preset"),
    (lambda d: d.update(version=2), "version 2 is not supported"),
    (lambda d: d.update(version=True), "version True is not supported"),  # read as version 1 (True == 1)
    # drawn as boxes, and a second line cut off at the band's edge
    (lambda d: d["methods"][0].update(label="NJF 日本"), "methods[0].label: the label font (DejaVu Sans) has no "
                                                        "glyph for '日', '本', which would show as boxes"),
    (lambda d: d["methods"][0].update(label="NJF\nours"), "methods[0].label must be one line of printable"),
    (lambda d: d.update(edge_width=-1), "edge_width must be at least 0 (0: no edges), got -1.0"),  # clamped to 0
    (lambda d: d["methods"].append({"name": "njf", "model": "ground-truth"}), "names must be unique"),
    (lambda d: d["methods"].append({"name": "composite", "model": "ground-truth"}), "reserved"),
    (lambda d: d.update(configurations={"up": {"hed": [0, 0, 0]}}), "unknown handle(s) 'hed'; valid handles are foot_bl"),
    (lambda d: d.update(configurations={"up": {"head": [0, 0]}}), "head' must be a list of 3 numbers"),
    (lambda d: d.update(configurations={"bad name": {}}), "a configuration name must be"),
    (lambda d: d.update(overlay={"name": "distortion"}, material="jade"), "single-image matcap"),
    (lambda d: d.update(overlay={"name": "distortion", "colormap": "reds"}), "njf-reds"),
    (lambda d: d.update(overlay={"name": "distortion", "range": [3, 1]}), "low < high"),
    (lambda d: d.update(resolution=[100000, 10]), "resolution must be"),
    (lambda d: d.update(mesh={"critter": "coarse", "file": "a.obj"}), "exactly one of"),
    (lambda d: d.update(views={"v": {"direction": [0, 1, 0]}}), "cannot be vertical"),
    (lambda d: d.update(views={"v": {"direction": [1e-9, 1e9, 0]}}), "cannot be vertical"),
    (lambda d: d.update(views={"v": {"direction": [0, 0, 0]}}), "no line of sight (zero length)"),
    # the eye straight above its target, or on it: polyscope's look-at has no image plane there
    (lambda d: d.update(views={"v": {"eye": [0, 3, 0], "target": [0, 0, 0]}}), "cannot be vertical"),
    (lambda d: d.update(views={"v": {"eye": [1, 2, 3], "target": [1, 2, 3]}}), "no line of sight"),
    (lambda d: d.update(views={"v": {"eye": [1e300, 0, 0], "target": [0, 0, 0]}}), "magnitude at most 3.4e+38"),
    (lambda d: d.update(turntable={"degrees": float("nan")}), "turntable: option 'degrees' must be finite, got nan"),
    # a bool is an int to Python and "90" a float to float(): both loaded
    (lambda d: d.update(turntable={"frames": True}), "turntable: option 'frames' must be an integer, got True"),
    (lambda d: d.update(turntable={"degrees": "90"}), "turntable: option 'degrees' must be a float, got '90'"),
    (lambda d: d.update(turntable={"frames": 10**12}), "frames must be 0 to 3,600"),
    (lambda d: d.update(turntable={"frames": 10, "fps": 10**9}), "fps 1 to 240"),
    (lambda d: d.update(views={"v": {"eye": [0, 0, 1]}}), "views.v.target must be a list of 3 numbers"),
    (lambda d: d["methods"].append({"name": "l", "model": "lscm"}), "UV models only"),
    # a list or object where a name belongs was "TypeError: unhashable type: 'list'" (found by fuzzing presets)
    (lambda d: d.update(material=[1, 2, 3]), "material must be one of "),
    (lambda d: d.update(mesh={"critter": ["coarse"]}), "mesh.critter must be one of coarse, medium, fine, huge, "
                                                        "got ['coarse']"),
    (lambda d: d.update(overlay={"name": {"a": 1}}), "overlay.name must be one of"),
    (lambda d: d.update(ground=[]), "ground must be one of none, tile"),
    # numpy's ValueError traceback in render, and "out of memory"
    (lambda d: d.update(mesh={"patch": {"seed": -1}}), "mesh.patch: seed must be an integer from 0 to 2**64 - 1, "
                                                        "got -1"),
    (lambda d: d.update(mesh={"patch": {"n": 10**12}}), "mesh.patch: n must be a number of faces from 1 to 4,000,000, got 1000000000000"),
    (lambda d: d.update(mesh={}), "mesh must name exactly one of critter, file, patch, training, got none"),
    (lambda d: d.update(mesh={"critter": "coarse", "repair": True}), "mesh: 'repair' applies to a mesh file only"),
    (lambda d: d.update(configurations={}), "configurations must name at least one configuration (or be left out)"),
    (lambda d: d.update(views={"v": {"fov": 30}}), "views.v: give one of polyscope (view JSON), eye and target, or "
                                                   "direction; got none"),
    (lambda d: d.update(views={"v": {"direction": [0, 0, 1], "fov": True}}), "views.v: fov must be a number of "
                                                                             "degrees between 1 and 170, got True"),
    (lambda d: d.update(overlay={"name": "distortion", "range": [2, 2]}), "overlay.range must be [low, high] with "
                                                                          "low < high, got [2, 2]"),
    # render drew [2, 5] where the viewer showed [1, 5] and saved it so
    (lambda d: d.update(overlay={"name": "distortion", "range": [2, 5]}), "overlay.range of distortion must be "
                                                                          "[1, threshold] (max(s1, 1/s2) is at least "
                                                                          "1, and the viewer draws it from 1), got "
                                                                          "[2, 5]"),
    # one axis flat or upside down: the other two below high do not make a box
    (lambda d: d.update(extents={"low": [0, 0, 0], "high": [1, 1, 0]}), "extents: low must be below high on every "
                                                                        "axis, got (0.0, 0.0, 0.0) and (1.0, 1.0, 0.0)"),
    (lambda d: d.update(extents={"low": [0, 0, 0], "high": [1, -1, 1]}), "extents: low must be below high on every "
                                                                         "axis, got (0.0, 0.0, 0.0) and (1.0, -1.0, 1.0)"),
    # just past each limit (test_values_at_their_limits_are_taken: at them)
    (lambda d: d.update(resolution=[15, 100]), "resolution must be [width, height] in pixels, each 16 to 8192, "
                                               "got [15, 100]"),
    (lambda d: d.update(resolution=[100, 8193]), "resolution must be [width, height] in pixels, each 16 to 8192, "
                                                 "got [100, 8193]"),
    (lambda d: d.update(supersample=0), "supersample must be an integer from 1 to 4, got 0"),
    (lambda d: d.update(supersample=5), "supersample must be an integer from 1 to 4, got 5"),
    (lambda d: d.update(turntable={"frames": 3601}), "turntable: frames must be 0 to 3,600 (at least 2 for an mp4; "
                                                     "render --turntable N sets them) and fps 1 to 240, got 3601 "
                                                     "frames at 24 fps"),
    (lambda d: d.update(turntable={"frames": 10, "fps": 241}), "fps 1 to 240, got 10 frames at 241 fps"),
    (lambda d: d.update(turntable={"frames": 10, "fps": 0}), "fps 1 to 240, got 10 frames at 0 fps"),
    (lambda d: d.update(turntable={"frames": 1, "mp4": True}), "fps 1 to 240, got 1 frames at 24 fps (mp4)"),
    (lambda d: d.update(views={"v": {"direction": [0, 0, 1], "fov": 170.5}}), "views.v: fov must be a number of "
                                                                              "degrees between 1 and 170, got 170.5"),
    (lambda d: d.update(views={"v": {"direction": [0, 0, 1], "fov": 0.99}}), "views.v: fov must be a number of "
                                                                             "degrees between 1 and 170, got 0.99"),
])
def test_bad_values_give_one_line(tmp_path, tiny, edit, expected):
    d = minimal(tiny["handles"])
    edit(d)
    path = write_json(tmp_path / "p" / "preset.json", d)
    with pytest.raises(NJFError) as err:
        load_preset(path)
    assert expected in str(err.value) and "\n" not in str(err.value), str(err.value)


@pytest.mark.parametrize("more, read, expected", [
    ({"resolution": [16, 8192]}, lambda p: p.resolution, (16, 8192)),
    ({"resolution": [8192, 16]}, lambda p: p.resolution, (8192, 16)),
    ({"supersample": 1}, lambda p: p.supersample, 1),
    ({"supersample": 4}, lambda p: p.supersample, 4),
    ({"turntable": {"frames": 3600, "fps": 240}}, lambda p: p.turntable, Turntable(3600, False, 240, 360.0)),
    ({"turntable": {"frames": 2, "fps": 1, "mp4": True}}, lambda p: p.turntable, Turntable(2, True, 1, 360.0)),
    ({"views": {"a": {"direction": [0, 0, 1], "fov": 1}, "b": {"direction": [0, 0, 1], "fov": 170}}},
     lambda p: {name: (v.fov, v.direction) for name, v in p.views.items()},
     {"a": (1.0, (0.0, 0.0, 1.0)), "b": (170.0, (0.0, 0.0, 1.0))}),
])
def test_values_at_their_limits_are_taken(tmp_path, tiny, more, read, expected):
    assert read(load_preset(write_json(tmp_path / "p" / "preset.json", minimal(tiny["handles"], **more)))) == expected


def test_missing_files_are_named_before_anything_runs(tmp_path, tiny):
    path = write_json(tmp_path / "p" / "preset.json", minimal(tmp_path / "gone.safetensors"))
    with pytest.raises(NJFError, match=r"p/preset.json: methods\[0\].model: no such file .*gone.safetensors"):
        load_preset(path)
    path = write_json(tmp_path / "q" / "preset.json", {**minimal(tiny["handles"]), "mesh": {"file": "mesh.obj"}})
    with pytest.raises(NJFError, match=r"q/preset.json: mesh.file: no such file mesh.obj"):
        load_preset(path)
    with pytest.raises(NJFError, match="no such preset .*shipped presets: .*critter-arap"):
        load_preset(tmp_path / "nowhere")
    # a folder or a device given as a file, and a named pipe given as the preset, read as missing
    for model, kind in ((tmp_path, "a directory"), ("/dev/zero", "a device")):
        path = write_json(tmp_path / "s" / "preset.json", minimal(model))
        with pytest.raises(NJFError, match=rf"s/preset.json: methods\[0\].model: {model} is {kind}, not a file "
                                           rf"\(looked for {model}\)$"):
            load_preset(path)
    os.mkfifo(tmp_path / "pipe.json")
    with pytest.raises(NJFError, match=r"pipe.json: not a preset file \(a named pipe\)$"):
        load_preset(tmp_path / "pipe.json")
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "preset.json").write_text("{\"format\": ")
    with pytest.raises(NJFError, match="r/preset.json: not readable JSON"):
        load_preset(tmp_path / "r")


def test_a_configuration_must_fit_every_model(tmp_path, tiny):
    d = minimal(tiny["handles"], configurations={"sit": {"knee_bend_bl": 0.5}})
    d["methods"].append({"name": "pose", "model": str(tiny["pose"])})
    with pytest.raises(NJFError, match="the models' codes differ"):
        load_preset(write_json(tmp_path / "a" / "preset.json", d))
    d = minimal(tiny["pose"], configurations={"sit": {"knee_bend_bl": 0.5, "tail": [0, 0, 0]}})
    with pytest.raises(NJFError, match=r"configurations.sit for method njf: .*unknown pose parameter\(s\) 'tail'"):
        load_preset(write_json(tmp_path / "b" / "preset.json", d))
    d = {**minimal(tiny["uv"]), "configurations": {"x": {}}}
    with pytest.raises(NJFError, match="UV models take no handles or pose"):
        load_preset(write_json(tmp_path / "c" / "preset.json", d))
    d = {**minimal(tiny["uv"]), "overlay": {"name": "vertex error"}}  # no ARAP ground truth for a UV map
    with pytest.raises(NJFError, match=r"preset\.json: overlay\.name: UV presets show distortion, inverted, got "
                                       r"'vertex error'$"):
        load_preset(write_json(tmp_path / "d" / "preset.json", d))


def test_save_and_load_round_trip_every_field(tmp_path, tiny):
    view_json = {"farClip": 20.0, "fov": 45.0, "viewMat": [1.0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, -3.0, 0, 0, 0, 1],
                 "upDir": "Y Up", "projectionMode": "Perspective"}
    preset = Preset(
        mesh=MeshSource(patch=Patch("cap", 500, 2)),
        methods=(Method("njf", "NJF (ours)", Path(tiny["uv"]).resolve(), (0.2, 0.4, 0.6)),
                 Method("slim", "SLIM", GROUND_TRUTH)),
        views={"saved": View(37.5, view_json), "eye": View(20.0, eye=(1.0, 2.0, 3.0), target=(0.0, 0.1, 0.0)),
               "framed": View(30.0, direction=(0.0, 0.3, 1.0))},
        overlay=Overlay("distortion", "njf-viridis", (1.0, 4.0)), material="wax", color=(0.5, 0.5, 0.5),
        smooth=False, edge_width=1.5, ground="tile", background="transparent", resolution=(640, 480), supersample=3,
        turntable=Turntable(12, True, 30, 180.0), extents=((-1.0, -1.0, -1.0), (1.0, 2.0, 3.0)),
        description="round trip")
    written = save_preset(tmp_path / "saved" / "deep", preset)
    assert written == tmp_path / "saved" / "deep" / "preset.json"
    stored = json.loads(written.read_text())["methods"][0]["model"]
    assert not Path(stored).is_absolute() and (written.parent / stored).resolve() == Path(tiny["uv"]).resolve()
    loaded = load_preset(written)
    assert loaded == preset and loaded.path == written.resolve()
    again = save_preset(tmp_path / "again.json", loaded)
    assert load_preset(again) == preset
    with pytest.raises(WriteError) as err:  # its own mkdir said "[Errno 17] File exists: ..." as an OSError
        save_preset(again / "inside", loaded)
    assert str(err.value) == f"{again / 'inside' / 'preset.json'}: cannot write ({again} is a file, not a folder)"


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_preset_loads_and_round_trips(tmp_path, tiny, name):
    folder, _ = filled_in(name, tiny, tmp_path)
    preset = load_preset(folder)
    assert load_preset(save_preset(tmp_path / "copy" / name, preset)) == preset


# ---------------------------------------------------------------------------
# The viewer: a scene to a preset and back


@pytest.mark.parametrize("kind", ["handles", "pose"])
def test_viewer_state_to_preset_and_back(tmp_path, tiny, kind):
    scene = open_scene(model_path=tiny[kind], inference=inference_options(False))  # the model's training mesh
    state = ViewerState(scene, threaded=False)
    if kind == "handles":
        state.move_handle(4, [0.0, 0.06, 0.02])
        state.move_handle(1, [0.03, 0.0, 0.0])
    else:
        state.set_parameter(3, 0.2)
        state.set_parameter(10, -0.3)
    state.set_overlay("distortion")
    state.set_threshold(6.5)
    state.set_ground_truth(True)
    view = View(33.0, eye=(0.5, 0.6, 2.0), target=(0.0, 0.0, 0.0))
    saved = save_preset(tmp_path / "mine", preset_from_state(state, {"current": view}))
    preset = load_preset(saved)
    assert preset.mesh == MeshSource(training=True) and [m.model for m in preset.methods][1] == GROUND_TRUTH
    assert preset.overlay == Overlay("distortion", "njf-reds", (1.0, 6.5)) and preset.views == {"current": view}
    args = scene_arguments(preset)
    assert args["model_path"] == Path(tiny[kind]).resolve() and args["mesh_path"] is None
    fresh = ViewerState(open_scene(**args, inference=inference_options(False)), threaded=False)
    selected = 2 if kind == "handles" else None
    fresh.select(selected)
    assert session(fresh).adopt(fresh, preset) == view
    fresh.wait()
    assert fresh.selected == selected  # setting every handle's target keeps the user's selection
    np.testing.assert_allclose(fresh.z(), state.z(), rtol=0, atol=1e-12)
    assert (fresh.overlay, fresh.threshold, fresh.show_ground_truth) == ("distortion", 6.5, True)
    assert fresh.can_undo  # the preset's configuration is one undo step
    fresh.undo()
    np.testing.assert_array_equal(fresh.z(), fresh.scene.rest_code())
    for s in (state, fresh):
        s.close()


def test_the_mesh_source_of_a_scene_is_recognized(tiny, tmp_path):
    scene = open_scene(model_path=tiny["handles"], resolution="coarse", inference=inference_options(False))
    assert presets.scene_mesh(scene) == MeshSource(critter="coarse")
    scene = open_scene(model_path=tiny["handles"], inference=inference_options(False))
    assert presets.scene_mesh(scene) == MeshSource(training=True)  # the tiny model was written on the coarse critter
    untrained = open_scene(resolution="coarse", inference=inference_options(False))
    with pytest.raises(NJFError, match="untrained default model has no file"):
        preset_from_state(ViewerState(untrained, threaded=False), {})
    from njf.shapes import patch, save_mesh

    save_mesh(tmp_path / "p.obj", *patch("cap", 200))
    uv = ViewerState(open_scene(tmp_path / "p.obj", uv="slim"), threaded=False)  # no model: was told to open one
    with pytest.raises(NJFError, match=r"^UV scenes are not saved from the viewer; write the preset by hand"):
        preset_from_state(uv, {})
    uv.close()


def test_a_preset_of_references_only_says_what_a_model_is_for(tmp_path):
    """A UV preset with LSCM alone was told that "the reference solvers take its handles or pose"."""
    path = write_json(tmp_path / "p" / "preset.json", {"format": "njf-preset", "version": 1,
                                                         "mesh": {"patch": {"kind": "cap"}},
                                                         "methods": [{"name": "lscm", "model": "lscm"}]})
    with pytest.raises(NJFError, match=r"preset\.json: methods: at least one method needs a model file: a deformation "
                                       r"model, whose handles or pose the ARAP reference takes, or a UV model for SLIM "
                                       r"and LSCM to be compared with$"):
        load_preset(path)


def test_presets_the_viewer_cannot_open_say_so(tmp_path, tiny):
    path = write_json(tmp_path / "uv" / "preset.json", {**minimal(tiny["uv"]), "mesh": {"patch": {"kind": "cap"}}})
    with pytest.raises(NJFError, match="render this one with python main.py render"):
        scene_arguments(load_preset(path))
    with pytest.raises(NJFError, match="a view name must be"):
        presets.PresetSession().save_view("front view!", View(30.0, direction=(0.0, 0.0, 1.0)))


# ---------------------------------------------------------------------------
# Views (polyscope's mock backend: camera arithmetic without rendering)


@pytest.fixture(scope="module")
def mock_polyscope():
    ps = pytest.importorskip("polyscope")
    from app import viewer

    viewer.init("openGL_mock")  # a second init in one process (test_app_viewer's) does nothing
    ps.set_frame_tick_limit_fps_mode("ignore_limits")
    ps.set_window_size(640, 480)
    yield ps
    ps.clear_user_callback()
    ps.remove_all_structures()


def test_views_save_and_restore_the_field_of_view(mock_polyscope):
    ps = mock_polyscope
    from app import views

    ps.look_at((0.8, 0.7, 2.3), (0.0, 0.05, 0.0))
    ps.set_vertical_fov_degrees(27.0)
    saved = views.capture()
    matrix = np.array(ps.get_camera_view_matrix())
    assert saved.fov == 27.0 and "windowWidth" not in saved.polyscope
    eye, target = saved.eye_and_target()
    np.testing.assert_allclose(eye, [0.8, 0.7, 2.3], atol=1e-5)
    look = (target - eye) / np.linalg.norm(target - eye)
    np.testing.assert_allclose(look, -np.array([0.8, 0.65, 2.3]) / np.linalg.norm([0.8, 0.65, 2.3]), atol=1e-5)
    ps.look_at((3.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    ps.set_vertical_fov_degrees(60.0)
    ps.set_window_size(300, 200)
    ps.set_view_from_json(json.dumps(saved.polyscope))
    assert ps.get_vertical_fov_degrees() == 60.0  # polyscope 2.6.1 drops the fov: the reason for View.fov
    views.restore(View.from_dict(json.loads(json.dumps(saved.to_dict()))))
    assert ps.get_vertical_fov_degrees() == 27.0 and ps.get_window_size() == (300, 200)
    np.testing.assert_allclose(np.array(ps.get_camera_view_matrix()), matrix, atol=1e-6)
    # polyscope's own JSON holds the window size, which set_view_from_json applies: a view read from it drops it
    windowed = View.from_dict({"polyscope": {**saved.polyscope, "windowWidth": 900, "windowHeight": 700}, "fov": 27})
    assert windowed == saved
    views.restore(windowed)
    assert ps.get_window_size() == (300, 200)
    ps.set_window_size(640, 480)


def test_an_orthographic_view_keeps_its_zoom_at_another_length_scale_and_does_not_leak(mock_polyscope):
    """polyscope zooms an orthographic view by its field of view relative to the scene's length scale, which the
    viewer computes from what it shows and a figure pins to its box: a view saved in the viewer rendered at another
    zoom. And the projection was left as the view before set it: after an orthographic polyscope view, every
    eye/target view of a figure came out orthographic."""
    ps = mock_polyscope
    from app import views
    from app.camera import ortho_half_height

    ps.set_automatically_compute_scene_extents(False)
    try:
        ps.set_length_scale(2.0)
        ps.look_at((0.8, 0.7, 2.3), (0.0, 0.05, 0.0))
        ps.set_view_projection_mode("orthographic")
        ps.set_vertical_fov_degrees(27.0)
        saved = views.capture()
        height = 2 * ortho_half_height(2.0, 27.0)
        assert saved.orthographic and saved.ortho_height == pytest.approx(height)
        read = View.from_dict(json.loads(json.dumps(saved.to_dict())))
        assert read == saved
        ps.set_view_projection_mode("perspective")
        ps.set_length_scale(3.5)  # a figure's scene box
        views.restore(read)
        assert ps.get_view_projection_mode() == "orthographic"
        assert 2 * ortho_half_height(3.5, ps.get_vertical_fov_degrees()) == pytest.approx(height, rel=1e-6)
        views.restore(View(30.0, eye=(0.0, 0.0, 3.0), target=(0.0, 0.0, 0.0)))  # the next view of the figure
        assert ps.get_view_projection_mode() == "perspective" and ps.get_vertical_fov_degrees() == 30.0
        # a hand-written orthographic view, and one turned by a turntable, keep their height
        hand = View.from_dict({"eye": [0.0, 0.0, 3.0], "target": [0.0, 0.0, 0.0], "ortho_height": 1.5}, "views.v")
        for view in (hand, hand.orbit(40.0, (0.0, 0.0, 0.0)),
                     View(30.0, direction=(0.0, 0.2, 1.0), ortho_height=1.5).resolved(-np.ones(3), np.ones(3), 1.0)):
            assert view.ortho_height == 1.5
            views.restore(view)
            assert ps.get_view_projection_mode() == "orthographic"
            assert 2 * ortho_half_height(3.5, ps.get_vertical_fov_degrees()) == pytest.approx(1.5, rel=1e-6)
        for bad in (0, -1.0, "1", True, float("nan")):
            with pytest.raises(OptionsError, match=r"^views.v.ortho_height must be"):
                View.from_dict({"direction": [0.0, 0.2, 1.0], "ortho_height": bad}, "views.v")
    finally:
        ps.set_view_projection_mode("perspective")
        ps.set_automatically_compute_scene_extents(True)


def test_a_hand_written_polyscope_view_is_restored_and_a_broken_one_refused(mock_polyscope):
    """polyscope ignores view JSON it cannot read without a word: a view holding only viewMat (no "fov"), or a NaN
    clip plane, left the camera where the previous view had put it (one panel of a composite at another scale);
    an all-zero viewMat rendered white images."""
    ps = mock_polyscope
    from app import views

    ps.look_at((0.8, 0.7, 2.3), (0.0, 0.05, 0.0))
    matrix = np.array(ps.get_camera_view_matrix())
    ps.look_at((3.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    views.restore(View.from_dict({"polyscope": {"viewMat": matrix.flatten().tolist()}, "fov": 30}))
    np.testing.assert_allclose(np.array(ps.get_camera_view_matrix()), matrix, atol=1e-6)
    assert ps.get_vertical_fov_degrees() == 30.0
    good = {"viewMat": matrix.flatten().tolist(), "nearClip": 0.01, "farClip": 20.0}
    for bad, message in [({"nearClip": float("nan")}, r"views.v.polyscope.nearClip must be a number"),
                         ({"farClip": float("inf")}, r"views.v.polyscope.farClip must be a number"),
                         ({"nearClip": 30.0}, r"nearClip must be less than farClip"),
                         ({"nearClip": -1.0}, r"nearClip must be positive"),
                         ({"viewMat": [0.0] * 16}, r"viewMat is not a camera"),
                         ({"viewMat": (2 * matrix).flatten().tolist()}, r"viewMat is not a camera"),
                         # a mirror (det -1: left and right swapped), a projective last row
                         ({"viewMat": (np.diag([-1.0, 1.0, 1.0, 1.0]) @ matrix).flatten().tolist()},
                          r"viewMat is not a camera"),
                         ({"viewMat": (matrix + np.outer([0, 0, 0, 1], [0.5, 0, 0, 0])).flatten().tolist()},
                          r"viewMat is not a camera"),
                         ({"nearClip": 0.0}, r"^views.v.polyscope.nearClip must be positive, got 0.0$"),
                         ({"nearClip": 20.0}, r"^views.v.polyscope: nearClip must be less than farClip, got 20.0 and "
                                              r"20.0$"),
                         ({"viewMat": [1.0] * 15}, r"viewMat must be a list of 16 numbers"),
                         ({"viewCenter": [0, "a", 0]}, r"viewCenter must be a list of 3 numbers"),
                         ({"upDir": 1}, r"upDir must be a string"),
                         ({"nearclip": 0.1}, r"unknown key\(s\) 'nearclip'; valid keys are farClip, fov, frontDir,")]:
        with pytest.raises(OptionsError, match=message):
            View.from_dict({"polyscope": {**good, **bad}}, "views.v")
    with pytest.raises(OptionsError, match=r"views.v.polyscope must be polyscope's view JSON object"):
        View.from_dict({"polyscope": [1, 2]}, "views.v")


def test_a_direction_view_frames_the_box(mock_polyscope):
    from app import views

    low, high = np.array([-0.5, -0.4, -0.2]), np.array([0.5, 0.4, 0.2])
    view = View(30.0, direction=(0.35, 0.3, 1.0)).resolved(low, high, 4 / 3)
    eye, target = view.eye_and_target()
    d = (eye - target) / np.linalg.norm(eye - target)
    np.testing.assert_allclose(d, np.array([0.35, 0.3, 1.0]) / np.linalg.norm([0.35, 0.3, 1.0]))
    # Every corner projects inside the image's central 85%, centred, the outermost on its border.
    from app.camera import Camera

    M = np.eye(4)
    right = np.cross([0, 1, 0], d)
    right /= np.linalg.norm(right)
    M[0, :3], M[1, :3], M[2, :3] = right, np.cross(d, right), d
    M[:3, 3] = -M[:3, :3] @ eye
    corners = np.array(np.meshgrid(*zip(low, high))).reshape(3, -1).T
    px, depth = Camera(M, 30.0, 400, 300).project(corners)
    lo, hi = px.min(axis=0) / [400, 300], px.max(axis=0) / [400, 300]
    assert (depth > 0).all() and (lo >= 0.075 - 1e-9).all() and (hi <= 0.925 + 1e-9).all()
    assert np.isclose(lo, 0.075).any() and np.isclose(hi, 0.925).any()
    np.testing.assert_allclose(lo + hi, 1.0, atol=0.01)
    turned = view.orbit(90.0, target)
    np.testing.assert_allclose(np.linalg.norm(turned.eye_and_target()[0] - target), np.linalg.norm(eye - target))
    np.testing.assert_allclose(turned.eye_and_target()[1], target)
    views.fix_extents(low, high)
    import polyscope as ps

    np.testing.assert_allclose(ps.get_bounding_box()[0], low)
    assert ps.get_length_scale() == pytest.approx(np.linalg.norm(high - low))
    ps.register_point_cloud("far", np.array([[10.0, 10.0, 10.0], [11.0, 11.0, 11.0]]))  # pinned: it stays
    np.testing.assert_allclose(ps.get_bounding_box(), (low, high))
    assert ps.get_length_scale() == pytest.approx(np.linalg.norm(high - low))
    ps.remove_all_structures()
    # restored, a direction view frames polyscope's scene box in the window (640 x 480)
    w, h = ps.get_window_size()
    views.restore(views.framing(low, high, 30.0, w / h, (0.35, 0.3, 1.0)))
    framed = np.array(ps.get_camera_view_matrix())
    ps.look_at((3.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    views.restore(View(30.0, direction=(0.35, 0.3, 1.0)))
    np.testing.assert_allclose(np.array(ps.get_camera_view_matrix()), framed, atol=1e-6)
    # a requested view is restored once: the camera is the user's again after that frame
    ps.look_at((3.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    views.request(View(30.0, direction=(0.35, 0.3, 1.0)))
    assert views.take_request()
    np.testing.assert_allclose(np.array(ps.get_camera_view_matrix()), framed, atol=1e-6)
    ps.look_at((3.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    moved = np.array(ps.get_camera_view_matrix())
    assert not views.take_request()
    np.testing.assert_array_equal(np.array(ps.get_camera_view_matrix()), moved)


# ---------------------------------------------------------------------------
# Shaders


def test_the_committed_shaders_are_what_the_generator_writes(tmp_path):
    written = shaders.generate(tmp_path)
    assert {p.name for p in written} <= {p.name for p in shaders.SHADERS.iterdir()}
    for path in written:
        assert path.read_bytes() == (shaders.SHADERS / path.name).read_bytes(), path.name
        assert path.stat().st_size < 40_000


def test_shader_sizes_and_folders_are_checked(tmp_path):
    """--size 10**6 ran out of memory; an existing file as --out said "cannot write (File exists)"."""
    for size in (15, 2049, 10**6):
        with pytest.raises(NJFError, match=f"matcaps need 16 to 2,048 pixels, got --size {size}$"):
            shaders.generate(tmp_path, size)
    (tmp_path / "file").write_text("x")
    with pytest.raises(NJFError, match="file: not a folder$"):
        shaders.generate(tmp_path / "file")
    assert (tmp_path / "file").read_text() == "x" and sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_the_blendable_matcap_keeps_colours():
    """polyscope shades c as c_r R + c_g G + c_b B + (1 - c_r - c_g - c_b) K: with our four images that is d c + s."""
    imgs = {c: shaders.read_png(shaders.SHADERS / f"njf_figure_{c}.png").astype(np.int64) for c in "rgbk"}
    K = imgs["k"]
    assert np.array_equal(K[..., 0], K[..., 1]) and np.array_equal(K[..., 1], K[..., 2])  # white highlight only
    for i, c in enumerate("rgb"):
        others = [j for j in range(3) if j != i]
        assert np.abs(imgs[c][..., others] - K[..., others]).max() == 0  # no colour leaks into other channels
    diffuse = [imgs[c][..., i] - K[..., i] for i, c in enumerate("rgb")]
    assert np.abs(diffuse[0] - diffuse[1]).max() <= 1 and np.abs(diffuse[0] - diffuse[2]).max() <= 1
    centre = shaders.SIZE // 2
    assert 150 < diffuse[0][centre // 2, centre // 2] and diffuse[0][-centre // 4, -centre // 4] < 120  # lit upper left
    for name in shaders.colormap_names():
        colors = shaders.colormap_colors(name)
        assert colors.shape == (256, 3) and colors.min() >= 0 and colors.max() <= 1
    with pytest.raises(NJFError, match="valid colormaps are njf-reds"):
        shaders.colormap_colors("reds")


def test_shipped_preset_folders_hold_what_they_name():
    for name in SHIPPED:
        d = json.loads((PRESETS / name / "preset.json").read_text())
        assert d["format"] == "njf-preset" and d["version"] == 1
        models = [m["model"] for m in d["methods"] if m["model"] not in (GROUND_TRUTH, presets.LSCM)]
        assert models and all(not Path(m).is_absolute() and (PRESETS / name / m).is_file() for m in models)


def test_the_window_shows_a_preset_with_its_view(mock_polyscope, tmp_path, tiny):
    """``view --preset``: the handles are set before the first frame; the view's direction and field of view win
    over the viewer's own framing, fitted between the panels; the view itself is restored exactly on request."""
    ps = mock_polyscope
    from app import viewer, views

    view = View(24.0, eye=(0.9, 0.5, 1.8), target=(0.0, 0.0, 0.0))
    d = minimal(tiny["handles"], configurations={"up": {"head": [0.36, 0.42, 0.0]}},
                views={"front": view.to_dict()}, overlay={"name": "distortion", "range": [1, 4]})
    preset = load_preset(write_json(tmp_path / "p" / "preset.json", d))
    state = ViewerState(open_scene(**scene_arguments(preset), inference=inference_options(False)), threaded=False)
    session(state).adopt(state, preset)
    window = viewer.Viewer(state)
    ps.set_user_callback(window.callback)
    size = ps.get_window_size()
    ps.set_window_size(1280, 720)
    for _ in range(3):
        ps.frame_tick()
    ps.clear_user_callback()
    head = [h.name for h in state.scene.handles].index("head")
    np.testing.assert_allclose(state.targets[head], [0.36, 0.42, 0.0])
    assert state.overlay == "distortion" and state.threshold == 4.0
    shown = viewer.camera()
    assert ps.get_vertical_fov_degrees() == 24.0
    np.testing.assert_allclose(shown.look, -np.array(view.eye) / np.linalg.norm(view.eye), atol=1e-6)
    px, _ = shown.project(state.scene.mesh.V)
    w, _ = ps.get_window_size()
    assert viewer._POLYSCOPE_PANEL_WIDTH < px[:, 0].min() and px[:, 0].max() < w - viewer.PANEL_WIDTH
    views.restore(view)
    np.testing.assert_allclose(viewer.camera().position, view.eye, atol=1e-6)
    ps.set_window_size(*size)
    saved = load_preset(session(state).save(state, tmp_path / "again", views.capture()))
    assert saved.configurations == {"current": {h.name: state.targets[i].tolist()
                                                for i, h in enumerate(state.scene.handles)}}
    assert saved.views == {"front": view} and saved.overlay.vminmax() == (1.0, 4.0)
    # the opened preset's description told other configurations: the saved one says what it holds
    assert saved.description == f"Saved from the viewer: {state.scene.label}, configuration 'current'."
    state.close()


def test_a_preset_dropped_on_the_window_or_typed_in_open_opens(mock_polyscope, tmp_path, tiny, monkeypatch):
    """A dropped preset.json (or its folder) was opened as a mesh: "unsupported file type '.json'"."""
    ps = mock_polyscope
    from app import viewer

    d = minimal(tiny["handles"], configurations={"up": {"head": [0.36, 0.42, 0.0]}})
    path = write_json(tmp_path / "p" / "preset.json", d)
    (tmp_path / "broken.json").write_text("{")
    state = ViewerState(open_scene(resolution="coarse", inference=inference_options(False)), threaded=False)
    window = viewer.Viewer(state)
    ps.set_user_callback(window.callback)
    head = [h.name for h in state.scene.handles].index("head")
    monkeypatch.setenv("HOME", str(tmp_path))
    for dropped in (path, path.parent, "~/p"):  # "~/p" typed into Open: no shell expands it
        state.move_handle(head, state.scene.handles[head].rest)
        window.files_dropped([dropped])
        for _ in range(3):
            ps.frame_tick()
        assert state.scene.model_path is not None and not state.scene.untrained, dropped
        np.testing.assert_allclose(state.targets[head], [0.36, 0.42, 0.0])
    scene = state.scene
    window.files_dropped([tmp_path / "broken.json"])
    assert state.scene is scene and state.messages[-1].level == "error"
    assert state.messages[-1].text.startswith(f"{tmp_path / 'broken.json'}: not readable JSON")
    ps.clear_user_callback()
    state.close()


def test_a_uv_figure_draws_every_map_in_the_patch_units(tmp_path, tiny):
    """The UV figure's patch, its SLIM and LSCM references and the model's prediction share the patch's own
    units (the prediction comes back from the unit-size patch the model saw): the drawn patch is the input
    patch moved rigidly, NJF's layout is its prediction, and SLIM's and LSCM's layouts have the patch's area."""
    from app import render
    from njf.uvmodel import UVPredictor

    folder, _ = filled_in("uv-patches", tiny, tmp_path)
    preset = load_preset(folder)
    figure = render.compute(preset, say=lambda line: None)
    V, F = render.source_mesh(preset, {})
    model, desc, _ = load_model(next(m.model for m in preset.methods if m.name == "njf"))
    expected = UVPredictor(model, desc, V, F).predict()

    def area(P):
        e1, e2 = P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]]
        return 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1).sum()

    diagonal = np.linalg.norm(np.ptp(V, axis=0))
    assert not 0.8 < diagonal < 1.25  # a patch that is not of unit size already
    shapes = {s.method.name: s for s in figure.shapes.values()}
    for name, s in shapes.items():
        assert area(s.X) == pytest.approx(area(V), rel=1e-9), name
    shift = shapes["njf"].layout[0] - np.append(expected[0], 0.0)
    np.testing.assert_allclose(shapes["njf"].layout[:, :2] - shift[:2], expected, atol=1e-9 * diagonal)
    for name in ("slim", "lscm"):
        assert area(shapes[name].layout) == pytest.approx(area(V), rel=0.02), name


# ---------------------------------------------------------------------------
# The preset panel's session: overwriting, UV presets, a swap racing a preset, repaired meshes, overlay look


def test_saving_over_an_existing_preset_asks_first(tmp_path, tiny):
    """"Save scene as preset" after opening a preset used to rewrite the opened preset at once (its field holds
    the preset's folder): the shipped default would then open in the dragged pose."""
    d = minimal(tiny["handles"], configurations={"a": {}, "b": {"head": [0.36, 0.42, 0.0]}})
    path = write_json(tmp_path / "p" / "preset.json", d)
    original = path.read_bytes()
    state = ViewerState(open_scene(model_path=tiny["handles"], resolution="coarse",
                                   inference=inference_options(False)), threaded=False)
    s = session(state)
    s.adopt(state, load_preset(path))
    assert s.path == str(path.parent.resolve())
    state.move_handle(0, [0.05, 0.0, 0.0])
    view = View(30.0, eye=(0.0, 0.0, 2.0), target=(0.0, 0.0, 0.0))
    assert s.save(state, s.path, view) is None and s.confirming == path.resolve()
    assert path.read_bytes() == original
    other = write_json(tmp_path / "q" / "preset.json", d)  # another existing preset: asked about in its turn
    assert s.save(state, other.parent, view) is None and s.confirming == other
    assert other.read_bytes() == original
    assert s.save(state, tmp_path / "new", view) == tmp_path / "new" / "preset.json"  # a new folder: no question
    assert s.save(state, path.parent, view) is None  # asked again: the last save was elsewhere
    assert s.save(state, path.parent, view) == path and s.confirming is None
    assert list(load_preset(path).configurations) == ["current"]
    state.close()


def test_a_uv_preset_on_a_mesh_file_opens_in_the_viewer(tmp_path, tiny):
    """A UV preset naming a mesh file raised "code_from() got an unexpected keyword argument 'uv'"."""
    from njf.shapes import patch, save_mesh

    save_mesh(tmp_path / "p" / "patch.obj", *patch("cap", 300))
    d = minimal(tiny["uv"], mesh={"file": "patch.obj"},
                methods=[{"name": "njf", "model": str(tiny["uv"])}, {"name": "lscm", "model": "lscm"}],
                overlay={"name": "distortion", "range": [1, 3]})
    path = write_json(tmp_path / "p" / "preset.json", d)
    preset = load_preset(path)
    state = ViewerState(open_scene(**scene_arguments(preset), inference=inference_options(False)), threaded=False)
    assert state.mode == "uv"
    session(state).adopt(state, preset)
    state.wait()
    uv = state.uv
    assert (uv.source, uv.compare, uv.style, state.threshold) == ("model", "lscm", "distortion", 3.0)
    assert set(uv.maps) == {"model", "lscm"}
    state.close()


def test_a_preset_opened_while_a_swap_loads_waits_for_its_own_scene(tmp_path, tiny):
    """The swap's scene arrived first and took the preset; then the preset's scene came up at rest."""
    from app.scene import DECIMATED

    d = minimal(tiny["handles"], configurations={"up": {"head": [0.36, 0.42, 0.0]}})
    path = write_json(tmp_path / "p" / "preset.json", d)
    state = ViewerState(open_scene(model_path=tiny["handles"], resolution="coarse",
                                   inference=inference_options(False)), threaded=False)
    s = session(state)
    head = [h.name for h in state.scene.handles].index("head")
    s.open(state, path)
    state.retriangulate(DECIMATED)  # inline workers: the swap's scene is what poll takes now
    state.poll()
    assert state.scene.label.endswith("decimated") and s.poll(state) is None
    np.testing.assert_array_equal(state.targets[head], state.scene.handles[head].rest)  # not applied there
    assert s.poll(state) is None and not s.opening  # nothing more is loading: the request is dropped
    s.open(state, path)
    state.wait()
    assert s.poll(state) is not None and state.scene.resolution == "coarse"
    np.testing.assert_allclose(state.targets[head], [0.36, 0.42, 0.0])
    state.close()


def test_a_preset_saved_from_a_repaired_mesh_reopens(tmp_path, tiny):
    from njf.shapes import save_mesh

    V, F = critter("coarse")
    save_mesh(tmp_path / "needs_repair.obj", np.vstack([V, [[9.0, 9.0, 9.0]]]), F)  # one unreferenced vertex
    state = ViewerState(open_scene(tmp_path / "needs_repair.obj", tiny["handles"], repair=True,
                                   inference=inference_options(False)), threaded=False)
    view = View(30.0, eye=(0.0, 0.0, 2.0), target=(0.0, 0.0, 0.0))
    preset = load_preset(save_preset(tmp_path / "saved", preset_from_state(state, {"current": view})))
    assert preset.mesh.repair and scene_arguments(preset)["repair"]
    state.close()


def test_the_viewer_draws_a_preset_overlay_in_its_colormap_and_range_and_saves_them(tmp_path, tiny):
    d = minimal(tiny["handles"], configurations={"up": {"head": [0.36, 0.42, 0.0]}},
                overlay={"name": "vertex error", "colormap": "njf-viridis", "range": [0, 2]})
    preset = load_preset(write_json(tmp_path / "p" / "preset.json", d))
    state = ViewerState(open_scene(**scene_arguments(preset), inference=inference_options(False)), threaded=False)
    session(state).adopt(state, preset)
    state.wait()
    assert (state.frame.overlay.cmap, state.frame.overlay.vminmax) == ("njf-viridis", (0.0, 2.0))
    view = View(30.0, eye=(0.0, 0.0, 2.0), target=(0.0, 0.0, 0.0))
    saved = load_preset(save_preset(tmp_path / "saved", preset_from_state(state, {"current": view})))
    assert saved.overlay == Overlay("vertex error", "njf-viridis", (0.0, 2.0))
    state.set_overlay("jacobian error")  # another overlay: its own range, the colormap kept
    state.wait()
    assert (state.frame.overlay.cmap, state.frame.overlay.vminmax) == ("njf-viridis", (0.0, 0.5))
    state.threshold = float("nan")  # what the panel now refuses: a preset holding it is not written
    state.set_overlay("distortion")
    with pytest.raises(NJFError, match=r"saved/preset.json: not saved, the preset holds a number that is not finite$"):
        save_preset(tmp_path / "saved", preset_from_state(state, {"current": view}))
    state.close()


def test_a_pose_outside_its_slider_range_is_said_when_a_preset_is_applied(tmp_path, tiny):
    """render predicts the preset's value as given; the viewer's slider clamped it without a word."""
    from app.state import WARNING

    state = ViewerState(open_scene(model_path=tiny["pose"], inference=inference_options(False)), threaded=False)
    p = state.scene.parameters[0]
    d = minimal(tiny["pose"], mesh={"training": True}, configurations={"far": {p.name: 2.0}})
    session(state).adopt(state, load_preset(write_json(tmp_path / "p" / "preset.json", d)))
    assert state.values[0] == p.max
    assert state.messages[-1].level == WARNING and state.messages[-1].text == (
        f"far: pose {p.name!r} = 2 is outside its slider range [{p.min:.4g}, {p.max:.4g}]; shown at {p.max:.4g}")
    state.close()


def test_applying_a_preset_shows_the_ground_truth_only_where_it_has_arap(tmp_path, tiny):
    """Applying a preset without an ARAP column turns the shown ground truth off, and a scene without it is saved
    without one; an unknown configuration is named with the valid ones."""
    d = minimal(tiny["handles"], configurations={"up": {"head": [0.36, 0.42, 0.0]}})
    preset = load_preset(write_json(tmp_path / "p" / "preset.json", d))
    state = ViewerState(open_scene(**scene_arguments(preset), inference=inference_options(False)), threaded=False)
    state.set_ground_truth(True)
    session(state).adopt(state, preset)
    assert not state.show_ground_truth
    view = View(30.0, eye=(0.0, 0.0, 2.0), target=(0.0, 0.0, 0.0))
    assert [m.name for m in preset_from_state(state, {"current": view}).methods] == ["njf"]
    with pytest.raises(OptionsError, match=r"^unknown configuration 'down'; valid configurations are up$"):
        presets.apply_preset(state, preset, "down")
    state.close()


def test_a_distortion_preset_sets_the_threshold_its_colours_then_follow(tmp_path, tiny):
    """A distortion overlay's range is [1, threshold]: the preset's top sets the threshold, the colours follow the
    threshold moved afterwards (and the saved range with it); without a range, the viewer's default threshold."""
    from app.options import ViewerOptions

    d = minimal(tiny["handles"], overlay={"name": "distortion", "range": [1, 4]})
    state = ViewerState(open_scene(model_path=tiny["handles"], resolution="coarse",
                                   inference=inference_options(False)), threaded=False)
    session(state).adopt(state, load_preset(write_json(tmp_path / "p" / "preset.json", d)))
    state.wait()
    assert state.threshold == 4.0 and state.frame.overlay.vminmax == (1.0, 4.0)
    state.set_threshold(6.0)
    state.wait()
    assert state.frame.overlay.vminmax == (1.0, 6.0) and state.frame.overlay.summary.split(" (")[0].endswith("above 6")
    view = View(30.0, eye=(0.0, 0.0, 2.0), target=(0.0, 0.0, 0.0))
    assert preset_from_state(state, {"current": view}).overlay == Overlay("distortion", "njf-reds", (1.0, 6.0))
    d["overlay"] = {"name": "distortion"}
    session(state).adopt(state, load_preset(write_json(tmp_path / "q" / "preset.json", d)))
    assert state.threshold == ViewerOptions().distortion_threshold == 10.0
    state.close()


def test_an_overlay_saved_over_a_matcap_preset_gets_a_blendable_material(tmp_path, tiny):
    """A single-image matcap drops an overlay's colours (load_preset refuses the pair): a scene with an overlay,
    saved with the look of a preset in such a material, takes the default material and loads again."""
    state = ViewerState(open_scene(model_path=tiny["handles"], resolution="coarse",
                                   inference=inference_options(False)), threaded=False)
    base, view = Preset(MeshSource(critter="coarse"), (), material="jade"), View(30.0, direction=(0.0, 0.0, 1.0))
    assert preset_from_state(state, {"current": view}, base).material == "jade"  # no overlay: the look is kept
    state.set_overlay("inverted")
    saved = preset_from_state(state, {"current": view}, base)
    assert saved.material == Preset.material == "njf-figure"
    assert load_preset(save_preset(tmp_path / "saved", saved)).material == "njf-figure"
    state.close()
