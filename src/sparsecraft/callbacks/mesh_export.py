"""Mesh export at the end of training (and periodically to TensorBoard's mesh view)."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import lightning as L
import numpy as np
import torch

from sparsecraft import progress
from sparsecraft.errors import ConfigError
from sparsecraft.export.mesh import (
    Mesh,
    attach_normals_and_colours,
    carved_sdf,
    extract_mesh,
    write_mesh_atomic,
)

if TYPE_CHECKING:
    from lightning.pytorch.utilities.types import STEP_OUTPUT

    from sparsecraft.data.datamodule import SceneDataModule
    from sparsecraft.model import SparseCraftModel
    from sparsecraft.scene.scene import Scene
    from sparsecraft.system import SparseCraftSystem

log = logging.getLogger(__name__)


CARVE_MODES = ("auto", "hull", "seen", "none")


def check_carve_mode(mode: str) -> str:
    if mode not in CARVE_MODES:
        raise ConfigError(f"callbacks.mesh_export.carve must be one of {CARVE_MODES}, got {mode!r}")
    return mode


def export_model_mesh(
    model: SparseCraftModel,
    resolution: int,
    coarse_resolution: int | None,
    device: torch.device | str,
    region: Callable[[torch.Tensor], torch.Tensor] | None = None,
    on_block: Callable[[int, int], None] | None = None,
) -> Mesh:
    """Scene-frame mesh of a SparseCraftModel with FD normals and diffuse vertex colours.

    region: None, or points (P, 3) -> (P,) bool, the part of space where the SDF is trusted; outside
    it the SDF is raised to at least one fine voxel, so no surface is extracted there.
    on_block: the fine pass's progress, see ``export.mesh.marching_cubes_blocks``."""
    sdf_fn = model.sdf_field.sdf
    if region is not None:
        sdf_fn = carved_sdf(sdf_fn, region, 2.0 * model.radius / resolution)
    mesh = extract_mesh(sdf_fn, model.radius, resolution, coarse_resolution, device=device, on_block=on_block)
    return attach_normals_and_colours(mesh, model.geometry, model.radiance_field.diffuse_rgb, device=device)


def constrained_region(
    scene: Scene, mode: str, trained_on_masks: bool, device: torch.device | str
) -> Callable[[torch.Tensor], torch.Tensor] | None:
    """The part of space the training views constrain, as points (P, 3) -> (P,) bool, or None.

    ``hull``: the visual hull of the training masks (dilated as DTU's cleaning dilates them);
    ``seen``: space inside at least one training image; ``auto``: hull when the run trained on the
    masks, else seen; ``none``: everywhere (None). From 3 views the hash grid keeps surfaces that no
    ray ever passed through, out of every image (hash collisions with the object's cells)."""
    from sparsecraft.eval.dtu_clean import dilate_masks
    from sparsecraft.scene.visual_hull import in_visual_hull

    if check_carve_mode(mode) == "none":
        return None
    if mode == "auto":
        mode = "hull" if trained_on_masks else "seen"
    if mode == "hull":
        if scene.masks is None:
            raise ConfigError("callbacks.mesh_export.carve=hull needs object masks (the scene has none)")
        masks = torch.from_numpy(np.stack(dilate_masks(scene.masks.numpy())))
    else:
        masks = torch.ones(scene.num_views, scene.height, scene.width, dtype=torch.bool)
    masks = masks.to(device)
    intrinsics, scene_to_camera = scene.intrinsics.to(device), scene.scene_to_camera.to(device)
    return lambda points: in_visual_hull(points, masks, intrinsics, scene_to_camera)


def clean_mesh(mesh: Mesh, scene: Scene, min_component_faces: int) -> tuple[Mesh, np.ndarray, dict]:
    """The surface the training views of ``scene`` see (scene frame): the DTU cleaning
    (:func:`sparsecraft.eval.dtu_clean.clean_dtu_mesh`) with the scene's object masks, or with the whole
    images when it has none. Returns the cleaned mesh (possibly empty), the indices (K,) of its faces in
    ``mesh`` and the face counts per stage."""
    from sparsecraft.eval.dtu_clean import clean_dtu_mesh

    if scene.masks is not None:
        masks = [mask.numpy() for mask in scene.masks]
    else:
        masks = [np.ones((scene.height, scene.width), dtype=bool)] * scene.num_views
    projections = (scene.intrinsics @ scene.scene_to_camera[:, :3, :]).double().numpy()
    cleaned = clean_dtu_mesh(
        mesh.vertices, mesh.faces, masks, projections, np.eye(4), min_component_faces=min_component_faces
    )
    return mesh.with_faces(cleaned.face_index), cleaned.face_index, cleaned.stats


