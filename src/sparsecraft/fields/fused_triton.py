"""The fused hash-grid encoder for CUDA tensors, in Triton: no tiny-cuda-nn, no nvcc build step.

Same function as :class:`sparsecraft.fields.hash_grid.HashGrid` (and the C++ CPU encoder): one program
per block of points and level computes the 8 corners and trilinear weights in registers, gathers the
entry-major table and writes the level's features; the backward recomputes the corners and scatters
``weight * upstream`` into the table gradient with atomic adds. Triton is imported lazily; without it
(or without a GPU) :class:`~sparsecraft.fields.fused_cpu.FusedHashGrid` keeps the torch encoder for
CUDA tensors. With ``TRITON_INTERPRET=1`` set before the first import, the kernels run on CPU tensors
through Triton's interpreter, which is how the tests check them on machines without a GPU.
"""

from __future__ import annotations

import functools
import os
from types import ModuleType

import torch

BLOCK_POINTS = 256


@functools.lru_cache(maxsize=1)
def _kernels() -> tuple[ModuleType | None, str]:
    try:
        from sparsecraft.fields import triton_kernels
    except ImportError as error:
        return None, f"triton is not importable ({error})"
    return triton_kernels, ""


def triton_unavailable_reason() -> str:
    return _kernels()[1]


def triton_usable(tensor: torch.Tensor) -> bool:
    """Whether the Triton kernels can run on ``tensor``: CUDA with Triton, or Triton's interpreter."""
    if tensor.dtype != torch.float32:
        return False
    if tensor.device.type != "cuda" and os.environ.get("TRITON_INTERPRET") != "1":
        return False
    return _kernels()[0] is not None


def triton_forward(points: torch.Tensor, table: torch.Tensor, layout: tuple, n_levels: int) -> torch.Tensor:
    """points (P, 3) float32, table (N, F) float32 -> (P, L * F); levels >= n_levels are zero."""
    kernels = _kernels()[0]
    scales, resolutions, offsets, sizes, n_dense = layout
    n_points, n_features = points.shape[0], table.shape[1]
    row = scales.numel() * n_features
    out = torch.zeros(n_points, row, device=points.device, dtype=torch.float32)
    if n_points and n_levels:
        grid = (triton_cdiv(n_points, BLOCK_POINTS), n_levels)
        kernels.encode_kernel[grid](
            points, out, table, scales, resolutions, offsets, sizes, n_dense, n_points, row,
            N_FEATURES=n_features, BLOCK=BLOCK_POINTS, BACKWARD=False,
        )  # fmt: skip
    return out


def triton_backward(
    grad_out: torch.Tensor, points: torch.Tensor, n_entries: int, layout: tuple, n_levels: int
) -> torch.Tensor:
    """grad_out (P, L * F) -> grad_table (N, F), float32."""
    kernels = _kernels()[0]
    scales, resolutions, offsets, sizes, n_dense = layout
    n_points = points.shape[0]
    row = grad_out.shape[1]
    n_features = row // scales.numel()
    grad_table = torch.zeros(n_entries, n_features, device=points.device, dtype=torch.float32)
    if n_points and n_levels:
        grid = (triton_cdiv(n_points, BLOCK_POINTS), n_levels)
        kernels.encode_kernel[grid](
            points, grad_out.float().contiguous(), grad_table, scales, resolutions, offsets, sizes,
            n_dense, n_points, row, N_FEATURES=n_features, BLOCK=BLOCK_POINTS, BACKWARD=True,
        )  # fmt: skip
    return grad_table


def triton_cdiv(a: int, b: int) -> int:
    return -(-a // b)
