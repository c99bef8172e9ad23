"""COLMAP backends through pycolmap, with the scene's known poses and per-view PINHOLE intrinsics.

``colmap_sparse``: SIFT features, exhaustive matching, a known-pose model, ``triangulate_points``; normals by
PCA over nearest neighbours oriented toward the cameras that observe each point; colours averaged over them.
``colmap_dense``: the paper's pipeline (the above, then ``undistort_images``, ``patch_match_stereo`` and
``stereo_fusion``), which needs a CUDA build of pycolmap. The model is written in the scene frame, so every
output is in the scene frame already. pycolmap is imported lazily: the rest of the package works without it.
"""

from __future__ import annotations

import contextlib
import logging
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np
import torch

from sparsecraft.errors import MVSError
from sparsecraft.mvs.cloud import BackendConfig

if TYPE_CHECKING:
    import pycolmap

    from sparsecraft.scene.scene import Scene

log = logging.getLogger(__name__)


@dataclass
class ColmapSparseConfig(BackendConfig):
    """Settings of ``colmap_sparse`` (SIFT + known-pose triangulation; a few hundred to thousands of points).

    max_num_features / estimate_affine_shape / domain_size_pooling: SIFT extraction. guided_matching: match
    again along epipolar lines after geometric verification. init_min_tri_angle / min_tri_angle (degrees) and
    ignore_two_view_tracks: triangulation (the official DTU script uses 4, default, False). normal_knn: PCA
    neighbourhood for normals. workspace: keep COLMAP's files there (None: a temporary folder).
    """

    backend: str = "colmap_sparse"
    min_points: int = 50
    max_num_features: int = 8192
    estimate_affine_shape: bool = False
    domain_size_pooling: bool = False
    guided_matching: bool = False
    init_min_tri_angle: float = 4.0
    min_tri_angle: float = 1.5
    ignore_two_view_tracks: bool = False
    normal_knn: int = 12
    num_threads: int = -1
    workspace: str | None = None


@dataclass
class ColmapDenseConfig(ColmapSparseConfig):
    """Settings of ``colmap_dense``: the sparse steps, then PatchMatch stereo and fusion with COLMAP's
    defaults (the official SparseCraft DTU script passes none)."""

    backend: str = "colmap_dense"
    min_points: int = 1000
    max_image_size: int = -1
    window_radius: int = 5
    num_iterations: int = 5
    geom_consistency: bool = True
    filter_min_ncc: float = 0.1
    filter_min_num_consistent: int = 2
    fusion_min_num_pixels: int = 5
    fusion_max_reproj_error: float = 2.0
    fusion_max_depth_error: float = 0.01
    fusion_max_normal_error: float = 10.0


def _import_pycolmap() -> ModuleType:
    try:
        import pycolmap
    except ImportError as error:
        raise MVSError("colmap backends need pycolmap (pip install pycolmap); use mvs=patchmatch") from error
    return pycolmap


@contextlib.contextmanager
def _workspace(folder: str | None) -> Iterator[Path]:
    if folder:
        path = Path(folder)
        path.mkdir(parents=True, exist_ok=True)
        yield path
    else:
        with tempfile.TemporaryDirectory(prefix="sparsecraft-colmap-") as tmp:
            yield Path(tmp)


def image_names(scene: Scene) -> list[str]:
    """Unique PNG file names for the scene's views (COLMAP identifies images by name)."""
    names = [Path(name).stem + ".png" for name in scene.names]
    if len(set(names)) != len(names):
        names = [f"{i:04d}_{name}" for i, name in enumerate(names)]
    return names


def write_images(scene: Scene, folder: Path) -> list[str]:
    """Save the scene's images as 8-bit PNGs in ``folder``. Returns their names (position order)."""
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    names = image_names(scene)
    pixels = (scene.images.detach().cpu().clamp(0, 1).numpy() * 255.0).round().astype(np.uint8)
    for name, array in zip(names, pixels):
        Image.fromarray(array).save(folder / name)
    return names


