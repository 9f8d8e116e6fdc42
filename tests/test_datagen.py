"""Tests of the ground-truth generators (njf/datagen.py) and the data set reader (njf/dataset.py)."""
import argparse
import json
import os
import shutil
from pathlib import Path

import igl
import numpy as np
import pytest

from njf import datagen
from njf.dataset import Dataset, DatasetError, dropped_path, read_sample, sample_path, write_sample
from njf.errors import MeshError, NJFError, OptionsError
from njf.mesh import load_checked
from njf.shapes import critter, save_mesh, sphere

from conftest import time_limit

FAST = {"tolerance": 1e-4}  # for tests about files, not about convergence


# ---------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A small critter (about 2K triangles: smaller ones lose the thin tail tip) saved as OBJ."""
    path = tmp_path_factory.mktemp("mesh") / "critter.obj"
    save_mesh(path, *critter(target_faces=2000))
    return str(path)


@pytest.fixture(scope="module")
def arap_set(tiny, tmp_path_factory):
    """An ARAP data set of 4 samples at the default tolerance (read only: copy before changing it)."""
    out = tmp_path_factory.mktemp("arap") / "set"
    summary = datagen.generate("arap", out, 4, seed=3, mesh=tiny, progress=False)
    return out, summary


@pytest.fixture(scope="module")
def source(arap_set):
    """(V, F) of the data sets' source (as read back from source.obj)."""
    V, F, _, _ = load_checked(arap_set[0] / "source.obj")
    return V, F


def files(root):
    """``{relative path: bytes}`` of a data set's sample files, dataset.json and source.obj."""
    paths = [*(root / "samples").iterdir(), root / "dataset.json", root / "source.obj"]
    return {str(p.relative_to(root)): p.read_bytes() for p in paths}


def handle_solver(V, F, regions, **options):
    problem = datagen.HandleProblem(V, regions, datagen.ArapOptions(**options).max_displacement)
    return problem, datagen.ArapSolver(V, F, problem.b, datagen.ArapOptions(**options))


# ---------------------------------------------------------------- ARAP samples

def test_arap_samples_are_valid_exact_and_converged(arap_set, source):
    out, summary = arap_set
    V, F = source
    data = Dataset(out, kind="arap")
    assert [h["name"] for h in data.z_spec["handles"]] == ["foot_fl", "foot_fr", "foot_bl", "foot_br", "head", "tail"]
    assert data.z_dim == 18 and summary["skipped"] == 0 and len(summary["computed"]) == 4
    regions = {h["name"]: np.array(h["region"]) for h in data.z_spec["handles"]}
    rest = np.array([h["rest"] for h in data.z_spec["handles"]])
    problem, solver = handle_solver(V, F, regions)
    one_step = datagen.ArapSolver(V, F, problem.b, datagen.ArapOptions(max_iterations=1))
    diag = datagen.bbox_diagonal(V)
    assert len(data.indices()) >= 1
    for k in data.indices():
        s = data.sample(k)
        z = s["z"].reshape(-1, 3)
        assert np.all(np.linalg.norm(z - rest, axis=1) <= 0.25 * diag + 1e-12)
        for h, (name, idx) in enumerate(regions.items()):  # each handle translated rigidly, exactly
            assert np.array_equal(s["X"][idx], V[idx] + (z[h] - rest[h]))
        assert s["rel_change"] < 1e-6 and s["iterations"] >= 1
        assert solver.energy(s["X"]) == pytest.approx(float(s["energy"]), rel=1e-12)
        one_more = one_step.solve(problem.constraints(s["z"])[0], s["X"])
        assert one_more.rel_change < 1e-6 and one_more.converged
        assert not datagen.inverted_3d(F, s["X"], V).any()


def test_unconverged_solutions_are_far_from_converged_ones(source):
    """Why convergence matters: a capped solve differs visibly from the converged one."""
    V, F = source
    from njf.shapes import critter_handle_regions

    problem, solver = handle_solver(V, F, critter_handle_regions(V))
    bc, U0 = problem.constraints(problem.sample_z(np.random.default_rng([3, 0])))
    full = solver.solve(bc, U0)
    capped = datagen.ArapSolver(V, F, problem.b, datagen.ArapOptions(max_iterations=5)).solve(bc, U0)
    assert full.converged and not capped.converged and capped.energy > full.energy
    assert np.abs(full.X - capped.X).max() > 1e-3 * datagen.bbox_diagonal(V)


def test_zero_displacement_gives_the_rest_shape(tiny, tmp_path, source):
    datagen.generate("arap", tmp_path, 2, mesh=tiny, options={"max_displacement": 0.0}, progress=False)
    data = Dataset(tmp_path)
    V, _ = data.source()
    assert list(data.indices()) == [0, 1]
    for k in data.indices():
        s = data.sample(k)
        assert np.allclose(s["X"], V, rtol=0, atol=1e-5 * datagen.bbox_diagonal(V))  # libigl: float32 rotations


def test_same_seed_gives_identical_files_other_seed_other_samples(arap_set, tiny, tmp_path):
    out, _ = arap_set
    datagen.generate("arap", tmp_path / "again", 4, seed=3, mesh=tiny, progress=False)
    assert files(tmp_path / "again") == files(out)
    datagen.generate("arap", tmp_path / "other", 2, seed=4, mesh=tiny, options=FAST, progress=False)
    other, same = files(tmp_path / "other"), files(out)
    assert all(other[name] != same.get(name) for name in other if name.startswith("samples"))


