"""Learning-free plane-sweep stereo in torch (CPU or GPU).

For each reference view: fronto-parallel planes sampled uniformly in inverse depth over the part of the unit
sphere each pixel's ray crosses, source images warped onto the reference by the planes' homographies
(grid_sample), windowed ZNCC against each source, the best ``top_k`` sources averaged, winner-take-all with a
parabola fit for sub-sample depth. Then a PatchMatch-like local refinement: each pixel's window is warped
through its own slanted plane (normal from the current depth map), with bilateral weights, over a few
shrinking inverse-depth ranges; then confidence and texture filtering. Large images are swept at a reduced
size and refined at full size. Depth maps are fused across views by ``sparsecraft.mvs.fusion``.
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
from sparsecraft.scene.cameras import pixel_grid
from sparsecraft.threads import cpu_threads

if TYPE_CHECKING:
    from sparsecraft.scene.scene import Scene


@dataclass
class PlaneSweepConfig(dense.DenseStereoConfig):
    """Settings of the ``planesweep`` backend, beyond those of DenseStereoConfig (all fields but
    cache_dir, min_points, device, chunk, tile_rows and num_threads, which do not change the cloud, key the
    cache).

    num_sources: other views matched against each reference (the nearest by viewing angle).
    num_depths: plane hypotheses per reference; None picks them so neighbouring planes are about
        ``depth_step_px`` pixels apart in the sources (capped at ``max_depths``).
    sweep_max_size: images whose longer side exceeds this are swept at a reduced size (by the smallest
        integer factor that fits) and refined at full size; None sweeps at full size.
    window (DenseStereoConfig): the fronto-parallel sweep's window. min_ncc: aggregated ZNCC below this is
        rejected.
    normal_step: pixel offset of the central differences for depth-map normals; depth_smoothing: radius of
        the edge-aware depth smoothing applied before normals (not to the points).
    coarse_min_ncc: fronto-parallel sweep scores below this are not refined.
    refine_iterations / refine_step_fraction / refine_window / refine_dilation: slanted-window refinement
        (PatchMatch-like, planes follow the current depth map's normals): the first iteration searches
        +-1 sweep step at refine_step_fraction spacing, later ones +-2 samples at half the previous spacing.
    sigma_colour (DenseStereoConfig): weights the refinement's windows only (the sweep's box windows are
        unweighted).
    chunk: planes per batch; tile_rows: reference rows per band (None: about 200k pixels per band,
        bounding memory).
    """

    backend: str = "planesweep"
    num_sources: int = 2
    num_depths: int | None = None
    sweep_max_size: int | None = 640
    depth_step_px: float = 1.0
    max_depths: int = 512
    min_ncc: float = 0.5
    normal_step: int = 3
    depth_smoothing: int = 2
    coarse_min_ncc: float = 0.3
    refine_iterations: int = 3
    refine_step_fraction: float = 0.25
    refine_window: int = 7
    refine_dilation: int = 1
    chunk: int = 16
    tile_rows: int | None = None


@dataclass
class SweepProblem:
    """What one reference view's sweep matches: reference (H, W) gray in [0, 1]; sources (S, H', W') gray;
    ref_intrinsics (3, 3); src_intrinsics (S, 3, 3); ref_to_src (S, 4, 4) rigid transforms from reference
    to source camera coordinates; near, far (H, W) per-pixel depth bounds; candidate (H, W) bool, pixels
    worth matching."""

    reference: torch.Tensor
    sources: torch.Tensor
    ref_intrinsics: torch.Tensor
    src_intrinsics: torch.Tensor
    ref_to_src: torch.Tensor
    near: torch.Tensor
    far: torch.Tensor
    candidate: torch.Tensor


@dataclass
class DepthEstimate:
    """One reference view's sweep result. depth, score: (H, W) float32; valid: (H, W) bool."""

    depth: torch.Tensor
    score: torch.Tensor
    valid: torch.Tensor
    num_depths: int
    inverse_step: float = 0.0


