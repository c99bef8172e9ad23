"""The distance grid of the synthetic scenes: an exact SDF sampled on a regular grid, whose trilinear
interpolation minus one cell diagonal is a cheap lower bound used to skip empty space and unneeded parts."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from sparsecraft.scene.sdf_shapes import Vec3


@dataclass
class DistanceGrid:
    """The exact SDF sampled at grid nodes origin + spacing * (i, j, k); values: (Nx, Ny, Nz) float32.

    Trilinear interpolation of a 1-Lipschitz function is within one cell diagonal of it, so
    ``interpolated - diagonal`` is a safe sphere-tracing step that costs one lookup instead of an exact
    evaluation. (The best single-corner Lipschitz bound is tighter but several times slower on CPU.)
    """

    origin: tuple[float, float, float]
    spacing: float
    values: torch.Tensor

    @classmethod
    def build(
        cls,
        sdf: Callable[[torch.Tensor], torch.Tensor],
        bounds_min: Vec3,
        bounds_max: Vec3,
        spacing: float,
        chunk: int = 262144,
    ) -> DistanceGrid:
        lo = np.asarray(bounds_min, dtype=np.float64)
        counts = np.ceil((np.asarray(bounds_max, dtype=np.float64) - lo) / spacing).astype(int) + 1
        nodes = grid_nodes(tuple(lo), spacing, tuple(int(c) for c in counts))
        values = torch.cat([sdf(nodes[i : i + chunk]) for i in range(0, nodes.shape[0], chunk)])
        return cls(tuple(float(v) for v in lo), float(spacing), values.reshape(*counts.tolist()).float())

    @property
    def diagonal(self) -> float:
        return self.spacing * math.sqrt(3.0)

    def contains(self, points: torch.Tensor) -> torch.Tensor:
        """Whether points (P, 3) lie inside the grid's box (P,) bool."""
        lo = points.new_tensor(self.origin)
        hi = lo + (points.new_tensor(self.values.shape) - 1.0) * self.spacing
        return ((points >= lo) & (points <= hi)).all(dim=-1)

    def interpolate(self, points: torch.Tensor) -> torch.Tensor:
        """Trilinear interpolation (P,) at points (P, 3), clamped to the grid's box."""
        points = points.detach()
        extent = (points.new_tensor(self.values.shape) - 1.0) * self.spacing
        coords = (2.0 * (points - points.new_tensor(self.origin)) / extent - 1.0).clamp(-1.0, 1.0)
        volume = self.values.to(points.device, points.dtype).permute(2, 1, 0)[
            None, None
        ]  # (1, 1, Nz, Ny, Nx)
        sampled = F.grid_sample(volume, coords.view(1, -1, 1, 1, 3), mode="bilinear", align_corners=True)
        return sampled.view(-1)

    def lower_bound(self, points: torch.Tensor) -> torch.Tensor:
        """A lower bound (P,) of the SDF at points (P, 3) inside the grid (outside: see ``contains``)."""
        return self.interpolate(points) - self.diagonal


def grid_nodes(origin: Vec3, spacing: float, counts: tuple[int, int, int]) -> torch.Tensor:
    """Nodes (Nx * Ny * Nz, 3) float32 of a regular grid, x slowest (matches values.reshape(Nx, Ny, Nz))."""
    axes = [torch.arange(n, dtype=torch.float64) * spacing + o for o, n in zip(origin, counts)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3).float()
