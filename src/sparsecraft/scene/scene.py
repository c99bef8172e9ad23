"""The Scene: posed images of one object, with the similarity between the input (world) frame and the
normalised scene frame in which the object lies inside the unit sphere."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import torch
import torch.nn.functional as F

from sparsecraft.errors import SceneError, ViewSelectionError
from sparsecraft.scene.cameras import apply_transform, camera_centres


@dataclass
class GroundTruth:
    """Exact ground truth of a synthetic scene, all in the scene frame.

    depth: (N, H, W) z-depth along the optical axis (scene units), 0 where no surface is hit.
    normals: (N, H, W, 3) unit world-space (scene frame) normals, 0 where no surface.
    albedo: (N, H, W, 3) diffuse reflectance in [0, 1], 0 where no surface.
    mesh_vertices: (V, 3) float and mesh_faces: (F, 3) int64, the exact surface as a triangle mesh.
    sdf: optional callable mapping points (P, 3) to signed distances (P,), exact where available.
    """

    depth: torch.Tensor
    normals: torch.Tensor
    albedo: torch.Tensor
    mesh_vertices: torch.Tensor
    mesh_faces: torch.Tensor
    sdf: object | None = None

    def select(self, indices: torch.Tensor) -> GroundTruth:
        return replace(
            self, depth=self.depth[indices], normals=self.normals[indices], albedo=self.albedo[indices]
        )


@dataclass
class Scene:
    """Posed images of one object.

    images: (N, H, W, 3) float32 in [0, 1].
    masks: (N, H, W) bool object masks, or None.
    intrinsics: (N, 3, 3) float64 pinhole matrices for these images' pixels.
    world_to_camera: (N, 4, 4) float64 OpenCV extrinsics in the input (world) frame.
    scene_to_world: (4, 4) float64 similarity; the scene frame has the object inside the unit sphere.
    names: N image names (file names without folder).
    view_ids: (N,) int64, the index of each view in the full dataset (survives selection).
    name: a short identifier of the scene (used for caches and logs).
    ground_truth: exact GT for synthetic scenes, else None.
    """

    images: torch.Tensor
    intrinsics: torch.Tensor
    world_to_camera: torch.Tensor
    scene_to_world: torch.Tensor
    names: list[str]
    masks: torch.Tensor | None = None
    view_ids: torch.Tensor | None = None
    name: str = "scene"
    ground_truth: GroundTruth | None = None
    metadata: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = self.images.shape[0]
        if self.view_ids is None:
            self.view_ids = torch.arange(n)
        checks = {
            "intrinsics": (self.intrinsics.shape, (n, 3, 3)),
            "world_to_camera": (self.world_to_camera.shape, (n, 4, 4)),
            "scene_to_world": (self.scene_to_world.shape, (4, 4)),
        }
        for key, (got, want) in checks.items():
            if tuple(got) != want:
                raise SceneError(f"{self.name}: {key} has shape {tuple(got)}, expected {want}")
        if self.images.dim() != 4 or self.images.shape[-1] != 3:
            raise SceneError(
                f"{self.name}: images have shape {tuple(self.images.shape)}, expected (N, H, W, 3)"
            )
        if len(self.names) != n:
            raise SceneError(f"{self.name}: {len(self.names)} image names for {n} images")
        if self.masks is not None and tuple(self.masks.shape) != tuple(self.images.shape[:3]):
            masks, images = tuple(self.masks.shape), tuple(self.images.shape[:3])
            raise SceneError(f"{self.name}: masks have shape {masks}, images {images}")

    # ----------------------------------------------------------------- frames
    @property
    def num_views(self) -> int:
        return self.images.shape[0]

    @property
    def height(self) -> int:
        return self.images.shape[1]

    @property
    def width(self) -> int:
        return self.images.shape[2]

    @property
    def world_to_scene(self) -> torch.Tensor:
        """(4, 4) inverse of ``scene_to_world``."""
        return torch.linalg.inv(self.scene_to_world)

    @property
    def scene_scale(self) -> float:
        """World units per scene unit (the similarity's scale)."""
        return float(torch.linalg.det(self.scene_to_world[:3, :3]).abs() ** (1.0 / 3.0))

    @property
    def scene_to_camera(self) -> torch.Tensor:
        """(N, 4, 4) rigid OpenCV extrinsics acting on scene-frame points (the similarity's scale is
        divided out of the camera translation, so depths come out in scene units)."""
        full = self.world_to_camera @ self.scene_to_world
        rigid = full.clone()
        scale = self.scene_scale
        rigid[:, :3, :3] = full[:, :3, :3] / scale
        rigid[:, :3, 3] = full[:, :3, 3] / scale
        return rigid

    @property
    def camera_centres_scene(self) -> torch.Tensor:
        """(N, 3) camera centres in the scene frame."""
        return camera_centres(self.scene_to_camera)

    def to_world(self, points: torch.Tensor) -> torch.Tensor:
        """Map scene-frame points (..., 3) to the world frame."""
        return apply_transform(self.scene_to_world, points)

    def to_scene(self, points: torch.Tensor) -> torch.Tensor:
        """Map world-frame points (..., 3) to the scene frame."""
        return apply_transform(self.world_to_scene, points)

    # ---------------------------------------------------------- view selection
    def select(self, views: Sequence[int] | torch.Tensor) -> Scene:
        """A scene with only ``views`` (positions into this scene, in the given order)."""
        index = torch.as_tensor(
            list(views) if not isinstance(views, torch.Tensor) else views, dtype=torch.long
        )
        if index.numel() == 0:
            raise ViewSelectionError(f"{self.name}: empty view selection")
        bad = [int(i) for i in index if i < 0 or i >= self.num_views]
        if bad:
            raise ViewSelectionError(f"{self.name}: view index {bad[0]} out of range [0, {self.num_views})")
        return replace(
            self,
            images=self.images[index],
            masks=None if self.masks is None else self.masks[index],
            intrinsics=self.intrinsics[index],
            world_to_camera=self.world_to_camera[index],
            names=[self.names[i] for i in index.tolist()],
            view_ids=self.view_ids[index],
            ground_truth=None if self.ground_truth is None else self.ground_truth.select(index),
        )

    # ------------------------------------------------------------- resampling
    def downscale(self, factor: float) -> Scene:
        """Resample images (area / bilinear) and masks (nearest after area, thresholded) by 1/factor and
        scale the intrinsics consistently (pixel centres at +0.5 stay aligned)."""
        if factor == 1:
            return self
        if factor <= 0:
            raise SceneError(f"{self.name}: data.downscale must be positive, got {factor}")
        new_h, new_w = round(self.height / factor), round(self.width / factor)
        sx, sy = new_w / self.width, new_h / self.height
        mode = "area" if factor > 1 else "bilinear"
        images = F.interpolate(self.images.permute(0, 3, 1, 2), size=(new_h, new_w), mode=mode)
        images = images.permute(0, 2, 3, 1).clamp(0, 1).contiguous()
        masks = None
        if self.masks is not None:
            resized = F.interpolate(self.masks[:, None].float(), size=(new_h, new_w), mode=mode)
            masks = resized[:, 0] > 0.5
        intrinsics = self.intrinsics.clone()
        intrinsics[:, 0, :] *= sx
        intrinsics[:, 1, :] *= sy
        gt = self.ground_truth
        if gt is not None:
            near = lambda t: F.interpolate(t, size=(new_h, new_w), mode="nearest")  # noqa: E731
            gt = replace(
                gt,
                depth=near(gt.depth[:, None])[:, 0],
                normals=near(gt.normals.permute(0, 3, 1, 2)).permute(0, 2, 3, 1),
                albedo=near(gt.albedo.permute(0, 3, 1, 2)).permute(0, 2, 3, 1),
            )
        return replace(self, images=images, masks=masks, intrinsics=intrinsics, ground_truth=gt)

    def summary(self) -> str:
        centres = self.camera_centres_scene.norm(dim=-1)
        return (
            f"{self.name}: {self.num_views} views {self.width}x{self.height}, "
            f"masks={'yes' if self.masks is not None else 'no'}, "
            f"camera distance {centres.min():.3f}-{centres.max():.3f} (scene units), "
            f"scale {self.scene_scale:.4g} world units per scene unit"
        )
