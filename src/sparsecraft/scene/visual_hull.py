"""Visual hulls from object masks: carving a voxel grid and rendering it back into the views.

The grid covers the cube [-radius, radius]^3 of the scene frame with R^3 voxels indexed [ix, iy, iz];
voxel i's centre is -radius + (i + 0.5) * 2 radius / R on each axis.
"""

from __future__ import annotations

import torch

from sparsecraft.render.marching import ray_aabb_intersect
from sparsecraft.scene.cameras import invert_rigid, pixel_grid, rays_from_pixels


def voxel_centres(
    resolution: int,
    radius: float = 1.0,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Voxel centres (R, R, R, 3), indexed [ix, iy, iz]."""
    voxel = 2.0 * radius / resolution
    ticks = -radius + (torch.arange(resolution, dtype=dtype, device=device) + 0.5) * voxel
    return torch.stack(torch.meshgrid(ticks, ticks, ticks, indexing="ij"), dim=-1)


def _to_pixels(
    points: torch.Tensor, intrinsics: torch.Tensor, scene_to_camera: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project points (P, 3) into one camera (intrinsics (3, 3), scene_to_camera (4, 4)).

    Returns pixels (P, 2) and depth (P,). A plain matmul: much faster than a batched one for one view.
    """
    camera = points @ scene_to_camera[:3, :3].T + scene_to_camera[:3, 3]
    depth = camera[:, 2]
    homogeneous = camera @ intrinsics.T
    safe = torch.where(depth.abs() < 1e-12, torch.full_like(depth, 1e-12), homogeneous[:, 2])
    return homogeneous[:, :2] / safe[:, None], depth


def in_visual_hull(
    points: torch.Tensor,
    masks: torch.Tensor,
    intrinsics: torch.Tensor,
    scene_to_camera: torch.Tensor,
    min_views: int = 1,
) -> torch.Tensor:
    """Which points lie in the visual hull of the masks.

    A point is in the hull when, in every view where it projects inside the image (in front of the
    camera), it lands on a mask pixel. Projecting outside an image does not carve (partial views don't
    cut the object), but a point must be seen by at least ``min_views`` views to be in the hull at all.
    With all-true masks this is the part of space that ``min_views`` cameras see.
    points: (P, 3); masks: (N, H, W) bool; intrinsics: (N, 3, 3); scene_to_camera: (N, 4, 4).
    Returns (P,) bool.
    """
    num_views, height, width = masks.shape
    points = points.float()
    # Only points that survived so far are projected into the next view: carving discards most early.
    alive = torch.arange(points.shape[0], device=points.device)
    seen = torch.zeros(points.shape[0], dtype=torch.int64, device=points.device)
    for view in range(num_views):
        pixels, depth = _to_pixels(points[alive], intrinsics[view].float(), scene_to_camera[view].float())
        cols = torch.floor(pixels[:, 0]).long()
        rows = torch.floor(pixels[:, 1]).long()
        visible = (depth > 0) & (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
        on_mask = torch.zeros_like(visible)
        on_mask[visible] = masks[view][rows[visible], cols[visible]]
        seen[alive] += visible.long()
        alive = alive[on_mask | ~visible]
    inside = torch.zeros(points.shape[0], dtype=torch.bool, device=points.device)
    inside[alive] = seen[alive] >= min_views
    return inside


def carve_visual_hull(
    masks: torch.Tensor,
    intrinsics: torch.Tensor,
    scene_to_camera: torch.Tensor,
    resolution: int = 64,
    radius: float = 1.0,
    min_views: int = 1,
) -> torch.Tensor:
    """The voxels of the grid whose centres are in the visual hull (:func:`in_visual_hull`).

    masks: (N, H, W) bool; intrinsics: (N, 3, 3); scene_to_camera: (N, 4, 4). Returns (R, R, R) bool.
    """
    centres = voxel_centres(resolution, radius, dtype=torch.float32, device=masks.device).reshape(-1, 3)
    inside = in_visual_hull(centres, masks, intrinsics, scene_to_camera, min_views)
    return inside.reshape(resolution, resolution, resolution)


def first_occupied_points(
    occupancy: torch.Tensor,
    rays: tuple[torch.Tensor, torch.Tensor],
    radius: float = 1.0,
    steps_per_voxel: int = 2,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Where rays first enter an occupied voxel of the grid (e.g. a carved visual hull).

    occupancy: (R, R, R) bool; rays: origins and unit directions, each (P, 3). Each ray is marched through
    the cube [-radius, radius]^3 in steps of 1 / ``steps_per_voxel`` voxel, so a hit is found to within
    that step. Returns the first occupied sample (P, 3) (the origin where there is none) and hit (P,) bool.
    """
    origins, directions = rays
    resolution = occupancy.shape[0]
    voxel = 2.0 * radius / resolution
    near, far, crosses = ray_aabb_intersect(origins, directions, radius)
    step = voxel / steps_per_voxel
    first = origins.clone()
    hit = torch.zeros(origins.shape[0], dtype=torch.bool, device=origins.device)
    if origins.shape[0] == 0:
        return first, hit
    distance = near.clone()
    num_steps = int(torch.ceil((far - near).clamp_min(0.0).max() / step).item()) + 1
    # One step of every ray at a time: memory stays at a few (P, 3) tensors however long the rays are.
    for _ in range(num_steps):
        active = crosses & ~hit & (distance <= far)
        if not bool(active.any()):
            break
        points = origins + distance[:, None] * directions
        cells = torch.floor((points + radius) / voxel).long().clamp(0, resolution - 1)
        occupied = active & occupancy[cells[:, 0], cells[:, 1], cells[:, 2]]
        first[occupied] = points[occupied]
        hit |= occupied
        distance = distance + step
    return first, hit


def surface_voxels(occupancy: torch.Tensor) -> torch.Tensor:
    """Occupied voxels with at least one empty (or out-of-grid) 6-neighbour. occupancy: (R, R, R) bool.

    Returns their indices (V, 3). A ray from outside the grid enters the occupied set through one of them,
    so they alone determine the silhouette.
    """
    padded = torch.nn.functional.pad(occupancy.float()[None, None], (1, 1, 1, 1, 1, 1))[0, 0] > 0.5
    interior = occupancy.clone()
    for axis in range(3):
        for shift in (-1, 1):
            interior &= torch.roll(padded, shifts=shift, dims=axis)[1:-1, 1:-1, 1:-1]
    return (occupancy & ~interior).nonzero()


def _expand_boxes(low: torch.Tensor, size: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Enumerate the pixels of V integer boxes. low, size: (V, 2) (x, y) int64, size >= 0.

    Returns box index (M,) and pixel (x, y) (M, 2) of every pixel of every box.
    """
    counts = size[:, 0] * size[:, 1]
    box = torch.repeat_interleave(torch.arange(low.shape[0], device=low.device), counts)
    first = torch.cumsum(counts, dim=0) - counts
    local = torch.arange(box.shape[0], device=low.device) - first[box]
    columns = size[box, 0]
    return box, torch.stack([low[box, 0] + local % columns, low[box, 1] + local // columns], dim=-1)


def render_hull_masks(
    occupancy: torch.Tensor,
    intrinsics: torch.Tensor,
    scene_to_camera: torch.Tensor,
    height: int,
    width: int,
    radius: float = 1.0,
    max_pairs: int = 4_000_000,
) -> torch.Tensor:
    """Silhouettes of the union of occupied voxel cubes, exact per pixel centre.

    Each surface voxel's cube is projected (8 corners) to a pixel bounding box; every pixel centre in
    that box gets its ray tested against the cube (slab test). Cube faces lie halfway between occupied
    and empty voxel centres; on slanted surfaces the staircase of cubes makes the silhouette up to about
    half a voxel larger than a smooth surface through those midpoints. Voxels with a corner behind a
    camera are skipped in that view (cameras are expected outside the grid).
    occupancy: (R, R, R) bool; intrinsics: (N, 3, 3); scene_to_camera: (N, 4, 4). Returns (N, H, W) bool.
    """
    resolution = occupancy.shape[0]
    device = occupancy.device
    num_views = intrinsics.shape[0]
    masks = torch.zeros(num_views, height * width, dtype=torch.bool, device=device)
    cells = surface_voxels(occupancy)
    if cells.numel() == 0:
        return masks.reshape(num_views, height, width)
    voxel = 2.0 * radius / resolution
    # float32 throughout: pixel coordinates and ray parameters need far less than its precision.
    low_corner = -radius + cells.float() * voxel  # (V, 3)
    offsets = torch.tensor(
        [[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=torch.float32, device=device
    )
    corners = (low_corner[:, None] + voxel * offsets[None]).reshape(-1, 3)
    pixel_centres = pixel_grid(height, width, dtype=torch.float32, device=device).reshape(-1, 2)
    image_limit = torch.tensor([width - 1.0, height - 1.0], device=device)
    for view in range(num_views):
        K = intrinsics[view].float()
        extrinsics = scene_to_camera[view].float()
        pixels, depth = _to_pixels(corners, K, extrinsics)
        pixels, depth = pixels.reshape(-1, 8, 2), depth.reshape(-1, 8)
        in_front = (depth > 1e-6).all(dim=1)
        # Pixel centres x + 0.5 inside [min, max] <=> x in [ceil(min - 0.5), floor(max - 0.5)].
        first = torch.ceil(pixels.amin(dim=1) - 0.5).clamp(min=0)
        last = torch.floor(pixels.amax(dim=1) - 0.5)
        last = torch.minimum(last, image_limit)
        size = (last - first + 1).clamp(min=0)
        size[~in_front] = 0
        origins, directions = rays_from_pixels(pixel_centres, K, invert_rigid(extrinsics))
        # Per-pixel inverse directions and per-voxel offsets from the camera, so each (pixel, cube) pair
        # costs two gathers and a few multiply-adds.
        inverse_directions = 1.0 / torch.where(
            directions.abs() < 1e-12, torch.full_like(directions, 1e-12), directions
        )
        offset_from_camera = low_corner - origins[0]
        group_end = torch.cumsum(size[:, 0] * size[:, 1], dim=0)
        start = 0
        while start < cells.shape[0]:
            base = int(group_end[start - 1].item()) if start > 0 else 0
            stop = max(int(torch.searchsorted(group_end, base + max_pairs, right=True).item()), start + 1)
            chosen = slice(start, stop)
            box, pixel = _expand_boxes(first[chosen].long(), size[chosen].long())
            start = stop
            if box.numel() == 0:
                continue
            flat = pixel[:, 1] * width + pixel[:, 0]
            inverse = inverse_directions[flat]
            t0 = offset_from_camera[chosen][box] * inverse
            t1 = t0 + voxel * inverse
            near = torch.minimum(t0, t1).amax(dim=-1).clamp_min(0.0)
            far = torch.maximum(t0, t1).amin(dim=-1)
            masks[view, flat[far >= near]] = True
    return masks.reshape(num_views, height, width)


def mask_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Intersection over union of bool masks over their last two dims. a, b: (..., H, W). Returns (...).

    Two empty masks have IoU 1.
    """
    a, b = a.bool(), b.bool()
    intersection = (a & b).sum(dim=(-2, -1)).double()
    union = (a | b).sum(dim=(-2, -1)).double()
    return torch.where(union > 0, intersection / union.clamp_min(1.0), torch.ones_like(union))
