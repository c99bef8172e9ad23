"""The cameras of the synthetic scenes and their world frame: 49 positions laid out like DTU's (a frontal
partial hemisphere of 5 rows at distance 2.8, all looking at the origin), the choice of a spread subset,
and the similarity that maps the scene frame to a millimetre-like world frame, as a real dataset's would."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from sparsecraft.errors import SceneError, ViewSelectionError
from sparsecraft.scene.cameras import intrinsics_matrix, look_at, similarity_matrix
from sparsecraft.scene.sdf_shapes import Mat3, compose_rotations, rotation_about

# Five rows of elevation (degrees above the ground plane), lowest first; the rows hold 10, 9, 10, 10, 10
# cameras in serpentine order, so consecutive ids are neighbours and, as on DTU, views 23, 24 (middle row)
# and 33 (just above 24) form a close frontal triplet, and 42, 43, 44 a frontal triplet on the top row.
LAYOUT_ROW_COUNTS = (10, 9, 10, 10, 10)
LAYOUT_ROW_ELEVATIONS_DEG = (12.0, 21.0, 30.0, 39.0, 48.0)
LAYOUT_ROW_AZIMUTH_HALF_SPAN_DEG = (56.0, 52.0, 48.0, 44.0, 40.0)
NUM_LAYOUT_VIEWS = sum(LAYOUT_ROW_COUNTS)
CAMERA_DISTANCE = 2.8
FOCAL_OVER_WIDTH = 1.3
# Scene z is up; cameras sit on the -y side of the object (azimuth 0 looks along +y).
WORLD_UP = (0.0, 0.0, 1.0)

# The world frame is a similarity of the scene frame, like DTU millimetres: x_world = s R x_scene + t.
WORLD_SCALE = 100.0
WORLD_ROTATION: Mat3 = compose_rotations(
    rotation_about((1.0, 0.0, 0.0), 90.0), rotation_about((0.0, 0.0, 1.0), 25.0)
)
WORLD_TRANSLATION = (35.0, -20.0, 610.0)


class CameraLayout(NamedTuple):
    """Cameras of a synthetic scene in the scene frame.

    view_ids: (N,) int64 positions in the 49-camera layout; intrinsics: (N, 3, 3) float64;
    scene_to_camera: (N, 4, 4) float64 rigid OpenCV extrinsics; centres: (N, 3) float64.
    """

    view_ids: torch.Tensor
    intrinsics: torch.Tensor
    scene_to_camera: torch.Tensor
    centres: torch.Tensor


def layout_camera_centres() -> torch.Tensor:
    """Centres (49, 3) float64 of the DTU-like layout, in view-id order (serpentine rows, lowest first)."""
    centres = []
    for row, (count, elevation, half_span) in enumerate(
        zip(LAYOUT_ROW_COUNTS, LAYOUT_ROW_ELEVATIONS_DEG, LAYOUT_ROW_AZIMUTH_HALF_SPAN_DEG)
    ):
        azimuths = np.linspace(-half_span, half_span, count)
        if row % 2 == 1:
            azimuths = azimuths[::-1]
        el = math.radians(elevation)
        for az in np.radians(azimuths):
            # Azimuth 0 is the front direction (-y); positive azimuth moves to the camera's right (+x).
            centres.append((math.cos(el) * math.sin(az), -math.cos(el) * math.cos(az), math.sin(el)))
    return torch.tensor(centres, dtype=torch.float64) * CAMERA_DISTANCE


def spread_view_ids(num_views: int) -> list[int]:
    """``num_views`` evenly spread layout positions: farthest-point sampling of the viewing directions,
    starting from the most central camera (so a smaller selection is a prefix of a larger one). Sorted."""
    if not 1 <= num_views <= NUM_LAYOUT_VIEWS:
        raise ViewSelectionError(f"synthetic scenes have {NUM_LAYOUT_VIEWS} views; num_views={num_views}")
    directions = F.normalize(layout_camera_centres(), dim=-1)
    mean = F.normalize(directions.mean(dim=0), dim=0)
    chosen = [int(torch.argmax(directions @ mean))]
    nearest = 1.0 - directions @ directions[chosen[0]]
    while len(chosen) < num_views:
        pick = int(torch.argmax(nearest))
        chosen.append(pick)
        nearest = torch.minimum(nearest, 1.0 - directions @ directions[pick])
    return sorted(chosen)


def _orient_upright(world_to_camera: torch.Tensor) -> torch.Tensor:
    """Turn cameras (N, 4, 4) 180 degrees about their optical axis where the image's down axis points
    up in the scene, so that the scene's z axis appears up in every image whatever look_at's convention."""
    down_is_up = world_to_camera[:, 1, :3] @ world_to_camera.new_tensor(WORLD_UP) > 0
    flip = torch.diag(world_to_camera.new_tensor([-1.0, -1.0, 1.0, 1.0]))
    return torch.where(down_is_up[:, None, None], flip @ world_to_camera, world_to_camera)


def camera_layout(
    num_views: int = NUM_LAYOUT_VIEWS, width: int = 400, height: int = 300, views: list[int] | None = None
) -> CameraLayout:
    """The cameras alone: ``views`` (layout positions) if given, else ``num_views`` spread positions."""
    if width <= 0 or height <= 0:
        raise SceneError(f"synthetic scene image size must be positive, got {width}x{height}")
    if views is None:
        view_ids = spread_view_ids(num_views)
    else:
        view_ids = [int(v) for v in views]
        if not view_ids:
            raise ViewSelectionError("synthetic scene: empty view selection")
        bad = [v for v in view_ids if not 0 <= v < NUM_LAYOUT_VIEWS]
        if bad:
            raise ViewSelectionError(f"synthetic scene: view {bad[0]} out of range [0, {NUM_LAYOUT_VIEWS})")
        if len(set(view_ids)) != len(view_ids):
            raise ViewSelectionError(f"synthetic scene: repeated views in {view_ids}")
    centres = layout_camera_centres()[view_ids]
    extrinsics = _orient_upright(look_at(centres, torch.zeros(3), torch.tensor(WORLD_UP)))
    focal = FOCAL_OVER_WIDTH * width
    intrinsics = (
        intrinsics_matrix(focal, focal, width / 2.0, height / 2.0).expand(len(view_ids), 3, 3).clone()
    )
    return CameraLayout(torch.tensor(view_ids, dtype=torch.long), intrinsics, extrinsics, centres)


def scene_to_world_transform() -> torch.Tensor:
    """(4, 4) float64 similarity from the scene frame to the synthetic 'world' (millimetre-like) frame."""
    return similarity_matrix(WORLD_SCALE, WORLD_ROTATION, WORLD_TRANSLATION)


def world_extrinsics(scene_to_camera: torch.Tensor, scene_to_world: torch.Tensor) -> torch.Tensor:
    """Rigid world-to-camera (N, 4, 4) whose camera frame is in world units, such that Scene.scene_to_camera
    gives back ``scene_to_camera`` (N, 4, 4): W = diag(s, s, s, 1) @ E @ S^-1."""
    scale = float(torch.linalg.det(scene_to_world[:3, :3]).abs() ** (1.0 / 3.0))
    scaling = torch.diag(scene_to_world.new_tensor([scale, scale, scale, 1.0]))
    return scaling @ scene_to_camera @ torch.linalg.inv(scene_to_world)
