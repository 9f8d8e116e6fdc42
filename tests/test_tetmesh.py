"""Tests of the volumetric ARAP ground truth: TetGen's filling of a closed surface (njf/tetmesh.py) and the
elements energy on it (njf.datagen.ArapSolver with ``energy="volumetric"``)."""
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from njf import datagen, tetmesh
from njf.errors import MeshError, NJFError
from njf.mesh import load_checked
from njf.metrics import inverted_3d
from njf.shapes import critter, critter_handle_regions, save_mesh, sphere

from app.groundtruth import GroundTruthSolver, Problem


@pytest.fixture(scope="module")
def coarse():
    return critter("coarse")


@pytest.fixture(scope="module")
def filled(coarse):
    return tetmesh.tetrahedralize(*coarse, "critter")


@pytest.fixture(scope="module")
def volumetric(coarse):
    V, F = coarse
    problem = datagen.HandleProblem(V, critter_handle_regions(V), 0.25)
    return problem, datagen.ArapSolver(V, F, problem.b, datagen.ArapOptions(energy="volumetric"), "volumetric")


def _enclosed_volume(V, F):
    """The volume a closed, outward-oriented surface encloses (divergence theorem)."""
    return float(np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6.0)


def _tet_volumes(nodes, T):
    return np.linalg.det(nodes[T[:, :3]] - nodes[T[:, 3:]]) / 6.0


def test_the_tetrahedra_fill_the_surface_exactly_and_keep_it(coarse, filled):
    V, F = coarse
    nodes, T = filled
    np.testing.assert_array_equal(nodes[:len(V)], V)
    assert len(nodes) > len(V)  # quality needs interior nodes
    volumes = _tet_volumes(nodes, T)
    assert volumes.min() > 0
    assert volumes.sum() == pytest.approx(_enclosed_volume(V, F), rel=1e-9)
    # Every surface triangle is a face of exactly one tetrahedron (the surface is not split), and no other face of
    # a tetrahedron lies on just one tetrahedron (nothing sticks out).
    faces = np.sort(np.concatenate([T[:, [1, 2, 3]], T[:, [0, 2, 3]], T[:, [0, 1, 3]], T[:, [0, 1, 2]]]), axis=1)
    unique, count = np.unique(faces, axis=0, return_counts=True)
    np.testing.assert_array_equal(unique[count == 1], np.unique(np.sort(F, axis=1), axis=0))


def test_an_open_surface_is_refused_with_its_boundary_counted(coarse):
    V, F = sphere(2)
    with pytest.raises(MeshError, match=r"^cap\.obj: volumetric ARAP needs a closed surface .* 1 boundary loop$"):
        tetmesh.tetrahedralize(V, F[1:], "cap.obj")


def test_a_self_intersecting_surface_is_one_line_not_a_crash(tmp_path, monkeypatch):
    # TetGen aborts on it (malloc(): invalid size); in the child process that is a message. It leaves
    # tetgen-tmpfile_skipped.* files in its working directory, which is not the user's.
    monkeypatch.chdir(tmp_path)
    V, F = sphere(2)
    V2 = np.concatenate([V, V + [0.3, 0.0, 0.0]])
    F2 = np.concatenate([F, F + len(V)])
    with pytest.raises(MeshError) as err:
        tetmesh.tetrahedralize(V2, F2, "two.obj")
    message = str(err.value)
    assert message.startswith("two.obj: TetGen ") and "self-intersecting" in message and "\n" not in message
    assert list(tmp_path.iterdir()) == []


def test_without_tetgen_the_volumetric_energy_says_what_installs_it(coarse, monkeypatch):
    real = tetmesh.importlib.util.find_spec
    monkeypatch.setattr(tetmesh.importlib.util, "find_spec", lambda name: None if name == "tetgen" else real(name))
    with pytest.raises(NJFError, match=r"^volumetric ARAP needs the tetgen package \(pip install tetgen"):
        tetmesh.tetrahedralize(*coarse)


def test_the_volumetric_energy_keeps_the_rest_shape_and_every_iteration_lowers_it(coarse, volumetric):
    V, F = coarse
    problem, solver = volumetric
    assert datagen.rest_drift(solver, V, F, problem) < 1e-6  # per-vertex spokes on tetrahedra: 0.13
    bc, U0 = problem.constraints(problem.sample_z(np.random.default_rng([1, 4])))
    U = solver._start(bc, U0)
    energies = [solver.energy(U)]
    for _ in range(40):
        U = datagen.igl.arap_solve(bc, solver._data, U)
        energies.append(solver.energy(U))
    assert np.all(np.diff(energies) <= 1e-12 * energies[0])
    assert energies[-1] < 0.5 * energies[1]


def test_the_energy_is_the_volume_weighted_distance_of_each_deformation_gradient_from_a_rotation(coarse, volumetric):
    # sum_e w_e |d_e - R_t r_e|^2 over a tetrahedron's six cotangent-weighted edges = vol_t |F_t - R_t|^2 for its
    # linear map F_t: the elements energy of the paper's volumetric ARAP, whatever the signs of the weights
    problem, solver = volumetric
    nodes, T = solver.nodes, solver.elements
    rng = np.random.default_rng(0)
    U = nodes @ Rotation.random(random_state=1).as_matrix().T + 0.05 * rng.normal(size=nodes.shape)
    Dm = nodes[T[:, :3]] - nodes[T[:, 3:]]
    Ds = U[T[:, :3]] - U[T[:, 3:]]
    Fg = np.transpose(Ds, (0, 2, 1)) @ np.linalg.inv(np.transpose(Dm, (0, 2, 1)))
    W, _, Vt = np.linalg.svd(Fg)
    W[:, :, 2] *= np.sign(np.linalg.det(W @ Vt))[:, None]
    volumes = np.abs(np.linalg.det(Dm)) / 6.0
    direct = float(volumes @ np.sum((Fg - W @ Vt) ** 2, axis=(1, 2)))
    assert solver.energy(U) == pytest.approx(direct, rel=1e-9)


