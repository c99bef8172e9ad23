"""Multi-view-consistent fusion of depth maps into one oriented, coloured point cloud.

A reference pixel's point is kept when at least ``min_consistent`` other views' depth maps reproduce it
(forward-backward reprojection within ``max_reproj_px`` and relative depth within ``max_relative_depth``).
The kept point, normal and colour are the means over the reference and its consistent views, so colours are
averaged over the views that see the point (consistency doubles as the depth visibility test). Duplicates
that several reference views produce are merged on a voxel grid.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from sparsecraft.mvs.normals import backproject_depth
from sparsecraft.scene.cameras import CameraViews, invert_rigid


def _project(
    points: torch.Tensor, intrinsics: torch.Tensor, scene_to_camera: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """points: (P, 3); intrinsics: (3, 3); scene_to_camera: (4, 4). Returns pixels (P, 2), depth (P,)."""
    cam = points @ scene_to_camera[:3, :3].T + scene_to_camera[:3, 3]
    pix = cam @ intrinsics.T
    depth = cam[:, 2]
    return pix[:, :2] / depth.clamp_min(1e-8)[:, None], depth


def _sample_bilinear(image: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
    """image: (H, W, C); pixels: (P, 2) continuous (x, y). Returns (P, C)."""
    height, width = image.shape[:2]
    grid = torch.stack([pixels[:, 0] * (2.0 / width) - 1.0, pixels[:, 1] * (2.0 / height) - 1.0], dim=-1)
    sampled = F.grid_sample(
        image.permute(2, 0, 1)[None], grid[None, None].to(image.dtype), mode="bilinear",
        padding_mode="border", align_corners=False,
    )  # fmt: skip
    return sampled[0, :, 0].T


def fuse_depth_maps(
    depth: torch.Tensor,
    valid: torch.Tensor,
    normals: torch.Tensor,
    normals_valid: torch.Tensor,
    images: torch.Tensor,
    cameras: CameraViews,
    max_reproj_px: float = 1.0,
    max_relative_depth: float = 0.01,
    min_consistent: int = 1,
    voxel_size: float | None = None,
) -> dict:
    """Fuse per-view depth maps.

    depth: (N, H, W); valid: (N, H, W) bool; normals: (N, H, W, 3) scene frame; normals_valid: (N, H, W);
    images: (N, H, W, 3) in [0, 1]; cameras: the N views as tensors, intrinsics (N, 3, 3) and
    scene_to_camera (N, 4, 4), of the depth maps' size.
    Returns dict with points, normals, colours (M, 3) float32, num_views (M,) the number of views that
    agreed on each point, voxel_size used, and footprint, the median pixel footprint (``median_footprint``).
    """
    num_views, height, width = depth.shape
    dtype = torch.float32
    depth = depth.to(dtype)
    intrinsics = cameras.intrinsics.to(dtype)
    scene_to_camera = cameras.scene_to_camera.to(dtype)
    camera_to_scene = invert_rigid(scene_to_camera)
    all_points, all_normals, all_colours, all_counts = [], [], [], []
    for ref in range(num_views):
        rows, cols = torch.nonzero(valid[ref], as_tuple=True)
        if rows.numel() == 0:
            continue
        ref_points = backproject_depth(depth[ref], intrinsics[ref], camera_to_scene[ref])[rows, cols]
        ref_pixels = torch.stack([cols, rows], dim=-1).to(dtype) + 0.5
        ref_depth = depth[ref, rows, cols]
        point_sum = ref_points.clone()
        colour_sum = images[ref, rows, cols].to(dtype).clone()
        normal_ok = normals_valid[ref, rows, cols]
        normal_sum = torch.where(normal_ok[:, None], normals[ref, rows, cols].to(dtype), 0.0)
        count = torch.ones_like(ref_depth)
        consistent_views = torch.zeros_like(ref_depth)
        for other in range(num_views):
            if other == ref:
                continue
            pixels, _ = _project(ref_points, intrinsics[other], scene_to_camera[other])
            col = torch.floor(pixels[:, 0]).long()
            row = torch.floor(pixels[:, 1]).long()
            inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
            col_c, row_c = col.clamp(0, width - 1), row.clamp(0, height - 1)
            other_depth = depth[other, row_c, col_c]
            other_ok = inside & valid[other, row_c, col_c]
            # Back-project the other view's own estimate at that pixel and send it back to the reference.
            other_pix = torch.stack([col_c, row_c], dim=-1).to(dtype) + 0.5
            ray = (
                torch.cat([other_pix, torch.ones_like(other_pix[:, :1])], dim=-1)
                @ torch.linalg.inv(intrinsics[other]).T
            )
            other_points = (ray * other_depth[:, None]) @ camera_to_scene[other, :3, :3].T + camera_to_scene[
                other, :3, 3
            ]
            back_pixels, back_depth = _project(other_points, intrinsics[ref], scene_to_camera[ref])
            reproj = (back_pixels - ref_pixels).norm(dim=-1)
            depth_error = (back_depth - ref_depth).abs() / ref_depth
            agree = other_ok & (reproj <= max_reproj_px) & (depth_error <= max_relative_depth)
            weight = agree.to(dtype)
            point_sum += other_points * weight[:, None]
            colour_sum += _sample_bilinear(images[other].to(dtype), pixels) * weight[:, None]
            other_normal_ok = agree & normals_valid[other, row_c, col_c]
            normal_sum += torch.where(other_normal_ok[:, None], normals[other, row_c, col_c].to(dtype), 0.0)
            count += weight
            consistent_views += weight
        keep = consistent_views >= min_consistent
        normal_norm = normal_sum.norm(dim=-1)
        keep &= normal_norm > 1e-6
        all_points.append(point_sum[keep] / count[keep, None])
        all_colours.append(colour_sum[keep] / count[keep, None])
        all_normals.append(normal_sum[keep] / normal_norm[keep, None])
        all_counts.append(count[keep])
    if not all_points:
        empty = torch.zeros(0, 3, dtype=dtype)
        return {
            "points": empty,
            "normals": empty,
            "colours": empty,
            "num_views": empty[:, 0],
            "voxel_size": 0.0,
            "footprint": 0.0,
        }
    points = torch.cat(all_points)
    normals_out = torch.cat(all_normals)
    colours = torch.cat(all_colours)
    counts = torch.cat(all_counts)
    footprint = float(median_footprint(depth, valid, intrinsics))
    if voxel_size is None:
        voxel_size = 0.5 * footprint
    if voxel_size > 0 and len(points) > 0:
        points, normals_out, colours, counts = voxel_merge(points, normals_out, colours, counts, voxel_size)
    return {
        "points": points,
        "normals": normals_out,
        "colours": colours,
        "num_views": counts,
        "voxel_size": voxel_size,
        "footprint": footprint,
    }


def median_footprint(depth: torch.Tensor, valid: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """Median size of a pixel on the surface (depth / focal length) over all valid pixels.

    depth, valid: (N, H, W); intrinsics: (N, 3, 3). Returns a scalar tensor.
    """
    focal = 0.5 * (intrinsics[:, 0, 0] + intrinsics[:, 1, 1])
    footprint = depth / focal[:, None, None]
    selected = footprint[valid]
    if selected.numel() == 0:
        return torch.tensor(0.0)
    return selected.median()


def voxel_merge(
    points: torch.Tensor,
    normals: torch.Tensor,
    colours: torch.Tensor,
    weights: torch.Tensor,
    voxel_size: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Merge points falling in the same voxel into their weighted mean (normals re-normalised).

    points, normals, colours: (M, 3); weights: (M,). Returns the merged four arrays (K, ...).
    """
    keys = torch.floor(points / voxel_size).long()
    unique, inverse = torch.unique(keys, dim=0, return_inverse=True)
    total = torch.zeros(len(unique), dtype=points.dtype, device=points.device).index_add_(0, inverse, weights)

    def mean(values: torch.Tensor) -> torch.Tensor:
        summed = torch.zeros(len(unique), values.shape[1], dtype=values.dtype, device=values.device)
        summed.index_add_(0, inverse, values * weights[:, None])
        return summed / total[:, None]

    merged_normals = mean(normals)
    merged_normals = merged_normals / merged_normals.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return mean(points), merged_normals, mean(colours), total


