"""The Poisson solver: round trips, multi-component meshes, frame invariance, gradients, backends."""
import dataclasses

import numpy as np
import pytest
import torch

from njf.errors import NJFError
from njf.factorization import available_backends, factorize
from njf.losses import jacobian_loss
from njf.operators import MeshOperators, intrinsic_gradient
from njf.poisson import PoissonSolver
from tests.conftest import DEFORM, SHARED, shared_mesh, two_components


def centered_per_component(X, ops):
    tot = np.bincount(ops.components, weights=ops.masses)
    mean = np.stack([np.bincount(ops.components, weights=ops.masses * X[:, c]) for c in range(X.shape[1])], 1)
    return X - (mean / tot[:, None])[ops.components]


def smooth_map(V):
    return V + 0.2 * np.sin(2.0 * V[:, [1, 2, 0]]) * (V.max() - V.min())


MESHES = DEFORM + ["two-components", "bad/trimesh/soup.stl"]


def load(rel):
    if rel == "two-components":
        return two_components()
    return shared_mesh(rel)


@pytest.mark.parametrize("rel", MESHES)
def test_solve_of_own_jacobians_returns_the_map(rel):
    V, F = load(rel)
    solver = PoissonSolver(V, F)
    rng = np.random.default_rng(0)
    A = rng.standard_normal((3, 3))
    offsets = rng.standard_normal((solver.ops.n_components, 3)) * 10
    for X in (V @ A.T + offsets[solver.ops.components], smooth_map(V)):
        Xc = centered_per_component(X, solver.ops)
        for frame in (True, False):
            Y = solver.solve(solver.jacobians(X, frame=frame))
            assert np.abs(Y - Xc).max() <= 1e-8 * np.abs(Xc).max()


def test_multi_component_mesh_solves_each_component():
    V, F = two_components()
    solver = PoissonSolver(V, F)
    assert solver.ops.n_components == 2
    # A different rigid motion per component is still recovered (up to translation per component).
    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    X = V.copy()
    second = solver.ops.components == 1
    X[second] = V[second] @ R.T
    Y = solver.solve(solver.jacobians(X))
    np.testing.assert_allclose(Y, centered_per_component(X, solver.ops), atol=1e-9)


def test_uv_map_round_trip():
    V, F = shared_mesh("param/geometry-central/cat_head.obj")
    solver = PoissonSolver(V, F)
    UV = V[:, :2] * np.array([2.0, 0.5]) + 0.1 * np.sin(V[:, :2])
    J = solver.jacobians(UV)
    assert J.shape == (len(F), 2, 2)
    np.testing.assert_allclose(solver.solve(J), centered_per_component(UV, solver.ops), atol=1e-10)


def test_batched_solve_equals_single_solves(knight):
    V, F = knight
    solver = PoissonSolver(V, F)
    J = np.random.default_rng(0).standard_normal((4, len(F), 3, 2))
    out = solver.solve(J)
    assert out.shape == (4, len(V), 3)
    for b in range(4):
        np.testing.assert_allclose(out[b], solver.solve(J[b]), atol=1e-12)


def test_frame_invariance(knight):
    """Appendix A: rotating every B_i in its plane changes neither the solve nor the jacobian loss."""
    V, F = knight
    ops = MeshOperators.build(V, F)
    rng = np.random.default_rng(3)
    theta = rng.uniform(0, 2 * np.pi, len(F))
    Rot = np.stack([np.stack([np.cos(theta), -np.sin(theta)], 1), np.stack([np.sin(theta), np.cos(theta)], 1)], 1)
    frames2 = ops.frames @ Rot
    ops2 = dataclasses.replace(ops, frames=frames2, grad2=intrinsic_gradient(ops.grad3, frames2))
    s1, s2 = PoissonSolver(V, F, operators=ops), PoissonSolver(V, F, operators=ops2)
    P = rng.standard_normal((len(F), 3, 3))  # an arbitrary, non-integrable extrinsic field
    R1, R2 = P @ ops.frames, P @ frames2     # its restriction in either frame
    np.testing.assert_allclose(s1.solve(R1), s2.solve(R2), atol=1e-10)
    X = smooth_map(V)
    J1, J2 = s1.jacobians(X), s2.jacobians(X)
    np.testing.assert_allclose(J2, J1 @ Rot, atol=1e-10)
    areas = torch.as_tensor(ops.areas)
    l1 = jacobian_loss(torch.as_tensor(R1)[None], torch.as_tensor(J1)[None], areas)
    l2 = jacobian_loss(torch.as_tensor(R2)[None], torch.as_tensor(J2)[None], areas)
    assert abs(float(l1) - float(l2)) <= 1e-10 * float(l1)


