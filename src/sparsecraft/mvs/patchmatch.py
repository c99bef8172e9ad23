"""PatchMatch stereo in torch (CPU or GPU): a slanted plane per pixel, found by random search and propagation.

Every reference pixel carries a plane hypothesis, an inverse depth and a unit normal in camera coordinates.
Hypotheses start random (depths uniform in inverse depth over the ray's crossing of the bounding sphere,
normals within ``max_tilt_deg`` of facing the camera). Red-black sweeps then visit the pixels of one
checkerboard colour at a time, so the other colour's planes stay fixed: each pixel tries the planes of eight
neighbours of the other colour (extended to its own ray) and random perturbations of its own, and keeps the
one whose bilateral-weighted ZNCC over a slanted window is highest. A plane's score is the mean ZNCC over
its best ``top_k`` sources, a per-pixel view selection: a source that is occluded there, or sees the
surface at a grazing angle, does not vote. The search runs coarse to fine on an image pyramid, each
level's planes seeding the next. Then photometric and texture filtering, and the multi-view-consistent
fusion of ``sparsecraft.mvs.fusion`` rejects what the views do not agree on.

Compared with the fronto-parallel sweep of ``planesweep``: a sweep scores every pixel against hundreds of
depth planes, and on wide baselines (25-65 degrees between views) its best-of-hundreds winner on weak
texture is often a wrong depth; here a correct plane found anywhere in a smooth region spreads to its
neighbours, and windows follow the surface's slant from the start.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F

from sparsecraft.errors import MVSError
from sparsecraft.mvs import dense
from sparsecraft.progress import report
from sparsecraft.scene.cameras import invert_rigid, pixel_grid
from sparsecraft.threads import cpu_threads

if TYPE_CHECKING:
    from sparsecraft.scene.scene import Scene

# (row, column) offsets of the neighbours whose planes a pixel tries: odd offsets, so all are of the other
# checkerboard colour; near ones spread a plane smoothly, far ones jump over small bad patches.
NEIGHBOUR_OFFSETS = ((0, -1), (0, 1), (-1, 0), (1, 0), (0, -5), (0, 5), (-5, 0), (5, 0))


@dataclass
class PatchMatchConfig(dense.DenseStereoConfig):
    """Settings of the ``patchmatch`` backend, beyond those of DenseStereoConfig (all fields but
    cache_dir, min_points, device, chunk and num_threads, which do not change the cloud, key the cache).

    num_sources: other views matched against each reference (the nearest by viewing angle).
    top_k (DenseStereoConfig): at most half of the sources, rounded up, so a pixel that only one source sees
        is still scored.
    window (DenseStereoConfig) / dilation: side and sample spacing of the square matching window, in pixels
        of each pyramid level.
    coarse_max_size: the pyramid halves the images until their longer side is at most this.
    iterations: red-black sweeps at the coarsest level; fine_iterations: at each finer level.
    geometric_iterations: sweeps at full size after every view has a depth map, each source's ZNCC
        lowered by ``geometric_weight`` per pixel of forward-backward reprojection error against that
        source's depth map (capped at ``geometric_max_px``), as in ACMM's geometric consistency: where the
        photometric score is ambiguous (weak texture), the views' agreement decides.
    max_tilt_deg: random normals lie within this angle of facing the camera.
    seed: random hypotheses are drawn from this seed (the cloud is reproducible).
    min_ncc: final scores below this are rejected (textureless pixels are never estimated).
    chunk: pixels scored per batch.
    """

    backend: str = "patchmatch"
    num_sources: int = 4
    dilation: int = 1
    coarse_max_size: int = 200
    iterations: int = 6
    fine_iterations: int = 2
    geometric_iterations: int = 2
    geometric_weight: float = 0.2
    geometric_max_px: float = 3.0
    max_tilt_deg: float = 75.0
    seed: int = 0
    min_ncc: float = 0.35
    chunk: int = 4096


@dataclass
class PlaneMaps:
    """Per-pixel planes of one view at one pyramid level: inverse z-depth (H, W), unit normal (H, W, 3) in
    camera coordinates facing the camera, score (H, W) the aggregated ZNCC (-1 where not estimated)."""

    inverse: torch.Tensor
    normal: torch.Tensor
    score: torch.Tensor


@dataclass
class _Level:
    """One view's matching problem at one pyramid level (everything the scoring needs)."""

    reference: torch.Tensor  # (H, W) gray
    sources: torch.Tensor  # (S, H, W) gray
    rays: torch.Tensor  # (H, W, 3) camera rays with z = 1
    inverse_k: torch.Tensor  # (3, 3)
    warp: torch.Tensor  # (S, 3, 3) K_s R
    src_offsets: torch.Tensor  # (S, 3) K_s t
    inverse_low: torch.Tensor  # (H, W) 1 / far
    inverse_high: torch.Tensor  # (H, W) 1 / near
    candidate: torch.Tensor  # (H, W) bool, pixels to estimate
    geometry: _SourceDepths | None = None  # set for the geometric-consistency sweeps


