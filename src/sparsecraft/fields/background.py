"""NeRF++ / mip-NeRF-360 style background field outside the SDF's cube (method brief section 1.4).

Points are contracted into a ball of radius 2 (``x / R``; ``(2 - 1/|x|) x/|x|`` beyond the unit sphere)
and mapped to [0, 1]^3 for a small progressive hash grid. A density MLP gives 8 outputs: density is
``trunc_exp(out[0] + density_bias)`` and all 8 are the feature that, with SH(d), feeds the colour MLP.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from sparsecraft.fields.hash_grid import HashGridLayout
from sparsecraft.fields.mlp import MLP
from sparsecraft.fields.sh import sh_output_dim, spherical_harmonics
from sparsecraft.fields.tcnn_backend import make_hash_grid

TRUNC_EXP_MAX_EXPONENT = 15.0
# The official background grid, 16 levels up to resolution 64; the other settings as the SDF's grid.
BACKGROUND_GRID_LAYOUT = HashGridLayout(n_levels=16, finest_resolution=64)


class _TruncExp(torch.autograd.Function):
    """exp(x) forward; backward uses exp(min(x, 15)) so that large pre-activations cannot blow up."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x)
        return torch.exp(x)

    @staticmethod
    def backward(ctx: Any, grad_output: torch.Tensor) -> torch.Tensor:
        (x,) = ctx.saved_tensors
        return grad_output * torch.exp(x.clamp(max=TRUNC_EXP_MAX_EXPONENT))


def trunc_exp(x: torch.Tensor) -> torch.Tensor:
    """Elementwise exp with the instant-ngp truncated gradient. x: any shape."""
    return _TruncExp.apply(x)


def contract_unbounded_sphere(points: torch.Tensor, radius: float = 1.0) -> torch.Tensor:
    """Scene points (P, 3) -> contracted coordinates in [0, 1]^3 (P, 3).

    Inside the sphere of radius R the map is affine (x / 4R + 1/2); outside, |x| -> 2 - 1/|x| maps all
    of space into the ball of radius 2, which x / 4 + 1/2 maps into the unit cube. Continuous (with
    continuous first derivative) at |x| = R.
    """
    scaled = points / radius
    norm = scaled.norm(dim=-1, keepdim=True)
    safe_norm = norm.clamp_min(1.0)  # equals norm wherever the contraction applies
    contracted = torch.where(norm > 1.0, (2.0 - 1.0 / safe_norm) * scaled / safe_norm, scaled)
    return contracted / 4.0 + 0.5


class BackgroundField(nn.Module):
    """forward(points (P, 3), directions (P, 3)) -> (density (P,), rgb (P, 3)); density(points) -> (P,)."""

    def __init__(
        self,
        radius: float = 1.0,
        backend: str = "torch",
        density_hidden_dim: int = 64,
        density_n_hidden_layers: int = 1,
        feature_dim: int = 8,
        density_bias: float = -1.0,
        color_hidden_dim: int = 64,
        color_n_hidden_layers: int = 3,
        sh_degree: int = 4,
        active_levels: int | None = None,
        device: torch.device | str | None = None,
        tcnn_dtype: str | None = None,
        **layout: int,
    ) -> None:
        """layout: the hash grid's :class:`~sparsecraft.fields.hash_grid.HashGridLayout` fields by name
        (n_levels, ..., finest_resolution); those not given are ``BACKGROUND_GRID_LAYOUT``'s."""
        super().__init__()
        self.radius = float(radius)
        self.density_bias = float(density_bias)
        self.sh_degree = int(sh_degree)
        self.feature_dim = int(feature_dim)
        self.encoding = make_hash_grid(
            backend,
            device,
            active_levels=active_levels,
            tcnn_dtype=tcnn_dtype,
            **{**asdict(BACKGROUND_GRID_LAYOUT), **layout},
        )
        self.density_mlp = MLP(
            self.encoding.output_dim, self.feature_dim, density_hidden_dim, density_n_hidden_layers, "relu"
        )
        color_in = self.feature_dim + sh_output_dim(self.sh_degree)
        self.color_mlp = MLP(color_in, 3, color_hidden_dim, color_n_hidden_layers, "relu")

    def set_active_levels(self, n: int) -> None:
        self.encoding.set_active_levels(n)

    def _density_and_feature(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        encoded = self.encoding(contract_unbounded_sphere(points, self.radius)).to(points.dtype)
        feature = self.density_mlp(encoded)
        density = trunc_exp(feature[:, 0] + self.density_bias)
        return density, feature

    def density(self, points: torch.Tensor) -> torch.Tensor:
        """points: (P, 3) scene frame -> density (P,) >= 0."""
        return self._density_and_feature(points)[0]

    def forward(self, points: torch.Tensor, directions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        density, feature = self._density_and_feature(points)
        direction_code = spherical_harmonics(F.normalize(directions, dim=-1), self.sh_degree)
        rgb = torch.sigmoid(self.color_mlp(torch.cat([feature, direction_code.to(feature.dtype)], dim=-1)))
        return density, rgb
