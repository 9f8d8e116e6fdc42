"""Losses of eq. (7)-(9), metrics of Tables 1-2, and the centroid features."""
import numpy as np
import pytest
import torch

from njf import metrics
from njf.errors import OptionsError
from njf.features import FeatureOptions, centroid_features, laplacian_eigenpairs, sample_surface, vertex_wks
from njf.losses import center, jacobian_loss, total_loss, vertex_loss
from njf.operators import MeshOperators
from njf.poisson import PoissonSolver
from tests.conftest import time_limit, two_components


def rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def test_vertex_loss_ignores_translation_and_matches_definition(knight):
    V, F = knight
    ops = MeshOperators.build(V, F)
    m = torch.as_tensor(ops.masses)
    X = torch.as_tensor(V)[None]
    assert float(vertex_loss(X, X + torch.tensor([1.0, -2.0, 3.0]), m)) < 1e-20
    Y = X * 1.1
    Xc, Yc = V - ops.masses @ V / ops.masses.sum(), 1.1 * (V - ops.masses @ V / ops.masses.sum())
    expected = (ops.masses * ((Xc - Yc) ** 2).sum(1)).sum()
    assert float(vertex_loss(X, Y, m)) == pytest.approx(expected, rel=1e-12)


def test_center_per_component_matches_solver_centering():
    V, F = two_components()
    s = PoissonSolver(V, F)
    X = torch.as_tensor(V)[None]
    c = center(X, torch.as_tensor(s.ops.masses), torch.as_tensor(s.ops.components), s.ops.n_components)
    np.testing.assert_allclose(c[0].numpy(), s.solve(s.jacobians(V)), atol=1e-9)


def test_total_loss_is_ten_vertex_plus_jacobian(knight):
    V, F = knight
    s = PoissonSolver(*knight)
    rng = np.random.default_rng(0)
    R = torch.as_tensor(rng.standard_normal((1, len(F), 3, 2)))
    J = torch.as_tensor(s.jacobians(V))[None]
    X = torch.as_tensor(s.solve(R.numpy()))
    m, a = torch.as_tensor(s.ops.masses), torch.as_tensor(s.ops.areas)
    loss, parts = total_loss(X, torch.as_tensor(V)[None], R, J, m, a)
    assert float(loss) == pytest.approx(10 * parts["vertex"] + parts["jacobian"])
    expected_j = (s.ops.areas * ((R.numpy()[0] - J.numpy()[0]) ** 2).sum((1, 2))).sum()
    assert float(jacobian_loss(R, J, a)) == pytest.approx(expected_j)


def test_l2_v_of_several_components_is_measured_on_the_whole_meshs_unit_sphere():
    """Each component is centered on its own (the solve leaves their placement open), but the unit sphere is the
    whole mesh's: the scale was one component's, and the same error read 2.2x larger on two spheres."""
    from njf.shapes import two_spheres

    V, F = two_spheres(2)
    ops = MeshOperators.build(V, F)
    noise = 0.01 * np.random.default_rng(0).standard_normal(V.shape)
    radius = 0.55  # the spheres (radius 0.25) are centred at x = -0.3 and 0.3, icosphere vertices at x = ±0.55
    assert metrics.unit_radius(V, ops.masses) == pytest.approx(radius, rel=1e-9)
    expected = 100 * np.linalg.norm(metrics.centered(V + noise, ops.masses, ops.components) -
                                    metrics.centered(V, ops.masses, ops.components), axis=1).mean() / radius
    assert metrics.l2_v(V + noise, V, ops.masses, ops.components) == pytest.approx(expected, rel=1e-12)
    moved = V + (ops.components == 1)[:, None] * np.array([0.3, 0.0, 0.0])
    assert metrics.l2_v(moved, V, ops.masses, ops.components) == pytest.approx(0.0, abs=1e-9)  # placement is free
    assert metrics.unit_radius(V[ops.components == 0], ops.masses[ops.components == 0]) < 0.6 * radius


