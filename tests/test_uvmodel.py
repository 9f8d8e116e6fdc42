"""UV models: training on a ``uv`` data set (a mesh per sample, PointNet code), eval's Table 1 numbers, predict."""
import numpy as np
import pytest
import torch

from njf import datagen
from njf.checkpoint import load_model, save_model
from njf.dataset import UV_ALIGNMENT, Dataset
from njf.errors import NJFError
from njf.evaluate import evaluate, predict
from njf.mesh import load_mesh
from njf.shapes import save_mesh
from njf.train import train
from njf.uvmodel import UVPredictor, is_uv_model, scale_points, unit_scale
from conftest import module_folder

TINY = {"target_faces": 1000, "min_faces": 20, "points": 64}
FAST = dict(wks_dim=8, n_eigen=16, hidden=32, layers=4, batch=4, epochs=4, val=0.25)


@pytest.fixture(scope="module")
def uv_work(tmp_path_factory):
    with module_folder(tmp_path_factory, "uvmodel") as work:
        data = work / "set"
        datagen.generate("uv", data, 8, seed=5, options=TINY, progress=False)
        result = train(data, work / "uv.safetensors", FAST, progress=False)
        yield work, data, result


def _frame_jacobians_2d(V, F, UV):
    """(m, 2, 2) jacobians of a UV map from their definition, in each face's frame (first edge, normal x edge)."""
    e1, e2 = V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]
    b1 = e1 / np.linalg.norm(e1, axis=1, keepdims=True)
    n = np.cross(e1, e2)
    b2 = np.cross(n / np.linalg.norm(n, axis=1, keepdims=True), b1)
    E = np.stack([np.stack([(e * b1).sum(1), (e * b2).sum(1)], 1) for e in (e1, e2)], axis=2)
    D = np.stack([UV[F[:, 1]] - UV[F[:, 0]], UV[F[:, 2]] - UV[F[:, 0]]], axis=2)
    return D @ np.linalg.inv(E)


def test_uv_training_reduces_the_loss_and_writes_a_uv_model(uv_work):
    work, data, result = uv_work
    history = result.history
    assert len(history) == 4 and history[-1]["train_loss"] < history[0]["train_loss"]
    model, desc, extras = load_model(result.path)
    assert is_uv_model(desc) and model.encoder is not None and model.encoder.in_dim == 6 + 50
    assert desc["z"] == Dataset(data).z_spec and desc["z_standardization"] is None and extras == {}
    assert desc["metrics"]["split"] == "val" and {"L2-V", "L2-J", "flips_avg", "flips_pct"} <= set(desc["metrics"])
    assert desc["training"]["dataset"]["alignment"] == UV_ALIGNMENT  # which plane alignment the model learned


def test_uv_training_trains_the_point_encoder(uv_work, tmp_path, monkeypatch):
    """The PointNet encoder learns with the jacobian network: its code is not detached from the loss and its
    weights are in the optimizer. Either bug left it at its random initialisation, a fixed random code per patch."""
    from njf import train as train_module
    from njf.features import FeatureOptions
    from njf.train import read_patches

    work, data, _ = uv_work
    made, build = [], train_module.untrained_model

    def untrained_model(*args, **kwargs):
        model = build(*args, **kwargs)
        made.append({k: v.detach().clone() for k, v in model.encoder.named_parameters()})
        return model

    monkeypatch.setattr(train_module, "untrained_model", untrained_model)
    result = train(data, tmp_path / "uv.safetensors", {**FAST, "epochs": 2}, progress=False)  # 4 Adam steps
    monkeypatch.undo()
    (initial,) = made
    model, _, _ = load_model(result.path)
    lr = 1e-3  # the default rate; an Adam step moves every weight with a gradient by about lr (0.74 lr here)
    moved = {k: float((v.detach() - initial[k]).abs().max()) for k, v in model.encoder.named_parameters()}
    assert moved.keys() == initial.keys() and len(moved) == 18  # 3 conv, 2 linear, 4 group norms
    assert min(moved.values()) > 0.5 * lr, moved
    ds = Dataset(data)
    patches = read_patches(ds, ds.split(0.25, 0)[0][:2], FeatureOptions(wks_dim=8, n_eigen=16), torch.device("cpu"))
    loss, _, _ = patches.loss(model, np.array([0, 1]))
    loss.backward()
    grads = {k: None if p.grad is None else float(p.grad.abs().max()) for k, p in model.encoder.named_parameters()}
    assert all(g is not None and g > 0 for g in grads.values()), grads


