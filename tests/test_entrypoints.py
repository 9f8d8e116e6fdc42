"""Bad input through every command that reads a mesh, a model file or a data set.

Each case must either work (exit 0) or exit 2 with exactly one line on stderr that
names the file, and never print a traceback. Commands run in-process through
``njf.cli.main`` (what ``main.py`` runs) with the viewer's ``view`` registered; the
window itself is replaced by a stub, so a case that would get as far as opening it
is reported as such. A few cases run as real ``python main.py`` processes.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from app import render as app_render
from app import shaders as app_shaders
from app.cli import add_parser as add_view_parser
from njf import cli
from njf.checkpoint import describe, save_model
from njf.dataset import dropped_path, sample_path, write_dropped, write_json, write_sample
from njf.errors import NJFError
from njf.features import FeatureOptions
from njf.mesh import load_mesh, mesh_hash
from njf.model import NJF, JacobianMLP
from njf.shapes import critter, save_mesh, sphere

ROOT = Path(__file__).resolve().parents[1]
BAD = ROOT.parent / "shared" / "meshes" / "bad"
FEATURES = FeatureOptions(wks_dim=8, n_eigen=16)
NO_WINDOW = "cannot open a window or start EGL (stub: none in tests)"
COMMANDS = (add_view_parser, app_render.add_parser, app_shaders.add_parser)  # what main.py registers
TRI_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"


# ---------------------------------------------------------------------------
# Fixtures: a data set, a model, generated bad meshes


@pytest.fixture(scope="module")
def data(work):
    """A handle data set of 6 samples on an icosphere: two handle regions moved rigidly."""
    path = work / "data"
    (path / "samples").mkdir(parents=True)
    save_mesh(path / "source.obj", *sphere(2))
    V, F = load_mesh(path / "source.obj")
    regions = [np.flatnonzero(V[:, 0] < -0.3), np.flatnonzero(V[:, 0] > 0.3)]
    rests = np.array([V[r].mean(0) for r in regions])
    rng = np.random.default_rng(0)
    for k in range(6):
        d = rng.uniform(-0.1, 0.1, (2, 3))
        write_sample(sample_path(path, k), (rests + d).ravel(), V + np.where(V[:, :1] < 0, d[0], d[1]), 1, 0.0, 0.0)
    write_json(path / "dataset.json", {
        "format": "njf-dataset", "version": 1, "kind": "arap", "source": "source.obj", "mesh_hash": mesh_hash(V, F),
        "z": {"kind": "handles", "handles": [{"name": n, "rest": r.tolist(), "region": g.tolist()}
                                             for n, r, g in zip(("left", "right"), rests, regions)]},
        "params": {}, "seed": 0, "count": 6})
    return path


@pytest.fixture(scope="module")
def model(work, data):
    """A handle model of the data set (random hidden weights), written as training writes one."""
    spec = json.loads((data / "dataset.json").read_text())
    V, F = load_mesh(data / "source.obj")
    torch.manual_seed(0)
    net = NJF(JacobianMLP(FEATURES.dim, 6, hidden=32, n_layers=3))
    torch.nn.init.normal_(net.net.last.weight, std=0.01)
    z = {"kind": "handles", "handles": [{"name": h["name"], "rest": h["rest"]} for h in spec["z"]["handles"]]}
    extras = {"source_vertices": V, "source_faces": F,
              **{f"region.{h['name']}": np.asarray(h["region"]) for h in spec["z"]["handles"]}}
    path = work / "model.safetensors"
    save_model(path, net, describe(net, FEATURES, z, mesh_hash=mesh_hash(V, F)), extras)
    return path


def generated_meshes(folder: Path) -> list[Path]:
    """The generated bad cases of the issue, and their neighbours in other formats."""
    folder.mkdir(exist_ok=True)
    garbage = np.random.default_rng(6).bytes(4096)
    save_mesh(folder / "critter.obj", *critter("coarse"))
    critter_obj = (folder / "critter.obj").read_bytes()
    (folder / "critter.obj").unlink()
    cases = {
        "empty.obj": b"", "empty.ply": b"", "empty.stl": b"",
        **{f"garbage.{ext}": garbage for ext in ("obj", "off", "ply", "stl", "glb")},
        "truncated.obj": critter_obj[: critter_obj.index(b"\nf ") // 2],  # cut among the vertices
        "truncated_faces.obj": critter_obj.rstrip().rsplit(b" ", 1)[0],  # the last face lost its last corner
        "past.obj": (TRI_OBJ + "f 1 2 9\n").encode(),
        "huge_index.obj": (TRI_OBJ + "f 1 2 99999999999999999999\n").encode(),
        "nan.obj": b"v 0 0 0\nv 1 nan 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\n",
        "inf.off": b"OFF\n4 2 0\n0 0 0\n1 inf 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 2 3\n",
        "tri.obj": TRI_OBJ.encode(),
    }
    for name, blob in cases.items():
        (folder / name).write_bytes(blob)
    save_mesh(folder / "tri.ply", np.eye(3), np.array([[0, 1, 2]]))
    # Not regular files: reading /dev/zero to its end fills the memory, a pipe with no writer blocks forever.
    os.symlink("/dev/zero", folder / "device.obj")
    os.symlink("/dev/urandom", folder / "device.ply")
    os.mkfifo(folder / "pipe.obj")
    import trimesh

    stl = trimesh.exchange.stl.export_stl_ascii(trimesh.Trimesh(*sphere(1), process=False))
    (folder / "bad_normals.stl").write_text(stl.replace("facet normal", "facet normal x", 1))
    return sorted(folder / name for name in [*cases, "tri.ply", "device.obj", "device.ply", "pipe.obj",
                                             "bad_normals.stl"])


SHARED_BAD = sorted(p for p in BAD.rglob("*") if p.is_file()) if BAD.is_dir() else []
GENERATED = ["empty.obj", "empty.ply", "empty.stl", "garbage.obj", "garbage.off", "garbage.ply", "garbage.stl",
             "garbage.glb", "truncated.obj", "truncated_faces.obj", "past.obj", "huge_index.obj", "nan.obj", "inf.off",
             "tri.obj", "tri.ply", "device.obj", "device.ply", "pipe.obj", "bad_normals.stl"]


@pytest.fixture(scope="module")
def generated(work):
    return {p.name: p for p in generated_meshes(work / "generated")}


@pytest.fixture
def no_window(monkeypatch):
    """``view`` and ``render`` stop where they would start polyscope (one backend per process: the tests'
    is the mock)."""
    from app import viewer

    def refuse(*args):
        raise NJFError(NO_WINDOW)

    monkeypatch.setattr(viewer, "init", refuse)
    monkeypatch.setattr(viewer, "check_display", lambda backend="auto": None)  # the files are checked first here
    monkeypatch.setattr(app_render, "start_headless", refuse)


# ---------------------------------------------------------------------------
# Checking one run


_BAR = re.compile(r".*\d+/\d+ \[")  # a tqdm progress bar line


def problem_lines(err: str) -> list[str]:
    """Lines of stderr that are not indented progress stages or progress bars."""
    lines = [line.rsplit("\r", 1)[-1] for line in err.splitlines()]
    return [line for line in lines if line.strip() and not line.startswith("  ") and not _BAR.match(line)]


def assert_clean(rc: int, err: str, name: str, what: str, note: str | None = None) -> str:
    """Exit 0 with nothing to complain about (but lines starting with ``note``, if given), or 2 with one ``error:``
    line naming ``name``; returns that line."""
    assert "Traceback" not in err, f"{what}: traceback\n{err[-3000:]}"
    lines = [line for line in problem_lines(err) if note is None or not line.startswith(note)]
    if rc == 0:
        assert lines == [], f"{what}: exit 0 but stderr says {lines}"
        return ""
    assert rc == 2, f"{what}: exit status {rc}, stderr {err[-500:]!r}"
    assert len(lines) == 1 and lines[0].startswith("error: "), f"{what}: stderr is not one error line: {lines}"
    assert name in lines[0] or lines[0] == f"error: {NO_WINDOW}", f"{what}: the error does not name {name}: {lines[0]}"
    return lines[0]


def run_main(argv: list[str], capsys) -> tuple[int, str]:
    """``python main.py ARGV`` in this process: exit status and stderr, with the warnings a user would see."""
    with warnings.catch_warnings(record=True) as warned:
        warnings.simplefilter("always")
        rc = cli.main([str(a) for a in argv], extra=COMMANDS)
    shown = "".join(warnings.formatwarning(w.message, w.category, w.filename, w.lineno, "") for w in warned)
    return rc, shown + capsys.readouterr().err


def preset(folder: Path, mesh: Path, model: Path) -> Path:
    """A figure preset of ``model`` on the mesh file ``mesh`` (what ``render`` takes)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "preset.json").write_text(json.dumps({"format": "njf-preset", "version": 1, "mesh": {"file": str(mesh)},
                                                    "methods": [{"name": "njf", "label": "NJF", "model": str(model)}]}))
    return folder / "preset.json"


