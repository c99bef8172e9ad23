"""Training steps and test views reported to the run's progress lines (``sparsecraft.progress``)."""

from __future__ import annotations

import time

import lightning as L
from lightning.pytorch.callbacks import RichProgressBar

from sparsecraft import progress


class StageProgress(L.Callback):
    """Reports the training steps and the test views to the active ``RunProgress``, and forecasts the
    test stage from the validation renders (the same renderer on views of the same size)."""

    def __init__(self) -> None:
        self._validation_started: float | None = None

    def on_train_start(self, trainer, pl_module) -> None:
        progress.begin("training", trainer.global_step)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        progress.report("training", trainer.global_step, trainer.max_steps, "steps")

    def on_train_end(self, trainer, pl_module) -> None:
        progress.finish("training")

    def on_validation_batch_start(self, trainer, pl_module, batch, batch_idx, dataloader_idx=0) -> None:
        self._validation_started = time.monotonic()

    def on_validation_batch_end(
        self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0
    ) -> None:
        if self._validation_started is None or trainer.sanity_checking:
            return
        seconds_per_view = time.monotonic() - self._validation_started
        test_scene = trainer.datamodule.test_scene
        if test_scene is not None:
            progress.forecast("test views", seconds_per_view * test_scene.num_views)

    def on_test_start(self, trainer, pl_module) -> None:
        progress.begin("test views")

    def on_test_end(self, trainer, pl_module) -> None:
        progress.finish("test views")

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        total = trainer.num_test_batches[0] if trainer.num_test_batches else batch_idx + 1
        progress.report("test views", batch_idx + 1, total, "views")


class ProgressBar(RichProgressBar):
    """Lightning's Rich progress bar, reading the training metrics every ``metrics_every_n_steps`` steps
    instead of every step: each read turns every progress-bar tensor into a Python number, which is a
    host sync per metric on CUDA. ``refresh_rate``: steps between redraws."""

    def __init__(self, refresh_rate: int = 4, metrics_every_n_steps: int = 10, **kwargs) -> None:
        super().__init__(refresh_rate=refresh_rate, **kwargs)
        self.metrics_every_n_steps = max(int(metrics_every_n_steps), 1)
        self._metrics: dict = {}
        self._metrics_step: int | None = None

    def get_metrics(self, trainer: L.Trainer, pl_module: L.LightningModule) -> dict:
        step = trainer.global_step
        stale = self._metrics_step is None or step - self._metrics_step >= self.metrics_every_n_steps
        if stale or not trainer.training:
            self._metrics = super().get_metrics(trainer, pl_module)
            self._metrics_step = step
        return self._metrics