def test_moving_every_handle_rigidly_moves_the_whole_volume_rigidly(coarse, volumetric):
    V, F = coarse
    problem, solver = volumetric
    R = Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()
    moved = V @ R.T + [0.3, -0.1, 0.2]
    solution = solver.solve(moved[problem.b], V)
    assert solution.converged
    # to the single-precision rotation fits' accuracy; a non-rigid solve is off by 1e-2
    size = np.ptp(V, axis=0).max()
    np.testing.assert_allclose(solution.X, moved, atol=5e-5 * size)
    np.testing.assert_allclose(solution.state[len(V):], solver.nodes[len(V):] @ R.T + [0.3, -0.1, 0.2],
                               atol=5e-5 * size)


def test_the_viewer_ground_truth_in_chunks_is_the_one_solve(coarse, volumetric):
    # Each chunk continues from the previous chunk's whole state, interior nodes included; restarting the interior
    # from rest each chunk would change the iterates.
    V, F = coarse
    problem, solver = volumetric
    z = problem.sample_z(np.random.default_rng([1, 5]))
    whole = solver.solve(*problem.constraints(z))
    rests = problem.rest
    gt = GroundTruthSolver(Problem(V=V, F=F, mode="handles", regions=critter_handle_regions(V), rests=rests,
                                   parameters=(), options=datagen.ArapOptions(energy="volumetric")), chunk=10)
    result = gt.solve(z)
    assert result.converged and result.iterations == whole.iterations
    np.testing.assert_array_equal(result.X, whole.X)


def test_generate_arap_volumetric_records_the_energy_and_stores_the_surface_of_the_solve(tmp_path):
    out = tmp_path / "set"
    options = {"energy": "volumetric", "max_displacement": 0.1}
    summary = datagen.generate("arap", out, 2, seed=1, options=options, progress=False)
    spec = json.loads((out / "dataset.json").read_text())
    assert spec["params"]["energy"] == "volumetric"
    V, F, _, _ = load_checked(out / "source.obj")  # the samples are of the mesh as written (8 decimals)
    problem = datagen.HandleProblem(V, critter_handle_regions(V), 0.1)
    solver = datagen.ArapSolver(V, F, problem.b, datagen.ArapOptions(**options), "volumetric")
    kept = sorted(out.glob("samples/*.npz"))
    assert len(summary["computed"]) == 2 and len(kept) + len(list(out.glob("samples/*.dropped.json"))) == 2
    assert kept
    for path in kept:
        with np.load(path) as s:
            z, X = s["z"], s["X"]
        np.testing.assert_array_equal(X, solver.solve(*problem.constraints(z)).X)
        assert not inverted_3d(F, X, V).any()


def test_a_pose_that_turns_the_whole_critter_stays_rigid_and_the_interior_starts_near_the_turn(coarse):
    # root_yaw alone turns every bone with the spine, so the answer is that turn, interior nodes included. Each interior
    # node starts moved as its nearest surface vertex is (a translation: near, not at, the turn): 28 iterations on
    # the coarse critter, against 58 with the interior started at rest.
    V, F = coarse
    problem = datagen.PoseProblem(V, 0.1, 0.02)
    solver = datagen.ArapSolver(V, F, problem.b, datagen.PoseOptions(energy="volumetric"), "volumetric")
    z = np.zeros(len(datagen.POSE_PARAMETERS))
    z[[p["name"] for p in datagen.POSE_PARAMETERS].index("root_yaw")] = np.radians(30.0)
    bc, U0 = problem.constraints(z)
    solution = solver.solve(bc, U0)
    from_rest = solver.solve(bc, np.concatenate([U0, solver.nodes[len(V):]]))
    R, t = datagen.bone_transforms(z)
    size = np.ptp(V, axis=0).max()
    assert solution.converged and solution.iterations < 0.75 * from_rest.iterations
    np.testing.assert_allclose(solution.X, V @ R[0].T + t[0], atol=2e-5 * size)
    np.testing.assert_allclose(solution.state[len(V):], solver.nodes[len(V):] @ R[0].T + t[0], atol=2e-5 * size)


def test_generate_volumetric_refuses_an_open_mesh_once_named_before_writing(tmp_path):
    V, F = sphere(2)
    save_mesh(tmp_path / "cap.obj", V, F[1:])
    with pytest.raises(MeshError) as err:
        datagen.generate("arap", tmp_path / "set", 1, mesh=str(tmp_path / "cap.obj"),
                         handles='{"a": [0, 1], "b": [5, 6]}', options={"energy": "volumetric"}, progress=False)
    assert str(err.value) == (f"{tmp_path / 'cap.obj'}: volumetric ARAP needs a closed surface to fill with "
                              "tetrahedra; it has 1 boundary loop")
    assert not (tmp_path / "set").exists()