def test_a_model_of_differently_aligned_patches_has_no_split_of_this_set(uv_work, tmp_path):
    """A model whose training set recorded another plane alignment (or none: made before the in-plane sign was
    fixed) learned differently turned patches: its validation split of this set is refused."""
    work, data, result = uv_work
    model, desc, extras = load_model(result.path)
    del desc["training"]["dataset"]["alignment"]
    save_model(tmp_path / "old.safetensors", model, desc, extras)
    with pytest.raises(NJFError, match="--split val: this model was not trained on this dataset; use --split all"):
        evaluate(tmp_path / "old.safetensors", data, split="val")
    assert evaluate(tmp_path / "old.safetensors", data)["samples"] == len(Dataset(data).indices())


def test_uv_eval_numbers_equal_the_definitions(uv_work):
    work, data, result = uv_work
    res = evaluate(result.path, data, split="val")
    model, desc, _ = load_model(result.path)
    ds = Dataset(data)
    assert res["samples"] == len(ds.split(0.25, 0)[1]) and res["ground_truth"]["flips_avg"] == 0
    flips, distorted = [], []
    for row in res["per_sample"]:
        s = ds.sample(row["index"])
        V, F = s["V"], s["F"]
        pred = UVPredictor(model, desc, V, F, align=False, points=s["points"])
        assert pred.scale == pytest.approx(1 / np.linalg.norm(np.ptp(V, axis=0)))
        assert np.allclose(pred.mesh.ops.V, pred.scale * V) and np.allclose(pred.points[:, :3], pred.scale *
                                                                            s["points"][:, :3])
        with torch.no_grad():
            X = model(pred.mesh, torch.as_tensor(pred.points)[None])[0][0]
        UV = X.double().numpy()[:, :2] / pred.scale
        J = _frame_jacobians_2d(V, F, UV)
        sv = np.linalg.svd(J, compute_uv=False)
        assert row["flips"] == int((np.linalg.det(J) < 0).sum())
        assert row["distortion_gt10"] == int((np.maximum(sv[:, 0], 1 / sv[:, 1]) > 10).sum())
        area = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
        masses = np.zeros(len(V))
        np.add.at(masses, F.reshape(-1), np.repeat(area / 3, 3))
        A, B = (Y - masses @ Y / masses.sum() for Y in (UV, s["UV"]))
        want = 100 * np.linalg.norm(A - B, axis=1).mean() / np.linalg.norm(B, axis=1).max()
        assert row["L2-V"] == pytest.approx(want, rel=1e-4)
        flips.append(row["flips"])
        distorted.append(row["distortion_gt10"])
    assert res["flips_avg"] == pytest.approx(np.mean(flips))
    assert res["flips_pct"] == pytest.approx(100 * np.mean(np.array(flips) > 0))
    # Table 1's "D>10" and "med. D>10" (the median was not reported)
    assert (res["distortion_gt10_avg"], res["distortion_gt10_median"]) == pytest.approx((np.mean(distorted),
                                                                                         np.median(distorted)))


def test_uv_predict_refuses_a_ply_before_predicting(uv_work, tmp_path, monkeypatch):
    work, data, result = uv_work
    s = Dataset(data).sample(int(Dataset(data).indices()[0]))
    save_mesh(tmp_path / "patch.obj", s["V"], s["F"])
    monkeypatch.setattr("njf.uvmodel.UVPredictor", lambda *a, **k: pytest.fail("predicted before the check"))
    for out, message in (("o.ply", "UV coordinates are written to .obj files, not .ply"),
                         ("o.stl", "cannot write this mesh format; use .obj or .ply"),
                         ("out.obj", "is a folder; give a file name ending in .obj")):
        (tmp_path / "out.obj").mkdir(exist_ok=True)
        with pytest.raises(NJFError, match=rf"^{tmp_path / out}: {message}$"):
            predict(result.path, tmp_path / "patch.obj", tmp_path / out)