def test_shards_give_exactly_the_files_of_an_unsharded_run(tiny, tmp_path):
    run = dict(count=5, seed=1, mesh=tiny, options=FAST, progress=False)
    whole = datagen.generate("arap", tmp_path / "whole", **run)
    first = datagen.generate("arap", tmp_path / "split", shard="1/2", **run)
    second = datagen.generate("arap", tmp_path / "split", shard="2/2", **run)
    assert [r["index"] for r in first["computed"]] == [0, 2, 4]
    assert [r["index"] for r in second["computed"]] == [1, 3]
    assert len(whole["computed"]) == 5
    assert files(tmp_path / "split") == files(tmp_path / "whole")


def test_worker_processes_give_exactly_the_files_of_one_process(tiny, tmp_path, monkeypatch):
    import njf.parallel

    calls, spawn = [], njf.parallel.map_in_processes
    monkeypatch.setattr(njf.parallel, "map_in_processes", lambda *a: calls.append(a[3:5]) or spawn(*a))
    monkeypatch.setattr(datagen, "usable_cores", lambda: 8)  # more processes than this machine's cores
    run = dict(count=7, seed=1, mesh=tiny, options=FAST, progress=False)
    whole = datagen.generate("arap", tmp_path / "whole", **run)
    datagen.generate("arap", tmp_path / "jobs", shard="1/2", **run)  # the other shard, in one process
    built, Solver = [], datagen.ArapSolver
    monkeypatch.setattr(datagen, "ArapSolver", lambda *a, **k: built.append(1) or Solver(*a, **k))
    jobs = datagen.generate("arap", tmp_path / "jobs", shard="2/2", jobs=3, **run)
    assert calls == [([1, 3, 5], 3)] and built == []  # the workers solve; this process builds no solver
    assert [r["index"] for r in jobs["computed"]] == [1, 3, 5] and jobs["skipped"] == 0 and jobs["notes"] == ()
    assert [r["iterations"] for r in jobs["computed"]] == [r["iterations"] for r in whole["computed"][1::2]]
    assert files(tmp_path / "jobs") == files(tmp_path / "whole")
    assert json.loads((tmp_path / "jobs" / "manifest.json").read_text())["n_missing"] == 0
    again = datagen.generate("arap", tmp_path / "jobs", jobs=2, **run)
    assert again["computed"] == [] and again["skipped"] == 7 and built == []  # nothing to solve: no solver
    with pytest.raises(OptionsError, match=r"^generate arap: jobs must be an integer from 1 to 256, got 0$"):
        datagen.generate("arap", tmp_path / "jobs", jobs=0, **run)
    monkeypatch.setattr(datagen, "usable_cores", lambda: 1)  # one core: one process, and a note
    capped = datagen.generate("arap", tmp_path / "capped", jobs=4, **run)
    assert capped["notes"] == ("--jobs 4 is more than the 1 core this run may use; 1 worker ran",)
    assert len(calls) == 1 and files(tmp_path / "capped") == files(tmp_path / "whole")


def test_resume_recomputes_only_missing_corrupt_and_interrupted_samples(tiny, tmp_path):
    run = dict(count=4, seed=2, mesh=tiny, options=FAST, progress=False)
    datagen.generate("arap", tmp_path, **run)
    before = files(tmp_path)
    done = {p.name: p for p in (tmp_path / "samples").iterdir()}
    assert len(done) == 4  # one file per sample: .npz or .dropped.json
    names = sorted(done)
    done[names[1]].unlink()
    done[names[2]].write_bytes(done[names[2]].read_bytes()[:100])  # truncated
    stale = tmp_path / "samples" / f".{names[3]}.abc123.tmp"
    stale.write_bytes(b"half")
    mtimes = {name: done[name].stat().st_mtime_ns for name in (names[0], names[3])}
    summary = datagen.generate("arap", tmp_path, **run)
    assert sorted(r["index"] for r in summary["computed"]) == [1, 2] and summary["skipped"] == 2
    assert not stale.exists()
    assert files(tmp_path) == before
    assert {name: done[name].stat().st_mtime_ns for name in mtimes} == mtimes


def test_unconverged_samples_are_dropped_and_not_retried(tiny, tmp_path):
    run = dict(count=3, mesh=tiny, options={"max_iterations": 2}, progress=False)
    summary = datagen.generate("arap", tmp_path, **run)
    assert all(r["dropped"].startswith("not converged") for r in summary["computed"])
    data = Dataset(tmp_path)
    assert len(data.indices()) == 0
    reasons = json.loads(dropped_path(tmp_path, 1).read_text())
    assert reasons["reason"].startswith("not converged") and "after 2 iterations" in reasons["reason"]
    manifest = data.manifest()
    assert (manifest["n_ok"], manifest["n_dropped"], manifest["n_missing"]) == (0, 3, 0)
    assert json.loads((tmp_path / "manifest.json").read_text())["n_dropped"] == 3
    again = datagen.generate("arap", tmp_path, **run)
    assert again["computed"] == [] and again["skipped"] == 3