def dominant_plane(
    points: torch.Tensor, tolerance: float, iterations: int = 1024, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The plane most points of a cloud lie on: RANSAC over ``iterations`` random point triples, the
    winner refined twice by least squares over its inliers.

    points: (M, 3), M >= 3. Returns (unit normal (3,), offset (), inliers (M,) bool), where
    ``|points @ normal + offset| < tolerance`` marks the inliers (none, and a zero normal, when every
    drawn triple is collinear).
    """
    generator = torch.Generator().manual_seed(seed)
    triples = points[torch.randint(points.shape[0], (iterations, 3), generator=generator).to(points.device)]
    normals = torch.linalg.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    length = normals.norm(dim=-1)
    proper = length > 1e-12
    if not proper.any():  # every triple collinear: the cloud is a line or a point, no plane and no inlier
        zeros = torch.zeros(3, dtype=points.dtype, device=points.device)
        return zeros, zeros[0], torch.zeros(points.shape[0], dtype=torch.bool, device=points.device)
    normals = normals[proper] / length[proper, None]
    offsets = -(normals * triples[proper, 0]).sum(dim=-1)
    # Counted in slices of candidates: (candidates, M) distances at once would be 1024 x M floats.
    counts = torch.cat(
        [
            ((points @ normal_slice.T + offset_slice).abs() < tolerance).sum(dim=0)
            for normal_slice, offset_slice in zip(normals.split(64), offsets.split(64), strict=True)
        ]
    )
    best = int(counts.argmax())
    normal, offset = normals[best], offsets[best]
    inliers = (points @ normal + offset).abs() < tolerance
    for _ in range(2):
        if int(inliers.sum()) < 3:
            break
        centre = points[inliers].mean(dim=0)
        normal = torch.linalg.svd(points[inliers] - centre, full_matrices=False).Vh[-1]
        offset = -(normal @ centre)
        inliers = (points @ normal + offset).abs() < tolerance
    return normal, offset, inliers


def snap_to_dominant_plane(
    points: torch.Tensor,
    normals: torch.Tensor,
    tolerance: float,
    min_share: float,
    support_share: float = 0.9,
    seed: int = 0,
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Project the points within ``tolerance`` of the cloud's dominant plane onto it, their normals set to
    the plane's (on the side each normal faced), when that plane is the support of the rest: it holds at
    least ``min_share`` of the points and at least ``support_share`` of the others lie on one side of it.
    That is the table or ground an object stands on, whose stereo depth noise would otherwise leave
    points above and below it; a plane through the object (a wall, a facade) is left alone. Points
    farther than ``tolerance`` are untouched, so no point moves by more.

    points, normals: (M, 3). Returns (points, normals, number of points snapped).
    """
    if points.shape[0] < 3 or not tolerance > 0:
        return points, normals, 0
    normal, offset, inliers = dominant_plane(points, tolerance, seed=seed)
    snapped = int(inliers.sum())
    if snapped < 3 or snapped < min_share * points.shape[0]:
        return points, normals, 0
    above = float(((points[~inliers] @ normal + offset) > 0).float().mean()) if snapped < len(points) else 1.0
    if max(above, 1.0 - above) < support_share:
        return points, normals, 0
    distance = points[inliers] @ normal + offset
    points, normals = points.clone(), normals.clone()
    points[inliers] -= distance[:, None] * normal
    side = torch.where(normals[inliers] @ normal < 0, -1.0, 1.0).to(normals.dtype)
    normals[inliers] = side[:, None] * normal
    return points, normals, snapped
