"""Checkpoints written atomically (a SIGKILL during a save never leaves a truncated ``last.ckpt``) by the
one writer (:func:`sparsecraft.scene.io.atomic_write_bytes`, so with the umask's mode), never with a
non-finite value, and checked before a run resumes from one."""

from __future__ import annotations

import errno
import io
import os
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from sparsecraft.errors import CheckpointError, NonFiniteError, OutputError
from sparsecraft.scene.io import atomic_write_bytes


def _tensors(value: object, prefix: str) -> Iterator[tuple[str, torch.Tensor]]:
    if isinstance(value, torch.Tensor):
        yield prefix, value
    elif isinstance(value, dict):
        for key, item in value.items():
            yield from _tensors(item, f"{prefix}.{key}" if prefix else str(key))
    elif isinstance(value, (list, tuple)):
        for index, item in enumerate(value):
            yield from _tensors(item, f"{prefix}.{index}")


def nonfinite_tensors(checkpoint: dict) -> list[str]:
    """Names of the floating-point tensors holding a NaN or an infinity in a checkpoint's model weights
    (``state_dict``) and optimiser states."""
    names = []
    for section in ("state_dict", "optimizer_states"):
        for name, tensor in _tensors(checkpoint.get(section, {}), section):
            if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
                names.append(name)
    return names


def check_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The checkpoint at ``path``, loaded on the CPU; CheckpointError, naming ``path`` and the way out,
    when it cannot be read or holds non-finite values."""
    path = Path(path)
    remedy = "pass resume=false to start the run over (or delete the file)"
    try:
        with zipfile.ZipFile(path) as archive:
            broken = archive.testzip()
        if broken is not None:
            raise CheckpointError(f"{path}: the checkpoint is corrupt (entry {broken}); {remedy}")
        checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    except CheckpointError:
        raise
    except Exception as error:  # zipfile, pickle and torch raise many types for a damaged file
        reason = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise CheckpointError(f"{path}: the checkpoint cannot be read ({reason}); {remedy}") from error
    bad = nonfinite_tensors(checkpoint) if isinstance(checkpoint, dict) else []
    if bad:
        raise CheckpointError(f"{path}: the checkpoint holds non-finite values ({bad[0]}, ...); {remedy}")
    return checkpoint


class AtomicCheckpointIO(TorchCheckpointIO):
    def save_checkpoint(
        self, checkpoint: dict[str, Any], path: str | os.PathLike, storage_options: Any | None = None
    ) -> None:
        path = Path(path)
        bad = nonfinite_tensors(checkpoint)
        if bad:
            kept = f"the last good checkpoint {path} is kept" if path.exists() else "no earlier checkpoint"
            raise NonFiniteError(
                f"step {checkpoint.get('global_step')}: refusing to write a non-finite checkpoint "
                f"({len(bad)} tensors, e.g. {bad[0]}); {kept}"
            )
        buffer = io.BytesIO()
        torch.save(checkpoint, buffer)
        try:
            atomic_write_bytes(path, buffer.getvalue())
        except OutputError as error:
            cause = error.__cause__
            reason = getattr(cause, "strerror", None) or str(error)
            full = getattr(cause, "errno", None) == errno.ENOSPC
            remedy = "free space on its disk" if full else "make it writable"
            raise CheckpointError(
                f"cannot write the checkpoint {path}: {reason} (folder {path.parent}); {remedy} "
                "or choose another hydra.run.dir"
            ) from error