def test_folded_samples_are_dropped(tiny, tmp_path):
    summary = datagen.generate("arap", tmp_path, 3, mesh=tiny, options={"max_displacement": 0.8, **FAST},
                               progress=False)
    reasons = [r["dropped"] for r in summary["computed"] if r["dropped"]]
    assert reasons and all(r.endswith("inverted triangle(s)") for r in reasons)


def test_custom_handles_inline_and_file(tiny, tmp_path, source):
    V, _ = source
    far = int(np.argmax(V[:, 0]))
    near = [int(i) for i in np.argsort(np.linalg.norm(V - V[far], axis=1))[:5]]
    back = [int(i) for i in np.argsort(V[:, 0])[:5]]
    handles = {"front": near, "back": back}
    (tmp_path / "h.json").write_text(json.dumps(handles))
    for spec, out in ((json.dumps(handles), "inline"), (str(tmp_path / "h.json"), "file")):
        datagen.generate("arap", tmp_path / out, 1, mesh=tiny, handles=spec, options=FAST, progress=False)
        z_spec = Dataset(tmp_path / out).z_spec
        assert [h["name"] for h in z_spec["handles"]] == ["front", "back"] and z_spec["handles"][0]["region"] == near
    assert files(tmp_path / "inline") == files(tmp_path / "file")


@pytest.mark.parametrize("handles, message", [
    ('{"a": [0, 1], "b": [1, 2]}', "disjoint"),
    ('{"a": [0, 99999]}', "outside"),
    ('{"a": []}', "non-empty list"),
    ('{"a": [true]}', "non-empty list"),
    ('{"a": [0,', "not readable JSON"),
    ("[1, 2]", "expected a non-empty mapping of handle names"),  # was "no such file": inline JSON of another kind
    ("missing.json", "no such file"),
    ("/dev/zero", "not a regular file \\(a device\\)"),  # read to its end, it would fill the memory
    ("pipe", "not a regular file \\(a named pipe\\)"),  # with no writer, reading it would block forever
    ("folder", "is a directory"),
    # names end up in messages, panels and presets: a newline in one split a one-line error (found by fuzzing)
    ('{"a\\nb": [0]}', "handle names must be 1 to 64 printable characters, got 'a\\\\nb'"),
    ('{" ": [0]}', "handle names must be 1 to 64 printable characters"),
    ('{"%s": [0]}' % ("x" * 65), "handle names must be 1 to 64 printable characters"),
])
def test_bad_handles_are_one_line_errors(tiny, tmp_path, handles, message):
    if handles == "pipe":
        os.mkfifo(tmp_path / "pipe")
    elif handles == "folder":
        (tmp_path / "folder").mkdir()
    if handles in ("pipe", "folder"):
        handles = str(tmp_path / handles)
    with pytest.raises(OptionsError, match=message) as err:
        datagen.generate("arap", tmp_path / "out", 1, mesh=tiny, handles=handles, progress=False)
    assert "\n" not in str(err.value)
    assert not (tmp_path / "out").exists()


def test_default_handles_need_the_critter(tmp_path):
    save_mesh(tmp_path / "ball.obj", *sphere(2))
    with pytest.raises(MeshError, match="give --handles"):
        datagen.generate("arap", tmp_path / "out", 1, mesh=str(tmp_path / "ball.obj"), progress=False)
    assert not (tmp_path / "out").exists()  # refused before anything was written (no provisional source.obj)


def test_every_component_needs_a_handle(tmp_path):
    from njf.shapes import two_spheres

    V, F = two_spheres(1)
    save_mesh(tmp_path / "two.obj", V, F)
    with pytest.raises(MeshError, match="1 of 2 mesh components") as err:
        datagen.generate("arap", tmp_path / "out", 1, mesh=str(tmp_path / "two.obj"), handles='{"a": [0]}',
                         progress=False)
    assert str(err.value).startswith(f"{tmp_path / 'two.obj'}: ")  # named the mesh, and left no source.obj
    assert not (tmp_path / "out").exists()


def test_a_mesh_whose_rest_shape_arap_does_not_keep_is_refused(knight, tmp_path):
    """libigl's spokes ARAP moves the decimated knight (137 edges of negative cotangent weight) by 0.17-0.24 of its
    diagonal with every handle at rest (six handles, two), turning 22 triangles over: the generator kept its samples as converged
    ground truth of a deformation nobody asked for (of 30 draws, all dropped for folds; the shared elephant's
    0.033 drift has none, so its samples were kept). The critter keeps its rest shape to 2e-6."""
    V, F = knight
    save_mesh(tmp_path / "knight.obj", V, F)
    regions = {"low": np.argsort(V[:, 1])[:20].tolist(), "high": np.argsort(-V[:, 1])[:20].tolist()}
    with pytest.raises(MeshError, match=r"knight\.obj: libigl's ARAP \(spokes\) does not keep this mesh's rest shape: .* bends "
                                        r"it by up to 0\.[1-9]\d* of the bounding-box diagonal \(\d+ edges have negative") as err:
        datagen.generate("arap", tmp_path / "out", 1, mesh=str(tmp_path / "knight.obj"), handles=json.dumps(regions),
                         options={"energy": "spokes"}, progress=False)
    assert "\n" not in str(err.value) and not (tmp_path / "out").exists()


