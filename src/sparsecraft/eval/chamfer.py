"""Point-set distances (Chamfer, precision/recall/F-score), mesh surface sampling and visibility.

Visibility is computed with our own z-buffer rasteriser (:func:`rasterize_first_hit`): for a pinhole
camera, the ray through a pixel centre hits a triangle lying in front of the camera exactly when the
pixel centre falls inside the triangle's projection, and the first hit is the one of smallest depth. So
a face-index buffer is the answer of ``intersects_first`` for one ray per pixel centre, without trimesh's
optional ray backends (embree, rtree; neither is a dependency). Triangles with a vertex at or behind
the camera plane are skipped: every mesh evaluated here lies in front of its cameras.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch
from scipy.spatial import cKDTree

from sparsecraft.errors import EvaluationError
from sparsecraft.scene.cameras import CameraViews

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

# Candidate (face, pixel) pairs handled at once by the rasteriser; bounds its memory (~100 MB).
RASTER_CHUNK = 1_000_000


def _points_array(points: torch.Tensor | ArrayLike, name: str) -> np.ndarray:
    if isinstance(points, torch.Tensor):
        points = points.detach().cpu().numpy()
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise EvaluationError(f"{name}: expected (N, 3) points, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise EvaluationError(f"{name}: contains non-finite coordinates")
    return array


def _mesh_arrays(
    vertices: torch.Tensor | ArrayLike, faces: torch.Tensor | ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    vertices = _points_array(vertices, "vertices")
    if isinstance(faces, torch.Tensor):
        faces = faces.detach().cpu().numpy()
    faces = np.asarray(faces, dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise EvaluationError(f"faces: expected (F, 3) vertex indices, got shape {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise EvaluationError(f"faces: index out of range for {len(vertices)} vertices")
    return vertices, faces


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Triangle areas. vertices: (V, 3); faces: (F, 3). Returns (F,)."""
    corners = vertices[faces]
    return 0.5 * np.linalg.norm(
        np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1
    )


