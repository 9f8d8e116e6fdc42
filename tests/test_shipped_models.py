"""The shipped models: they load, reproduce their recorded numbers, and are triangulation agnostic (§4.5)."""
from pathlib import Path

import numpy as np
import pytest

from njf import datagen
from njf.checkpoint import read_description
from njf.dataset import Dataset
from njf.evaluate import evaluate, ground_truth_options, predict, same_dataset, transfer_to
from njf.mesh import load_checked
from njf.shapes import critter, save_mesh

PRESETS = Path(__file__).resolve().parents[1] / "presets"
MODEL = PRESETS / "critter-arap" / "model.safetensors"
VOLUMETRIC = PRESETS / "critter-arap-volumetric" / "model.safetensors"
#: Every model file in the presets (``critter-arap/model.safetensors``, ...): one added is tested without being listed.
SHIPPED = sorted(p.relative_to(PRESETS).as_posix() for p in PRESETS.glob("*/*.safetensors"))


def regenerate(desc: dict, k: int, out: Path) -> Path:
    """Sample ``k`` of the model's training data set, generated again from its recorded identity.

    Sample ``k`` depends only on ``(seed, k)`` and the parameters, so the shard ``k+1/k+1`` of a
    ``k+1``-sample set holds exactly it, byte for byte as in the original set.
    """
    ident = desc["training"]["dataset"]
    params = dict(ident["params"])
    mesh = params.pop("mesh", None)
    resolution = mesh.split(":", 1)[1] if mesh else None
    datagen.generate(ident["kind"], out, k + 1, seed=ident["seed"], shard=f"{k + 1}/{k + 1}", resolution=resolution,
                     options=params, progress=False)
    return out


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_models_reproduce_their_recorded_numbers(name, tmp_path):
    path = PRESETS / name
    desc = read_description(path)
    checks = desc["metrics"]["check"]
    assert len(checks) == 3 and desc["metrics"]["split"] == "val" and desc["training"]["samples"]["val"] >= 40
    for row in checks[:2]:
        folder = regenerate(desc, row["index"], tmp_path / str(row["index"]))
        # the same data set: its identity too (the source was written with 8 decimals when these were trained;
        # the procedural UV sources' hashes depend on the CPU's SIMD math, see same_dataset)
        assert same_dataset({**desc["training"]["dataset"], "count": row["index"] + 1}, Dataset(folder))
        got = evaluate(path, folder)["per_sample"][0]
        assert got["index"] == row["index"]
        for key in ("L2-V", "L2-J", "flips", "distortion_gt10"):
            assert got[key] == pytest.approx(row[key], rel=1e-5, abs=1e-6), (name, key)


@pytest.mark.parametrize("model, energy", [(MODEL, "spokes"), (VOLUMETRIC, "volumetric")])
def test_description_records_what_the_viewer_needs(model, energy):
    d = read_description(model)
    assert d["z"]["kind"] == "handles" and d["z_dim"] == 18
    assert [h["name"] for h in d["z"]["handles"]] == ["foot_fl", "foot_fr", "foot_bl", "foot_br", "head", "tail"]
    assert d["metrics"]["L2-V"] < 0.25 * d["metrics"]["no_deformation"]["L2-V"]
    # the viewer's and render's ground truth solve the ARAP the model learned
    assert ground_truth_options(d, model.name).energy == energy


@pytest.fixture(scope="module")
def two_critters(tmp_path_factory) -> dict:
    """``resolution -> (path, V, F)`` for the coarse and the medium critter, written once for both models."""
    folder, out = tmp_path_factory.mktemp("critters"), {}
    for res in ("coarse", "medium"):
        save_mesh(folder / f"{res}.obj", *critter(res))
        out[res] = (folder / f"{res}.obj", *load_checked(folder / f"{res}.obj")[:2])
    return out


@pytest.mark.parametrize("model", [MODEL, VOLUMETRIC], ids=["surface", "volumetric"])
def test_same_model_on_two_resolutions_gives_the_same_map(tmp_path, model, two_critters):
    """Trained on the coarse critter (3K triangles), applied to the medium one (20K): the maps agree
    to a small fraction of the deformation (measured, surface model: mean 0.14%, max 1.5% of the diagonal;
    volumetric model: mean 0.20%, max 1.4%; for a mean displacement of 7%)."""
    handles = {"head": [0.30, 0.45, 0.10], "tail": [-0.40, 0.45, 0.15], "foot_fl": [0.25, -0.25, -0.1]}
    X = {res: predict(model, path, tmp_path / f"{res}-out.obj", handles=handles)
         for res, (path, _, _) in two_critters.items()}
    (_, Vc, Fc), (_, Vm, _) = two_critters["coarse"], two_critters["medium"]
    diag = np.linalg.norm(np.ptp(Vc, axis=0))
    err = np.linalg.norm(transfer_to(Vc, Fc, Vm, "medium").values(X["coarse"]) - X["medium"], axis=1) / diag
    moved = np.linalg.norm(X["medium"] - Vm, axis=1) / diag
    print(f"{model.parent.name}: mean {err.mean():.2%}, max {err.max():.2%} of the diagonal apart; moved {moved.mean():.2%}")
    assert moved.mean() > 0.03
    assert err.mean() < 0.005 and err.max() < 0.03