class MeshExport(L.Callback):
    """At the end of fit, writes ``mesh/mesh_world.ply`` (input frame) and ``mesh/mesh_scene.ply``
    (normalised frame); every ``every_n_steps`` (0 = never) logs a coarse mesh to TensorBoard. The
    surface is extracted only in the part of space the training views constrain (``carve``, see
    :func:`constrained_region`).

    With ``clean``, also ``mesh/mesh_world_clean.ply`` and ``mesh/mesh_scene_clean.ply``: the part of the
    surface the training views see (:func:`clean_mesh`), without pieces of fewer than
    ``min_component_faces`` faces. From 3 views most of an object is unseen; the raw mesh closes it with
    a guess, the cleaned one leaves it open, as DTU's protocol scores it."""

    def __init__(
        self,
        output_dir: str,
        resolution: int = 512,
        coarse_resolution: int | None = None,
        every_n_steps: int = 0,
        preview_resolution: int = 64,
        clean: bool = True,
        min_component_faces: int = 500,
        carve: str = "auto",
    ) -> None:
        self.output_dir = Path(output_dir)
        self.resolution = resolution
        self.coarse_resolution = coarse_resolution
        self.every_n_steps = every_n_steps
        self.preview_resolution = preview_resolution
        self.clean = clean
        self.min_component_faces = min_component_faces
        self.carve = check_carve_mode(carve)  # fails before training, not after it
        self.world_path: Path | None = None
        self.scene_mesh: Mesh | None = None

    def on_train_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: SparseCraftSystem,
        outputs: STEP_OUTPUT,
        batch: torch.Tensor,
        batch_idx: int,
    ) -> None:
        step = trainer.global_step
        if self.every_n_steps and step % self.every_n_steps == 0:
            self.log_preview(trainer, pl_module)

    @torch.no_grad()
    def log_preview(self, trainer: L.Trainer, pl_module: SparseCraftSystem) -> None:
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
    def export(self, pl_module: SparseCraftSystem, datamodule: SceneDataModule) -> Path | None:
        """Extract, colour and write the mesh of the datamodule's training scene; returns the world-frame
        PLY path (None if empty)."""
        pl_module.eval()
        progress.begin("mesh")
        scene = datamodule.train_scene
        region = constrained_region(scene, self.carve, bool(datamodule.use_masks), pl_module.device)
        mesh = export_model_mesh(
            pl_module.model,
            self.resolution,
            self.coarse_resolution,
            pl_module.device,
            region,
            on_block=lambda done, total: progress.report("mesh", done, total, "blocks"),
        )
        if mesh.is_empty:
            log.warning("the SDF has no zero crossing inside the bounding cube: no mesh written")
            return None
        self.scene_mesh = mesh
        write_mesh_atomic(mesh, self.output_dir / "mesh_scene.ply")
        world = mesh.transformed(scene.scene_to_world.numpy())
        self.world_path = write_mesh_atomic(world, self.output_dir / "mesh_world.ply")
        log.info("mesh: %d vertices, %d faces -> %s", len(mesh.vertices), len(mesh.faces), self.world_path)
        progress.finish("mesh", f"{len(mesh.faces)} faces")
        if self.clean:
            cleaned, _, stats = clean_mesh(mesh, scene, self.min_component_faces)
            if cleaned.is_empty:
                log.warning("mesh cleaning kept no face (%s): no cleaned mesh written", stats)
            else:
                write_mesh_atomic(cleaned, self.output_dir / "mesh_scene_clean.ply")
                path = write_mesh_atomic(
                    cleaned.transformed(scene.scene_to_world.numpy()),
                    self.output_dir / "mesh_world_clean.ply",
                )
                log.info(
                    "cleaned mesh (seen by the training views): %d faces -> %s", len(cleaned.faces), path
                )
        return self.world_path

    def on_train_end(self, trainer: L.Trainer, pl_module: SparseCraftSystem) -> None:
        self.export(pl_module, trainer.datamodule)
        if self.every_n_steps:
            self.log_preview(trainer, pl_module)