def known_pose_model(
    scene: Scene, workspace: Path, cfg: ColmapSparseConfig
) -> tuple[pycolmap.Reconstruction, Path, Path, list[str]]:
    """Features, matches and a pycolmap Reconstruction holding the scene's cameras (scene frame, PINHOLE,
    per view) with no points. Returns (reconstruction, database path, image folder, names)."""
    pycolmap = _import_pycolmap()
    image_dir = workspace / "images"
    names = write_images(scene, image_dir)
    database_path = workspace / "database.db"
    if database_path.exists():
        database_path.unlink()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = cfg.num_threads
    extraction.sift.max_num_features = cfg.max_num_features
    extraction.sift.estimate_affine_shape = cfg.estimate_affine_shape
    extraction.sift.domain_size_pooling = cfg.domain_size_pooling
    pycolmap.extract_features(
        database_path, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.PER_IMAGE,
        reader_options=reader, extraction_options=extraction, device=pycolmap.Device.auto,
    )  # fmt: skip
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = cfg.num_threads
    matching.guided_matching = cfg.guided_matching
    pycolmap.match_exhaustive(database_path, matching_options=matching, device=pycolmap.Device.auto)

    intrinsics = scene.intrinsics.detach().cpu().numpy()
    scene_to_camera = scene.scene_to_camera.detach().cpu().numpy()
    reconstruction = pycolmap.Reconstruction()
    database = pycolmap.Database.open(database_path)
    try:
        for db_image in database.read_all_images():
            if db_image.name not in names:
                raise MVSError(f"{database_path}: unexpected image {db_image.name!r} in the COLMAP database")
            view = names.index(db_image.name)
            k = intrinsics[view]
            if abs(k[0, 1]) > 1e-6 * k[0, 0]:
                log.warning("%s: skewed intrinsics; COLMAP's PINHOLE model drops the skew", db_image.name)
            camera = pycolmap.Camera(
                model="PINHOLE", width=scene.width, height=scene.height,
                params=[k[0, 0], k[1, 1], k[0, 2], k[1, 2]], camera_id=db_image.camera_id,
            )  # fmt: skip
            # The database must agree with the model: triangulation reads the cameras from both.
            database.update_camera(camera)
            reconstruction.add_camera_with_trivial_rig(camera)
            image = pycolmap.Image(
                name=db_image.name, camera_id=db_image.camera_id, image_id=db_image.image_id
            )
            reconstruction.add_image_with_trivial_frame(
                image, pycolmap.Rigid3d(scene_to_camera[view, :3, :4])
            )
    finally:
        database.close()
    return reconstruction, database_path, image_dir, names


def triangulate(
    scene: Scene, workspace: Path, cfg: ColmapSparseConfig
) -> tuple[pycolmap.Reconstruction, Path, Path, list[str]]:
    """Known-pose triangulation. Returns (reconstruction with points, database path, image folder, names)."""
    pycolmap = _import_pycolmap()
    reconstruction, database_path, image_dir, names = known_pose_model(scene, workspace, cfg)
    options = pycolmap.IncrementalPipelineOptions()
    options.multiple_models = False
    options.extract_colors = False
    options.num_threads = cfg.num_threads
    options.mapper.init_min_tri_angle = cfg.init_min_tri_angle
    options.triangulation.min_angle = cfg.min_tri_angle
    options.triangulation.ignore_two_view_tracks = cfg.ignore_two_view_tracks
    sparse_dir = workspace / "sparse"
    sparse_dir.mkdir(parents=True, exist_ok=True)
    triangulated = pycolmap.triangulate_points(
        reconstruction, database_path, image_dir, sparse_dir, clear_points=True, options=options,
        refine_intrinsics=False,
    )  # fmt: skip
    return triangulated, database_path, image_dir, names


def colmap_sparse(scene: Scene, cfg: ColmapSparseConfig) -> dict:
    """The ``colmap_sparse`` backend. scene: restricted to the views to use. Returns points, normals, colours
    (M, 3) in the scene frame and info."""
    from sparsecraft.mvs.normals import orient_towards_cameras, pca_normals

    with _workspace(cfg.workspace) as workspace:
        reconstruction, _, _, names = triangulate(scene, workspace, cfg)
        view_of_image = {
            image_id: names.index(image.name) for image_id, image in reconstruction.images.items()
        }
        xyz, visibility = [], []
        for point in reconstruction.points3D.values():
            xyz.append(np.asarray(point.xyz, dtype=np.float64))
            seen = np.zeros(scene.num_views, dtype=bool)
            for element in point.track.elements:
                seen[view_of_image[element.image_id]] = True
            visibility.append(seen)
    if not xyz:
        raise MVSError(
            f"colmap_sparse: triangulation produced no points from views {scene.view_ids.tolist()} "
            "(too few SIFT matches); try mvs=patchmatch"
        )
    points = torch.from_numpy(np.stack(xyz))
    seen = torch.from_numpy(np.stack(visibility))
    normals = torch.from_numpy(pca_normals(points.numpy(), k=cfg.normal_knn))
    normals = orient_towards_cameras(points, normals, scene.camera_centres_scene, seen)
    colours = colours_from_views(points, scene, seen)
    return {
        "points": points,
        "normals": normals,
        "colours": colours,
        "info": {"num_triangulated": len(xyz), "mean_track_length": float(seen.sum(1).float().mean())},
    }


