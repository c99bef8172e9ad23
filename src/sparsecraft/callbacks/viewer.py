"""The browser viewer (``sparsecraft.view``) serving a run while it trains (``viewer=true``)."""

from __future__ import annotations

import logging

import lightning as L
import numpy as np
import torch

log = logging.getLogger(__name__)


class LiveViewer(L.Callback):
    """Serves the cameras and cues from the start of training; the loss curve every
    ``loss_every_n_steps``; after each validation a ``mesh_resolution``^3 mesh and the last render's
    camera rendered again; renders from the browser's camera between training steps (the training loop
    owns the model, so requests queue)."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8080,
        render_height: int = 120,
        mesh_resolution: int = 96,
        loss_every_n_steps: int = 10,
    ) -> None:
        self.host = host
        self.port = port
        self.render_height = render_height
        self.mesh_resolution = mesh_resolution
        self.loss_every_n_steps = loss_every_n_steps
        self.viewer = None
        self.steps: list[int] = []
        # Kept as tensors and read once per plot update: a float() per step would sync a GPU each step.
        self.losses: list = []

    def on_fit_start(self, trainer, pl_module) -> None:
        from sparsecraft.view import TEST_COLOUR, TRAIN_COLOUR, RunViewer, model_renderer

        datamodule = trainer.datamodule
        render_fn = model_renderer(pl_module.model, pl_module.current_cos_anneal_ratio, pl_module.device)
        self.viewer = RunViewer(
            self.host, self.port, self.render_height, render_fn, deferred=True, title="sparsecraft: training"
        )
        self.viewer.show_cameras(datamodule.train_scene, "train", TRAIN_COLOUR)
        if datamodule.test_scene is not datamodule.train_scene:
            self.viewer.show_cameras(datamodule.test_scene, "test", TEST_COLOUR)
        if datamodule.cues is not None:
            self.viewer.show_cloud(
                datamodule.cues.points.cpu().numpy(), datamodule.cues.colours.cpu().numpy()
            )
        log.info("viewer: %s", self.viewer.url)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if self.viewer is None:
            return
        loss = outputs.get("loss") if isinstance(outputs, dict) else outputs
        if loss is not None:
            self.steps.append(trainer.global_step)
            self.losses.append(loss.detach())
        if trainer.global_step % self.loss_every_n_steps == 0 and self.losses:
            losses = torch.stack(self.losses).float().cpu().numpy()
            self.viewer.show_losses(np.asarray(self.steps), losses)
            self.viewer.show_status(f"training: step {trainer.global_step} of {trainer.max_steps}")
        self.viewer.serve_pending()

    def on_validation_end(self, trainer, pl_module) -> None:
        if self.viewer is None or trainer.sanity_checking:
            return
        from sparsecraft.callbacks.mesh_export import export_model_mesh

        mesh = export_model_mesh(pl_module.model, self.mesh_resolution, None, pl_module.device)
        self.viewer.show_mesh(mesh)
        if self.viewer.last_camera is not None:
            self.viewer.render(*self.viewer.last_camera)

    def on_fit_end(self, trainer, pl_module) -> None:
        if self.viewer is not None:
            self.viewer.show_status(
                f"training done at step {trainer.global_step}; the viewer stops with the run"
            )

    def teardown(self, trainer, pl_module, stage: str) -> None:
        if self.viewer is not None and stage != "fit":
            self.viewer.close()
            self.viewer = None
