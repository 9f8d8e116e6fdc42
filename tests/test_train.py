"""Training, resuming, evaluation and prediction on tiny synthetic datasets of a sphere.

The datasets are written here in the dataset format (``dataset.json``, ``source.obj``,
``samples/NNNNNN.npz``): targets are smooth analytic deformations of the sphere
parameterized by ``z``, so the map from ``z`` to jacobians is easy to learn.
"""
import argparse
import contextlib
import dataclasses
import hashlib
import io
import json
import math
import multiprocessing
import os
import re
import shutil
import socket
import types

import numpy as np
import pytest
import torch

from njf import train as train_module
from njf.checkpoint import load_model, read_description
from njf.dataset import Dataset, sample_path, write_json, write_sample
from njf.errors import ModelFileError, NJFError, OptionsError
from njf.features import FeatureOptions
from njf.evaluate import (SurfaceTransfer, add_parser as add_eval_parsers, code_from, evaluate, handle_reach,
                          outside_training, place, predict, prepare_for, regions_on, transfer_to)
from njf.inference import Predictor
from njf.mesh import load_mesh, mesh_hash
from njf.model import JacobianMLP
from njf.metrics import inverted_3d
from njf.preprocess import prepare
from njf.shapes import save_mesh, sphere, two_spheres
from njf.train import (Plateau, Standardization, TrainOptions, add_parser as add_train_parser, epoch_order,
                       untrained_model, read_state, resumed_options, shard, state_path, train)


FAST = dict(wks_dim=8, n_eigen=16, hidden=32, layers=4, batch=4, epochs=3, val=0.25)
HANDLES = ("left", "right")
POSE = [{"name": "bend", "min": -0.6, "max": 0.6, "default": 0.0},
        {"name": "twist", "min": -0.8, "max": 0.8, "default": 0.1}]


# ---------------------------------------------------------------------------
# Synthetic datasets


def _right_weight(V):
    """Smooth 0..1 blend along x, exactly 0 / 1 on the two handle regions (|x| > 0.3)."""
    t = np.clip((V[:, 0] + 0.3) / 0.6, 0.0, 1.0)
    return t * t * (3 - 2 * t)


def handle_target(V, z, rests):
    """Each handle region moves rigidly by its offset; the rest blends smoothly."""
    d = np.asarray(z).reshape(2, 3) - rests
    w = _right_weight(V)[:, None]
    return V + (1 - w) * d[0] + w * d[1]


def pose_target(V, z):
    """Bend (y += bend x^2) and twist about the x axis by ``twist * x``."""
    bend, twist = z
    a = twist * V[:, 0]
    c, s = np.cos(a), np.sin(a)
    y, w = V[:, 1] + bend * V[:, 0] ** 2, V[:, 2]
    return np.stack([V[:, 0], c * y - s * w, s * y + c * w], axis=1)


def write_dataset(path, kind, count, seed=0, subdivisions=2):
    """A dataset folder of ``count`` samples on an icosphere; returns its path."""
    (path / "samples").mkdir(parents=True)
    save_mesh(path / "source.obj", *sphere(subdivisions))
    V, F = load_mesh(path / "source.obj")
    rng = np.random.default_rng(seed)
    if kind == "handles":
        regions = [np.flatnonzero(V[:, 0] < -0.3), np.flatnonzero(V[:, 0] > 0.3)]
        rests = np.array([V[r].mean(0) for r in regions])
        spec = {"kind": "handles", "handles": [{"name": n, "rest": r.tolist(), "region": g.tolist()}
                                               for n, r, g in zip(HANDLES, rests, regions)]}
        codes = [(rests + rng.uniform(-0.15, 0.15, (2, 3))).reshape(-1) for _ in range(count)]
        targets = [handle_target(V, z, rests) for z in codes]
    else:
        spec = {"kind": "pose", "parameters": POSE}
        codes = [np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.8, 0.8)]) for _ in range(count)]
        targets = [pose_target(V, z) for z in codes]
    for k, (z, X) in enumerate(zip(codes, targets)):
        write_sample(sample_path(path, k), z, X, iterations=0, rel_change=0.0, energy=0.0)
    write_json(path / "dataset.json", {"format": "njf-dataset", "version": 1, "source": "source.obj",
                                       "kind": "arap" if kind == "handles" else "pose", "mesh_hash": mesh_hash(V, F),
                                       "z": spec, "params": {}, "seed": seed, "count": count})
    return path


@pytest.fixture(scope="module")
def handles_data(work):
    return write_dataset(work / "handles", "handles", 24)


@pytest.fixture(scope="module")
def pose_data(work):
    return write_dataset(work / "pose", "pose", 12, seed=1)


@pytest.fixture(scope="module")
def other_sphere(work):
    """Another triangulation of the same sphere (4x the triangles)."""
    path = work / "sphere3.obj"
    save_mesh(path, *sphere(3))
    return path


@pytest.fixture(scope="module")
def trained(work, handles_data):
    """A small NJF trained on the handle dataset."""
    return train(handles_data, work / "handles.safetensors", {**FAST, "epochs": 20, "lr": 3e-3}, progress=False)


def run_cli(add, argv):
    """Run one of our commands through a parser like njf.cli's; returns stdout."""
    parser = argparse.ArgumentParser()
    add(parser.add_subparsers())
    args = parser.parse_args(argv)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert args.func(args) == 0
    return buf.getvalue()


def state_tensors(path):
    return read_state(state_path(path))[1]


# ---------------------------------------------------------------------------
# Training


def test_training_reduces_the_loss_and_records_everything(trained, handles_data):
    h = trained.history
    assert len(h) == 20 and trained.stopped == "epochs"
    assert h[-1]["train_loss"] < 0.5 * h[0]["train_loss"]
    assert h[-1]["val_loss"] < h[0]["val_loss"]
    desc = read_description(trained.path)
    assert desc == json.loads(json.dumps(trained.description))
    assert desc["mesh_hash"] == json.loads((handles_data / "dataset.json").read_text())["mesh_hash"]
    assert [x["name"] for x in desc["z"]["handles"]] == list(HANDLES)
    assert "region" not in desc["z"]["handles"][0]
    assert desc["features"] == {"wks_dim": 8, "n_eigen": 16, "wks_variance": 6.0}
    assert desc["z_standardization"]["folded"] is True
    assert set(h[0]) >= {"epoch", "seconds", "train_loss", "val_L2-V", "val_L2-J"}
    m = desc["metrics"]
    assert m["split"] == "val" and m["L2-V"] < 0.6 * m["no_deformation"]["L2-V"]
    assert desc["training"]["samples"] == {"train": 18, "val": 6}


def test_saved_model_reloads_to_identical_predictions(trained):
    model, desc, extras = load_model(trained.path)
    mesh = prepare_for(desc, extras["source_vertices"], extras["source_faces"])
    z = torch.as_tensor(np.array(desc["z"]["handles"][0]["rest"] + [0.1, 0.2, 0.0]), dtype=torch.float32)[None]
    with torch.no_grad():
        assert torch.equal(model(mesh, z)[0], trained.model(mesh, z)[0])
    np.testing.assert_array_equal(Predictor(model.net, mesh).predict(z[0]),
                                  Predictor(trained.model.net, mesh).predict(z[0]))
    assert set(extras) == {"source_vertices", "source_faces", "region.left", "region.right"}


@pytest.mark.parametrize("arch", ["njf", "global-mlp"])
def test_standardization_is_folded_into_the_first_layer(arch):
    """A folded model fed raw codes equals the training-time net fed standardized codes."""
    V, F = sphere(1)
    mesh = prepare(V, F, FeatureOptions(wks_dim=0), cache_dir=False)
    torch.manual_seed(0)
    model = untrained_model(arch, mesh.features.shape[1], 4, len(F), 16, 3)
    for p in model.parameters():
        p.data.normal_(0, 0.3)
    Z = np.random.default_rng(0).normal([1.0, -2.0, 0.5, 3.0], [0.1, 2.0, 0.01, 0.0], size=(8, 4))
    norm = Standardization.fit(Z)
    assert norm.std[3] == 1.0  # an entry that never varies is only centered
    with torch.no_grad():
        a = norm.fold(model)(mesh, torch.as_tensor(Z, dtype=torch.float32))[0]
        b = model(mesh, torch.as_tensor(norm(Z), dtype=torch.float32))[0]
    np.testing.assert_allclose(a.numpy(), b.numpy(), atol=1e-5)
    assert not np.allclose(a.numpy(), model(mesh, torch.as_tensor(Z, dtype=torch.float32))[0].detach().numpy(),
                           atol=1e-2)  # the fold is not the identity on these codes
    back = norm.unfold(norm.fold(model)).state_dict()  # float32 weights through a 1/std of 100 and back
    for k, v in model.state_dict().items():
        torch.testing.assert_close(back[k], v, rtol=1e-5, atol=1e-5)


def _prediction(model, desc, extras, z):
    mesh = prepare_for(desc, extras["source_vertices"], extras["source_faces"])
    with torch.no_grad():
        return model(mesh, torch.as_tensor(z, dtype=torch.float32)[None])[0].numpy()


