"""Eq. (7)-(9) over a batch, and the networks' pooling, normalization and per-patch codes.

Each test pins a behaviour that a plausible one-line bug left unnoticed by the rest of the suite: the losses
summed (not averaged) over the batch, PointNet's max pooling taken as a mean, the GroupNorm layers of the
global-MLP baseline dropped, and every patch of a batch given the first patch's code.
"""
import numpy as np
import pytest
import torch
from torch import nn

from njf.features import FeatureOptions
from njf.losses import jacobian_loss, total_loss, vertex_loss
from njf.model import NJF, GlobalMLP, JacobianMLP, PointNetEncoder
from njf.preprocess import prepare
from njf.shapes import sphere


def _two_triangles():
    """A unit square split into two right triangles: lumped masses by hand."""
    V = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    areas = np.array([0.5, 0.5])
    masses = np.array([1 / 3, 1 / 6, 1 / 3, 1 / 6])  # a third of each adjacent triangle's area
    return V, F, areas, masses


def test_losses_average_over_the_batch_not_sum():
    """Eq. (7)-(9) "averaged over the batch": a batch of an exact sample and one off by a known amount has half
    the loss of the second alone, computed here by hand."""
    V, F, areas, masses = _two_triangles()
    m, a = torch.as_tensor(masses), torch.as_tensor(areas)
    X_gt = torch.as_tensor(V)[None].repeat(2, 1, 1)
    X = X_gt.clone()
    X[1, 1, 2] += 1.0  # vertex 1 lifted by 1: after centering the difference is e - masses[1] / sum(masses) e
    c = masses[1] / masses.sum()  # 1/6
    d = -c * np.ones(4)
    d[1] += 1.0
    one = float((masses * d**2).sum())  # Σ_j |V_j| d_j²
    assert one == pytest.approx(1 / 6 * 25 / 36 + (1 / 3 + 1 / 6 + 1 / 3) / 36)
    assert float(vertex_loss(X[1:], X_gt[1:], m)) == pytest.approx(one, rel=1e-12)
    assert float(vertex_loss(X, X_gt, m)) == pytest.approx(one / 2, rel=1e-12)
    J_gt = torch.zeros(2, 2, 3, 2, dtype=torch.float64)
    R = J_gt.clone()
    R[1] += torch.tensor([[0.0, 0.3], [0.4, 0.0], [0.0, 0.0]], dtype=torch.float64)  # ‖E‖_F² = 0.25 per triangle
    assert float(jacobian_loss(R, J_gt, a)) == pytest.approx(0.5 * 0.25 * areas.sum(), rel=1e-12)
    loss, parts = total_loss(X, X_gt, R, J_gt, m, a)
    assert float(loss) == pytest.approx(10 * one / 2 + 0.5 * 0.25, rel=1e-12)
    assert parts == pytest.approx({"vertex": one / 2, "jacobian": 0.125}, rel=1e-12)


def test_component_labels_alone_center_per_component():
    """``vertex_loss(X, X_gt, masses, components)``, labels without their count, ignored the labels (the count
    defaulted to 1): a component moved rigidly cost as much as on one mesh, ``M |s|^2 / 4`` for two halves of mass
    ``M / 2`` each, instead of 0. Labels given alone now count themselves."""
    V, F, areas, masses = _two_triangles()
    X_gt = torch.as_tensor(np.vstack([V, V + 5.0]))[None]
    m = torch.as_tensor(np.concatenate([masses, masses]))
    labels = torch.tensor([0, 0, 0, 0, 1, 1, 1, 1])
    X = X_gt.clone()
    X[0, 4:] += torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    assert float(vertex_loss(X, X_gt, m, labels)) == pytest.approx(0.0, abs=1e-24)
    assert float(vertex_loss(X, X_gt, m, labels, 2)) == pytest.approx(0.0, abs=1e-24)
    # one component: the shift splits into the common centroid's half and each square's opposite half
    one = float(vertex_loss(X, X_gt, m))
    assert one == pytest.approx(float(m.sum()) * 14 / 4, rel=1e-12)
    assert float(total_loss(X, X_gt, torch.zeros(1, 4, 3, 2), torch.zeros(1, 4, 3, 2), m,
                            torch.ones(4), labels)[0]) == pytest.approx(0.0, abs=1e-24)


def test_pointnet_pools_with_the_maximum():
    """PointNet's code is the per-channel maximum over the points (not the mean): with identity layers around
    the pooling, the code of three points is their coordinate-wise maximum."""
    enc = PointNetEncoder(2, code_dim=2, widths=(4,), groups=1)
    enc.point_mlp, enc.head = nn.Identity(), nn.Identity()
    pts = torch.tensor([[[0.0, 1.0], [2.0, -1.0], [1.0, 5.0]]])
    np.testing.assert_array_equal(enc(pts).numpy(), [[2.0, 5.0]])


def _scaled_first_layer(module: nn.Linear, c: float):
    with torch.no_grad():
        module.weight.mul_(c)
        module.bias.mul_(c)


@pytest.mark.parametrize("arch", ["njf", "global-mlp"])
def test_hidden_layers_are_normalized(arch):
    """A GroupNorm follows every hidden linear layer: scaling the first layer (weights and bias) by 10 leaves the
    prediction unchanged (to GroupNorm's eps); without the normalization the ReLU network's output scales."""
    torch.manual_seed(0)
    net = (GlobalMLP(3, 5, hidden=16, n_layers=3) if arch == "global-mlp" else JacobianMLP(4, 3, hidden=16, n_layers=3))
    net = net.double()
    for p in net.parameters():
        p.data.normal_(0, 0.5)
    z, feats = torch.randn(2, 3, dtype=torch.float64), torch.randn(5, 4, dtype=torch.float64)
    with torch.no_grad():
        before = net(z, feats)
        _scaled_first_layer(net.body[0] if arch == "global-mlp" else net.first, 10.0)
        after = net(z, feats)
    assert (before - torch.eye(3, dtype=torch.float64)).abs().max() > 0.1
    np.testing.assert_allclose(after.numpy(), before.numpy(), atol=1e-4)


def test_each_patch_of_a_batch_gets_its_own_code():
    """NJF over a list of meshes (a uv batch): patch b is predicted from the code of its own points, exactly as
    when it is predicted alone."""
    torch.manual_seed(0)
    meshes = [prepare(V, F, FeatureOptions(wks_dim=0), cache_dir=False)
              for V, F in (sphere(1), (lambda V, F: (V * np.array([1.0, 0.5, 2.0]), F))(*sphere(1)))]
    d = meshes[0].features.shape[1]
    model = NJF(JacobianMLP(d, 8, hidden=16, n_layers=3), PointNetEncoder(5, code_dim=8, widths=(8, 16))).double()
    for p in model.parameters():
        p.data.normal_(0, 0.3)
    model.eval()
    points = torch.randn(2, 32, 5, dtype=torch.float64)
    with torch.no_grad():
        Xs, Rs = model(meshes, points)
        for b, mesh in enumerate(meshes):
            X, R = model(mesh, points[b:b + 1])
            np.testing.assert_allclose(Xs[b].numpy(), X.numpy(), atol=1e-12)
            np.testing.assert_allclose(Rs[b].numpy(), R.numpy(), atol=1e-12)
        assert (model.code(points[:1]) - model.code(points[1:])).abs().max() > 1e-3
