"""Pinhole cameras in the OpenCV convention (x right, y down, z forward; pixel centres at +0.5).

All functions are pure and work on torch tensors; batch dimensions are explicit in the docstrings.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from sparsecraft.errors import CameraError

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

# Flips y and z: OpenGL camera axes (x right, y up, z backward) <-> OpenCV camera axes.
OPENGL_TO_OPENCV = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))


@dataclass(frozen=True)
class CameraViews:
    """Pinhole cameras of one image size, looking at the scene frame (at a mesh or a point cloud in it).

    intrinsics: (N, 3, 3) OpenCV, or (3, 3) shared by every view; scene_to_camera: (N, 4, 4), or (4, 4)
    for one view; height, width: the images' size in pixels.
    """

    intrinsics: torch.Tensor | ArrayLike
    scene_to_camera: torch.Tensor | ArrayLike
    height: int
    width: int


def invert_rigid(transform: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid (or similarity-free) 4x4 transforms.

    transform: (..., 4, 4) with an orthonormal rotation block. Returns (..., 4, 4).
    """
    rotation = transform[..., :3, :3]
    translation = transform[..., :3, 3:]
    inverse = torch.zeros_like(transform)
    inverse[..., :3, :3] = rotation.transpose(-1, -2)
    inverse[..., :3, 3:] = -rotation.transpose(-1, -2) @ translation
    inverse[..., 3, 3] = 1.0
    return inverse


def camera_centres(world_to_camera: torch.Tensor) -> torch.Tensor:
    """Camera centres in the frame the extrinsics map from.

    world_to_camera: (N, 4, 4). Returns (N, 3).
    """
    rotation = world_to_camera[:, :3, :3]
    translation = world_to_camera[:, :3, 3]
    return -(rotation.transpose(1, 2) @ translation[..., None])[..., 0]


def look_at(eye: torch.Tensor, target: torch.Tensor, up: torch.Tensor) -> torch.Tensor:
    """World-to-camera (OpenCV) for cameras at ``eye`` looking at ``target``.

    eye: (N, 3); target: (3,) or (N, 3); up: (3,), the world direction that appears up in the image.
    Returns (N, 4, 4).
    """
    eye = eye.to(torch.float64)
    target = torch.as_tensor(target, dtype=torch.float64).expand_as(eye)
    up = torch.as_tensor(up, dtype=torch.float64).expand_as(eye)
    forward = torch.nn.functional.normalize(target - eye, dim=-1)
    right = torch.nn.functional.normalize(torch.cross(forward, up, dim=-1), dim=-1)
    down = torch.cross(forward, right, dim=-1)
    rotation = torch.stack([right, down, forward], dim=1)  # rows are camera axes in world coords
    world_to_camera = torch.eye(4, dtype=torch.float64).repeat(eye.shape[0], 1, 1)
    world_to_camera[:, :3, :3] = rotation
    world_to_camera[:, :3, 3] = -(rotation @ eye[..., None])[..., 0]
    return world_to_camera


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> torch.Tensor:
    """The (3, 3) pinhole matrix."""
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)