def test_training_from_a_model_file_starts_where_it_ended(work, trained, handles_data):
    """--init with another seed (another split, so another standardization of the code) and a negligible rate
    keeps the file's predictions; the same run from random weights does not; the start is recorded and kept
    by --resume."""
    desc = read_description(trained.path)
    z = np.array(desc["z"]["handles"][0]["rest"] + [0.1, 0.2, 0.0])
    extras = load_model(trained.path)[2]
    before = _prediction(trained.model, desc, extras, z)
    opts = {**FAST, "seed": 3, "epochs": 1, "lr": 1e-12, "min_lr": 1e-12}
    out = work / "from-file.safetensors"
    flags = [f"--{k.replace('_', '-')}={v}" for k, v in opts.items()]
    run_cli(add_train_parser, ["train", "--data", str(handles_data), "--out", str(out), "--init", str(trained.path),
                               *flags])
    model, started, _ = load_model(out)
    np.testing.assert_allclose(_prediction(model, started, extras, z), before, atol=1e-5)
    scratch = train(handles_data, work / "scratch.safetensors", opts, progress=False)
    assert np.abs(_prediction(scratch.model, started, extras, z) - before).max() > 1e-2
    record = started["training"]["init"]
    assert record["model"] == str(trained.path) and record["epochs"] == 20
    assert record["sha256"] == hashlib.sha256(trained.path.read_bytes()).hexdigest()
    assert record["training"]["options"]["seed"] == 0 and "history" not in record["training"]
    resumed = train(handles_data, out, {"epochs": 2}, resume=True, progress=False)
    assert resumed.description["training"]["init"] == record and len(resumed.history) == 2


def test_training_from_a_model_file_refuses_what_does_not_fit(work, trained, handles_data, pose_data, monkeypatch):
    with monkeypatch.context() as m:  # what the options decide is refused before a sample is read
        m.setattr("njf.train.read_samples", lambda *a: pytest.fail("read the samples before checking --init"))
        with pytest.raises(NJFError, match=r"hidden is 32 there, 16 here$"):
            train(handles_data, work / "narrow.safetensors", {**FAST, "hidden": 16}, init=trained.path, progress=False)
        with pytest.raises(NJFError, match=r"arch is \"njf-mlp\" there, \"global-mlp\" here$"):
            train(handles_data, work / "g.safetensors", {**FAST, "arch": "global-mlp"}, init=trained.path,
                  progress=False)
    with pytest.raises(NJFError, match=r"--init .*: the model does not fit this run: z_dim is 6 there, 2 here; "
                                       r"z is \{\"kind\": \"handles\""):
        train(pose_data, work / "pose.safetensors", FAST, init=trained.path, progress=False)
    with pytest.raises(OptionsError, match="--resume continues from the training state"):
        train(handles_data, work / "never.safetensors", {}, resume=True, init=trained.path, progress=False)
    with pytest.raises(ModelFileError, match="missing.safetensors"):
        train(handles_data, work / "x.safetensors", FAST, init=work / "missing.safetensors", progress=False)


def test_two_runs_give_identical_weights(work, pose_data):
    opts = {**FAST, "epochs": 2}
    a = train(pose_data, work / "a.safetensors", opts, progress=False)
    b = train(pose_data, work / "b.safetensors", opts, progress=False)
    for k, v in a.model.state_dict().items():
        assert torch.equal(v, b.model.state_dict()[k]), k


def _without_seconds(history):
    return [{k: v for k, v in epoch.items() if k != "seconds"} for epoch in history]


def test_resume_after_an_interruption_gives_the_same_weights(work, pose_data):
    opts = {**FAST, "epochs": 4, "patience": 0, "lr": 2e-3}  # patience 0: the rate drops on every stall
    full = train(pose_data, work / "full.safetensors", opts, progress=False)
    train(pose_data, work / "cut.safetensors", {**opts, "epochs": 2}, progress=False)
    resumed = train(pose_data, work / "cut.safetensors", {"epochs": 4}, resume=True, progress=False)
    assert [h["epoch"] for h in resumed.history] == [1, 2, 3, 4]
    a, b = state_tensors(full.path), state_tensors(resumed.path)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    for k, v in full.model.state_dict().items():
        assert torch.equal(v, resumed.model.state_dict()[k]), k
    assert _without_seconds(full.history) == _without_seconds(resumed.history)


def test_resume_refuses_other_settings_and_missing_state(work, pose_data):
    stored = dataclasses.asdict(TrainOptions())
    with pytest.raises(OptionsError, match="lr is 0.001 in the interrupted run, not 0.01"):
        resumed_options(stored, {"lr": 0.01, "epochs": 9})
    assert resumed_options(stored, {"epochs": 9, "time_limit": 5.0}).epochs == 9
    with pytest.raises(NJFError, match="no training state"):
        train(pose_data, work / "never.safetensors", {}, resume=True, progress=False)


def test_outputs_and_apply_mesh_are_checked_before_the_first_epoch(work, pose_data, monkeypatch):
    """--out DATA/dataset.json replaced the data set's description with a model; --out a folder, or
    --apply-mesh with a typo, failed only after the whole run had trained."""
    from njf import train as train_module

    monkeypatch.setattr(train_module._Run, "epochs", lambda self: pytest.fail("trained before the check"))
    notes = work / "notes.txt"
    notes.write_text("mine")
    (work / "a folder").mkdir(exist_ok=True)
    for out, expected in ((pose_data / "dataset.json", f"{pose_data / 'dataset.json'}: exists and is not an NJF "
                                                      f"model file (training would replace it); choose another --out"),
                          (notes, f"{notes}: exists and is not an NJF model file (training would replace it); "
                                  f"choose another --out"),
                          (work / "a folder", f"{work / 'a folder'}: cannot write (it is a directory, not a regular file)"),
                          (notes / "m.safetensors", f"{notes / 'm.safetensors'}: cannot write ({notes} is a file, not "
                                                    f"a folder)")):
        with pytest.raises(NJFError) as refused:
            train(pose_data, out, FAST, progress=False)
        assert str(refused.value) == expected
    assert notes.read_text() == "mine"
    with pytest.raises(NJFError, match=rf"^{work / 'nonexist.obj'}: no such file"):
        train(pose_data, work / "fresh.safetensors", FAST, progress=False, apply_mesh=work / "nonexist.obj")


def test_train_command_and_resume(work, pose_data):
    model = work / "cli.safetensors"
    flags = ["--wks-dim", "8", "--n-eigen", "16", "--hidden", "32", "--layers", "4", "--batch", "4"]
    out = run_cli(add_train_parser, ["train", "--data", str(pose_data), "--out", str(model), "--epochs", "2", *flags])
    lines = out.splitlines()
    assert lines[0].startswith("epoch 1: ") and lines[-1].startswith(f"wrote {model}: best epoch")
    run_cli(add_train_parser, ["train", "--data", str(pose_data), "--out", str(model), "--resume", "--epochs", "3"])
    assert [h["epoch"] for h in read_description(model)["training"]["history"]] == [1, 2, 3]
    # a manual drop of the rate (here before any plateau): the next epoch runs at it, and so does the optimizer
    # (Adam's steps scale with the rate: epoch 4 moves the weights about a tenth as far as it would at 1e-3)
    same = work / "cli-same.safetensors"
    shutil.copy(state_path(model), state_path(same))
    before = state_tensors(model)
    run_cli(add_train_parser, ["train", "--data", str(pose_data), "--out", str(model), "--resume", "--epochs", "4",
                               "--set-lr", "1e-4"])
    run_cli(add_train_parser, ["train", "--data", str(pose_data), "--out", str(same), "--resume", "--epochs", "4"])
    assert [h["lr"] for h in read_description(model)["training"]["history"]] == [1e-3, 1e-3, 1e-3, 1e-4]
    assert read_state(state_path(model))[0]["plateau"]["lr"] == 1e-4
    moved = {name: sum(float((t[k] - before[k]).norm()) for k in before if k.startswith("model."))
             for name, t in (("drop", state_tensors(model)), ("same", state_tensors(same)))}
    assert 0.05 < moved["drop"] / moved["same"] < 0.2, moved
    with pytest.raises(OptionsError, match="--set-lr 0.0001: needs --resume"):
        run_cli(add_train_parser, ["train", "--data", str(pose_data), "--out", str(model), "--set-lr", "1e-4"])
    with pytest.raises(OptionsError, match="hidden is 32 in the interrupted run, not 128"):
        run_cli(add_train_parser, ["train", "--data", str(pose_data), "--out", str(model), "--resume",
                                   "--hidden", "128"])
    with pytest.raises(NJFError, match="no time left for one epoch"):
        run_cli(add_train_parser, ["train", "--data", str(pose_data), "--out", str(work / "late.safetensors"),
                                   "--time-limit", "1e-9", *flags])


def test_plateau_drops_the_rate_once_then_stops():
    p = Plateau(1e-3, 1e-4, patience=1)
    for v in (1.0, 0.5, 0.5, 0.5):
        p.step(v)
    assert p.lr == pytest.approx(1e-4) and not p.done
    p.step(0.5)
    assert not p.done
    p.step(0.5)
    assert p.done


