"""Closed-form test scenes: cameras on an arc looking at the origin, a surface hit in closed form along
every pixel ray, and the world frame a similarity of the scene frame. Exact geometry, rendered in
milliseconds."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F

from sparsecraft.scene.cameras import intrinsics_matrix, invert_rigid, look_at, pixel_grid
from sparsecraft.scene.scene import Scene
from sparsecraft.scene.synthetic import world_extrinsics

# shade(origin (3,), unit directions (P, 3)) -> colours (P, 3) of the first hit, black where none.
Shader = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def arc_eyes(azimuths: Sequence[float], height: float, distance: float = 2.5) -> torch.Tensor:
    """Camera centres (C, 3) at ``distance`` from the origin's vertical axis, ``height`` below it
    (y points down), one per azimuth in degrees; azimuth 0 looks along +z."""
    angles = torch.deg2rad(torch.tensor(azimuths, dtype=torch.float64))
    return torch.stack(
        [distance * torch.sin(angles), height * torch.ones_like(angles), -distance * torch.cos(angles)], -1
    )


def render_analytic_scene(
    eyes: torch.Tensor,
    size: tuple[int, int],
    focal_per_width: float,
    shade: Shader,
    scene_to_world: torch.Tensor,
    name: str,
    name_format: str = "{:03d}.png",
) -> Scene:
    """A Scene of ``eyes`` (C, 3) looking at the origin (y down) with focal ``focal_per_width * width``
    and the principal point at the centre, images (C, H, W, 3) = ``shade`` of every pixel ray."""
    width, height = size
    scene_to_camera = look_at(eyes, torch.zeros(3, dtype=torch.float64), torch.tensor([0.0, -1.0, 0.0]))
    k = intrinsics_matrix(focal_per_width * width, focal_per_width * width, width / 2, height / 2)
    pixels = pixel_grid(height, width, dtype=torch.float64).reshape(-1, 2)
    rays_camera = torch.cat([pixels, torch.ones_like(pixels[:, :1])], -1) @ torch.linalg.inv(k).T
    images = []
    for view in range(len(eyes)):
        camera_to_scene = invert_rigid(scene_to_camera[view])
        directions = F.normalize(rays_camera @ camera_to_scene[:3, :3].T, dim=-1)
        colour = shade(camera_to_scene[:3, 3], directions)
        images.append(colour.reshape(height, width, 3).float())
    return Scene(
        images=torch.stack(images),
        intrinsics=k.expand(len(eyes), 3, 3).clone(),
        world_to_camera=world_extrinsics(scene_to_camera, scene_to_world),
        scene_to_world=scene_to_world,
        names=[name_format.format(i) for i in range(len(eyes))],
        name=name,
    )
