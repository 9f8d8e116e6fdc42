"""The networks of §3.5: the per-triangle jacobian MLP, the PointNet encoder, and ``NJF``.

Deliberate deviations from the paper / official code, each small:

* The last layer of the MLP is zero-initialized, so an untrained model
  predicts the identity (the paper adds the identity so that a zero output
  means identity; zero init makes that the starting point of training).
* The first layer is split into its ``z`` and ``c_i`` parts; this is the same
  function, but the ``c_i`` part (constant per mesh) is computed once for a
  whole batch of codes, and the ``z`` part once per code, not per triangle.
"""
from __future__ import annotations

import torch
from torch import nn

from .errors import NJFError

GROUPS = 4  # GroupNorm groups for the 128-channel layers (as in the official code)


def group_norm_rows(h: torch.Tensor, norm: nn.GroupNorm) -> torch.Tensor:
    """``norm(h)`` for ``h (N, C)``, each row one sample, computed as a layer norm over each group.

    The same function as ``nn.GroupNorm`` (to float rounding); torch's GroupNorm kernels are slow for
    inputs without spatial dimensions (forward + backward of 48K x 128 rows: 60 ms against 31 ms here,
    half of a training step on the critter), so the per-triangle MLP calls this.

    Parameters
    ----------
    h : (N, C) tensor
    norm : nn.GroupNorm
        Its groups, eps and per-channel affine ``weight``, ``bias`` (C,).

    Returns
    -------
    (N, C) tensor
    """
    n, c = h.shape
    g = c // norm.num_groups
    y = nn.functional.layer_norm(h.reshape(n * norm.num_groups, g), (g,), eps=norm.eps).reshape(n, c)
    return torch.addcmul(norm.bias, y, norm.weight)


def _check_layers(name: str, n_layers: int) -> None:
    """Raise :class:`NJFError` unless a network has at least a hidden and an output layer."""
    if n_layers < 2:
        raise NJFError(f"{name} needs at least 2 layers")


def _check_codes(z: torch.Tensor, z_dim: int) -> None:
    """Raise :class:`NJFError` unless ``z`` is a batch of codes ``(B, z_dim)``."""
    if z.ndim != 2 or z.shape[1] != z_dim:
        raise NJFError(f"the model expects codes of shape (B, {z_dim}), got {tuple(z.shape)}")