def test_gradcheck_poisson_layer(knight):
    V, F = knight
    solver = PoissonSolver(V, F)
    J = torch.randn(2, len(F), 3, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(solver.solve, (J,), eps=1e-6, atol=1e-6, fast_mode=True)
    J3 = torch.randn(len(F), 3, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(solver.solve, (J3,), eps=1e-6, atol=1e-6, fast_mode=True)


@pytest.mark.parametrize("path", ["numpy", "device"])
def test_second_derivatives_through_the_solve_are_exact(knight, path):
    """A Hessian-vector product through a solve silently dropped the solve's term (``once_differentiable``'s error
    node attached to nothing): ``gradgradcheck`` on both paths, and ``f(J) = |S J|^2`` has the Hessian ``2 S^T S``."""
    V, F = knight
    solver = PoissonSolver(V, F)
    solve = solver.solve if path == "numpy" else solver.device_solve("cpu").solve
    torch.manual_seed(0)
    J = torch.randn(2, len(F), 3, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradgradcheck(solve, (J,), eps=1e-6, atol=1e-6, fast_mode=True)
    v = torch.randn_like(J)
    g, = torch.autograd.grad(solve(J).square().sum(), J, create_graph=True)
    hvp, = torch.autograd.grad((g * v).sum(), J)
    X = solve(v).detach()
    Jd = J.detach().requires_grad_()
    expected, = torch.autograd.grad(solve(Jd), Jd, grad_outputs=2 * X)  # 2 S^T (S v)
    assert torch.allclose(hvp, expected, rtol=1e-10, atol=1e-12) and hvp.abs().max() > 1e-3


def test_solve_takes_what_numpy_takes_and_refuses_complex_numbers(knight):
    """An integer tensor came back as an int64 tensor of zeros (the float64 result cast to the input's type), where
    the same integers as a numpy array solve in float64; a nested list ended in AttributeError ('list' has no
    'ndim'); complex jacobians lost their imaginary part with only numpy's ComplexWarning."""
    V, F = knight
    solver = PoissonSolver(V, F)
    P = np.tile(np.eye(3, dtype=np.int64), (len(F), 1, 1))
    X = solver.solve(torch.from_numpy(P))
    assert X.dtype == torch.float64
    np.testing.assert_allclose(X.numpy(), solver.solve(P), atol=1e-12)
    np.testing.assert_allclose(X.numpy(), centered_per_component(V, solver.ops), atol=1e-8)
    np.testing.assert_allclose(solver.solve(P.tolist()), solver.solve(P), atol=0)
    for J in (P.astype(np.complex128), torch.from_numpy(P.astype(np.complex64))):
        with pytest.raises(NJFError, match=r"^solve: jacobians must be real numbers, got complex"):
            solver.solve(J)


def test_solve_stacked_takes_float32(knight):
    """The documented "float64 array or CPU tensor" refused a float32 tensor with torch's "expected scalar type
    Double but found Float"; now any float input is computed in float64."""
    V, F = knight
    solver = PoissonSolver(V, F)
    M = torch.randn(3 * len(F), 3, dtype=torch.float64)
    X = solver.solve_stacked(M, 3)
    np.testing.assert_allclose(solver.solve_stacked(M.float(), 3), X, atol=1e-5 * np.abs(X).max())
    np.testing.assert_allclose(solver.solve_stacked(M.float().numpy(), 3), X, atol=1e-5 * np.abs(X).max())
    np.testing.assert_allclose(solver.solve_stacked(M.numpy(), 3), X, atol=1e-12)


def test_gradcheck_multi_component():
    V, F = shared_mesh("bad/trimesh/soup.stl")
    solver = PoissonSolver(V, F)
    J = torch.randn(1, len(F), 3, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(solver.solve, (J,), eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("which", ["knight", "two components"])
def test_the_device_resident_solve_equals_the_numpy_path(which, knight):
    """The GPU path (``DeviceSolve``: sparse product, cholespy and centering all in torch on one device) run on
    the CPU: the same maps and gradients as the numpy path, centered per component, float32 in and out."""
    V, F = knight if which == "knight" else two_components()
    solver = PoissonSolver(V, F)
    device = solver.device_solve("cpu")
    assert solver.device_solve(torch.device("cpu")) is device  # built once per device
    for shape in ((2, len(F), 3, 2), (len(F), 3, 3)):
        J = torch.randn(*shape, dtype=torch.float64)
        Ja, Jb = J.clone().requires_grad_(), J.clone().requires_grad_()
        a, b = solver.solve(Ja), device.solve(Jb)
        assert b.shape == a.shape and float((a - b).detach().norm() / a.detach().norm()) < 1e-12
        w = torch.randn_like(a)
        (a * w).sum().backward()
        (b * w).sum().backward()
        assert float((Ja.grad - Jb.grad).norm() / Ja.grad.norm()) < 1e-12
    ops = solver.ops
    X = device.solve(torch.randn(len(F), 3, 2, dtype=torch.float64)).numpy()
    means = np.stack([ops.masses[ops.components == c] @ X[ops.components == c] for c in range(ops.n_components)])
    assert ops.n_components == (1 if which == "knight" else 2) and np.abs(means).max() < 1e-12
    J32 = torch.randn(1, len(F), 3, 2)
    assert device.solve(J32).dtype == torch.float32
    J = torch.randn(1, len(F), 3, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(device.solve, (J,), eps=1e-6, atol=1e-6, fast_mode=True)


def test_a_device_cholespy_cannot_use_is_one_line_and_solves_go_through_the_cpu(knight, monkeypatch):
    import cholespy

    solver = PoissonSolver(*knight)

    def no_device(*args, **kwargs):
        raise RuntimeError("CUDA driver not found\nmore detail")

    monkeypatch.setattr(cholespy, "CholeskySolverD", no_device)
    with pytest.raises(NJFError, match=r"^no Poisson solve on cpu: CUDA driver not found$"):
        solver.device_solve("cpu")
    assert list(solver.device_errors) == [torch.device("cpu")]


def test_a_device_cholespy_does_not_have_is_refused_before_cholespy_is_asked(knight):
    """torch's own errors were the user's: AssertionError "Torch not compiled with CUDA enabled" for cuda on a
    CPU-only build, cholespy's TypeError "incompatible function arguments" for meta."""
    solver = PoissonSolver(*knight)
    with pytest.raises(NJFError, match=r"^no Poisson solve on meta: cholespy factorizes on the CPU and on CUDA "
                                       r"devices only, not on meta$"):
        solver.device_solve("meta")
    assert solver._on(torch.device("meta")) is solver  # what cholespy cannot solve on goes through the CPU...
    with pytest.raises(NJFError, match=r"^solve: a tensor on the meta device holds no values to solve$"):
        solver.solve(torch.zeros(len(knight[1]), 3, 2, device="meta"))  # ...but a meta tensor holds no values
    if not torch.cuda.is_available():
        with pytest.raises(NJFError, match=r"^no Poisson solve on cuda: this torch sees no CUDA device"):
            solver.device_solve("cuda")
    assert set(solver.device_errors) >= {torch.device("meta")}


def test_backward_reuses_the_factorization(knight, monkeypatch):
    V, F = knight
    solver = PoissonSolver(V, F)
    calls = []
    monkeypatch.setattr("njf.factorization.CholespyFactor.__init__",
                        lambda *a, **k: calls.append(1) or pytest.fail("refactorized"))
    monkeypatch.setattr("njf.factorization.SuperLUFactor.__init__",
                        lambda *a, **k: calls.append(1) or pytest.fail("refactorized"))
    J = torch.randn(3, len(F), 3, 2, dtype=torch.float64, requires_grad=True)
    solver.solve(J).square().sum().backward()
    assert J.grad is not None and not calls


@pytest.mark.parametrize("rel", DEFORM[1:])
def test_backends_agree(rel):
    V, F = shared_mesh(rel)
    ops = MeshOperators.build(V, F)
    backends = available_backends()
    assert "superlu" in backends and "cholespy" in backends
    J = np.random.default_rng(0).standard_normal((len(F), 3, 2))
    ref = PoissonSolver(V, F, backend="superlu", operators=ops).solve(J)
    for be in backends:
        out = PoissonSolver(V, F, backend=be, operators=ops).solve(J)
        assert np.abs(out - ref).max() <= 1e-8 * np.abs(ref).max(), be


def test_auto_backend_is_cholesky(knight):
    assert PoissonSolver(*knight).backend == "cholespy"


def test_a_missing_backend_is_named_before_a_mesh_is_prepared(monkeypatch):
    """`prepare --backend cholmod` without scikit-sparse computed the operators and the WKS first, then named a
    package spelling (`njf-viewer[cholmod]`) the README does not use."""
    import sys

    from njf import preprocess
    from njf.shapes import sphere

    monkeypatch.setitem(sys.modules, "sksparse.cholmod", None)  # an import of it raises ImportError, installed or not
    for stage in ("vertex_wks", "MeshOperators"):
        monkeypatch.setattr(preprocess, stage, lambda *a, **k: pytest.fail("prepared before the backend was checked"))
    with pytest.raises(NJFError, match=r"^the 'cholmod' backend needs scikit-sparse<0.5 and the system SuiteSparse "
                                       r"\(apt-get install libsuitesparse-dev, then pip install -e \"\.\[cholmod\]\" "
                                       r"in the checkout\)$"):
        preprocess.prepare(*sphere(1), backend="cholmod", cache_dir=False)
    assert "cholmod" not in available_backends()


def test_bad_arguments_are_clear(knight):
    V, F = knight
    solver = PoissonSolver(V, F)
    with pytest.raises(NJFError, match="m=1000"):
        solver.solve(np.zeros((10, 3, 2)))
    n = len(V)
    for shape in [(n - 1, 3), (n,), (2, n + 1, 3)]:
        with pytest.raises(NJFError, match=rf"^jacobians: the map must have shape \(n, d\) or \(B, n, d\) with n={n}, "
                                           rf"got \({', '.join(map(str, shape))},?\)$"):
            solver.jacobians(np.zeros(shape))
    with pytest.raises(NJFError, match="valid backends"):
        factorize(solver.ops.laplacian, "umfpack")


BAD = sorted(p.relative_to(SHARED).as_posix() for p in (SHARED / "bad").rglob("*") if p.is_file()) if SHARED.exists() else []


@pytest.mark.parametrize("rel", BAD)
def test_every_bad_mesh_solves_after_reported_repair_or_is_refused(rel):
    """Through the whole path: load, validate, explicit repair, factorize, round-trip a linear map."""
    from njf.errors import MeshError
    from njf.mesh import load_checked
    try:
        V, F, report, repair = load_checked(SHARED / rel, repair=True)
    except MeshError as e:
        assert rel.split("/")[-1] in str(e) and "\n" not in str(e)
        return
    solver = PoissonSolver(V, F)
    X = V @ np.diag([1.0, 2.0, 0.5])
    Y = solver.solve(solver.jacobians(X))
    assert np.abs(Y - centered_per_component(X, solver.ops)).max() <= 1e-8 * np.abs(X).max()


def test_rigid_motion_of_the_source_changes_nothing(knight):
    """Frames are built from the geometry, so they move with it: jacobians of a map and its solve are invariant."""
    V, F = knight
    c, s_ = np.cos(0.7), np.sin(0.7)
    Q = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1.0]]) @ np.array([[1, 0, 0], [0, c, -s_], [0, s_, c]])
    s1, s2 = PoissonSolver(V, F), PoissonSolver(V @ Q.T + 3.0, F)
    np.testing.assert_allclose(s2.ops.frames, Q[None] @ s1.ops.frames, atol=1e-12)
    X = smooth_map(V)
    np.testing.assert_allclose(s2.jacobians(X), s1.jacobians(X), atol=1e-9)
    R = np.random.default_rng(0).standard_normal((len(F), 3, 2))
    np.testing.assert_allclose(s2.solve(R), s1.solve(R), atol=1e-9)
