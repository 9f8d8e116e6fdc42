"""Operators and the Poisson solve: normals' orientation, exact symmetry, cached operators, dtypes, stacked input."""
import numpy as np
import pytest
import torch

from njf.features import FeatureOptions
from njf.operators import MeshOperators, face_normals
from njf.poisson import PoissonSolver
from njf.preprocess import prepare
from njf.shapes import sphere, two_spheres


def test_operator_normals_are_the_outward_right_hand_normals():
    """``normals`` (from the frames) are F's right-hand-rule normals; on the outward-oriented sphere they point
    away from its centre, within the faces' tilt (the icosphere's facets are all within 20 degrees of radial)."""
    V, F = sphere(2)
    ops = MeshOperators.build(V, F)
    np.testing.assert_allclose(ops.normals, face_normals(V, F), atol=1e-12)
    radial = V[F].mean(axis=1)
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    assert (np.einsum("ij,ij->i", ops.normals, radial) > np.cos(np.radians(20))).all()


def test_laplacian_is_exactly_symmetric():
    """The Cholesky backends read one triangle of L: it is symmetric bit for bit (the product G^T A G is not)."""
    for V, F in (sphere(2), two_spheres(1)):
        L = MeshOperators.build(V, F).laplacian
        assert (L != L.T).nnz == 0
        np.testing.assert_allclose(np.asarray(L.sum(axis=1)).ravel(), 0.0, atol=1e-12 * abs(L).max())


@pytest.mark.parametrize("with_cache", [False, True])
def test_prepared_operators_equal_freshly_built_ones(tmp_path, with_cache):
    """What prepare hands on (through the cache's arrays, on a miss and on a hit) is MeshOperators.build's."""
    V, F = two_spheres(1)
    ref = MeshOperators.build(V, F)
    cache_dir = tmp_path / "c" if with_cache else False
    opts = FeatureOptions(wks_dim=4, n_eigen=8)
    for expect_hit in ((False, True) if with_cache else (False,)):
        got = prepare(V, F, opts, cache_dir=cache_dir)
        assert got.cache_hit == expect_hit
        for name in ("frames", "normals", "areas", "masses", "components", "pinned"):
            np.testing.assert_array_equal(getattr(got.ops, name), getattr(ref, name), err_msg=name)
        for name in ("grad2", "grad3", "laplacian"):
            A, B = getattr(got.ops, name), getattr(ref, name)
            assert A.shape == B.shape and abs(A - B).max() == 0, name
        assert got.ops.n_components == ref.n_components == 2


def test_float32_tensors_solve_to_float32_on_the_cpu_path():
    V, F = sphere(1)
    solver = PoissonSolver(V, F)
    J = torch.as_tensor(solver.jacobians(2.0 * V), dtype=torch.float32).requires_grad_()
    X = solver.solve(J)
    assert X.dtype == torch.float32 and X.shape == (len(V), 3)
    Xc = 2.0 * (V - solver.ops.masses @ V / solver.ops.masses.sum())
    np.testing.assert_allclose(X.detach().numpy(), Xc, atol=1e-5)
    X.square().sum().backward()
    assert J.grad.dtype == torch.float32


@pytest.mark.parametrize("k", [2, 3])
def test_solve_stacked_tensor_and_array_equal_solve(k):
    """The live path's stacked layout (row i*k + j is column j of J_i), as a CPU tensor or an array, for both k."""
    V, F = two_spheres(1)
    solver = PoissonSolver(V, F)
    J = np.random.default_rng(k).standard_normal((len(F), 3, k))
    M = np.ascontiguousarray(J.transpose(0, 2, 1).reshape(len(F) * k, 3))
    ref = solver.solve(J)
    np.testing.assert_allclose(solver.solve_stacked(M, k), ref, atol=1e-12)
    np.testing.assert_allclose(solver.solve_stacked(torch.from_numpy(M), k), ref, atol=1e-12)