def test_l2_metrics_analytic(knight):
    V, F = knight
    ops = MeshOperators.build(V, F)
    assert metrics.l2_v(V + 5.0, V, ops.masses) == pytest.approx(0.0, abs=1e-12)
    # Scaling about the centroid by 1.01 moves each vertex by 1% of its radius.
    c = ops.masses @ V / ops.masses.sum()
    r = np.linalg.norm(V - c, axis=1)
    expected = 100 * (0.01 * r).mean() / r.max()
    assert metrics.l2_v(c + 1.01 * (V - c), V, ops.masses) == pytest.approx(expected, rel=1e-9)
    # L2-J: a constant jacobian error E gives 10·‖E‖_F.
    J = np.random.default_rng(0).standard_normal((len(F), 3, 2))
    E = np.array([[0.1, 0], [0, 0.2], [0, 0]])
    assert metrics.l2_j(J + E, J, ops.areas) == pytest.approx(10 * np.linalg.norm(E))
    # L2-N: a rotation by θ about a turns normal n by arccos(cos θ + (1 - cos θ)(n·a)²).
    a, th = np.array([1.0, 2, 3]) / np.sqrt(14), np.pi / 6
    turn = np.degrees(np.arccos(np.cos(th) + (1 - np.cos(th)) * (ops.normals @ a) ** 2))
    expected = (ops.areas * turn).sum() / ops.areas.sum()
    assert metrics.l2_n(F, V @ rotation(a, th).T, V, ops.areas) == pytest.approx(expected, rel=1e-6)
    # about the z axis, normals in the xy plane turn by the full angle
    assert 0 < expected < 30


def test_l2_n_counts_a_collapsed_triangle_as_90_degrees_and_l2_j_refuses_a_batch(knight):
    """One triangle collapsed to a point made L2-N NaN (0/0 normal), and with it an evaluation's mean; a batch
    ``(B, m, d, k)`` given to l2_j mixed its samples' rows into a number that was neither sample's."""
    V, F = knight
    ops = MeshOperators.build(V, F)
    X = V.copy()
    X[F[0]] = X[F[0, 0]]  # triangle 0 collapses; its neighbours turn, so compare with them measured alone
    others = metrics.l2_n(F[1:], X, V, ops.areas[1:]) * ops.areas[1:].sum()
    expected = (others + 90.0 * ops.areas[0]) / ops.areas.sum()
    assert metrics.l2_n(F, X, V, ops.areas) == pytest.approx(expected, rel=1e-12)
    assert metrics.l2_n(F, V, X, ops.areas) == pytest.approx(expected, rel=1e-12)  # either side
    J = np.zeros((2, len(F), 3, 2))
    with pytest.raises(ValueError, match=r"^l2_j takes one map's jacobians"):
        metrics.l2_j(J, J, ops.areas)
    with pytest.raises(ValueError, match=r"^l2_j takes one map's jacobians"):
        metrics.l2_j(J[0], J[0, :-1], ops.areas)


def test_distortion_and_inversions():
    J = np.array([np.diag([2.0, 0.5]), np.diag([1.0, 0.05]), np.diag([1.0, -1.0]), np.eye(2)])
    np.testing.assert_allclose(metrics.distortion(J), [2.0, 20.0, 1.0, 1.0])
    np.testing.assert_array_equal(metrics.inverted_2d(J), [False, False, True, False])
    stats = metrics.distortion_stats(J)
    assert stats == {"distortion_gt": 1, "flips": 1, "distortion_max": 20.0}
    # At the threshold is not above it (σ1 = 2, 1/σ2 = 2); a collapsed triangle (det 0) is not a flip.
    J = np.array([np.diag([2.0, 1.0]), np.diag([1.0, 0.5]), [[1.0, 0.0], [0.0, 0.0]]])
    assert metrics.distortion_stats(J, 2.0) == {"distortion_gt": 1, "flips": 0, "distortion_max": np.inf}


def test_inverted_3d_against_source(knight):
    V, F = knight
    ops = MeshOperators.build(V, F)
    assert not metrics.inverted_3d(F, V, V).any()
    # A rotation or a mirror image of the whole surface folds no triangle.
    assert not metrics.inverted_3d(F, V @ rotation([1, 2, 3], 2.5).T, V).any()
    assert not metrics.inverted_3d(F, V * np.array([1, 1, -1.0]), V).any()
    # Pushing one vertex far through the surface folds its fan over.
    vn = np.zeros_like(V)
    np.add.at(vn, F.ravel(), np.repeat(ops.normals * ops.areas[:, None], 3, axis=0))
    v = 100
    X = V.copy()
    X[v] -= 0.3 * np.ptp(V, axis=0).max() * vn[v] / np.linalg.norm(vn[v])
    flipped = np.flatnonzero(metrics.inverted_3d(F, X, V))
    fan = np.flatnonzero((F == v).any(1))
    assert len(flipped) > 0 and set(flipped) <= set(fan) | set(np.flatnonzero(np.isin(F, F[fan]).any(1)))