def plane_sweep_depth(problem: SweepProblem, cfg: PlaneSweepConfig) -> DepthEstimate:
    """Winner-take-all ZNCC plane sweep for one reference view (shapes: see SweepProblem)."""
    reference, sources, candidate = problem.reference, problem.sources, problem.candidate
    near, far = problem.near, problem.far
    device = reference.device
    height, width = reference.shape
    num_src, src_h, src_w = sources.shape
    if cfg.window < 3 or cfg.window % 2 == 0:
        raise MVSError(f"planesweep: window must be an odd integer >= 3, got {cfg.window}")
    if not bool(candidate.any()):
        empty = torch.zeros(height, width, device=device)
        return DepthEstimate(empty, empty, torch.zeros_like(candidate), 0, 0.0)

    z_min = float(near[candidate].min())
    z_max = float(far[candidate].max())
    num_depths = cfg.num_depths or _auto_num_depths(problem, cfg)
    # Uniform in inverse depth: equal steps in disparity, which is what the parabola fit assumes.
    inverse_depths = torch.linspace(1.0 / z_max, 1.0 / z_min, num_depths, dtype=torch.float64, device=device)
    inverse_step = float(inverse_depths[1] - inverse_depths[0]) if num_depths > 1 else 0.0

    # Plane z = d in reference coordinates maps pixel p to K_s (R p_cam d + t) ~ A p + b / d.
    pixels = pixel_grid(height, width, dtype=torch.float64, device=device)
    homogeneous = torch.cat([pixels, torch.ones_like(pixels[..., :1])], dim=-1)
    rotation, translation = problem.ref_to_src[:, :3, :3], problem.ref_to_src[:, :3, 3]
    a_matrix = problem.src_intrinsics @ rotation @ torch.linalg.inv(problem.ref_intrinsics)  # (S, 3, 3)
    b_vector = (problem.src_intrinsics @ translation[..., None])[..., 0]  # (S, 3)
    rotated = torch.einsum("sij,hwj->shwi", a_matrix, homogeneous).float()  # (S, H, W, 3)
    b_vector = b_vector.float()

    window = cfg.window
    ref_mean = dense.box_filter(reference[None], window)[0]
    ref_var = (dense.box_filter((reference**2)[None], window)[0] - ref_mean**2).clamp_min(0)
    ref_std = ref_var.sqrt()
    near32, far32 = near.float(), far.float()

    # Row bands bound the memory of large images (about 200k pixels per band by default); each band carries
    # a halo of half a window so its box filters are exact.
    tile = cfg.tile_rows if cfg.tile_rows else max(1, 200_000 // width)
    half = window // 2
    best = torch.empty(height, width, device=device)
    best_index = torch.empty(height, width, dtype=torch.long, device=device)
    cost_before = torch.empty(height, width, device=device)
    cost_after = torch.empty(height, width, device=device)
    for top in range(0, height, tile):
        bottom = min(top + tile, height)
        lo, hi = max(top - half, 0), min(bottom + half, height)
        keep = slice(top - lo, top - lo + bottom - top)
        result = _sweep_rows(
            reference[lo:hi], ref_mean[lo:hi], ref_var[lo:hi], sources, rotated[:, lo:hi], b_vector,
            inverse_depths, near32[lo:hi], far32[lo:hi], cfg,
        )  # fmt: skip
        for target, part in zip((best, best_index, cost_before, cost_after), result):
            target[top:bottom] = part[keep]

    curvature = cost_before - 2.0 * best + cost_after
    shift = torch.where(curvature < -1e-6, 0.5 * (cost_before - cost_after) / curvature.clamp(max=-1e-6), 0.0)
    shift = shift.clamp(-0.5, 0.5)
    refined_inverse = inverse_depths.float()[best_index] + shift * inverse_step
    depth = 1.0 / refined_inverse.clamp_min(1e-8)
    # Confidence is judged after refinement; here only pixels that can never be trusted are dropped.
    valid = (
        candidate
        & (ref_std >= cfg.min_texture_std)
        & (best_index > 0)
        & (best_index < num_depths - 1)
        & (depth >= near32)
        & (depth <= far32)
    )
    return DepthEstimate(
        depth=depth, score=best, valid=valid, num_depths=num_depths, inverse_step=inverse_step
    )


def _sweep_rows(
    reference: torch.Tensor,
    ref_mean: torch.Tensor,
    ref_var: torch.Tensor,
    sources: torch.Tensor,
    rotated: torch.Tensor,
    b_vector: torch.Tensor,
    inverse_depths: torch.Tensor,
    near: torch.Tensor,
    far: torch.Tensor,
    cfg: PlaneSweepConfig,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Streaming winner-take-all over all planes for a band of reference rows.

    reference, ref_mean, ref_var, near, far: (R, W); sources: (S, H', W'); rotated: (S, R, W, 3) the
    rows' A p; b_vector: (S, 3); inverse_depths: (D,). Returns best score, best plane index and the scores
    of the planes just before and after it, each (R, W).
    """
    device = reference.device
    rows, width = reference.shape
    num_src, src_h, src_w = sources.shape
    window = cfg.window
    num_depths = len(inverse_depths)
    source_images = sources[:, None]  # (S, 1, H', W')
    top_k = max(1, min(cfg.top_k, num_src))
    margin = 0.5 + window // 2
    best = torch.full((rows, width), -2.0, device=device)
    best_index = torch.zeros((rows, width), dtype=torch.long, device=device)
    cost_before = torch.full((rows, width), -1.0, device=device)
    cost_after = torch.full((rows, width), -1.0, device=device)
    previous = torch.full((rows, width), -1.0, device=device)
    minus_one = torch.full((rows, width), -1.0, device=device)
    for start in range(0, num_depths, cfg.chunk):
        stop = min(start + cfg.chunk, num_depths)
        inverse = inverse_depths[start:stop].float()  # (B,)
        batch = stop - start
        projected = rotated[:, None] + b_vector[:, None, None, None, :] * inverse[None, :, None, None, None]
        z = projected[..., 2]
        uv = projected[..., :2] / z.clamp_min(1e-8)[..., None]  # (S, B, R, W, 2)
        # The whole window must land inside the source: check the centre with a half-window margin.
        inside = (
            (z > 1e-8) & (uv[..., 0] >= margin) & (uv[..., 0] <= src_w - margin)
            & (uv[..., 1] >= margin) & (uv[..., 1] <= src_h - margin)
        )  # fmt: skip
        grid = torch.stack([uv[..., 0] * (2.0 / src_w) - 1.0, uv[..., 1] * (2.0 / src_h) - 1.0], dim=-1)
        warped = F.grid_sample(
            source_images, grid.reshape(num_src, batch * rows, width, 2),
            mode="bilinear", padding_mode="border", align_corners=False,
        ).reshape(num_src * batch, rows, width)  # fmt: skip
        moments = dense.box_filter(torch.cat([warped, warped * warped, warped * reference]), window)
        src_mean, src_sq, src_ref = moments.split(num_src * batch)
        src_var = (src_sq - src_mean**2).clamp_min(0)
        cross = src_ref - src_mean * ref_mean
        ncc = cross / (src_var * ref_var).sqrt().clamp_min(1e-8)
        ncc = torch.where(inside.reshape_as(ncc), ncc, -1.0)
        ncc = ncc.reshape(num_src, batch, rows, width)
        if top_k < num_src:
            ncc = ncc.topk(top_k, dim=0).values
        score = ncc.mean(dim=0)  # (B, R, W)
        depth = 1.0 / inverse
        in_range = (depth[:, None, None] >= near - 1e-6) & (depth[:, None, None] <= far + 1e-6)
        score = torch.where(in_range, score, -1.0)
        for offset in range(batch):
            index = start + offset
            current = score[offset]
            # The slice after the running best fills its right-hand neighbour for the parabola.
            cost_after = torch.where(best_index == index - 1, current, cost_after)
            better = current > best
            best = torch.where(better, current, best)
            best_index = torch.where(better, index, best_index)
            cost_before = torch.where(better, previous, cost_before)
            cost_after = torch.where(better, minus_one, cost_after)
            previous = current
    return best, best_index, cost_before, cost_after


def refine_slanted(
    reference: torch.Tensor,
    sources: torch.Tensor,
    ref_intrinsics: torch.Tensor,
    src_intrinsics: torch.Tensor,
    ref_to_src: torch.Tensor,
    depth: torch.Tensor,
    active: torch.Tensor,
    normals_camera: torch.Tensor,
    inverse_step: float,
    num_steps: int,
    cfg: PlaneSweepConfig,
    chunk: int = 2048,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Local depth search with slanted windows (each pixel's plane follows its current normal).

    Hypotheses are inverse depths around the current one, ``num_steps`` either side at ``inverse_step``
    spacing; the best is refined by a parabola. reference: (H, W); sources: (S, H', W'); depth: (H, W);
    active: (H, W) bool, pixels to refine; normals_camera: (H, W, 3) unit, reference camera coordinates.
    Returns the new depth (H, W), its aggregated ZNCC score (H, W) (-1 where not active) and whether the
    best hypothesis lay inside the searched range (H, W) bool; on the edge the search has not converged.
    """
    device = reference.device
    height, width = reference.shape
    dtype = torch.float32
    inverse_k = torch.linalg.inv(ref_intrinsics.to(torch.float64)).to(dtype)
    src_k = src_intrinsics.to(torch.float64)
    warp = (src_k @ ref_to_src[:, :3, :3].to(torch.float64)).to(dtype)  # (S, 3, 3) K_s R
    src_offsets = (src_k @ ref_to_src[:, :3, 3:].to(torch.float64))[..., 0].to(dtype)  # (S, 3) K_s t
    offsets, spatial_weights, corners = dense.weighted_window(
        cfg.refine_window, cfg.refine_dilation, dtype, device
    )
    steps = torch.arange(-num_steps, num_steps + 1, dtype=dtype, device=device)
    top_k = max(1, min(cfg.top_k, sources.shape[0]))
    new_depth = depth.clone()
    new_score = torch.full_like(depth, -1.0)
    converged = torch.zeros_like(active)
    rows, cols = torch.nonzero(active, as_tuple=True)
    for start in range(0, rows.numel(), chunk):
        r, c = rows[start : start + chunk], cols[start : start + chunk]
        windows = dense.reference_windows(
            reference, r, c, offsets, spatial_weights, inverse_k, cfg.sigma_colour
        )
        rays, centre_rays = windows.rays, windows.centre_rays
        weights, weighted_ref, ref_norm = windows.weights, windows.weighted_ref, windows.ref_norm
        normals = normals_camera[r, c].to(dtype)
        # Plane n.X = n.X_p with X_p = centre_ray / inverse depth: a window ray meets it at
        # z = (n.centre_ray / n.ray) / inverse depth.
        facing = (rays * normals[:, None]).sum(-1)
        facing = torch.where(facing.abs() < 1e-6, torch.full_like(facing, 1e-6), facing)
        depth_ratio = (normals * centre_rays).sum(-1, keepdim=True) / facing  # (P, Q)
        projected_rays = torch.einsum("sij,pqj->spqi", warp, rays)  # (S, P, Q, 3)
        base_inverse = 1.0 / depth[r, c].to(dtype)
        inverse = base_inverse[None] + steps[:, None] * inverse_step  # (K, P)
        ncc = dense.slanted_window_ncc(
            weights,
            weighted_ref,
            ref_norm,
            sources,
            projected_rays,
            src_offsets,
            depth_ratio,
            inverse,
            corners,
        )  # (S, K, P)
        if top_k < ncc.shape[0]:
            ncc = ncc.topk(top_k, dim=0).values
        scores = ncc.mean(dim=0).T  # (P, K)
        best, index = scores.max(dim=1)
        interior = (index > 0) & (index < len(steps) - 1)
        left = scores.gather(1, (index - 1).clamp_min(0)[:, None])[:, 0]
        right = scores.gather(1, (index + 1).clamp_max(len(steps) - 1)[:, None])[:, 0]
        curvature = left - 2.0 * best + right
        shift = torch.where(
            interior & (curvature < -1e-6), 0.5 * (left - right) / curvature.clamp(max=-1e-6), 0.0
        )
        inverse = base_inverse + (steps[index] + shift.clamp(-0.5, 0.5)) * inverse_step
        new_depth[r, c] = 1.0 / inverse.clamp_min(1e-8)
        new_score[r, c] = best
        converged[r, c] = interior
    return new_depth, new_score, converged


def _auto_num_depths(problem: SweepProblem, cfg: PlaneSweepConfig) -> int:
    """Planes needed so that consecutive ones move a pixel by about ``depth_step_px`` in the sources."""
    rows, cols = torch.nonzero(problem.candidate, as_tuple=True)
    stride = max(1, rows.numel() // 2000)
    rows, cols = rows[::stride], cols[::stride]
    pixels = torch.stack([cols + 0.5, rows + 0.5, torch.ones_like(rows, dtype=torch.float64)], dim=-1).to(
        torch.float64
    )
    rays = pixels @ torch.linalg.inv(problem.ref_intrinsics).T  # z = 1
    spans = []
    ref_to_src = problem.ref_to_src
    for bound in (problem.near[rows, cols], problem.far[rows, cols]):
        cam = rays * bound[:, None]
        src = cam[None] @ ref_to_src[:, :3, :3].transpose(1, 2) + ref_to_src[:, None, :3, 3]
        pix = src @ problem.src_intrinsics.transpose(1, 2)
        spans.append(pix[..., :2] / pix[..., 2:].clamp_min(1e-8))
    length = (spans[0] - spans[1]).norm(dim=-1).max()
    count = math.ceil(float(length) / cfg.depth_step_px) + 1
    return int(min(max(count, 16), cfg.max_depths))


def sweep_all_views(scene: Scene, cfg: PlaneSweepConfig) -> dict:
    """Depth maps of every view of ``scene`` (already restricted to the views to use): fronto-parallel
    sweep, then slanted-window refinement, then confidence filtering.

    Returns a dict with depth, score (N, H, W) float32, valid (N, H, W) bool, num_depths (list of ints)
    and views (the StereoViews swept: images, cameras and sources), all on the sweep device.
    """
    from sparsecraft.mvs.normals import normals_from_depth, smooth_depth

    views = dense.stereo_views(scene, cfg, cfg.num_sources)
    device, gray, masks, sources = views.device, views.gray, views.masks, views.sources
    intrinsics, scene_to_camera = views.intrinsics, views.scene_to_camera
    camera_to_scene = views.camera_to_scene
    num_views, height, width = gray.shape
    identity = torch.eye(4, dtype=torch.float32, device=device)
    # Large images are swept at a reduced size (the sweep's cost grows with pixels times planes) and
    # refined at full size, with one more halving refinement pass per halving of the sweep's size.
    factor = math.ceil(max(height, width) / cfg.sweep_max_size) if cfg.sweep_max_size else 1
    sweep_h, sweep_w = round(height / factor), round(width / factor)
    sweep_gray = (
        F.interpolate(gray[:, None], size=(sweep_h, sweep_w), mode="area")[:, 0] if factor > 1 else gray
    )
    sweep_k = dense.resized_intrinsics(intrinsics, (sweep_h, sweep_w), (height, width))
    iterations = cfg.refine_iterations + (math.ceil(math.log2(factor)) if factor > 1 else 0)
    texture = dense.window_std(gray, cfg.window)
    depths, scores, valids, counts = [], [], [], []
    timings = {"sweep_seconds": 0.0, "refine_seconds": 0.0}
    for ref in range(num_views):
        started = time.perf_counter()
        near, far, hit = dense.sphere_depth_range(
            intrinsics[ref], scene_to_camera[ref], height, width, cfg.radius
        )
        candidate = hit if masks is None else hit & masks[ref]
        src = sources[ref]
        ref_to_src = scene_to_camera[src] @ camera_to_scene[ref]
        if factor > 1:
            near_s, far_s, hit_s = dense.sphere_depth_range(
                sweep_k[ref], scene_to_camera[ref], sweep_h, sweep_w, cfg.radius
            )
            if masks is not None:
                small = F.interpolate(masks[ref][None, None].float(), size=(sweep_h, sweep_w), mode="area")
                hit_s = hit_s & (small[0, 0] > 0)
            problem = SweepProblem(
                sweep_gray[ref], sweep_gray[src], sweep_k[ref], sweep_k[src], ref_to_src, near_s, far_s, hit_s
            )
            coarse = plane_sweep_depth(problem, cfg)

            def upsample(tensor: torch.Tensor) -> torch.Tensor:
                return F.interpolate(tensor[None, None].float(), size=(height, width), mode="nearest")[0, 0]

            depth, score = upsample(coarse.depth), upsample(coarse.score)
            coarse_ok = upsample(coarse.valid) > 0.5
            coarse_ok &= candidate & (texture[ref] >= cfg.min_texture_std) & (depth >= near) & (depth <= far)
        else:
            problem = SweepProblem(
                gray[ref], gray[src], intrinsics[ref], intrinsics[src], ref_to_src, near, far, candidate
            )
            coarse = plane_sweep_depth(problem, cfg)
            depth, score, coarse_ok = coarse.depth, coarse.score, coarse.valid
        active = coarse_ok & (score >= cfg.coarse_min_ncc)
        refine_started = time.perf_counter()
        timings["sweep_seconds"] += refine_started - started
        for iteration in range(iterations):
            # The sweep's depth is a staircase of plane steps: smooth it harder before the first normals.
            radius = cfg.depth_smoothing * (2 if iteration == 0 else 1)
            smoothed = smooth_depth(depth, active, radius, cfg.max_relative_depth)
            normals, normals_ok = normals_from_depth(
                smoothed, active, intrinsics[ref], identity, step=cfg.normal_step,
                max_relative_step=cfg.max_relative_depth,
            )  # fmt: skip
            # Without a trustworthy normal the window stays fronto-parallel.
            fronto = torch.tensor([0.0, 0.0, -1.0], device=device).expand_as(normals)
            normals = torch.where(normals_ok[..., None], normals, fronto)
            # The first pass spans +-1 sweep step; later passes halve the spacing around the new estimate.
            step = coarse.inverse_step * cfg.refine_step_fraction / 2**iteration
            num_steps = math.ceil(1.0 / cfg.refine_step_fraction) if iteration == 0 else 2
            new_depth, new_score, converged = refine_slanted(
                gray[ref], gray[src], intrinsics[ref], intrinsics[src], ref_to_src, depth, active, normals,
                step, num_steps, cfg, chunk=2048 if device.type == "cpu" else 32768,
            )  # fmt: skip
            if iteration == 0:
                # A winner on the edge of +-1 sweep step contradicts the sweep: drop the pixel.
                active &= converged
                depth, score = new_depth, new_score
            else:
                # A finer pass that runs off its small range keeps the previous estimate.
                depth = torch.where(converged, new_depth, depth)
                score = torch.where(converged, new_score, score)
        timings["refine_seconds"] += time.perf_counter() - refine_started
        valid = active & (score >= cfg.min_ncc) & (depth >= near.float()) & (depth <= far.float())
        depths.append(depth)
        scores.append(score)
        valids.append(valid)
        counts.append(coarse.num_depths)
    return {
        "depth": torch.stack(depths),
        "score": torch.stack(scores),
        "valid": torch.stack(valids),
        "num_depths": counts,
        "views": views,
        "timings": {k: round(v, 3) for k, v in timings.items()},
    }


def run_planesweep(scene: Scene, cfg: PlaneSweepConfig) -> dict:
    """The ``planesweep`` backend: depth maps, depth-map normals, multi-view-consistent fusion.

    scene: a Scene restricted to the views to use. Returns dict with points, normals, colours (M, 3) float32
    on the CPU, in the scene frame, plus diagnostics (per-view valid pixel counts, planes per view).
    """
    with cpu_threads(cfg.num_threads):
        return _run_planesweep(scene, cfg)


def _run_planesweep(scene: Scene, cfg: PlaneSweepConfig) -> dict:
    from sparsecraft.mvs.normals import normals_from_depth, smooth_depth

    sweep = sweep_all_views(scene, cfg)
    fusion_started = time.perf_counter()
    depth, valid = sweep["depth"], sweep["valid"]
    views = sweep["views"]
    normals, normals_ok = [], []
    for view in range(depth.shape[0]):
        smoothed = smooth_depth(depth[view], valid[view], cfg.depth_smoothing, cfg.max_relative_depth)
        n, ok = normals_from_depth(
            smoothed, valid[view], views.intrinsics[view], views.camera_to_scene[view].float(),
            step=cfg.normal_step, max_relative_step=cfg.max_relative_depth,
        )  # fmt: skip
        normals.append(n)
        normals_ok.append(ok)
    normals_seconds = time.perf_counter() - fusion_started
    info = {"num_depths": sweep["num_depths"], "sources": views.sources, **sweep["timings"]}
    result = dense.fused_cloud(views, depth, valid, torch.stack(normals), torch.stack(normals_ok), cfg, info)
    result["info"]["fusion_seconds"] += round(normals_seconds, 3)
    return result