def mesh_commands(mesh: Path, model: Path, data: Path, out: Path) -> dict[str, list]:
    """Every command that takes a mesh file (``render`` through a preset naming it)."""
    return {
        "predict": ["predict", "--model", model, "--mesh", mesh, "--out", out / "predicted.obj"],
        "generate arap": ["generate", "arap", "--mesh", mesh, "--out", out / "arap", "--count", 1, "--quiet"],
        "generate pose": ["generate", "pose", "--mesh", mesh, "--out", out / "pose", "--count", 1, "--quiet"],
        "generate uv": ["generate", "uv", "--mesh", mesh, "--out", out / "uv", "--count", 1, "--quiet"],
        "eval": ["eval", "--model", model, "--data", data, "--mesh", mesh, "--json"],
        "view": ["view", "--mesh", mesh, "--no-compile"],
        "view --model": ["view", "--mesh", mesh, "--model", model, "--no-compile"],
        "render": ["render", preset(out / "preset", mesh, model), "--out", out / "figure"],
    }


# ---------------------------------------------------------------------------
# Meshes through every command


def _every_command(path: Path, model: Path, data: Path, out: Path, capsys) -> dict[str, str]:
    results = {}
    for what, argv in mesh_commands(path, model, data, out).items():
        rc, err = run_main(argv, capsys)
        # generate uv may drop its one sample (no disk patch on the mesh), and says so
        dropped = f"note: {out / 'uv'}: every sample this run computed was dropped" if what == "generate uv" else None
        results[what] = assert_clean(rc, err, path.name, f"{what} {path.name}", dropped)
        if rc != 0 and "--out" in argv:  # a refused command writes nothing, not even a provisional file
            target = Path(argv[argv.index("--out") + 1])
            assert not target.exists(), f"{what} {path.name}: refused but left {sorted(target.rglob('*'))[:5]}"
    return results


@pytest.mark.skipif(not SHARED_BAD, reason=f"mesh collection not found at {BAD}")
@pytest.mark.parametrize("path", SHARED_BAD, ids=lambda p: p.name)
def test_shared_bad_meshes_through_every_command(path, model, data, tmp_path, capsys, no_window):
    results = _every_command(path, model, data, tmp_path, capsys)
    # Nothing here is a triangulation of the model's sphere or the critter: predict and eval refuse them all.
    assert results["predict"] and results["eval"] and results["view"]


@pytest.mark.parametrize("name", GENERATED)
def test_generated_bad_meshes_through_every_command(name, generated, model, data, tmp_path, capsys, no_window):
    results = _every_command(generated[name], model, data, tmp_path, capsys)
    expected = {"empty": "empty file", "garbage": "", "truncated.obj": "",
                "truncated_faces": "truncated or malformed file", "past": "out-of-range", "huge_index": "",
                "nan": "non-finite", "inf": "non-finite", "tri": "not a triangulation of the training surface",
                "device": "not a regular file (a device)", "pipe": "not a regular file (a named pipe)",
                "bad_normals": ""}
    key = next(k for k in expected if name.startswith(k))
    assert expected[key] in results["predict"], results["predict"]
    if not name.startswith(("tri", "bad_normals")):  # valid meshes (bad_normals is an icosphere of the model's
        # surface: predict, eval and render take it; generate uv makes or drops its sample)
        assert all(results.values()), results


def test_a_good_mesh_works_where_a_bad_one_fails(model, data, tmp_path, capsys):
    """The control case: the model's own training mesh goes through predict and eval."""
    rc, err = run_main(["predict", "--model", model, "--mesh", data / "source.obj", "--out", tmp_path / "p.obj"],
                       capsys)
    assert (rc, problem_lines(err)) == (0, [])
    V, F = load_mesh(tmp_path / "p.obj")
    assert V.shape == (162, 3) and np.isfinite(V).all()
    # without --mesh: the training mesh the model file holds, as the viewer opens a model alone
    rc, err = run_main(["predict", "--model", model, "--out", tmp_path / "q.obj"], capsys)
    assert (rc, problem_lines(err)) == (0, [])
    assert (tmp_path / "q.obj").read_bytes() == (tmp_path / "p.obj").read_bytes()
    rc, err = run_main(["eval", "--model", model, "--data", data, "--mesh", data / "source.obj", "--json"], capsys)
    assert (rc, problem_lines(err)) == (0, [])


def test_repair_is_reported_then_the_next_problem_named(tmp_path, capsys, no_window):
    """``view --repair`` repairs a bunny with unreferenced vertices, then names why it cannot drive it."""
    bunny = BAD / "common-3d-test-models" / "stanford-bunny.obj"
    if not bunny.exists():
        pytest.skip("mesh collection not available")
    rc, err = run_main(["view", "--mesh", bunny, "--repair", "--no-compile"], capsys)
    line = assert_clean(rc, err, bunny.name, "view --repair")
    assert "critter's handle regions" in line and line.endswith("; open it with a model trained on it (--model)")


@pytest.mark.parametrize("entry", ["predict", "view"])
def test_another_surface_is_refused_before_preprocessing(entry, model, tmp_path, monkeypatch):
    """A mesh that is not the training surface is refused before its (expensive) preprocessing, by ``predict``
    and by the viewer's scene loader alike."""
    from app.scene import open_scene
    from njf import evaluate

    calls = []
    monkeypatch.setattr(evaluate, "prepare_for", lambda *a: calls.append(a))
    save_mesh(tmp_path / "far.obj", *sphere(2, radius=3.0))
    with pytest.raises(NJFError, match="far.obj: not a triangulation of the training surface"):
        if entry == "predict":
            evaluate.predict(model, tmp_path / "far.obj", tmp_path / "out.obj")
        else:
            open_scene(tmp_path / "far.obj", model)
    assert calls == [] and not (tmp_path / "out.obj").exists()


def test_a_single_triangle_prepares_to_its_wave_kernel_signature(generated):
    """One triangle has one distinct nonzero eigenvalue, where the general formula divides by a zero band width.
    Every WKS column is a convex combination of M-orthonormal squared eigenvectors, so its mass-weighted sum is 1
    (unit-area masses); with a triangle's three equal masses each column, and its centroid's mean, is 1."""
    from njf.preprocess import prepare

    V, F = load_mesh(generated["tri.obj"])
    prepared = prepare(V, F, FEATURES, cache_dir=False)
    masses = prepared.ops.masses / prepared.ops.masses.sum()
    assert prepared.wks.shape == (3, FEATURES.wks_dim)
    np.testing.assert_allclose(masses @ prepared.wks, 1.0, rtol=1e-12)
    np.testing.assert_allclose(prepared.features[0, 6:], 1.0, rtol=1e-12)


# ---------------------------------------------------------------------------
# Model files


def _edited(src: Path, dst: Path, description=None, tensors=None, metadata=None) -> Path:
    from safetensors import safe_open

    with safe_open(str(src), "pt") as f:
        meta = f.metadata()
    if description is not None:
        meta = {**meta, "description": json.dumps(description(json.loads(meta["description"])))}
    save_file(tensors(load_file(str(src))) if tensors else load_file(str(src)), str(dst),
              metadata=metadata(meta) if metadata else meta)
    return dst


def _without_handles_rest(desc):
    return {**desc, "z": {"kind": "handles", "handles": [{"name": "left"}, {"name": "right"}]}}


def _nan_first_layer(tensors):
    return {k: v * float("nan") if k.endswith("first.weight") else v for k, v in tensors.items()}


def _recorded(**training):
    """An edit giving the description the training record ``training``."""
    return dict(description=lambda d: {**d, "training": training})


def _reach(value):
    """An edit recording an ``arap`` training set whose handles moved ``value`` diagonals at most."""
    return _recorded(dataset={"kind": "arap", "params": {"max_displacement": value}})


def _retyped(suffix: str, convert):
    """An edit storing the weight whose name ends in ``suffix`` as ``convert(weight)``."""
    return dict(tensors=lambda t: {k: convert(v) if k.endswith(suffix) else v for k, v in t.items()})


def _handle_with(**entries):
    return dict(description=lambda d: {**d, "z": {**d["z"], "handles": [{**d["z"]["handles"][0], **entries},
                                                                       *d["z"]["handles"][1:]]}})