def test_wks_invariant_to_rigid_motion_and_scale(knight):
    V, F = knight
    opts = FeatureOptions(wks_dim=20, n_eigen=30)
    w1 = vertex_wks(MeshOperators.build(V, F), opts)
    V2 = 3.0 * V @ rotation([0.3, 1, 0.2], 1.1).T + 7.0
    w2 = vertex_wks(MeshOperators.build(V2, F), opts)
    assert w1.shape == (len(V), 20) and (w1 > 0).all()
    assert np.abs(w1 - w2).max() <= 1e-6 * np.abs(w1).max()


def test_wks_on_multi_component_mesh_skips_constant_modes():
    V, F = two_components()
    w = vertex_wks(MeshOperators.build(V, F), FeatureOptions(wks_dim=10, n_eigen=20))
    assert np.isfinite(w).all() and w.shape == (len(V), 10)


def spheres(scales):
    """One 42-vertex sphere per scale, side by side: a mesh of as many components."""
    from njf.shapes import sphere

    V, F = sphere(1)
    return (np.vstack([s * V + [3.0 * i, 0, 0] for i, s in enumerate(scales)]),
            np.vstack([F + i * len(V) for i in range(len(scales))]))


def test_wks_of_many_components_is_fast():
    """The eigensolver asked for n_eigen pairs plus one constant per component, and identical components repeat
    every eigenvalue: 100 spheres took 59 s, a 3,020-triangle soup over 5 minutes (now 0.1 s and 1 s)."""
    ops = MeshOperators.build(*spheres([1.0] * 300))
    with time_limit(20):
        w = vertex_wks(ops, FeatureOptions())
    assert ops.n_components == 300 and w.shape == (12600, 50) and np.isfinite(w).all()


def big_and_small(permute: bool):
    """A 642-vertex sphere beside a 12-vertex one of a tenth its radius (so of 100x its eigenvalues): the
    per-component eigensolve (over 400 vertices, 2 components); optionally with the vertices shuffled."""
    from njf.shapes import sphere

    V1, F1 = sphere(3)
    V2, F2 = sphere(0, radius=0.05)
    V, F = np.vstack([V1, V2 + [2.0, 0, 0]]), np.vstack([F1, F2 + len(V1)])
    if permute:
        perm = np.random.default_rng(0).permutation(len(V))
        V, F = V[perm], np.argsort(perm)[F]
    return MeshOperators.build(V, F)


@pytest.mark.parametrize("mesh, k", [("twelve spheres", 40), ("big and small", 10), ("big and small, shuffled", 10)])
def test_eigenpairs_of_several_components_are_those_of_the_whole_mesh(mesh, k):
    """Solved per component (meshes of 400 vertices or more), the lowest pairs are the whole mesh's: its dense
    generalized eigenproblem's values, with M-orthonormal eigenvectors and their residuals. With the components'
    vertices interleaved each eigenvector still lands on its own component's vertices (rows not mapped back
    passed), and the small sphere (100x the eigenvalues) is in none of the 10 lowest."""
    import scipy.linalg

    ops = MeshOperators.build(*spheres(np.linspace(1.0, 1.3, 12))) if mesh == "twelve spheres" else \
        big_and_small("shuffled" in mesh)
    assert ops.n_vertices >= 400 and ops.n_components == (12 if mesh == "twelve spheres" else 2)
    lam, phi = laplacian_eigenpairs(ops, k)
    M = ops.masses / ops.masses.sum()
    dense = scipy.linalg.eigh(ops.laplacian.toarray(), np.diag(M), eigvals_only=True)
    np.testing.assert_allclose(lam, dense[ops.n_components:ops.n_components + k], rtol=1e-8)
    np.testing.assert_allclose(phi.T @ (M[:, None] * phi), np.eye(k), atol=1e-8)
    np.testing.assert_allclose(ops.laplacian @ phi, M[:, None] * phi * lam, atol=1e-8 * lam.max())
    if mesh != "twelve spheres":
        small = ops.components == ops.components[np.argmin(ops.masses)]
        assert np.abs(phi[small]).max() == 0  # the small sphere's 12 vertices are in none of them


