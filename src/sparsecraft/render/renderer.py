"""The forward model: rays -> samples -> fields -> opacity -> composited pixels.

Fields are plain callables, so this module knows nothing of networks, datasets or Lightning:

- ``sdf_fn(points (P, 3)) -> (sdf (P,), gradient (P, 3), feature (P, F))``
- ``color_fn(feature (P, F), directions (P, 3), normals (P, 3)) -> {"rgb": (P, 3), ...}``; any extra
  per-sample entries are passed through ("specular_logit" as ``sample_specular``, others as
  ``sample_<key>``)
- ``background_fn(points (P, 3), directions (P, 3)) -> (density (P,), rgb (P, 3))``

Compositing follows method.md section 1.4: C_bg = sum w_bg c_bg + bg_color (1 - O_bg) and
C = C_fg + C_bg (1 - O_fg).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F

from sparsecraft.render.composite import (
    accumulate_along_rays,
    composite_depth,
    segment_starts,
    transmittance_weights,
)
from sparsecraft.render.marching import march_background, march_rays, ray_aabb_intersect
from sparsecraft.render.occupancy import OccupancyGrid
from sparsecraft.render.opacity import OpacityModel, density_alpha, get_opacity_model
from sparsecraft.render.rays import RayBundle, RaySamples

SdfFn = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor, torch.Tensor]]
ColorFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], dict[str, torch.Tensor]]
BackgroundFn = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]

# Per-ray outputs, which render_rays_chunked concatenates (it drops the per-sample ones).
PER_RAY_FIELDS = (
    "rgb",
    "opacity",
    "depth",
    "normal",
    "rgb_foreground",
    "rgb_background",
    "opacity_background",
)


@dataclass
class RayRender:
    """What ``render_rays`` gives for R rays and the S foreground samples it shaded.

    Per ray: rgb (R, 3), foreground opacity (R,), depth (R,) = sum w t_mid, normal (R, 3) (re-normalised),
    rgb_foreground (R, 3) = sum w c, rgb_background (R, 3) = C_bg, opacity_background (R,). Counts:
    num_samples_foreground, num_samples_background. Per foreground sample (empty after early
    termination or chunking): ray_indices (S,), sample_gradients (S, 3) raw SDF gradients, sample_sdf,
    sample_weights, sample_alpha (S,), and sample_colours, the colour function's other outputs by name
    (e.g. "specular_logit" (S, 1)). extra_geometry: ``sdf_fn`` of the ``extra_points`` given to
    ``render_rays`` (sdf (E,), gradient (E, 3), feature (E, F)), else None.
    """

    rgb: torch.Tensor
    opacity: torch.Tensor
    depth: torch.Tensor
    normal: torch.Tensor
    rgb_foreground: torch.Tensor
    rgb_background: torch.Tensor
    opacity_background: torch.Tensor
    num_samples_foreground: int
    num_samples_background: int
    ray_indices: torch.Tensor
    sample_gradients: torch.Tensor
    sample_sdf: torch.Tensor
    sample_weights: torch.Tensor
    sample_alpha: torch.Tensor
    sample_colours: dict[str, torch.Tensor] = field(default_factory=dict)
    extra_geometry: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None

    @property
    def num_samples(self) -> int:
        """Foreground and background samples: what the adaptive ray count aims at."""
        return self.num_samples_foreground + self.num_samples_background


def render_rays(
    origins: torch.Tensor,
    directions: torch.Tensor,
    sdf_fn: SdfFn,
    color_fn: ColorFn,
    inv_s: torch.Tensor | float,
    *,
    radius: float,
    step_size: float,
    occupancy_grid: OccupancyGrid | None = None,
    opacity_model: str = "neus",
    cos_anneal_ratio: float = 1.0,
    stratified: bool = False,
    background_fn: BackgroundFn | None = None,
    background_samples: int = 64,
    background_far: float = 10.0,
    background_near: float = 0.1,
    background_color: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    max_samples_per_ray: int | None = None,
    termination_threshold: float | None = None,
    wave_steps: int = 64,
    max_shaded_samples: int | None = None,
    extra_points: torch.Tensor | None = None,
) -> RayRender:
    """Render R rays through the SDF foreground in [-radius, radius]^3 and an optional background.

    origins, directions: (R, 3), directions of unit length; inv_s: scalar sharpness; background_color:
    (3,) fill behind everything (default black). The background model starts at the cube exit, or at
    ``background_near`` for rays that miss the cube, and ends at ``background_far``.

    ``termination_threshold`` (evaluation, no autograd): shade the foreground in waves of
    ``wave_steps`` samples per ray and stop a ray once its transmittance is below the threshold, so the
    samples behind a surface are never evaluated. A pixel then differs from the full render by at most
    the threshold (times its colour); the per-sample outputs are left out and num_samples_foreground
    counts the samples evaluated. 0 terminates no ray early (the full render, shaded in waves). With a
    threshold the background is marched only behind rays whose foreground transmittance is above it
    (the others: rgb_background is the fill, opacity_background 0), so a pixel differs from the full
    render by at most twice the threshold.
    ``max_shaded_samples`` (with a threshold): the most samples one call of the fields gets, which
    bounds the evaluation's memory whatever the rays' sample counts.

    ``extra_points`` (E, 3) (training): points whose geometry the losses need besides the samples'
    (eikonal, Taylor). They go through ``sdf_fn`` in the samples' call, because every call pays a
    zeroed hash-table gradient and its accumulation in the backward pass: one call instead of three
    made a demo step 45 ms instead of 49 (interleaved in one process). Their outputs are
    ``RayRender.extra_geometry``.
    """
    if extra_points is not None and termination_threshold is not None:
        raise ValueError("extra_points are for training renders; early termination is for evaluation")
    n_rays = origins.shape[0]
    device, dtype = origins.device, origins.dtype
    # get_opacity_model fails on a bad name before any work.
    shader = SurfaceShader(sdf_fn, color_fn, get_opacity_model(opacity_model), inv_s, cos_anneal_ratio)
    bundle = RayBundle(origins, directions)
    t_near, t_far, hit = ray_aabb_intersect(origins, directions, radius)
    samples = march_rays(
        origins,
        directions,
        t_near,
        t_far,
        step_size,
        occupancy_grid=occupancy_grid,
        stratified=stratified,
        generator=generator,
        max_samples_per_ray=max_samples_per_ray,
        # Evaluation only: grouping adds host syncs, and a training batch's march costs little.
        group_lookups=termination_threshold is not None,
    )
    n_fg = len(samples)
    ray_indices = samples.ray_indices
    sample_colours: dict[str, torch.Tensor] = {}
    extra_geometry = None
    if n_fg > 0 and termination_threshold is not None:
        shaded = shade_in_waves(
            samples, bundle, shader, termination_threshold, wave_steps, max_shaded_samples
        )
        rgb_foreground, opacity, depth, normal, n_fg = shaded
        sdf = gradients = alpha = weights = None
        ray_indices = samples.ray_indices.new_zeros(0)
    elif n_fg > 0:
        shaded = shade_samples(samples, bundle, shader, extra_points=extra_points)
        extra_geometry = shaded.extra_geometry
        sdf, gradients, alpha, weights = shaded.sdf, shaded.gradients, shaded.alpha, shaded.weights
        rgb_foreground, opacity, depth = shaded.rgb, shaded.opacity, shaded.depth
        normal = F.normalize(shaded.normal_sum, dim=-1, eps=1e-12)
        sample_colours = {key: value for key, value in shaded.colours.items() if key != "rgb"}
    else:
        # No sample anywhere (all rays missed or the grid is empty): the fields are not called.
        sdf = gradients = alpha = weights = None
        rgb_foreground = torch.zeros((n_rays, 3), device=device, dtype=dtype)
        opacity = torch.zeros(n_rays, device=device, dtype=dtype)
        depth = torch.zeros(n_rays, device=device, dtype=dtype)
        normal = torch.zeros((n_rays, 3), device=device, dtype=dtype)
        if extra_points is not None:
            extra_geometry = sdf_fn(extra_points)
    fill = (
        torch.zeros(3, device=device, dtype=dtype)
        if background_color is None
        else background_color.to(device=device, dtype=dtype)
    )
    n_bg = 0
    if background_fn is not None and n_rays > 0:
        t_start = torch.where(hit, t_far, torch.full_like(t_far, background_near))
        # Evaluation: behind a foreground whose transmittance is below the threshold the background
        # changes the pixel by less than the threshold, as a terminated ray's dropped samples do.
        seen = None if termination_threshold is None else (1.0 - opacity) > termination_threshold
        rgb_background, opacity_background, n_bg = render_background(
            bundle,
            t_start,
            background_fn,
            fill,
            background_samples,
            background_far,
            stratified,
            generator,
            rays=seen,
            max_samples=None if termination_threshold is None else max_shaded_samples,
        )
    else:
        opacity_background = torch.zeros(n_rays, device=device, dtype=dtype)
        rgb_background = fill.expand(n_rays, 3)

    return RayRender(
        rgb=rgb_foreground + rgb_background * (1.0 - opacity[:, None]),
        opacity=opacity,
        depth=depth,
        normal=normal,
        rgb_foreground=rgb_foreground,
        rgb_background=rgb_background,
        opacity_background=opacity_background,
        num_samples_foreground=n_fg,
        num_samples_background=n_bg,
        ray_indices=ray_indices,
        sample_gradients=gradients if gradients is not None else origins.new_zeros((0, 3)),
        sample_sdf=sdf if sdf is not None else origins.new_zeros(0),
        sample_weights=weights if weights is not None else origins.new_zeros(0),
        sample_alpha=alpha if alpha is not None else origins.new_zeros(0),
        sample_colours=sample_colours,
        extra_geometry=extra_geometry,
    )


def render_background(
    bundle: RayBundle,
    t_start: torch.Tensor,
    background_fn: BackgroundFn,
    fill: torch.Tensor,
    num_samples: int,
    far: float,
    stratified: bool,
    generator: torch.Generator | None,
    rays: torch.Tensor | None = None,
    max_samples: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """C_bg = sum w_bg c_bg + fill (1 - O_bg) of R rays whose background starts at t_start (R,).

    rays: (R,) bool, the rays to march (None: all); the others get the fill and O_bg = 0 without a
    field call. max_samples: the most samples one call of ``background_fn`` gets (None: all at once).
    Returns rgb (R, 3), opacity (R,) and the number of samples shaded.
    """
    n_rays = t_start.shape[0]
    if rays is not None:
        selected = torch.nonzero(rays).squeeze(1)
        part = RayBundle(bundle.origins[selected], bundle.directions[selected])
        rgb_part, opacity_part, n_samples = render_background(
            part, t_start[selected], background_fn, fill, num_samples, far, stratified, generator,
            max_samples=max_samples,
        )  # fmt: skip
        rgb = fill.expand(n_rays, 3).clone()
        rgb[selected] = rgb_part
        opacity = t_start.new_zeros(n_rays)
        opacity[selected] = opacity_part
        return rgb, opacity, n_samples
    if n_rays == 0:
        return fill.expand(0, 3), t_start.new_zeros(0), 0
    samples = march_background(
        bundle.origins, bundle.directions, t_start, far, num_samples, stratified, generator
    )
    positions, directions = samples.positions(bundle), samples.directions(bundle)
    if max_samples is None or len(samples) <= max_samples:
        density, sample_rgb = background_fn(positions, directions)
    else:
        parts = [
            background_fn(positions[begin : begin + max_samples], directions[begin : begin + max_samples])
            for begin in range(0, len(samples), max_samples)
        ]
        density = torch.cat([part[0].reshape(-1) for part in parts])
        sample_rgb = torch.cat([part[1] for part in parts])
    alpha = density_alpha(density.reshape(-1), samples.deltas)
    weights, _ = transmittance_weights(alpha, samples.ray_indices, n_rays)
    opacity = accumulate_along_rays(weights, None, samples.ray_indices, n_rays)[:, 0]
    rgb = accumulate_along_rays(weights, sample_rgb, samples.ray_indices, n_rays)
    return rgb + fill * (1.0 - opacity[:, None]), opacity, len(samples)


@dataclass(frozen=True)
class SurfaceShader:
    """What turns foreground samples into colour: the SDF and colour fields, the opacity model, and the
    opacity's sharpness ``inv_s`` and cos-anneal ratio."""

    sdf_fn: SdfFn
    color_fn: ColorFn
    alpha_fn: OpacityModel
    inv_s: torch.Tensor | float
    cos_anneal_ratio: float


