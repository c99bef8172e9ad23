"""Normal estimation: from depth maps (cross products of back-projected neighbours) and from unorganised
points (PCA over k nearest neighbours), with orientation toward the cameras that see each point."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree

from sparsecraft.scene.cameras import CameraViews, pixel_grid, project


def backproject_depth(
    depth: torch.Tensor, intrinsics: torch.Tensor, camera_to_scene: torch.Tensor
) -> torch.Tensor:
    """Points of a z-depth map in the frame ``camera_to_scene`` maps to.

    depth: (H, W); intrinsics: (3, 3); camera_to_scene: (4, 4). Returns (H, W, 3) in depth's dtype.
    """
    height, width = depth.shape
    dtype = depth.dtype
    pixels = pixel_grid(height, width, dtype=dtype, device=depth.device)
    k = intrinsics.to(dtype)
    y = (pixels[..., 1] - k[1, 2]) / k[1, 1]
    x = (pixels[..., 0] - k[0, 2] - k[0, 1] * y) / k[0, 0]
    cam = torch.stack([x * depth, y * depth, depth], dim=-1)
    transform = camera_to_scene.to(dtype)
    return cam @ transform[:3, :3].T + transform[:3, 3]


def smooth_depth(
    depth: torch.Tensor, valid: torch.Tensor, radius: int, max_relative_step: float
) -> torch.Tensor:
    """Edge-aware box smoothing: each valid pixel becomes the mean of the valid pixels within ``radius`` whose
    depth is within ``max_relative_step`` (relative) of its own, so smoothing never blends across jumps.

    depth, valid: (H, W). Returns (H, W); invalid pixels keep their value.
    """
    if radius <= 0:
        return depth
    height, width = depth.shape
    padded = F.pad(depth[None, None], (radius,) * 4, mode="replicate")[0, 0]
    padded_valid = F.pad(valid[None, None].float(), (radius,) * 4)[0, 0] > 0
    tolerance = max_relative_step * depth.abs()
    total = torch.zeros_like(depth)
    count = torch.zeros_like(depth)
    # One shifted copy at a time: memory stays at a few images whatever the radius.
    for dy in range(2 * radius + 1):
        for dx in range(2 * radius + 1):
            neighbour = padded[dy : dy + height, dx : dx + width]
            use = padded_valid[dy : dy + height, dx : dx + width] & ((neighbour - depth).abs() <= tolerance)
            total += torch.where(use, neighbour, 0.0)
            count += use
    return torch.where(valid, total / count.clamp_min(1.0), depth)


def normals_from_depth(
    depth: torch.Tensor,
    valid: torch.Tensor,
    intrinsics: torch.Tensor,
    camera_to_scene: torch.Tensor,
    step: int = 1,
    max_relative_step: float = 0.01,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit normals of a depth map from the cross product of central differences ``step`` pixels apart,
    oriented toward the camera.

    depth, valid: (H, W); intrinsics: (3, 3); camera_to_scene: (4, 4).
    Returns normals (H, W, 3) in the scene frame and their validity (H, W): all four neighbours valid and
    within ``max_relative_step`` (relative depth) of the centre, so normals never span occlusion edges.
    """
    points = backproject_depth(depth, intrinsics, camera_to_scene)
    s = step
    pad_points = F.pad(points.permute(2, 0, 1)[None], (s, s, s, s), mode="replicate")[0].permute(1, 2, 0)
    pad_depth = F.pad(depth[None, None], (s, s, s, s), mode="replicate")[0, 0]
    pad_valid = F.pad(valid[None, None].float(), (s, s, s, s))[0, 0] > 0
    height, width = depth.shape

    def shifted(tensor: torch.Tensor, dy: int, dx: int) -> torch.Tensor:
        return tensor[s + dy : s + dy + height, s + dx : s + dx + width]

    ok = valid.clone()
    for dy, dx in ((0, s), (0, -s), (s, 0), (-s, 0)):
        neighbour = shifted(pad_depth, dy, dx)
        ok &= shifted(pad_valid, dy, dx) & ((neighbour - depth).abs() <= max_relative_step * depth.abs() * s)
    du = shifted(pad_points, 0, s) - shifted(pad_points, 0, -s)
    dv = shifted(pad_points, s, 0) - shifted(pad_points, -s, 0)
    normals = torch.cross(du, dv, dim=-1)
    length = normals.norm(dim=-1)
    ok &= length > 0
    normals = normals / length.clamp_min(1e-20)[..., None]
    centre = camera_to_scene[:3, 3].to(points.dtype)
    flip = ((centre - points) * normals).sum(-1) < 0
    normals = torch.where(flip[..., None], -normals, normals)
    return normals, ok


