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
from sparsecraft.scene.cameras import invert_rigid, pixel_grid
from sparsecraft.threads import cpu_threads

if TYPE_CHECKING:
    from sparsecraft.scene.scene import Scene

# Windows whose weighted intensity variance is below this (intensities in [0, 1]) carry no texture to match.
MIN_WINDOW_VARIANCE = 1e-5
MIN_WINDOW_STD = MIN_WINDOW_VARIANCE**0.5


@dataclass
class DenseStereoConfig:
    """Settings shared by the built-in dense stereo backends (``planesweep``, ``patchmatch``).

    min_points: fewer points than this raise MVSError. cache_dir: the cue cache (None: no cache).
    min_texture_std: reference windows whose intensity standard deviation is below this (intensities in
        [0, 1]) are textureless and rejected.
    max_reproj_px / max_relative_depth / min_consistent: geometric consistency of the fusion, a pixel's
        point must be reproduced by at least ``min_consistent`` other views' depth maps within these
        tolerances. voxel_size: duplicate-merging voxel in scene units; None uses half the median pixel
        footprint.
    radius: the object's bounding sphere in the scene frame. use_masks: restrict to the scene's masks.
    device: torch device; None uses the scene images' device.
    num_threads: torch CPU threads while the backend runs; None: torch's setting capped to the cores idle
        right now (at least 1), because multi-threaded tensor operations stall badly on CPUs that other
        busy processes share (measured: 120 s with 2 threads vs 19 s with 1 on a loaded 2-core machine).
    """

    min_points: int = 1000
    cache_dir: str | None = None
    min_texture_std: float = 0.005
    max_reproj_px: float = 1.0
    max_relative_depth: float = 0.01
    min_consistent: int = 1
    voxel_size: float | None = None
    radius: float = 1.0
    use_masks: bool = False
    device: str | None = None
    num_threads: int | None = None


@dataclass
class PlaneSweepConfig(DenseStereoConfig):
    """Settings of the ``planesweep`` backend, beyond those of DenseStereoConfig (all fields but
    cache_dir, min_points, device, chunk, tile_rows and num_threads, which do not change the cloud, key the
    cache).

    num_sources: other views matched against each reference (the nearest by viewing angle).
    num_depths: plane hypotheses per reference; None picks them so neighbouring planes are about
        ``depth_step_px`` pixels apart in the sources (capped at ``max_depths``).
    sweep_max_size: images whose longer side exceeds this are swept at a reduced size (by the smallest
        integer factor that fits) and refined at full size; None sweeps at full size.
    window: side of the square ZNCC window (odd, pixels). top_k: sources averaged per pixel (the best ones).
    min_ncc: aggregated ZNCC below this is rejected.
    normal_step: pixel offset of the central differences for depth-map normals; depth_smoothing: radius of
        the edge-aware depth smoothing applied before normals (not to the points).
    coarse_min_ncc: fronto-parallel sweep scores below this are not refined.
    refine_iterations / refine_step_fraction / refine_window / refine_dilation: slanted-window refinement
        (PatchMatch-like, planes follow the current depth map's normals): the first iteration searches
        +-1 sweep step at refine_step_fraction spacing, later ones +-2 samples at half the previous spacing.
    sigma_colour: bilateral weighting of the refinement's ZNCC windows by intensity difference to the
        centre pixel (intensities in [0, 1]; None or 0: only the Gaussian spatial weight).
    chunk: planes per batch; tile_rows: reference rows per band (None: about 200k pixels per band,
        bounding memory).
    """

    backend: str = "planesweep"
    num_sources: int = 2
    num_depths: int | None = None
    sweep_max_size: int | None = 640
    depth_step_px: float = 1.0
    max_depths: int = 512
    window: int = 7
    top_k: int = 2
    min_ncc: float = 0.5
    normal_step: int = 3
    depth_smoothing: int = 2
    coarse_min_ncc: float = 0.3
    refine_iterations: int = 3
    refine_step_fraction: float = 0.25
    refine_window: int = 7
    refine_dilation: int = 1
    sigma_colour: float | None = 0.2
    chunk: int = 16
    tile_rows: int | None = None


