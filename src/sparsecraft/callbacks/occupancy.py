"""Occupancy-grid updates on the nerfacc schedule: every n steps, a full sweep during warm-up."""

from __future__ import annotations

from typing import TYPE_CHECKING

import lightning as L

from sparsecraft.render.occupancy import is_warmup, should_update
from sparsecraft.render.rng import OCCUPANCY_STREAM, step_generator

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
            generator = step_generator(pl_module.seed, step, OCCUPANCY_STREAM)
            pl_module.model.update_occupancy(warmup=is_warmup(step, self.warmup_steps), generator=generator)
            # Logged here, when it changes: reading it is a host sync on CUDA, not to be paid every step.
            occupied = pl_module.model.occupancy_grid.occupied_fraction()
            for logger in trainer.loggers:
                logger.log_metrics({"train/occupied_fraction": occupied}, step=step)
