"""The DTUeval-python Chamfer of the DTU surface-reconstruction protocol (method.md §8.3): a mesh
(cleaned by :mod:`sparsecraft.eval.dtu_clean`, in millimetres) is sampled at 0.2 mm, radius-downsampled,
cropped by the observation mask, and compared with the STL ground-truth points.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import scipy.io
import torch
import trimesh
from scipy.spatial import cKDTree

from sparsecraft.errors import EvaluationError
from sparsecraft.eval.chamfer import (
    _mesh_arrays,
    _points_array,
    distance_scores,
    nearest_distances,
)
from sparsecraft.eval.dtu_clean import compact_mesh

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    # A prediction for evaluate_dtu: a mesh / point-cloud file, a mesh, a point cloud, (V, F), or points.
    Prediction = (
        str
        | os.PathLike[str]
        | trimesh.Trimesh
        | trimesh.PointCloud
        | tuple[torch.Tensor | ArrayLike, torch.Tensor | ArrayLike]
        | torch.Tensor
        | ArrayLike
    )

# DTUeval-python defaults.
SAMPLE_DENSITY_MM = 0.2
DOWNSAMPLE_DENSITY_MM = 0.2
PATCH_SIZE_MM = 60.0
MAX_DIST_MM = 20.0
THRESHOLDS_MM = (1.0, 2.0)


# --- Chamfer evaluation -------------------------------------------------------------------------------


def sample_mesh_dtu(
    vertices: torch.Tensor | ArrayLike,
    faces: torch.Tensor | ArrayLike,
    density: float = SAMPLE_DENSITY_MM,
    chunk: int = 4_000_000,
) -> np.ndarray:
    """DTUeval-python's deterministic triangle sampling, plus the mesh vertices.

    Each triangle (a, b, c) with edges v1 = b - a, v2 = c - a gets the grid a + s v1 + t v2 with
    s = (i + 0.5) / n1, t = (j + 0.5) / n2, s + t < 1, where n_k = floor(l_k / thr) and
    thr = density * sqrt(l1 l2 / |v1 x v2|). Only vertices that some face uses are added (the official
    script adds all; they differ only for meshes with unreferenced vertices).
    vertices: (V, 3); faces: (F, 3). Returns (V' + S, 3), the vertices first.
    """
    vertices, faces = _mesh_arrays(vertices, faces)
    if len(faces):
        vertices, faces = compact_mesh(vertices, faces)
    corners = vertices[faces]
    v1, v2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    l1, l2 = np.linalg.norm(v1, axis=1), np.linalg.norm(v2, axis=1)
    area2 = np.linalg.norm(np.cross(v1, v2), axis=1)
    valid = area2 > 0
    thr = np.zeros_like(l1)
    thr[valid] = density * np.sqrt(l1[valid] * l2[valid] / area2[valid])
    n1 = np.zeros(len(faces), dtype=np.int64)
    n2 = np.zeros(len(faces), dtype=np.int64)
    n1[valid] = np.floor(l1[valid] / thr[valid])
    n2[valid] = np.floor(l2[valid] / thr[valid])
    # A triangle with n1 or n2 = 0 gets no grid point (the official max(n, 1e-7) pushes them out).
    counts = np.where((n1 > 0) & (n2 > 0), (n1 + 1) * (n2 + 1), 0)
    active = np.nonzero(counts)[0]
    samples = [vertices]
    cumulative = np.cumsum(counts[active])
    start = 0
    while start < len(active):
        offset = cumulative[start - 1] if start > 0 else 0
        stop = max(int(np.searchsorted(cumulative, offset + chunk, side="right")), start + 1)
        tri = active[start:stop]
        start = stop
        per = counts[tri]
        tri_of = np.repeat(tri, per)
        local = np.arange(per.sum()) - np.repeat(np.cumsum(per) - per, per)
        i, j = local // (n2[tri_of] + 1), local % (n2[tri_of] + 1)
        s = (i + 0.5) / n1[tri_of]
        t = (j + 0.5) / n2[tri_of]
        inside = s + t < 1
        tri_of, s, t = tri_of[inside], s[inside], t[inside]
        samples.append(corners[tri_of, 0] + s[:, None] * v1[tri_of] + t[:, None] * v2[tri_of])
    return np.concatenate(samples, axis=0)


def radius_downsample(
    points: torch.Tensor | ArrayLike, radius: float = DOWNSAMPLE_DENSITY_MM, seed: int | None = 0
) -> np.ndarray:
    """DTUeval-python's downsampling: shuffle, then greedily keep a point unless an earlier kept point
    lies within ``radius`` (every dropped point is within ``radius`` of a kept one).

    The greedy pass is run in vectorised rounds: a point is decided once all its earlier neighbours are.
    points: (N, 3). Returns the kept points (K, 3) in shuffled order. seed None: a fresh random order.
    """
    points = _points_array(points, "points")
    order = np.random.default_rng(seed).permutation(len(points))
    points = points[order]
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")  # (E, 2), earlier index first
    earlier, later = pairs[:, 0], pairs[:, 1]
    undecided, kept, removed = 0, 1, 2
    state = np.zeros(len(points), dtype=np.int8)
    while True:
        if len(earlier):
            state[later[(state[earlier] == kept) & (state[later] == undecided)]] = removed
        blocked = np.zeros(len(points), dtype=bool)
        blocked[later[state[earlier] == undecided]] = True
        newly_kept = (state == undecided) & ~blocked
        state[newly_kept] = kept
        if not (state == undecided).any():
            break
        # Pairs whose later point is decided can no longer change anything.
        active = state[later] == undecided
        earlier, later = earlier[active], later[active]
    return points[state == kept]


DTU_EVAL_LAYOUTS = (
    ("Points/stl", "ObsMask"),
    ("MVS Data/Points/stl", "MVS Data/ObsMask"),
    (".", "."),
)


def find_dtu_eval_files(eval_dir: str | os.PathLike[str], scan_id: int) -> dict[str, Path]:
    """Paths of ``stl{scan:03d}_total.ply``, ``ObsMask{scan}_10.mat`` and ``Plane{scan}.mat`` under
    ``eval_dir``, in the official layout (``Points/stl/`` + ``ObsMask/``), inside ``MVS Data/``, or flat.
    Raises EvaluationError naming each missing file and where it was looked for."""
    root = Path(eval_dir).expanduser()
    if not root.is_dir():
        raise EvaluationError(f"DTU evaluation folder {root} does not exist")
    wanted = {
        "stl": (f"stl{scan_id:03d}_total.ply", 0),
        "obs_mask": (f"ObsMask{scan_id}_10.mat", 1),
        "plane": (f"Plane{scan_id}.mat", 1),
    }
    found, missing = {}, []
    for key, (name, column) in wanted.items():
        tried = [root / layout[column] / name for layout in DTU_EVAL_LAYOUTS]
        path = next((candidate for candidate in tried if candidate.is_file()), None)
        if path is None:
            missing.append(f"{name} (looked for {', '.join(str(candidate) for candidate in tried)})")
        else:
            found[key] = path
    if missing:
        raise EvaluationError(f"DTU evaluation files missing for scan {scan_id}: " + "; ".join(missing))
    return found


def _load_mat(path: Path, keys: Sequence[str]) -> dict:
    try:
        content = scipy.io.loadmat(str(path))
    except (NotImplementedError, ValueError, OSError, TypeError) as error:
        raise EvaluationError(f"{path}: cannot be read as a MATLAB file ({error})") from error
    for key in keys:
        if key not in content:
            raise EvaluationError(f"{path}: key {key!r} is missing")
    return content


def load_observation_mask(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray, float]:
    """``ObsMask{scan}_10.mat``: the boolean voxel grid (X, Y, Z), its bounding box BB (2, 3) and voxel
    size Res (mm)."""
    path = Path(path)
    content = _load_mat(path, ("ObsMask", "BB", "Res"))
    obs_mask = np.asarray(content["ObsMask"]).astype(bool)
    bounding_box = np.asarray(content["BB"], dtype=np.float64).reshape(2, 3)
    resolution = float(np.asarray(content["Res"], dtype=np.float64).reshape(-1)[0])
    if obs_mask.ndim != 3 or resolution <= 0:
        raise EvaluationError(f"{path}: ObsMask must be 3-D and Res positive")
    return obs_mask, bounding_box, resolution


def load_ground_plane(path: str | os.PathLike[str]) -> np.ndarray:
    """``Plane{scan}.mat``: the plane P (4,); points x with P . (x, 1) > 0 are above it."""
    path = Path(path)
    plane = np.asarray(_load_mat(path, ("P",))["P"], dtype=np.float64).reshape(-1)
    if plane.shape != (4,):
        raise EvaluationError(f"{path}: P must hold 4 numbers, found {plane.size}")
    return plane


def _load_geometry(path: Path, what: str) -> trimesh.Trimesh | trimesh.PointCloud:
    """A trimesh-readable file as one mesh or cloud (a scene's parts concatenated); EvaluationError
    naming the file and ``what`` it was read as when it cannot be read."""
    try:
        loaded = trimesh.load(str(path), process=False)
    except (ValueError, OSError, KeyError, IndexError) as error:
        raise EvaluationError(f"{path}: cannot be read as {what} ({error})") from error
    if isinstance(loaded, trimesh.Scene):
        loaded = loaded.dump(concatenate=True)
    return loaded


def load_points(path: str | os.PathLike[str]) -> np.ndarray:
    """Vertices of a PLY (or any trimesh-readable) point cloud or mesh, (N, 3) float64."""
    path = Path(path)
    vertices = getattr(_load_geometry(path, "a point cloud"), "vertices", None)
    if vertices is None or len(vertices) == 0:
        raise EvaluationError(f"{path}: holds no points")
    return np.asarray(vertices, dtype=np.float64)


def dtu_scores(
    data_points: torch.Tensor | ArrayLike,
    stl_points: torch.Tensor | ArrayLike,
    obs_mask: np.ndarray,
    bounding_box: np.ndarray,
    resolution: float,
    plane: np.ndarray,
    patch_size: float = PATCH_SIZE_MM,
    max_dist: float = MAX_DIST_MM,
    thresholds: Iterable[float] = THRESHOLDS_MM,
) -> dict[str, float]:
    """Accuracy, completeness, overall and P/R/F of DTUeval-python from already-downsampled points.

    data_points: (N, 3) prediction in mm; stl_points: (M, 3) ground truth; obs_mask (X, Y, Z) with
    bounding_box (2, 3) and voxel size ``resolution``; plane: (4,).
    - data_in: points within [BB_min - patch, BB_max + 2 patch) per axis;
    - data_in_obs: those whose voxel round((p - BB_min) / Res) lies in the grid and is observed;
    - accuracy: data_in_obs -> stl; completeness: stl above the plane -> data_in; means over < max_dist.
    """
    data_points = _points_array(data_points, "data_points")
    stl_points = _points_array(stl_points, "stl_points")
    low, high = bounding_box[0], bounding_box[1]
    inbound = np.all((data_points >= low - patch_size) & (data_points < high + 2 * patch_size), axis=1)
    data_in = data_points[inbound]
    voxel = np.around((data_in - low) / resolution).astype(np.int64)
    in_grid = np.all((voxel >= 0) & (voxel < np.array(obs_mask.shape)), axis=1)
    observed = np.zeros(len(data_in), dtype=bool)
    grid_voxels = voxel[in_grid]
    observed[in_grid] = obs_mask[grid_voxels[:, 0], grid_voxels[:, 1], grid_voxels[:, 2]]
    data_in_obs = data_in[observed]

    stl_above = stl_points[stl_points @ plane[:3] + plane[3] > 0]
    if len(stl_above) == 0:
        raise EvaluationError("DTU ground truth: no STL point lies above the ground plane")
    pred_to_gt = nearest_distances(data_in_obs, stl_points) if len(data_in_obs) else np.zeros(0)
    gt_to_pred = nearest_distances(stl_above, data_in) if len(data_in) else np.full(len(stl_above), np.inf)
    scores = distance_scores(pred_to_gt, gt_to_pred, max_dist, thresholds)
    scores.update(
        n_points=len(data_points),
        n_points_in_bounds=len(data_in),
        n_points_observed=len(data_in_obs),
        n_gt_above_plane=len(stl_above),
    )
    return scores


def _prediction_points(prediction: Prediction, density: float) -> np.ndarray:
    if isinstance(prediction, (str, os.PathLike)):
        prediction = _load_geometry(Path(prediction), "a mesh")
    if isinstance(prediction, trimesh.Trimesh):
        return sample_mesh_dtu(prediction.vertices, prediction.faces, density)
    if isinstance(prediction, trimesh.PointCloud):
        return _points_array(prediction.vertices, "prediction")
    if isinstance(prediction, tuple) and len(prediction) == 2:
        return sample_mesh_dtu(prediction[0], prediction[1], density)
    return _points_array(prediction, "prediction")


def evaluate_dtu(
    prediction: Prediction,
    scan_id: int,
    eval_dir: str | os.PathLike[str],
    sample_density: float = SAMPLE_DENSITY_MM,
    downsample_density: float = DOWNSAMPLE_DENSITY_MM,
    patch_size: float = PATCH_SIZE_MM,
    max_dist: float = MAX_DIST_MM,
    thresholds: Iterable[float] = THRESHOLDS_MM,
    seed: int | None = 0,
) -> dict[str, float]:
    """DTU Chamfer of a cleaned mesh (or point cloud) in DTU millimetres.

    prediction: a trimesh.Trimesh, a (vertices (V, 3), faces (F, 3)) tuple, points (N, 3) (used as they
    are, without triangle sampling), or a path to a mesh/point-cloud file. eval_dir: see
    :func:`find_dtu_eval_files`. Returns accuracy, completeness, overall (mm), precision_t, recall_t,
    fscore_t for t in ``thresholds``, and point counts. Empty selections give NaN, not a number.
    """
    files = find_dtu_eval_files(eval_dir, scan_id)
    points = _prediction_points(prediction, sample_density)
    data_down = radius_downsample(points, downsample_density, seed)
    obs_mask, bounding_box, resolution = load_observation_mask(files["obs_mask"])
    plane = load_ground_plane(files["plane"])
    stl = load_points(files["stl"])
    return dtu_scores(
        data_down, stl, obs_mask, bounding_box, resolution, plane, patch_size, max_dist, thresholds
    )