def test_uv_predict_writes_texture_coordinates(uv_work, tmp_path):
    work, data, result = uv_work
    s = Dataset(data).sample(int(Dataset(data).indices()[0]))
    # Anywhere in space: predict moves the patch onto its plane first.
    R = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    V = s["V"] @ R.T + [1.0, -2.0, 0.5]
    save_mesh(tmp_path / "patch.obj", V, s["F"])
    UV = predict(result.path, tmp_path / "patch.obj", tmp_path / "out.obj")
    V2, F2 = load_mesh(tmp_path / "out.obj")[:2]
    assert np.allclose(V2, V) and np.array_equal(F2, s["F"])
    vt = np.array([[float(x) for x in line.split()[1:]] for line in (tmp_path / "out.obj").read_text().splitlines()
                   if line.startswith("vt ")])
    assert vt.shape == UV.shape == (len(V), 2) and np.array_equal(vt, UV)
    model, desc, _ = load_model(result.path)
    assert np.allclose(UVPredictor(model, desc, V, s["F"]).predict(), UV)
    # ... so the moved patch gets the stored (aligned) patch's own map: without the alignment every comparison
    # above still passed, both sides sharing the bug.
    aligned = UVPredictor(model, desc, s["V"], s["F"], align=False).predict()
    assert np.abs(UV - aligned).max() <= 1e-9 * np.abs(aligned).max()
    # Patches are scaled to unit size before the network sees them: a 3x larger patch gets a 3x larger map.
    big = UVPredictor(model, desc, 3.0 * V, s["F"]).predict()
    assert np.allclose(big, 3.0 * UV, atol=1e-4 * np.abs(UV).max())
    with pytest.raises(NJFError, match="takes no --z"):
        predict(result.path, tmp_path / "patch.obj", tmp_path / "o.obj", handles={})
    with pytest.raises(NJFError, match=r"the model file holds no training mesh; give --mesh$"):  # a patch per sample
        predict(result.path, None, tmp_path / "o.obj")
    # A closed surface has no flat map without folds (the model saw disks only): refused like SLIM and LSCM.
    from njf.shapes import critter

    save_mesh(tmp_path / "closed.obj", *critter("coarse"))
    with pytest.raises(NJFError, match=r"closed.obj: a UV model maps disk-like patches, this mesh has "
                                       r"0 boundary loops, Euler characteristic 2"):
        predict(result.path, tmp_path / "closed.obj", tmp_path / "o.obj")
    assert not (tmp_path / "o.obj").exists()


def test_uv_models_and_data_sets_do_not_mix(uv_work, tmp_path):
    work, data, result = uv_work
    fewer = tmp_path / "fewer"  # eval took a set of another point count without a word (train --init refuses it)
    datagen.generate("uv", fewer, 2, seed=5, options={**TINY, "points": 32}, progress=False)
    notes = []
    assert evaluate(result.path, fewer, note=notes.append)["samples"] == 2
    assert notes == [f"{fewer}: its samples hold 32 PointNet points per patch, the model was trained on 64; "
                     "evaluated on the samples' points as they are"]
    evaluate(result.path, data, note=notes.append)
    assert len(notes) == 1
    with pytest.raises(NJFError, match="a 'uv' data set, but"):
        evaluate(_untrained_handles_model(tmp_path), data)
    with pytest.raises(NJFError, match="--mesh"):
        evaluate(result.path, data, mesh_path=tmp_path / "x.obj")
    with pytest.raises(NJFError, match="apply-mesh"):
        train(data, tmp_path / "m.safetensors", FAST, apply_mesh=tmp_path / "x.obj", progress=False)
    with pytest.raises(NJFError, match="--compile: .* is a uv data set, a mesh per sample"):
        train(data, tmp_path / "m.safetensors", {**FAST, "compile": True}, progress=False)


def _untrained_handles_model(tmp_path):
    from njf.checkpoint import describe, save_model
    from njf.features import FeatureOptions
    from njf.train import untrained_model

    model = untrained_model("njf", 6 + 8, 3, 10, 32, 4)
    path = tmp_path / "handles.safetensors"
    save_model(path, model, describe(model, FeatureOptions(wks_dim=8, n_eigen=16),
                                     {"kind": "handles", "handles": [{"name": "a", "rest": [0, 0, 0]}]}))
    return path


