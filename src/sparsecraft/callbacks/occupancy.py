"""Occupancy-grid updates on the nerfacc schedule: every n steps, a full sweep during warm-up."""

from __future__ import annotations

from typing import TYPE_CHECKING

import lightning as L

from sparsecraft.render.occupancy import is_warmup, should_update

if TYPE_CHECKING:
    import torch

    from sparsecraft.system import SparseCraftSystem


class OccupancyUpdate(L.Callback):
    def __init__(self, every_n_steps: int = 16, warmup_steps: int = 256) -> None:
        self.every_n_steps = every_n_steps
        self.warmup_steps = warmup_steps

    def on_train_batch_start(
        self, trainer: L.Trainer, pl_module: SparseCraftSystem, batch: torch.Tensor, batch_idx: int
    ) -> None:
        step = trainer.global_step
        if should_update(step, self.every_n_steps):
            pl_module.model.update_occupancy(warmup=is_warmup(step, self.warmup_steps))