def test_plateau_counts_an_improvement_below_the_threshold_as_a_bad_epoch():
    """The rule is relative (``value < best * (1 - threshold)``): a gain of half the threshold is a stall and keeps
    the old best; one of twice the threshold resets the count. A plain ``value < best`` took every gain."""
    p = Plateau(1e-3, 1e-5, patience=2, threshold=0.01)
    p.step(1.0)
    p.step(1.0 * (1 - 0.005))
    assert (p.best, p.bad_epochs) == (1.0, 1)
    p.step(1.0 * (1 - 0.005))
    assert (p.best, p.bad_epochs, p.lr) == (1.0, 2, 1e-3)
    p.step(1.0 * (1 - 0.0099))  # still under the threshold: the third bad epoch drops the rate
    assert p.lr == pytest.approx(1e-4) and p.bad_epochs == 0 and p.best == 1.0
    p.step(0.999)
    assert p.bad_epochs == 1
    p.step(1.0 * (1 - 0.02))
    assert (p.best, p.bad_epochs) == (0.98, 0) and not p.done


@pytest.fixture(scope="module")
def one_epoch(work, handles_data):
    """A model trained for one epoch on ``handles_data``, with its training state (read only)."""
    out = work / "one-epoch.safetensors"
    train(handles_data, out, {**FAST, "epochs": 1, "hidden": 32, "layers": 2}, progress=False)
    return out


def _edit_state(state: dict, tensors: dict, edit: str) -> None:
    """Edit a training state's JSON ``state`` and ``tensors`` in place, as a hand edit would (see STATE_EDITS)."""
    if edit == "best without its value":
        state["best"] = {}
    elif edit == "a negative epoch":
        state["epoch"] = -5
    elif edit == "a history of numbers":
        state["history"] = [1, 2]
    elif edit == "a rate that is a word":
        state["param_groups"][0]["lr"] = "fast"
    elif edit == "a mean that is a word":
        state["z_standardization"]["mean"] = "x"
    elif edit == "a standardization of length 1":
        state["z_standardization"] = {"mean": [0.0], "std": [1.0]}
    elif edit == "an Adam moment missing":
        del tensors["optim.0.exp_avg"]
    elif edit == "an Adam moment not finite":
        tensors["optim.0.exp_avg"] = np.full_like(tensors["optim.0.exp_avg"], np.nan)
    elif edit == "an Adam tensor of no parameter":
        tensors["optim.x.step"] = tensors["optim.0.step"]
    else:  # "an Adam moment of another shape"
        tensors["optim.0.exp_avg"] = tensors["optim.0.exp_avg"][:1].copy()


#: ``{edit: what the one-line error says after the state's name}``.
STATE_EDITS = {
    "best without its value": "not a readable training state (entry 'best': 'epoch' must be 1 to 1, it is missing)",
    "a negative epoch": "not a readable training state (entry 'epoch' must be at least 1, got -5)",
    "a history of numbers": "not a readable training state (entry 'history' item 0 must be a JSON object, got 1)",
    "a rate that is a word": "not a readable training state (entry 'param_groups' item 0: 'lr' must be a rate in "
                             "(0, 1], got 'fast')",
    "a mean that is a word": "not a readable training state (entry 'z_standardization' must hold lists 'mean' and "
                             "'std' of as many numbers, 'std' above 0, got {'mean': 'x', ",
    "a standardization of length 1": "the training state does not fit this run (its code standardization is of "
                                     "length 1, the data set's code of length 6)",
    "an Adam moment missing": "the training state does not fit this run (optimizer state of parameter 0 holds "
                              "exp_avg_sq, step, expected exp_avg, exp_avg_sq, step)",
    "an Adam moment of another shape": "the training state does not fit this run (optim.0.exp_avg holds float32 of "
                                       "shape (1, 20), expected floats of shape (32, 20))",
    "an Adam moment not finite": "the training state does not fit this run (optim.0.exp_avg holds values that are "
                                 "not finite)",
    "an Adam tensor of no parameter": "the training state does not fit this run (optim.x.step names no parameter's "
                                      "state (optim.<parameter number>.<entry>))",
}


@pytest.mark.parametrize("edit", list(STATE_EDITS))
def test_a_hand_edited_training_state_is_refused_naming_it(one_epoch, handles_data, tmp_path, edit):
    """``train --resume`` with a hand-edited ``MODEL.train-state`` ended in a traceback: ``best: {}`` a KeyError
    after an epoch, ``epoch: -5`` a ValueError, ``history: [1, 2]`` a TypeError once training was over, a missing or
    misshapen Adam moment a KeyError or RuntimeError at the first step, a rate ``"fast"`` a TypeError, a mean
    ``"x"`` a ValueError; and a standardization of length 1 was broadcast over the 18 numbers of the code and
    trained on. Each is refused before any epoch, in one line naming the state file."""
    from safetensors import safe_open
    from safetensors.numpy import load_file, save_file

    from njf.train import state_path

    model = tmp_path / "m.safetensors"
    shutil.copy(one_epoch, model)
    with safe_open(str(state_path(one_epoch)), "np") as f:
        meta = f.metadata()
    tensors, state = load_file(str(state_path(one_epoch))), json.loads(meta["state"])
    _edit_state(state, tensors, edit)
    save_file(tensors, str(state_path(model)), metadata={**meta, "state": json.dumps(state)})
    with pytest.raises(NJFError) as err:
        train(handles_data, model, {"epochs": 2}, resume=True, progress=False)
    assert str(err.value).startswith(f"{state_path(model)}: {STATE_EDITS[edit]}") and "\n" not in str(err.value)
    assert model.read_bytes() == one_epoch.read_bytes()


def test_a_validation_split_of_every_sample_is_named_as_the_cause(work, pose_data):
    """``--val 0.99`` on a small set said "no training samples (the dataset holds 6; the generator dropped 2 of
    its draws ...)", blaming the drops."""
    finished = len(Dataset(pose_data).indices())
    with pytest.raises(NJFError, match=rf"^{re.escape(str(pose_data))}: no training samples: --val 0.99 puts all "
                                       rf"{finished} finished samples in the validation split; give a smaller --val(; the "
                                       r"generator dropped \d+ of its draws: see its samples/\*\.dropped\.json)?$"):
        train(pose_data, work / "none.safetensors", {**FAST, "val": 0.99}, progress=False)
    assert not (work / "none.safetensors").exists()


def test_cosine_schedule_sets_each_epochs_rate_in_the_optimizer(work, pose_data):
    opts = TrainOptions(epochs=4, lr=1e-3, min_lr=1e-5, schedule="cosine")
    assert [opts.cosine_rate(e) for e in (0, 2, 4)] == pytest.approx([1e-3, 0.5 * (1e-3 + 1e-5), 1e-5])
    res = train(pose_data, work / "cosine.safetensors", {**FAST, "epochs": 4, "min_lr": 1e-5, "patience": 0,
                                                          "schedule": "cosine"}, progress=False)
    # patience 0 would drop the plateau's rate at the first stall; the cosine rule ignores it
    assert [h["lr"] for h in res.history] == pytest.approx([opts.cosine_rate(e) for e in range(4)])
    info = read_state(state_path(res.path))[0]
    assert [g["lr"] for g in info["param_groups"]] == pytest.approx([opts.cosine_rate(3)])
    assert res.stopped == "epochs"
    with pytest.raises(OptionsError, match="the cosine schedule sets every epoch's rate itself"):
        train(pose_data, res.path, {"epochs": 5}, resume=True, progress=False, set_lr=1e-4)


def test_bf16_training_steps_learn_and_leave_a_float32_model(work, pose_data, monkeypatch):
    """bf16 hidden products in the training steps only: the loss falls about as in float32, the weights are
    float32 and close to float32 training's, and validation (the recorded numbers) runs in float32."""
    # Where the CPU lacks bf16 instructions torch emulates them: the same numbers, slower. The test runs
    # either way; only the product refuses emulated bf16 (checked at the end).
    monkeypatch.setattr("njf.train.native_bf16", lambda device: True)
    opts = {**FAST, "epochs": 6, "lr": 3e-3}
    a = train(pose_data, work / "fp32.safetensors", opts, progress=False)
    b = train(pose_data, work / "bf16.safetensors", {**opts, "precision": "bfloat16"}, progress=False)
    la, lb = ([h["train_loss"] for h in r.history] for r in (a, b))
    assert lb[-1] < 0.7 * lb[0] and lb[-1] == pytest.approx(la[-1], rel=0.05)
    assert la != lb  # the steps did run in another precision
    assert b.model.net.autocast_dtype is None
    for k, v in b.model.state_dict().items():
        assert v.dtype == torch.float32
        np.testing.assert_allclose(v.numpy(), a.model.state_dict()[k].numpy(), atol=0.02, err_msg=k)
    metrics = evaluate(b.path, pose_data, split="val", progress=False)
    assert metrics["L2-V"] == pytest.approx(b.description["metrics"]["L2-V"], rel=1e-6)
    resumed = train(pose_data, work / "bf16.safetensors", {"epochs": 7, "precision": "float32"}, resume=True,
                    progress=False)
    assert resumed.description["training"]["options"]["precision"] == "float32"
    monkeypatch.setattr("njf.train.native_bf16", lambda device: False)
    with pytest.raises(NJFError, match="--precision bfloat16: this CPU has no native bf16"):
        train(pose_data, work / "nobf16.safetensors", {**opts, "precision": "bfloat16"}, progress=False)