@dataclass
class DepthEstimate:
    """One reference view's sweep result. depth, score: (H, W) float32; valid: (H, W) bool."""

    depth: torch.Tensor
    score: torch.Tensor
    valid: torch.Tensor
    num_depths: int
    inverse_step: float = 0.0


def to_gray(images: torch.Tensor) -> torch.Tensor:
    """Luma of images (..., 3) in [0, 1]. Returns (...)."""
    weights = torch.tensor([0.299, 0.587, 0.114], dtype=images.dtype, device=images.device)
    return images @ weights


def box_filter(images: torch.Tensor, window: int) -> torch.Tensor:
    """Mean over a ``window`` x ``window`` neighbourhood (separable; borders average the pixels inside).

    images: (B, H, W). Returns (B, H, W).
    """
    half = window // 2
    x = images[:, None]
    x = F.avg_pool2d(x, (1, window), stride=1, padding=(0, half), count_include_pad=False)
    x = F.avg_pool2d(x, (window, 1), stride=1, padding=(half, 0), count_include_pad=False)
    return x[:, 0]


def viewing_angles(camera_centres: torch.Tensor) -> torch.Tensor:
    """Angles in degrees (N, N) between the views' directions from the scene centre (camera_centres (N, 3)
    in the scene frame): what sets a stereo pair's baseline."""
    directions = F.normalize(camera_centres.to(torch.float64), dim=-1)
    return torch.rad2deg(torch.arccos((directions @ directions.T).clamp(-1, 1)))


def window_std(images: torch.Tensor, window: int) -> torch.Tensor:
    """Intensity standard deviation over each ``window`` x ``window`` neighbourhood. images: (B, H, W)."""
    return (box_filter(images**2, window) - box_filter(images, window) ** 2).clamp_min(0).sqrt()


def resized_intrinsics(
    intrinsics: torch.Tensor, size: tuple[int, int], full: tuple[int, int]
) -> torch.Tensor:
    """Intrinsics (..., 3, 3) of images of ``full`` = (H, W) resampled to ``size`` = (h, w) (pixel centres
    at +0.5, so the first two rows scale)."""
    scaled = intrinsics.clone()
    scaled[..., 0, :] *= size[1] / full[1]
    scaled[..., 1, :] *= size[0] / full[0]
    return scaled


def select_sources(
    camera_centres: torch.Tensor, num_sources: int, min_angle_deg: float = 1.0
) -> list[list[int]]:
    """For each view, the ``num_sources`` other views with the smallest angle between their directions from
    the scene centre; views closer than ``min_angle_deg`` (no baseline) go last.

    camera_centres: (N, 3) in the scene frame. Returns N lists of indices.
    """
    angles = viewing_angles(camera_centres)
    sources = []
    for ref in range(len(camera_centres)):
        order = [int(i) for i in torch.argsort(angles[ref]) if int(i) != ref]
        usable = [i for i in order if angles[ref, i] >= min_angle_deg]
        fallback = [i for i in order if angles[ref, i] < min_angle_deg]
        sources.append((usable + fallback)[:num_sources])
    return sources


