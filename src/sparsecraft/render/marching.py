"""Ray-box intersection and ray marching into the packed sample layout (see ``rays.py``).

Foreground: constant steps through the scene cube [-R, R]^3, skipping samples whose midpoint lies in
an empty cell of an occupancy grid (nerfacc 0.3 ``ray_marching`` with ``cone_angle = 0``,
``alpha_thre = 0``). Background: a fixed number of samples per ray, uniform in inverse depth.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch

from sparsecraft.errors import ConfigError
from sparsecraft.render.rays import RaySamples
from sparsecraft.render.rng import random_uniform

if TYPE_CHECKING:
    from sparsecraft.render.occupancy import OccupancyGrid

# Candidate samples built at once; bounds the transient memory of marching (about 60 bytes each).
DEFAULT_CHUNK_SAMPLES = 1 << 22


def ray_aabb_intersect(
    origins: torch.Tensor, directions: torch.Tensor, radius: float, near_min: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Entry and exit distances of rays through the cube [-radius, radius]^3 (slab method).

    origins, directions: (R, 3). Returns t_near (R,) clamped to >= near_min, t_far (R,) and hit (R,) bool,
    true where the ray overlaps the cube over a segment of positive length beyond near_min. Missed rays,
    and degenerate ones (zero or non-finite direction or origin), get hit False and t_far = t_near, so
    marching gives them no sample.
    """
    tiny = 1e-12
    # An axis-parallel ray has an unbounded slab on that axis; a tiny signed component keeps it finite
    # and avoids the 0 * inf = NaN of a ray starting exactly on a face.
    sign = torch.where(directions < 0, -1.0, 1.0).to(directions.dtype)
    safe_directions = torch.where(directions.abs() < tiny, sign * tiny, directions)
    inverse = 1.0 / safe_directions
    t_low_face = (-radius - origins) * inverse
    t_high_face = (radius - origins) * inverse
    t_entry = torch.minimum(t_low_face, t_high_face).amax(dim=-1)
    t_exit = torch.maximum(t_low_face, t_high_face).amin(dim=-1)
    t_near = t_entry.clamp(min=near_min)
    finite = torch.isfinite(directions).all(dim=-1) & torch.isfinite(origins).all(dim=-1)
    valid = finite & (directions.norm(dim=-1) > 1e-8)
    hit = (t_exit > t_near) & valid
    t_near = torch.where(valid, t_near, torch.full_like(t_near, near_min))
    t_far = torch.where(hit, t_exit, t_near)
    return t_near, t_far, hit