def test_compiled_training_steps_equal_eager_ones(work, pose_data, monkeypatch):
    """torch.compile'd steps compute the same function: the compiled network's output and gradients equal the
    eager ones to float32 reassociation, and whole runs stay together (Adam amplifies the last digits a little);
    validation runs eager (the network's own forward is back after the epochs)."""
    from torch._dynamo.utils import counters

    try:
        torch.compile(torch.relu, dynamic=False)(torch.ones(2))
    except Exception as e:  # noqa: BLE001 - no C++ compiler, or no Inductor
        pytest.skip(f"torch.compile does not work here ({type(e).__name__})")
    torch.manual_seed(0)
    net = JacobianMLP(7, 3, hidden=32, n_layers=4)
    for p in net.parameters():
        p.data.normal_(0, 0.3)
    z, feats = torch.randn(4, 3), torch.randn(50, 7)
    grads = []
    for fn in (net.forward, torch.compile(net.forward, dynamic=False)):
        net.zero_grad()
        out = fn(z, feats)
        out.square().sum().backward()
        grads.append([out.detach()] + [p.grad.clone() for p in net.parameters()])
    for e, c in zip(*grads):
        torch.testing.assert_close(c, e, rtol=1e-5, atol=1e-5)
    opts = {**FAST, "epochs": 3, "lr": 3e-3}
    a = train(pose_data, work / "eager.safetensors", opts, progress=False)
    graphs = counters["stats"]["unique_graphs"]
    b = train(pose_data, work / "compiled.safetensors", {**opts, "compile": True}, progress=False)
    assert counters["stats"]["unique_graphs"] > graphs  # the steps did run compiled
    la, lb = ([h["train_loss"] for h in r.history] for r in (a, b))
    assert lb == pytest.approx(la, rel=5e-3) and lb[-1] < 0.95 * lb[0]
    for k, v in b.model.state_dict().items():  # per tensor: a single weight may drift more (one was 0.0145 off)
        w = a.model.state_dict()[k].numpy()
        assert np.linalg.norm(v.numpy() - w) <= 1e-2 * max(np.linalg.norm(w), 1.0), k
    assert "forward" not in vars(b.model.net)
    assert b.description["training"]["options"]["compile"] is True
    run_cli(add_train_parser, ["train", "--data", str(pose_data), "--out", str(b.path), "--resume", "--epochs", "4",
                               "--no-compile"])
    assert read_description(b.path)["training"]["options"]["compile"] is False
    run_cli(add_train_parser, ["train", "--data", str(pose_data), "--out", str(b.path), "--resume", "--epochs", "5",
                               "--compile"])
    assert read_description(b.path)["training"]["options"]["compile"] is True

    def broken(fn, **kwargs):
        def call(*args, **kw):
            raise RuntimeError("Compiler: cc not found")
        return call

    monkeypatch.setattr("njf.train.torch.compile", broken)
    with pytest.raises(NJFError, match=r"--compile: torch.compile failed here \(Compiler: cc not found\); "
                                       r"train without --compile"):
        train(pose_data, work / "nocc.safetensors", {**opts, "compile": True}, progress=False)


def test_options_are_typed():
    with pytest.raises(OptionsError, match="unknown option.*'epoch'"):
        train("nowhere", "x.safetensors", {"epoch": 3})
    with pytest.raises(OptionsError, match="'arch' must be one of njf, global-mlp"):
        TrainOptions(arch="gcn")
    with pytest.raises(OptionsError, match="'schedule' must be one of plateau, cosine"):
        TrainOptions(schedule="step")
    with pytest.raises(OptionsError, match=r"'precision' must be one of float32, bfloat16 \(bfloat16 only for the njf"):
        TrainOptions(arch="global-mlp", precision="bfloat16")
    with pytest.raises(OptionsError, match=r"'compile' must be a bool, and false unless arch is 'njf' \(only the njf network is compiled\)"):
        TrainOptions(arch="global-mlp", compile=True)
    with pytest.raises(OptionsError, match=r"'lr' must be in \(0, 1\], got inf"):
        TrainOptions(lr=math.inf)
    # `train --lr 1e-8` said only "--min-lr must be in (0, lr], got 0.0001", an option the user had not typed
    with pytest.raises(OptionsError, match=r"'min_lr' must be in \(0, lr\], lr being 1e-08: a --lr below the "
                                           r"--min-lr needs a --min-lr at most as small, got 0.0001$"):
        TrainOptions(lr=1e-8)
    with pytest.raises(OptionsError, match=r"'min_lr' must be in \(0, lr\], lr being 0.001, got 0.0$"):
        TrainOptions(min_lr=0.0)  # the hint is for a lowered --lr only
    # 1e300 was torch's overflow traceback, -1 numpy's "expected non-negative integer"
    with pytest.raises(OptionsError, match=r"'lr' must be in \(0, 1\], got 1e\+300"):
        TrainOptions(lr=1e300)
    for seed in (-1, 2**64):
        with pytest.raises(OptionsError, match=rf"'seed' must be an integer from 0 to 2\*\*64 - 1 .*, got {seed}"):
            TrainOptions(seed=seed)


def test_a_diverging_run_stops_at_the_first_non_finite_step(work, handles_data, monkeypatch):
    """Not at the end of an epoch of NaN steps: the first step with a non-finite loss ends the run.

    The rates that diverge for real on these tiny sets (1e30) are out of --lr's range, so the loss of the
    third step is made NaN here, as an overflowing network's would be."""
    from njf import train as train_module

    step, calls = train_module._Run._step, []

    def diverging(self, *args):
        loss, parts = step(self, *args)
        calls.append(1)
        return (loss * float("nan"), parts) if len(calls) == 3 else (loss, parts)

    monkeypatch.setattr(train_module._Run, "_step", diverging)
    with pytest.raises(NJFError, match=r"training diverged \(loss nan after 6 of this process's (\d+) "
                                       r"samples of epoch 1\); try a lower --lr") as e:
        train(handles_data, work / "diverged.safetensors", {**FAST, "batch": 2}, progress=False)
    assert len(calls) == 3 and 6 < int(re.search(r"after 6 of this process's (\d+)", str(e.value))[1])
    assert not (work / "diverged.safetensors").exists()


def test_global_mlp_trains_and_refuses_another_triangulation(work, handles_data, other_sphere):
    res = train(handles_data, work / "global.safetensors", {**FAST, "arch": "global-mlp", "lr": 3e-3},
                progress=False)
    assert res.description["arch"] == "global-mlp"
    assert res.history[-1]["train_loss"] < res.history[0]["train_loss"]
    assert res.description["metrics"]["hz"] > 0
    with pytest.raises(ModelFileError, match="global-MLP baseline applies only to the one triangulation"):
        evaluate(res.path, handles_data, other_sphere)
    with pytest.raises(ModelFileError, match="global-MLP baseline"):
        predict(res.path, other_sphere, work / "no.obj")
    with pytest.raises(NJFError, match="cannot be applied to another triangulation"):
        train(handles_data, work / "global2.safetensors", {**FAST, "arch": "global-mlp"}, apply_mesh=other_sphere)


def test_training_on_another_triangulation_transfers_targets_and_regions(work, handles_data, other_sphere):
    """--mesh: the global MLP learns the transferred ground truth on the finer sphere; its file describes that
    mesh, its regions are the transferred ones, its recorded numbers are eval --mesh's, and --resume checks it."""
    out = work / "global-fine.safetensors"
    res = train(handles_data, out, {**FAST, "arch": "global-mlp", "lr": 3e-3}, progress=False, mesh=other_sphere)
    V, F = load_mesh(other_sphere)
    _, desc, extras = load_model(out)
    assert desc["n_faces"] == len(F) == 1280 and desc["mesh_hash"] == mesh_hash(V, F)
    assert np.array_equal(extras["source_vertices"], V)
    dataset = Dataset(handles_data)
    regions = {h["name"]: np.asarray(h["region"]) for h in dataset.z_spec["handles"]}
    moved = SurfaceTransfer.build(*dataset.source(), V).regions(regions)
    for name in HANDLES:
        assert np.array_equal(extras[f"region.{name}"], moved[name]) and len(moved[name]) > len(regions[name])
    ev = evaluate(out, handles_data, other_sphere, split="val")
    m = res.description["metrics"]
    assert m["faces"] == 1280 and m["L2-V"] == pytest.approx(ev["L2-V"], rel=1e-6) and m["L2-V"] < 0.5 * ev[
        "no_deformation"]["L2-V"]
    assert res.history[-1]["train_loss"] < res.history[0]["train_loss"]
    with pytest.raises(NJFError, match="another mesh"):
        train(handles_data, out, {"epochs": 4}, resume=True, progress=False)  # the source, not the fine sphere
    assert train(handles_data, out, {"epochs": 4}, resume=True, progress=False, mesh=other_sphere).history[-1][
        "epoch"] == 4


