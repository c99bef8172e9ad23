"""Step-based schedules as small typed objects (Hydra instantiates them with ``_target_``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from sparsecraft.fields.hash_grid import per_level_scale_from_resolutions as per_level_scale
from sparsecraft.fields.hash_grid import (
    progressive_active_levels,
    progressive_fd_eps,
)

__all__ = [
    "ConstantSchedule",
    "ConstantThenExponentialLR",
    "LinearSchedule",
    "ProgressiveLevels",
    "WeightSchedule",
    "per_level_scale",
    "progressive_fd_eps",
]


class WeightSchedule(Protocol):
    """A loss weight as a function of the training step (ConstantSchedule, LinearSchedule)."""

    def __call__(self, step: int) -> float: ...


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
class WarmupThenExponentialLR:
    """Learning-rate factor: linear from ``start_factor`` to 1 over ``warmup_steps``, then exponential
    decay reaching ``final_factor`` at ``max_steps`` (the official custom-data LinearLR -> ExponentialLR
    sequence). A callable object, so ``LambdaLR`` checkpoints it."""

    warmup_steps: int
    max_steps: int
    start_factor: float = 0.01
    final_factor: float = 0.1

    def __call__(self, step: int) -> float:
        if step < self.warmup_steps:
            return self.start_factor + (1.0 - self.start_factor) * step / self.warmup_steps
        return ConstantThenExponentialLR(self.warmup_steps, self.max_steps, self.final_factor)(step)


@dataclass(frozen=True)
class ProgressiveLevels:
    """Number of active hash-grid levels: start_level + (step - start_step) // update_steps, capped."""

    n_levels: int
    update_steps: int
    start_level: int = 1
    start_step: int = 0

    def __call__(self, step: int) -> int:
        return progressive_active_levels(
            step, self.start_level, self.start_step, update_steps=self.update_steps, n_levels=self.n_levels
        )