@dataclass
class _SourceDepths:
    """The sources' current depth maps, for the forward-backward reprojection error of a hypothesis."""

    depth: torch.Tensor  # (S, H, W), 0 where a source has no estimate
    intrinsics: torch.Tensor  # (S, 3, 3)
    inverse_intrinsics: torch.Tensor  # (S, 3, 3)
    rotation: torch.Tensor  # (S, 3, 3) reference to source camera
    translation: torch.Tensor  # (S, 3)
    ref_intrinsics: torch.Tensor  # (3, 3)


def random_normals(directions: torch.Tensor, max_tilt_deg: float, generator: torch.Generator) -> torch.Tensor:
    """Unit normals facing the camera, tilted from -direction by an angle uniform in [0, max_tilt_deg] about
    a random axis. directions: (..., 3) unit viewing rays. Returns (..., 3)."""
    noise = torch.randn(
        directions.shape, generator=generator, device=directions.device, dtype=directions.dtype
    )
    tangent = F.normalize(noise - (noise * directions).sum(-1, keepdim=True) * directions, dim=-1)
    tilt = torch.rand(
        directions.shape[:-1], generator=generator, device=directions.device, dtype=directions.dtype
    ) * math.radians(max_tilt_deg)
    return F.normalize(-directions * tilt.cos()[..., None] + tangent * tilt.sin()[..., None], dim=-1)