def test_point_signatures_do_not_change_with_the_patch_scale(uv_work):
    """The stored PointNet points of a patch, scaled, are the points sampled on the scaled patch: positions
    scale, normals and (unit-area) wave-kernel signatures do not."""
    from njf.features import FeatureOptions, sample_surface, vertex_wks
    from njf.operators import MeshOperators

    work, data, result = uv_work
    s = Dataset(data).sample(int(Dataset(data).indices()[0]))
    opts = FeatureOptions(wks_dim=8, n_eigen=16)
    c = 5.0
    pts = [sample_surface(ops, vertex_wks(ops, opts), 64, np.random.default_rng(0))
           for ops in (MeshOperators.build(s["V"], s["F"]), MeshOperators.build(c * s["V"], s["F"]))]
    assert np.allclose(scale_points(pts[0], c), pts[1], rtol=1e-4, atol=1e-5)


def test_uv_loss_sees_two_coordinates(uv_work):
    """An untrained model predicts the identity; as a UV map (its first two coordinates) that is the plane
    projection, and the training loss equals eq. (9) of the projection against SLIM computed by hand."""
    from njf.features import FeatureOptions
    from njf.train import read_patches, untrained_model

    work, data, result = uv_work
    ds = Dataset(data)
    k = int(ds.indices()[0])
    patches = read_patches(ds, [k], FeatureOptions(wks_dim=8, n_eigen=16), torch.device("cpu"))
    mesh = patches.meshes[0]
    model = untrained_model("njf", mesh.features.shape[1], 256, 0, 32, 4,
                            {"in_dim": patches.points.shape[2], "code_dim": 256})
    with torch.no_grad():
        loss, parts, X = patches.loss(model, np.array([0]))
    s, c = ds.sample(k), unit_scale(ds.sample(k)["V"])
    V, UV, m, a = c * s["V"], c * s["UV"], mesh.ops.masses, mesh.ops.areas
    A, B = (Y - m @ Y / m.sum() for Y in (V[:, :2], UV))
    vertex = (m * ((A - B) ** 2).sum(1)).sum()
    jac = (a * ((_frame_jacobians_2d(V, s["F"], V[:, :2]) - _frame_jacobians_2d(V, s["F"], UV)) ** 2).sum((1, 2))).sum()
    assert X[0].shape == (1, len(V), 2) and vertex > 1e-6 and jac > 1e-4
    assert parts["vertex"] == pytest.approx(vertex, rel=1e-4) and parts["jacobian"] == pytest.approx(jac, rel=1e-4)
    assert float(loss) == pytest.approx(10 * vertex + jac, rel=1e-4)




@pytest.mark.parametrize("edit, message", [
    # a missing or textual count was a KeyError / ValueError traceback; 10**9 points ran out of memory
    (lambda z: {k: v for k, v in z.items() if k != "points"}, "'points' must be an integer from 1 to 65,536, got None"),
    (lambda z: {**z, "points": "many"}, "'points' must be an integer from 1 to 65,536, got 'many'"),
    (lambda z: {**z, "points": 10**9}, "'points' must be an integer from 1 to 65,536, got 1000000000"),
    (lambda z: {k: v for k, v in z.items() if k != "features"}, "'features' must be an object"),
    (lambda z: {**z, "features": {**z["features"], "n_eigen": 10**7}}, "n_eigen must be an integer from 1 to 1,024"),
])
def test_edited_point_code_descriptions_are_refused_on_load(uv_work, tmp_path, edit, message):
    import json

    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    with safe_open(str(uv_work[2].path), "pt") as f:
        meta = f.metadata()
    desc = json.loads(meta["description"])
    path = tmp_path / "edited.safetensors"
    save_file(load_file(str(uv_work[2].path)), str(path),
              metadata={**meta, "description": json.dumps({**desc, "z": edit(desc["z"])})})
    with pytest.raises(NJFError, match=f"edited.safetensors: broken pointnet description in the model file "
                                       f"\\({message}") as err:
        load_model(path)
    assert "\n" not in str(err.value)


