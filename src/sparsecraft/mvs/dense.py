"""What the built-in dense stereo backends (``planesweep``, ``patchmatch``) share: their common settings,
the image and camera helpers (gray levels, box filters, source selection, the depth range the unit sphere
allows), the bilateral slanted-window ZNCC both score with, and the fusion tail that turns their depth maps
into one cloud (``sparsecraft.mvs.fusion``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F

from sparsecraft.cpp_extensions import load_cpp_extension
from sparsecraft.mvs.cloud import BackendConfig
from sparsecraft.scene.cameras import CameraViews, invert_rigid, pixel_grid, xy_grid

if TYPE_CHECKING:
    from sparsecraft.scene.scene import Scene

# Windows whose weighted intensity variance is below this (intensities in [0, 1]) carry no texture to match.
MIN_WINDOW_VARIANCE = 1e-5
MIN_WINDOW_STD = MIN_WINDOW_VARIANCE**0.5


@dataclass
class DenseStereoConfig(BackendConfig):
    """Settings shared by the built-in dense stereo backends (``planesweep``, ``patchmatch``), beyond those
    of every backend (BackendConfig).

    min_texture_std: reference windows whose intensity standard deviation is below this (intensities in
        [0, 1]) are textureless and rejected.
    max_reproj_px / max_relative_depth / min_consistent: geometric consistency of the fusion, a pixel's
        point must be reproduced by at least ``min_consistent`` other views' depth maps within these
        tolerances. voxel_size: duplicate-merging voxel in scene units; None uses half the median pixel
        footprint.
    window: side (odd, pixels) of the square ZNCC window a backend matches with, and of the texture test
        (``min_texture_std``). top_k: sources averaged per pixel, the best ones (each backend caps it).
    sigma_colour: bilateral weighting of the slanted-window ZNCC (``reference_windows``) by intensity
        difference to the centre pixel (intensities in [0, 1]; None or 0: only the Gaussian spatial weight).
    plane_snap_px: points within this many (median) pixel footprints of the fused cloud's dominant plane
        are projected onto it (normals too), when that plane holds at least ``plane_min_share`` of the
        points and ``plane_support_share`` of the others lie on one side of it, i.e. it is what the
        object stands on (``sparsecraft.mvs.fusion.snap_to_dominant_plane``); None or 0: off. The
        stereo's depth noise on that ground is about a pixel footprint (0.9 mm on spot_dtu at 400x300):
        the points it put above the ground counted against the object there, and snapping within 1.5 px
        took the cloud's visible Chamfer from 5.37 to 3.81 mm (views 25,22,28) and from 3.81 to 2.14 mm
        (23,24,33); 0.75 / 1.0 / 2.0 px gave 4.14 / 3.98 / 3.74 and 2.75 / 2.43 / 2.08 mm.
    use_masks: restrict to the scene's masks.
    device: torch device; None uses the scene images' device.
    num_threads: torch CPU threads while the backend runs; None: torch's setting capped to the cores idle
        right now (at least 1), because multi-threaded tensor operations stall badly on CPUs that other
        busy processes share (measured: 120 s with 2 threads vs 19 s with 1 on a loaded 2-core machine).
    """

    min_texture_std: float = 0.005
    max_reproj_px: float = 1.0
    max_relative_depth: float = 0.01
    min_consistent: int = 1
    voxel_size: float | None = None
    window: int = 7
    top_k: int = 2
    sigma_colour: float | None = 0.2
    plane_snap_px: float | None = 1.5
    plane_min_share: float = 0.15
    plane_support_share: float = 0.9
    use_masks: bool = False
    device: str | None = None
    num_threads: int | None = None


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


def window_offsets(
    window: int,
    dilation: int,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Pixel offsets (window*window, 2) as (dx, dy) of a square window with the given sample spacing."""
    half = window // 2
    steps = torch.arange(-half, half + 1, dtype=dtype, device=device) * dilation
    return xy_grid(steps, steps).reshape(-1, 2)


def window_corners(window: int) -> list[int]:
    """Indices of the four corner samples in ``window_offsets`` order."""
    last = window - 1
    return [0, last, last * window, window * window - 1]