@dataclass
class ShadedSamples:
    """Per sample (S,): sdf, gradients (S, 3), alpha, weights, colours (the colour function's dict);
    per ray: rgb (R, 3), opacity (R,), depth (R,), normal_sum (R, 3) = sum w n (not normalised);
    extra_geometry: ``sdf_fn`` of the extra points (E,) / (E, 3) / (E, F), or None."""

    sdf: torch.Tensor
    gradients: torch.Tensor
    alpha: torch.Tensor
    weights: torch.Tensor
    colours: dict[str, torch.Tensor]
    rgb: torch.Tensor
    opacity: torch.Tensor
    depth: torch.Tensor
    normal_sum: torch.Tensor
    extra_geometry: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None


def shade_samples(
    samples: RaySamples,
    bundle: RayBundle,
    shader: SurfaceShader,
    carried: torch.Tensor | None = None,
    extra_points: torch.Tensor | None = None,
) -> ShadedSamples:
    """Fields, opacity and compositing of packed samples (sorted by ray, a ray's samples in order).

    carried: (R,) transmittance in front of each ray's first sample here (None: 1), so that a ray can
    be composited in consecutive parts. extra_points: (E, 3) evaluated by ``sdf_fn`` in the same call.
    """
    n_rays, rays = samples.n_rays, samples.ray_indices
    directions = samples.directions(bundle)
    positions = samples.positions(bundle)
    extra_geometry = None
    if extra_points is None:
        sdf, gradients, features = shader.sdf_fn(positions)
    else:
        n_samples = positions.shape[0]
        sdf_all, gradients_all, features_all = shader.sdf_fn(torch.cat([positions, extra_points]))
        sdf, gradients, features = sdf_all[:n_samples], gradients_all[:n_samples], features_all[:n_samples]
        extra_geometry = (sdf_all[n_samples:], gradients_all[n_samples:], features_all[n_samples:])
    sdf = sdf.reshape(-1)
    normals = F.normalize(gradients, dim=-1, eps=1e-12)
    cos = (directions * normals).sum(dim=-1)
    alpha = shader.alpha_fn(sdf, cos, samples.deltas, shader.inv_s, shader.cos_anneal_ratio)
    weights, _ = transmittance_weights(alpha, rays, n_rays)
    if carried is not None:
        weights = weights * carried[rays]
    colours = shader.color_fn(features, directions, normals)
    return ShadedSamples(
        sdf=sdf,
        gradients=gradients,
        alpha=alpha,
        weights=weights,
        colours=colours,
        rgb=accumulate_along_rays(weights, colours["rgb"], rays, n_rays),
        opacity=accumulate_along_rays(weights, None, rays, n_rays)[:, 0],
        depth=composite_depth(weights, samples.midpoints, rays, n_rays),
        normal_sum=accumulate_along_rays(weights, normals, rays, n_rays),
        extra_geometry=extra_geometry,
    )


