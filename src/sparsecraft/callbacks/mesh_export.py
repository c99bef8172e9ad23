"""Mesh export at the end of training (and periodically to TensorBoard's mesh view)."""

from __future__ import annotations

import logging
from pathlib import Path

import lightning as L
import numpy as np
import torch

from sparsecraft.export.mesh import Mesh, attach_normals_and_colours, extract_mesh, write_mesh_atomic

log = logging.getLogger(__name__)


def export_model_mesh(model, resolution: int, coarse_resolution: int | None, device) -> Mesh:
    """Scene-frame mesh of a SparseCraftModel with FD normals and diffuse vertex colours."""
    mesh = extract_mesh(model.sdf_field.sdf, model.radius, resolution, coarse_resolution, device=device)
    return attach_normals_and_colours(mesh, model.geometry, model.radiance_field.diffuse_rgb, device=device)


class MeshExport(L.Callback):
    """At the end of fit, writes ``mesh/mesh_world.ply`` (input frame) and ``mesh/mesh_scene.ply``
    (normalised frame); every ``every_n_steps`` (0 = never) logs a coarse mesh to TensorBoard."""

    def __init__(
        self,
        output_dir: str,
        resolution: int = 512,
        coarse_resolution: int | None = None,
        every_n_steps: int = 0,
        preview_resolution: int = 64,
    ) -> None:
        self.output_dir = Path(output_dir)
        self.resolution = resolution
        self.coarse_resolution = coarse_resolution
        self.every_n_steps = every_n_steps
        self.preview_resolution = preview_resolution
        self.world_path: Path | None = None
        self.scene_mesh: Mesh | None = None

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        step = trainer.global_step
        if self.every_n_steps and step % self.every_n_steps == 0:
            self.log_preview(trainer, pl_module)

    @torch.no_grad()
    def log_preview(self, trainer, pl_module) -> None:
        mesh = export_model_mesh(pl_module.model, self.preview_resolution, None, pl_module.device)
        if mesh.is_empty:
            return
        for logger in trainer.loggers:
            board = getattr(logger, "experiment", None)
            if board is not None and hasattr(board, "add_mesh"):
                colours = None
                if mesh.colours is not None:
                    colours = torch.from_numpy((mesh.colours * 255).astype(np.uint8))[None]
                board.add_mesh(
                    "mesh",
                    vertices=torch.from_numpy(mesh.vertices)[None],
                    faces=torch.from_numpy(mesh.faces.astype(np.int32))[None],
                    colors=colours,
                    global_step=trainer.global_step,
                )

    @torch.no_grad()
    def export(self, pl_module, scene) -> Path | None:
        """Extract, colour and write the mesh; returns the world-frame PLY path (None if empty)."""
        pl_module.eval()
        mesh = export_model_mesh(pl_module.model, self.resolution, self.coarse_resolution, pl_module.device)
        if mesh.is_empty:
            log.warning("the SDF has no zero crossing inside the bounding cube: no mesh written")
            return None
        self.scene_mesh = mesh
        write_mesh_atomic(mesh, self.output_dir / "mesh_scene.ply")
        world = mesh.transformed(scene.scene_to_world.numpy())
        self.world_path = write_mesh_atomic(world, self.output_dir / "mesh_world.ply")
        log.info("mesh: %d vertices, %d faces -> %s", len(mesh.vertices), len(mesh.faces), self.world_path)
        return self.world_path

    def on_train_end(self, trainer, pl_module) -> None:
        self.export(pl_module, trainer.datamodule.train_scene)
        if self.every_n_steps:
            self.log_preview(trainer, pl_module)
