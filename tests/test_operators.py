"""Operators against analytic truths and libigl."""
import igl
import numpy as np
import pytest
import scipy.sparse as sp

from njf.operators import MeshOperators, extrinsic_gradient, face_frames, jacobians, vertex_components
from tests.conftest import DEFORM, shared_mesh, two_components


@pytest.mark.parametrize("rel", DEFORM)
def test_linear_map_has_constant_exact_jacobians(rel):
    V, F = shared_mesh(rel)
    ops = MeshOperators.build(V, F)
    rng = np.random.default_rng(1)
    A, t = rng.standard_normal((3, 3)), rng.standard_normal(3)
    X = V @ A.T + t
    J2 = jacobians(ops.grad2, X, 2)
    np.testing.assert_allclose(J2, A[None] @ ops.frames, atol=1e-9 * np.abs(A).max())
    # Extrinsically, a linear map's jacobian is A restricted to the tangent plane: A (I - n n^T).
    P = np.eye(3)[None] - ops.normals[:, :, None] * ops.normals[:, None, :]
    np.testing.assert_allclose(jacobians(ops.grad3, X, 3), A[None] @ P, atol=1e-9 * np.abs(A).max())


def test_frames_are_oriented_orthonormal(knight):
    V, F = knight
    B = face_frames(V, F)
    np.testing.assert_allclose(np.einsum("mik,mil->mkl", B, B), np.broadcast_to(np.eye(2), (len(F), 2, 2)), atol=1e-12)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    assert (np.einsum("mi,mi->m", np.cross(B[:, :, 0], B[:, :, 1]), n) > 0).all()


@pytest.mark.parametrize("rel", DEFORM[:3])
def test_laplacian_and_gradient_agree_with_libigl(rel):
    V, F = shared_mesh(rel)
    ops = MeshOperators.build(V, F)
    L_igl = -igl.cotmatrix(V, F)
    assert abs(ops.laplacian - L_igl).max() < 1e-10 * abs(L_igl).max()
    G = igl.grad(V, F).tocsr()
    m = len(F)
    for c in range(3):  # our rows 3i+c are libigl's rows c*m+i
        assert abs(ops.grad3[c::3] - G[c * m:(c + 1) * m]).max() < 1e-12 * abs(G).max()
    A = sp.diags(np.repeat(ops.areas, 3))
    assert abs(ops.grad3.T @ A @ ops.grad3 - ops.laplacian).max() < 1e-10 * abs(L_igl).max()
    np.testing.assert_allclose(ops.masses, igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_BARYCENTRIC).diagonal())
    np.testing.assert_allclose(ops.masses.sum(), ops.areas.sum())


def test_components_and_pins():
    V, F = two_components()
    ops = MeshOperators.build(V, F)
    assert ops.n_components == 2
    n1 = F[:1000].max() + 1
    assert (ops.components[:n1] == 0).all() and (ops.components[n1:] == 1).all()
    np.testing.assert_array_equal(ops.pinned, [n1 - 1, len(V) - 1])
    count, labels = vertex_components(np.array([[0, 1, 2], [3, 4, 5], [2, 6, 7]]), 8)
    assert count == 2 and labels.tolist() == [0, 0, 0, 1, 1, 1, 0, 0]


def test_extrinsic_gradient_of_coordinates_is_tangent_projector(knight):
    V, F = knight
    G3 = extrinsic_gradient(V, F)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    J = jacobians(G3, V, 3)
    np.testing.assert_allclose(J, np.eye(3)[None] - n[:, :, None] * n[:, None, :], atol=1e-9)


def test_operators_roundtrip_through_arrays(knight):
    V, F = knight
    ops = MeshOperators.build(V, F)
    back = MeshOperators.from_arrays(V, F, ops.to_arrays())
    assert abs(back.laplacian - ops.laplacian).max() == 0
    assert abs(back.grad2 - ops.grad2).max() == 0
    np.testing.assert_array_equal(back.pinned, ops.pinned)


def test_unsolvable_arrays_are_refused_with_counts(knight):
    from njf.errors import MeshError
    V, F = knight
    with pytest.raises(MeshError, match="1 unreferenced vertex"):
        MeshOperators.build(np.vstack([V, [[9.0, 9, 9]]]), F)
    with pytest.raises(MeshError, match="2 duplicate faces"):
        MeshOperators.build(V, np.vstack([F, F[:2]]))
    Vn = V.copy()
    Vn[3] = np.nan
    with pytest.raises(MeshError, match="non-finite"):
        MeshOperators.build(Vn, F)
    with pytest.raises(MeshError, match="zero-area"):
        MeshOperators.build(V, np.vstack([F, [[0, 0, 1]]]))