#: The reach of a handle as the generators take it (``generate arap --max-displacement``).
REACH = "ArapOptions: max_displacement must be from 0 to 1 bounding-box diagonals, got"
REACH_TYPE = "'training.dataset.params': option 'max_displacement' must be a float, got"


MODEL_CASES = {
    "truncated": ("not a model file", None),
    "png": ("not a model file", None),
    "pickle": ("not a model file", None),
    "dataset": ("not a model file", None),
    "other_format": ("not an NJF model file", dict(metadata=lambda m: {**m, "format": "njf-train-state"})),
    "other_version": ("model format version '2' is not supported", dict(metadata=lambda m: {**m, "format_version": "2"})),
    "z_wrong_size": ("the model's 3 handles make a code of length 9, but the network takes 6",
                     dict(description=lambda d: {**d, "z": {**d["z"], "handles": d["z"]["handles"] + [
                         {"name": "extra", "rest": [0, 0, 0]}]}})),
    "z_dim_edited": ("the model's 2 handles make a code of length 6, but the network takes 9",
                     dict(description=lambda d: {**d, "z_dim": 9})),
    "handle_without_rest": ("broken handles description", dict(description=_without_handles_rest)),
    "features_edited": ("the network takes 14 features per triangle, its feature settings make 18",
                        dict(description=lambda d: {**d, "features": {**d["features"], "wks_dim": 12}})),
    "unknown_feature": ("unknown option(s) 'wks'", dict(description=lambda d: {**d, "features": {"wks": 3}})),
    # 10**6 eigenpairs would not finish on any mesh the model is applied to
    "huge_eigen": ("n_eigen must be an integer from 1 to 1,024, got 1000000",
                   dict(description=lambda d: {**d, "features": {**d["features"], "n_eigen": 10**6}})),
    "negative_variance": ("wks_variance must be a positive number",
                          dict(description=lambda d: {**d, "features": {**d["features"], "wks_variance": -6}})),
    "z_not_an_object": ("'z' must be an object", dict(description=lambda d: {**d, "z": "handles"})),
    "huge_hidden": ("has shape", dict(description=lambda d: {**d, "hidden": 400_000})),
    "huge_depth": ("n_layers 1000000000, but the file holds",
                   dict(description=lambda d: {**d, "n_layers": 10**9})),
    "architecture": ("unknown architecture 'resnet'", dict(description=lambda d: {**d, "arch": "resnet"})),
    "description_not_json": ("broken model description", dict(metadata=lambda m: {**m, "description": "{oops"})),
    "nan_weights": ("non-finite weights in model.net.first.weight", dict(tensors=_nan_first_layer)),
    "region_out_of_range": ("broken handle region extra.region.left",
                            dict(tensors=lambda t: {**t, "extra.region.left": torch.tensor([10_000])})),
    "half_a_mesh": ("holds only one of extra.source_vertices and extra.source_faces",
                    dict(tensors=lambda t: {k: v for k, v in t.items() if k != "extra.source_faces"})),
    # predict and render read the feature settings with a KeyError where the load check took their defaults
    "no_features": ("broken model description ('features' must be an object of feature settings)",
                    dict(description=lambda d: {k: v for k, v in d.items() if k != "features"})),
    # the handles' reach: a traceback ("abc", [1]), no note of any move (NaN), notes of every move (-1)
    "reach_text": (f"{REACH_TYPE} 'abc'", _reach("abc")),
    "reach_list": (f"{REACH_TYPE} [1]", _reach([1])),
    "reach_nan": ("'training.dataset.params': option 'max_displacement' must be finite, got nan", _reach(float("nan"))),
    "reach_negative": (f"{REACH} -1.0", _reach(-1)),
    "reach_too_far": (f"{REACH} 2.0", _reach(2)),
    "reach_of_no_kind": ("'training.dataset' must name its kind, arap, pose, uv, and its params",
                         _recorded(dataset={"params": {"max_displacement": 0.1}})),
    # what eval --split and train --init read: KeyError, TypeError, ValueError and AttributeError tracebacks
    "training_a_list": ("broken training record in the model file ('training' must be an object, got [1, 2])",
                        dict(description=lambda d: {**d, "training": [1, 2]})),
    "options_a_list": ("'training.options' must be an object, got [1]", _recorded(options=[1])),
    "val_text": ("'training.options': option 'val' must be a float, got 'x'", _recorded(options={"val": "x"})),
    "val_too_large": ("train: option 'val' must be in [0, 1), got 2.0", _recorded(options={"val": 2.0})),
    "seed_negative": ("train: option 'seed' must be an integer from 0 to 2**64 - 1 (torch's seed range), got -1",
                      _recorded(options={"val": 0.5, "seed": -1})),
    "seed_text": ("'training.options': option 'seed' must be an integer, got 'a'",
                  _recorded(options={"val": 0.5, "seed": "a"})),
    "unknown_training_option": ("'training.options': unknown option(s) 'colour'", _recorded(options={"colour": 1})),
    "history_a_number": ("'training.history' must be a list, got 5", _recorded(history=5)),
    # weights of another type were converted on load: vertices 74 (I64), 4e9 (F32 bytes read as I32) units off
    "weights_i64": ("weights must be float32: model.net.last.weight is I64",
                    _retyped("last.weight", lambda v: v.to(torch.int64))),
    "weights_relabelled": ("weights must be float32: model.net.last.weight is I32",
                           _retyped("last.weight", lambda v: v.view(torch.int32))),
    "norm_bool": ("weights must be float32: model.net.norms.0.weight is BOOL",
                  _retyped("norms.0.weight", lambda v: v.bool())),
    # the network's own error, naming no file
    "one_layer": ("JacobianMLP needs at least 2 layers", dict(description=lambda d: {**d, "n_layers": 1})),
    # unknown keys were accepted silently, unlike a preset's
    "unknown_key": ("broken model description (unknown key(s) 'colour'; valid keys are arch, encoder, feature_dim, "
                    "features, groups, hidden, mesh_hash, metrics, n_layers, training, z, z_dim, z_standardization)",
                    dict(description=lambda d: {**d, "colour": "red"})),
    "unknown_handle_key": ("broken handles description in the model file (handle 'left': unknown key(s) 'color'; "
                           "valid keys are name, rest)", _handle_with(color="red")),
    # a rest of 1e300 made every code "not finite in float32", blaming the code, not the file
    "rest_beyond_float32": ("'z.handles' must be a non-empty list of {name, rest: [x, y, z]} (numbers finite in "
                            "float32)", _handle_with(rest=[1e300, 0.0, 0.0])),
}


