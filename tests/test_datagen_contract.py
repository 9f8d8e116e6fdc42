"""njf/datagen.py: what the generators' documentation promises, checked by numbers (tests that a plausible
bug in the seeds, the convergence test, the handle draws, the poses or the folder claim would fail)."""
import json

import igl
import numpy as np
import pytest

from njf import datagen, uvdata
from njf.dataset import Dataset
from njf.errors import OptionsError
from njf.mesh import load_checked
from njf.shapes import critter, critter_handle_regions, patch, save_mesh, sphere, two_spheres

FAST = {"tolerance": 1e-4}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The small critter of test_datagen (about 2K triangles), saved as OBJ, and its arrays as read back."""
    path = tmp_path_factory.mktemp("mesh") / "critter.obj"
    save_mesh(path, *critter(target_faces=2000))
    V, F, _, _ = load_checked(path)
    return str(path), V, F


@pytest.fixture(scope="module")
def small_set(tiny, tmp_path_factory):
    """An ARAP set of 3 samples (seed 7, default tolerance, handles moved by up to 0.1 diagonals: none folds) on the
    tiny critter (read only)."""
    out = tmp_path_factory.mktemp("probe") / "set"
    datagen.generate("arap", out, 3, seed=7, mesh=tiny[0], options={"max_displacement": 0.1}, progress=False)
    return out


def _problem_of(data, V):
    regions = {h["name"]: np.array(h["region"], dtype=np.int64) for h in data.z_spec["handles"]}
    return datagen.HandleProblem(V, regions, data.spec["params"].get("max_displacement", 0.25))


def _energies(solver, bc, U0, steps):
    """E_0 (the guess with the constraints imposed) .. E_steps, one libigl iteration at a time, and the iterates."""
    U = np.array(U0, dtype=np.float64)
    U[solver.b] = bc
    energies, iterates = [solver.energy(U)], [U]
    for _ in range(steps):
        U = solver.iterate(bc, U, 1)
        energies.append(solver.energy(U))
        iterates.append(U)
    return energies, iterates


def _floor(V, F):
    """1e-6 sum_ij |w_ij| |v_i - v_j|^2 over the cotangent matrix's off-diagonal entries (the module docstring)."""
    L = igl.cotmatrix(V, F).tocoo()
    off = L.row != L.col
    return 1e-6 * float(np.abs(L.data[off]) @ np.sum((V[L.row[off]] - V[L.col[off]]) ** 2, axis=1))


# ---------------------------------------------------------------- seeds and reproducibility

def test_sample_k_draws_its_code_from_default_rng_seed_k(small_set, tiny):
    """``Sample k draws only from np.random.default_rng([seed, k])``: its ``z`` is the handle draw of that generator
    (seed + k, or [k, seed], gave other codes that every same-seed comparison still accepted)."""
    data = Dataset(small_set)
    V, _ = data.source()
    problem = _problem_of(data, V)
    assert list(data.indices()) == [0, 1, 2]
    for k in data.indices():
        z = problem.sample_z(np.random.default_rng([7, int(k)]))
        np.testing.assert_array_equal(data.sample(k)["z"], z)


def test_a_sample_is_the_converged_solve_of_its_code_iteration_for_iteration(small_set):
    """A sample's ``X`` is what a fresh solver gives for its ``z``, bit for bit, and exactly ``iterations`` libigl
    iterations from the rest shape: the iteration count is not off by one, and the rest-shape check (which runs 200
    iterations in one call) leaves the generator's solver at one iteration per step."""
    data = Dataset(small_set)
    V, F = data.source()
    problem = _problem_of(data, V)
    solver = datagen.ArapSolver(V, F, problem.b, datagen.ArapOptions())
    assert len(data.indices()) == 3
    for k in data.indices():
        s = data.sample(k)
        bc, U0 = problem.constraints(s["z"])
        fresh = solver.solve(bc, U0)
        assert fresh.converged and int(s["iterations"]) == fresh.iterations > 1
        np.testing.assert_array_equal(s["X"], fresh.X)
        np.testing.assert_array_equal(s["X"], solver.iterate(bc, U0, int(s["iterations"])))
        assert not np.array_equal(s["X"], solver.iterate(bc, U0, int(s["iterations"]) - 1))
        assert float(s["rel_change"]) == fresh.rel_change and float(s["energy"]) == fresh.energy


# ---------------------------------------------------------------- the convergence test

