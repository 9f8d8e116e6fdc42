"""The CUDA path against the CPU path, and a clear refusal where there is no GPU.

The comparisons run only where ``torch.cuda.is_available()``; elsewhere they skip and the
refusal tests run instead. Tolerances: the Poisson solve is float64 on both paths and agrees to
1e-10 relative; float32 network outputs, losses and gradients agree to 1e-4 relative of their
largest entry (reduction order differs between devices; TF32 stays off, torch's default for
matrix products).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from njf import cli
from njf.features import FeatureOptions
from njf.losses import total_loss
from njf.model import NJF, JacobianMLP
from njf.preprocess import prepare
from njf.shapes import two_spheres

CUDA = torch.cuda.is_available()
GPU = "cuda"
needs_cuda = pytest.mark.skipif(not CUDA, reason="no CUDA device")
FEATURES = FeatureOptions(wks_dim=8, n_eigen=16)


@pytest.fixture(scope="module")
def mesh():
    """Two icospheres: the solve pins one vertex per component."""
    return prepare(*two_spheres(2), FEATURES, cache_dir=False)


def _model(mesh, z_dim=4, seed=0):
    torch.manual_seed(seed)
    model = NJF(JacobianMLP(mesh.features.shape[1], z_dim, hidden=32, n_layers=4))
    for p in model.parameters():
        torch.nn.init.normal_(p, std=0.1)
    return model


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-300))


@pytest.mark.skipif(CUDA, reason="a CUDA device is present: the refusal does not apply")
def test_device_cuda_without_a_gpu_is_one_line(tmp_path, capsys):
    from njf.train import resolve_device
    from njf.errors import NJFError

    with pytest.raises(NJFError, match="--device cuda: no CUDA device is available"):
        resolve_device("cuda")
    assert resolve_device("auto").type == "cpu"
    rc = cli.main(["train", "--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "m.safetensors"),
                   "--device", "cuda"])
    err = capsys.readouterr().err
    assert rc == 2 and err == "error: --device cuda: no CUDA device is available (use --device cpu or auto)\n"


@needs_cuda
def test_poisson_solve_on_cuda_tensors_equals_cpu(mesh):
    J = torch.randn(3, mesh.ops.n_faces, 3, 2, dtype=torch.float64)
    cpu = mesh.solver.solve(J)
    gpu = mesh.solver.solve(J.to(GPU))
    assert gpu.device == torch.device(GPU) and _rel(gpu, cpu) < 1e-10
    assert not mesh.solver.device_errors  # solved on the GPU (cholespy's CUDA factorization), not via the CPU
    Jg = J.detach().clone().to(GPU).requires_grad_()
    (mesh.solver.solve(Jg) ** 2).sum().backward()
    Jc = J.detach().clone().requires_grad_()
    (mesh.solver.solve(Jc) ** 2).sum().backward()
    assert _rel(Jg.grad, Jc.grad) < 1e-10


@needs_cuda
def test_inference_on_cuda_equals_cpu(mesh):
    model = _model(mesh).eval()
    z = torch.randn(2, 4)
    with torch.no_grad():
        X_cpu, R_cpu = model(mesh, z)
        X_gpu, R_gpu = model.to(GPU)(mesh, z.to(GPU))
    assert X_gpu.device == torch.device(GPU)
    assert _rel(R_gpu, R_cpu) < 1e-4 and _rel(X_gpu, X_cpu) < 1e-4


@needs_cuda
def test_a_model_file_loads_onto_cuda(mesh, tmp_path):
    from njf.checkpoint import describe, load_model, save_model

    model = _model(mesh)
    save_model(tmp_path / "m.safetensors", model, describe(model, FEATURES))
    gpu, _, _ = load_model(tmp_path / "m.safetensors", device=GPU)
    assert all(p.device == torch.device(GPU) for p in gpu.parameters())
    z = torch.randn(1, 4)
    with torch.no_grad():
        assert _rel(gpu(mesh, z.to(GPU))[0], model.eval()(mesh, z)[0]) < 1e-4


@needs_cuda
def test_one_training_step_on_cuda_equals_cpu(mesh):
    """Loss and gradients of eq. (9) for one batch; then the Adam step moves the same weights."""
    ops = mesh.ops
    rng = np.random.default_rng(0)
    X_gt = torch.as_tensor(ops.V[None] * rng.uniform(0.8, 1.2, (4, 1, 3)), dtype=torch.float32)
    J_gt = torch.as_tensor(mesh.solver.jacobians(X_gt.double().numpy()), dtype=torch.float32)
    z = torch.randn(4, 4)
    results = {}
    for device in ("cpu", GPU):
        model = _model(mesh).to(device)
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        t = lambda a, dtype=torch.float32: torch.as_tensor(a, dtype=dtype, device=device)  # noqa: E731
        X, R = model(mesh, z.to(device))
        loss, _ = total_loss(X, X_gt.to(device), R, J_gt.to(device), t(ops.masses), t(ops.areas),
                             t(ops.components, torch.int64), ops.n_components)
        opt.zero_grad()
        loss.backward()
        grads = [p.grad.detach().cpu().clone() for p in model.parameters()]
        opt.step()
        results[device] = loss.detach().cpu(), grads, [p.detach().cpu() for p in model.parameters()]
    (loss_c, grads_c, w_c), (loss_g, grads_g, w_g) = results["cpu"], results[GPU]
    assert _rel(loss_g, loss_c) < 1e-4
    assert all(_rel(g, c) < 1e-4 for g, c in zip(grads_g, grads_c))
    # Adam moves each weight by about lr; near-zero gradients may flip its sign, nothing moves further.
    assert all((a - b).abs().max() <= 2.5e-3 for a, b in zip(w_g, w_c))
