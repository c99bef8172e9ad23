"""Random draws for the renderer on any device from a generator that may live on another (a CPU
generator serves CUDA tensors, so runs are reproducible across devices)."""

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
