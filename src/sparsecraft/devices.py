"""Where a run computes, and the settings that follow from it.

The device comes from the trainer's accelerator; from it the run's config gets its hash-grid backends
(``auto`` resolved, so config.yaml records what ran), the stereo's device and a determinism setting CUDA
can honour, before the config is saved or anything is built.
"""

from __future__ import annotations

import logging

import torch
from omegaconf import DictConfig, open_dict

from sparsecraft.errors import ConfigError
from sparsecraft.fields.tcnn_backend import resolve_hash_grid_backend

log = logging.getLogger(__name__)

HASH_GRID_FIELDS = ("sdf_field", "background_field")
FLOAT32_PRECISIONS = ("32-true", "32", "64-true", "64", 32, 64)


def run_device(accelerator: str) -> torch.device:
    """The device a Lightning ``accelerator`` trains on: 'auto' is CUDA when a CUDA device is visible."""
    key = str(accelerator).lower()
    if key == "cpu":
        return torch.device("cpu")
    if key in ("gpu", "cuda", "auto"):
        if torch.cuda.is_available():
            return torch.device("cuda")
        if key == "auto":
            return torch.device("cpu")
        raise ConfigError(
            f"trainer.accelerator={accelerator} but torch sees no CUDA device (torch {torch.__version__}, "
            f"CUDA build {torch.version.cuda}); use trainer=cpu"
        )
    raise ConfigError(f"trainer.accelerator must be cpu, gpu, cuda or auto, got {accelerator!r}")


def resolve_for_device(cfg: DictConfig, device: torch.device) -> list[str]:
    """Write the device-dependent choices into ``cfg`` (in place) and return what was decided, a line
    each: hash-grid ``backend: auto`` -> the backend that runs; ``mvs.device: null`` -> the run's device;
    ``trainer.deterministic: true`` -> 'warn' on CUDA (float cumsum, which compositing uses, has no
    deterministic CUDA kernel, so torch would raise)."""
    notes = []
    with open_dict(cfg):
        for name in HASH_GRID_FIELDS:
            field = (cfg.get("model") or {}).get(name)
            if field is not None and str(field.get("backend", "torch")).lower() == "auto":
                field.backend = resolve_hash_grid_backend("auto", device)
                notes.append(f"model.{name}.backend: auto -> {field.backend} ({device.type})")
        mvs = cfg.get("mvs")
        if mvs and "_target_" in mvs and "device" in mvs and mvs.device is None:
            mvs.device = device.type
        trainer = cfg.get("trainer") or {}
        if device.type == "cuda" and trainer.get("deterministic") is True:
            trainer.deterministic = "warn"
            notes.append(
                "trainer.deterministic: true -> warn (float cumsum has no deterministic CUDA kernel)"
            )
        precision = trainer.get("precision", "32-true")
        if precision not in FLOAT32_PRECISIONS:
            log.warning(
                "trainer.precision=%s: the SDF's normals are finite differences over ~1e-3, which half "
                "precision rounds away; 32-true is the tested setting",
                precision,
            )
    return notes


def configure_matmul_precision(device: torch.device) -> None:
    """Full float32 matmuls on CUDA: TF32 (10-bit mantissa) in the SDF MLP would add ~1e-3 relative
    error to SDF values that the finite differences then divide by ~1e-3."""
    if device.type == "cuda":
        torch.set_float32_matmul_precision("highest")
        torch.backends.cuda.matmul.allow_tf32 = False