def test_centroid_features_and_samples(knight):
    V, F = knight
    ops = MeshOperators.build(V, F)
    wks = vertex_wks(ops, FeatureOptions(wks_dim=12, n_eigen=20))
    C = centroid_features(ops, wks)
    assert C.shape == (len(F), 18) and C.dtype == np.float32
    np.testing.assert_allclose(C[:, :3], V[F].mean(1), rtol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(C[:, 3:6], axis=1), 1.0, rtol=1e-6)
    S = sample_surface(ops, wks, 1024)
    assert S.shape == (1024, 18)
    np.testing.assert_array_equal(S, sample_surface(ops, wks, 1024))  # reproducible
    lo, hi = V.min(0) - 1e-9, V.max(0) + 1e-9
    assert ((S[:, :3] >= lo) & (S[:, :3] <= hi)).all()


@pytest.mark.parametrize("settings, message", [
    ({"wks_dim": 1025}, "wks_dim must be an integer from 0 to 1,024, got 1025"),
    ({"wks_dim": -1}, "wks_dim must be"),
    ({"wks_dim": 8.0}, "wks_dim must be"),
    ({"n_eigen": 0}, "n_eigen must be an integer from 1 to 1,024, got 0"),
    ({"n_eigen": 10**8}, "n_eigen must be"),
    ({"wks_variance": float("nan")}, "wks_variance must be a positive number"),
    ({"wks_variance": 0}, "wks_variance must be a positive number"),
])
def test_feature_settings_out_of_range_are_refused(settings, message):
    with pytest.raises(OptionsError, match=message):
        FeatureOptions(**settings)
    assert FeatureOptions(wks_dim=0, n_eigen=1).dim == 6 and FeatureOptions(wks_dim=1024, n_eigen=1024).dim == 1030


# ---------------------------------------------------------------------------
# njf.evaluate: the numbers of one map and the tolerances at its boundaries (the rest of eval is tested in
# test_train.py)


def solved(V, F):
    """What :func:`njf.evaluate.map_metrics` takes of a prepared mesh: its operators and its solver."""
    from types import SimpleNamespace

    solver = PoissonSolver(V, F)
    return SimpleNamespace(ops=solver.ops, solver=solver)


@pytest.mark.parametrize("corner", [2, 6])
def test_a_triangle_folded_onto_its_neighbour_is_the_one_flip(corner):
    """The 2 x 2 unit squares of a 3 x 3 grid, 8 triangles; the one triangle at a corner folded over its inner edge
    (the corner reflected across it): it is the only flip, 1 of 8; it turned by 180 degrees (L2-N 180 / 8), its
    jacobian by a reflection (|R - I| = 2: L2-J 10 * 2 / 8), and the corner moved by sqrt(2) (L2-V 100 * 31 / 216)."""
    from njf.evaluate import map_metrics

    V = np.array([[x, y, 0.0] for y in range(3) for x in range(3)])
    F = np.array([f for j in range(2) for i in range(2)
                  for f in ([3 * j + i, 3 * j + i + 1, 3 * j + i + 4], [3 * j + i, 3 * j + i + 4, 3 * j + i + 3])])
    (face,) = np.flatnonzero((F == corner).any(axis=1))
    a, b = (v for v in F[face] if v != corner)
    X = V.copy()
    X[corner] = V[a] + V[b] - V[corner]
    assert np.flatnonzero(metrics.inverted_3d(F, X, V)).tolist() == [face]
    mesh = solved(V, F)
    numbers = map_metrics(mesh, X, V, mesh.solver.jacobians(V))
    assert numbers["flips"] == 1 and numbers["flips_pct"] == 12.5 and numbers["distortion_gt10"] == 0
    assert numbers["L2-N"] == pytest.approx(22.5) and numbers["L2-J"] == pytest.approx(2.5)
    assert numbers["L2-V"] == pytest.approx(100 * 31 / 216)