@pytest.fixture(scope="module")
def bad_models(work, model, data):
    folder = work / "models"
    folder.mkdir()
    out = {}
    for name, (_, edit) in MODEL_CASES.items():
        path = folder / f"{name}.safetensors"
        if edit:
            _edited(model, path, **edit)
        out[name] = path
    out["truncated"].write_bytes(model.read_bytes()[: model.stat().st_size // 2])
    out["png"].write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(300))
    torch.save({"model.net.first.weight": torch.zeros(3)}, out["pickle"])  # a pickle: refused, never unpickled
    out["dataset"].write_bytes(sample_path(data, 0).read_bytes())
    return out


@pytest.mark.parametrize("case", list(MODEL_CASES))
def test_bad_model_files_through_every_command(case, bad_models, data, tmp_path, capsys, no_window):
    path, expected = bad_models[case], MODEL_CASES[case][0]
    for what, argv in {
        "predict": ["predict", "--model", path, "--mesh", data / "source.obj", "--out", tmp_path / "p.obj"],
        "eval": ["eval", "--model", path, "--data", data, "--json"],
        "view": ["view", "--model", path, "--no-compile"],
        "render": ["render", preset(tmp_path / "preset", data / "source.obj", path), "--out", tmp_path / "figure"],
    }.items():
        rc, err = run_main(argv, capsys)
        line = assert_clean(rc, err, path.name, f"{what} {case}")
        assert rc == 2 and expected in line, f"{what} {case}: {line}"
    assert not (tmp_path / "p.obj").exists()


def test_a_huge_size_in_a_model_file_allocates_nothing(bad_models):
    """``hidden: 400000`` would be 640 GB of weights: the shapes are compared before anything is built."""
    import resource

    from njf.checkpoint import load_model
    from njf.errors import ModelFileError

    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(ModelFileError, match="has shape"):
        load_model(bad_models["huge_hidden"])
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 200_000  # KiB


def test_regions_past_the_mesh_of_a_model_without_its_mesh_are_refused(model, data, tmp_path, capsys, no_window):
    """Without a stored training mesh the load cannot bound the regions: predict on a mesh of the model's hash
    placed the prediction with an IndexError."""
    path = _edited(model, tmp_path / "m.safetensors", tensors=lambda t: {
        **{k: v for k, v in t.items() if not k.startswith("extra.source_")},
        "extra.region.left": torch.tensor([5, 1_000_000])})
    mesh = data / "source.obj"
    expected = ("handle region 'left' holds vertex 1,000,000, but ", ", the training mesh by its hash, has "
                f"{len(load_mesh(mesh)[0]):,} vertices")
    for what, argv, name in (
            ("predict", ["predict", "--model", path, "--mesh", mesh, "--out", tmp_path / "p.obj"], path.name),
            ("eval", ["eval", "--model", path, "--data", data, "--json"], path.name),  # it scored on the set's regions
            ("render", ["render", preset(tmp_path / "preset", mesh, path), "--out", tmp_path / "figure"], path.name),
            ("view", ["view", "--model", path, "--mesh", mesh, "--no-compile"], path.name)):
        rc, err = run_main(argv, capsys)
        line = assert_clean(rc, err, name, what)
        # render names its preset's file and the method first
        start = f"{tmp_path / 'preset' / 'preset.json'}: method 'njf': {path}: " if what == "render" else f"{path}: "
        assert rc == 2 and line.startswith(f"error: {start}") and all(part in line for part in expected), \
            f"{what}: {line}"
    assert not (tmp_path / "p.obj").exists()


def test_a_training_mesh_that_cannot_be_solved_on_is_the_model_files_problem(model, tmp_path, capsys, no_window):
    """A degenerate face in a model's stored training mesh read ``mesh: 1 zero-area face; ...``, naming no file."""
    def degenerate(t):
        F = t["extra.source_faces"].clone()
        F[0] = torch.stack([F[0, 0], F[0, 0], F[0, 1]])
        return {**t, "extra.source_faces": F}

    path = _edited(model, tmp_path / "m.safetensors", tensors=degenerate)
    for what, argv in (("predict", ["predict", "--model", path, "--out", tmp_path / "p.obj"]),
                       ("view", ["view", "--model", path, "--no-compile"])):
        rc, err = run_main(argv, capsys)
        line = assert_clean(rc, err, path.name, what)
        assert rc == 2 and line.startswith(f"error: {path}: its training mesh (extra.source_vertices, "
                                           "extra.source_faces) has 1 zero-area face; "), f"{what}: {line}"


def test_a_model_without_feature_settings_is_refused_on_load(tmp_path, capsys):
    """The load check took a missing ``features`` entry for the defaults, which the shipped critter model has:
    predict then read the entry itself, a KeyError."""
    path = _edited(ROOT / "presets" / "critter-arap" / "model.safetensors", tmp_path / "m.safetensors",
                   description=lambda d: {k: v for k, v in d.items() if k != "features"})
    rc, err = run_main(["predict", "--model", path, "--out", tmp_path / "p.obj"], capsys)
    assert assert_clean(rc, err, path.name, "predict") == (
        f"error: {path}: broken model description ('features' must be an object of feature settings)")


def test_eval_splits_only_by_a_recorded_split(model, data, tmp_path, capsys):
    """eval --split val of a model whose training record lacks its split was a KeyError; a recorded one splits."""
    from njf.dataset import Dataset
    from njf.evaluate import dataset_identity

    identity = dataset_identity(Dataset(data))
    recorded = _edited(model, tmp_path / "recorded.safetensors",
                       **_recorded(dataset=identity, options={"val": 0.5, "seed": 0}, history=[]))
    unsplit = _edited(model, tmp_path / "unsplit.safetensors", **_recorded(dataset=identity))
    for split in ("val", "train"):
        rc, err = run_main(["eval", "--model", recorded, "--data", data, "--split", split, "--json"], capsys)
        assert_clean(rc, err, recorded.name, f"eval --split {split}")
        assert rc == 0
        rc, err = run_main(["eval", "--model", unsplit, "--data", data, "--split", split, "--json"], capsys)
        assert assert_clean(rc, err, unsplit.name, f"eval --split {split} unsplit") == (
            f"error: {unsplit}: its training record holds no split of the data set (training.options.val and "
            "training.options.seed); use --split all")
    rc, err = run_main(["predict", "--model", unsplit, "--out", tmp_path / "p.obj"], capsys)
    assert_clean(rc, err, unsplit.name, "predict unsplit")
    assert rc == 0  # the rest of the file is whole


def test_train_init_refuses_a_broken_training_record(bad_models, data, tmp_path, capsys):
    """train --init counted the epochs of a history of 5: a TypeError traceback."""
    path = bad_models["history_a_number"]
    rc, err = run_main(["train", "--data", data, "--out", tmp_path / "m.safetensors", "--init", path, *TRAIN], capsys)
    assert "'training.history' must be a list, got 5" in assert_clean(rc, err, path.name, "train --init") and rc == 2
    assert not (tmp_path / "m.safetensors").exists()


def test_a_uv_model_whose_points_do_not_fit_its_pointnet_is_refused(data, tmp_path, capsys):
    """z.features.wks_dim edited against the encoder: predict sampled points the PointNet does not take (naming no
    file) while eval, which reads the set's points, accepted the model."""
    import dataclasses

    from njf.checkpoint import load_model
    from njf.errors import ModelFileError
    from njf.model import PointNetEncoder

    torch.manual_seed(0)
    net = NJF(JacobianMLP(FEATURES.dim, 32, hidden=32, n_layers=3), PointNetEncoder(FEATURES.dim, 32))
    z = {"kind": "pointnet", "points": 64, "features": dataclasses.asdict(FEATURES)}
    good = tmp_path / "uv.safetensors"
    save_model(good, net, describe(net, FEATURES, z))
    load_model(good)
    expected = "the model's PointNet takes 14 numbers per point, its code's feature settings make 6"
    path = _edited(good, tmp_path / "edited.safetensors", description=lambda d: {
        **d, "z": {**d["z"], "features": {**d["z"]["features"], "wks_dim": 0}}})
    for what, argv in (("predict", ["predict", "--model", path, "--mesh", data / "source.obj", "--out",
                                    tmp_path / "p.obj"]),
                       ("eval", ["eval", "--model", path, "--data", data, "--json"])):
        rc, err = run_main(argv, capsys)
        assert expected in assert_clean(rc, err, path.name, what) and rc == 2
    # the writer runs the same checks: no command writes what no command reads
    for desc, message in (({**describe(net, FEATURES, z), "z": {**z, "features": {"wks_dim": 0}}}, expected),
                          ({**describe(net, FEATURES, z), "encoder": {"in_dim": 14, "code_dim": 8}},
                           "the model's PointNet makes codes of length 8, but the network takes 32")):
        with pytest.raises(ModelFileError, match=re.escape(message)):
            save_model(tmp_path / "refused.safetensors", net, desc)
    with pytest.raises(ModelFileError, match=re.escape("weights must be float32: model.net.first.weight is float64")):
        save_model(tmp_path / "refused.safetensors", net.double(), describe(net, FEATURES, z))
    assert not (tmp_path / "refused.safetensors").exists()


TRAIN = ["--epochs", 1, "--batch", 3, "--val", 0.0, "--wks-dim", 8, "--n-eigen", 16, "--hidden", 32, "--layers", 3]


@pytest.fixture(scope="module")
def trained(work, data):
    """A model and its training state after one epoch."""
    path = work / "trained.safetensors"
    assert cli.main([str(a) for a in ["train", "--data", data, "--out", path, *TRAIN]]) == 0
    return path


STATE_EDITS = {
    "truncated": lambda blob, meta, tensors: blob[: len(blob) // 2],
    "no rng state": lambda blob, meta, tensors: ({k: v for k, v in tensors.items() if k != "rng.torch"}, meta),
    "weights of another shape": lambda blob, meta, tensors: (
        {k: (v[:1] if k.endswith("first.bias") else v) for k, v in tensors.items()}, meta),
    "broken plateau record": lambda blob, meta, tensors: (
        tensors, {**meta, "state": json.dumps({**json.loads(meta["state"]), "plateau": {"x": 1}})}),
}


@pytest.mark.parametrize("edit", list(STATE_EDITS))
def test_a_broken_training_state_is_one_line(edit, trained, data, tmp_path, capsys):
    from safetensors import safe_open

    model = tmp_path / "m.safetensors"
    model.write_bytes(trained.read_bytes())
    state = Path(str(model) + ".train-state")
    blob = Path(str(trained) + ".train-state").read_bytes()
    (tmp_path / "orig").write_bytes(blob)
    with safe_open(str(tmp_path / "orig"), "pt") as f:
        meta = f.metadata()
    edited = STATE_EDITS[edit](blob, meta, load_file(str(tmp_path / "orig")))
    if isinstance(edited, bytes):
        state.write_bytes(edited)
    else:
        save_file(edited[0], str(state), metadata=edited[1])
    rc, err = run_main(["train", "--data", data, "--out", model, "--resume", "--epochs", 2], capsys)
    assert_clean(rc, err, state.name, f"train --resume with a {edit} state")
    assert rc == 2


def test_thread_counts_and_repeats_out_of_range_are_one_line(model, data, tmp_path, capsys):
    """torch.set_num_threads overflowed with a traceback past 2**63 and refused 0 > n with one of its own."""
    commands = (["eval", "--model", model, "--data", data], ["train", "--data", data, "--out", tmp_path / "m.st"],
                ["bench", "--sizes", "2000"], ["view"], ["render", "critter-pose", "--out", tmp_path / "r"])
    for command in commands:
        for bad in ("-1", "1025", str(10**20)):
            rc, err = run_main([*command, "--threads", bad], capsys)
            line = assert_clean(rc, err, "threads", f"{command[0]} --threads {bad}")
            assert rc == 2 and bad in line and "1024" in line
    # --soak -1 and nan were a ValueError traceback, --repeat 10**11 ran forever, --sizes 1000 blamed
    # "critter_handle_regions" (the 1,000-triangle critter's tail has no vertex near its anchor)
    SOAK = "--soak must be more than 0 and at most 604,800 seconds (a week)"
    for flags, expected in ((["--repeat", "0"], "--repeat must be 1 to 1,000, got 0"),
                            (["--repeat", str(10**11)], "--repeat must be 1 to 1,000, got 100000000000"),
                            (["--soak", "-1"], f"{SOAK}, got -1.0"), (["--soak", "nan"], f"{SOAK}, got nan"),
                            (["--soak", "0"], f"{SOAK}, got 0.0"),  # it said "must be 0 to 604,800" of 0
                            (["--sizes", "1000"], "--sizes must be triangle counts from 2,000 to 4,000,000, got 1000"),
                            (["--sizes", "2000", "-5"], "--sizes must be triangle counts from 2,000 to 4,000,000, "
                                                        "got -5")):
        rc, err = run_main(["bench", "--sizes", "2000", *flags], capsys)
        assert assert_clean(rc, err, flags[0], f"bench {flags}") == f"error: bench: {expected}"


def test_empty_arguments_are_refused_before_anything_runs(model, tmp_path, monkeypatch, capsys):
    """Path("") is the current folder: generate --out '' wrote samples there, train --data '' trained on it."""
    monkeypatch.chdir(tmp_path)
    for command, expected in ((["generate", "uv", "--out", "", "--count", "1"], "generate uv: --out is empty"),
                              (["generate", "arap", "--out", "d", "--mesh", " "], "generate arap: --mesh is empty"),
                              (["train", "--data", "", "--out", "m.st"], "train: --data is empty"),
                              (["predict", "--model", model, "--mesh", "", "--out", "o.obj"], "predict: --mesh is empty"),
                              (["prepare", ""], "prepare: mesh is empty"),
                              (["render", "", "--out", "r"], "render: preset is empty"),
                              (["view", "--model", ""], "view: --model is empty")):
        rc, err = run_main(command, capsys)
        assert assert_clean(rc, err, expected.split()[-3], " ".join(map(str, command))) == f"error: {expected}"
    assert list(tmp_path.iterdir()) == []


def test_view_with_a_preset_refuses_every_option_the_preset_decides(capsys):
    """``--uv`` and ``--repair`` beside ``--preset`` were ignored silently (the window opened without them)."""
    for extra, named in ((["--uv", "slim"], "--uv"), (["--repair"], "--repair"),
                         (["--model", "m.safetensors", "--repair"], "--model, --repair")):
        rc, err = run_main(["view", "--preset", "critter-arap", *extra], capsys)
        assert (rc, err.strip()) == (2, f"error: view: give --preset or {named}, not both (the preset names its "
                                        f"mesh, model and repair)")


def test_an_unfinished_data_set_is_noted_by_train_and_eval(model, data, tmp_path, capsys):
    """A generator stopped early (or one shard of several) left a set that trained and evaluated silently."""
    import shutil

    part = shutil.copytree(data, tmp_path / "part")
    sample_path(part, 1).unlink()
    write_dropped(dropped_path(part, 1), "did not converge")  # dropped counts as finished
    for k in (2, 4):
        sample_path(part, k).unlink()
    line = (f"note: {part}: 4 of its 6 samples are finished, 2 not generated yet (rerun generate to finish them); "
            "using the 3 there")
    for command in (["eval", "--model", model, "--data", part, "--json"],
                    ["train", "--data", part, "--out", tmp_path / "m.safetensors", *TRAIN]):
        rc, err = run_main(command, capsys)
        assert rc == 0 and line in err.splitlines(), err[-2000:]
    rc, err = run_main(["eval", "--model", model, "--data", data, "--json"], capsys)
    assert rc == 0 and "note:" not in err


def test_every_help_states_real_defaults_only(capsys):
    """eval and render said "(default: None)" for required and unset options and "(default: False)" for flags."""
    sub = next(a for a in cli.build_parser(COMMANDS)._actions if isinstance(a, argparse._SubParsersAction))
    parsers = dict(sub.choices)
    for name, parser in list(parsers.items()):
        nested = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        parsers |= {f"{name} {k}": p for a in nested for k, p in a.choices.items()}
    for name, parser in parsers.items():
        text = parser.format_help()
        assert "(default: None)" not in text and "(default: False)" not in text, name
    assert "--split {all,val,train}" in parsers["eval"].format_help()
    assert "(default: all)" in " ".join(parsers["eval"].format_help().split())


def test_a_cache_that_cannot_be_written_is_noted_by_every_command(model, data, tmp_path, monkeypatch, capsys):
    """Each run recomputes the WKS when the cache cannot be written; the commands used to say nothing."""
    (tmp_path / "file").write_text("x")
    monkeypatch.setenv("NJF_CACHE_DIR", str(tmp_path / "file"))
    for command in (["eval", "--model", model, "--data", data, "--json"],
                    ["predict", "--model", model, "--mesh", data / "source.obj", "--out", tmp_path / "o.obj"],
                    ["train", "--data", data, "--out", tmp_path / "m.safetensors", *TRAIN]):
        rc, err = run_main(command, capsys)
        notes = [line for line in err.splitlines() if line.startswith("note: not cached")]
        assert rc == 0 and len(notes) == 1, (command[0], err[-2000:])
        assert notes[0].endswith(f"cannot write ({tmp_path / 'file'} is a file, not a folder)")


def test_option_errors_name_the_flags_the_user_typed(tmp_path, capsys):
    """The option classes name their fields: `wks_dim must be`, `UvOptions: need 0 < min_radius`, `tolerance must`."""
    (tmp_path / "m.obj").write_text(TRI_OBJ)
    for command, expected in (
            (["prepare", tmp_path / "m.obj", "--wks-dim", "5000"],
             "--wks-dim must be an integer from 0 to 1,024, got 5000"),
            (["generate", "uv", "--out", tmp_path / "g", "--min-radius", "-1"],
             "generate uv: need 0 < --min-radius <= --max-radius, got -1.0 and 0.3"),
            (["generate", "pose", "--out", tmp_path / "g", "--tolerance", "5"],
             "generate pose: --tolerance must be in (0, 1), got 5.0"),  # a bare field opening a clause
            (["generate", "arap", "--out", tmp_path / "g", "--count", "0"],
             "generate arap: --count must be an integer from 1 to 10,000,000, got 0"),
            (["generate", "arap", "--out", tmp_path / "g", "--mesh", tmp_path / "m.obj", "--handles", '{"seed": [7]}'],
             "--handles: handle 'seed' has vertex indices outside 0..2"),  # a handle's name is left alone
            (["generate", "arap", "--out", tmp_path / "g", "--mesh", tmp_path / "m.obj", "--handles",
              json.dumps({"h" * 64: [7]})],  # the longest name is a name
             f"--handles: handle '{'h' * 64}' has vertex indices outside 0..2"),
            (["generate", "arap", "--out", tmp_path / "g", "--mesh", tmp_path / "m.obj", "--handles",
              json.dumps({"h" * 65: [7]})],
             f"--handles: handle names must be 1 to 64 printable characters, got '{'h' * 65}'"),
            (["generate", "arap", "--out", tmp_path / "g", "--mesh", tmp_path / "m.obj", "--handles",
              '{"a": [99999999999999999999999]}'],  # an OverflowError traceback
             "--handles: handle 'a' has vertex indices outside 0..2"),
            (["generate", "arap", "--out", tmp_path / "g", "--mesh", tmp_path / "m.obj", "--handles", "[1, 2]"],
             "--handles: expected a non-empty mapping of handle names to vertex index lists"),  # "no such file"
            (["train", "--data", tmp_path / "d", "--out", tmp_path / "m.safetensors", "--arch", "global-mlp",
              "--compile"],  # named --no-compile, the other flag of the option
             "train: option --compile must be a bool, and false unless arch is 'njf' (only the njf network is "
             "compiled), got True")):
        rc, err = run_main(command, capsys)
        assert assert_clean(rc, err, expected.split()[0], str(command[:2])) == f"error: {expected}"


def test_usage_errors_are_one_line_naming_the_command(capsys):
    """argparse printed its usage block before its error line: `prepare --wks-dim abc` wrote four lines."""
    for argv, expected in (
            (["prepare", "x.obj", "--wks-dim", "abc"],
             "error: main.py prepare: argument --wks-dim: invalid int value: 'abc'; see python main.py prepare --help"),
            (["generate"], "error: main.py generate: the following arguments are required: generator; see python "
                           "main.py generate --help"),
            (["train", "--data"], "error: main.py train: argument --data: expected one argument; see python main.py "
                                  "train --help"),
            (["bogus\nname"], "error: main.py: argument command: invalid choice: 'bogus\\nname' (choose from"),
            # an unknown option was the top-level parser's error, pointing at `python main.py --help`
            (["prepare", "x.obj", "--foo"],
             "error: main.py prepare: unrecognized arguments: --foo; see python main.py prepare --help"),
            (["generate", "uv", "--out", "o", "--bar", "3"],
             "error: main.py generate uv: unrecognized arguments: --bar 3; see python main.py generate uv --help"),
            (["--zap"], "error: main.py: unrecognized arguments: --zap; see python main.py --help"),
            (["generate", "arap", "--count", "9" * 100 + "x"],  # echoed all 100 digits
             "error: main.py generate arap: argument --count: invalid int value: '99999999... (100 digits)x'")):
        with pytest.raises(SystemExit) as exited:
            cli.main(argv, extra=COMMANDS)
        err = capsys.readouterr().err
        assert exited.value.code == 2 and err.startswith(expected) and err.count("\n") == 1, err


def test_a_huge_number_is_shortened_in_its_error(tmp_path, capsys):
    """`--count` given 400 nines echoed all 400 digits; a number of up to 31 digits is shown whole, of 32 cut."""
    for count, shown in (("9" * 400, "99999999... (400 digits)"), ("9" * 32, "99999999... (32 digits)"),
                         ("9" * 31, "9" * 31)):
        rc, err = run_main(["generate", "arap", "--out", tmp_path / "g", "--count", count], capsys)
        assert err.splitlines() == [f"error: generate arap: --count must be an integer from 1 to 10,000,000, "
                                    f"got {shown}"]
        assert rc == 2


def test_a_huge_number_in_a_code_is_counted_before_the_value_is_cut(model, tmp_path, capsys):
    """`predict --z [400 nines]` said "(55 digits)": the value was cut to 60 characters before the digits were
    counted."""
    from njf.options import shown

    nines = "9" * 400
    assert shown([int(nines)] * 3) == "[99999999... (400 digits), 99999999... (400 digits), ...]"
    rc, err = run_main(["predict", "--model", model, "--z", f"[{nines}]", "--out", tmp_path / "p.obj"], capsys)
    assert rc == 2 and err.count("\n") == 1 and err.rstrip().endswith("got [99999999... (400 digits)]"), err


def test_predict_and_bench_print_one_line_and_check_their_output_first(model, data, tmp_path, capsys):
    """predict's "wrote" line split at a newline in --out; bench --json into a folder failed after the timings."""
    out = tmp_path / "p\nred.obj"
    assert cli.main(["predict", "--model", str(model), "--mesh", str(data / "source.obj"), "--out", str(out)],
                    extra=COMMANDS) == 0
    printed = capsys.readouterr().out.splitlines()
    assert out.is_file() and len(printed) == 1 and printed[0].startswith(f"wrote {tmp_path}/p\\nred.obj (")
    (tmp_path / "a folder").mkdir()
    rc, err = run_main(["bench", "--sizes", "2000", "--json", tmp_path / "a folder"], capsys)
    assert (rc, err.strip()) == (2, f"error: {tmp_path / 'a folder'}: cannot write (it is a directory, not a regular "
                                    f"file)")


def test_a_file_given_as_a_data_set_folder_is_no_data_set(model, tmp_path, capsys):
    """eval --data text.obj said "not readable JSON ([Errno 20] Not a directory: ...)"."""
    (tmp_path / "text.obj").write_text("v 0 0 0\n")
    rc, err = run_main(["eval", "--model", model, "--data", tmp_path / "text.obj"], capsys)
    assert (rc, err.strip()) == (2, f"error: {tmp_path / 'text.obj' / 'dataset.json'}: no such file (not an NJF data "
                                    f"set folder)")


def test_control_characters_in_names_stay_on_one_line(tmp_path, capsys):
    """A file name holding a newline split the one-line error in two; an escape sequence recoloured the terminal."""
    for name, shown in (("bad\nname.obj", "bad\\nname.obj"), ("red\x1b[31m.obj", "red\\x1b[31m.obj"),
                        ("ünï ☃.obj", "ünï ☃.obj")):
        rc, err = run_main(["check", tmp_path / name], capsys)
        assert err.splitlines() == [f"error: {tmp_path}/{shown}: no such file"] and rc == 2


def test_json_nested_too_deeply_is_one_line(model, data, tmp_path, capsys):
    """json.loads("[" * 100000) raises RecursionError, which every reader's `except ValueError` let through."""
    deep = "[" * 100_000
    (tmp_path / "deep.json").write_text(deep)
    preset = tmp_path / "preset"
    preset.mkdir()
    (preset / "preset.json").write_text(deep)
    dataset = tmp_path / "set"
    dataset.mkdir()
    (dataset / "dataset.json").write_text(deep)
    out = ["--out", tmp_path / "o.obj"]
    for command, expected in (
            (["predict", "--model", model, "--mesh", data / "source.obj", "--z", deep, *out],
             "error: --z: neither a JSON file nor valid JSON (nested too deeply at character 0)"),
            (["predict", "--model", model, "--mesh", data / "source.obj", "--handles", tmp_path / "deep.json", *out],
             f"error: --handles {tmp_path / 'deep.json'}: not readable JSON (nested too deeply: line 1 column 1 (char 0))"),
            (["generate", "arap", "--mesh", data / "source.obj", "--handles", tmp_path / "deep.json",
              "--out", tmp_path / "g"],
             f"error: --handles {tmp_path / 'deep.json'}: not readable JSON (nested too deeply: line 1 column 1 (char 0))"),
            (["render", preset, "--out", tmp_path / "r"],
             f"error: {preset / 'preset.json'}: not readable JSON (nested too deeply: line 1 column 1 (char 0))"),
            (["eval", "--model", model, "--data", dataset],
             f"error: {dataset / 'dataset.json'}: not readable JSON (nested too deeply: line 1 column 1 (char 0))")):
        rc, err = run_main(command, capsys)
        assert assert_clean(rc, err, "nested", str(command[:2])) == expected


def test_a_raw_newline_in_inline_json_is_named_once(model, data, tmp_path, capsys):
    """json's own message ends in "at": the line said "Invalid control character at at character 6"."""
    rc, err = run_main(["predict", "--model", model, "--mesh", data / "source.obj", "--handles",
                        '{"head\n": [0, 0, 0]}', "--out", tmp_path / "o.obj"], capsys)
    assert assert_clean(rc, err, "control", "predict") == ("error: --handles: neither a JSON file nor valid JSON "
                                                            "(Invalid control character at character 6)")


def test_network_sizes_beyond_the_machine_are_one_line(data, tmp_path, capsys):
    """--hidden 1000000 was a traceback (torch asked for 4 TB); --layers 100000 built layers for minutes."""
    for flags, expected in ((["--hidden", 10**6],
                             "option --hidden must be a multiple of 4 from 4 to 4,096, got 1000000"),
                            (["--layers", 10**5], "option --layers must be from 2 to 64, got 100000"),
                            # (14 features + 6 code) x 4096 + 62 x 4096^2 + 9 x 4096 weights, biases, 63 norms
                            (["--hidden", 4096, "--layers", 64], "has 1,041,080,329 parameters")):
        rc, err = run_main(["train", "--data", data, "--out", tmp_path / "m.st", "--wks-dim", 8, "--n-eigen", 16,
                            *flags], capsys)
        assert expected in assert_clean(rc, err, "train", f"train {flags}") and rc == 2
        assert not (tmp_path / "m.st").exists()


def test_codes_of_the_wrong_size(model, data, tmp_path, capsys):
    os.mkfifo(tmp_path / "pipe.json")  # with no writer, reading it would block forever
    (tmp_path / "z.bin").write_bytes(b"[1, 2, \xff]")
    (tmp_path / "broken.json").write_text('{"left": [0, 0, 0]\n"right": [1, 1, 1]}')
    for flag, value, expected in (("--z", "[1, 2]", "--z must be a list of 6 numbers"),
                                  ("--z", "[1, 2, 3, 4, 5, 1e999]", "--z must be a list of 6 numbers"),
                                  ("--z", f"[1, 2, 3, 4, 5, 1{'0' * 400}]", "--z must be a list of 6 numbers"),
                                  ("--z", "[1, 2, 3, 4, 5, 1e300]", "of magnitude at most 3.4e+38"),
                                  ("--handles", '{"left": [1, 2]}', "--handles 'left' must be a list of 3 numbers"),
                                  ("--handles", '{"elbow": [0, 0, 0]}', "valid handles are left, right"),
                                  ("--pose", '{"bend": 1}', "this model's code is 'handles'"),
                                  ("--z", "{not json", "--z: neither a JSON file nor valid JSON"),
                                  ("--z", "/dev/zero", "--z /dev/zero: not a regular file (a device)"),
                                  ("--z", tmp_path / "pipe.json", "pipe.json: not a regular file (a named pipe)"),
                                  ("--handles", tmp_path, f"--handles {tmp_path}: is a directory"),
                                  ("--z", tmp_path / "z.bin", "z.bin: not a JSON file (not UTF-8 text)"),
                                  # null predicted the rest pose silently; a missing file was "not valid JSON"
                                  ("--z", "null", "--z: got null; give a JSON list of numbers"),
                                  ("--handles", " null", "--handles: got null; give a JSON object"),
                                  ("--handles", tmp_path / "nofile.json", "nofile.json: no such file"),
                                  # a file read but broken was "neither a JSON file nor valid JSON" and named no file;
                                  # a mistyped name not ending in .json was parsed as inline JSON
                                  ("--handles", tmp_path / "broken.json",
                                   f"--handles {tmp_path / 'broken.json'}: not readable JSON (Expecting ',' delimiter: "
                                   "line 2 column 1 (char 19))"),
                                  ("--handles", "handels.txt", "--handles handels.txt: no such file (nor inline JSON)"),
                                  # the last of two equal keys won silently
                                  ("--handles", '{"left": [0, 0, 0], "left": [1, 1, 1]}',
                                   "--handles: neither a JSON file nor valid JSON (duplicate key 'left' at character 20)")):
        rc, err = run_main(["predict", "--model", model, "--mesh", data / "source.obj", "--out", tmp_path / "p.obj",
                            flag, value], capsys)
        assert "Traceback" not in err and rc == 2 and problem_lines(err) == [f"error: {problem_lines(err)[0][7:]}"]
        assert expected in err, err


# ---------------------------------------------------------------------------
# Data sets


def _dataset_variants(data: Path, root: Path) -> dict[str, tuple[Path, str, str]]:
    """``{case: (folder, file the error must name, phrase or phrases of which one must be in it)}``."""
    import shutil

    spec = json.loads((data / "dataset.json").read_text())
    handles = spec["z"]["handles"]
    edits = {
        "truncated_sample": (lambda p: sample_path(p, 0).write_bytes(sample_path(p, 0).read_bytes()[:300]),
                             "000000.npz", "corrupt or truncated sample"),
        "z_wrong_size": (lambda p: write_sample(sample_path(p, 1), np.zeros(9), np.zeros((162, 3)), 1, 0.0, 0.0),
                         "000001.npz", "expected (6,) and (162, 3)"),
        "X_wrong_size": (lambda p: write_sample(sample_path(p, 2), np.zeros(6), np.zeros((10, 3)), 1, 0.0, 0.0),
                         "000002.npz", "expected (6,) and (162, 3)"),
        "pickled_sample": (lambda p: np.savez(sample_path(p, 0), z=np.array([{}], dtype=object), X=np.zeros((162, 3)),
                                              iterations=1, rel_change=0.0, energy=0.0),
                           "000000.npz", "corrupt or truncated sample"),
        "other_version": ({**spec, "version": 2}, "dataset.json", "unsupported data set version 2"),
        "other_format": ({**spec, "format": "njf-model"}, "dataset.json", "not an NJF data set"),
        "hand_edited_json": (lambda p: (p / "dataset.json").write_text("{\"format\": \"njf-dataset\", "),
                             "dataset.json", "not readable JSON"),
        "description_a_pipe": (lambda p: (p / "dataset.json").unlink() or os.mkfifo(p / "dataset.json"),
                               "dataset.json", "not a regular file (a named pipe)"),
        "rest_beyond_float32": ({**spec, "z": {"kind": "handles", "handles": [{**handles[0], "rest": [1e300, 0, 0]},
                                                                              handles[1]]}},
                                "dataset.json", "a 3D 'rest' (numbers finite in float32)"),
        "rest_not_3d": ({**spec, "z": {"kind": "handles", "handles": [{**handles[0], "rest": [0, 0]}, handles[1]]}},
                        "dataset.json", "corrupt 'z' entry"),
        # unknown keys: training copied them into the model file, which its reader refused after the first epoch
        "unknown_handle_key": ({**spec, "z": {"kind": "handles", "handles": [{**handles[0], "colour": "red"},
                                                                             handles[1]]}},
                               "dataset.json", "corrupt 'z' entry ('handles' must be a non-empty list of {name, rest, "
                                               "region})"),
        "unknown_z_key": ({**spec, "z": {**spec["z"], "note": "mine"}}, "dataset.json",
                          "corrupt 'z' entry (unknown key(s) 'note'; valid keys are handles, kind)"),
        "region_past_the_mesh": ({**spec, "z": {"kind": "handles", "handles": [{**handles[0], "region": [500]},
                                                                               handles[1]]}},
                                 "dataset.json", "vertex indices outside 0..161"),
        "count_zero": ({**spec, "count": 0}, "dataset.json", "count (1 to 10,000,000)"),
        # every reader lists the indices below count: 10**12 would take all memory (a real CI OOM kill)
        "count_huge": ({**spec, "count": 10**12}, "dataset.json", "count (1 to 10,000,000)"),
        "source_missing": (lambda p: (p / "source.obj").unlink(), "source.obj", "no such file"),
        "source_edited": (lambda p: save_mesh(p / "source.obj", *sphere(2, radius=0.7)), "source.obj",
                          "does not match the mesh_hash"),
        "samples_not_a_folder": (lambda p: shutil.rmtree(p / "samples") or (p / "samples").write_text("x"),
                                 "samples", "cannot list the samples"),
        "no_samples": (lambda p: [f.unlink() for f in (p / "samples").iterdir()], "data",
                       ("no finished samples", "no training samples")),
    }
    out = {}
    for case, (edit, name, phrase) in edits.items():
        folder = root / case / "data"
        shutil.copytree(data, folder)
        if callable(edit):
            edit(folder)
        else:
            (folder / "dataset.json").write_text(json.dumps(edit))
        out[case] = (folder, name, phrase)
    return out


def test_bad_data_sets_through_eval_and_train(model, data, tmp_path, capsys):
    for case, (folder, name, phrase) in _dataset_variants(data, tmp_path).items():
        argvs = {"eval": ["eval", "--model", model, "--data", folder, "--json"]}
        if case not in ("truncated_sample", "z_wrong_size", "X_wrong_size", "pickled_sample"):
            # train reads every sample before its first step; a bad one is refused as eval refuses it
            argvs["train"] = ["train", "--data", folder, "--out", tmp_path / f"{case}.safetensors", "--epochs", 1,
                              "--wks-dim", 8, "--n-eigen", 16, "--hidden", 32, "--layers", 3]
        for what, argv in argvs.items():
            rc, err = run_main(argv, capsys)
            line = assert_clean(rc, err, name, f"{what} {case}")
            phrases = (phrase,) if isinstance(phrase, str) else phrase
            assert rc == 2 and any(p in line for p in phrases), f"{what} {case}: {line}"


def test_eval_refuses_a_model_for_another_code(model, data, tmp_path, capsys):
    """A data set whose codes are 9 long (3 handles) against a 6-input model."""
    import shutil

    other = tmp_path / "three"
    shutil.copytree(data, other)
    spec = json.loads((other / "dataset.json").read_text())
    h = spec["z"]["handles"]
    spec["z"]["handles"] = [h[0], h[1], {**h[0], "name": "third", "region": [0]}]
    (other / "dataset.json").write_text(json.dumps(spec))
    for k in range(6):
        write_sample(sample_path(other, k), np.zeros(9), np.zeros((162, 3)), 1, 0.0, 0.0)
    rc, err = run_main(["eval", "--model", model, "--data", other, "--json"], capsys)
    line = assert_clean(rc, err, model.name, "eval")
    assert "takes codes of length 6" in line and "codes of length 9" in line
    # Codes of the right length that mean something else: six joint angles, or other handles. The shipped
    # ARAP and pose models both take 18 numbers, and eval used to score one on the other's data.
    for name, z in (("angles", {"kind": "pose", "parameters": [{"name": f"angle{i}", "min": -1.0, "max": 1.0,
                                                               "default": 0.0} for i in range(6)]}),
                    ("renamed", {**spec["z"], "handles": [h[0], {**h[1], "name": "elbow"}]})):
        shutil.copytree(data, tmp_path / name)
        (tmp_path / name / "dataset.json").write_text(json.dumps({**spec, "kind": z["kind"].replace("handles", "arap"),
                                                                   "z": z}))
        rc, err = run_main(["eval", "--model", model, "--data", tmp_path / name, "--json"], capsys)
        line = assert_clean(rc, err, model.name, f"eval on {name}")
        expected = "pose codes (angle0, angle1" if name == "angles" else "handles codes (left, elbow)"
        assert "the model's code is handles (left, right)" in line and expected in line, line


def test_eval_refuses_samples_of_another_surface(model, data, tmp_path, capsys):
    """The samples' source must be a triangulation of the model's training surface: a knight model scored spot's
    samples (two handles named as its own) with a full table and status 0, where ``predict`` and ``eval --mesh``
    refuse spot for it. Another triangulation of the same surface (the finer sphere) is still evaluated."""
    for name, (V, F) in (("moved", (sphere(2)[0] + np.array([2.0, 0.0, 0.0]), sphere(2)[1])), ("finer", sphere(3))):
        other = tmp_path / name
        (other / "samples").mkdir(parents=True)
        save_mesh(other / "source.obj", V, F)
        V, F = load_mesh(other / "source.obj")
        spec = json.loads((data / "dataset.json").read_text())
        regions = [np.flatnonzero(V[:, 0] < V[:, 0].mean() - 0.3), np.flatnonzero(V[:, 0] > V[:, 0].mean() + 0.3)]
        spec["z"]["handles"] = [{**h, "rest": V[r].mean(0).tolist(), "region": r.tolist()}
                                for h, r in zip(spec["z"]["handles"], regions)]
        write_json(other / "dataset.json", {**spec, "mesh_hash": mesh_hash(V, F), "count": 2})
        for k in range(2):
            write_sample(sample_path(other, k), np.array([h["rest"] for h in spec["z"]["handles"]]).ravel(), V, 1,
                         0.0, 0.0)
        rc, err = run_main(["eval", "--model", model, "--data", other, "--json"], capsys)
        if name == "moved":
            line = assert_clean(rc, err, "source.obj (the data set's source)", "eval on another surface")
            assert "not a triangulation of the training surface" in line, line
        else:
            assert rc == 0, err


# ---------------------------------------------------------------------------
# Real processes (what a user runs)


def _main_py(*argv, timeout=60, **env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "main.py", *map(str, argv)], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, **env})