def face_camera(normals: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """Normals (..., 3) reflected about the plane perpendicular to the viewing ray where they face away."""
    along = (normals * directions).sum(-1, keepdim=True)
    return torch.where(along > 0, normals - 2.0 * along * directions, normals)


def plane_inverse_depth(normals: torch.Tensor, points: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
    """Inverse z-depth at which rays (..., 3) (z = 1) meet the planes through points (..., 3) with normals
    (..., 3): n.(ray / inverse) = n.point. Non-positive where the plane is behind or parallel to the ray."""
    offset = (normals * points).sum(-1)
    facing = (normals * rays).sum(-1)
    safe = torch.where(offset.abs() < 1e-12, torch.full_like(offset, -1e-12), offset)
    return facing / safe


def score_planes(
    level: _Level,
    rows: torch.Tensor,
    cols: torch.Tensor,
    normals: torch.Tensor,
    inverse: torch.Tensor,
    cfg: PatchMatchConfig,
    offsets: torch.Tensor,
    spatial_weights: torch.Tensor,
    corners: list[int],
) -> torch.Tensor:
    """Aggregated ZNCC of K plane hypotheses at pixels (rows, cols) (P,).

    normals: (K, P, 3) camera coordinates; inverse: (K, P) inverse z-depths at the pixel centres.
    Returns (K, P): the mean of each hypothesis's best ``top_k`` source scores, -1 where it is unusable.
    """
    windows = dense.reference_windows(
        level.reference, rows, cols, offsets, spatial_weights, level.inverse_k, cfg.sigma_colour
    )
    facing = torch.einsum("kpc,pqc->kpq", normals, windows.rays)
    facing = torch.where(facing.abs() < 1e-6, torch.full_like(facing, 1e-6), facing)
    # A window ray q meets the plane through the centre's point at z = (n.centre_ray / n.ray_q) / inverse.
    depth_ratio = (normals * windows.centre_rays[None]).sum(-1, keepdim=True) / facing  # (K, P, Q)
    projected_rays = torch.einsum("sij,pqj->spqi", level.warp, windows.rays)
    ncc = dense.slanted_window_ncc(
        windows.weights, windows.weighted_ref, windows.ref_norm, level.sources, projected_rays,
        level.src_offsets, depth_ratio, inverse.clamp_min(1e-8), corners,
    )  # fmt: skip
    if level.geometry is not None:
        error = reprojection_error(level.geometry, windows.centre_rays, inverse, rows, cols)  # (S, K, P)
        ncc = ncc - cfg.geometric_weight * error.clamp_max(cfg.geometric_max_px)
    num_sources = ncc.shape[0]
    top_k = max(1, min(cfg.top_k, math.ceil(num_sources / 2)))
    if top_k < num_sources:
        ncc = ncc.topk(top_k, dim=0).values
    scores = ncc.mean(dim=0)
    usable = (
        (inverse > 0)
        & (inverse >= level.inverse_low[rows, cols])
        & (inverse <= level.inverse_high[rows, cols])
    )
    return torch.where(usable, scores, -1.0)


def reprojection_error(
    geometry: _SourceDepths,
    centre_rays: torch.Tensor,
    inverse: torch.Tensor,
    rows: torch.Tensor,
    cols: torch.Tensor,
) -> torch.Tensor:
    """Forward-backward reprojection error in reference pixels of K hypotheses at P pixels, per source:
    the hypothesis's point is projected into the source, the source's own depth there is back-projected and
    projected back into the reference. centre_rays: (P, 3) (z = 1); inverse: (K, P). Returns (S, K, P),
    infinite where the source has no estimate or the point falls outside it."""
    num_src, height, width = geometry.depth.shape
    points = centre_rays[None] / inverse.clamp_min(1e-8)[..., None]  # (K, P, 3) reference camera
    in_source = torch.einsum("sij,kpj->skpi", geometry.rotation, points) + geometry.translation[:, None, None]
    pixels = torch.einsum("sij,skpj->skpi", geometry.intrinsics, in_source)
    z = pixels[..., 2]
    col = torch.floor(pixels[..., 0] / z.clamp_min(1e-8)).long()
    row = torch.floor(pixels[..., 1] / z.clamp_min(1e-8)).long()
    inside = (z > 1e-8) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    col, row = col.clamp(0, width - 1), row.clamp(0, height - 1)
    views = torch.arange(num_src, device=rows.device)[:, None, None]
    source_depth = geometry.depth[views, row, col]  # (S, K, P)
    centres = torch.stack([col + 0.5, row + 0.5, torch.ones_like(col)], dim=-1).to(points.dtype)
    back = torch.einsum("sij,skpj->skpi", geometry.inverse_intrinsics, centres) * source_depth[..., None]
    back = torch.einsum("sji,skpj->skpi", geometry.rotation, back - geometry.translation[:, None, None])
    projected = back @ geometry.ref_intrinsics.T
    uv = projected[..., :2] / projected[..., 2:].clamp_min(1e-8)
    reference = torch.stack([cols + 0.5, rows + 0.5], dim=-1).to(points.dtype)
    error = (uv - reference).norm(dim=-1)
    return torch.where(inside & (source_depth > 0), error, torch.inf)


def neighbour_state(level: _Level, planes: PlaneMaps) -> torch.Tensor:
    """(H * W, 8) per pixel: inverse depth, normal (3), ray (3), and 1 where the plane is usable (a scored
    candidate), 0 elsewhere; gathered by flat index when neighbours propagate their planes."""
    usable = (level.candidate & (planes.score > -1)).to(planes.inverse.dtype)
    state = torch.cat([planes.inverse[..., None], planes.normal, level.rays, usable[..., None]], dim=-1)
    return state.view(-1, 8)


def _hypotheses(
    level: _Level,
    planes: PlaneMaps,
    state: torch.Tensor,
    rows: torch.Tensor,
    cols: torch.Tensor,
    depth_scale: float,
    normal_scale: float,
    cfg: PatchMatchConfig,
    generator: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Candidate planes for pixels (rows, cols) (P,): the eight neighbours' planes (from ``state``, see
    ``neighbour_state``) extended to each pixel's ray, a fresh random plane, and the own plane with its
    depth, its normal, or both perturbed. Returns normals (K, P, 3) and inverse depths (K, P)."""
    height, width = planes.inverse.shape
    rays = level.rays[rows, cols]  # (P, 3)
    directions = F.normalize(rays, dim=-1)
    own_normal, own_inverse = planes.normal[rows, cols], planes.inverse[rows, cols]
    normals, inverses = [], []
    for dr, dc in NEIGHBOUR_OFFSETS:
        nr, nc = rows + dr, cols + dc
        inside = (nr >= 0) & (nr < height) & (nc >= 0) & (nc < width)
        # One gather per neighbour: [inverse, normal (3), ray (3), usable].
        neighbour = state[nr.clamp(0, height - 1) * width + nc.clamp(0, width - 1)]
        usable = inside & (neighbour[:, 7] > 0)
        neighbour_normal = neighbour[:, 1:4]
        neighbour_point = neighbour[:, 4:7] / neighbour[:, :1].clamp_min(1e-8)
        inverse = plane_inverse_depth(neighbour_normal, neighbour_point, rays)
        normals.append(torch.where(usable[:, None], neighbour_normal, own_normal))
        inverses.append(torch.where(usable, inverse, own_inverse))
    low, high = level.inverse_low[rows, cols], level.inverse_high[rows, cols]

    def uniform(shape: torch.Size = rows.shape) -> torch.Tensor:
        return torch.rand(shape, generator=generator, device=rows.device, dtype=own_inverse.dtype)

    span = high - low
    random_inverse = low + uniform() * span
    perturbed_inverse = (own_inverse + (2.0 * uniform() - 1.0) * depth_scale * span).clamp(low, high)
    noise = torch.randn(own_normal.shape, generator=generator, device=rows.device, dtype=own_normal.dtype)
    perturbed_normal = face_camera(F.normalize(own_normal + normal_scale * noise, dim=-1), directions)
    normals += [random_normals(directions, cfg.max_tilt_deg, generator), own_normal, perturbed_normal,
                perturbed_normal]  # fmt: skip
    inverses += [random_inverse, perturbed_inverse, own_inverse, perturbed_inverse]
    return torch.stack(normals), torch.stack(inverses)


def patchmatch_level(
    level: _Level,
    planes: PlaneMaps,
    iterations: int,
    step_offset: int,
    cfg: PatchMatchConfig,
    generator: torch.Generator,
    chunk: int,
) -> PlaneMaps:
    """Red-black PatchMatch sweeps over one level, updating ``planes`` in place (and returning it).

    step_offset: sweeps already done at coarser levels; perturbations shrink by half with every sweep.
    """
    height, width = level.reference.shape
    offsets, spatial_weights, corners = dense.weighted_window(
        cfg.window, cfg.dilation, torch.float32, level.reference.device
    )
    parity = (
        torch.arange(height, device=level.reference.device)[:, None]
        + torch.arange(width, device=level.reference.device)[None]
    ) % 2
    score_args = (cfg, offsets, spatial_weights, corners)
    unscored = level.candidate & (planes.score <= -1)
    rows, cols = torch.nonzero(unscored, as_tuple=True)
    for start in range(0, rows.numel(), chunk):
        r, c = rows[start : start + chunk], cols[start : start + chunk]
        planes.score[r, c] = score_planes(
            level, r, c, planes.normal[r, c][None], planes.inverse[r, c][None], *score_args
        )[0]
    for sweep in range(iterations):
        scale = 0.5 ** (step_offset + sweep)
        for colour in (0, 1):
            rows, cols = torch.nonzero(level.candidate & (parity == colour), as_tuple=True)
            # The other colour's planes, all that propagation reads, stay fixed during this half sweep.
            state = neighbour_state(level, planes)
            for start in range(0, rows.numel(), chunk):
                r, c = rows[start : start + chunk], cols[start : start + chunk]
                normals, inverses = _hypotheses(
                    level, planes, state, r, c, depth_scale=0.25 * scale, normal_scale=0.5 * scale, cfg=cfg,
                    generator=generator,
                )  # fmt: skip
                scores = score_planes(level, r, c, normals, inverses, *score_args)  # (K, P)
                best, index = scores.max(dim=0)
                better = best > planes.score[r, c]
                pick = torch.arange(len(r), device=r.device)
                planes.inverse[r, c] = torch.where(better, inverses[index, pick], planes.inverse[r, c])
                planes.normal[r, c] = torch.where(better[:, None], normals[index, pick], planes.normal[r, c])
                planes.score[r, c] = torch.where(better, best, planes.score[r, c])
    return planes


@dataclass
class PyramidLevel:
    """All views at one image size: gray (N, h, w) and intrinsics (N, 3, 3) float64 for that size."""

    gray: torch.Tensor
    intrinsics: torch.Tensor


def image_pyramid(gray: torch.Tensor, intrinsics: torch.Tensor, coarse_max_size: int) -> list[PyramidLevel]:
    """The views from coarsest to full size (``pyramid_sizes``). gray: (N, H, W); intrinsics: (N, 3, 3)."""
    full = tuple(gray.shape[1:])
    return [
        PyramidLevel(
            gray if size == full else F.interpolate(gray[:, None], size=size, mode="area")[:, 0],
            dense.resized_intrinsics(intrinsics, size, full),
        )
        for size in pyramid_sizes(*full, coarse_max_size)
    ]


def _make_level(
    pyramid_level: PyramidLevel,
    scene_to_camera: torch.Tensor,
    ref: int,
    sources: list[int],
    mask: torch.Tensor | None,
    cfg: PatchMatchConfig,
) -> _Level:
    """The matching problem of view ``ref`` against ``sources`` at one pyramid level."""
    gray, k = pyramid_level.gray, pyramid_level.intrinsics
    size = height, width = tuple(gray.shape[1:])
    camera_to_scene = invert_rigid(scene_to_camera)
    ref_to_src = scene_to_camera[sources] @ camera_to_scene[ref]
    near, far, hit = dense.sphere_depth_range(k[ref], scene_to_camera[ref], height, width, cfg.radius)
    candidate = hit & (dense.window_std(gray[ref : ref + 1], cfg.window)[0] >= cfg.min_texture_std)
    if mask is not None:
        small = F.interpolate(mask[None, None].float(), size=size, mode="area")[0, 0]
        candidate &= small > 0
    pixels = pixel_grid(height, width, dtype=torch.float64, device=gray.device)
    inverse_k = torch.linalg.inv(k[ref])
    rays = torch.cat([pixels, torch.ones_like(pixels[..., :1])], dim=-1) @ inverse_k.T
    src_k = k[sources]
    return _Level(
        reference=gray[ref],
        sources=gray[sources],
        rays=rays.float(),
        inverse_k=inverse_k.float(),
        warp=(src_k @ ref_to_src[:, :3, :3]).float(),
        src_offsets=(src_k @ ref_to_src[:, :3, 3:])[..., 0].float(),
        inverse_low=(1.0 / far.clamp_min(1e-6)).float(),
        inverse_high=(1.0 / near.clamp_min(1e-6)).float(),
        candidate=candidate,
    )


def pyramid_sizes(height: int, width: int, coarse_max_size: int) -> list[tuple[int, int]]:
    """Image sizes from coarsest to full: halvings until the longer side is at most ``coarse_max_size``."""
    sizes = [(height, width)]
    while max(sizes[-1]) > coarse_max_size and min(sizes[-1]) >= 16:
        h, w = sizes[-1]
        sizes.append((round(h / 2), round(w / 2)))
    return sizes[::-1]


def _upsample_planes(coarse: PlaneMaps, coarse_level: _Level, fine: _Level) -> PlaneMaps:
    """Seed a finer level with the coarse planes: each fine pixel takes its parent's plane, extended to its
    own ray (planes in camera coordinates do not depend on the image size); unestimated parents give -1."""
    size = fine.reference.shape
    points = coarse_level.rays / coarse.inverse.clamp_min(1e-8)[..., None]

    def nearest(tensor: torch.Tensor) -> torch.Tensor:
        channels_last = tensor.dim() == 3
        x = tensor.permute(2, 0, 1)[None] if channels_last else tensor[None, None]
        x = F.interpolate(x.float(), size=size, mode="nearest")[0]
        return x.permute(1, 2, 0) if channels_last else x[0]

    normal = F.normalize(nearest(coarse.normal), dim=-1)
    inverse = plane_inverse_depth(normal, nearest(points), fine.rays)
    parent_ok = nearest(coarse.score) > -1
    inverse = torch.where(parent_ok, inverse, 0.5 * (fine.inverse_low + fine.inverse_high))
    # Re-scored at the new level: the coarse scores do not carry over.
    score = torch.full_like(inverse, -1.0)
    return PlaneMaps(inverse=inverse, normal=normal, score=score)


def patchmatch_view(
    pyramid: list[PyramidLevel],
    scene_to_camera: torch.Tensor,
    ref: int,
    sources: list[int],
    mask: torch.Tensor | None,
    cfg: PatchMatchConfig,
    generator: torch.Generator,
    chunk: int,
) -> tuple[PlaneMaps, _Level]:
    """Coarse-to-fine PatchMatch of view ``ref`` over ``image_pyramid``'s levels. scene_to_camera: (N, 4, 4)
    float64; mask: (H, W) bool or None. Returns the full-size planes and level."""
    planes, previous, done = None, None, 0
    for index, pyramid_level in enumerate(pyramid):
        level = _make_level(pyramid_level, scene_to_camera, ref, sources, mask, cfg)
        size = level.reference.shape
        device = level.reference.device
        if planes is None:
            directions = F.normalize(level.rays, dim=-1)
            planes = PlaneMaps(
                inverse=level.inverse_low + torch.rand(size, generator=generator, device=device)
                * (level.inverse_high - level.inverse_low),
                normal=random_normals(directions, cfg.max_tilt_deg, generator),
                score=torch.full(size, -1.0, device=device),
            )  # fmt: skip
        else:
            planes = _upsample_planes(planes, previous, level)
        iterations = cfg.iterations if index == 0 else cfg.fine_iterations
        planes = patchmatch_level(level, planes, iterations, done, cfg, generator, chunk)
        done += iterations
        previous = level
    return planes, previous


def run_patchmatch(scene: Scene, cfg: PatchMatchConfig) -> dict:
    """The ``patchmatch`` backend: per-view plane maps, filtering, multi-view-consistent fusion.

    scene: a Scene restricted to the views to use. Returns dict with points, normals, colours (M, 3) float32
    on the CPU, in the scene frame, plus diagnostics (per-view valid pixel counts, timings), and the depth
    (N, H, W) and valid (N, H, W) maps.
    """
    if cfg.window < 3 or cfg.window % 2 == 0:
        raise MVSError(f"patchmatch: window must be an odd integer >= 3, got {cfg.window}")
    with cpu_threads(cfg.num_threads):
        return _run_patchmatch(scene, cfg)


def _run_patchmatch(scene: Scene, cfg: PatchMatchConfig) -> dict:
    stereo = dense.stereo_views(scene, cfg, cfg.num_sources)
    sources = stereo.sources
    generator = torch.Generator(device=stereo.device).manual_seed(cfg.seed)
    chunk = cfg.chunk if stereo.device.type == "cpu" else 8 * cfg.chunk
    started = time.perf_counter()
    views = range(stereo.gray.shape[0])
    pyramid = image_pyramid(stereo.gray, stereo.intrinsics, cfg.coarse_max_size)
    geometric = cfg.geometric_iterations > 0 and len(views) > 1
    passes = len(views) * (2 if geometric else 1)
    results = []
    for ref in views:
        mask = None if stereo.masks is None else stereo.masks[ref]
        results.append(
            patchmatch_view(pyramid, stereo.scene_to_camera, ref, sources[ref], mask, cfg, generator, chunk)
        )
        report("cues", len(results), passes, "view passes", "PatchMatch, photometric")
    depth, valid = _depth_maps(results, cfg)
    photometric_seconds = time.perf_counter() - started
    if geometric:
        done = cfg.iterations + cfg.fine_iterations * (len(pyramid) - 1)
        for ref in views:
            planes, level = results[ref]
            level.geometry = _source_depths(
                depth, stereo.intrinsics, stereo.scene_to_camera, ref, sources[ref]
            )
            planes.score = torch.full_like(planes.score, -1.0)  # re-scored with the geometric term
            patchmatch_level(level, planes, cfg.geometric_iterations, done, cfg, generator, chunk)
            report("cues", len(views) + ref + 1, passes, "view passes", "PatchMatch, geometric")
        depth, valid = _depth_maps(results, cfg)
    normals = torch.stack(
        [
            planes.normal @ stereo.camera_to_scene[ref, :3, :3].float().T
            for ref, (planes, _) in enumerate(results)
        ]
    )
    info = {
        "sources": sources,
        "pyramid": [list(level.gray.shape[1:]) for level in pyramid],
        "photometric_seconds": round(photometric_seconds, 3),
        "geometric_seconds": round(time.perf_counter() - started - photometric_seconds, 3),
    }
    result = dense.fused_cloud(stereo, depth, valid, normals, valid, cfg, info)
    result["score"] = torch.stack([planes.score for planes, _ in results])
    return result


def _depth_maps(
    results: list[tuple[PlaneMaps, _Level]], cfg: PatchMatchConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth (N, H, W), 0 where rejected, and valid (N, H, W) of the views' full-size planes."""
    depths, valids = [], []
    for planes, level in results:
        valid = level.candidate & (planes.score >= cfg.min_ncc) & (planes.inverse > 0)
        depths.append(torch.where(valid, 1.0 / planes.inverse.clamp_min(1e-8), 0.0))
        valids.append(valid)
    return torch.stack(depths), torch.stack(valids)


def _source_depths(
    depth: torch.Tensor, intrinsics: torch.Tensor, scene_to_camera: torch.Tensor, ref: int, sources: list[int]
) -> _SourceDepths:
    """The geometric-consistency inputs of view ``ref``: its sources' depth maps and relative poses."""
    ref_to_src = scene_to_camera[sources] @ invert_rigid(scene_to_camera)[ref]
    return _SourceDepths(
        depth=depth[sources].float(),
        intrinsics=intrinsics[sources].float(),
        inverse_intrinsics=torch.linalg.inv(intrinsics[sources]).float(),
        rotation=ref_to_src[:, :3, :3].float(),
        translation=ref_to_src[:, :3, 3].float(),
        ref_intrinsics=intrinsics[ref].float(),
    )