@pytest.mark.parametrize("scale, above", [(9.99, 0), (10.01, 1)])
def test_map_metrics_count_triangles_stretched_beyond_ten(scale, above):
    """A uniform scale by s stretches every triangle by s (distortion s), counted only above 10. The second sphere
    moved as well: each component's placement is free, so the map equals its ground truth (no error, no flip)."""
    from njf.evaluate import map_metrics
    from njf.shapes import two_spheres

    mesh = solved(*two_spheres(1))
    X_gt = scale * mesh.ops.V
    X = X_gt + (mesh.ops.components == 1)[:, None] * np.array([5.0, 0.0, 0.0])
    numbers = map_metrics(mesh, X, X_gt, mesh.solver.jacobians(X_gt))
    assert numbers["distortion_gt10"] == above * mesh.ops.n_faces and numbers["flips"] == numbers["flips_pct"] == 0
    for key in ("L2-V", "L2-J", "L2-N"):  # L2-N: cosines of equal normals round past 1 (NaN without the clip)
        assert numbers[key] == pytest.approx(0.0, abs=1e-5), key


@pytest.mark.parametrize("height, refused", [(1.0, False), (1.001, True)])
def test_another_mesh_may_lie_five_percent_of_the_diagonal_away(height, refused):
    """The source's bounding-box diagonal is 20 (12 x 16): a vertex 1 above its triangle lies exactly 5% of it
    away and is accepted, one 1.001 above (5.005%) is refused."""
    from njf.errors import NJFError
    from njf.evaluate import transfer_to

    V, F = np.array([[0.0, 0.0, 0.0], [12.0, 0.0, 0.0], [0.0, 16.0, 0.0]]), np.array([[0, 1, 2]])
    point = np.array([[1.0, 1.0, height]])
    if refused:
        with pytest.raises(NJFError, match=r"^m\.obj: not a triangulation of the training surface \(a vertex lies "
                                           r"5\.0% of the source's diagonal away, more than 5%\)$"):
            transfer_to(V, F, point, "m.obj")
    else:
        assert transfer_to(V, F, point, "m.obj").distance.tolist() == [1.0]


@pytest.mark.parametrize("move, named", [([1.0, 0.0, 0.0], False),  # exactly the reach
                                         ([0.6, 0.0, 0.8], False),  # the reach, 1 + 2e-16 after rounding
                                         ([1.0 + 1e-7, 0.0, 0.0], True)])
def test_a_handle_moved_just_past_its_training_reach_is_named(move, named):
    from njf.evaluate import handle_reach, outside_training

    rest = [2.1, -2.8, 1.4]
    description = {"z": {"kind": "handles", "handles": [{"name": "a", "rest": rest}]},
                   "training": {"dataset": {"kind": "arap", "params": {"max_displacement": 0.2}}}}
    extras = {"source_vertices": np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 4.0, 0.0]])}  # diagonal 5
    assert handle_reach(description, extras) == 1.0
    expected = ["handle 'a' moved 1, 100% of the farthest move it was trained on (1)"] if named else []
    assert outside_training(description, extras, np.add(rest, move)) == expected


@pytest.mark.parametrize("last", [3, 4])
def test_regions_on_the_training_mesh_index_its_vertices(last):
    """A region of the training mesh (by its hash) may hold its last vertex, not one past it."""
    from njf.errors import ModelFileError
    from njf.evaluate import regions_on

    description = {"mesh_hash": "h", "z": {"kind": "handles", "handles": [{"name": "a", "rest": [0, 0, 0]}]}}
    extras = {"region.a": np.array([0, last])}
    if last == 4:
        with pytest.raises(ModelFileError, match=r"^m\.safetensors: handle region 'a' holds vertex 4, but mesh\.obj, "
                                                 r"the training mesh by its hash, has 4 vertices$"):
            regions_on(description, extras, np.zeros((4, 3)), "h", "mesh.obj", "m.safetensors")
    else:
        regions = regions_on(description, extras, np.zeros((4, 3)), "h", "mesh.obj", "m.safetensors")
        assert list(regions) == ["a"] and regions["a"].tolist() == [0, 3]
