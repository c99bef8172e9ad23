"""Random draws for the renderer on any device from a generator that may live on another (a CPU
generator serves CUDA tensors, so runs are reproducible across devices), and the per-step generators
that make a resumed run draw what an uninterrupted one drew."""

from __future__ import annotations

import torch


def random_uniform(
    shape: tuple[int, ...], device: torch.device, dtype: torch.dtype, generator: torch.Generator | None
) -> torch.Tensor:
    """U[0, 1) samples on ``device``, drawn on the generator's own device (a CPU generator serves CUDA)."""
    if generator is None:
        return torch.rand(shape, device=device, dtype=dtype)
    return torch.rand(shape, generator=generator, device=generator.device, dtype=dtype).to(device)


def random_integers(
    high: int, shape: tuple[int, ...], device: torch.device, generator: torch.Generator | None
) -> torch.Tensor:
    """Uniform int64 in [0, high) on ``device`` (see ``random_uniform`` for the generator device)."""
    if generator is None:
        return torch.randint(high, shape, device=device)
    return torch.randint(high, shape, generator=generator, device=generator.device).to(device)


# Independent streams of one step: what the training step draws, and the occupancy grid's refresh.
TRAINING_STREAM, OCCUPANCY_STREAM = 1, 2


def step_generator(seed: int, step: int, stream: int) -> torch.Generator:
    """A CPU generator whose draws depend on (seed, step, stream) only. Training draws its rays, fill
    colours, eikonal points and pairs from it, so a run resumed from a checkpoint at step k makes the
    same draws at step k + 1 as a run never stopped, whatever else (data loaders, validation) drew
    from torch's global generator in between."""
    mixed = int(seed) * 0x9E3779B97F4A7C15 + int(step) * 0xBF58476D1CE4E5B9 + int(stream) * 0x94D049BB133111EB
    return torch.Generator().manual_seed(mixed % (1 << 63))
