"""Training losses of eq. (7)-(9)."""
from __future__ import annotations

import torch


def center(X: torch.Tensor, masses: torch.Tensor, components: torch.Tensor | None = None,
           n_components: int | None = None) -> torch.Tensor:
    """Shift each component of ``X`` so its lumped-mass centroid is the origin.

    Parameters
    ----------
    X : (B, n, d) tensor
    masses : (n,) tensor
    components : (n,) int64 tensor, optional
        Component label per vertex, ``0 .. n_components - 1``; ``None`` means one component.
    n_components : int, optional
        The number of labels; counted from ``components`` when not given (which waits for a GPU: training
        passes it).

    Returns
    -------
    (B, n, d) tensor
    """
    w = masses[None, :, None]
    if components is not None and n_components is None:  # given labels count (they were ignored without it)
        n_components = int(components.max()) + 1
    if components is None or n_components == 1:
        return X - (w * X).sum(1, keepdim=True) / masses.sum()
    B, n, d = X.shape
    idx = components[None, :, None].expand(B, n, d)
    sums = torch.zeros(B, n_components, d, dtype=X.dtype, device=X.device).scatter_add_(1, idx, w * X)
    tot = torch.zeros(n_components, dtype=X.dtype, device=X.device).scatter_add_(0, components, masses)
    return X - (sums / tot[None, :, None]).gather(1, idx)


def vertex_loss(X: torch.Tensor, X_gt: torch.Tensor, masses: torch.Tensor, components=None,
                n_components: int | None = None) -> torch.Tensor:
    """Eq. (7): ``Σ_j |V_j| ‖Φ_j − Ψ_j‖²`` after centering both (per component: see :func:`center`), averaged
    over the batch.

    Parameters
    ----------
    X, X_gt : (B, n, d) tensors
    masses : (n,) tensor
        Lumped vertex masses of the source mesh.
    components, n_components
        As :func:`center`'s.
    """
    diff = center(X, masses, components, n_components) - center(X_gt, masses, components, n_components)
    return (masses[None, :] * (diff**2).sum(-1)).sum(-1).mean()


def jacobian_loss(R: torch.Tensor, J_gt: torch.Tensor, areas: torch.Tensor) -> torch.Tensor:
    """Eq. (8): ``Σ_j |t_j| ‖R_j − J_j‖_F²``, averaged over the batch.

    Parameters
    ----------
    R, J_gt : (B, m, d, 2) tensors, in the same frames
    areas : (m,) tensor
    """
    return (areas[None, :] * ((R - J_gt) ** 2).sum((-1, -2))).sum(-1).mean()


def total_loss(X, X_gt, R, J_gt, masses, areas, components=None, n_components: int | None = None,
               vertex_weight: float = 10.0) -> tuple[torch.Tensor, dict[str, float]]:
    """Eq. (9): ``10 · l_vertex + l_jacobian``; also returns both parts as floats."""
    lv = vertex_loss(X, X_gt, masses, components, n_components)
    lj = jacobian_loss(R, J_gt, areas)
    return vertex_weight * lv + lj, {"vertex": lv.detach().item(), "jacobian": lj.detach().item()}