def test_real_processes_exit_with_one_line(generated, bad_models, data, work, tmp_path):
    """The same contract end to end: imports, argument parsing, exit status, nothing but the line."""
    # DISPLAY names a display that does not exist: the files are checked first, then the window cannot open
    env = {"NJF_CACHE_DIR": str(work / "cache"), "DISPLAY": ":nowhere", "WAYLAND_DISPLAY": ""}
    runs = {  # (argv, file the error names, exit status)
        "predict": (["predict", "--model", bad_models["z_wrong_size"], "--mesh", data / "source.obj", "--out",
                     tmp_path / "p.obj"], "z_wrong_size.safetensors", 2),
        "check": (["check", generated["bad_normals.stl"]], "", 0),  # trimesh logs a traceback reading it
        "view": (["view", "--mesh", generated["garbage.glb"], "--no-compile"], "garbage.glb", 2),
    }
    for what, (argv, name, status) in runs.items():
        run = _main_py(*argv, **env)
        assert_clean(run.returncode, run.stderr, name, what)
        assert run.returncode == status and (run.stdout == "") == (status == 2)
    # no display at all: said before the scene is prepared (the 100K critter used to be prepared first)
    run = _main_py("view", "--resolution", "fine", "--no-compile", **{**env, "DISPLAY": ""})
    assert run.returncode == 2 and run.stderr.strip().splitlines() == [
        "error: cannot open the viewer window (no display: neither DISPLAY nor WAYLAND_DISPLAY is set; run it in a "
        "desktop session or under xvfb-run)"], run.stderr


