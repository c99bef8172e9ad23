"""Progressive hash levels, finite-difference step and Taylor query sigma, applied before every step."""

from __future__ import annotations

from typing import TYPE_CHECKING

import lightning as L

from sparsecraft.schedules import ProgressiveLevels, per_level_scale, progressive_fd_eps

if TYPE_CHECKING:
    import torch

    from sparsecraft.system import SparseCraftSystem


class ProgressiveSchedule(L.Callback):
    """Sets the active SDF (and background) hash levels and the FD step eps from the global step, and
    regenerates the Taylor pair pool every ``pool_every_n_steps`` with query std ``sigma_factor * eps``
    (and on the first step of a run or a resumed run).

    fd_eps: "progressive" ties eps to the finest active level (method.md s3); a number fixes it.
    """

    def __init__(
        self,
        sdf_levels: ProgressiveLevels,
        base_resolution: float,
        finest_resolution: float,
        radius: float = 1.0,
        background_levels: ProgressiveLevels | None = None,
        fd_eps: str | float = "progressive",
        sigma_factor: float = 0.5,
        pool_every_n_steps: int = 500,
    ) -> None:
        self.sdf_levels = sdf_levels
        self.base_resolution = base_resolution
        self.scale = per_level_scale(base_resolution, finest_resolution, sdf_levels.n_levels)
        self.radius = radius
        self.background_levels = background_levels
        self.fd_eps = fd_eps
        self.sigma_factor = sigma_factor
        self.pool_every_n_steps = pool_every_n_steps
        self._pool_ready = False

    def eps_at(self, step: int) -> float:
        if self.fd_eps == "progressive":
            return progressive_fd_eps(self.sdf_levels(step), self.base_resolution, self.scale, self.radius)
        return float(self.fd_eps)

    def apply(self, trainer: L.Trainer, pl_module: SparseCraftSystem) -> None:
        step = trainer.global_step
        eps = self.eps_at(step)
        background = None if self.background_levels is None else self.background_levels(step)
        pl_module.model.set_progress(self.sdf_levels(step), background, eps)
        if pl_module.logs_this_step:
            pl_module.log("train/active_levels", float(self.sdf_levels(step)), on_step=True)
            pl_module.log("train/fd_eps", eps, on_step=True)
        datamodule = getattr(trainer, "datamodule", None)
        due = step % self.pool_every_n_steps == 0 or not self._pool_ready
        if datamodule is not None and getattr(datamodule, "taylor_pool", None) is not None and due:
            # The pool of the last refresh step at or before this one (a resumed run rebuilds the one
            # it had), with that step's sigma and draws.
            refreshed = step - step % self.pool_every_n_steps
            datamodule.regenerate_taylor_pool(self.sigma_factor * self.eps_at(refreshed), key=refreshed)
            self._pool_ready = True

    def on_train_batch_start(
        self, trainer: L.Trainer, pl_module: SparseCraftSystem, batch: torch.Tensor, batch_idx: int
    ) -> None:
        self.apply(trainer, pl_module)

    def on_validation_start(self, trainer: L.Trainer, pl_module: SparseCraftSystem) -> None:
        # Evaluation after a resume, or of a checkpoint without training (fit=false, where the trainer's
        # step is 0), must see the levels of the step the weights were trained to.
        step = pl_module.trained_steps
        pl_module.model.set_progress(
            self.sdf_levels(step),
            None if self.background_levels is None else self.background_levels(step),
            self.eps_at(step),
        )

    on_test_start = on_validation_start