def project(
    points: torch.Tensor, intrinsics: torch.Tensor, world_to_camera: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project points into one or many cameras.

    points: (P, 3); intrinsics: (N, 3, 3); world_to_camera: (N, 4, 4).
    Returns pixels (N, P, 2) in continuous pixel coordinates (pixel (i, j)'s centre is (i+0.5, j+0.5))
    and depth (N, P) along the optical axis.
    """
    dtype = intrinsics.dtype
    points = points.to(dtype)
    cam = points[None] @ world_to_camera[:, :3, :3].transpose(1, 2) + world_to_camera[:, None, :3, 3]
    depth = cam[..., 2]
    pix = cam @ intrinsics.transpose(1, 2)
    z = pix[..., 2:3]
    safe_z = torch.where(z.abs() < 1e-12, torch.full_like(z, 1e-12), z)
    return pix[..., :2] / safe_z, depth


def xy_grid(row_values: torch.Tensor, column_values: torch.Tensor) -> torch.Tensor:
    """Grid (R, C, 2) whose entry [r, c] is (column_values[c], row_values[r]): image (x, y) order, rows
    first, as pixel coordinates and window offsets are laid out."""
    ys, xs = torch.meshgrid(row_values, column_values, indexing="ij")
    return torch.stack([xs, ys], dim=-1)


def pixel_grid(
    height: int,
    width: int,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Pixel-centre coordinates (H, W, 2) as (x, y) = (col + 0.5, row + 0.5)."""
    return xy_grid(
        torch.arange(height, dtype=dtype, device=device) + 0.5,
        torch.arange(width, dtype=dtype, device=device) + 0.5,
    )


def rays_from_pixels(
    pixels: torch.Tensor, intrinsics: torch.Tensor, camera_to_world: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays through continuous pixel positions.

    pixels: (R, 2) (x, y); intrinsics: (R, 3, 3) or (3, 3); camera_to_world: (R, 4, 4) or (4, 4).
    Returns origins (R, 3) and unit directions (R, 3) in the frame ``camera_to_world`` maps to.
    """
    if intrinsics.dim() == 2:
        intrinsics = intrinsics.expand(pixels.shape[0], 3, 3)
    if camera_to_world.dim() == 2:
        camera_to_world = camera_to_world.expand(pixels.shape[0], 4, 4)
    fx, fy = intrinsics[:, 0, 0], intrinsics[:, 1, 1]
    cx, cy = intrinsics[:, 0, 2], intrinsics[:, 1, 2]
    skew = intrinsics[:, 0, 1]
    y_cam = (pixels[:, 1] - cy) / fy
    x_cam = (pixels[:, 0] - cx - skew * y_cam) / fx
    dirs_cam = torch.stack([x_cam, y_cam, torch.ones_like(x_cam)], dim=-1)
    directions = (camera_to_world[:, :3, :3] @ dirs_cam[..., None])[..., 0]
    directions = torch.nn.functional.normalize(directions, dim=-1)
    origins = camera_to_world[:, :3, 3]
    return origins, directions


def intrinsics_from_fov(vertical_fov: float, aspect: float, height: int) -> tuple[torch.Tensor, int]:
    """(3, 3) pinhole matrix and image width of a centred square-pixel camera with the vertical field of
    view ``vertical_fov`` (radians) and ``aspect`` = width / height, rendered ``height`` pixels tall."""
    if not 0.0 < vertical_fov < np.pi or aspect <= 0.0 or height < 1:
        raise CameraError(f"no pinhole camera with fov {vertical_fov}, aspect {aspect}, height {height}")
    width = max(1, round(height * aspect))
    focal = 0.5 * height / np.tan(0.5 * vertical_fov)
    return intrinsics_matrix(focal, focal, 0.5 * width, 0.5 * height), width


def vertical_fov(intrinsics: torch.Tensor, height: int) -> float:
    """The vertical field of view (radians) of a (3, 3) pinhole matrix for images ``height`` tall."""
    return float(2.0 * np.arctan(0.5 * height / float(intrinsics[1, 1])))


def image_rays(
    intrinsics: torch.Tensor, world_to_camera: torch.Tensor, height: int, width: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """All rays of one image.

    intrinsics: (3, 3); world_to_camera: (4, 4). Returns origins and directions, each (H, W, 3), float32.
    """
    pixels = pixel_grid(height, width, dtype=intrinsics.dtype, device=intrinsics.device).reshape(-1, 2)
    origins, directions = rays_from_pixels(pixels, intrinsics, invert_rigid(world_to_camera))
    return (
        origins.reshape(height, width, 3).float(),
        directions.reshape(height, width, 3).float(),
    )


def decompose_projection(projection: np.ndarray, name: str = "projection") -> tuple[np.ndarray, np.ndarray]:
    """Split a 3x4 (or 4x4) projection P = K [R | t] into K (3, 3) and world-to-camera (4, 4).

    K is normalised so that K[2, 2] = 1 with positive focal lengths; R is a proper rotation.
    Raises CameraError naming ``name`` when P is singular or not finite.
    """
    projection = np.asarray(projection, dtype=np.float64)[:3, :4]
    if not np.all(np.isfinite(projection)):
        raise CameraError(f"{name}: projection matrix has non-finite entries")
    left = projection[:, :3]
    if abs(np.linalg.det(left)) < 1e-12 * max(1.0, np.abs(left).max()) ** 3:
        raise CameraError(f"{name}: projection matrix is singular (degenerate camera)")
    # RQ decomposition of the left 3x3 block via QR of its row-reversed transpose.
    flip = np.eye(3)[::-1]
    q, r = np.linalg.qr((flip @ left).T)
    K = flip @ r.T @ flip
    R = flip @ q.T
    signs = np.diag(np.sign(np.diag(K)))
    K = K @ signs
    R = signs @ R
    translation = np.linalg.solve(K, projection[:, 3])
    if np.linalg.det(R) < 0:
        R = -R
        translation = -translation
    K = K / K[2, 2]
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CameraError(f"{name}: non-positive focal length after decomposition")
    world_to_camera = np.eye(4)
    world_to_camera[:3, :3] = R
    world_to_camera[:3, 3] = translation
    return K, world_to_camera


def similarity_matrix(
    scale: float,
    rotation: torch.Tensor | ArrayLike | None = None,
    translation: torch.Tensor | ArrayLike | None = None,
) -> torch.Tensor:
    """A (4, 4) similarity x -> scale * R x + t (float64)."""
    transform = torch.eye(4, dtype=torch.float64)
    rot = (
        torch.eye(3, dtype=torch.float64)
        if rotation is None
        else torch.as_tensor(rotation, dtype=torch.float64)
    )
    transform[:3, :3] = scale * rot
    if translation is not None:
        transform[:3, 3] = torch.as_tensor(translation, dtype=torch.float64)
    return transform


def apply_transform(transform: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply a (4, 4) affine transform to points (..., 3)."""
    transform = transform.to(points.dtype)
    return points @ transform[:3, :3].T + transform[:3, 3]
