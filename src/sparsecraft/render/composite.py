"""Volume compositing over packed ray segments (samples sorted by ray, see ``rays.py``)."""

from __future__ import annotations

import torch


def segment_starts(ray_indices: torch.Tensor, n_rays: int) -> torch.Tensor:
    """(S,) index of the first sample of each sample's ray. ray_indices: (S,) sorted."""
    counts = torch.bincount(ray_indices, minlength=n_rays)
    first = counts.cumsum(0) - counts
    return first[ray_indices]


def transmittance_weights(
    alpha: torch.Tensor, ray_indices: torch.Tensor, n_rays: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Weights w_i = alpha_i T_i with T_i = prod_{j<i, same ray} (1 - alpha_j).

    alpha: (S,) in [0, 1]; ray_indices: (S,) sorted. Returns weights (S,) and the exclusive
    transmittance T (S,), in alpha's dtype, differentiable in alpha.

    The segmented exclusive product is a global cumsum of log(1 - alpha) minus its value at each ray's
    first sample, in float64 so that subtracting large prefix sums keeps ~1e-9 accuracy. Fully opaque
    samples (alpha = 1, log = -inf) are counted separately and zero T behind them exactly.
    """
    if alpha.numel() == 0:
        return alpha.clone(), alpha.clone()
    alpha64 = alpha.to(torch.float64)
    opaque = alpha64 >= 1.0
    # Mask before the log: a -inf branch inside torch.where would still poison the gradient with NaN.
    log_clear = torch.log1p(-torch.where(opaque, torch.zeros_like(alpha64), alpha64))
    exclusive_log = torch.cumsum(log_clear, 0) - log_clear
    opaque_int = opaque.to(torch.long)
    exclusive_opaque = torch.cumsum(opaque_int, 0) - opaque_int
    first = segment_starts(ray_indices, n_rays)
    log_transmittance = exclusive_log - exclusive_log[first]
    blocked = (exclusive_opaque - exclusive_opaque[first]) > 0
    transmittance = torch.where(blocked, torch.zeros_like(alpha64), torch.exp(log_transmittance))
    transmittance = transmittance.to(alpha.dtype)
    return alpha * transmittance, transmittance


def accumulate_along_rays(
    weights: torch.Tensor, values: torch.Tensor | None, ray_indices: torch.Tensor, n_rays: int
) -> torch.Tensor:
    """Per-ray sums of w * value: (n_rays, C) for values (S, C), or (n_rays, 1) opacity for None.

    weights: (S,); ray_indices: (S,). Rays without samples get 0.
    """
    weighted = weights[:, None] if values is None else weights[:, None] * values
    out = torch.zeros((n_rays, weighted.shape[1]), device=weights.device, dtype=weighted.dtype)
    return out.index_add(0, ray_indices, weighted)


def composite_depth(
    weights: torch.Tensor, midpoints: torch.Tensor, ray_indices: torch.Tensor, n_rays: int
) -> torch.Tensor:
    """(n_rays,) expected depth sum w t_mid, not divided by opacity (a missed ray has depth 0)."""
    return accumulate_along_rays(weights, midpoints[:, None], ray_indices, n_rays)[:, 0]