def sample_mesh_surface(
    vertices: torch.Tensor | ArrayLike,
    faces: torch.Tensor | ArrayLike,
    n: int | None = None,
    density: float | None = None,
    seed: int = 0,
    return_face_index: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Uniform random points on a triangle mesh (area-weighted faces, uniform barycentrics).

    vertices: (V, 3); faces: (F, 3). Give either ``n`` points or ``density`` points per unit area.
    Returns points (n, 3) float64, and with ``return_face_index`` also the face of each point (n,).
    """
    vertices, faces = _mesh_arrays(vertices, faces)
    if (n is None) == (density is None):
        raise EvaluationError("sample_mesh_surface: give exactly one of n and density")
    areas = face_areas(vertices, faces)
    total = areas.sum()
    if total <= 0:
        raise EvaluationError("sample_mesh_surface: the mesh has no area")
    count = int(n) if n is not None else int(np.ceil(total * float(density)))
    rng = np.random.default_rng(seed)
    face_index = rng.choice(len(faces), size=count, p=areas / total)
    # Folding the unit square onto the triangle keeps the distribution uniform.
    u, v = rng.random(count), rng.random(count)
    outside = u + v > 1
    u[outside], v[outside] = 1 - u[outside], 1 - v[outside]
    corners = vertices[faces[face_index]]
    points = (
        corners[:, 0]
        + u[:, None] * (corners[:, 1] - corners[:, 0])
        + v[:, None] * (corners[:, 2] - corners[:, 0])
    )
    return (points, face_index) if return_face_index else points


def nearest_distances(
    a: torch.Tensor | ArrayLike, b: torch.Tensor | ArrayLike, workers: int = -1
) -> np.ndarray:
    """Distance from every point of ``a`` (N, 3) to its nearest neighbour in ``b`` (M, 3). Returns (N,)."""
    a, b = _points_array(a, "a"), _points_array(b, "b")
    if len(b) == 0:
        raise EvaluationError("nearest_distances: the target point set is empty")
    if len(a) == 0:
        return np.zeros(0)
    distances, _ = cKDTree(b).query(a, k=1, workers=workers)
    return distances


def _truncated_mean(distances: np.ndarray, max_dist: float | None) -> float:
    if max_dist is not None:
        distances = distances[distances < max_dist]
    return float(distances.mean()) if len(distances) else float("nan")


def distance_scores(
    pred_to_gt: np.ndarray,
    gt_to_pred: np.ndarray,
    max_dist: float | None = None,
    thresholds: Iterable[float] = (),
) -> dict[str, float]:
    """Accuracy/completeness/overall and precision/recall/F-score from the two distance sets.

    pred_to_gt: (N,), gt_to_pred: (M,). Means skip distances >= max_dist (the DTU convention) when given;
    precision/recall at each threshold t are the fractions of all distances below t, and
    F = 2PR / (P + R + 1e-6). An empty set gives NaN, never a made-up number.
    """
    accuracy = _truncated_mean(pred_to_gt, max_dist)
    completeness = _truncated_mean(gt_to_pred, max_dist)
    scores = {"accuracy": accuracy, "completeness": completeness, "overall": 0.5 * (accuracy + completeness)}
    for threshold in thresholds:
        precision = float((pred_to_gt < threshold).mean()) if len(pred_to_gt) else float("nan")
        recall = float((gt_to_pred < threshold).mean()) if len(gt_to_pred) else float("nan")
        name = f"{threshold:g}"
        scores[f"precision_{name}"] = precision
        scores[f"recall_{name}"] = recall
        scores[f"fscore_{name}"] = 2 * precision * recall / (precision + recall + 1e-6)
    return scores


def chamfer(
    pred_points: torch.Tensor | ArrayLike,
    gt_points: torch.Tensor | ArrayLike,
    max_dist: float | None = None,
    thresholds: Iterable[float] = (),
) -> dict[str, float]:
    """Chamfer scores between point sets: accuracy = mean distance pred -> gt, completeness = gt -> pred,
    overall = their mean; plus precision/recall/F-score at ``thresholds`` (see :func:`distance_scores`).

    pred_points: (N, 3); gt_points: (M, 3).
    """
    pred_points, gt_points = _points_array(pred_points, "pred_points"), _points_array(gt_points, "gt_points")
    return distance_scores(
        nearest_distances(pred_points, gt_points),
        nearest_distances(gt_points, pred_points),
        max_dist,
        thresholds,
    )


# --- visibility ---------------------------------------------------------------------------------------


def _camera_arrays(
    intrinsics: torch.Tensor | ArrayLike, world_to_camera: torch.Tensor | ArrayLike
) -> tuple[torch.Tensor, torch.Tensor]:
    intrinsics = torch.as_tensor(
        np.array(intrinsics) if not isinstance(intrinsics, torch.Tensor) else intrinsics
    )
    world_to_camera = torch.as_tensor(
        np.array(world_to_camera) if not isinstance(world_to_camera, torch.Tensor) else world_to_camera
    )
    intrinsics = intrinsics.to(device="cpu", dtype=torch.float64)
    world_to_camera = world_to_camera.to(device="cpu", dtype=torch.float64)
    if intrinsics.shape != (3, 3) or world_to_camera.shape[-2:] not in ((4, 4), (3, 4)):
        raise EvaluationError(
            f"camera: expected intrinsics (3, 3) and world_to_camera (4, 4), got {tuple(intrinsics.shape)} "
            f"and {tuple(world_to_camera.shape)}"
        )
    return intrinsics, world_to_camera


def rasterize_first_hit(
    vertices: torch.Tensor | ArrayLike,
    faces: torch.Tensor | ArrayLike,
    view: CameraViews,
    chunk: int = RASTER_CHUNK,
) -> tuple[np.ndarray, np.ndarray]:
    """Face index and depth of the first surface hit by the ray through every pixel centre.

    vertices: (V, 3); faces: (F, 3); view: one camera, intrinsics (3, 3) and scene_to_camera (4, 4) from
    the frame of ``vertices``. Pixel (row i, col j) has centre (j + 0.5, i + 0.5).
    Returns face_index (H, W) int64 with -1 where no face is hit, and depth (H, W) along the optical axis
    (+inf where nothing is hit). Ties in depth go to the smaller face index.
    """
    vertices, faces = _mesh_arrays(vertices, faces)
    intrinsics, world_to_camera = _camera_arrays(view.intrinsics, view.scene_to_camera)
    height, width = view.height, view.width
    points = torch.from_numpy(vertices)
    camera_points = points @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
    depth_v = camera_points[:, 2]
    projected = camera_points @ intrinsics.T
    near = 1e-9 * max(1.0, float(depth_v.abs().max())) if len(depth_v) else 1e-9
    safe_depth = torch.where(depth_v > near, depth_v, torch.ones_like(depth_v))
    pixel_v = projected[:, :2] / safe_depth[:, None]  # (V, 2) continuous (x, y)

    faces_t = torch.from_numpy(faces)
    depth_buffer = torch.full((height * width,), float("inf"), dtype=torch.float64)
    face_buffer = torch.full((height * width,), -1, dtype=torch.int64)
    if len(faces) == 0:
        return face_buffer.reshape(height, width).numpy(), depth_buffer.reshape(height, width).numpy()

    in_front = (depth_v[faces_t] > near).all(dim=1)
    corners_xy = pixel_v[faces_t]  # (F, 3, 2)
    # Pixel-centre ranges covered by each face's bounding box: centres j + 0.5 in [min, max].
    col_lo = torch.ceil(corners_xy[..., 0].min(dim=1).values - 0.5).clamp(min=0)
    col_hi = torch.floor(corners_xy[..., 0].max(dim=1).values - 0.5).clamp(max=width - 1)
    row_lo = torch.ceil(corners_xy[..., 1].min(dim=1).values - 0.5).clamp(min=0)
    row_hi = torch.floor(corners_xy[..., 1].max(dim=1).values - 0.5).clamp(max=height - 1)
    n_cols = (col_hi - col_lo + 1).clamp(min=0)
    n_rows = (row_hi - row_lo + 1).clamp(min=0)
    counts = torch.where(in_front, n_cols * n_rows, torch.zeros_like(n_cols)).to(torch.int64)
    candidate_faces = torch.nonzero(counts > 0)[:, 0]
    cumulative = torch.cumsum(counts[candidate_faces], dim=0)

    start = 0
    while start < len(candidate_faces):
        # Take faces until their candidate pixels exceed the chunk budget (at least one face).
        offset = int(cumulative[start - 1]) if start > 0 else 0
        stop = int(torch.searchsorted(cumulative, torch.tensor(offset + chunk), right=True))
        stop = max(stop, start + 1)
        chunk_faces = candidate_faces[start:stop]
        start = stop

        per_face = counts[chunk_faces]
        face_of = torch.repeat_interleave(chunk_faces, per_face)
        first = torch.cumsum(per_face, dim=0) - per_face
        local = torch.arange(len(face_of)) - torch.repeat_interleave(first, per_face)
        cols_in_box = n_cols[face_of].to(torch.int64)
        col = col_lo[face_of].to(torch.int64) + local % cols_in_box
        row = row_lo[face_of].to(torch.int64) + local // cols_in_box
        px, py = col.to(torch.float64) + 0.5, row.to(torch.float64) + 0.5

        tri = corners_xy[face_of]  # (C, 3, 2)
        ax, ay = tri[:, 0, 0], tri[:, 0, 1]
        bx, by = tri[:, 1, 0], tri[:, 1, 1]
        cx, cy = tri[:, 2, 0], tri[:, 2, 1]
        signed_area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        # Barycentric weights of the pixel centre (edge functions over the signed area).
        w_a = ((bx - px) * (cy - py) - (by - py) * (cx - px)) / signed_area
        w_b = ((cx - px) * (ay - py) - (cy - py) * (ax - px)) / signed_area
        w_c = 1.0 - w_a - w_b
        tolerance = -1e-12
        inside = (signed_area.abs() > 1e-18) & (w_a >= tolerance) & (w_b >= tolerance) & (w_c >= tolerance)
        if not bool(inside.any()):
            continue
        face_of, w_a, w_b, w_c = face_of[inside], w_a[inside], w_b[inside], w_c[inside]
        flat = (row * width + col)[inside]
        corner_depth = depth_v[faces_t[face_of]]  # (C, 3)
        # Screen-space barycentrics interpolate 1/depth linearly (perspective-correct depth).
        depth = 1.0 / (w_a / corner_depth[:, 0] + w_b / corner_depth[:, 1] + w_c / corner_depth[:, 2])

        chunk_min = torch.full_like(depth_buffer, float("inf")).scatter_reduce(
            0, flat, depth, reduce="amin", include_self=True
        )
        is_min = depth == chunk_min[flat]
        big = torch.iinfo(torch.int64).max
        chunk_face = torch.full_like(face_buffer, big).scatter_reduce(
            0, flat[is_min], face_of[is_min], reduce="amin", include_self=True
        )
        closer = chunk_min < depth_buffer
        tie = (chunk_min == depth_buffer) & (chunk_face != big)
        face_buffer = torch.where(closer, chunk_face, face_buffer)
        face_buffer = torch.where(tie, torch.minimum(face_buffer.clamp(min=0), chunk_face), face_buffer)
        depth_buffer = torch.minimum(depth_buffer, chunk_min)
    return face_buffer.reshape(height, width).numpy(), depth_buffer.reshape(height, width).numpy()


def project_to_pixels(
    points: np.ndarray, intrinsics: torch.Tensor | ArrayLike, world_to_camera: torch.Tensor | ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """Continuous pixel positions (P, 2) as (x, y) and optical-axis depths (P,) of ``points`` (P, 3)."""
    intrinsics, world_to_camera = _camera_arrays(intrinsics, world_to_camera)
    k, w2c = intrinsics.numpy(), world_to_camera.numpy()
    camera_points = points @ w2c[:3, :3].T + w2c[:3, 3]
    depth = camera_points[:, 2]
    safe = np.where(np.abs(depth) > 1e-12, depth, 1e-12)
    return (camera_points @ k.T)[:, :2] / safe[:, None], depth


def _camera_stack(views: CameraViews) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3, 3) intrinsics and (N, 4, 4) poses of ``views`` as float64 arrays."""
    scene_to_camera, intrinsics = views.scene_to_camera, views.intrinsics
    scene_to_camera = np.asarray(
        scene_to_camera.detach().cpu() if isinstance(scene_to_camera, torch.Tensor) else scene_to_camera,
        dtype=np.float64,
    )
    if scene_to_camera.ndim == 2:
        scene_to_camera = scene_to_camera[None]
    intrinsics = np.asarray(
        intrinsics.detach().cpu() if isinstance(intrinsics, torch.Tensor) else intrinsics, dtype=np.float64
    )
    if intrinsics.ndim == 2:
        intrinsics = np.broadcast_to(intrinsics, (len(scene_to_camera), 3, 3))
    if len(intrinsics) != len(scene_to_camera):
        raise EvaluationError(f"{len(intrinsics)} intrinsics for {len(scene_to_camera)} camera poses")
    return intrinsics, scene_to_camera


def surface_points_seen(
    vertices: torch.Tensor | ArrayLike,
    faces: torch.Tensor | ArrayLike,
    views: CameraViews,
    points: np.ndarray,
    point_faces: np.ndarray,
    masks: Sequence[torch.Tensor | ArrayLike] | np.ndarray | torch.Tensor | None = None,
    relative_depth_tolerance: float = 5e-3,
    cull_back_faces: bool = False,
) -> np.ndarray:
    """In how many views each point on the mesh is seen (and, with ``masks``, seen inside the mask).

    The test (a depth buffer, not ray casting): rasterise the first-hit face buffer of the mesh per view
    (:func:`rasterize_first_hit`); a point is seen when it projects into the image in front of the camera
    and the face hit at its pixel is its own face or does not occlude it: the ray from the camera to the
    point meets that face's plane no nearer than (1 - ``relative_depth_tolerance``) x the point's depth.
    Comparing against the occluder's plane along the point's own ray, rather than against the depth at
    the pixel centre, keeps grazing-angle points whose pixel centre lands on a neighbouring face. A pixel
    whose centre misses the mesh (at the silhouette) counts as not seeing the point. Within the tolerance
    of an occluding edge or silhouette, points of back faces can pass; ``cull_back_faces`` (for meshes
    with outward, consistently oriented faces) rejects points whose own face looks away from the camera.

    vertices: (V, 3); faces: (F, 3); views: N cameras; points: (P, 3) on the mesh; point_faces: (P,) the
    face of each point; masks: None or N bool (views.height, views.width). Returns (P,) int64.
    """
    vertices, faces = _mesh_arrays(vertices, faces)
    intrinsics, scene_to_camera = _camera_stack(views)
    height, width = views.height, views.width
    if masks is not None and len(masks) != len(scene_to_camera):
        raise EvaluationError(f"{len(masks)} masks for {len(scene_to_camera)} camera poses")
    seen = np.zeros(len(points), dtype=np.int64)
    for view, (k_matrix, w2c) in enumerate(zip(intrinsics, scene_to_camera)):
        face_buffer, _ = rasterize_first_hit(vertices, faces, CameraViews(k_matrix, w2c, height, width))
        pixels, depth = project_to_pixels(points, k_matrix, w2c)
        col, row = np.floor(pixels[:, 0]).astype(np.int64), np.floor(pixels[:, 1]).astype(np.int64)
        in_image = (depth > 0) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
        row, col = row.clip(0, height - 1), col.clip(0, width - 1)
        buffer_face = face_buffer[row, col]
        hit = buffer_face >= 0
        # Where the camera-to-point ray (x = s * point, in camera coordinates) meets the occluder's plane.
        camera_vertices = vertices @ w2c[:3, :3].T + w2c[:3, 3]
        camera_points = points @ w2c[:3, :3].T + w2c[:3, 3]
        occluder = camera_vertices[faces[buffer_face.clip(min=0)]]  # (P, 3, 3)
        normal = np.cross(occluder[:, 1] - occluder[:, 0], occluder[:, 2] - occluder[:, 0])
        along_ray = np.einsum("pk,pk->p", normal, camera_points)
        plane_offset = np.einsum("pk,pk->p", normal, occluder[:, 0])
        with np.errstate(divide="ignore", invalid="ignore"):
            fraction = np.where(np.abs(along_ray) > 1e-300, plane_offset / along_ray, np.inf)
        not_occluded = hit & ((buffer_face == point_faces) | (fraction >= 1.0 - relative_depth_tolerance))
        if cull_back_faces:
            own = camera_vertices[faces[point_faces]]
            own_normal = np.cross(own[:, 1] - own[:, 0], own[:, 2] - own[:, 0])
            not_occluded &= np.einsum("pk,pk->p", own_normal, camera_points) < 0  # faces the camera
        if masks is not None:
            not_occluded &= np.asarray(masks[view], dtype=bool)[row, col]
        seen += in_image & not_occluded
    return seen


def visible_surface_points(
    vertices: torch.Tensor | ArrayLike,
    faces: torch.Tensor | ArrayLike,
    views: CameraViews,
    n_points: int | None = 200_000,
    density: float | None = None,
    seed: int = 0,
    min_views: int = 1,
    relative_depth_tolerance: float = 5e-3,
    cull_back_faces: bool = False,
    return_face_index: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Surface points of a (ground-truth) mesh seen by at least ``min_views`` of the given cameras: the
    analogue of DTU's observation mask for scenes with an exact mesh. The surface is sampled with
    :func:`sample_mesh_surface` (``n_points`` or ``density``), each sample tested with
    :func:`surface_points_seen`.

    vertices: (V, 3); faces: (F, 3); views: N cameras.
    Returns points (P, 3) (and their faces (P,) with ``return_face_index``).
    """
    points, point_faces = sample_mesh_surface(
        vertices,
        faces,
        n=n_points if density is None else None,
        density=density,
        seed=seed,
        return_face_index=True,
    )
    seen = surface_points_seen(
        vertices,
        faces,
        views,
        points,
        point_faces,
        relative_depth_tolerance=relative_depth_tolerance,
        cull_back_faces=cull_back_faces,
    )
    keep = seen >= min_views
    return (points[keep], point_faces[keep]) if return_face_index else points[keep]


def visible_faces(
    vertices: torch.Tensor | ArrayLike,
    faces: torch.Tensor | ArrayLike,
    views: CameraViews,
    masks: Sequence[torch.Tensor | ArrayLike] | np.ndarray | torch.Tensor | None = None,
    min_views: int = 1,
    relative_depth_tolerance: float = 5e-3,
) -> np.ndarray:
    """Faces whose centroid at least ``min_views`` views see (inside their ``masks``, when given).

    A per-face test (:func:`surface_points_seen` on the centroids), so a face smaller than a pixel is
    kept when it is seen, unlike a cull by one ray per pixel, which keeps only the faces that some pixel
    centre happens to hit (at 400x300 most faces of a 512^3 mesh).
    vertices: (V, 3); faces: (F, 3); views: N cameras; masks: None or N bool (views.height, views.width).
    Returns (F,) bool.
    """
    vertices, faces = _mesh_arrays(vertices, faces)
    if len(faces) == 0:
        return np.zeros(0, dtype=bool)
    centroids = vertices[faces].mean(axis=1)
    seen = surface_points_seen(
        vertices,
        faces,
        views,
        centroids,
        np.arange(len(faces)),
        masks=masks,
        relative_depth_tolerance=relative_depth_tolerance,
    )
    return seen >= min_views


def synthetic_mesh_scores(
    pred_vertices: torch.Tensor | ArrayLike,
    pred_faces: torch.Tensor | ArrayLike,
    gt_vertices: torch.Tensor | ArrayLike,
    gt_faces: torch.Tensor | ArrayLike,
    intrinsics: torch.Tensor | ArrayLike,
    scene_to_camera: torch.Tensor | ArrayLike,
    height: int,
    width: int,
    n_points: int = 100_000,
    max_dist: float | None = 0.1,
    thresholds: Iterable[float] = (0.01, 0.02),
) -> dict[str, float]:
    """Chamfer scores of a reconstructed mesh against an exact GT mesh, both in the scene frame, the
    analogue of the DTU protocol for scenes with exact ground truth:

    - the prediction is reduced to the surface the training views see (like DTU's ray-hit cull), and its
      accuracy is measured against the whole GT surface;
    - completeness is measured from the GT surface the training views see (like DTU's observation
      mask) to the whole prediction;
    - means skip distances >= ``max_dist`` (DTU's 20 mm cap; 0.1 of the unit sphere by default), and
      precision / recall / F-score are given at ``thresholds`` (scene units, i.e. fractions of the radius).

    intrinsics: (N, 3, 3); scene_to_camera: (N, 4, 4) of the training views.
    """
    views = CameraViews(intrinsics, scene_to_camera, height, width)
    pred_seen = visible_surface_points(pred_vertices, pred_faces, views, n_points=n_points, seed=1)
    pred_all = sample_mesh_surface(pred_vertices, pred_faces, n=n_points, seed=2)
    gt_seen = visible_surface_points(gt_vertices, gt_faces, views, n_points=n_points, seed=3)
    gt_all = sample_mesh_surface(gt_vertices, gt_faces, n=n_points, seed=4)
    return distance_scores(
        nearest_distances(pred_seen, gt_all), nearest_distances(gt_seen, pred_all), max_dist, thresholds
    )