@torch.no_grad()
def shade_in_waves(
    samples: RaySamples,
    bundle: RayBundle,
    shader: SurfaceShader,
    threshold: float,
    wave_steps: int,
    max_samples: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """Foreground compositing with early ray termination; the evaluation counterpart of render_rays.

    Wave k shades samples [k * wave_steps, (k + 1) * wave_steps) of every ray whose transmittance
    before the wave is still above ``threshold``; each wave's weights are its own segmented
    transmittance times the carried one, which equals the full product. A wave of more than
    ``max_samples`` samples is shaded in consecutive parts of at most that many, each carrying the
    transmittance of the parts before it (a ray's samples are contiguous and in order, so a ray split
    between two parts composites exactly as in one). Returns rgb (R, 3), opacity (R,), depth (R,),
    normal (R, 3) and the number of samples shaded.
    """
    if wave_steps < 1:
        raise ValueError(f"wave_steps must be >= 1, got {wave_steps}")
    if max_samples is not None and max_samples < 1:
        raise ValueError(f"max_samples must be >= 1, got {max_samples}")
    n_rays = samples.n_rays
    ray_indices = samples.ray_indices
    rank = torch.arange(len(samples), device=ray_indices.device) - segment_starts(ray_indices, n_rays)
    dtype = samples.t_starts.dtype
    carried = torch.ones(n_rays, device=ray_indices.device, dtype=dtype)
    rgb = torch.zeros((n_rays, 3), device=ray_indices.device, dtype=dtype)
    opacity = torch.zeros(n_rays, device=ray_indices.device, dtype=dtype)
    depth = torch.zeros(n_rays, device=ray_indices.device, dtype=dtype)
    normal_sum = torch.zeros((n_rays, 3), device=ray_indices.device, dtype=dtype)
    shaded = 0
    wave_of_sample = torch.div(rank, wave_steps, rounding_mode="floor")
    # The samples grouped by wave, each wave's in their packed order (the sort is stable): a wave then
    # reads its own samples only. Filtering all of the chunk's samples once per wave made the official
    # network's view of a trained DTU scene about 10% slower.
    by_wave = torch.argsort(wave_of_sample, stable=True)
    for wave_samples in torch.split(by_wave, torch.bincount(wave_of_sample).tolist()):
        alive = carried > threshold
        selected = wave_samples[alive[ray_indices[wave_samples]]]
        if selected.numel() == 0:
            if not bool(alive.any()):
                break
            continue
        shaded += selected.numel()
        part_size = selected.numel() if max_samples is None else max_samples
        for part_indices in torch.split(selected, part_size):
            part_samples = RaySamples(
                ray_indices[part_indices],
                samples.t_starts[part_indices],
                samples.t_ends[part_indices],
                n_rays,
            )
            part = shade_samples(part_samples, bundle, shader, carried)
            rgb += part.rgb
            opacity += part.opacity
            depth += part.depth
            normal_sum += part.normal_sum
            # The part's total transmittance per ray; an opaque sample (alpha = 1) stops its ray exactly.
            clear = torch.ones(n_rays, device=ray_indices.device, dtype=dtype).scatter_reduce_(
                0, part_samples.ray_indices, (1.0 - part.alpha).to(dtype), reduce="prod"
            )
            carried = carried * clear
    normal = F.normalize(normal_sum, dim=-1, eps=1e-12)
    return rgb, opacity, depth, normal, shaded


@torch.no_grad()
def render_rays_chunked(
    origins: torch.Tensor,
    directions: torch.Tensor,
    sdf_fn: SdfFn,
    color_fn: ColorFn,
    inv_s: torch.Tensor | float,
    *,
    chunk: int = 2048,
    between_chunks: Callable[[], None] | None = None,
    **render_kwargs: Any,
) -> RayRender:
    """``render_rays`` over chunks of ``chunk`` rays without autograd, for evaluation. ``between_chunks``
    is called before each chunk (it may raise to stop a long render, e.g. on SIGTERM).

    The per-ray outputs are concatenated and the sample counts summed; the per-sample ones are left
    empty. An ``sdf_fn`` that differentiates with autograd must re-enable grad itself.
    """
    if chunk < 1:
        raise ValueError(f"ray chunk must be >= 1, got {chunk}")
    parts: list[RayRender] = []
    for begin in range(0, origins.shape[0], chunk):
        if between_chunks is not None:
            between_chunks()
        parts.append(
            render_rays(
                origins[begin : begin + chunk],
                directions[begin : begin + chunk],
                sdf_fn,
                color_fn,
                inv_s,
                **render_kwargs,
            )
        )
    if not parts:
        parts.append(render_rays(origins, directions, sdf_fn, color_fn, inv_s, **render_kwargs))
    empty = origins.new_zeros(0)
    return RayRender(
        **{name: torch.cat([getattr(part, name) for part in parts]) for name in PER_RAY_FIELDS},
        num_samples_foreground=sum(part.num_samples_foreground for part in parts),
        num_samples_background=sum(part.num_samples_background for part in parts),
        ray_indices=empty.long(),
        sample_gradients=origins.new_zeros((0, 3)),
        sample_sdf=empty,
        sample_weights=empty,
        sample_alpha=empty,
    )


def next_train_ray_count(n_rays: int, n_samples: int, target_samples: int, max_rays: int) -> int:
    """Adaptive rays per batch (method.md section 2), at least 1.

    n_new = int(n * target / max(samples, 1)); n <- min(int(0.9 n + 0.1 n_new), max_rays).
    """
    n_new = int(n_rays * target_samples / max(n_samples, 1))
    return max(1, min(int(0.9 * n_rays + 0.1 * n_new), max_rays))
