"""Closed-form test scenes: cameras on an arc looking at the origin, a surface hit in closed form along
every pixel ray, and the world frame a similarity of the scene frame. Exact geometry, rendered in
milliseconds."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F

from sparsecraft.scene.cameras import intrinsics_matrix, invert_rigid, look_at, pixel_grid, similarity_matrix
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


def plane_texture(points: torch.Tensor) -> torch.Tensor:
    """A smooth, aperiodic intensity pattern (P,) in [0.1, 0.9] of 3D points (P, 3)."""
    g = torch.Generator().manual_seed(7)
    freqs = torch.randn(10, 3, generator=g, dtype=torch.float64) * 25.0
    phases = torch.rand(10, generator=g, dtype=torch.float64) * 6.283
    waves = torch.sin(points.to(torch.float64) @ freqs.T + phases).sum(-1) / math.sqrt(10)
    return 0.5 + 0.4 * torch.tanh(waves)


def render_plane_scene(normal, offset: float = 0.0, size=(160, 120), azimuths=(-8.0, 0.0, 8.0)) -> Scene:
    """Cameras at distance 2.5 looking at the origin, seeing the plane n.x = offset textured by
    ``plane_texture`` (grey, background black). World frame = scene frame scaled by 10 and shifted."""
    normal = F.normalize(torch.as_tensor(normal, dtype=torch.float64), dim=0)

    def shade(origin, directions):
        t = (offset - normal @ origin) / (directions @ normal)
        points = origin + t[:, None] * directions
        value = torch.where((t > 0) & (points.norm(dim=-1) < 1.0), plane_texture(points), 0.0)
        return value[:, None].expand(-1, 3)

    scene_to_world = similarity_matrix(10.0, translation=[1.0, 2.0, 3.0])
    eyes = arc_eyes(azimuths, height=-0.3)
    return render_analytic_scene(eyes, size, 1.1, shade, scene_to_world, "plane", name_format="{}.png")


def plane_cloud_errors(scene: Scene, cues, normal) -> dict:
    """A cue cloud of ``render_plane_scene(normal)`` against the plane: distances (median, 90th
    percentile), normal angles (median, degrees), the fraction of normals facing away from the cameras, and
    the colour error against the texture (mean, 90th percentile)."""
    unit = F.normalize(torch.tensor(normal, dtype=torch.float32), dim=0)
    distance = (cues.points @ unit).abs()
    angle = torch.rad2deg(torch.arccos((cues.normals @ unit).abs().clamp(max=1.0)))
    towards = scene.camera_centres_scene.float().mean(0) - cues.points
    colour_error = (cues.colours[:, 0] - plane_texture(cues.points.double()).float()).abs()
    return {
        "distance_median": float(distance.median()),
        "distance_p90": float(distance.quantile(0.9)),
        "normal_median_deg": float(angle.median()),
        "facing_away": float(((cues.normals * towards).sum(-1) < 0).float().mean()),
        "colour_mean": float(colour_error.mean()),
        "colour_p90": float(colour_error.quantile(0.9)),
    }