@pytest.mark.parametrize("error, status, said", [
    (cli.Terminated(), 143, "terminated"),
    (KeyboardInterrupt(), 130, "interrupted"),
    (MemoryError(), 2, "error: out of memory"),
    (OSError(28, "No space left on device", "/data/a\nb.npz"), 2, "error: /data/a\\nb.npz: No space left on device"),
    (OSError("the disk\n  went away"), 2, "error: the disk went away"),  # no strerror: its words, on one line
], ids=["sigterm", "ctrl-c", "memory", "os-error-of-a-file", "os-error-bare"])
def test_how_a_command_ends_is_its_exit_status_and_one_line(error, status, said, capsys):
    """What ``main`` makes of each way a command (here the default one) can end; only ``terminated`` and
    ``interrupted`` ran as real processes (test_faults), and a MemoryError or an OSError without a file name,
    not at all."""
    def fail():
        raise error

    assert cli.main([], default=fail) == status
    assert capsys.readouterr() == ("", f"{said}\n")


def test_sigterm_ends_a_command_as_terminated_and_the_handlers_are_given_back(capsys):
    """SIGTERM raises in the command, so that its files are finished or removed; afterwards the default handler
    is back, and a handler someone else installed is left alone throughout. No command and no default: the help,
    status 0."""
    import signal

    def command():
        if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:  # not caught: the signal would end the test run
            return 5
        signal.raise_signal(signal.SIGTERM)
        return 0

    def theirs(signum, frame):
        pass

    previous = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        assert cli.main([], default=command) == 143
        assert capsys.readouterr().err == "terminated\n" and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
        signal.signal(signal.SIGTERM, theirs)
        assert cli.main([], default=lambda: 0 if signal.getsignal(signal.SIGTERM) is theirs else 5) == 0
        assert signal.getsignal(signal.SIGTERM) is theirs
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert cli.main([]) == 0 and capsys.readouterr().out.startswith("usage: main.py [-h] command ...")


