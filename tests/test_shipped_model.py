"""The shipped critter-arap model: it loads, and it is triangulation agnostic (§4.5)."""
from pathlib import Path

import numpy as np

from njf.checkpoint import read_description
from njf.evaluate import predict, transfer_to
from njf.mesh import load_checked
from njf.shapes import critter, save_mesh

MODEL = Path(__file__).resolve().parents[1] / "presets" / "critter-arap" / "model.safetensors"


def test_description_records_what_the_viewer_needs():
    d = read_description(MODEL)
    assert d["z"]["kind"] == "handles" and d["z_dim"] == 18
    assert [h["name"] for h in d["z"]["handles"]] == ["foot_fl", "foot_fr", "foot_bl", "foot_br", "head", "tail"]
    assert d["metrics"]["L2-V"] < 0.25 * d["metrics"]["no_deformation"]["L2-V"]


def test_same_model_on_two_resolutions_gives_the_same_map(tmp_path):
    """Trained on the coarse critter (3K triangles), applied to the medium one (20K): the maps agree
    to a small fraction of the deformation (measured: mean 0.19%, max 1.4% of the diagonal, for a
    mean displacement of 7%)."""
    meshes = {}
    for res in ("coarse", "medium"):
        save_mesh(tmp_path / f"{res}.obj", *critter(res))
        meshes[res] = load_checked(tmp_path / f"{res}.obj")[:2]
    handles = {"head": [0.30, 0.45, 0.10], "tail": [-0.40, 0.45, 0.15], "foot_fl": [0.25, -0.25, -0.1]}
    X = {res: predict(MODEL, tmp_path / f"{res}.obj", tmp_path / f"{res}-out.obj", handles=handles)
         for res in meshes}
    (Vc, Fc), (Vm, _) = meshes["coarse"], meshes["medium"]
    diag = np.linalg.norm(np.ptp(Vc, axis=0))
    err = np.linalg.norm(transfer_to(Vc, Fc, Vm, "medium").values(X["coarse"]) - X["medium"], axis=1) / diag
    moved = np.linalg.norm(X["medium"] - Vm, axis=1) / diag
    assert moved.mean() > 0.03
    assert err.mean() < 0.005 and err.max() < 0.03