def test_a_procedural_source_is_the_same_on_every_cpu_a_file_by_its_hash():
    """The shipped UV model was refused its own --split val on an AVX2-only CPU: numpy's np.sin and np.exp round
    otherwise there than with AVX-512, so the procedural bumpy patch and critters hashed otherwise."""
    from types import SimpleNamespace

    from njf.evaluate import dataset_identity, same_dataset

    spec = {"kind": "uv", "alignment": UV_ALIGNMENT, "params": {"count": 3}, "seed": 1, "count": 10,
            "sources": [{"label": "critter:2000", "hash": "a" * 64, "vertices": 984, "faces": 1964},
                        {"label": "my/scan.obj", "hash": "b" * 64, "vertices": 10, "faces": 12}]}
    here = SimpleNamespace(kind="uv", spec=spec)
    recorded = dataset_identity(here)

    def with_source(i, **change):
        sources = [dict(s) for s in spec["sources"]]
        sources[i].update(change)
        return SimpleNamespace(kind="uv", spec={**spec, "sources": sources})

    assert same_dataset(recorded, here) and same_dataset(recorded, with_source(0, hash="c" * 64))
    assert not same_dataset(recorded, with_source(1, hash="c" * 64))  # a file that changed
    assert not same_dataset(recorded, with_source(0, vertices=985)) and not same_dataset(None, here)
    assert not same_dataset(recorded, SimpleNamespace(kind="uv", spec={**spec, "seed": 2}))


def test_uv_loss_of_a_batch_is_the_mean_over_its_patches(uv_work):
    """A batch of patches has the mean of eq. (9) over them (the terms too), not their sum: two patches of
    different losses give the average of each alone."""
    from njf.features import FeatureOptions
    from njf.train import read_patches, untrained_model

    work, data, result = uv_work
    ds = Dataset(data)
    patches = read_patches(ds, [int(k) for k in ds.indices()[:2]], FeatureOptions(wks_dim=8, n_eigen=16),
                           torch.device("cpu"))
    model = untrained_model("njf", patches.meshes[0].features.shape[1], 256, 0, 32, 4,
                            {"in_dim": patches.points.shape[2], "code_dim": 256})
    with torch.no_grad():
        both, parts, _ = patches.loss(model, np.array([0, 1]))
        alone = [patches.loss(model, np.array([k])) for k in (0, 1)]
    a, b = (float(t[0]) for t in alone)
    assert abs(a - b) > 1e-3 * max(a, b)
    assert float(both) == pytest.approx((a + b) / 2, rel=1e-6)
    for key in ("vertex", "jacobian"):
        assert parts[key] == pytest.approx((alone[0][1][key] + alone[1][1][key]) / 2, rel=1e-6)


def test_uv_l2_j_and_the_projection_baseline_follow_their_definitions(uv_work):
    """Each patch's L2-J is ``10 Σ_t |t| ‖J_t − J*_t‖_F / Σ_t |t|`` (area weighted), and the ``no_deformation`` row
    is the plane projection's numbers: a non-zero error, where SLIM's own row has none."""
    from njf.uvmodel import _summary

    work, data, result = uv_work
    res = evaluate(result.path, data, split="val")
    model, desc, _ = load_model(result.path)
    ds = Dataset(data)
    for row in res["per_sample"]:
        s = ds.sample(row["index"])
        V, F = s["V"], s["F"]
        pred = UVPredictor(model, desc, V, F, align=False, points=s["points"])
        UV = pred.predict()
        area = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
        E = _frame_jacobians_2d(V, F, UV) - _frame_jacobians_2d(V, F, s["UV"])
        want = 10 * (area * np.linalg.norm(E.reshape(len(F), -1), axis=1)).sum() / area.sum()
        assert row["L2-J"] == pytest.approx(want, rel=1e-4)
    assert res["ground_truth"]["L2-V"] == 0 and res["no_deformation"]["L2-V"] > 0.1
    assert res["no_deformation"]["L2-J"] > 0.1
    rows = [{"L2-V": 0.0, "L2-J": 0.0, "flips": f, "flipped": float(f > 0), "distortion_gt10": d}
            for f, d in ((0, 0), (2, 0), (0, 9))]
    summary = _summary(rows)
    assert (summary["distortion_gt10_avg"], summary["distortion_gt10_median"]) == (3.0, 0.0)
    assert summary["flips_pct"] == pytest.approx(100 / 3) and summary["flips_avg"] == pytest.approx(2 / 3)
