"""The cue cloud every MVS backend produces, the settings every backend has, and the similarity transform
between the scene and world frames (shared by the backends, the cache and the data module, so it sits below
all of them)."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from sparsecraft.scene.scene import Scene


@dataclass
class BackendConfig:
    """Settings every MVS backend has, the ones ``extract_cues`` reads besides the backend's own.

    backend: the registered name of the backend (each config's default is its own). min_points: fewer
    points than this raise MVSError. cache_dir: the cue cache (None: no cache). radius: the object's
    bounding sphere in the scene frame; points outside it are dropped.
    """

    backend: str
    min_points: int = 1000
    cache_dir: str | None = None
    radius: float = 1.0


@dataclass
class MVSCues:
    """An oriented, coloured point cloud.

    points: (M, 3) float32; normals: (M, 3) float32 unit; colours: (M, 3) float32 in [0, 1].
    frame: "scene" (the normalised training frame, the default) or "world" (the input data's frame).
    from_cache: whether extract_cues loaded it from the cache. info: backend diagnostics (counts, timings).
    """

    points: torch.Tensor
    normals: torch.Tensor
    colours: torch.Tensor
    frame: str = "scene"
    backend: str = ""
    view_ids: list[int] = field(default_factory=list)
    from_cache: bool = False
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def to_world(self, scene: Scene) -> MVSCues:
        """The same cloud in the scene's world frame (points by the similarity, normals by its rotation)."""
        if self.frame == "world":
            return self
        points, normals = transform_cloud(scene.scene_to_world, self.points, self.normals)
        return dataclasses.replace(self, points=points, normals=normals, frame="world")

    def to_scene(self, scene: Scene) -> MVSCues:
        """The same cloud in the scene (training) frame."""
        if self.frame == "scene":
            return self
        points, normals = transform_cloud(scene.world_to_scene, self.points, self.normals)
        return dataclasses.replace(self, points=points, normals=normals, frame="scene")

    def save_ply(self, path: str | os.PathLike, scene: Scene) -> Path:
        """Write the cloud in the WORLD frame (where users overlay it on their data) as a binary PLY."""
        from sparsecraft.mvs.ply import write_ply

        world = self.to_world(scene)
        return write_ply(path, world.points, world.normals, world.colours)


def transform_cloud(
    similarity: torch.Tensor, points: torch.Tensor, normals: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Apply a (4, 4) similarity to points (M, 3) and its rotation to normals (M, 3). Returns float32."""
    similarity = similarity.to(torch.float64)
    scale = torch.linalg.det(similarity[:3, :3]).abs() ** (1.0 / 3.0)
    rotation = similarity[:3, :3] / scale
    new_points = points.to(torch.float64) @ similarity[:3, :3].T + similarity[:3, 3]
    new_normals = torch.nn.functional.normalize(normals.to(torch.float64) @ rotation.T, dim=-1)
    return new_points.float(), new_normals.float()