def weighted_window(
    window: int, dilation: int, dtype: torch.dtype, device: torch.device | str | None
) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
    """A scoring window: its offsets (Q, 2) (``window_offsets``), Gaussian spatial weights (1, Q) whose
    sigma is the window's half width in pixels (at least 1), and its corners (``window_corners``)."""
    offsets = window_offsets(window, dilation, dtype=dtype, device=device)
    spatial_sigma = max(1.0, (window // 2) * dilation)
    spatial_weights = torch.exp(-0.5 * (offsets**2).sum(-1) / spatial_sigma**2)[None]
    return offsets, spatial_weights, window_corners(window)


NCC_SOURCE = Path(__file__).with_name("csrc") / "slanted_ncc_cpu.cpp"


def ncc_load() -> tuple[ModuleType | None, str]:
    """The C++ slanted-window ZNCC (``csrc/slanted_ncc_cpu.cpp``), built on first call and cached, or
    None and why it cannot be built here."""
    return load_cpp_extension("sparsecraft_slanted_ncc_cpu", NCC_SOURCE)


def ncc_extension() -> ModuleType | None:
    """The compiled ZNCC extension; None where it cannot be built (the torch function is used there)."""
    return ncc_load()[0]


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
    kernel: str = "auto",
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
    kernel: "auto" computes float32 CPU tensors with the C++ extension where it is built (one pass per
    window, none of the (K, P, Q) intermediates below, which bound this function's speed: PatchMatch
    1.76x faster end to end), "torch" always with the torch operations, the reference.
    """
    if kernel not in ("auto", "torch"):
        raise ValueError(f"slanted_window_ncc: kernel must be 'auto' or 'torch', got {kernel!r}")
    on_cpu = sources.device.type == "cpu" and sources.dtype == torch.float32
    extension = ncc_extension() if kernel == "auto" and on_cpu else None
    if extension is not None:
        return extension.slanted_ncc(
            weights, weighted_ref, ref_norm, sources, projected_rays, src_offsets,
            depth_ratio[None] if depth_ratio.dim() == 2 else depth_ratio, inverse_depth, corners,
            MIN_WINDOW_VARIANCE, MIN_WINDOW_STD,
        )  # fmt: skip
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


@dataclass
class StereoViews:
    """A dense backend's views on its device: images (N, H, W, 3) float32 and their gray (N, H, W);
    intrinsics (N, 3, 3), scene_to_camera and camera_to_scene (N, 4, 4) float64; masks (N, H, W), None
    where the config does not use them or the scene has none; sources: each view's source views."""

    device: torch.device
    images: torch.Tensor
    gray: torch.Tensor
    intrinsics: torch.Tensor
    scene_to_camera: torch.Tensor
    camera_to_scene: torch.Tensor
    masks: torch.Tensor | None
    sources: list[list[int]]


def stereo_views(scene: Scene, cfg: DenseStereoConfig, num_sources: int) -> StereoViews:
    """``scene``'s views on ``cfg.device`` (None: the images' device), each with its ``num_sources``
    nearest views by viewing angle as sources (:func:`select_sources`)."""
    device = torch.device(cfg.device) if cfg.device else scene.images.device
    images = scene.images.to(device=device, dtype=torch.float32)
    scene_to_camera = scene.scene_to_camera.to(device=device, dtype=torch.float64)
    return StereoViews(
        device=device,
        images=images,
        gray=to_gray(images),
        intrinsics=scene.intrinsics.to(device=device, dtype=torch.float64),
        scene_to_camera=scene_to_camera,
        camera_to_scene=invert_rigid(scene_to_camera),
        masks=scene.masks.to(device) if (cfg.use_masks and scene.masks is not None) else None,
        sources=select_sources(scene.camera_centres_scene.to(device), num_sources),
    )


def fused_cloud(
    views: StereoViews,
    depth: torch.Tensor,
    valid: torch.Tensor,
    normals: torch.Tensor,
    normals_valid: torch.Tensor,
    cfg: DenseStereoConfig,
    info: dict,
) -> dict:
    """A dense backend's result: the depth maps of ``views`` fused with ``cfg``'s consistency settings
    (arguments as in ``sparsecraft.mvs.fusion.fuse_depth_maps``). Returns points, normals, colours (M, 3)
    on the CPU, info (``info`` plus valid pixel counts, voxel size, fusion time), depth and valid."""
    from sparsecraft.mvs.fusion import fuse_depth_maps, snap_to_dominant_plane

    started = time.perf_counter()
    height, width = depth.shape[1:]
    cameras = CameraViews(views.intrinsics, views.scene_to_camera, height, width)
    fused = fuse_depth_maps(
        depth, valid, normals, normals_valid, views.images, cameras,
        max_reproj_px=cfg.max_reproj_px, max_relative_depth=cfg.max_relative_depth,
        min_consistent=cfg.min_consistent, voxel_size=cfg.voxel_size,
    )  # fmt: skip
    points, point_normals, snapped = fused["points"], fused["normals"], 0
    if cfg.plane_snap_px:
        tolerance = cfg.plane_snap_px * fused["footprint"]
        points, point_normals, snapped = snap_to_dominant_plane(
            points, point_normals, tolerance, cfg.plane_min_share, cfg.plane_support_share
        )
    return {
        "points": points.cpu(),
        "normals": point_normals.cpu(),
        "colours": fused["colours"].cpu(),
        "info": {
            "valid_pixels": [int(v.sum()) for v in valid],
            **info,
            "voxel_size": fused["voxel_size"],
            "plane_snapped_points": snapped,
            "fusion_seconds": round(time.perf_counter() - started, 3),
        },
        "depth": depth,
        "valid": valid,
    }
