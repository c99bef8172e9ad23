"""The fused CPU hash-grid encoder: a C++ extension (``csrc/hash_grid_cpu.cpp``) behind :class:`HashGrid`.

The pure-torch encoder materialises (levels, 8, points) int64 index and weight tensors; at 32 levels
that memory traffic, not arithmetic, bounds it. The extension computes each point's corners and weights
in registers, in one pass for the forward and one for the table gradient, parallel over the cores torch
is allowed to use. Values and gradients equal the torch encoder's to float rounding.

The extension is compiled on first use with ``torch.utils.cpp_extension.load`` (about a minute; needs a
C++ compiler) and cached under ``$TORCH_EXTENSIONS_DIR`` (default ``~/.cache/torch_extensions``), so later
runs load it in a fraction of a second. ``python -m sparsecraft.fields.fused_cpu`` builds it ahead of
time (``make install`` does).
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path
from types import ModuleType

import torch

from sparsecraft.fields.hash_grid import HashGrid

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("csrc") / "hash_grid_cpu.cpp"
EXTENSION_NAME = "sparsecraft_hash_grid_cpu"
# -ffp-contract=off: the positions x * scale + 0.5 must round as in the torch reference (see the source).
# -fopenmp: at::parallel_for is an OpenMP pragma in the headers and runs serially without it; the
# extension then shares the libgomp.so.1 torch has already loaded.
COMPILE_FLAGS = ["-O3", "-ffp-contract=off", "-fopenmp"]
LINK_FLAGS = ["-fopenmp"]


@functools.lru_cache(maxsize=1)
def _load() -> tuple[ModuleType | None, str]:
    try:
        from torch.utils import cpp_extension

        module = cpp_extension.load(
            name=EXTENSION_NAME,
            sources=[str(SOURCE)],
            extra_cflags=COMPILE_FLAGS,
            extra_ldflags=LINK_FLAGS,
            verbose=False,
        )
    except Exception as error:  # compiler missing, headers missing, build failure: all mean "not here"
        first_line = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        return None, f"{type(error).__name__}: {first_line}"
    return module, ""


def fused_extension() -> ModuleType | None:
    """The compiled extension, building it on first call; None when it cannot be built here."""
    return _load()[0]


def fused_unavailable_reason() -> str:
    """Why the extension could not be built ('' when it is available)."""
    return _load()[1]


class _FusedEncode(torch.autograd.Function):
    """points (P, 3), table (N, F) -> (P, L * F); differentiable in the table only."""

    @staticmethod
    def forward(ctx, points, table, grid: FusedHashGrid, n_levels: int):
        layout = grid.cpu_layout
        ctx.save_for_backward(points)
        ctx.grid_layout = layout
        ctx.n_entries = table.shape[0]
        ctx.n_levels = n_levels
        return fused_extension().forward(points, table, *layout, n_levels)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        (points,) = ctx.saved_tensors
        grad_table = fused_extension().backward(
            grad_out, points, ctx.n_entries, *ctx.grid_layout, ctx.n_levels
        )
        return None, grad_table, None, None


class FusedHashGrid(HashGrid):
    """:class:`HashGrid` with the fused C++ encoder on the CPU; same parameters, buffers and checkpoints.

    Calls the extension for float32 / float64 CPU inputs that need no gradient themselves (ray samples
    in the finite-difference mode, mesh export, rendering). Input gradients (``gradient_mode=autograd``,
    which needs the encoder twice differentiable) and CUDA tensors take the torch encoder this class
    inherits, which computes the same function.
    """

    def __init__(self, *args, **kwargs) -> None:
        if fused_extension() is None:
            raise RuntimeError(f"fused CPU hash grid is not available: {fused_unavailable_reason()}")
        super().__init__(*args, **kwargs)
        resolutions = [int(r) for r in self.level_resolutions]
        self.cpu_layout = (
            torch.tensor(self.level_scales.tolist(), dtype=torch.float64),
            torch.tensor(resolutions, dtype=torch.int64),
            torch.tensor(self.level_offsets, dtype=torch.int64),
            torch.tensor(self.level_table_sizes, dtype=torch.int64),
            self.n_dense_levels,
        )

    def uses_fused_path(self, x: torch.Tensor) -> bool:
        return (
            x.device.type == "cpu"
            and self.table.device.type == "cpu"
            and x.dtype == self.table.dtype
            and x.dtype in (torch.float32, torch.float64)
            and not (x.requires_grad and torch.is_grad_enabled())
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (P, 3) in [0, 1]^3 -> features (P, L * F), as :meth:`HashGrid.forward`."""
        if x.ndim != 2 or x.shape[-1] != 3 or not self.uses_fused_path(x):
            return super().forward(x)
        n_compute = self._n_active if self.skip_inactive_levels else self.n_levels
        encoded = _FusedEncode.apply(x.contiguous(), self.table, self, n_compute)
        if not self.skip_inactive_levels:
            encoded = encoded * self.level_mask(self.table.dtype)
        return encoded


def main() -> int:
    """Build (or load the cached) extension and say where it stands."""
    module = fused_extension()
    if module is None:
        print(f"fused CPU hash grid: not available ({fused_unavailable_reason()}); the torch encoder is used")
        return 1
    print(f"fused CPU hash grid: ready ({module.__file__})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
