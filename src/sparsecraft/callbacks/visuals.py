"""Images for people: validation grids to TensorBoard and test renders to ``renders/``."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import lightning as L
import numpy as np
import torch

from sparsecraft.scene.io import write_image_atomic

if TYPE_CHECKING:
    from sparsecraft.model import ViewRender


def depth_to_image(depth: torch.Tensor, opacity: torch.Tensor | None = None) -> torch.Tensor:
    """Depth (H, W) to a grey (H, W, 3) image normalised over the covered pixels (near = bright)."""
    valid = depth > 0 if opacity is None else opacity > 0.5
    image = torch.zeros_like(depth)
    if valid.any():
        near, far = depth[valid].min(), depth[valid].max()
        image[valid] = 1.0 - (depth[valid] - near) / (far - near).clamp_min(1e-6)
    return image[..., None].expand(*depth.shape, 3)


def normal_to_image(normal: torch.Tensor) -> torch.Tensor:
    """Unit normals (H, W, 3) in the scene frame to colours in [0, 1]."""
    return (normal * 0.5 + 0.5).clamp(0, 1)


def visual_grid(out: ViewRender) -> torch.Tensor:
    """prediction | ground truth | depth | normal side by side, (H, 4W, 3) in [0, 1]."""
    panels = [
        out.rgb,
        out.gt,
        depth_to_image(out.depth, out.opacity),
        normal_to_image(out.normal),
    ]
    return torch.cat([p.float().cpu() for p in panels], dim=1)


def _tensorboard(trainer: L.Trainer) -> Any:
    for logger in trainer.loggers:
        experiment = getattr(logger, "experiment", None)
        if experiment is not None and hasattr(experiment, "add_image"):
            return experiment
    return None


class ValidationImages(L.Callback):
    """Writes each validation render as an rgb | gt | depth | normal grid to TensorBoard."""

    def on_validation_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        outputs: ViewRender | None,
        batch: torch.Tensor,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        board = _tensorboard(trainer)
        if board is None or outputs is None:
            return
        board.add_image(f"val/view_{batch_idx}", visual_grid(outputs), trainer.global_step, dataformats="HWC")


class TestRenders(L.Callback):
    """Saves prediction, ground truth, depth and normal PNGs of every test view under ``output_dir``."""

    def __init__(self, output_dir: str) -> None:
        self.output_dir = Path(output_dir)

    def on_test_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        outputs: ViewRender,
        batch: torch.Tensor,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        stem = Path(outputs.name).stem
        panels = {
            "pred": outputs.rgb,
            "gt": outputs.gt,
            "depth": depth_to_image(outputs.depth, outputs.opacity),
            "normal": normal_to_image(outputs.normal),
        }
        for kind, image in panels.items():
            array = (image.float().cpu().numpy() * 255).round().clip(0, 255).astype(np.uint8)
            write_image_atomic(self.output_dir / f"{stem}_{kind}.png", array)
        board = _tensorboard(trainer)
        if board is not None:
            board.add_image(f"test/{stem}", visual_grid(outputs), trainer.global_step, dataformats="HWC")