class JacobianMLP(nn.Module):
    """``f(z, c_i) -> P_i``: five linear layers, GroupNorm + ReLU after each but the last.

    Parameters
    ----------
    feature_dim : int
        Length of a centroid feature ``c_i``.
    z_dim : int
        Length of the global code ``z``.
    hidden : int
        Width of the hidden layers (128 in the paper).
    n_layers : int
        Number of linear layers (5 in the paper).
    groups : int
        GroupNorm groups.
    """

    def __init__(self, feature_dim: int, z_dim: int, hidden: int = 128, n_layers: int = 5, groups: int = GROUPS):
        super().__init__()
        _check_layers(type(self).__name__, n_layers)
        self.feature_dim, self.z_dim, self.hidden, self.n_layers, self.groups = feature_dim, z_dim, hidden, n_layers, groups
        self.first = nn.Linear(z_dim + feature_dim, hidden)
        self.hidden_layers = nn.ModuleList(nn.Linear(hidden, hidden) for _ in range(n_layers - 2))
        self.norms = nn.ModuleList(nn.GroupNorm(groups, hidden) for _ in range(n_layers - 1))
        self.last = nn.Linear(hidden, 9)
        nn.init.zeros_(self.last.weight)
        nn.init.zeros_(self.last.bias)
        #: Mixed precision for training (not stored in model files): when set, e.g. ``torch.bfloat16``, the
        #: hidden layers' products run under ``torch.autocast`` in this type (normalization, the last layer
        #: and the weights stay float32).
        self.autocast_dtype: torch.dtype | None = None

    def split_first(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """First-layer weights split as ``(W_z (h, z_dim), W_c (h, feature_dim), bias (h,))``."""
        W = self.first.weight
        return W[:, : self.z_dim], W[:, self.z_dim:], self.first.bias

    def forward(self, z: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """Predict the extrinsic matrices.

        Parameters
        ----------
        z : (B, z_dim) tensor
        features : (m, feature_dim) tensor

        Returns
        -------
        P : (B, m, 3, 3) tensor
            ``f(z, c_i) + I``.
        """
        _check_codes(z, self.z_dim)
        if features.shape[-1] != self.feature_dim:
            raise NJFError(f"the model expects {self.feature_dim} features per triangle, got {features.shape[-1]}")
        dtype = features.dtype
        with torch.autocast(features.device.type, dtype=self.autocast_dtype or torch.bfloat16,
                            enabled=self.autocast_dtype is not None):
            Wz, Wc, b = self.split_first()
            h = (features @ Wc.T)[None] + (z @ Wz.T + b)[:, None]  # (B, m, h)
            B, m, _ = h.shape
            h = h.reshape(B * m, self.hidden)
            for norm, lin in zip(self.norms, self.hidden_layers):
                h = lin(torch.relu(group_norm_rows(h, norm)))
        # The last layer and the identity stay in the input's precision: in bf16, I + f would keep
        # only about 2 decimal digits of f.
        h = self.last(torch.relu(group_norm_rows(h.to(dtype), self.norms[-1])))
        eye = torch.eye(3, dtype=h.dtype, device=h.device)
        return h.reshape(B, m, 3, 3) + eye


class GlobalMLP(nn.Module):
    """The fixed-triangulation baseline of §4.4: one MLP from ``z`` to all ``m`` jacobians.

    Parameters
    ----------
    z_dim : int
    n_faces : int
        The one triangulation it can ever be applied to.
    hidden : int
    n_layers : int
    """

    def __init__(self, z_dim: int, n_faces: int, hidden: int = 128, n_layers: int = 5, groups: int = GROUPS):
        super().__init__()
        _check_layers(type(self).__name__, n_layers)
        self.z_dim, self.n_faces, self.hidden, self.n_layers, self.groups = z_dim, n_faces, hidden, n_layers, groups
        dims = [z_dim] + [hidden] * (n_layers - 1)
        mods: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            mods += [nn.Linear(a, b), nn.GroupNorm(groups, b), nn.ReLU()]
        self.body = nn.Sequential(*mods)
        self.last = nn.Linear(hidden, n_faces * 9)
        nn.init.zeros_(self.last.weight)
        nn.init.zeros_(self.last.bias)

    def forward(self, z: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """``(B, z_dim) -> (B, m, 3, 3)``; ``features`` only fixes ``m`` and must match."""
        _check_codes(z, self.z_dim)
        if features.shape[0] != self.n_faces:
            raise NJFError(f"the global-MLP baseline was trained on a mesh with {self.n_faces} triangles and cannot "
                           f"be applied to one with {features.shape[0]}")
        out = self.last(self.body(z)).reshape(z.shape[0], self.n_faces, 3, 3)
        return out + torch.eye(3, dtype=out.dtype, device=out.device)


class PointNetEncoder(nn.Module):
    """PointNet (Qi et al. 2017) with GroupNorm, mapping sampled points to a code ``z``.

    Parameters
    ----------
    in_dim : int
        Per-point input: position, normal, WKS (``6 + wks_dim``).
    code_dim : int
        Length of the output code.
    widths : tuple of int
        Widths of the shared per-point layers.
    """

    def __init__(self, in_dim: int, code_dim: int = 256, widths: tuple[int, ...] = (64, 128, 1024), groups: int = GROUPS):
        super().__init__()
        self.in_dim, self.code_dim = in_dim, code_dim
        mods: list[nn.Module] = []
        for a, b in zip((in_dim, *widths[:-1]), widths):
            mods += [nn.Conv1d(a, b, 1), nn.GroupNorm(groups, b), nn.ReLU()]
        self.point_mlp = nn.Sequential(*mods)
        self.head = nn.Sequential(nn.Linear(widths[-1], 512), nn.GroupNorm(groups, 512), nn.ReLU(),
                                  nn.Linear(512, code_dim))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """``(B, N, in_dim)`` points -> ``(B, code_dim)`` codes (max-pooled, order invariant)."""
        if points.ndim != 3 or points.shape[2] != self.in_dim:
            raise NJFError(f"PointNet expects points of shape (B, N, {self.in_dim}), got {tuple(points.shape)}")
        h = self.point_mlp(points.transpose(1, 2))
        return self.head(h.max(dim=2).values)


def restrict(P: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
    """The restriction π_i(P_i) = P_i B_i (eq. 6).

    Parameters
    ----------
    P : (B, m, 3, 3) tensor
    frames : (m, 3, 2) tensor

    Returns
    -------
    R : (B, m, 3, 2) tensor
    """
    return torch.einsum("bmij,mjk->bmik", P, frames)


class NJF(nn.Module):
    """Neural Jacobian Field: (mesh, z) -> vertex positions (Algorithm 1).

    Parameters
    ----------
    net : JacobianMLP or GlobalMLP
    encoder : PointNetEncoder, optional
        When given, ``forward`` takes sampled points and encodes them into ``z``.
    """

    def __init__(self, net: nn.Module, encoder: PointNetEncoder | None = None):
        super().__init__()
        self.net, self.encoder = net, encoder

    def jacobians(self, mesh, z: torch.Tensor) -> torch.Tensor:
        """Restricted predictions ``R`` ``(B, m, 3, 2)`` for a :class:`njf.preprocess.PreparedMesh`."""
        dev, dt = z.device, z.dtype
        feats = torch.as_tensor(mesh.features, device=dev, dtype=dt)
        frames = torch.as_tensor(mesh.ops.frames, device=dev, dtype=dt)
        return restrict(self.net(z, feats), frames)

    def code(self, points_or_z: torch.Tensor) -> torch.Tensor:
        """``z`` itself, or the PointNet code of ``(B, N, in_dim)`` points."""
        return self.encoder(points_or_z) if self.encoder is not None else points_or_z

    def forward(self, mesh, z: torch.Tensor):
        """Predict a map.

        Parameters
        ----------
        mesh : PreparedMesh, or a sequence of B of them (one mesh per row of ``z``: UV patches)
        z : (B, z_dim) tensor, or (B, N, in_dim) points when the model has an encoder

        Returns
        -------
        X : (B, n, 3) tensor
            Vertex positions (centered per component). A list of B ``(1, n_b, 3)``
            tensors when ``mesh`` is a sequence.
        R : (B, m, 3, 2) tensor
            Restricted jacobians (for the jacobian loss); a list of B ``(1, m_b, 3, 2)``
            tensors when ``mesh`` is a sequence.
        """
        code = self.code(z)
        if isinstance(mesh, (list, tuple)):
            Rs = [self.jacobians(m, code[b:b + 1]) for b, m in enumerate(mesh)]
            return [m.solver.solve(R) for m, R in zip(mesh, Rs)], Rs
        R = self.jacobians(mesh, code)
        return mesh.solver.solve(R), R
