"""The renderer of the synthetic scenes: sphere tracing of the model's exact SDF in torch (stepping by the
distance grid's lower bound far from surfaces), Lambertian + ambient + Blinn-Phong shading under a sky
gradient, and views with exact z-depth, normals, albedo and masks."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F

from sparsecraft.scene.cameras import image_rays
from sparsecraft.scene.sdf_shapes import Vec3
from sparsecraft.scene.synthetic.layout import CameraLayout
from sparsecraft.scene.synthetic.model import SyntheticModel


def ray_box(
    origins: torch.Tensor, directions: torch.Tensor, lo: Vec3, hi: Vec3
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Slab intersection of rays (R, 3) with an axis-aligned box. Returns t_near, t_far (R,) and hits (R,)."""
    inv = 1.0 / torch.where(directions.abs() < 1e-12, torch.full_like(directions, 1e-12), directions)
    t0 = (origins.new_tensor(lo) - origins) * inv
    t1 = (origins.new_tensor(hi) - origins) * inv
    t_near = torch.minimum(t0, t1).max(dim=-1).values.clamp(min=0.0)
    t_far = torch.maximum(t0, t1).min(dim=-1).values
    return t_near, t_far, t_far > t_near


def sphere_trace(
    model: SyntheticModel,
    origins: torch.Tensor,
    directions: torch.Tensor,
    max_steps: int = 400,
    hit_eps: float = 5e-5,
    switch_distance: float = 0.01,
) -> tuple[torch.Tensor, torch.Tensor]:
    """First intersections of rays with the model's surface.

    origins, directions: (R, 3) (unit directions). Returns ray parameters t (R,) and hit flags (R,) bool.
    Far from surfaces the step is the distance grid's lower bound (one lookup); only rays within about
    two grid cells of a surface evaluate the exact SDF. Rays are compacted every step, so finished rays
    cost nothing.
    """
    t_near, t_far, crosses = ray_box(origins, directions, model.bounds_min, model.bounds_max)
    t = t_near.clone()
    hit = torch.zeros_like(crosses)
    alive = crosses.nonzero()[:, 0]
    grid = model.distance_grid()
    for _ in range(max_steps):
        if alive.numel() == 0:
            break
        t_alive = t[alive]
        points = origins[alive] + t_alive[:, None] * directions[alive]
        step = grid.lower_bound(points)
        near = step < switch_distance
        if near.any():
            step[near] = model.sdf(points[near])
        # A grid bound is never below switch_distance, so only exact values can end a ray.
        done = step < hit_eps
        hit[alive[done]] = True
        t_alive = torch.where(done, t_alive, t_alive + step.clamp(min=0.0))
        t[alive] = t_alive
        alive = alive[~done & (t_alive <= t_far[alive])]
    if alive.numel() > 0:
        # Rays out of steps (grazing a surface): accept those that ended on it.
        points = origins[alive] + t[alive, None] * directions[alive]
        hit[alive[model.sdf(points).abs() < 1e-3]] = True
    return t, hit


def sdf_normals(sdf: Callable[[torch.Tensor], torch.Tensor], points: torch.Tensor) -> torch.Tensor:
    """Unit normals (P, 3) from the exact (autograd) gradient of ``sdf`` at points (P, 3), in float64."""
    with torch.enable_grad():
        query = points.detach().double().requires_grad_(True)
        (gradient,) = torch.autograd.grad(sdf(query).sum(), query)
    return F.normalize(gradient, dim=-1)