def _worker(rank, port, data, out, opts, cache):
    os.environ.update(WORLD_SIZE="2", RANK=str(rank), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port), NJF_CACHE_DIR=cache)
    torch.set_num_threads(1)
    train(data, out, opts, progress=False)


def test_two_process_gloo_training_equals_one_process(work, pose_data):
    """torchrun-style DDP on CPU: each process takes half of every global batch, so the run follows the
    one-process run (to rounding, which Adam amplifies on near-zero gradients)."""
    opts = {**FAST, "epochs": 1, "val": 0.0}
    single = train(pose_data, work / "single.safetensors", opts, progress=False)  # 12 samples, batches of 4
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_worker, args=(r, port, pose_data, work / "ddp.safetensors", opts,
                                               os.environ["NJF_CACHE_DIR"])) for r in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
        assert p.exitcode == 0
    ddp, desc, _ = load_model(work / "ddp.safetensors")
    assert desc["training"]["world_size"] == 2
    assert desc["training"]["history"][0]["train_loss"] == pytest.approx(single.history[0]["train_loss"], rel=1e-3)
    for k, v in single.model.state_dict().items():
        assert ddp.state_dict()[k].shape == v.shape, k


def test_shards_split_every_global_batch():
    """Batch k of each of the W processes together are the one-process batch k (W * B/W samples)."""
    order = np.random.default_rng(0).permutation(24)
    world, per = 3, 2
    shards = [shard(order, r, world) for r in range(world)]
    for k in range(0, 8, per):
        together = np.concatenate([sh[k:k + per] for sh in shards])
        assert sorted(together) == sorted(order[k * world:(k + per) * world])
    assert [len(shard(np.arange(5), r, 2)) for r in range(2)] == [3, 3]  # padded like DistributedSampler


# ---------------------------------------------------------------------------
# Evaluation


def _area_normals(X, F):
    return np.cross(X[F[:, 1]] - X[F[:, 0]], X[F[:, 2]] - X[F[:, 0]])


def _frame_jacobians(V, F, X):
    """Jacobians (m, 3, 2) from their definition: deformed edges = J · (edges in an orthonormal face frame)."""
    e1, e2 = V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]
    b1 = e1 / np.linalg.norm(e1, axis=1, keepdims=True)
    n = _area_normals(V, F)
    b2 = np.cross(n / np.linalg.norm(n, axis=1, keepdims=True), b1)
    E = np.stack([np.stack([(e * b1).sum(1), (e * b2).sum(1)], 1) for e in (e1, e2)], axis=2)  # (m, 2, 2)
    D = np.stack([X[F[:, 1]] - X[F[:, 0]], X[F[:, 2]] - X[F[:, 0]]], axis=2)  # (m, 3, 2)
    return D @ np.linalg.inv(E)


def _definitions(V, F, X, X_gt):
    """Table 1-2 numbers of one map straight from their definitions (njf.metrics's docstring)."""
    area = 0.5 * np.linalg.norm(_area_normals(V, F), axis=1)
    masses = np.zeros(len(V))  # lumped: a third of each adjacent triangle's area
    np.add.at(masses, F.reshape(-1), np.repeat(area / 3, 3))
    A, B = (Y - masses @ Y / masses.sum() for Y in (X, X_gt))
    J, J_gt = _frame_jacobians(V, F, X), _frame_jacobians(V, F, X_gt)
    n, n_gt = (N / np.linalg.norm(N, axis=1, keepdims=True) for N in (_area_normals(X, F), _area_normals(X_gt, F)))
    s = np.linalg.svd(J, compute_uv=False)
    return {"L2-V": 100 * np.linalg.norm(A - B, axis=1).mean() / np.linalg.norm(B, axis=1).max(),
            "L2-J": 10 * (area * np.linalg.norm((J - J_gt).reshape(len(F), -1), axis=1)).sum() / area.sum(),
            "L2-N": np.degrees((area * np.arccos(np.clip((n * n_gt).sum(1), -1, 1))).sum() / area.sum()),
            "distortion_gt10": int((np.maximum(s[:, 0], 1 / s[:, 1]) > 10).sum())}


def test_eval_numbers_equal_the_definitions(trained, handles_data):
    res = evaluate(trained.path, handles_data, split="val")
    assert res["samples"] == 6
    for key in ("L2-V", "L2-J", "L2-N"):
        assert res[key] == pytest.approx(np.mean([p[key] for p in res["per_sample"]]))
    model, desc, _ = load_model(trained.path)
    ds = Dataset(handles_data)
    V, F = ds.source()
    got = res["per_sample"][0]
    sample = ds.sample(got["index"])
    mesh = prepare_for(desc, V, F)
    with torch.no_grad():
        X = model(mesh, torch.as_tensor(sample["z"], dtype=torch.float32)[None])[0][0].double().numpy()
    want = _definitions(V, F, X, sample["X"])
    for key in ("L2-V", "L2-J", "L2-N"):  # the live path and the model agree to float32 rounding
        assert got[key] == pytest.approx(want[key], rel=1e-4, abs=1e-5), key
    assert got["distortion_gt10"] == want["distortion_gt10"]
    assert got["flips"] == inverted_3d(F, X, V).sum()
    assert got["flips_pct"] == pytest.approx(100 * got["flips"] / len(F))
    rest = [_definitions(V, F, V, ds.sample(p["index"])["X"]) for p in res["per_sample"]]
    for key in ("L2-V", "L2-J", "L2-N"):
        assert res["no_deformation"][key] == pytest.approx(np.mean([r[key] for r in rest]), rel=1e-9), key


def test_eval_json_has_the_required_keys(trained, handles_data):
    out = json.loads(run_cli(add_eval_parsers, ["eval", "--model", str(trained.path), "--data",
                                                str(handles_data), "--json"]))
    assert set(out) >= {"L2-V", "L2-J", "L2-N", "flips_avg", "flips_pct", "distortion_gt10_avg", "hz"}
    assert set(out["no_deformation"]) >= {"L2-V", "L2-J", "L2-N", "flips_avg"}
    assert out["samples"] == 24 and out["hz"] > 0
    text = run_cli(add_eval_parsers, ["eval", "--model", str(trained.path), "--data", str(handles_data)])
    assert "no deformation" in text and "Hz" in text


def test_eval_table_keeps_every_column_apart():
    """A UV model's table printed `distortion_gt10_avgdistortion_gt10_median`: the columns were 21 wide."""
    from njf.evaluate import _table

    keys = ("L2-V", "L2-J", "flips_avg", "flips_pct", "distortion_gt10_avg", "distortion_gt10_median")
    numbers = {k: 1234.5678 + i for i, k in enumerate(keys)}
    results = {**numbers, "samples": 2, "split": "all", "mesh": None, "faces": 600.0, "hz": 99.0,
               "ms_per_frame": 10.1, "no_deformation": numbers}
    header, model, _ = _table(results).splitlines()[1:4]
    assert header.split() == list(keys) and model.split()[1:] == [f"{numbers[k]:.4g}" for k in keys]
    for k in keys:  # each number ends where its header does, at least two spaces after the column before
        end = header.index(k) + len(k)
        assert model[:end].endswith(f"{numbers[k]:.4g}") and header[header.index(k) - 2:header.index(k)] == "  "


def test_eval_on_another_triangulation(trained, handles_data, other_sphere):
    res = evaluate(trained.path, handles_data, other_sphere)
    assert res["faces"] == 1280 and res["L2-V"] < res["no_deformation"]["L2-V"]
    V, F = sphere(2)
    far = other_sphere.parent / "far.obj"
    save_mesh(far, V * 1.5, F)
    with pytest.raises(NJFError, match="not a triangulation of the training surface"):
        evaluate(trained.path, handles_data, far)


def test_surface_transfer_interpolates_and_moves_regions():
    V, F = sphere(2)
    W, _ = sphere(3)
    t = SurfaceTransfer.build(V, F, W)
    np.testing.assert_allclose(t.values(V), W, atol=0.02)  # the closest points on the coarse sphere
    np.testing.assert_allclose(t.values(2 * V + 1), 2 * t.values(V) + 1, atol=1e-12)  # affine data exactly
    moved = t.regions({"cap": np.flatnonzero(V[:, 0] > 0.3)})["cap"]
    assert (W[moved, 0] > 0.25).all() and len(moved) > 4 * (V[:, 0] > 0.3).sum() * 0.7


def test_another_surface_is_refused_from_a_sample_of_its_vertices(monkeypatch):
    """A far mesh is refused after projecting an evenly spaced sample, not all its vertices (slow when far);
    a mesh of the surface is projected whole, and an outlier the sample misses is still found."""
    V, F = sphere(1)
    W, _ = sphere(5)  # 10,242 vertices
    queried = []
    build = SurfaceTransfer.build.__func__
    monkeypatch.setattr(SurfaceTransfer, "build", classmethod(lambda cls, A, B, P: queried.append(len(P))
                                                               or build(cls, A, B, P)))
    with pytest.raises(NJFError, match="not a triangulation"):
        transfer_to(V, F, 1.5 * W, "far")
    assert queried == [2048]
    queried.clear()
    assert len(transfer_to(V, F, W, "near").distance) == len(W) and queried == [2048, len(W)]
    W[1] *= 1.5  # not in the sample (every ~5th vertex): the whole projection refuses it
    with pytest.raises(NJFError, match="not a triangulation"):
        transfer_to(V, F, W, "outlier")