def colours_from_views(points: torch.Tensor, scene: Scene, visibility: torch.Tensor) -> torch.Tensor:
    """Mean bilinear image colour over the views that see each point.

    points: (M, 3) scene frame; visibility: (M, N) bool (rows with no view fall back to every view the point
    projects into). Returns (M, 3) float32.
    """
    from sparsecraft.mvs.normals import in_view
    from sparsecraft.scene.cameras import CameraViews, project

    intrinsics = scene.intrinsics.to(torch.float64)
    scene_to_camera = scene.scene_to_camera.to(torch.float64)
    pixels, _ = project(points.to(torch.float64), intrinsics, scene_to_camera)  # (N, M, 2)
    inside = in_view(
        points.to(torch.float64), CameraViews(intrinsics, scene_to_camera, scene.height, scene.width)
    )
    use = visibility & inside
    use = torch.where(use.any(1, keepdim=True), use, inside)
    images = scene.images.to(torch.float32).permute(0, 3, 1, 2)  # (N, 3, H, W)
    grid = torch.stack(
        [pixels[..., 0] * (2.0 / scene.width) - 1, pixels[..., 1] * (2.0 / scene.height) - 1], -1
    )
    sampled = torch.nn.functional.grid_sample(
        images, grid[:, None].float(), mode="bilinear", padding_mode="border", align_corners=False
    )[:, :, 0]  # (N, 3, M)
    weights = use.T.to(torch.float32)  # (N, M)
    total = (sampled * weights[:, None]).sum(0)  # (3, M)
    return (total / weights.sum(0).clamp_min(1.0)).T


def colmap_dense(scene: Scene, cfg: ColmapDenseConfig) -> dict:
    """The ``colmap_dense`` backend (COLMAP PatchMatch stereo + fusion); needs pycolmap built with CUDA."""
    from sparsecraft.mvs.ply import read_ply

    pycolmap = _import_pycolmap()
    if not getattr(pycolmap, "has_cuda", False):
        raise MVSError(
            "colmap_dense needs a CUDA build of pycolmap (pycolmap.has_cuda is False: COLMAP's PatchMatch "
            "stereo runs only on CUDA); use mvs=patchmatch, the built-in CPU/GPU stereo, instead"
        )
    with _workspace(cfg.workspace) as workspace:
        reconstruction, _, image_dir, _ = triangulate(scene, workspace, cfg)
        sparse_dir = workspace / "sparse_model"
        sparse_dir.mkdir(parents=True, exist_ok=True)
        reconstruction.write(sparse_dir)
        dense_dir = workspace / "dense"
        undistort = pycolmap.UndistortCameraOptions()
        undistort.max_image_size = cfg.max_image_size
        pycolmap.undistort_images(dense_dir, sparse_dir, image_dir, undistort_options=undistort)
        stereo = pycolmap.PatchMatchOptions()
        stereo.max_image_size = cfg.max_image_size
        stereo.window_radius = cfg.window_radius
        stereo.num_iterations = cfg.num_iterations
        stereo.geom_consistency = cfg.geom_consistency
        stereo.filter_min_ncc = cfg.filter_min_ncc
        stereo.filter_min_num_consistent = cfg.filter_min_num_consistent
        pycolmap.patch_match_stereo(dense_dir, options=stereo)
        fusion = pycolmap.StereoFusionOptions()
        fusion.min_num_pixels = cfg.fusion_min_num_pixels
        fusion.max_reproj_error = cfg.fusion_max_reproj_error
        fusion.max_depth_error = cfg.fusion_max_depth_error
        fusion.max_normal_error = cfg.fusion_max_normal_error
        fused_path = dense_dir / "fused.ply"
        pycolmap.stereo_fusion(
            fused_path, dense_dir, input_type="geometric" if cfg.geom_consistency else "photometric",
            options=fusion, output_type="PLY",
        )  # fmt: skip
        cloud = read_ply(fused_path)
    if cloud.normals is None or cloud.colours is None:
        raise MVSError(f"{fused_path}: COLMAP's fused cloud lacks normals or colours")
    return {
        "points": torch.from_numpy(cloud.points),
        "normals": torch.from_numpy(cloud.normals),
        "colours": torch.from_numpy(cloud.colours),
        "info": {"num_fused": len(cloud.points)},
    }