@pytest.mark.parametrize("flag, edge, past, refused", [
    ("--sizes", "4000000", "4000001", "--sizes must be triangle counts from 2,000 to 4,000,000, got 4000001"),
    ("--repeat", "1000", "1001", "--repeat must be 1 to 1,000, got 1001"),
    ("--soak", "604800", "604800.5", "--soak must be more than 0 and at most 604,800 seconds (a week), got 604800.5")])
def test_bench_takes_the_upper_edges_of_its_ranges(flag, edge, past, refused, tmp_path, capsys):
    """The edge is taken (the run then stops at its --json folder, before any timing); one past it is refused."""
    rc, err = run_main(["bench", flag, edge, "--json", tmp_path], capsys)
    assert (rc, err.strip()) == (2, f"error: {tmp_path}: cannot write (it is a directory, not a regular file)")
    rc, err = run_main(["bench", flag, past, "--json", tmp_path], capsys)
    assert (rc, err.strip()) == (2, f"error: bench: {refused}")


def test_the_default_scene_opens_at_the_options_resolution(monkeypatch):
    """``ViewerOptions.resolution`` names the default scene's critter (none given: no mesh, model, resolution or
    UV map); a given mesh opens as it is."""
    from app import cli as app_cli
    from app import scene as app_scene
    from app import viewer
    from app.options import ViewerOptions

    opened = []

    def open_scene(*args, **kwargs):
        opened.append(args[:4])
        raise NJFError(NO_WINDOW)

    monkeypatch.setattr(app_scene, "open_scene", open_scene)
    monkeypatch.setattr(viewer, "check_display", lambda backend="auto": None)
    for mesh in (None, "m.obj"):
        with pytest.raises(NJFError, match=re.escape(NO_WINDOW)):
            app_cli.start(ViewerOptions(resolution="coarse", compile=False, threads=1), mesh=mesh)
    assert opened == [(None, None, "coarse", False), ("m.obj", None, None, False)]
