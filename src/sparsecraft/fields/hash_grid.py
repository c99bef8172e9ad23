"""Multi-resolution hash grid encoding in pure torch, with tiny-cuda-nn's ``HashGrid`` semantics.

The indexing follows tiny-cuda-nn (``grid.h``) exactly, so a table trained with one backend can be loaded
into the other (``flat_params`` / ``load_flat_params`` convert between the layouts):

- level ``l`` has scale ``base * 2^(l * log2 s) - 1`` (float32 arithmetic, as tcnn) and
  resolution ``ceil(scale) + 1``;
- a point ``x in [0, 1]^3`` lands at ``x * scale + 0.5``; floor / fraction give the cell and the
  trilinear weights;
- a level is indexed densely (``x + y*res + z*res^2``) when ``res^3`` fits in its table, else with the
  coherent prime hash ``(x*1) ^ (y*2654435761) ^ (z*805459861)`` in uint32 arithmetic; either index is
  taken modulo the level's table size;
- table sizes are ``min(T, next_multiple(res^3, 8))``, all levels stored in one flat table with offsets;
- the output is level-major: ``[L0f0, L0f1, L1f0, ...]``.

The progressive schedule of SparseCraft (method brief, section 3) lives here too, as pure functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from sparsecraft.errors import ConfigError

HASH_PRIMES = (1, 2654435761, 805459861)
UINT32_MASK = 0xFFFFFFFF
MAX_LOG2_HASHMAP_SIZE = 30
INT32_MAX = (1 << 31) - 1
# int64 corner indices computed at once before they are stored as int32 (bounds that transient).
INDEX_BLOCK_ENTRIES = 1 << 24


def per_level_scale_from_resolutions(base_resolution: int, finest_resolution: int, n_levels: int) -> float:
    """Geometric growth factor between levels: exp2(log2(finest / base) / (n_levels - 1))."""
    if n_levels < 1 or base_resolution < 1 or finest_resolution < base_resolution:
        raise ConfigError(
            f"hash grid: need n_levels >= 1 and 1 <= base_resolution <= finest_resolution, got "
            f"n_levels={n_levels}, base_resolution={base_resolution}, finest_resolution={finest_resolution}"
        )
    if n_levels == 1:
        return 1.0
    return float(2.0 ** (math.log2(finest_resolution / base_resolution) / (n_levels - 1)))


def tcnn_level_scales(n_levels: int, base_resolution: int, per_level_scale: float) -> list[float]:
    """Per-level scales ``exp2f(l * log2f(s)) * base - 1`` evaluated in float32 like tiny-cuda-nn.

    The float32 rounding matters at the finest DTU level: s = 1.2229137 rounds up in float32, so the
    scale of level 31 is 2047.0027 rather than 2047 and tcnn's resolution there is 2049, not 2048.
    """
    log2_scale = np.log2(np.float32(per_level_scale))
    scales = []
    for level in range(n_levels):
        value = np.exp2(np.float32(level) * log2_scale) * np.float32(base_resolution) - np.float32(1.0)
        scales.append(float(np.float32(value)))
    return scales


def grid_resolution(scale: float) -> int:
    """Number of grid vertices per axis of a level with the given scale: ceil(scale) + 1."""
    return int(math.ceil(scale)) + 1


def level_table_sizes(resolutions: list[int], log2_hashmap_size: int) -> list[int]:
    """Entries per level: min(2^log2_hashmap_size, res^3 rounded up to a multiple of 8)."""
    hashmap_size = 1 << log2_hashmap_size
    sizes = []
    for res in resolutions:
        dense_size = -(-(res**3) // 8) * 8
        sizes.append(min(hashmap_size, dense_size))
    return sizes


def progressive_active_levels(
    step: int, start_level: int = 1, start_step: int = 0, *, update_steps: int, n_levels: int
) -> int:
    """Active level count L(step) = min(start_level + max(step - start_step, 0) // update_steps, n_levels)."""
    if update_steps < 1:
        raise ConfigError(f"progressive hash grid: update_steps must be >= 1, got {update_steps}")
    return int(min(start_level + max(step - start_step, 0) // update_steps, n_levels))


def progressive_fd_eps(
    active_levels: int, base_resolution: int, per_level_scale: float, radius: float = 1.0
) -> float:
    """Finite-difference step tied to the finest active level: 2R / (base * s^(L - 1)), in scene units.

    This uses the real-valued resolution base * s^(L-1), not tcnn's integer one (method brief, section 3).
    """
    if active_levels < 1:
        raise ConfigError(f"progressive_fd_eps: active_levels must be >= 1, got {active_levels}")
    return float(2.0 * radius / (base_resolution * per_level_scale ** (active_levels - 1)))


@dataclass(frozen=True)
class HashGridLayout:
    """The tcnn ``HashGrid`` settings that fix a grid's shape, with the DTU values as defaults.

    Every backend (:class:`HashGrid`, the fused and tcnn grids), ``make_hash_grid`` and the fields that own
    a grid take these as keyword arguments of the same names, which is also how the configs spell them.
    """

    n_levels: int = 32
    n_features_per_level: int = 2
    log2_hashmap_size: int = 19
    base_resolution: int = 4
    finest_resolution: int = 2048


class ProgressiveLevelState:
    """What the hash-grid backends share (a mixin for an nn.Module): the tcnn-style configuration and the
    level geometry it implies (:meth:`init_layout`), and the progressive level mask: ``active_levels`` is
    a checkpointed buffer, levels >= it output zeros."""

    def init_layout(self, layout: HashGridLayout) -> list[float]:
        """Set the configuration and each level's resolution and table size; returns the level scales (L,)."""
        self.n_levels = int(layout.n_levels)
        self.n_features_per_level = int(layout.n_features_per_level)
        self.log2_hashmap_size = int(layout.log2_hashmap_size)
        self.base_resolution = int(layout.base_resolution)
        self.finest_resolution = int(layout.finest_resolution)
        self.per_level_scale = per_level_scale_from_resolutions(
            layout.base_resolution, layout.finest_resolution, layout.n_levels
        )
        self.output_dim = self.n_levels * self.n_features_per_level
        scales = tcnn_level_scales(self.n_levels, self.base_resolution, self.per_level_scale)
        self.level_resolutions = [grid_resolution(scale) for scale in scales]
        self.level_table_sizes = level_table_sizes(self.level_resolutions, self.log2_hashmap_size)
        return scales

    def init_level_state(self, active_levels: int | None) -> None:
        self.register_buffer("level_ids", torch.arange(self.n_levels), persistent=False)
        # Saved in checkpoints so a resumed run keeps its progressive state.
        self.register_buffer("active_levels", torch.tensor(self.n_levels, dtype=torch.int64))
        self._n_active = self.n_levels
        self.register_load_state_dict_post_hook(_refresh_active_level_count)
        self.set_active_levels(self.n_levels if active_levels is None else active_levels)

    @property
    def n_active_levels(self) -> int:
        return self._n_active

    def set_active_levels(self, n: int) -> None:
        """Enable levels [0, n); levels >= n output zeros. 0 <= n <= n_levels."""
        n = int(n)
        if not 0 <= n <= self.n_levels:
            raise ConfigError(f"hash grid: active levels must be in [0, {self.n_levels}], got {n}")
        self._n_active = n
        self.active_levels.fill_(n)

    def level_mask(self, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """(L * F,) 0/1 mask of active output channels, level-major."""
        active = (self.level_ids < self.active_levels).to(dtype)
        return active.repeat_interleave(self.n_features_per_level)


class HashGrid(ProgressiveLevelState, nn.Module):
    """tcnn-compatible multi-resolution hash encoding with a progressive level mask.

    forward(x: (P, 3) in [0, 1]^3) -> (P, n_levels * n_features_per_level), level-major.

    All levels' tables live in one Parameter ``table`` of shape (sum of level sizes, F), level ``l``
    occupying rows [offset_l, offset_l + size_l). Entry-major storage, tcnn's flat layout, keeps the F
    features of one vertex in one cache line: a lookup is one random memory access, not F. Checkpoints
    written with the earlier feature-major (F, N) table load unchanged (they are transposed on load), and
    so do tcnn's (its flat ``encoding.params``).

    Levels >= ``active_levels`` contribute exactly zero (and get zero gradient). With
    ``skip_inactive_levels`` (default) they are not evaluated at all, which gives the same values and
    gradients as computing and multiplying by a 0/1 mask, for less work early in training.

    Inputs outside [0, 1] are accepted and indexed with tcnn's uint32 wrap-around, but carry no meaning.
    Keep the module in float32 or float64 (use autocast for mixed precision): ``.half()`` would round
    the level scales held in a buffer.
    """

    def __init__(
        self,
        *,
        active_levels: int | None = None,
        skip_inactive_levels: bool = True,
        init_scale: float = 1e-4,
        **layout: int,
    ) -> None:
        """layout: the :class:`HashGridLayout` fields by name (n_levels, ..., finest_resolution)."""
        super().__init__()
        grid_layout = HashGridLayout(**layout)
        if not 1 <= grid_layout.log2_hashmap_size <= MAX_LOG2_HASHMAP_SIZE:
            raise ConfigError(
                f"hash grid: log2_hashmap_size must be in [1, {MAX_LOG2_HASHMAP_SIZE}], "
                f"got {grid_layout.log2_hashmap_size}"
            )
        if grid_layout.n_features_per_level < 1:
            raise ConfigError(
                f"hash grid: n_features_per_level must be >= 1, got {grid_layout.n_features_per_level}"
            )
        scales = self.init_layout(grid_layout)
        self.skip_inactive_levels = bool(skip_inactive_levels)
        self.level_offsets = [0]
        for size in self.level_table_sizes[:-1]:
            self.level_offsets.append(self.level_offsets[-1] + size)
        self.n_entries = sum(self.level_table_sizes)
        # Dense iff res^3 fits the level's table; resolutions grow with the level, so dense levels come first.
        is_dense = [res**3 <= size for res, size in zip(self.level_resolutions, self.level_table_sizes)]
        self.n_dense_levels = sum(is_dense)
        if any(is_dense[self.n_dense_levels :]):
            raise ConfigError("hash grid: dense levels must precede hashed levels (non-monotone resolutions)")
        hashed_sizes = self.level_table_sizes[self.n_dense_levels :]
        self._hashed_size_is_power_of_two = all(size & (size - 1) == 0 for size in hashed_sizes)

        self.table = nn.Parameter(torch.empty(self.n_entries, self.n_features_per_level))
        nn.init.uniform_(self.table, -init_scale, init_scale)

        resolutions = torch.tensor(self.level_resolutions, dtype=torch.int64)
        self.register_buffer("level_scales", torch.tensor(scales, dtype=torch.float32), persistent=False)
        self.register_buffer(
            "dense_strides",
            torch.stack([torch.ones_like(resolutions), resolutions, resolutions**2], dim=-1),
            persistent=False,
        )  # (L, 3)
        self.register_buffer(
            "level_offsets_tensor", torch.tensor(self.level_offsets, dtype=torch.int64), persistent=False
        )
        self.register_buffer(
            "level_sizes_tensor", torch.tensor(self.level_table_sizes, dtype=torch.int64), persistent=False
        )
        self.register_buffer("hash_primes", torch.tensor(HASH_PRIMES, dtype=torch.int64), persistent=False)
        self.init_level_state(active_levels)

    def flat_params(self) -> torch.Tensor:
        """(n_entries * F,) copy of the table in tcnn's flat parameter layout (entry-major)."""
        return self.table.detach().reshape(-1).clone()

    def load_flat_params(self, flat: torch.Tensor) -> None:
        """Load a tcnn-layout flat parameter vector (n_entries * F,)."""
        if flat.numel() != self.table.numel():
            raise ConfigError(f"hash grid: expected {self.table.numel()} flat parameters, got {flat.numel()}")
        with torch.no_grad():
            self.table.copy_(flat.reshape(self.n_entries, self.n_features_per_level))

    def _load_from_state_dict(
        self, state_dict: dict[str, Any], prefix: str, *args: Any, **kwargs: Any
    ) -> None:
        flat = state_dict.pop(prefix + "encoding.params", None)
        if flat is not None and prefix + "table" not in state_dict:
            # Saved by the tcnn grid: its flat vector is this table's rows in order.
            if flat.numel() != self.table.numel():
                raise ConfigError(
                    f"{prefix}encoding.params holds {flat.numel()} values, this grid's table "
                    f"{self.table.numel()}: the checkpoint was trained with another hash grid size"
                )
            state_dict[prefix + "table"] = flat.reshape(self.table.shape).to(self.table.dtype)
        table = state_dict.get(prefix + "table")
        feature_major = (self.n_features_per_level, self.n_entries)
        if table is not None and tuple(table.shape) == feature_major != tuple(self.table.shape):
            state_dict[prefix + "table"] = table.t().contiguous()
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (P, 3) in [0, 1]^3 -> features (P, L * F)."""
        if x.ndim != 2 or x.shape[-1] != 3:
            raise ValueError(f"HashGrid expects points of shape (P, 3), got {tuple(x.shape)}")
        n_points = x.shape[0]
        n_compute = self._n_active if self.skip_inactive_levels else self.n_levels
        if n_compute > 0:
            features = self._encode_levels(x, n_compute)  # (F, n, P)
        else:
            features = self.table.new_zeros(self.n_features_per_level, 0, n_points)
        if n_compute < self.n_levels:
            padding = features.new_zeros(self.n_features_per_level, self.n_levels - n_compute, n_points)
            features = torch.cat([features, padding], dim=1)
        # (F, L, P) -> (P, L, F) -> (P, L * F), level-major per point.
        encoded = features.permute(2, 1, 0).reshape(n_points, self.output_dim)
        if not self.skip_inactive_levels:
            encoded = encoded * self.level_mask(self.table.dtype)
        return encoded

    def _encode_levels(self, x: torch.Tensor, n_levels: int) -> torch.Tensor:
        """Trilinear lookups of levels [0, n_levels) for all points at once. Returns (F, n_levels, P).

        Intermediates are laid out (level, corner, point) with points innermost, so every elementwise op
        runs over contiguous memory, and consecutive gathers stay inside one level's table (the random
        hash accesses then hit a cache-sized block).
        """
        n_points = x.shape[0]
        # Positions need at least float32: x * 2047 in half precision would lose the cell fraction.
        compute_dtype = torch.promote_types(x.dtype, torch.float32)
        scales = self.level_scales[:n_levels].to(compute_dtype)
        # Contiguous (3, P) first: elementwise outputs inherit their input's memory layout.
        coordinates = x.t().to(compute_dtype).contiguous()  # (3, P)
        positions = coordinates[None, :, :] * scales[:, None, None] + 0.5  # (n, 3, P)
        cell = torch.floor(positions)
        fraction = (positions - cell).to(self.table.dtype)  # differentiable in x; floor has zero gradient
        corner = cell.to(torch.int64)  # (n, 3, P)

        # The hash products need int64 arithmetic, but every index is below the table's entry count:
        # where int32 gathers are fast, a few levels at a time are computed in int64 and stored as int32,
        # so the index tensor that autograd keeps for the backward (8 per level and point) is half the size.
        indices = torch.empty(n_levels, 2, 2, 2, n_points, dtype=self.index_dtype(x.device), device=x.device)
        block = max(1, INDEX_BLOCK_ENTRIES // max(8 * n_points, 1))
        for first in range(0, n_levels, block):
            last = min(first + block, n_levels)
            if indices.dtype == torch.int64:
                self._level_indices(corner[first:last], first, out=indices[first:last])
                continue
            scratch = torch.empty(last - first, 2, 2, 2, n_points, dtype=torch.int64, device=x.device)
            self._level_indices(corner[first:last], first, out=scratch)
            indices[first:last].copy_(scratch)

        # Weights of the lower / upper vertex per axis: (n, 3, 2, P); their products over the axes give
        # the 8 trilinear weights in the same (dx, dy, dz) order as the indices.
        axis_weights = torch.stack([1.0 - fraction, fraction], dim=2)
        weights = (
            axis_weights[:, 0, :, None, None, :]
            * axis_weights[:, 1, None, :, None, :]
            * axis_weights[:, 2, None, None, :, :]
        ).reshape(n_levels, 8, n_points)

        corner_features = self.table.index_select(0, indices.reshape(-1)).t()  # (F, n * 8 * P)
        corner_features = corner_features.reshape(self.n_features_per_level, n_levels, 8, n_points)
        return (corner_features * weights).sum(dim=2)

    def index_dtype(self, device: torch.device) -> torch.dtype:
        """int32 corner indices on CUDA; int64 on the CPU, where the gather's backward (index_add) with
        int32 indices measured 9x slower (2.0 s against 0.21 s for 8.4M rows, torch 2.13)."""
        if device.type == "cuda" and self.n_entries <= INT32_MAX:
            return torch.int32
        return torch.int64

    def _level_indices(self, corner: torch.Tensor, first: int, out: torch.Tensor) -> None:
        """Flat table indices of the 8 corners of levels [first, first + n).

        corner: (n, 3, P) int64 lower vertices; out: (n, 2, 2, 2, P) int64, filled in place.
        """
        last = first + corner.shape[0]
        split = min(max(self.n_dense_levels, first), last)  # levels [first, split) are dense
        if split > first:
            self._dense_indices(corner[: split - first], first, out=out[: split - first])
        if last > split:
            self._hashed_indices(corner[split - first :], split, out=out[split - first :])

    def _dense_indices(self, corner: torch.Tensor, first: int, out: torch.Tensor) -> None:
        """Dense indices x + y*res + z*res^2 (uint32 wrap, modulo table size) plus level offsets.

        corner: (n, 3, P) int64 lower vertices of the dense levels [first, first + n); out:
        (n, 2, 2, 2, P) int64, filled in place.
        """
        last = first + corner.shape[0]
        strides = self.dense_strides[first:last, :, None]  # (n, 3, 1)
        lower = corner * strides
        axis_index = torch.stack([lower, lower + strides], dim=2)  # (n, 3, 2, P)
        xy_index = axis_index[:, 0, :, None, :] + axis_index[:, 1, None, :, :]  # (n, 2, 2, P)
        torch.add(xy_index[:, :, :, None, :], axis_index[:, 2, None, None, :, :], out=out)
        out.bitwise_and_(UINT32_MASK)
        out.remainder_(self.level_sizes_tensor[first:last, None, None, None, None])
        out.add_(self.level_offsets_tensor[first:last, None, None, None, None])

    def _hashed_indices(self, corner: torch.Tensor, first: int, out: torch.Tensor) -> None:
        """Coherent prime hash (x*1) ^ (y*p1) ^ (z*p2) in uint32, modulo table size, plus offsets.

        corner: (n_hashed, 3, P) int64 for levels [first, first + n_hashed); out: (n_hashed, 2, 2, 2, P).
        Products stay below 2^63 for |corner| < 2^31, and masking after the product gives the same low
        32 bits as tcnn's wrapping uint32 multiply, also for negative corners.
        """
        last = first + corner.shape[0]
        sizes = self.level_sizes_tensor[first:last, None, None, None]  # (n, 1, 1, 1)
        # (c + 1) * p = c * p + p: one int64 multiply per axis and vertex pair instead of two.
        lower = corner * self.hash_primes[:, None]
        axis_hash = torch.stack([lower, lower + self.hash_primes[:, None]], dim=2)  # (n, 3, 2, P)
        if self._hashed_size_is_power_of_two:
            # x mod 2^k only depends on the low k bits, and masking commutes with xor.
            axis_hash.bitwise_and_(sizes - 1)
        else:
            axis_hash.bitwise_and_(UINT32_MASK)
        xy_hash = axis_hash[:, 0, :, None, :] ^ axis_hash[:, 1, None, :, :]  # (n, 2, 2, P)
        torch.bitwise_xor(xy_hash[:, :, :, None, :], axis_hash[:, 2, None, None, :, :], out=out)
        if not self._hashed_size_is_power_of_two:
            out.remainder_(sizes[..., None])
        out.add_(self.level_offsets_tensor[first:last, None, None, None, None])

    def extra_repr(self) -> str:
        return (
            f"n_levels={self.n_levels}, n_features_per_level={self.n_features_per_level}, "
            f"log2_hashmap_size={self.log2_hashmap_size}, base_resolution={self.base_resolution}, "
            f"finest_resolution={self.finest_resolution}, per_level_scale={self.per_level_scale:.6f}, "
            f"dense_levels={self.n_dense_levels}, entries={self.n_entries}"
        )


def _refresh_active_level_count(module: nn.Module, incompatible_keys: object) -> None:
    """Keep the Python-side level count in step with a loaded ``active_levels`` buffer."""
    del incompatible_keys
    module._n_active = int(module.active_levels)
