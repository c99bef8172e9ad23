"""Optional tiny-cuda-nn hash grid behind the same interface as :class:`HashGrid`, and the backend factory.

``tinycudann`` is imported lazily, only when a tcnn grid is built, so the package imports and runs on
machines without it. The tcnn grid lives on CUDA (tcnn allocates its parameters there); the torch grid
runs anywhere and indexes identically: ``HashGrid.flat_params()`` gives its table in tcnn's flat layout
and ``HashGrid.load_flat_params()`` takes one back, so tables move between the backends.
"""

from __future__ import annotations

import functools
import importlib
import logging
from types import ModuleType
from typing import Any

import torch
from torch import nn

from sparsecraft.errors import ConfigError
from sparsecraft.fields import fused_cpu
from sparsecraft.fields.hash_grid import HashGrid, HashGridLayout, ProgressiveLevelState

log = logging.getLogger(__name__)

BACKENDS = ("auto", "torch", "fused", "tcnn")


def import_tcnn() -> ModuleType | None:
    """The ``tinycudann`` module, or None when it is not installed or cannot load its CUDA library."""
    try:
        return importlib.import_module("tinycudann")
    except (ImportError, OSError, RuntimeError):
        return None


def tcnn_available() -> bool:
    return import_tcnn() is not None


class TcnnHashGrid(ProgressiveLevelState, nn.Module):
    """tiny-cuda-nn ``HashGrid`` encoding with the progressive level mask of :class:`HashGrid`.

    forward(x: (P, 3) in [0, 1]^3, on CUDA) -> (P, n_levels * n_features_per_level), float32.

    Masked levels are computed by tcnn and multiplied by 0 (tcnn cannot skip levels).
    ``dtype`` is tcnn's parameter precision (None: tcnn's default, half on most GPUs).
    """

    def __init__(
        self,
        *,
        active_levels: int | None = None,
        dtype: torch.dtype | None = None,
        seed: int = 1337,
        **layout: int,
    ) -> None:
        """layout: the :class:`HashGridLayout` fields by name (n_levels, ..., finest_resolution)."""
        super().__init__()
        tcnn = import_tcnn()
        if tcnn is None:
            raise ConfigError("hash grid backend 'tcnn': the tinycudann package is not importable")
        self.init_layout(HashGridLayout(**layout))
        config = {
            "otype": "HashGrid",
            "n_levels": self.n_levels,
            "n_features_per_level": self.n_features_per_level,
            "log2_hashmap_size": self.log2_hashmap_size,
            "base_resolution": self.base_resolution,
            "per_level_scale": self.per_level_scale,
            "interpolation": "Linear",
        }
        kwargs = {"seed": seed} if dtype is None else {"seed": seed, "dtype": dtype}
        self.encoding = tcnn.Encoding(3, config, **kwargs)
        self.init_level_state(active_levels)

    def flat_params(self) -> torch.Tensor:
        """tcnn's flat parameter vector (entry-major, features innermost), the Parameter itself."""
        return self.encoding.params

    def _load_from_state_dict(
        self, state_dict: dict[str, Any], prefix: str, *args: Any, **kwargs: Any
    ) -> None:
        """Also load a table saved by the torch or fused grid (``table``, (N, F) or (F, N)): tcnn's
        flat vector is the (N, F) table's rows in order, so a run moves between the backends."""
        table = state_dict.pop(prefix + "table", None)
        if table is not None and prefix + "encoding.params" not in state_dict:
            params = self.encoding.params
            n_entries = params.numel() // self.n_features_per_level
            if tuple(table.shape) == (self.n_features_per_level, n_entries):
                table = table.t()
            if table.numel() != params.numel():
                raise ConfigError(
                    f"{prefix}table holds {table.numel()} values, the tcnn grid {params.numel()}: the "
                    "checkpoint was trained with another hash grid size"
                )
            state_dict[prefix + "encoding.params"] = table.reshape(-1).to(params.dtype)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (P, 3) in [0, 1]^3 -> (P, L * F) float32."""
        encoded = self.encoding(x.contiguous()).float()
        return encoded * self.level_mask()


def resolve_hash_grid_backend(backend: str, device: torch.device | str | None = None) -> str:
    """The concrete backend ('torch', 'fused' or 'tcnn') that ``backend`` means on ``device``.

    'auto' is tcnn when ``tinycudann`` imports and ``device`` is a CUDA device, else fused when it can
    run here, else torch (with a warning that says why the fused CPU encoder is missing). The others
    are returned as they are.
    """
    key = str(backend).lower()
    if key not in BACKENDS:
        raise ConfigError(f"hash grid backend must be one of {BACKENDS}, got {backend!r}")
    if key != "auto":
        return key
    on_cuda = device is not None and torch.device(device).type == "cuda"
    if on_cuda and tcnn_available():
        return "tcnn"  # no fused encoder is built or looked for then
    if fused_cpu.fused_available():
        return "fused"
    _warn_fused_missing()
    return "torch"


TCNN_DTYPES = {"float32": torch.float32, "float16": torch.float16}


def make_hash_grid(
    backend: str = "auto",
    device: torch.device | str | None = None,
    *,
    active_levels: int | None = None,
    tcnn_dtype: str | None = "float32",
    **layout: int,
) -> HashGrid | TcnnHashGrid:
    """Build a hash grid encoding with the given tcnn-style configuration (``layout``: the
    :class:`~sparsecraft.fields.hash_grid.HashGridLayout` fields by name, n_levels, ..., finest_resolution).

    backend:
    - 'torch': the pure-torch reference, any device;
    - 'fused': the fused encoders (:mod:`sparsecraft.fields.fused_cpu`): C++ on the CPU (built on
      first use), Triton on CUDA, torch for input gradients; ConfigError when neither can run here;
    - 'tcnn': tiny-cuda-nn, CUDA only, ConfigError when unavailable;
    - 'auto': see :func:`resolve_hash_grid_backend`. ``device`` is only a hint for 'auto'; the caller
      still moves the module where it belongs.
    ``tcnn_dtype``: tcnn's parameter and feature precision, 'float32' or 'float16' (None: tcnn's
    default, half on most GPUs). The SDF needs float32: its normals are finite differences of the
    features over ~1e-3, where half precision rounding is of the same order. The other backends
    compute in float32 whatever it says.
    """
    key = resolve_hash_grid_backend(backend, device)
    if tcnn_dtype is not None and tcnn_dtype not in TCNN_DTYPES:
        raise ConfigError(
            f"hash grid tcnn_dtype must be one of {sorted(TCNN_DTYPES)} or null, got {tcnn_dtype!r}"
        )
    if key == "fused" and not fused_cpu.fused_available():
        raise ConfigError(
            f"hash grid backend 'fused': the C++ extension cannot be built here "
            f"({fused_cpu.fused_unavailable_reason()}) and there is no CUDA device with Triton; "
            f"use model.sdf_field.backend=torch"
        )
    grid_type = {"tcnn": TcnnHashGrid, "fused": fused_cpu.FusedHashGrid, "torch": HashGrid}[key]
    extra = {"dtype": TCNN_DTYPES.get(tcnn_dtype)} if key == "tcnn" else {}
    return grid_type(active_levels=active_levels, **layout, **extra)


@functools.lru_cache(maxsize=1)
def _warn_fused_missing() -> None:
    log.warning(
        "hash grid: the fused C++ encoder is not available (%s); using the pure-torch encoder, several "
        "times slower on the CPU",
        fused_cpu.fused_unavailable_reason(),
    )