def test_the_solve_stops_at_the_first_relative_change_below_the_tolerance(tiny):
    """``|E_{k-1} - E_k| / max(E_{k-1}, floor) < tolerance``, the first such ``k``; ``E_0`` the initial guess with
    the constraints imposed; the floor 1e-6 times the collapse energy with |w_ij|. Recomputed here independently,
    one iteration at a time, for a displaced sample (denominator E_{k-1}) and a rest one (denominator the floor)."""
    _, V, F = tiny
    problem = datagen.HandleProblem(V, critter_handle_regions(V), 0.25)
    floor = _floor(V, F)
    solver = datagen.ArapSolver(V, F, problem.b, datagen.ArapOptions())
    for z in (problem.sample_z(np.random.default_rng([3, 0])), problem.rest_z):
        bc, U0 = problem.constraints(z)
        solution = solver.solve(bc, U0)
        E, iterates = _energies(solver, bc, U0, solution.iterations)
        rel = [abs(E[k - 1] - E[k]) / max(E[k - 1], floor) for k in range(1, len(E))]
        assert solution.converged and rel[-1] < 1e-6 and all(r >= 1e-6 for r in rel[:-1])
        assert solution.rel_change == rel[-1] and solution.energy == E[-1]
        np.testing.assert_array_equal(solution.X, iterates[-1])
    assert E[-2] < floor  # the rest case divides by the floor
    # one capped iteration from the unconstrained rest shape: E_0 is that of the guess with the targets imposed
    bc, U0 = problem.constraints(problem.sample_z(np.random.default_rng([3, 1])))
    one = solver.solve(bc, U0, max_iterations=1)
    E, _ = _energies(solver, bc, U0, 1)
    assert E[0] > 100 * floor and not one.converged and one.iterations == 1
    assert one.rel_change == abs(E[0] - E[1]) / E[0]


def test_a_non_finite_solution_is_dropped_for_that_reason():
    F = np.array([[0, 1, 2]])
    V = np.eye(3)
    X = V.copy()
    X[1, 2] = np.nan
    reason = datagen._drop_reason(datagen.Solution(X, 7, np.nan, np.nan, False, X), F, V, 1e-6)
    assert reason == "non-finite positions after 7 iterations"
    inf = datagen._drop_reason(datagen.Solution(V, 3, np.nan, np.inf, False, V), F, V, 1e-6)
    assert inf == "non-finite positions after 3 iterations"
    capped = datagen._drop_reason(datagen.Solution(V, 5, 2e-3, 1.0, False, V), F, V, 1e-6)
    assert capped == "not converged: relative energy change 0.002 after 5 iterations (tolerance 1e-06)"


# ---------------------------------------------------------------- handles

def test_handle_displacements_are_uniform_in_the_ball_of_the_radius():
    """Each handle moves by a vector uniform in the ball of radius max_displacement * diagonal: the lengths' cube is
    uniform (an eighth within half the radius, the largest near the radius) and directions show no preference."""
    V, _ = sphere(1)
    problem = datagen.HandleProblem(V, {"a": np.array([0, 1]), "b": np.array([5])}, 0.4)
    radius = 0.4 * datagen.bbox_diagonal(V)
    rng = np.random.default_rng(11)
    d = np.array([problem.sample_z(rng).reshape(-1, 3) - problem.rest for _ in range(3000)]).reshape(-1, 3)
    r = np.linalg.norm(d, axis=1) / radius
    assert r.max() <= 1.0 and r.max() > 0.99
    assert abs(np.mean(r < 0.5) - 1 / 8) < 0.02 and abs(np.mean(r**3 < 0.5) - 0.5) < 0.03
    assert np.abs((d / np.linalg.norm(d, axis=1, keepdims=True)).mean(axis=0)).max() < 0.05


def test_handle_rest_positions_are_the_region_centroids(tiny):
    _, V, _ = tiny
    regions = critter_handle_regions(V)
    problem = datagen.HandleProblem(V, regions, 0.25)
    for h, (name, idx) in zip(problem.z_spec["handles"], regions.items()):
        assert h["name"] == name and h["region"] == idx.tolist()
        np.testing.assert_allclose(h["rest"], V[idx].sum(axis=0) / len(idx), rtol=0, atol=1e-15)


