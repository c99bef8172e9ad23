"""Foreground occupancy grid with nerfacc 0.3 semantics (method.md section 2).

The grid covers the cube [-R, R]^3 with resolution^3 cells. Each cell keeps a running occupancy value;
an update evaluates the caller's occupancy function at one random point per chosen cell and keeps the
maximum of the decayed old value and the new one (EMA max). A cell is occupied when its value exceeds
min(mean occupancy, threshold). Marching keeps only samples in occupied cells.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from sparsecraft.errors import ConfigError
from sparsecraft.render.rng import random_integers, random_uniform


def sdf_occupancy(sdf: torch.Tensor, inv_s: torch.Tensor | float, step_size: float) -> torch.Tensor:
    """NeuS alpha of one step for a ray along the normal, the occupancy value of an SDF point.

    sdf: (P,); inv_s: scalar; returns (P,) in [0, 1]. With prev = sdf + step/2, next = sdf - step/2:
    clip((sigmoid(s prev) - sigmoid(s next) + 1e-5) / (sigmoid(s prev) + 1e-5), 0, 1). Deep inside
    (both sigmoids 0) this is 1, so the interior stays occupied, as in the official code.
    """
    prev_cdf = torch.sigmoid((sdf + 0.5 * step_size) * inv_s)
    next_cdf = torch.sigmoid((sdf - 0.5 * step_size) * inv_s)
    return ((prev_cdf - next_cdf + 1e-5) / (prev_cdf + 1e-5)).clamp(0.0, 1.0)


def should_update(step: int, every_n: int = 16) -> bool:
    """Whether the grid is updated at this global step (nerfacc ``every_n_step``)."""
    return step % every_n == 0


def is_warmup(step: int, warmup_steps: int = 256) -> bool:
    """Whether an update at this step evaluates every cell instead of a random subset."""
    return step < warmup_steps


def dilate_cells(binary: torch.Tensor) -> torch.Tensor:
    """(N, N, N) bool -> (N, N, N) bool: a cell is set when it or one of its 26 neighbours is."""
    grid = binary.to(torch.float32)[None, None]
    return torch.nn.functional.max_pool3d(grid, 3, stride=1, padding=1)[0, 0] > 0


class OccupancyGrid(nn.Module):
    """Binary occupancy of the cube [-radius, radius]^3 for sample skipping.

    Buffers (checkpointed): ``occupancy`` (resolution^3,) float running values, ``binary``
    (resolution, resolution, resolution) bool, indexed [x, y, z]; the flat cell index is
    x * res^2 + y * res + z. Starts all occupied so the first steps march everywhere.
    """

    occupancy: torch.Tensor
    binary: torch.Tensor

    def __init__(
        self,
        radius: float = 1.0,
        resolution: int = 128,
        ema_decay: float = 0.95,
        occ_threshold: float = 0.001,
        eval_chunk: int = 65536,
    ) -> None:
        super().__init__()
        if resolution < 1:
            raise ConfigError(f"occupancy grid resolution must be >= 1, got {resolution}")
        if radius <= 0:
            raise ConfigError(f"occupancy grid radius must be > 0, got {radius}")
        self.radius = float(radius)
        self.resolution = int(resolution)
        self.ema_decay = float(ema_decay)
        self.occ_threshold = float(occ_threshold)
        self.eval_chunk = int(eval_chunk)
        self.register_buffer("occupancy", torch.zeros(self.resolution**3))
        self.register_buffer("binary", torch.ones((self.resolution,) * 3, dtype=torch.bool))

    @property
    def num_cells(self) -> int:
        return self.resolution**3

    @property
    def cell_size(self) -> float:
        return 2.0 * self.radius / self.resolution

    def cell_indices(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat cell index (P,) int64 of each point and whether it lies in the cube (P,) bool.

        points: (P, 3). Points on the upper faces belong to the last cell.
        """
        inside = (points.abs() <= self.radius).all(dim=-1)
        unit = (points + self.radius) / (2.0 * self.radius)
        coords = torch.floor(unit * self.resolution).to(torch.long).clamp(0, self.resolution - 1)
        res = self.resolution
        return coords[:, 0] * res * res + coords[:, 1] * res + coords[:, 2], inside

    def cell_coords(self, indices: torch.Tensor) -> torch.Tensor:
        """Integer cell coordinates (n, 3) of flat indices (n,)."""
        res = self.resolution
        return torch.stack([indices // (res * res), (indices // res) % res, indices % res], dim=-1)

    def random_points_in_cells(
        self, indices: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """One uniform random point (n, 3) inside each cell of ``indices`` (n,)."""
        jitter = random_uniform((indices.shape[0], 3), indices.device, self.occupancy.dtype, generator)
        unit = (self.cell_coords(indices).to(self.occupancy.dtype) + jitter) / self.resolution
        return unit * (2.0 * self.radius) - self.radius

    def query(self, points: torch.Tensor) -> torch.Tensor:
        """(P,) bool: the point lies in an occupied cell. points: (P, 3); outside the cube -> False."""
        indices, inside = self.cell_indices(points)
        return self.binary.view(-1)[indices] & inside

    def query_dilated(self, points: torch.Tensor) -> torch.Tensor:
        """(P,) bool: the point's cell or one of its 26 neighbours is occupied; points outside the cube
        count as in the nearest cell (clamping moves a point towards every point of the cube, so a
        sample within a cell per axis of it stays within a cell of the clamped point)."""
        indices, _ = self.cell_indices(points)
        return self.dilated_binary().view(-1)[indices]

    def dilated_binary(self) -> torch.Tensor:
        """The binary grid dilated by one cell (3x3x3), recomputed when ``binary`` has changed."""
        if self.binary.is_inference():  # no version counter to tell a change by
            return dilate_cells(self.binary)
        key = (self.binary.data_ptr(), self.binary._version, self.binary.device)
        if getattr(self, "_dilated_key", None) != key:
            self._dilated = dilate_cells(self.binary)
            self._dilated_key = key
        return self._dilated

    def occupied_fraction(self) -> float:
        """Fraction of occupied cells in [0, 1]."""
        return float(self.binary.float().mean())

    def cells_to_update(self, warmup: bool, generator: torch.Generator | None = None) -> torch.Tensor:
        """Flat indices to evaluate: all cells in warmup, else N/4 uniform cells plus up to N/4 occupied.

        The occupied cells are drawn with replacement when there are more than N/4 of them, so an index
        may repeat; ``update`` reduces repeats with a max.
        """
        device = self.occupancy.device
        if warmup:
            return torch.arange(self.num_cells, device=device)
        quarter = max(self.num_cells // 4, 1)
        uniform = random_integers(self.num_cells, (quarter,), device, generator)
        occupied = torch.nonzero(self.binary.view(-1)).view(-1)
        if occupied.numel() > quarter:
            occupied = occupied[random_integers(occupied.numel(), (quarter,), device, generator)]
        return torch.cat([uniform, occupied])

    @torch.no_grad()
    def update(
        self,
        occ_eval_fn: Callable[[torch.Tensor], torch.Tensor],
        warmup: bool,
        generator: torch.Generator | None = None,
    ) -> None:
        """Refresh the grid from ``occ_eval_fn(points (P, 3)) -> (P,)`` occupancy values (e.g. sdf_occupancy).

        Only the evaluated cells decay: occ = max(occ * decay, new), as nerfacc 0.3 does.
        """
        indices = self.cells_to_update(warmup, generator)
        points = self.random_points_in_cells(indices, generator)
        values = torch.cat(
            [
                occ_eval_fn(points[begin : begin + self.eval_chunk]).reshape(-1)
                for begin in range(0, points.shape[0], self.eval_chunk)
            ]
        ).to(self.occupancy.dtype)
        if values.shape[0] != indices.shape[0]:
            raise ValueError(
                f"occupancy function returned {values.shape[0]} values for {indices.shape[0]} points"
            )
        candidates = torch.maximum(self.occupancy[indices] * self.ema_decay, values)
        self.occupancy.scatter_reduce_(0, indices, candidates, reduce="amax", include_self=False)
        threshold = self.occupancy.mean().clamp(max=self.occ_threshold)
        self.binary.copy_((self.occupancy > threshold).view(self.binary.shape))