def shade(
    model: SyntheticModel,
    points: torch.Tensor,
    normals: torch.Tensor,
    view_directions: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Lambertian + ambient albedo plus a Blinn-Phong highlight.

    points, normals: (P, 3); view_directions: (P, 3) unit rays from the camera. Returns rgb (P, 3) in
    [0, 1] and albedo (P, 3).
    """
    labels = model.sdf_and_labels(points)[1]
    albedo = model.albedo(points, labels)
    light = F.normalize(normals.new_tensor(model.lighting.direction), dim=0)
    n_dot_l = (normals @ light).clamp(min=0.0)
    half = F.normalize(light - view_directions, dim=-1)
    strength, exponent = model.specular(labels, normals)
    highlight = strength * (normals * half).sum(-1).clamp(min=0.0) ** exponent * (n_dot_l > 0)
    lit = albedo * (model.lighting.ambient + model.lighting.diffuse * n_dot_l)[:, None] + highlight[:, None]
    return lit.clamp(0.0, 1.0), albedo


def background(model: SyntheticModel, directions: torch.Tensor) -> torch.Tensor:
    """Smooth sky gradient (R, 3) by the rays' (R, 3) elevation."""
    weight = (0.5 + 0.8 * directions[:, 2]).clamp(0.0, 1.0)[:, None]
    top = directions.new_tensor(model.lighting.sky_top)
    bottom = directions.new_tensor(model.lighting.sky_bottom)
    return bottom + weight * (top - bottom)


# Rays of one sphere trace when several views are rendered together: each step of the trace makes ~15
# small torch calls whatever the number of rays, so tracing one small view at a time was mostly call
# overhead (the 49 views at 80x60: 10.0 s one at a time, 1.0 s in one trace; at 200x150 16.5 s against
# 4.3 s; the same arrays bit for bit). 2^20 rays bound a trace's (rays, 3) float32 tensors to 12 MB each.
TRACE_RAYS = 1 << 20


def render_views(
    model: SyntheticModel, intrinsics: torch.Tensor, scene_to_camera: torch.Tensor, height: int, width: int
) -> dict[str, torch.Tensor]:
    """Render views of the model, all their rays in one sphere trace.

    intrinsics: (V, 3, 3); scene_to_camera: (V, 4, 4) rigid OpenCV extrinsics in the scene frame. Returns
    ``rgb`` (V, H, W, 3) in [0, 1], ``mask`` (V, H, W) bool, ``depth`` (V, H, W) z-depth in scene units
    (0 on misses), ``normals`` (V, H, W, 3) unit (0 on misses) and ``albedo`` (V, H, W, 3) (0 on misses),
    float32.
    """
    views = len(intrinsics)
    rays = [image_rays(intrinsics[v], scene_to_camera[v], height, width) for v in range(views)]
    origins = torch.cat([view_origins.reshape(-1, 3) for view_origins, _ in rays])
    directions = torch.cat([view_directions.reshape(-1, 3) for _, view_directions in rays])
    t, hit = sphere_trace(model, origins, directions)
    rgb = background(model, directions)
    normals = torch.zeros_like(rgb)
    albedo = torch.zeros_like(rgb)
    depth = torch.zeros_like(t)
    if hit.any():
        points = origins[hit] + t[hit, None] * directions[hit]
        hit_normals = sdf_normals(model.sdf, points).float()
        rgb[hit], albedo[hit] = shade(model, points, hit_normals, directions[hit])
        normals[hit] = hit_normals
        optical_axes = scene_to_camera[:, 2, :3].to(directions.dtype).repeat_interleave(height * width, dim=0)
        depth[hit] = t[hit] * (directions[hit] * optical_axes[hit]).sum(dim=-1)
    return {
        "rgb": rgb.reshape(views, height, width, 3),
        "mask": hit.reshape(views, height, width),
        "depth": depth.reshape(views, height, width),
        "normals": normals.reshape(views, height, width, 3),
        "albedo": albedo.reshape(views, height, width, 3),
    }


def render_view(
    model: SyntheticModel, intrinsics: torch.Tensor, scene_to_camera: torch.Tensor, height: int, width: int
) -> dict[str, torch.Tensor]:
    """Render one view of the model: ``render_views`` of intrinsics (3, 3) and scene_to_camera (4, 4),
    each image without the view axis (rgb (H, W, 3), ...)."""
    return {
        key: value[0]
        for key, value in render_views(model, intrinsics[None], scene_to_camera[None], height, width).items()
    }


def _render_views(
    model: SyntheticModel, layout: CameraLayout, height: int, width: int
) -> dict[str, np.ndarray]:
    per_trace = max(TRACE_RAYS // (height * width), 1)
    groups = [
        render_views(
            model,
            layout.intrinsics[first : first + per_trace],
            layout.scene_to_camera[first : first + per_trace],
            height,
            width,
        )
        for first in range(0, len(layout.view_ids), per_trace)
    ]
    return {key: torch.cat([group[key] for group in groups]).numpy() for key in groups[0]}