def march_rays(
    origins: torch.Tensor,
    directions: torch.Tensor,
    t_near: torch.Tensor,
    t_far: torch.Tensor,
    step_size: float,
    occupancy_grid: OccupancyGrid | None = None,
    stratified: bool = False,
    generator: torch.Generator | None = None,
    max_samples_per_ray: int | None = None,
    chunk_samples: int = DEFAULT_CHUNK_SAMPLES,
    group_lookups: bool = False,
) -> RaySamples:
    """Constant-step samples [t_near + o + i*step, t_near + o + (i+1)*step] inside [t_near, t_far].

    origins, directions: (R, 3); t_near, t_far: (R,). The offset o is 0, or one U[0, step) draw per ray
    when ``stratified``. Only whole steps that end by t_far are taken (t_ends are clamped to t_far
    against round-off). With a grid, a sample is kept only if its midpoint lies in an occupied cell.
    ``max_samples_per_ray`` caps the candidate steps of a ray (the nearest are kept). Candidates are
    built for groups of rays of about ``chunk_samples`` samples, so memory scales with the kept samples,
    not with R * max_steps. ``group_lookups``: look the grid up once per group of steps spanning at
    most two cells (its dilation by a cell), then only the steps of the groups kept, which gives the
    same samples with far fewer lookups where the grid is sparse (evaluation renders: 23.8 -> 10.0 s
    a view of the official network with the changes that came with it), at the cost of host syncs
    on CUDA. Returns RaySamples sorted by ray.
    """
    if step_size <= 0:
        raise ConfigError(f"render step size must be > 0, got {step_size}")
    n_rays = origins.shape[0]
    device, dtype = origins.device, origins.dtype
    if stratified:
        offsets = random_uniform((n_rays,), device, dtype, generator) * step_size
    else:
        offsets = torch.zeros(n_rays, device=device, dtype=dtype)
    t_first = t_near + offsets
    steps_that_fit = torch.nan_to_num((t_far - t_first) / step_size, nan=0.0, posinf=0.0, neginf=0.0)
    counts = torch.floor(steps_that_fit).clamp(min=0).to(torch.long)
    if max_samples_per_ray is not None:
        counts = counts.clamp(max=max_samples_per_ray)
    if n_rays == 0:
        return RaySamples.empty(0, device, dtype)
    cumulative = counts.cumsum(0)
    # The one host sync marching needs (on CUDA): the candidate count sizes every tensor below.
    total = int(cumulative[-1])
    if total == 0:
        return RaySamples.empty(n_rays, device, dtype)

    # Ray groups of about chunk_samples candidates each: rays are never split, so order is preserved.
    n_chunks = math.ceil(total / chunk_samples)
    if n_chunks == 1:  # a training batch: no further sync for the group bounds
        bounds, cumulative_host = [0, n_rays], [0, total]
    else:
        thresholds = torch.arange(1, n_chunks, device=device, dtype=torch.long) * chunk_samples
        inner_bounds = torch.searchsorted(cumulative, thresholds, right=True).tolist()
        bounds = sorted({0, n_rays, *inner_bounds})
        cumulative_host = [0, *cumulative[[b - 1 for b in bounds[1:]]].tolist()]

    # Steps per coarse segment: a coarse test of the dilated grid stands for up to that many steps.
    group = 1
    if group_lookups and occupancy_grid is not None:
        group = coarse_group_steps(occupancy_grid.cell_size, step_size, directions)
    indices_parts, starts_parts, ends_parts = [], [], []
    for chunk_id, (begin, end) in enumerate(zip(bounds[:-1], bounds[1:])):
        n_candidates = cumulative_host[chunk_id + 1] - cumulative_host[chunk_id]
        if n_candidates == 0:
            continue
        chunk_rays = torch.arange(begin, end, device=device)
        if group > 1:
            ray_ids, step_index = steps_in_occupied_groups(
                origins, directions, t_first, counts, chunk_rays, step_size, group, occupancy_grid
            )
        else:
            ray_ids, step_index = ray_steps(chunk_rays, counts[begin:end], n_candidates)
        step_index = step_index.to(dtype)
        t_starts = t_first[ray_ids] + step_index * step_size
        t_ends = torch.minimum(t_starts + step_size, t_far[ray_ids])
        if occupancy_grid is not None:
            midpoints = 0.5 * (t_starts + t_ends)
            points = origins[ray_ids] + directions[ray_ids] * midpoints[:, None]
            # One nonzero (a host sync on CUDA) serves the three gathers; three boolean masks sync thrice.
            kept = torch.nonzero(occupancy_grid.query(points)).squeeze(1)
            ray_ids, t_starts, t_ends = ray_ids[kept], t_starts[kept], t_ends[kept]
        indices_parts.append(ray_ids)
        starts_parts.append(t_starts)
        ends_parts.append(t_ends)
    if not indices_parts:
        return RaySamples.empty(n_rays, device, dtype)
    return RaySamples(
        ray_indices=torch.cat(indices_parts),
        t_starts=torch.cat(starts_parts),
        t_ends=torch.cat(ends_parts),
        n_rays=n_rays,
    )