def test_the_rims_keep_the_knights_rest_shape_and_their_energy_is_what_libigl_lowers(knight, tmp_path):
    """--energy spokes-and-rims: the knight is kept (1e-5 against the spokes' 0.13), every iteration lowers the
    energy the convergence test reads (so it is libigl's), a sample converges, and the set records its energy."""
    V, F = knight
    regions = {"low": np.argsort(V[:, 1])[:20], "high": np.argsort(-V[:, 1])[:20]}
    problem = datagen.HandleProblem(V, regions, 0.25)
    drift = {e: datagen.rest_drift(datagen.ArapSolver(V, F, problem.b, datagen.SolverOptions(), e), V, F, problem)
             for e in datagen.ARAP_ENERGIES}
    assert drift["spokes-and-rims"] < 1e-4 < 0.1 < drift["spokes"]
    bc, U = problem.constraints(problem.sample_z(np.random.default_rng(0)))
    U = U.copy()
    U[problem.b] = bc
    solver = datagen.ArapSolver(V, F, problem.b, datagen.SolverOptions(), "spokes-and-rims")
    energies = [solver.energy(U)]
    for _ in range(30):
        U = solver.iterate(bc, U, 1)
        energies.append(solver.energy(U))
    assert (np.diff(energies) <= 1e-9 * energies[0]).all() and energies[-1] < 0.1 * energies[0]
    # One libigl iteration is the minimizer of the monitored energy with its rotations fitted at the start: the
    # monitor's terms are libigl's (a wrong corner-to-edge pairing of cotmatrix_entries still lowers it every step,
    # but its minimizer is 0.05 of the diagonal away; the right one 5e-5, libigl fitting rotations in float32).
    import scipy.sparse as sparse
    import scipy.sparse.linalg as sparse_linalg

    U0 = U + 0.02 * np.random.default_rng(1).normal(size=U.shape)
    U0[problem.b] = bc
    for energy in datagen.ARAP_ENERGIES:  # the volumetric one over every node, its rotations per tetrahedron
        solver = datagen.ArapSolver(V, F, problem.b, datagen.SolverOptions(), energy)
        Un = solver._start(bc, U0)
        n, terms, owners = len(solver.nodes), len(solver._a), solver._owners
        S = np.zeros((owners, 3, 3))  # each owner's covariance sum w r s^T, from its terms
        np.add.at(S, solver._owner, solver._w[:, None, None] * solver._rest[:, :, None]
                  * (Un[solver._a] - Un[solver._c])[:, None, :])
        R = igl.fit_rotations(S.transpose(1, 0, 2).reshape(-1, 3)).reshape(3, owners, 3).transpose(1, 0, 2)
        goal = np.einsum("eab,eb->ea", R[solver._owner], solver._rest)
        residual = Un[solver._a] - Un[solver._c] - goal  # the energy is its terms' sum (computed by a trace identity)
        assert solver.energy(Un) == pytest.approx(solver._w @ np.sum(residual**2, axis=1), rel=1e-10), energy
        G = sparse.csr_matrix((np.r_[np.ones(terms), -np.ones(terms)], (np.r_[np.arange(terms), np.arange(terms)],
                                                                       np.r_[solver._a, solver._c])), shape=(terms, n))
        A, B = (G.T @ sparse.diags(solver._w) @ G).tocsr(), G.T @ (solver._w[:, None] * goal)
        free = np.setdiff1d(np.arange(n), problem.b)
        X = np.zeros((n, 3))
        X[problem.b] = bc
        X[free] = sparse_linalg.spsolve(A[free][:, free].tocsc(), B[free] - A[free][:, problem.b] @ bc)
        diag = np.linalg.norm(np.ptp(V, axis=0))
        assert np.abs(solver.iterate(bc, Un, 1) - X[:len(V)]).max() < 1e-3 * diag, energy
    save_mesh(tmp_path / "knight.obj", V, F)
    handles = json.dumps({k: v.tolist() for k, v in regions.items()})
    out = tmp_path / "set"
    datagen.generate("arap", out, 2, mesh=str(tmp_path / "knight.obj"), handles=handles,
                     options={"energy": "spokes-and-rims", "max_displacement": 0.05}, progress=False)
    assert Dataset(out).spec["params"]["energy"] == "spokes-and-rims" and len(Dataset(out).indices()) >= 1
    with pytest.raises(MeshError, match=r"--energy spokes-and-rims keeps it \(it bends by 1(\.\d)?e-05\), or remesh"):
        datagen.generate("arap", tmp_path / "new", 2, mesh=str(tmp_path / "knight.obj"), handles=handles,
                         options={"max_displacement": 0.05, "energy": "spokes"}, progress=False)
    with pytest.raises(DatasetError, match=r"of another params\.energy"):  # the set of this mesh has another
        datagen.generate("arap", out, 2, mesh=str(tmp_path / "knight.obj"), handles=handles,
                         options={"max_displacement": 0.05, "energy": "spokes"}, progress=False)
    # the default, auto, resumes the set with its energy (no check: it was made with it) ...
    summary = datagen.generate("arap", out, 2, mesh=str(tmp_path / "knight.obj"), handles=handles,
                               options={"max_displacement": 0.05}, progress=False)
    assert summary["skipped"] == 2 and summary["notes"] == ()
    # ... and on a new folder takes the rims and says so
    summary = datagen.generate("arap", tmp_path / "auto", 1, mesh=str(tmp_path / "knight.obj"), handles=handles,
                               options={"max_displacement": 0.05}, progress=False)
    assert Dataset(tmp_path / "auto").spec["params"]["energy"] == "spokes-and-rims" and summary["notes"] == (
        f"{tmp_path / 'knight.obj'}: libigl's ARAP (spokes) does not keep this mesh's rest shape: with every handle "
        "at rest it bends it by up to 0.13 of the bounding-box diagonal (137 edges have negative cotangent weights, "
        "from obtuse triangles); generating with --energy spokes-and-rims, which keeps it (it bends by "
        f"{drift['spokes-and-rims']:.2g})",)
    with pytest.raises(OptionsError, match="energy must be one of auto, spokes, spokes-and-rims, volumetric, got 'rims'"):
        datagen.ArapOptions(energy="rims")


