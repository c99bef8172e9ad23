"""The Taylor pair pool: queries q ~ N(p, sigma) around the MVS points, each paired with its nearest
MVS point and that point's normal and colour (paper Sec. 3.2; method.md s4 and decision 0.6)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from sparsecraft.errors import MVSError
from sparsecraft.mvs.cloud import MVSCues
from sparsecraft.render.rng import random_integers


def queries_per_point_for(num_views: int) -> int:
    """10 queries per MVS point up to 6 views, 3 above (the official DTU setting)."""
    return 10 if num_views <= 6 else 3


@dataclass
class CuePairs:
    """n Taylor pairs: query points q (n, 3) near the cues, each with its nearest cue point p (n, 3) and
    that point's unit normal (n, 3) and colour (n, 3)."""

    query: torch.Tensor
    point: torch.Tensor
    normal: torch.Tensor
    colour: torch.Tensor

    def __len__(self) -> int:
        return self.query.shape[0]

    def to(self, device: torch.device) -> CuePairs:
        return CuePairs(*(tensor.to(device) for tensor in self.fields()))

    def select(self, index: torch.Tensor) -> CuePairs:
        """The pairs at ``index`` (k,), in that order."""
        return CuePairs(*(tensor[index] for tensor in self.fields()))

    def fields(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.query, self.point, self.normal, self.colour


class TaylorPairPool:
    """Holds the cues (points (M, 3), normals (M, 3), colours (M, 3) of ``cues``, scene frame) and a pool
    of pairs.

    ``regenerate(sigma)`` draws ``queries_per_point`` queries per point with standard deviation ``sigma``,
    clamped to the [-radius, radius] cube, and pairs each with its nearest MVS point through a KD-tree.
    ``sample(n)`` draws n pairs with replacement on the requested device (``torch.randint``: no
    permutation of the pool per step).
    """

    def __init__(
        self,
        cues: MVSCues,
        queries_per_point: int = 10,
        radius: float = 1.0,
        seed: int = 0,
    ) -> None:
        points, normals, colours = cues.points, cues.normals, cues.colours
        if points.shape[0] == 0:
            raise MVSError("Taylor pair pool: the MVS cue cloud is empty")
        if not torch.isfinite(points).all():
            raise MVSError("Taylor pair pool: the MVS cue cloud has non-finite points")
        self.points = points.float().cpu()
        self.normals = torch.nn.functional.normalize(normals.float().cpu(), dim=-1)
        self.colours = colours.float().cpu()
        self.queries_per_point = queries_per_point
        self.radius = radius
        self.tree = cKDTree(self.points.numpy().astype(np.float64))
        self.seed = int(seed)
        self.rng = np.random.default_rng(seed)
        self.sigma: float | None = None
        self._device_pool: CuePairs | None = None
        self._pool: CuePairs | None = None

    def __len__(self) -> int:
        return 0 if self._pool is None else len(self._pool)

    def regenerate(self, sigma: float, key: int | None = None) -> None:
        """New queries with standard deviation ``sigma``. With ``key`` (the training step of this
        refresh) they depend on (seed, key) alone, so a resumed run rebuilds the pool it had."""
        points = self.points.numpy().astype(np.float64)
        centres = np.repeat(points, self.queries_per_point, axis=0)
        rng = self.rng if key is None else np.random.default_rng([self.seed, int(key)])
        queries = centres + rng.normal(scale=sigma, size=centres.shape)
        queries = np.clip(queries, -self.radius, self.radius)
        _, nearest = self.tree.query(queries, k=1)
        nearest = torch.from_numpy(nearest.astype(np.int64))
        query = torch.from_numpy(queries).float()
        self._pool = CuePairs(query, self.points[nearest], self.normals[nearest], self.colours[nearest])
        self._device_pool = None
        self.sigma = float(sigma)

    def sample(
        self, n: int, device: torch.device | str = "cpu", generator: torch.Generator | None = None
    ) -> CuePairs:
        """n pairs drawn with replacement, on ``device``."""
        if self._pool is None:
            raise MVSError("Taylor pair pool sampled before regenerate(sigma) was called")
        device = torch.device(device)
        if self._device_pool is None or self._device_pool.query.device != device:
            self._device_pool = self._pool.to(device)
        return self._device_pool.select(random_integers(len(self), (n,), device, generator))