# ---------------------------------------------------------------------------
# Prediction


def test_codes_from_named_handles_and_pose():
    spec = {"kind": "handles", "handles": [{"name": "left", "rest": [0, 0, 0]}, {"name": "right", "rest": [1, 0, 0]}]}
    np.testing.assert_array_equal(code_from(spec, 6), [0, 0, 0, 1, 0, 0])
    np.testing.assert_array_equal(code_from(spec, 6, handles={"right": [1, 2, 3]}), [0, 0, 0, 1, 2, 3])
    with pytest.raises(NJFError, match=r"--handles: unknown handle\(s\) 'nose'; valid handles are left, right"):
        code_from(spec, 6, handles={"nose": [0, 0, 0]})
    with pytest.raises(NJFError, match="must be a list of 3 numbers"):
        code_from(spec, 6, handles={"left": [0, 0]})
    with pytest.raises(NJFError) as err:  # generate's vertex lists given to predict: the message printed all 400
        code_from(spec, 6, handles={"left": list(range(400))})
    assert str(err.value).endswith("got [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, ...]")
    with pytest.raises(NJFError, match="use --handles or --z"):
        code_from(spec, 6, pose={"bend": 1})
    with pytest.raises(NJFError, match="--z must be a list of 6 numbers"):
        code_from(spec, 6, z=[1, 2])
    with pytest.raises(NJFError, match="give one of"):
        code_from(spec, 6, z=[0] * 6, handles={})
    pose = {"kind": "pose", "parameters": POSE}
    np.testing.assert_array_equal(code_from(pose, 2, pose={"bend": 0.3}), [0.3, 0.1])
    with pytest.raises(NJFError, match="valid pose parameters are bend, twist"):
        code_from(pose, 2, pose={"bent": 0.3})
    with pytest.raises(NJFError, match="must be a number"):
        code_from(pose, 2, pose={"bend": "a lot"})
    with pytest.raises(NJFError, match=r"^--pose 'bend' must be a number of magnitude at most 3.4e\+38, got \[0.3\]$"):
        code_from(pose, 2, pose={"bend": [0.3]})  # was taken as 0.3, where --handles refuses a nested list
    with pytest.raises(NJFError, match=r"must be a number of magnitude at most 3.4e\+38, got 1000"):  # beyond any float
        code_from(pose, 2, pose={"bend": 10**400})
    with pytest.raises(NJFError, match="of magnitude at most 3.4e"):  # beyond float32: the model's precision
        code_from(spec, 6, handles={"left": [0, 1e39, 0]})


def test_codes_outside_the_training_range_are_named():
    pose = {"z": {"kind": "pose", "parameters": POSE}}
    assert outside_training(pose, {}, [POSE[0]["max"], POSE[1]["min"]]) == []  # the range's ends are inside
    lines = outside_training(pose, {}, [POSE[0]["max"] + 0.01, 0.1])
    assert len(lines) == 1 and lines[0].startswith(f"pose 'bend' = {POSE[0]['max'] + 0.01:.4g} is outside")
    V = np.array([[0.0, 0, 0], [3, 0, 0], [0, 4, 0]])  # bounding-box diagonal 5
    handles = {"z": {"kind": "handles", "handles": [{"name": "a", "rest": [0, 0, 0]}, {"name": "b", "rest": [3, 0, 0]}]},
               "training": {"dataset": {"kind": "arap", "params": {"max_displacement": 0.2}}}}
    extras = {"source_vertices": V}
    assert handle_reach(handles, extras) == pytest.approx(1.0)
    assert outside_training(handles, extras, [0.6, 0.8, 0, 3, 0, 0]) == []  # moved exactly the reach
    assert outside_training(handles, extras, [0, 0, 0, 3, 0, 1.5]) == [
        "handle 'b' moved 1.5, 150% of the farthest move it was trained on (1)"]
    # no range recorded: nothing to say
    assert handle_reach({**handles, "training": {}}, extras) is None and handle_reach(handles, {}) is None
    assert outside_training({**handles, "training": {}}, extras, [9] * 6) == []


def test_predict_handles_places_regions_on_their_targets(trained, work, handles_data):
    desc = read_description(trained.path)
    rest = {h["name"]: np.array(h["rest"]) for h in desc["z"]["handles"]}
    target = (rest["right"] + [0.1, 0.05, 0.0]).tolist()
    arg = work / "handles.json"
    arg.write_text(json.dumps({"right": target}))
    out = work / "pred.obj"
    run_cli(add_eval_parsers, ["predict", "--model", str(trained.path), "--mesh", str(handles_data / "source.obj"),
                               "--handles", str(arg), "--out", str(out)])
    X, F = load_mesh(out)
    V, F0 = load_mesh(handles_data / "source.obj")
    np.testing.assert_array_equal(F, F0)
    _, _, extras = load_model(trained.path)
    right, left = extras["region.right"], extras["region.left"]
    moved = (X[right] - V[right]).mean(0)
    assert np.linalg.norm(moved - (np.array(target) - rest["right"])) < 0.04
    assert np.linalg.norm((X[left] - V[left]).mean(0)) < 0.04
    with pytest.raises(NJFError, match="valid handles are left, right"):
        predict(trained.path, handles_data / "source.obj", out, handles={"head": [0, 0, 0]})
    with pytest.raises(NJFError, match="neither a JSON file nor valid JSON"):
        run_cli(add_eval_parsers, ["predict", "--model", str(trained.path), "--mesh",
                                   str(handles_data / "source.obj"), "--handles", "{right:", "--out", str(out)])


def test_predict_on_another_triangulation_transfers_regions(trained, other_sphere, work):
    model, desc, extras = load_model(trained.path)
    V, F = load_mesh(other_sphere)
    mesh = prepare_for(desc, V, F)
    regions = regions_on(desc, extras, mesh.V, mesh.hash, "sphere3", "m.safetensors")
    assert (V[regions["right"], 0] > 0.28).all() and (V[regions["left"], 0] < -0.28).all()
    assert len(regions["right"]) > 2 * len(extras["region.right"])
    X = predict(trained.path, other_sphere, work / "pred3.obj", z=np.concatenate(
        [np.array(h["rest"]) for h in desc["z"]["handles"]]).tolist())
    assert np.abs(X - V).mean() < 0.03  # handles at rest: about the rest shape, in place


@pytest.mark.parametrize("kind", ["handles", "pose"])
def test_place_fits_handle_regions_or_keeps_the_centroid(kind):
    """A translated sphere, centered as the solve returns it, goes back to where its handles say."""
    V, F = two_spheres(1)  # two components: placement is per component
    mesh = prepare(V, F, FeatureOptions(wks_dim=0), cache_dir=False)
    d = np.array([0.1, -0.2, 0.3])
    centered = (V + d) - np.array([mesh.ops.masses @ (V + d)]) / mesh.ops.masses.sum()
    if kind == "pose":
        np.testing.assert_allclose(place(centered, mesh, {"kind": "pose"}, np.zeros(2), {}), V, atol=1e-12)
        return
    regions = {"a": np.flatnonzero(V[:, 0] < -0.5), "b": np.flatnonzero(V[:, 0] > 0.5)}
    rests = [V[r].mean(0) for r in regions.values()]
    spec = {"kind": "handles", "handles": [{"name": n, "rest": r.tolist()} for n, r in zip(regions, rests)]}
    X = place(centered, mesh, spec, np.concatenate([r + d for r in rests]), regions)
    np.testing.assert_allclose(X, V + d, atol=1e-12)