def test_the_rest_shape_check_passes_the_critter_and_a_rigid_turn(monkeypatch):
    from njf.shapes import critter_handle_regions

    Vc, Fc = critter("coarse")
    problem = datagen.HandleProblem(Vc, critter_handle_regions(Vc), 0.25)
    datagen.check_rest_kept(Vc, Fc, problem, datagen.ArapOptions(), "critter")  # no error
    X = datagen.ArapSolver(Vc, Fc, problem.b, datagen.SolverOptions()).solve(*problem.constraints(problem.rest_z)).X
    assert np.linalg.norm(X - Vc, axis=1).max() < 1e-5 * np.linalg.norm(np.ptp(Vc, axis=0))
    # Two single-vertex handles leave the axis through them free: round-off turns the sphere about it (1.6e-4 of
    # the diagonal; 1.7e-5 without its rigid part), a rigid motion, not a bend of the rest shape.
    Vs, Fs = sphere(1)
    problem = datagen.HandleProblem(Vs, {"a": np.array([0]), "b": np.array([1])}, 0.25)
    X = datagen.ArapSolver(Vs, Fs, problem.b, datagen.SolverOptions()).solve(*problem.constraints(problem.rest_z)).X
    diag = np.linalg.norm(np.ptp(Vs, axis=0))
    assert np.linalg.norm(X - Vs, axis=1).max() > 1e-4 * diag
    assert datagen.nonrigid_drift(Vs, X, Fs) < 0.1 * datagen.REST_DRIFT_MAX * diag
    datagen.check_rest_kept(Vs, Fs, problem, datagen.ArapOptions(), "sphere")
    R = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))[0]
    assert datagen.nonrigid_drift(Vs, Vs @ (R * np.sign(np.linalg.det(R))).T + 1.0, Fs) < 1e-12
    assert datagen.nonrigid_drift(Vs * 1e200, Vs * 1e200, Fs) < 1e-12 * 1e200  # P.T @ Q overflowed at 1e154
    nan = X.copy()
    nan[3, 1] = np.nan
    assert datagen.nonrigid_drift(Vs, nan, Fs) == np.inf  # an SVD of NaN raised LinAlgError; a NaN drift passed
    monkeypatch.setattr(datagen.ArapSolver, "iterate", lambda self, bc, U0, iterations: nan)
    with pytest.raises(MeshError, match="^sphere: libigl's ARAP gives no finite solution on this mesh"):
        datagen.check_rest_kept(Vs, Fs, problem, datagen.ArapOptions(), "sphere")


# ---------------------------------------------------------------- folder conflicts and options

def test_a_folder_refuses_other_settings(arap_set, tiny, tmp_path):
    out = tmp_path / "set"
    shutil.copytree(arap_set[0], out)
    with pytest.raises(DatasetError, match=r"of another seed;"):
        datagen.generate("arap", out, 4, seed=4, mesh=tiny, progress=False)
    with pytest.raises(DatasetError, match=r"of another params\.tolerance;"):
        datagen.generate("arap", out, 4, seed=3, mesh=tiny, options=FAST, progress=False)
    with pytest.raises(DatasetError, match="different mesh"):
        datagen.generate("arap", out, 4, seed=3, resolution="coarse", progress=False)


def test_a_file_in_the_way_of_the_folder_is_named(tiny, tmp_path):
    """mkdir said only "Not a directory" or "File exists"."""
    (tmp_path / "file").write_text("x")
    (tmp_path / "set").mkdir()
    (tmp_path / "set" / "samples").write_text("x")
    for out, blocker in ((tmp_path / "file" / "a" / "b", tmp_path / "file"),
                         (tmp_path / "set", tmp_path / "set" / "samples")):
        with pytest.raises(DatasetError) as err:
            datagen.generate("arap", out, 1, mesh=tiny, progress=False)
        assert str(err.value) == f"{out}: cannot create the data set folder ({blocker} is a file, not a folder)"
    with pytest.raises(DatasetError, match="file: exists and is not a folder"):
        datagen.generate("arap", tmp_path / "file", 1, mesh=tiny, progress=False)


