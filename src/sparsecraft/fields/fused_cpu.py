"""The fused CPU hash-grid encoder: a C++ extension (``csrc/hash_grid_cpu.cpp``) behind :class:`HashGrid`.

The pure-torch encoder materialises (levels, 8, points) int64 index and weight tensors; at 32 levels
that memory traffic, not arithmetic, bounds it. The extension computes each point's corners and weights
in registers, in one pass for the forward and one for the table gradient, parallel over the cores torch
is allowed to use. Values and gradients equal the torch encoder's to float rounding.

The extension is compiled on first use with ``torch.utils.cpp_extension.load`` (about a minute; needs a
C++ compiler) and cached under ``$TORCH_EXTENSIONS_DIR`` (default ``~/.cache/torch_extensions``), so later
runs load it in a fraction of a second. ``python -m sparsecraft.build_extensions`` builds it ahead of
time (``make install`` does).
"""

from __future__ import annotations

from pathlib import Path
from types import ModuleType
from typing import Any

import torch

from sparsecraft.cpp_extensions import load_cpp_extension
from sparsecraft.fields import fused_triton
from sparsecraft.fields.hash_grid import HashGrid

SOURCE = Path(__file__).with_name("csrc") / "hash_grid_cpu.cpp"
EXTENSION_NAME = "sparsecraft_hash_grid_cpu"


def fused_load() -> tuple[ModuleType | None, str]:
    """(the compiled extension, "") or (None, why it cannot be built here)."""
    # -ffp-contract=off (cpp_extensions.COMPILE_FLAGS): the positions x * scale + 0.5 must round as in
    # the torch reference (see the source).
    return load_cpp_extension(EXTENSION_NAME, SOURCE)


def fused_extension() -> ModuleType | None:
    """The compiled extension, building it on first call; None when it cannot be built here."""
    return fused_load()[0]


def fused_unavailable_reason() -> str:
    """Why the extension could not be built ('' when it is available)."""
    return fused_load()[1]


class _FusedEncode(torch.autograd.Function):
    """points (P, 3), table (N, F) -> (P, L * F); differentiable in the table only.

    ``on_triton`` picks the Triton kernels (CUDA tensors, or Triton's interpreter) over the C++ ones.
    """

    @staticmethod
    def forward(
        ctx: Any, points: torch.Tensor, table: torch.Tensor, layout: tuple, n_levels: int, on_triton: bool
    ) -> torch.Tensor:
        ctx.save_for_backward(points)
        ctx.grid_layout, ctx.n_entries = layout, table.shape[0]
        ctx.n_levels, ctx.on_triton = n_levels, on_triton
        if on_triton:
            return fused_triton.triton_forward(points, table, layout, n_levels)
        return fused_extension().forward(points, table, *layout, n_levels)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad_out: torch.Tensor) -> tuple[None, torch.Tensor, None, None, None]:
        (points,) = ctx.saved_tensors
        layout, n_entries, n_levels = ctx.grid_layout, ctx.n_entries, ctx.n_levels
        if ctx.on_triton:
            grad_table = fused_triton.triton_backward(grad_out, points, n_entries, layout, n_levels)
        else:
            grad_table = fused_extension().backward(grad_out, points, n_entries, *layout, n_levels)
        return None, grad_table, None, None, None


def fused_available() -> bool:
    """Whether either fused encoder can run here: the C++ one (CPU) or the Triton one (CUDA)."""
    return fused_extension() is not None or (
        torch.cuda.is_available() and not fused_triton.triton_unavailable_reason()
    )


class FusedHashGrid(HashGrid):
    """:class:`HashGrid` with fused encoders; same parameters, buffers and checkpoints.

    Inputs that need no gradient themselves (ray samples in the finite-difference mode, mesh export,
    rendering) go to the C++ extension on the CPU (float32 / float64) and to the Triton kernels on
    CUDA (float32). Input gradients (``gradient_mode=autograd``, which needs the encoder twice
    differentiable), other dtypes, and a device whose fused encoder is missing take the torch encoder
    this class inherits, which computes the same function.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._layouts: dict[tuple[str, bool], tuple] = {}

    def layout(self, device: torch.device, for_triton: bool) -> tuple:
        """(scales, resolutions, offsets, sizes, n_dense) as tensors for one kernel family, cached."""
        key = (str(device), for_triton)
        if key not in self._layouts:
            scale_dtype = torch.float32 if for_triton else torch.float64
            self._layouts[key] = (
                self.level_scales.to(device=device, dtype=scale_dtype),
                torch.tensor(self.level_resolutions, dtype=torch.int64, device=device),
                self.level_offsets_tensor.to(device),
                self.level_sizes_tensor.to(device),
                self.n_dense_levels,
            )
        return self._layouts[key]

    def fused_kernel(self, x: torch.Tensor) -> str | None:
        """'cpu', 'triton' or None (the torch encoder) for this input."""
        if x.ndim != 2 or x.shape[-1] != 3 or x.dtype != self.table.dtype or x.device != self.table.device:
            return None
        if x.requires_grad and torch.is_grad_enabled():
            return None
        if fused_triton.triton_usable(x):
            return "triton"
        on_cpu = x.device.type == "cpu" and x.dtype in (torch.float32, torch.float64)
        if on_cpu and fused_extension() is not None:
            return "cpu"
        return None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (P, 3) in [0, 1]^3 -> features (P, L * F), as :meth:`HashGrid.forward`."""
        kernel = self.fused_kernel(x)
        if kernel is None:
            return super().forward(x)
        n_compute = self._n_active if self.skip_inactive_levels else self.n_levels
        on_triton = kernel == "triton"
        layout = self.layout(x.device, on_triton)
        encoded = _FusedEncode.apply(x.contiguous(), self.table, layout, n_compute, on_triton)
        if not self.skip_inactive_levels:
            encoded = encoded * self.level_mask(self.table.dtype)
        return encoded