@pytest.mark.parametrize("index", [-1, 12])
def test_handle_indices_outside_the_mesh_are_refused(index):
    """Vertex indices 0..n-1 only: n itself, or -1 (numpy's last vertex), are refused before any solve."""
    with pytest.raises(OptionsError, match=r"^--handles: handle 'a' has vertex indices outside 0\.\.11$"):
        datagen.check_regions({"a": [0, index]}, 12, "--handles")
    assert datagen.check_regions({"a": [0, 11]}, 12, "--handles")["a"].tolist() == [0, 11]


def test_nonrigid_drift_counts_mirrors_and_moves_each_component_on_its_own():
    """A mirror image is no rigid motion (it bends the shape by a diagonal); each component of two spheres may turn
    on its own without counting as a bend."""
    V, F = sphere(1)
    diag = datagen.bbox_diagonal(V)
    assert datagen.nonrigid_drift(V, V * [-1.0, 1.0, 1.0], F) > 0.3 * diag
    W, G = two_spheres(1)
    k = len(W) // 2
    R = np.linalg.qr(np.random.default_rng(2).normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    X = W.copy()
    X[k:] = (W[k:] - W[k:].mean(axis=0)) @ R.T + W[k:].mean(axis=0) + [0.0, 0.5, 0.0]
    assert datagen.nonrigid_drift(W, X, G) < 1e-12
    assert datagen.nonrigid_drift(W, np.r_[W[:k], X[k:] * [1.0, -1.0, 1.0]], G) > 0.1 * datagen.bbox_diagonal(W)


# ---------------------------------------------------------------- poses

def _turn(axis, angle):
    x, y, z = axis
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def test_parameters_of_one_bone_compose_the_first_outermost():
    """root_yaw, root_pitch and root_roll all turn the spine: R = R_yaw R_pitch R_roll (the documented order)."""
    names = [p["name"] for p in datagen.POSE_PARAMETERS]
    pose = np.zeros(len(names))
    angles = {"root_yaw": 0.5, "root_pitch": -0.3, "root_roll": 0.2}
    for name, a in angles.items():
        pose[names.index(name)] = a
    R, t = datagen.bone_transforms(pose)
    expected = _turn((0, 1, 0), 0.5) @ _turn((0, 0, 1), -0.3) @ _turn((1, 0, 0), 0.2)
    np.testing.assert_allclose(R[0], expected, atol=1e-14)
    head = np.array(datagen._skeleton()[1][0])
    np.testing.assert_allclose(R[0] @ head + t[0], head, atol=1e-15)  # the root turns about its head joint


def test_bone_cores_are_near_their_bone_and_clear_of_the_others(tiny):
    """A core vertex is within core_radius of its bone and at least core_gap closer to it than to any other, which
    leaves a free band around each joint (some vertices within the radius are not in a core)."""
    _, V, _ = tiny
    _, heads, tails, _ = datagen._skeleton()
    d = np.empty((len(V), len(heads)))
    for b, (a, c) in enumerate(zip(heads, tails)):
        s = np.clip((V - a) @ (c - a) / ((c - a) @ (c - a)), 0.0, 1.0)
        d[:, b] = np.linalg.norm(V - a - s[:, None] * (c - a), axis=1)
    ordered = np.sort(d, axis=1)
    nearest, core = datagen.bone_cores(V, 0.1, 0.02)
    np.testing.assert_array_equal(nearest, np.argmin(d, axis=1))
    expected = (ordered[:, 0] <= 0.1) & (ordered[:, 1] - ordered[:, 0] >= 0.02)
    np.testing.assert_array_equal(core, expected)
    assert np.sum((ordered[:, 0] <= 0.1) & ~core) > 0.05 * len(V)


# ---------------------------------------------------------------- the folder

def test_a_claimed_source_with_other_faces_is_refused(tiny, tmp_path):
    """The same vertices with the faces in another order are another mesh: a set claimed for the critter refuses it
    (it was taken for the recorded mesh, and the run generated on that one instead of the one asked for)."""
    path, V, F = tiny
    out = tmp_path / "set"
    datagen.generate("arap", out, 1, mesh=path, options=FAST, progress=False)
    save_mesh(tmp_path / "reordered.obj", V, F[::-1])
    with pytest.raises(datagen.ds.DatasetError, match="holds a different mesh than the one requested"):
        datagen.generate("arap", out, 1, mesh=str(tmp_path / "reordered.obj"), options=FAST, progress=False)


def test_a_provisional_source_of_a_failed_start_is_replaced(tiny, tmp_path):
    """Before dataset.json exists, source.obj is provisional: a run with another mesh rewrites it."""
    path, V, F = tiny
    out = tmp_path / "set"
    (out / "samples").mkdir(parents=True)
    save_mesh(out / "source.obj", *sphere(1))
    datagen.generate("arap", out, 1, mesh=path, options=FAST, progress=False)
    V2, F2 = Dataset(out).source()
    np.testing.assert_array_equal(V2, V)
    np.testing.assert_array_equal(F2, F)


# ---------------------------------------------------------------- uv draws

def test_uv_draws_pick_sources_uniformly_seeds_by_area_and_radii_in_diagonals(tmp_path, monkeypatch):
    """Sample k picks a source uniformly, a seed triangle with probability proportional to its area, a radius
    uniform between min_radius and max_radius times the source's diagonal."""
    save_mesh(tmp_path / "a.obj", *patch("saddle", 100))
    save_mesh(tmp_path / "b.obj", *patch("cap", 100))
    options = datagen.UvOptions(min_radius=0.1, max_radius=0.3, min_faces=10)
    job = datagen._UvJob(0, 10, [str(tmp_path / "a.obj"), str(tmp_path / "b.obj")], options)

    class Grower:
        def __init__(self, areas, diagonal):
            self.areas, self.diagonal = np.asarray(areas, dtype=float), diagonal

    job._growers = [Grower([1.0, 3.0, 0.0, 4.0], 2.0), Grower([1.0, 1.0], 10.0)]
    drawn = []

    def fake(grower, label, seed_face, radius, rng, options, features):
        drawn.append((label, seed_face, radius))
        raise uvdata.PatchError("drawn")

    monkeypatch.setattr(uvdata, "uv_sample", fake)
    for k in range(4000):
        assert job.draw(np.random.default_rng([0, k])).dropped == "drawn"
    first = [(f, r) for label, f, r in drawn if label == "a.obj"]
    assert abs(len(first) / len(drawn) - 0.5) < 0.03
    faces = np.bincount([f for f, _ in first], minlength=4) / len(first)
    np.testing.assert_allclose(faces, [1 / 8, 3 / 8, 0.0, 4 / 8], atol=0.03)
    radii = np.array([r for _, r in first]) / 2.0
    assert 0.1 <= radii.min() < 0.105 and 0.295 < radii.max() <= 0.3
    other = np.array([r for label, _, r in drawn if label == "b.obj"]) / 10.0
    assert 0.1 <= other.min() and other.max() <= 0.3 and abs(other.mean() - 0.2) < 0.005


# ---------------------------------------------------------------- resume

BALL_HANDLES = '{"a": [0, 2], "b": [1]}'


def _ball(tmp_path):
    save_mesh(tmp_path / "ball.obj", *sphere(1))
    return str(tmp_path / "ball.obj")


def test_a_shard_removes_only_its_own_stale_temporaries(tmp_path):
    """"A rerun ... removes its shard's stale temporary files": shard 1/2 leaves sample 1's (shard 2/2's) alone."""
    run = dict(mesh=_ball(tmp_path), handles=BALL_HANDLES, options={"tolerance": 1e-4, "max_displacement": 0.05},
               progress=False)
    out = tmp_path / "set"
    datagen.generate("arap", out, 4, seed=1, shard="1/2", **run)
    mine, theirs = out / "samples" / ".000002.npz.ab12.tmp", out / "samples" / ".000003.npz.cd34.tmp"
    mine.write_bytes(b"half")
    theirs.write_bytes(b"half")
    assert datagen.generate("arap", out, 4, seed=1, shard="1/2", **run)["skipped"] == 2
    assert not mine.exists() and theirs.read_bytes() == b"half"


def test_a_resume_removes_a_corrupt_sample_file_it_replaces_with_a_drop_record(tmp_path):
    """A corrupt .npz of a sample that, recomputed, is dropped: the rerun writes the drop record and removes the
    corrupt file (it was left beside the record, and the set counted a corrupt sample ever after)."""
    run = dict(mesh=_ball(tmp_path), handles=BALL_HANDLES, options={"max_iterations": 2}, progress=False)
    out = tmp_path / "set"
    summary = datagen.generate("arap", out, 3, seed=1, **run)
    assert all(r["dropped"].startswith("not converged") for r in summary["computed"])
    dropped_path = datagen.ds.dropped_path(out, 1)
    dropped_path.unlink()
    datagen.ds.sample_path(out, 1).write_bytes(b"PK\x03\x04 a truncated archive")
    again = datagen.generate("arap", out, 3, seed=1, **run)
    assert [r["index"] for r in again["computed"]] == [1] and dropped_path.exists()
    assert not datagen.ds.sample_path(out, 1).exists()
    manifest = Dataset(out).manifest()
    assert (manifest["n_dropped"], manifest["n_corrupt"], manifest["n_ok"]) == (3, 0, 0)
    assert json.loads((out / "manifest.json").read_text())["n_corrupt"] == 0


# ---------------------------------------------------------------- the rest-shape check

def test_the_rest_check_runs_long_enough_to_see_spot_drift():
    """On spot the rest shape is an unstable fixed point of the spokes: 6e-6 after 20 iterations, 1.8e-2 after
    REST_ITERATIONS (200). The check refuses the spokes there, and ``auto`` takes the rims, saying so."""
    from conftest import shared_mesh

    V, F = shared_mesh("deform/common-3d-test-models/spot.obj")
    regions = {"low": np.argsort(V[:, 1])[:20], "high": np.argsort(-V[:, 1])[:20]}
    problem = datagen.HandleProblem(V, regions, 0.25)
    solver, note = datagen.check_rest_kept(V, F, problem, datagen.ArapOptions(), "spot.obj")
    assert solver.energy_type == "spokes-and-rims"
    assert note.startswith("spot.obj: libigl's ARAP (spokes) does not keep this mesh's rest shape: with every handle "
                           "at rest it bends it by up to 0.018 of the bounding-box diagonal")


def test_a_rest_drift_of_two_thousandths_is_too_much(monkeypatch):
    """REST_DRIFT_MAX is a pixel of a 1000-pixel view: a drift of 2e-3 of the diagonal refuses the spokes (``auto``
    takes rims that keep the shape to 5e-4), one of 9e-4 keeps them."""
    V, F = sphere(1)
    problem = datagen.HandleProblem(V, {"a": np.array([0]), "b": np.array([1])}, 0.25)
    for spokes, expected in ((2e-3, "spokes-and-rims"), (9e-4, "spokes")):
        monkeypatch.setattr(datagen, "rest_drift", lambda solver, V, F, problem, spokes=spokes:
                            spokes if solver.energy_type == "spokes" else 5e-4)
        solver, note = datagen.check_rest_kept(V, F, problem, datagen.ArapOptions(), "ball")
        assert solver.energy_type == expected and (note is None) == (expected == "spokes")
    with pytest.raises(datagen.MeshError, match=r"bends it by up to 0\.002 .*--energy spokes-and-rims keeps it "
                                                r"\(it bends by 0\.0005\)"):
        monkeypatch.setattr(datagen, "rest_drift", lambda solver, V, F, problem:
                            2e-3 if solver.energy_type == "spokes" else 5e-4)
        datagen.check_rest_kept(V, F, problem, datagen.ArapOptions(energy="spokes"), "ball")


# ---------------------------------------------------------------- the command line

def test_the_every_sample_dropped_note_only_when_every_sample_was(monkeypatch, capsys, tmp_path):
    import argparse

    record = {"index": 0, "iterations": 5, "rel_change": 1e-7, "seconds": 0.1, "dropped": None}
    p = argparse.ArgumentParser(prog="main.py")
    datagen.add_parser(p.add_subparsers(dest="command"))
    args = p.parse_args(["generate", "arap", "--out", str(tmp_path / "set"), "--count", "2", "--quiet"])
    for dropped, noted in (([None, "3 inverted triangle(s)"], False), (["3 inverted triangle(s)"] * 2, True)):
        computed = [{**record, "index": k, "dropped": d} for k, d in enumerate(dropped)]
        monkeypatch.setattr(datagen, "generate", lambda *a, **kw: {"shard": "1/1", "skipped": 0, "computed": computed,
                                                                   "seconds": 0.2, "notes": ()})
        assert args.func(args) == 0
        out, err = capsys.readouterr()
        assert out.startswith(f"{tmp_path / 'set'}: shard 1/1: 2 computed ({2 - dropped.count(None)} dropped), "
                              "0 already done")
        assert ("every sample this run computed was dropped" in err) == noted
        if noted:
            assert err.endswith("every sample this run computed was dropped (sample 0: 3 inverted triangle(s)); see "
                                "its samples/*.dropped.json\n")