def test_place_is_the_mass_weighted_fit_per_component():
    """Three components of unequal, jittered spheres (uneven lumped masses), one with two handles moved apart, one
    with one, one with none: each component's shift is the mass-weighted mean of ``goal - X`` over its handle
    vertices (all its vertices where it has none), not one global shift, an unweighted mean or 0/0."""
    rng = np.random.default_rng(3)
    parts = []
    for k, (radius, x) in enumerate(((0.3, -0.8), (0.2, 0.0), (0.25, 0.8))):
        Vk, Fk = sphere(1, radius=radius)
        Vk = Vk * [1.0, 0.7, 1.3] + 0.03 * rng.standard_normal(Vk.shape) + [x, 0.1 * k, 0.0]
        parts.append((Vk, Fk))
    sizes = [len(Vk) for Vk, _ in parts]
    starts = np.cumsum([0, *sizes[:-1]])
    V = np.concatenate([Vk for Vk, _ in parts])
    F = np.concatenate([Fk + s for (_, Fk), s in zip(parts, starts)])
    comp = np.repeat(np.arange(3), sizes)  # component k is the k-th sphere
    mesh = prepare(V, F, FeatureOptions(wks_dim=0), cache_dir=False)
    m = mesh.ops.masses
    assert mesh.ops.n_components == 3 and m.std() / m.mean() > 0.1  # masses vary: weighting matters
    np.testing.assert_array_equal(mesh.ops.components[starts], [0, 1, 2])
    # A prediction centred per component (lumped-mass mean zero), as the Poisson solve returns it.
    P = V + 0.05 * rng.standard_normal(V.shape)
    X = P.copy()
    for c in range(3):
        X[comp == c] -= m[comp == c] @ P[comp == c] / m[comp == c].sum()
    regions = {"a": np.flatnonzero((comp == 0) & (V[:, 0] < -0.9)),  # two ends of the first component
               "b": np.flatnonzero((comp == 0) & (V[:, 0] > -0.7)),
               "c": np.flatnonzero((comp == 1) & (V[:, 1] > 0.15))}  # one handle on the second; none on the third
    assert all(len(r) >= 3 for r in regions.values())
    rest = {n: V[r].mean(0) for n, r in regions.items()}
    offset = {"a": np.array([0.4, 0.0, -0.1]), "b": np.array([-0.2, 0.3, 0.0]), "c": np.array([0.0, -0.5, 0.2])}
    spec = {"kind": "handles", "handles": [{"name": n, "rest": rest[n].tolist()} for n in regions]}
    out = place(X, mesh, spec, np.concatenate([rest[n] + offset[n] for n in regions]), regions)
    goal, use = V.copy(), np.zeros(len(V), dtype=bool)
    for n, r in regions.items():
        goal[r] += offset[n]
        use[r] = True
    use[comp == 2] = True  # no handle: the whole component, so its mass centroid is the source's
    want = X.copy()
    for c in range(3):
        sel = use & (comp == c)
        want[comp == c] += m[sel] @ (goal - X)[sel] / m[sel].sum()
    np.testing.assert_allclose(out, want, atol=1e-12)
    third = comp == 2
    np.testing.assert_allclose(m[third] @ out[third] / m[third].sum(), m[third] @ V[third] / m[third].sum(),
                               atol=1e-12)
    assert all(np.ptp((out - X)[comp == c], axis=0).max() < 1e-12 for c in range(3))  # one shift each


def test_pose_model_predicts_from_named_parameters(work, pose_data):
    res = train(pose_data, work / "pose.safetensors", {**FAST, "epochs": 1}, progress=False)
    assert res.description["z"]["kind"] == "pose"
    out = work / "pose.obj"
    common = ["predict", "--model", str(res.path), "--mesh", str(pose_data / "source.obj"), "--out", str(out)]
    run_cli(add_eval_parsers, [*common, "--pose", '{"bend": 0.5}'])
    X = predict(res.path, pose_data / "source.obj", out, pose={"bend": 0.5})
    np.testing.assert_allclose(load_mesh(out)[0], X, atol=1e-6)
    run_cli(add_eval_parsers, [*common, "--z", "[0.5, 0.1]"])  # the same code, raw
    np.testing.assert_allclose(load_mesh(out)[0], X, atol=1e-6)
    with pytest.raises(NJFError, match="valid pose parameters are bend, twist"):
        predict(res.path, pose_data / "source.obj", out, pose={"roll": 0.5})
    with pytest.raises(NJFError, match="use --pose or --z"):
        predict(res.path, pose_data / "source.obj", out, handles={"left": [0, 0, 0]})
    # Joint angles mean nothing on another shape: refused like a handle model (before any preprocessing).
    V, F = load_mesh(pose_data / "source.obj")
    save_mesh(work / "elsewhere.obj", V * [1.5, 1, 1], F)
    with pytest.raises(NJFError, match="elsewhere.obj: not a triangulation of the training surface"):
        predict(res.path, work / "elsewhere.obj", work / "no.obj", pose={"bend": 0.5})
    assert not (work / "no.obj").exists()


def test_regions_on_returns_the_regions_in_code_order(trained, other_sphere):
    """A model file stores its arrays sorted by name; the regions come back in ``z`` order all the same, on the
    training mesh and carried over to another one. The render's ARAP ground truth, which pairs regions with the
    code's rest positions by order, moved one handle's region by another's offset when the names were not sorted."""
    _, desc, extras = load_model(trained.path)
    assert [h["name"] for h in desc["z"]["handles"]] == ["left", "right"] and list(extras).index("region.left") < \
        list(extras).index("region.right")
    swapped = {**desc, "z": {**desc["z"], "handles": desc["z"]["handles"][::-1]}}  # z order right, left
    V, F = load_mesh(other_sphere)
    for mesh_V, hash_ in ((extras["source_vertices"], desc["mesh_hash"]), (V, mesh_hash(V, F))):
        for d, names in ((desc, ["left", "right"]), (swapped, ["right", "left"])):
            regions = regions_on(d, extras, mesh_V, hash_, "sphere", "m.safetensors")
            assert list(regions) == names
    same = regions_on(swapped, extras, extras["source_vertices"], desc["mesh_hash"], "sphere", "m.safetensors")
    np.testing.assert_array_equal(same["right"], extras["region.right"])


def test_a_mesh_without_a_vertex_of_some_handle_is_refused(trained, other_sphere, work, handles_data):
    """Half of the training surface lies on it, so it passed the closest-point check, but the right handle's
    region carried over empty: predict wrote a mesh that ignored that handle's move, without a word."""
    V, F = load_mesh(other_sphere)
    keep = F[(V[F, 0] < 0.1).all(axis=1)]
    used = np.unique(keep)
    half = work / "half.obj"
    save_mesh(half, V[used], np.searchsorted(used, keep))
    _, desc, extras = load_model(trained.path)
    with pytest.raises(NJFError, match=r"half\.obj: handle 'right' gets no vertex of this mesh \(it has \d+ on the "
                                       "training mesh\\): this mesh covers too little of the training surface"):
        predict(trained.path, half, work / "half-pred.obj", handles={"right": desc["z"]["handles"][1]["rest"]})
    assert not (work / "half-pred.obj").exists()
    # train --mesh on it says so before reading a sample (it ended at the first model's save, blaming the model file)
    with pytest.raises(NJFError, match=r"^--mesh .*half\.obj: handle 'right' gets no vertex of this mesh"):
        train(handles_data, work / "half.safetensors", {**FAST, "epochs": 1}, progress=False, mesh=half)
    assert not (work / "half.safetensors").exists()

# ---------------------------------------------------------------------------
# The training loop's numbers: the recorded epoch losses, the validation loss driving the best model and the
# plateau rule, the time limit's look-ahead, the code standardization's statistics, the epoch orders and the
# --init mesh check (each pinned after a mutation of the loop that the tests above let pass).


@pytest.fixture(scope="module")
def still(work, handles_data):
    """One epoch at a rate of 1e-12: the weights stay the untrained model's, whose prediction is the identity."""
    return train(handles_data, work / "still.safetensors", {**FAST, "epochs": 1, "lr": 1e-12, "min_lr": 1e-12},
                 progress=False)


def _identity_terms(V, F, X_gt):
    """Eq. (7) and (8) of the identity map against ``X_gt``, from their definitions (lumped masses, face areas)."""
    area = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    masses = np.zeros(len(V))
    np.add.at(masses, F.reshape(-1), np.repeat(area / 3, 3))
    A, B = (Y - masses @ Y / masses.sum() for Y in (V, X_gt))
    vertex = (masses * ((A - B) ** 2).sum(1)).sum()
    jac = (area * ((_frame_jacobians(V, F, V) - _frame_jacobians(V, F, X_gt)) ** 2).sum((1, 2))).sum()
    return vertex, jac


def test_recorded_epoch_losses_are_per_sample_means_of_eq9(still, handles_data):
    """At a negligible rate every step sees the identity map, so the epoch's train loss (batches of 4, 4, 4, 4
    and 2 of the 18 training samples) and the validation loss (batches of 4 and 2 of 6) are the plain means over
    the samples of ``10 l_vertex + l_jacobian`` of the identity, computed here by hand. Weighting each batch's
    mean equally, or summing the losses over a batch, gives other numbers."""
    ds = Dataset(handles_data)
    V, F = load_mesh(handles_data / "source.obj")
    train_idx, val_idx = ds.split(0.25, 0)
    assert (len(train_idx), len(val_idx)) == (18, 6)
    terms = {name: np.array([_identity_terms(V, F, ds.sample(k)["X"]) for k in idx])
             for name, idx in (("train", train_idx), ("val", val_idx))}
    for name in terms:  # the samples differ: a mean over unequal batches weighted per batch would differ
        assert terms[name][:, 0].std() > 0.05 * terms[name][:, 0].mean()
    h = still.history[0]
    vertex, jac = terms["train"].mean(0)
    assert h["train_vertex"] == pytest.approx(vertex, rel=1e-4)
    assert h["train_jacobian"] == pytest.approx(jac, rel=1e-4)
    assert h["train_loss"] == pytest.approx(10 * vertex + jac, rel=1e-4)
    assert h["val_loss"] == pytest.approx((10 * terms["val"][:, 0] + terms["val"][:, 1]).mean(), rel=1e-4)


