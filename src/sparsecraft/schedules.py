"""Step-based schedules as small typed objects (Hydra instantiates them with ``_target_``)."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ConstantSchedule:
    """The same value at every step."""

    value: float

    def __call__(self, step: int) -> float:
        return float(self.value)


@dataclass(frozen=True)
class LinearSchedule:
    """Linear in the global step between (start_step, start_value) and (end_step, end_value), clamped
    outside: the ``[start_step, start_value, end_value, end_step]`` schedules of instant-nsr-pl."""

    start_step: int
    start_value: float
    end_value: float
    end_step: int

    def __call__(self, step: int) -> float:
        if step <= self.start_step or self.end_step <= self.start_step:
            return float(self.start_value if step <= self.start_step else self.end_value)
        if step >= self.end_step:
            return float(self.end_value)
        fraction = (step - self.start_step) / (self.end_step - self.start_step)
        return float(self.start_value + fraction * (self.end_value - self.start_value))


@dataclass(frozen=True)
class ConstantThenExponentialLR:
    """Learning-rate factor: 1 for ``constant_steps``, then exponential decay reaching ``final_factor``
    at ``max_steps`` (the official code's ConstantLR -> ExponentialLR sequence). A callable object, so
    ``LambdaLR`` checkpoints it."""

    constant_steps: int
    max_steps: int
    final_factor: float = 0.1

    def __call__(self, step: int) -> float:
        if step < self.constant_steps:
            return 1.0
        decay_steps = max(self.max_steps - self.constant_steps, 1)
        gamma = self.final_factor ** (1.0 / decay_steps)
        return float(gamma ** min(step - self.constant_steps, decay_steps))


@dataclass(frozen=True)
class ProgressiveLevels:
    """Number of active hash-grid levels: start_level + (step - start_step) // update_steps, capped."""

    n_levels: int
    update_steps: int
    start_level: int = 1
    start_step: int = 0

    def __call__(self, step: int) -> int:
        grown = max(step - self.start_step, 0) // max(self.update_steps, 1)
        return int(min(self.start_level + grown, self.n_levels))


def progressive_fd_eps(
    active_levels: int, base_resolution: float, per_level_scale: float, radius: float
) -> float:
    """Finite-difference step: one cell of the finest active level, 2R / (base * s^(L-1)) (method.md s3)."""
    return 2.0 * radius / (base_resolution * per_level_scale ** (active_levels - 1))


def per_level_scale(base_resolution: float, finest_resolution: float, n_levels: int) -> float:
    """Geometric growth factor between hash-grid levels, exp2(log2(finest / base) / (n_levels - 1))."""
    if n_levels <= 1:
        return 1.0
    return 2.0 ** (math.log2(finest_resolution / base_resolution) / (n_levels - 1))
