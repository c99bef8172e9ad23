"""Volume rendering: occupancy grid and ray marching, opacity models, volume compositing.

Knows nothing of datasets or Lightning; neural fields come in as plain callables (see ``renderer``).
"""

from __future__ import annotations

from sparsecraft.render.composite import (
    accumulate_along_rays,
    composite_depth,
    transmittance_weights,
)
from sparsecraft.render.marching import march_background, march_rays, ray_aabb_intersect
from sparsecraft.render.occupancy import OccupancyGrid, is_warmup, sdf_occupancy, should_update
from sparsecraft.render.opacity import (
    OPACITY_MODELS,
    cos_anneal_ratio,
    density_alpha,
    hfneus_alpha,
    neus_alpha,
    opacity_alpha,
)
from sparsecraft.render.rays import RayBundle, RaySamples
from sparsecraft.render.renderer import next_train_ray_count, render_rays, render_rays_chunked

__all__ = [
    "OPACITY_MODELS",
    "OccupancyGrid",
    "RayBundle",
    "RaySamples",
    "accumulate_along_rays",
    "composite_depth",
    "cos_anneal_ratio",
    "density_alpha",
    "hfneus_alpha",
    "is_warmup",
    "march_background",
    "march_rays",
    "neus_alpha",
    "next_train_ray_count",
    "opacity_alpha",
    "ray_aabb_intersect",
    "render_rays",
    "render_rays_chunked",
    "sdf_occupancy",
    "should_update",
    "transmittance_weights",
]