def test_a_folder_of_other_files_is_refused_before_anything_is_written(tiny, tmp_path):
    """An unrelated manifest.json was replaced, and a folder with a foreign dataset.json got samples/ first."""
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "manifest.json").write_text("my notes")
    (notes / "paper.tex").write_text("draft")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "dataset.json").write_text('{"format": "something else"}')
    for out, expected in ((notes, f"{notes}: a folder of other files (manifest.json, paper.tex), not a data set "
                                  f"(no dataset.json); use a new or empty --out folder"),
                          (foreign, f"{foreign / 'dataset.json'}: not an NJF data set (format 'something else', "
                                    f"expected 'njf-dataset')")):
        before = sorted(p.name for p in out.iterdir())
        with pytest.raises(DatasetError) as refused:
            datagen.generate("arap", out, 1, mesh=tiny, progress=False)
        assert str(refused.value) == expected and sorted(p.name for p in out.iterdir()) == before
    assert (notes / "manifest.json").read_text() == "my notes"
    started = tmp_path / "started"  # what an interrupted first run leaves: resumed
    started.mkdir()
    datagen.generate("arap", started, 1, mesh=tiny, progress=False)
    (started / "dataset.json").unlink()
    (started / "manifest.json").unlink()
    assert datagen.generate("arap", started, 2, mesh=tiny, progress=False)["skipped"] == 1  # sample 0 kept


@pytest.mark.parametrize("kwargs, message", [
    ({"shard": "0/2"}, "--shard"), ({"shard": "3/2"}, "--shard"), ({"shard": "1-2"}, "--shard"),
    ({"count": 0}, "count"), ({"count": 10**8}, "count must be an integer from 1 to 10,000,000"), ({"seed": -1}, "seed"),
    ({"options": {"max_iteration": 5}}, "unknown option"), ({"options": {"tolerance": 0.0}}, "tolerance"),
    ({"options": {"max_displacement": -1.0}}, "max_displacement"), ({"resolution": "coarse"}, "not both"),
    # 1e300 diagonals overflowed the ARAP energy and dropped every sample
    ({"options": {"max_displacement": 1e300}}, "max_displacement must be from 0 to 1 bounding-box diagonals, got 1e"),
])
def test_bad_options_are_one_line_errors(tiny, tmp_path, kwargs, message):
    with pytest.raises(OptionsError, match=message):
        datagen.generate("arap", tmp_path, **{"count": 1, "mesh": tiny, "progress": False, **kwargs})


def test_shard_parsing():
    assert datagen.parse_shard("3/8") == (2, 8) and datagen.parse_shard("1/1") == (0, 1)


# ---------------------------------------------------------------- pose

def test_bone_transforms_keep_joints_connected():
    names, heads, _, parents = datagen._skeleton()
    pose = np.random.default_rng(0).uniform(-1, 1, len(datagen.POSE_PARAMETERS))
    R, t = datagen.bone_transforms(pose)
    assert np.allclose(np.einsum("bij,bkj->bik", R, R), np.eye(3)) and np.allclose(np.linalg.det(R), 1.0)
    for b, p in enumerate(parents):
        if p >= 0:  # a bone's head joint moves with its parent
            assert np.allclose(R[b] @ heads[b] + t[b], R[p] @ heads[b] + t[p])
    R0, t0 = datagen.bone_transforms(np.zeros(len(datagen.POSE_PARAMETERS)))
    assert np.array_equal(R0, np.tile(np.eye(3), (len(names), 1, 1))) and not t0.any()


@pytest.mark.parametrize("name, bone, coordinate, sign", [
    ("root_pitch", "head", 1, 1), ("root_yaw", "head", 2, -1), ("neck_pitch", "head", 1, 1),
    ("tail_pitch", "tail_tip", 1, 1), ("hip_swing_fl", "lower_leg_fl", 0, 1),
    ("knee_bend_fl", "lower_leg_fl", 0, -1), ("knee_bend_br", "lower_leg_br", 0, 1),
])
def test_pose_parameter_signs_are_as_documented(name, bone, coordinate, sign):
    """A positive angle moves the tail end of ``bone`` (snout, tail tip, ankle) the documented way."""
    names, _, tails, _ = datagen._skeleton()
    pose = np.zeros(len(datagen.POSE_PARAMETERS))
    pose[[p["name"] for p in datagen.POSE_PARAMETERS].index(name)] = 0.3
    R, t = datagen.bone_transforms(pose)
    b = names.index(bone)
    assert sign * ((R[b] @ tails[b] + t[b])[coordinate] - tails[b][coordinate]) > 0.01


def test_pose_parameters_are_plain_data():
    names = [p["name"] for p in datagen.POSE_PARAMETERS]
    assert len(set(names)) == len(names)
    bones = {b for b in datagen._skeleton()[0]}
    for p in datagen.POSE_PARAMETERS:
        assert p["bone"] in bones and p["min_deg"] <= 0.0 <= p["max_deg"]
        assert np.linalg.norm(p["axis"]) == 1.0


def pose_problem(V, F):
    options = datagen.PoseOptions()
    problem = datagen.PoseProblem(V, options.core_radius, options.core_gap)
    return problem, datagen.ArapSolver(V, F, problem.b, options)