def ray_steps(
    rays: torch.Tensor, counts: torch.Tensor, total: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Every (ray, step) pair of rays (n,) with counts (n,) steps each, in order: ray ids (total,) and
    step indices 0..count-1 (total,). ``total`` = counts.sum(), when known (saves a host sync)."""
    ray_ids = torch.repeat_interleave(rays, counts, output_size=total)
    first_of_ray = torch.repeat_interleave(counts.cumsum(0) - counts, counts, output_size=total)
    return ray_ids, torch.arange(ray_ids.shape[0], device=rays.device) - first_of_ray


def coarse_group_steps(cell_size: float, step_size: float, directions: torch.Tensor) -> int:
    """The most steps K whose span, K * step * |direction|, is at most two cells: every point of such a
    span lies within one cell per axis of its midpoint, so the midpoint's cell or one of its 26
    neighbours holds each of the span's samples."""
    if directions.numel() == 0:
        return 1
    longest = float(directions.norm(dim=-1).max())
    if not math.isfinite(longest) or longest <= 0:
        return 1
    return max(1, int(2.0 * cell_size * (1.0 - 1e-6) / (step_size * longest)))


def steps_in_occupied_groups(
    origins: torch.Tensor,
    directions: torch.Tensor,
    t_first: torch.Tensor,
    counts: torch.Tensor,
    rays: torch.Tensor,
    step_size: float,
    group: int,
    occupancy_grid: OccupancyGrid,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The (ray, step) pairs of ``rays`` (n,) that lie in groups of ``group`` consecutive steps whose
    midpoint is in an occupied cell of the grid dilated by one cell: a superset of the steps whose own
    midpoint is occupied (``coarse_group_steps`` gives the group size), found with one grid lookup per
    group instead of per step. Same layout as ``ray_steps``."""
    ray_counts = counts[rays]
    group_counts = torch.div(ray_counts + group - 1, group, rounding_mode="floor")
    group_ray, group_index = ray_steps(rays, group_counts)
    first_step = group_index * group
    middle = t_first[group_ray] + (first_step.to(t_first.dtype) + 0.5 * group) * step_size
    near_occupied = occupancy_grid.query_dilated(origins[group_ray] + directions[group_ray] * middle[:, None])
    kept = torch.nonzero(near_occupied).squeeze(1)
    group_ray, first_step = group_ray[kept], first_step[kept]
    steps_per_group = torch.minimum(counts[group_ray] - first_step, torch.full_like(first_step, group))
    ray_ids, within = ray_steps(group_ray, steps_per_group)
    return ray_ids, torch.repeat_interleave(first_step, steps_per_group) + within


def march_background(
    origins: torch.Tensor,
    directions: torch.Tensor,
    t_start: torch.Tensor,
    far: float,
    num_samples: int,
    stratified: bool = False,
    generator: torch.Generator | None = None,
) -> RaySamples:
    """``num_samples`` contiguous segments per ray from t_start to ``far``, uniform in disparity 1/t.

    origins, directions: (R, 3) (the spacing depends on neither; they fix R, device and dtype and keep the
    call alike to ``march_rays``); t_start: (R,) > 0, clamped to [1e-6, far]. Returns RaySamples with
    R * num_samples samples. The segment edges are e_k = 1/t_start + (1/far - 1/t_start) * k/N.
    With ``stratified`` each interior edge moves to (k - 1/2 + u_k)/N, u_k ~ U[0, 1): edges stay strictly
    ordered, the segments still tile [t_start, far] and every point can be a midpoint.

    Why disparity instead of the official nerfacc marching (step 0.01 growing with
    cone_angle = 10^(log10(far)/N) - 1, plus a background occupancy grid): both place about N samples
    with spacing growing with distance (geometric vs. 1/t), but disparity spacing needs no grid, gives
    exactly N samples per ray (a fixed cost) and reaches ``far`` whatever the start.
    """
    if not (math.isfinite(far) and far > 0):
        raise ConfigError(f"background far plane must be finite and > 0 (background_far), got {far}")
    if num_samples < 1:
        raise ConfigError(f"background samples per ray must be >= 1, got {num_samples}")
    n_rays = origins.shape[0]
    device, dtype = origins.device, origins.dtype
    t_start = t_start.to(dtype).clamp(min=1e-6, max=far)
    fractions = torch.arange(num_samples + 1, device=device, dtype=dtype) / num_samples
    fractions = fractions.expand(n_rays, num_samples + 1)
    if stratified and num_samples > 1:
        jitter = random_uniform((n_rays, num_samples - 1), device, dtype, generator) - 0.5
        interior = fractions[:, 1:-1] + jitter / num_samples
        fractions = torch.cat([fractions[:, :1], interior, fractions[:, -1:]], dim=1)
    disparity_near = 1.0 / t_start
    disparity = disparity_near[:, None] + (1.0 / far - disparity_near[:, None]) * fractions
    edges = 1.0 / disparity
    return RaySamples(
        ray_indices=torch.arange(n_rays, device=device).repeat_interleave(num_samples),
        t_starts=edges[:, :-1].reshape(-1),
        t_ends=edges[:, 1:].reshape(-1),
        n_rays=n_rays,
    )