def test_the_code_standardization_is_the_training_splits_per_entry_statistics(still, handles_data):
    """The recorded mean and std are per code entry over the training split only (population std)."""
    ds = Dataset(handles_data)
    train_idx, _ = ds.split(0.25, 0)
    Z = np.stack([ds.sample(k)["z"] for k in train_idx])
    record = still.description["z_standardization"]
    np.testing.assert_allclose(record["mean"], Z.mean(0), rtol=1e-12)
    np.testing.assert_allclose(record["std"], Z.std(0), rtol=1e-12)
    all_z = np.stack([ds.sample(k)["z"] for k in ds.indices()])
    assert np.abs(all_z.mean(0) - Z.mean(0)).max() > 1e-4  # the validation samples would move it
    norm = Standardization.fit(np.array([[1.0, 10.0], [3.0, 10.0], [5.0, 10.0]]))
    np.testing.assert_allclose(norm.mean, [3.0, 10.0])
    np.testing.assert_allclose(norm.std, [np.sqrt(8 / 3), 1.0])


def _fake_validation(monkeypatch, values):
    """Make ``validate`` return the losses ``values``, one per epoch, from the start of each run."""
    calls = []

    def validate(model, data, procs, batch):
        calls.append(1)
        v = values[len(calls) - 1]
        return {"loss": v, "L2-V": v, "L2-J": v}

    monkeypatch.setattr(train_module, "validate", validate)
    return calls


def test_the_validation_loss_picks_the_best_model_and_drives_the_plateau(work, pose_data, monkeypatch):
    """Validation losses 2, 1, 1.5, 3, 3 with patience 0 (relative threshold 1e-4): the best epoch is 2; the rate
    drops after epochs 3 and 4 (1e-3 -> 1e-4 -> 1e-5), epoch 5 stalls at the minimum and ends the run on a
    plateau. The history records the rate each epoch ran at, Adam runs at the plateau's rate, and the model file
    holds epoch 2's weights (those of a 2-epoch run)."""
    opts = {**FAST, "epochs": 5, "patience": 0, "lr": 1e-3, "min_lr": 1e-5}
    calls = _fake_validation(monkeypatch, [2.0, 1.0, 1.5, 3.0, 3.0])
    res = train(pose_data, work / "plateau.safetensors", opts, progress=False)
    assert len(calls) == 5
    assert [h["val_loss"] for h in res.history] == [2.0, 1.0, 1.5, 3.0, 3.0]
    assert [h["lr"] for h in res.history] == pytest.approx([1e-3, 1e-3, 1e-3, 1e-4, 1e-5], rel=1e-9)
    assert res.stopped == "plateau"
    assert res.description["training"]["best_epoch"] == 2 and res.description["metrics"]["epoch"] == 2
    info = read_state(state_path(res.path))[0]
    assert info["plateau"]["done"] is True and info["best"] == {"epoch": 2, "value": 1.0}
    assert [g["lr"] for g in info["param_groups"]] == pytest.approx([1e-5], rel=1e-9)
    _fake_validation(monkeypatch, [2.0, 1.0])
    two = train(pose_data, work / "plateau2.safetensors", {**opts, "epochs": 2}, progress=False)
    a, b = load_model(res.path)[0].state_dict(), load_model(two.path)[0].state_dict()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_the_time_limit_counts_the_next_epoch(work, pose_data, monkeypatch):
    """With a clock where each epoch takes 10 s and a limit of 0.5 min, epochs end at 10, 20 and 30 s; a fourth
    would end at 40 s, past the limit, so the run stops before it."""
    clock = [0.0]
    monkeypatch.setattr(train_module, "time", types.SimpleNamespace(perf_counter=lambda: clock[0]))
    epoch = train_module._Run._train_epoch

    def ten_seconds(self, *args):
        out = epoch(self, *args)
        clock[0] += 10.0
        return out

    monkeypatch.setattr(train_module._Run, "_train_epoch", ten_seconds)
    res = train(pose_data, work / "timed.safetensors", {**FAST, "epochs": 10, "time_limit": 0.5}, progress=False)
    assert res.stopped == "time limit"
    assert [h["seconds"] for h in res.history] == [10.0, 10.0, 10.0]


def test_every_epoch_has_its_own_order():
    """The order is a permutation that depends on the seed and the epoch, and on nothing else."""
    orders = {(s, e): epoch_order(20, s, e) for s in (0, 1) for e in (0, 1, 2)}
    for o in orders.values():
        assert sorted(o) == list(range(20))
    assert np.array_equal(epoch_order(20, 0, 1), orders[0, 1])
    keys = list(orders)
    for i, a in enumerate(keys):
        for b in keys[i + 1:]:
            assert not np.array_equal(orders[a], orders[b]), (a, b)


def test_the_plateau_drop_stops_at_the_minimum_rate():
    """A tenfold drop from 1e-3 would give 1e-4, below a minimum of 5e-4: the rate becomes 5e-4; the next plateau
    there ends training."""
    p = Plateau(1e-3, 5e-4, patience=0)
    p.step(1.0)
    p.step(1.0)
    assert p.lr == 5e-4 and not p.done
    p.step(1.0)
    assert p.done and p.lr == 5e-4


def test_init_refuses_a_model_of_another_mesh(work, pose_data):
    """The same code (pose parameters), features and sizes, trained on a coarser sphere: --init names the mesh."""
    coarse = write_dataset(work / "pose-coarse", "pose", 8, seed=2, subdivisions=1)
    other = train(coarse, work / "coarse.safetensors", {**FAST, "epochs": 1}, progress=False)
    with pytest.raises(NJFError, match=r"--init .*: the model does not fit this run: mesh_hash is \"[0-9a-f]+\.\.\. "
                                       r"there, \"[0-9a-f]+\.\.\. here$"):
        train(pose_data, work / "from-coarse.safetensors", {**FAST, "epochs": 1}, init=other.path, progress=False)


def test_a_validation_loss_that_is_not_finite_ends_the_run(work, pose_data, monkeypatch):
    """Not only a training step's loss: a NaN validation loss (epoch 2) ends the run at once, naming the epoch,
    and the model file keeps epoch 1's model."""
    _fake_validation(monkeypatch, [1.0, float("nan"), 0.5])
    out = work / "val-nan.safetensors"
    with pytest.raises(NJFError, match=r"^training diverged \(loss nan in epoch 2\); try a lower --lr$"):
        train(pose_data, out, {**FAST, "epochs": 3}, progress=False)
    assert [h["epoch"] for h in read_state(state_path(out))[0]["history"]] == [1]


@pytest.mark.parametrize("option, value, want", [("epochs", 0, "at least 1"), ("batch", 0, "at least 1"),
                                                 ("val", 1.0, r"in \[0, 1\)"), ("patience", -1, "at least 0"),
                                                 ("hidden", 30, "a multiple of 4 from 4 to 4,096"),
                                                 ("layers", 1, "from 2 to 64"), ("time_limit", -1.0, "at least 0")])
def test_option_edges_are_refused(option, value, want):
    """The first value past each option's documented range is refused by name (its edge is accepted)."""
    with pytest.raises(OptionsError, match=rf"^train: option '{option}' must be {want}, got {value!r}$"):
        TrainOptions(**{option: value})
    edge = {"epochs": 1, "batch": 1, "val": 0.0, "patience": 0, "hidden": 32, "layers": 2, "time_limit": 0.0}
    assert getattr(TrainOptions(**{option: edge[option]}), option) == edge[option]


def test_only_the_resumable_options_may_change_on_resume():
    """--resume may change epochs, time_limit, device, precision and compile; the plateau's patience is part of
    the run (its state counts bad epochs against it)."""
    import dataclasses

    from njf.train import resumed_options

    stored = dataclasses.asdict(TrainOptions())
    with pytest.raises(OptionsError, match=r"^--resume: patience is 10 in the interrupted run, not 3$"):
        resumed_options(stored, {"patience": 3})
    changed = resumed_options(stored, {"epochs": 7, "time_limit": 2.0, "device": "auto", "compile": True})
    assert (changed.epochs, changed.time_limit, changed.device, changed.compile) == (7, 2.0, "auto", True)


def test_a_manual_rate_restarts_the_plateau_count(work, pose_data, monkeypatch):
    """--set-lr on resume: the count of bad epochs starts again from 0 at the new rate (one more stall makes 1)."""
    opts = {**FAST, "epochs": 2, "patience": 5}
    out = work / "set-lr.safetensors"
    _fake_validation(monkeypatch, [1.0, 2.0])
    train(pose_data, out, opts, progress=False)
    assert read_state(state_path(out))[0]["plateau"]["bad_epochs"] == 1
    _fake_validation(monkeypatch, [3.0])
    res = train(pose_data, out, {"epochs": 3}, resume=True, set_lr=1e-4, progress=False)
    plateau = read_state(state_path(out))[0]["plateau"]
    assert (plateau["bad_epochs"], plateau["lr"], res.history[-1]["lr"]) == (1, 1e-4, 1e-4)