def test_zero_pose_gives_the_rest_shape(source):
    V, F = source
    problem, solver = pose_problem(V, F)
    solution = solver.solve(*problem.constraints(np.zeros(len(datagen.POSE_PARAMETERS))))
    assert solution.converged and np.allclose(solution.X, V, rtol=0, atol=1e-5 * datagen.bbox_diagonal(V))


def test_a_root_rotation_moves_the_whole_mesh_rigidly(source):
    V, F = source
    problem, solver = pose_problem(V, F)
    pose = np.zeros(len(datagen.POSE_PARAMETERS))
    pose[[p["name"] for p in datagen.POSE_PARAMETERS].index("root_yaw")] = 0.4
    solution = solver.solve(*problem.constraints(pose))
    R, t = datagen.bone_transforms(pose)
    rigid = V @ R[0].T + t[0]
    assert solution.converged and np.allclose(solution.X, rigid, rtol=0, atol=1e-5 * datagen.bbox_diagonal(V))


def test_pose_generator_writes_valid_samples(tiny, tmp_path, source):
    V, F = source
    summary = datagen.generate("pose", tmp_path, 3, seed=5, mesh=tiny, progress=False)
    data = Dataset(tmp_path, kind="pose")
    params = data.z_spec["parameters"]
    assert [p["name"] for p in params] == [p["name"] for p in datagen.POSE_PARAMETERS]
    assert all(p["default"] == 0.0 for p in params)
    lo, hi = np.array([p["min"] for p in params]), np.array([p["max"] for p in params])
    problem, _ = pose_problem(V, F)
    assert len(data.indices()) >= 2 and all(r["iterations"] < 500 for r in summary["computed"])
    for k in data.indices():
        s = data.sample(k)
        assert np.all((lo <= s["z"]) & (s["z"] <= hi)) and s["rel_change"] < 1e-6
        bc, _ = problem.constraints(s["z"])
        assert np.array_equal(s["X"][problem.b], bc)


def test_pose_needs_the_critter(tmp_path):
    save_mesh(tmp_path / "ball.obj", *sphere(2))
    with pytest.raises(MeshError, match=r"ball.obj: pose: not the critter \(its vertices lie far from"):
        datagen.generate("pose", tmp_path / "out", 1, mesh=str(tmp_path / "ball.obj"), progress=False)
    armadillo = Path(__file__).resolve().parents[2] / "shared/meshes/deform/libigl-tutorial-data/armadillo.obj"
    if armadillo.exists():  # in the critter's frame, a bone or two short of fitting its skeleton
        with pytest.raises(MeshError, match="pose: not the critter"):
            datagen.generate("pose", tmp_path / "out", 1, mesh=str(armadillo), progress=False)
    with pytest.raises(OptionsError, match="arap only"):
        datagen.generate("pose", tmp_path / "out", 1, handles='{"a": [0]}', progress=False)


# ---------------------------------------------------------------- reader

def test_reader_api(arap_set):
    out, _ = arap_set
    data = Dataset(out)
    V, F = data.source()
    assert V.shape[1] == 3 and F.dtype == np.int64
    manifest = data.manifest()
    assert manifest["n_ok"] + manifest["n_dropped"] == 4 and manifest["n_missing"] == manifest["n_corrupt"] == 0
    assert [r["index"] for r in manifest["samples"]] == list(data.indices())
    assert all(set(r) == {"index", "iterations", "rel_change", "energy"} for r in manifest["samples"])
    train, val = data.split(0.5, seed=1)
    assert np.array_equal(np.sort(np.concatenate([train, val])), data.indices())
    assert not set(train) & set(val)
    assert all(np.array_equal(a, b) for a, b in zip(data.split(0.5, seed=1), (train, val)))
    s = data.sample(int(data.indices()[0]))
    assert s["z"].dtype == s["X"].dtype == np.float64 and s["iterations"].dtype == np.int64


def test_split_does_not_depend_on_which_samples_exist(arap_set, tmp_path):
    out = tmp_path / "set"
    shutil.copytree(arap_set[0], out)
    _, val = Dataset(out).split(0.5, seed=0)
    for k in Dataset(out).indices()[:1]:
        sample_path(out, int(k)).unlink()
    _, val_fewer = Dataset(out).split(0.5, seed=0)
    assert set(val_fewer) <= set(val)
    with pytest.raises(OptionsError):
        Dataset(out).split(1.5)