def sphere_depth_range(
    intrinsics: torch.Tensor, scene_to_camera: torch.Tensor, height: int, width: int, radius: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-pixel z-depth interval of the ray's crossing of the sphere of ``radius`` about the scene origin.

    intrinsics: (3, 3); scene_to_camera: (4, 4). Returns near, far (H, W) float64 and hit (H, W) bool.
    """
    pixels = pixel_grid(height, width, dtype=torch.float64, device=intrinsics.device)
    k = intrinsics.to(torch.float64)
    y = (pixels[..., 1] - k[1, 2]) / k[1, 1]
    x = (pixels[..., 0] - k[0, 2] - k[0, 1] * y) / k[0, 0]
    rays = torch.stack([x, y, torch.ones_like(x)], dim=-1)
    z_per_length = 1.0 / rays.norm(dim=-1)
    directions = rays * z_per_length[..., None]
    centre = scene_to_camera[:3, 3].to(torch.float64)  # the scene origin in camera coordinates
    along = directions @ centre
    discriminant = along**2 - centre.dot(centre) + radius**2
    hit = discriminant > 0
    root = discriminant.clamp_min(0).sqrt()
    near = (along - root).clamp_min(1e-3) * z_per_length
    far = (along + root) * z_per_length
    hit &= far > near
    return near, far, hit


def plane_sweep_depth(
    reference: torch.Tensor,
    sources: torch.Tensor,
    ref_intrinsics: torch.Tensor,
    src_intrinsics: torch.Tensor,
    ref_to_src: torch.Tensor,
    near: torch.Tensor,
    far: torch.Tensor,
    candidate: torch.Tensor,
    cfg: PlaneSweepConfig,
) -> DepthEstimate:
    """Winner-take-all ZNCC plane sweep for one reference view.

    reference: (H, W) gray in [0, 1]; sources: (S, H', W') gray; ref_intrinsics: (3, 3);
    src_intrinsics: (S, 3, 3); ref_to_src: (S, 4, 4) rigid transforms from reference to source camera
    coordinates; near, far: (H, W) per-pixel depth bounds; candidate: (H, W) bool, pixels worth matching.
    """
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
    num_depths = cfg.num_depths or _auto_num_depths(
        ref_intrinsics, src_intrinsics, ref_to_src, near, far, candidate, cfg
    )
    # Uniform in inverse depth: equal steps in disparity, which is what the parabola fit assumes.
    inverse_depths = torch.linspace(1.0 / z_max, 1.0 / z_min, num_depths, dtype=torch.float64, device=device)
    inverse_step = float(inverse_depths[1] - inverse_depths[0]) if num_depths > 1 else 0.0

    # Plane z = d in reference coordinates maps pixel p to K_s (R p_cam d + t) ~ A p + b / d.
    pixels = pixel_grid(height, width, dtype=torch.float64, device=device)
    homogeneous = torch.cat([pixels, torch.ones_like(pixels[..., :1])], dim=-1)
    rotation, translation = ref_to_src[:, :3, :3], ref_to_src[:, :3, 3]
    a_matrix = src_intrinsics @ rotation @ torch.linalg.inv(ref_intrinsics)  # (S, 3, 3)
    b_vector = (src_intrinsics @ translation[..., None])[..., 0]  # (S, 3)
    rotated = torch.einsum("sij,hwj->shwi", a_matrix, homogeneous).float()  # (S, H, W, 3)
    b_vector = b_vector.float()

    window = cfg.window
    ref_mean = box_filter(reference[None], window)[0]
    ref_var = (box_filter((reference**2)[None], window)[0] - ref_mean**2).clamp_min(0)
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
        moments = box_filter(torch.cat([warped, warped * warped, warped * reference]), window)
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


def window_offsets(
    window: int,
    dilation: int,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Pixel offsets (window*window, 2) as (dx, dy) of a square window with the given sample spacing."""
    half = window // 2
    steps = torch.arange(-half, half + 1, dtype=dtype, device=device) * dilation
    dy, dx = torch.meshgrid(steps, steps, indexing="ij")
    return torch.stack([dx.reshape(-1), dy.reshape(-1)], dim=-1)


def window_corners(window: int) -> list[int]:
    """Indices of the four corner samples in ``window_offsets`` order."""
    last = window - 1
    return [0, last, last * window, window * window - 1]


def slanted_window_ncc(
    weights: torch.Tensor,
    weighted_ref: torch.Tensor,
    ref_norm: torch.Tensor,
    sources: torch.Tensor,
    projected_rays: torch.Tensor,
    src_offsets: torch.Tensor,
    depth_ratio: torch.Tensor,
    inverse_depth: torch.Tensor,
    corners: list[int],
) -> torch.Tensor:
    """ZNCC of reference windows against sources warped through each pixel's own slanted plane, for K
    plane hypotheses at once (few large tensor operations: many small ones stall on busy CPUs).

    A window sample q of pixel p lies on p's plane at depth z_q = depth_ratio[p, q] / inverse_depth[k, p]
    (the plane through p's point at that inverse depth), and lands at K_s (R z_q ray_q + t) in source s,
    i.e. z_q * projected_rays[s] + src_offsets[s].
    weights: (P, Q) sample weights summing to 1 per pixel; weighted_ref: (P, Q) the weights times the
    reference intensities minus their weighted mean; ref_norm: (P,) the reference's weighted std;
    sources: (S, H', W'); projected_rays: (S, P, Q, 3) K_s R ray_q; src_offsets: (S, 3) K_s t;
    depth_ratio: (P, Q) shared by all hypotheses, or (K, P, Q) when each hypothesis has its own normal;
    inverse_depth: (K, P); corners: the window's corner sample indices (a plane maps the square window to a
    convex quadrilateral, so its corners decide whether it stays inside).
    Returns (S, K, P), -1 where a window leaves a source or crosses behind a camera.
    """
    num_src, src_h, src_w = sources.shape
    num_hyp, num_pix = inverse_depth.shape
    samples = weights.shape[1]
    if depth_ratio.dim() == 2:
        depth_ratio = depth_ratio[None]
    # The source pixel of a sample is (z a + o) / (z c + o_z) with a = projected_rays, o = src_offsets; in
    # terms of w = 1 / z, (a + o w) / (c + o_z w): one (K, P, Q) tensor shared by all sources, and no
    # (K, P, Q, 3) intermediate (these element-wise passes, not the sampling, bound the speed on a CPU).
    w = inverse_depth[..., None] / depth_ratio  # (K, P, Q)
    plane_ok = (w[..., corners] > 0).all(dim=-1) & (w[..., corners] < 1e3).all(dim=-1)
    grid = torch.empty(num_hyp, num_pix, samples, 2, dtype=w.dtype, device=w.device)
    scores = []
    for s in range(num_src):
        ray_x, ray_y, ray_z = projected_rays[s].unbind(-1)  # (P, Q) each
        off_x, off_y, off_z = (float(v) for v in src_offsets[s])
        # grid_sample's normalised coordinates directly:
        # 2 u / W - 1 = ((2 a_x / W - c) + (2 o_x / W - o_z) w) / den.
        denominator = torch.add(ray_z, w, alpha=off_z)
        reciprocal = denominator.reciprocal()
        torch.mul(torch.add(ray_x * (2.0 / src_w) - ray_z, w, alpha=2.0 * off_x / src_w - off_z), reciprocal,
                  out=grid[..., 0])  # fmt: skip
        torch.mul(torch.add(ray_y * (2.0 / src_h) - ray_z, w, alpha=2.0 * off_y / src_h - off_z), reciprocal,
                  out=grid[..., 1])  # fmt: skip
        # Corners at least half a pixel inside the source.
        cu, cv = grid[..., corners, 0], grid[..., corners, 1]
        margin_u, margin_v = 1.0 - 1.0 / src_w, 1.0 - 1.0 / src_h
        inside = ((denominator[..., corners] > 1e-6 * w[..., corners]) & (cu.abs() <= margin_u)
                  & (cv.abs() <= margin_v)).all(-1)  # fmt: skip
        values = F.grid_sample(
            sources[s][None, None], grid.view(1, num_hyp * num_pix, samples, 2), mode="bilinear",
            padding_mode="border", align_corners=False,
        ).view(num_hyp, num_pix, samples)  # fmt: skip
        # Weighted ZNCC; with a (weighted) zero-mean reference the covariance needs no centring of v. The
        # per-pixel weighted sums are batched matrix products over the hypotheses.
        by_pixel = values.transpose(0, 1)  # (P, K, Q)
        mean = torch.bmm(by_pixel, weights[..., None])[..., 0].T  # (K, P)
        second = torch.bmm(by_pixel * by_pixel, weights[..., None])[..., 0].T
        cross = torch.bmm(by_pixel, weighted_ref[..., None])[..., 0].T
        # E[v^2] - E[v]^2 cancels in float32: a flat source window can come out with a variance of ~1e-9
        # and a covariance of rounding noise, a "correlation" of hundreds. A variance floor scores such
        # windows near 0, and the clamp keeps every score a correlation.
        variance = (second - mean * mean).clamp_min(MIN_WINDOW_VARIANCE)
        ncc = (cross / (variance.sqrt() * ref_norm.clamp_min(MIN_WINDOW_STD))).clamp(-1.0, 1.0)
        scores.append(torch.where(inside & plane_ok, ncc, -1.0))
    return torch.stack(scores)


@dataclass
class ReferenceWindows:
    """The reference side of a batch of P windows of Q samples each (see ``reference_windows``).

    rays: (P, Q, 3) the samples' camera rays (z = 1); centre_rays: (P, 3); weights: (P, Q) summing to 1;
    weighted_ref: (P, Q) weights times the intensities minus their weighted mean; ref_norm: (P,).
    """

    rays: torch.Tensor
    centre_rays: torch.Tensor
    weights: torch.Tensor
    weighted_ref: torch.Tensor
    ref_norm: torch.Tensor


def reference_windows(
    reference: torch.Tensor,
    rows: torch.Tensor,
    cols: torch.Tensor,
    offsets: torch.Tensor,
    spatial_weights: torch.Tensor,
    inverse_k: torch.Tensor,
    sigma_colour: float | None,
) -> ReferenceWindows:
    """Bilateral-weighted windows about pixels (rows, cols) (P,) of ``reference`` (H, W).

    offsets: (Q, 2) sample offsets (dx, dy); spatial_weights: (1, Q); inverse_k: (3, 3) the inverse
    intrinsics; sigma_colour: intensity scale of the bilateral weight (None or 0: spatial weight only).
    """
    height, width = reference.shape
    dtype = offsets.dtype
    centre = torch.stack([cols.to(dtype) + 0.5, rows.to(dtype) + 0.5], dim=-1)  # (P, 2)
    samples = centre[:, None] + offsets[None]  # (P, Q, 2)
    rays = torch.cat([samples, torch.ones_like(samples[..., :1])], dim=-1) @ inverse_k.T  # (P, Q, 3)
    centre_rays = torch.cat([centre, torch.ones_like(centre[:, :1])], dim=-1) @ inverse_k.T
    ref_grid = torch.stack(
        [samples[..., 0] * (2.0 / width) - 1.0, samples[..., 1] * (2.0 / height) - 1.0], -1
    )
    ref_values = F.grid_sample(
        reference[None, None], ref_grid[None], mode="bilinear", padding_mode="border", align_corners=False
    )[0, 0]
    # Bilateral weights (as in COLMAP's PatchMatch): samples unlike the centre pixel count less, so a
    # window straddling an occlusion edge is ruled by the centre's side and the edge does not fatten.
    weights = spatial_weights.expand_as(ref_values)
    if sigma_colour:
        contrast = ref_values - reference[rows, cols][:, None]
        weights = weights * torch.exp(-0.5 * (contrast / sigma_colour) ** 2)
    weights = weights / weights.sum(dim=1, keepdim=True)
    ref_centred = ref_values - (weights * ref_values).sum(dim=1, keepdim=True)
    weighted_ref = weights * ref_centred
    ref_norm = (weighted_ref * ref_centred).sum(dim=1).sqrt()
    return ReferenceWindows(rays, centre_rays, weights, weighted_ref, ref_norm)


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
    offsets = window_offsets(cfg.refine_window, cfg.refine_dilation, dtype=dtype, device=device)
    corners = window_corners(cfg.refine_window)
    spatial_sigma = max(1.0, (cfg.refine_window // 2) * cfg.refine_dilation)
    spatial_weights = torch.exp(-0.5 * (offsets**2).sum(-1) / spatial_sigma**2)[None]  # (1, Q)
    steps = torch.arange(-num_steps, num_steps + 1, dtype=dtype, device=device)
    top_k = max(1, min(cfg.top_k, sources.shape[0]))
    new_depth = depth.clone()
    new_score = torch.full_like(depth, -1.0)
    converged = torch.zeros_like(active)
    rows, cols = torch.nonzero(active, as_tuple=True)
    for start in range(0, rows.numel(), chunk):
        r, c = rows[start : start + chunk], cols[start : start + chunk]
        windows = reference_windows(reference, r, c, offsets, spatial_weights, inverse_k, cfg.sigma_colour)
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
        ncc = slanted_window_ncc(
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


def _auto_num_depths(
    ref_intrinsics: torch.Tensor,
    src_intrinsics: torch.Tensor,
    ref_to_src: torch.Tensor,
    near: torch.Tensor,
    far: torch.Tensor,
    candidate: torch.Tensor,
    cfg: PlaneSweepConfig,
) -> int:
    """Planes needed so that consecutive ones move a pixel by about ``depth_step_px`` in the sources."""
    rows, cols = torch.nonzero(candidate, as_tuple=True)
    stride = max(1, rows.numel() // 2000)
    rows, cols = rows[::stride], cols[::stride]
    pixels = torch.stack([cols + 0.5, rows + 0.5, torch.ones_like(rows, dtype=torch.float64)], dim=-1).to(
        torch.float64
    )
    rays = pixels @ torch.linalg.inv(ref_intrinsics).T  # z = 1
    spans = []
    for bound in (near[rows, cols], far[rows, cols]):
        cam = rays * bound[:, None]
        src = cam[None] @ ref_to_src[:, :3, :3].transpose(1, 2) + ref_to_src[:, None, :3, 3]
        pix = src @ src_intrinsics.transpose(1, 2)
        spans.append(pix[..., :2] / pix[..., 2:].clamp_min(1e-8))
    length = (spans[0] - spans[1]).norm(dim=-1).max()
    count = math.ceil(float(length) / cfg.depth_step_px) + 1
    return int(min(max(count, 16), cfg.max_depths))


def sweep_all_views(scene: Scene, cfg: PlaneSweepConfig) -> dict:
    """Depth maps of every view of ``scene`` (already restricted to the views to use): fronto-parallel
    sweep, then slanted-window refinement, then confidence filtering.

    Returns a dict with depth, score (N, H, W) float32, valid (N, H, W) bool, sources (list of lists),
    num_depths (list of ints), images, intrinsics, scene_to_camera, all on the sweep device.
    """
    from sparsecraft.mvs.normals import normals_from_depth, smooth_depth

    device = torch.device(cfg.device) if cfg.device else scene.images.device
    images = scene.images.to(device=device, dtype=torch.float32)
    gray = to_gray(images)
    intrinsics = scene.intrinsics.to(device=device, dtype=torch.float64)
    scene_to_camera = scene.scene_to_camera.to(device=device, dtype=torch.float64)
    camera_to_scene = invert_rigid(scene_to_camera)
    num_views, height, width = gray.shape
    identity = torch.eye(4, dtype=torch.float32, device=device)
    sources = select_sources(scene.camera_centres_scene.to(device), cfg.num_sources)
    masks = scene.masks.to(device) if (cfg.use_masks and scene.masks is not None) else None
    # Large images are swept at a reduced size (the sweep's cost grows with pixels times planes) and
    # refined at full size, with one more halving refinement pass per halving of the sweep's size.
    factor = math.ceil(max(height, width) / cfg.sweep_max_size) if cfg.sweep_max_size else 1
    sweep_h, sweep_w = round(height / factor), round(width / factor)
    sweep_gray = (
        F.interpolate(gray[:, None], size=(sweep_h, sweep_w), mode="area")[:, 0] if factor > 1 else gray
    )
    sweep_k = resized_intrinsics(intrinsics, (sweep_h, sweep_w), (height, width))
    iterations = cfg.refine_iterations + (math.ceil(math.log2(factor)) if factor > 1 else 0)
    texture = window_std(gray, cfg.window)
    depths, scores, valids, counts = [], [], [], []
    timings = {"sweep_seconds": 0.0, "refine_seconds": 0.0}
    for ref in range(num_views):
        started = time.perf_counter()
        near, far, hit = sphere_depth_range(intrinsics[ref], scene_to_camera[ref], height, width, cfg.radius)
        candidate = hit if masks is None else hit & masks[ref]
        src = sources[ref]
        ref_to_src = scene_to_camera[src] @ camera_to_scene[ref]
        if factor > 1:
            near_s, far_s, hit_s = sphere_depth_range(
                sweep_k[ref], scene_to_camera[ref], sweep_h, sweep_w, cfg.radius
            )
            if masks is not None:
                small = F.interpolate(masks[ref][None, None].float(), size=(sweep_h, sweep_w), mode="area")
                hit_s = hit_s & (small[0, 0] > 0)
            coarse = plane_sweep_depth(
                sweep_gray[ref],
                sweep_gray[src],
                sweep_k[ref],
                sweep_k[src],
                ref_to_src,
                near_s,
                far_s,
                hit_s,
                cfg,
            )

            def upsample(tensor: torch.Tensor) -> torch.Tensor:
                return F.interpolate(tensor[None, None].float(), size=(height, width), mode="nearest")[0, 0]

            depth, score = upsample(coarse.depth), upsample(coarse.score)
            coarse_ok = upsample(coarse.valid) > 0.5
            coarse_ok &= candidate & (texture[ref] >= cfg.min_texture_std) & (depth >= near) & (depth <= far)
        else:
            coarse = plane_sweep_depth(
                gray[ref], gray[src], intrinsics[ref], intrinsics[src], ref_to_src, near, far, candidate, cfg
            )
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
        "sources": sources,
        "num_depths": counts,
        "images": images,
        "intrinsics": intrinsics,
        "scene_to_camera": scene_to_camera,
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
    camera_to_scene = invert_rigid(sweep["scene_to_camera"])
    normals, normals_ok = [], []
    for view in range(depth.shape[0]):
        smoothed = smooth_depth(depth[view], valid[view], cfg.depth_smoothing, cfg.max_relative_depth)
        n, ok = normals_from_depth(
            smoothed, valid[view], sweep["intrinsics"][view], camera_to_scene[view].float(),
            step=cfg.normal_step, max_relative_step=cfg.max_relative_depth,
        )  # fmt: skip
        normals.append(n)
        normals_ok.append(ok)
    normals_seconds = time.perf_counter() - fusion_started
    info = {"num_depths": sweep["num_depths"], "sources": sweep["sources"], **sweep["timings"]}
    result = fused_cloud(
        depth, valid, torch.stack(normals), torch.stack(normals_ok), sweep["images"], sweep["intrinsics"],
        sweep["scene_to_camera"], cfg, info,
    )  # fmt: skip
    result["info"]["fusion_seconds"] += round(normals_seconds, 3)
    return result


def fused_cloud(
    depth: torch.Tensor,
    valid: torch.Tensor,
    normals: torch.Tensor,
    normals_valid: torch.Tensor,
    images: torch.Tensor,
    intrinsics: torch.Tensor,
    scene_to_camera: torch.Tensor,
    cfg: DenseStereoConfig,
    info: dict,
) -> dict:
    """A dense backend's result: the depth maps fused with ``cfg``'s consistency settings (arguments as in
    ``sparsecraft.mvs.fusion.fuse_depth_maps``). Returns points, normals, colours (M, 3) on the CPU, info
    (``info`` plus valid pixel counts, voxel size, fusion time), depth and valid."""
    from sparsecraft.mvs.fusion import fuse_depth_maps

    started = time.perf_counter()
    fused = fuse_depth_maps(
        depth, valid, normals, normals_valid, images, intrinsics, scene_to_camera,
        max_reproj_px=cfg.max_reproj_px, max_relative_depth=cfg.max_relative_depth,
        min_consistent=cfg.min_consistent, voxel_size=cfg.voxel_size,
    )  # fmt: skip
    return {
        "points": fused["points"].cpu(),
        "normals": fused["normals"].cpu(),
        "colours": fused["colours"].cpu(),
        "info": {
            "valid_pixels": [int(v.sum()) for v in valid],
            **info,
            "voxel_size": fused["voxel_size"],
            "fusion_seconds": round(time.perf_counter() - started, 3),
        },
        "depth": depth,
        "valid": valid,
    }