def pca_normals(points: np.ndarray, k: int = 16) -> np.ndarray:
    """Unoriented unit normals by PCA of each point's k nearest neighbours (itself included).

    points: (M, 3). Returns (M, 3), the eigenvector of the smallest covariance eigenvalue.
    """
    points = np.asarray(points, dtype=np.float64)
    count = len(points)
    if count < 3:
        return np.tile(np.array([0.0, 0.0, 1.0]), (count, 1))
    k = min(k, count)
    _, index = cKDTree(points).query(points, k=k)
    neighbours = points[index]  # (M, k, 3)
    centred = neighbours - neighbours.mean(axis=1, keepdims=True)
    covariance = np.einsum("mki,mkj->mij", centred, centred)
    _, vectors = np.linalg.eigh(covariance)
    return vectors[:, :, 0]


def orient_towards_cameras(
    points: torch.Tensor,
    normals: torch.Tensor,
    camera_centres: torch.Tensor,
    visibility: torch.Tensor | None = None,
) -> torch.Tensor:
    """Flip normals to face the cameras that see each point (the sum of unit directions to them).

    points, normals: (M, 3); camera_centres: (N, 3); visibility: (M, N) bool, or None for all cameras.
    Points seen by no camera are oriented toward all cameras. Returns (M, 3).
    """
    directions = F.normalize(camera_centres[None].to(points.dtype) - points[:, None], dim=-1)  # (M, N, 3)
    if visibility is not None:
        seen = visibility.to(points.dtype)
        seen = torch.where(visibility.any(dim=1, keepdim=True), seen, torch.ones_like(seen))
        directions = directions * seen[..., None]
    towards = directions.sum(dim=1)
    flip = (normals * towards).sum(-1) < 0
    return torch.where(flip[:, None], -normals, normals)


def in_view(points: torch.Tensor, cameras: CameraViews) -> torch.Tensor:
    """Whether each point projects in front of and inside each camera.

    points: (M, 3) in the cameras' scene frame; cameras: N views as tensors, intrinsics (N, 3, 3) and
    scene_to_camera (N, 4, 4). Returns (M, N) bool.
    """
    pixels, depth = project(points, cameras.intrinsics, cameras.scene_to_camera)
    inside = (
        (depth > 1e-6)
        & (pixels[..., 0] >= 0)
        & (pixels[..., 0] <= cameras.width)
        & (pixels[..., 1] >= 0)
        & (pixels[..., 1] <= cameras.height)
    )
    return inside.T


def zbuffer_visibility(
    points: torch.Tensor, cameras: CameraViews, splat: int = 5, relative_tolerance: float = 0.01
) -> torch.Tensor:
    """Which cameras see each point of a cloud, with the cloud itself as the occluder: a point is visible
    when it projects inside the image and is no farther than ``relative_tolerance`` behind the nearest
    point splatted (``splat`` x ``splat`` pixels, which closes the holes of sparse clouds) at its pixel.

    points: (M, 3) in the cameras' scene frame; cameras: N views as tensors, intrinsics (N, 3, 3) and
    scene_to_camera (N, 4, 4). Returns (M, N) bool.
    """
    height, width = cameras.height, cameras.width
    pixels, depth = project(points, cameras.intrinsics, cameras.scene_to_camera)
    inside = in_view(points, cameras).T  # (N, M)
    cols = pixels[..., 0].floor().long().clamp(0, width - 1)
    rows = pixels[..., 1].floor().long().clamp(0, height - 1)
    flat = rows * width + cols
    visible = torch.zeros_like(inside)
    for view in range(len(cameras.intrinsics)):
        use = inside[view]
        zbuffer = torch.full((height * width,), float("inf"), dtype=depth.dtype, device=depth.device)
        zbuffer.scatter_reduce_(0, flat[view, use], depth[view, use], reduce="amin")
        zbuffer = zbuffer.reshape(1, 1, height, width)
        if splat > 1:
            zbuffer = -F.max_pool2d(-zbuffer, splat, stride=1, padding=splat // 2)
        nearest = zbuffer.reshape(-1)[flat[view]]
        visible[view] = use & (depth[view] <= nearest * (1.0 + relative_tolerance))
    return visible.T
