"""The ``file`` backend: a user's point cloud (PLY, world frame) mapped into the scene frame, with normals
estimated (PCA, oriented toward the cameras) and colours sampled from the views where the file has none."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from sparsecraft.errors import ConfigError, MVSError
from sparsecraft.mvs.cloud import BackendConfig, transform_cloud

if TYPE_CHECKING:
    from sparsecraft.scene.scene import Scene

log = logging.getLogger(__name__)


@dataclass
class FileConfig(BackendConfig):
    """Settings of the ``file`` backend.

    path: the PLY file, in the scene's WORLD frame (e.g. COLMAP's fused.ply of the same data).
    normal_knn: PCA neighbourhood when the file has no normals. recompute_normals / recompute_colours:
    ignore the file's normals / colours.
    """

    path: str = ""
    backend: str = "file"
    min_points: int = 100
    normal_knn: int = 16
    recompute_normals: bool = False
    recompute_colours: bool = False


def cues_from_file(scene: Scene, cfg: FileConfig) -> dict:
    """Read ``cfg.path`` and return points, normals, colours (M, 3) in the scene frame plus info.

    Raises MVSError naming the file when it is empty or all its points are NaN; NaN points are dropped
    with their count logged and reported in info.
    """
    from sparsecraft.mvs.colmap_backends import colours_from_views
    from sparsecraft.mvs.normals import orient_towards_cameras, pca_normals, zbuffer_visibility
    from sparsecraft.mvs.ply import read_ply
    from sparsecraft.scene.cameras import CameraViews

    if not cfg.path:
        raise ConfigError("mvs.path: the file backend needs the path of a PLY point cloud (world frame)")
    cloud = read_ply(cfg.path)
    total = len(cloud.points)
    if total == 0:
        raise MVSError(f"{cfg.path}: the PLY file holds no points")
    finite = np.isfinite(cloud.points).all(axis=1)
    dropped_nan = int((~finite).sum())
    if dropped_nan == total:
        raise MVSError(f"{cfg.path}: all {total} points are NaN or infinite")
    if dropped_nan:
        log.warning(
            "%s: dropped %d of %d points with NaN / infinite coordinates", cfg.path, dropped_nan, total
        )
    world_points = torch.from_numpy(cloud.points[finite])
    has_normals = cloud.normals is not None and not cfg.recompute_normals
    world_normals = (
        torch.from_numpy(cloud.normals[finite]) if has_normals else torch.zeros_like(world_points)
    )  # fmt: skip
    points, normals = transform_cloud(scene.world_to_scene, world_points, world_normals)
    points, normals = points.double(), normals.double()
    cameras = CameraViews(
        scene.intrinsics.to(torch.float64), scene.scene_to_camera, scene.height, scene.width
    )
    visibility = zbuffer_visibility(points, cameras)
    if has_normals:
        # Files may store unit normals with NaNs or zeros here and there: estimate only those.
        bad = ~torch.isfinite(normals).all(-1) | (normals.norm(dim=-1) < 0.5)
    else:
        bad = torch.ones(len(points), dtype=torch.bool)
    if bool(bad.any()):
        estimated = torch.from_numpy(pca_normals(points.numpy(), k=cfg.normal_knn))
        estimated = orient_towards_cameras(points, estimated, scene.camera_centres_scene, visibility)
        normals = torch.where(bad[:, None], estimated, normals)
    if cloud.colours is not None and not cfg.recompute_colours:
        colours = torch.from_numpy(cloud.colours[finite]).float()
    else:
        colours = colours_from_views(points, scene, visibility)
    return {
        "points": points,
        "normals": normals,
        "colours": colours,
        "info": {
            "file": str(cfg.path),
            "file_points": total,
            "dropped_nan_in_file": dropped_nan,
            "normals_estimated": int(bad.sum()),
            "colours_sampled": cloud.colours is None or cfg.recompute_colours,
        },
    }