def test_reader_errors_name_the_file(arap_set, tmp_path):
    out = tmp_path / "set"
    shutil.copytree(arap_set[0], out)
    spec_path = out / "dataset.json"
    spec = json.loads(spec_path.read_text())
    with pytest.raises(DatasetError, match="expected 'pose'"):
        Dataset(out, kind="pose")
    with pytest.raises(DatasetError, match=r"missing\.json|no such file"):
        Dataset(tmp_path / "nothing")
    cases = [(b"{not json", "not readable JSON"), (json.dumps({**spec, "format": "zip"}).encode(), "not an NJF data set"),
             (json.dumps({**spec, "version": 7}).encode(), "version 7"),
             (json.dumps({**spec, "kind": "morph"}).encode(), "unknown data set kind"),
             (json.dumps({**spec, "seed": "x"}).encode(), "seed"),
             (json.dumps({**spec, "z": {"kind": "handles", "handles": []}}).encode(), "'z'")]
    for text, message in cases:
        spec_path.write_bytes(text)
        with pytest.raises(DatasetError, match=message) as err:
            Dataset(out)
        assert str(spec_path) in str(err.value)
    spec_path.write_text(json.dumps(spec))
    data = Dataset(out)
    k = int(data.indices()[0])
    path = sample_path(out, k)
    path.write_bytes(path.read_bytes()[:-40])
    with pytest.raises(DatasetError, match="corrupt or truncated") as err:
        data.sample(k)
    assert str(path) in str(err.value)
    with pytest.raises(DatasetError, match="no such sample"):
        data.sample(999)
    assert data.manifest()["n_corrupt"] == 1
    V, F = data.source()
    save_mesh(out / "source.obj", V * 2.0, F)
    with pytest.raises(DatasetError, match="does not match the mesh_hash"):
        data.source()


def test_a_sample_that_is_a_named_pipe_is_refused(arap_set, tmp_path):
    """A named pipe in place of a sample file: the sample reader opened it with a plain ``open()``, and
    ``eval --data`` blocked forever waiting for a writer. It is refused unread, as a corrupt sample naming the file."""
    out = tmp_path / "set"
    shutil.copytree(arap_set[0], out)
    data = Dataset(out)
    k = int(data.indices()[0])
    path = sample_path(out, k)
    path.unlink()
    os.mkfifo(path)
    with time_limit(20), pytest.raises(DatasetError) as err:
        data.sample(k)
    assert str(err.value) == f"{path}: not a regular file (a named pipe), not a sample file"
    with time_limit(20):
        assert data.manifest()["corrupt"] == [{"index": k, "error": str(err.value)}]


def test_samples_training_cannot_use_are_refused_naming_the_file(arap_set, tmp_path):
    """A code or target of 1e300 is finite in float64 but not in float32, the type training keeps: a code of 1e300
    trained an epoch on infinities and wrote a model, a target of 1e300 made ``eval --json`` print ``NaN``. A target
    with all its vertices at one point has no extent, and its L2-V (relative to it) was infinite. Each is refused
    when the data set's sample is read, naming the file; a target that only lies in a plane is a target."""
    out = tmp_path / "set"
    shutil.copytree(arap_set[0], out)
    data = Dataset(out)
    k = int(data.indices()[0])
    path = sample_path(out, k)
    good = data.sample(k)
    flat = good["X"] * [1.0, 1.0, 0.0]
    for z, X, problem in ((np.r_[1e300, good["z"][1:]], good["X"], "z not finite in float32: values beyond +-3.4e38"),
                          (good["z"], np.r_[[[1e300, 0.0, 0.0]], good["X"][1:]],
                           "X not finite in float32: values beyond +-3.4e38"),
                          (good["z"], np.full_like(good["X"], 0.25), "X with all vertices at one point"),
                          (good["z"], flat, None)):
        write_sample(path, z, X, 1, 0.0, 0.0)
        if problem is None:
            assert np.array_equal(data.sample(k)["X"], X)
            continue
        with pytest.raises(DatasetError) as err:
            data.sample(k)
        assert str(err.value) == f"{path}: corrupt sample ({problem})"


def test_sample_files_are_checked(tmp_path):
    path = tmp_path / "000000.npz"
    write_sample(path, np.zeros(3), np.zeros((4, 3)), 5, 1e-7, 0.5)
    assert read_sample(path, 3, 4)["iterations"] == 5
    with pytest.raises(DatasetError, match="expected"):
        read_sample(path, 6)
    np.savez(path, z=np.zeros(3), X=np.zeros((4, 3)))
    with pytest.raises(DatasetError, match="missing iterations"):
        read_sample(path, 3)
    np.savez(path, z=np.full(3, np.nan), X=np.zeros((4, 3)), iterations=np.int64(1), rel_change=0.0, energy=0.0)
    with pytest.raises(DatasetError, match="non-finite"):
        read_sample(path, 3)
    path.write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(DatasetError, match="corrupt"):
        read_sample(path, 3)


# ---------------------------------------------------------------- command line

def parser():
    p = argparse.ArgumentParser(prog="main.py")
    datagen.add_parser(p.add_subparsers(dest="command"))
    return p


def test_command_line(tiny, tmp_path, capsys):
    args = parser().parse_args(["generate", "arap", "--out", str(tmp_path), "--count", "2", "--seed", "1",
                                "--shard", "1/1", "--mesh", tiny, "--max-displacement", "0.1",
                                "--max-iterations", "500", "--tolerance", "1e-4", "--quiet"])
    assert args.func(args) == 0
    assert "2 computed" in capsys.readouterr().out
    assert Dataset(tmp_path).spec["params"] == {"mesh": "critter.obj", "max_iterations": 500, "tolerance": 1e-4,
                                                 "max_displacement": 0.1}
    args = parser().parse_args(["generate", "pose", "--out", str(tmp_path / "p"), "--shard", "9/2", "--quiet"])
    with pytest.raises(NJFError, match="--shard"):
        args.func(args)
    with pytest.raises(SystemExit):
        parser().parse_args(["generate", "pose", "--out", "x", "--handles", "{}"])
