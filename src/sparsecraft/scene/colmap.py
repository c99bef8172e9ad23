"""COLMAP models (binary or text, read and written through pycolmap) and the unit-sphere normalisation
rules shared by the readers of custom captures.

Layout read by ``load_colmap``:

    root/images/<name>          the images named in the model
    root/sparse/ or sparse/0/   cameras, images, points3D (.bin or .txt; rigs and frames when COLMAP >= 3.12)
    root/<masks_dir>/           optional masks named <name>, <name>.png or <name> with a .png suffix

COLMAP's cam_from_world is already an OpenCV world-to-camera, and its pixel convention (the centre of the
top-left pixel is (0.5, 0.5)) is ours, so intrinsics carry over unchanged. Cameras with lens distortion
are undistorted on load to the pinhole camera with the same focal lengths and principal point.

Normalisation rules (the world frame is the model's; scene_to_world is x -> s x + c, no rotation):
- ``"cameras"``: c = mean camera centre, s such that the farthest camera is at ``target_camera_distance``;
- ``"lookat"``: c = least-squares point closest to all optical axes, s such that the mean camera distance
  is ``target_camera_distance``;
- ``"points"``: c = median of the 3D points inside their per-axis 5-95 percentile box, s such that 95 % of
  all points lie within radius 0.9 of the scene origin.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from sparsecraft.errors import SceneError
from sparsecraft.scene.cameras import camera_centres, similarity_matrix
from sparsecraft.scene.io import (
    has_distortion,
    read_image,
    read_mask,
    stack_images,
    undistort_image,
    undistort_mask,
    write_image_atomic,
)
from sparsecraft.scene.scene import Scene

if TYPE_CHECKING:
    import pycolmap

NORMALISATIONS = ("cameras", "lookat", "points")
POINTS_INLIER_PERCENTILES = (5.0, 95.0)
POINTS_COVERAGE = 0.95
POINTS_RADIUS = 0.9
MIN_POINTS_FOR_NORMALISATION = 10


# ------------------------------------------------------------ normalisation
def optical_axes_centre(world_to_camera: torch.Tensor, name: str = "scene") -> torch.Tensor:
    """Least-squares point closest to all optical axes (the look-at point).

    Minimises sum_i |(I - d_i d_i^T)(x - o_i)|^2 over x. world_to_camera: (N, 4, 4). Returns (3,) float64.
    Raises SceneError when the axes are (nearly) parallel, where no such point is defined.
    """
    world_to_camera = world_to_camera.to(torch.float64)
    origins = camera_centres(world_to_camera)
    directions = world_to_camera[:, 2, :3]  # the camera z axis in world coordinates
    projectors = torch.eye(3, dtype=torch.float64) - directions[:, :, None] * directions[:, None, :]
    system = projectors.sum(dim=0)
    right = (projectors @ origins[..., None]).sum(dim=0)[:, 0]
    eigenvalues = torch.linalg.eigvalsh(system)
    if eigenvalues[0] < 1e-6 * eigenvalues[-1]:
        raise SceneError(
            f"{name}: the optical axes are (nearly) parallel, so there is no look-at point; "
            "use normalisation 'cameras' or 'points'"
        )
    return torch.linalg.solve(system, right)


def normalise_cameras(world_to_camera: torch.Tensor, target_camera_distance: float = 3.0) -> torch.Tensor:
    """scene_to_world (4, 4): centre = mean camera centre, farthest camera at ``target_camera_distance``."""
    centres = camera_centres(world_to_camera.to(torch.float64))
    centre = centres.mean(dim=0)
    farthest = float((centres - centre).norm(dim=-1).max())
    if farthest <= 0:
        raise SceneError("normalisation 'cameras' needs at least two distinct camera centres")
    return similarity_matrix(farthest / target_camera_distance, translation=centre)


def normalise_lookat(
    world_to_camera: torch.Tensor, target_camera_distance: float = 3.0, name: str = "scene"
) -> torch.Tensor:
    """scene_to_world (4, 4): centre = look-at point, mean camera distance ``target_camera_distance``."""
    centre = optical_axes_centre(world_to_camera, name)
    mean_distance = float((camera_centres(world_to_camera.to(torch.float64)) - centre).norm(dim=-1).mean())
    if mean_distance <= 0:
        raise SceneError(f"{name}: cameras sit at the look-at point; cannot normalise")
    return similarity_matrix(mean_distance / target_camera_distance, translation=centre)


def normalise_points(points: torch.Tensor, name: str = "scene") -> torch.Tensor:
    """scene_to_world (4, 4) from a point cloud (P, 3): robust median centre, 95 % of points in radius 0.9."""
    points = torch.as_tensor(points, dtype=torch.float64)
    if points.shape[0] < MIN_POINTS_FOR_NORMALISATION:
        raise SceneError(
            f"{name}: normalisation 'points' needs at least {MIN_POINTS_FOR_NORMALISATION} 3D points, "
            f"the model has {points.shape[0]}"
        )
    low_q, high_q = (q / 100.0 for q in POINTS_INLIER_PERCENTILES)
    low = torch.quantile(points, low_q, dim=0)
    high = torch.quantile(points, high_q, dim=0)
    inliers = points[((points >= low) & (points <= high)).all(dim=-1)]
    if inliers.shape[0] == 0:
        inliers = points
    centre = inliers.median(dim=0).values
    # "higher" picks an actual distance, so at least the stated fraction lies inside the radius.
    radius = float(torch.quantile((points - centre).norm(dim=-1), POINTS_COVERAGE, interpolation="higher"))
    if radius <= 0:
        raise SceneError(f"{name}: the 3D points all coincide; cannot normalise")
    return similarity_matrix(radius / POINTS_RADIUS, translation=centre)


def scene_to_world_for(
    rule: str,
    world_to_camera: torch.Tensor,
    points: torch.Tensor | None = None,
    target_camera_distance: float = 3.0,
    name: str = "scene",
) -> torch.Tensor:
    """Dispatch on a normalisation rule name (see the module docstring)."""
    if rule == "cameras":
        return normalise_cameras(world_to_camera, target_camera_distance)
    if rule == "lookat":
        return normalise_lookat(world_to_camera, target_camera_distance, name)
    if rule == "points":
        if points is None:
            raise SceneError(f"{name}: normalisation 'points' needs 3D points")
        return normalise_points(points, name)
    raise SceneError(f"{name}: unknown normalisation {rule!r}; choose one of {', '.join(NORMALISATIONS)}")


# -------------------------------------------------------------- camera models
def _camera_intrinsics(camera: pycolmap.Camera, where: str) -> tuple[np.ndarray, dict[str, float]]:
    """pycolmap Camera -> K (3, 3) and distortion coefficients (OpenCV names)."""
    model = camera.model.name
    p = [float(v) for v in camera.params]
    if model == "SIMPLE_PINHOLE":
        fx = fy = p[0]
        cx, cy, distortion = p[1], p[2], {}
    elif model == "PINHOLE":
        fx, fy, cx, cy = p[:4]
        distortion = {}
    elif model == "SIMPLE_RADIAL":
        fx = fy = p[0]
        cx, cy, distortion = p[1], p[2], {"k1": p[3]}
    elif model == "RADIAL":
        fx = fy = p[0]
        cx, cy, distortion = p[1], p[2], {"k1": p[3], "k2": p[4]}
    elif model == "OPENCV":
        fx, fy, cx, cy = p[:4]
        distortion = {"k1": p[4], "k2": p[5], "p1": p[6], "p2": p[7]}
    else:
        raise SceneError(
            f"{where}: camera {camera.camera_id} uses the COLMAP model {model}, which is not supported "
            "(supported: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV); undistort the images "
            "with `colmap image_undistorter` first"
        )
    if fx <= 0 or fy <= 0:
        raise SceneError(f"{where}: camera {camera.camera_id} has a non-positive focal length")
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return K, distortion


def _pose_matrix(image: pycolmap.Image) -> np.ndarray:
    """World-to-camera (4, 4) of a pycolmap Image (pycolmap 3.x property or 4.x method)."""
    pose = image.cam_from_world
    if callable(pose):
        pose = pose()
    matrix = np.eye(4)
    matrix[:3, :4] = np.asarray(pose.matrix(), dtype=np.float64)
    return matrix


def find_model_dir(root: Path, sparse_dir: str = "sparse") -> Path:
    """``root/sparse_dir`` when it holds a model, else ``root/sparse_dir/0``; SceneError naming both."""
    candidates = [root / sparse_dir, root / sparse_dir / "0"]
    for candidate in candidates:
        if any((candidate / f"cameras{suffix}").is_file() for suffix in (".bin", ".txt")):
            return candidate
    raise SceneError(f"no COLMAP model (cameras.bin / cameras.txt) in {candidates[0]} or {candidates[1]}")


def read_reconstruction(model_dir: Path) -> pycolmap.Reconstruction:
    """pycolmap.Reconstruction of a model folder, with SceneError naming it on failure."""
    import pycolmap

    try:
        return pycolmap.Reconstruction(str(model_dir))
    except (ValueError, RuntimeError, OSError) as error:
        raise SceneError(f"cannot read the COLMAP model in {model_dir}: {error}") from error


def model_points(reconstruction: pycolmap.Reconstruction) -> tuple[torch.Tensor, torch.Tensor]:
    """3D points (P, 3) float64 and their colours (P, 3) float32 in [0, 1] of a pycolmap Reconstruction."""
    points = reconstruction.points3D
    if len(points) == 0:
        return torch.zeros(0, 3, dtype=torch.float64), torch.zeros(0, 3)
    ids = sorted(points.keys())
    xyz = np.stack([np.asarray(points[i].xyz, dtype=np.float64) for i in ids])
    rgb = np.stack([np.asarray(points[i].color, dtype=np.float32) / 255.0 for i in ids])
    return torch.from_numpy(xyz), torch.from_numpy(rgb)


def _find_mask(folder: Path, image_name: str) -> Path:
    same_path_png = folder / Path(image_name).with_suffix(".png")
    candidates = [folder / image_name, folder / f"{image_name}.png", same_path_png]
    candidates += [folder / f"{Path(image_name).stem}.png"] if same_path_png.parent != folder else []
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise SceneError(f"mask for image {image_name} not found (tried {', '.join(str(c) for c in candidates)})")


# --------------------------------------------------------------------- reading
def load_colmap(
    root: str | os.PathLike,
    images_dir: str = "images",
    sparse_dir: str = "sparse",
    normalisation: str = "cameras",
    masks_dir: str | None = None,
    target_camera_distance: float = 3.0,
    name: str | None = None,
) -> Scene:
    """Read a COLMAP model and its images (registered images only, ordered by image name).

    Distorted cameras (SIMPLE_RADIAL, RADIAL, OPENCV) are undistorted on load; other non-pinhole models
    raise SceneError. ``metadata["points3D"]`` / ``["points3D_rgb"]`` carry the model's sparse points
    (world frame). Raises SceneError naming the folder / file for a missing model or image, an image whose
    size differs from its camera, or an unknown normalisation.
    """
    root = Path(root)
    if not root.is_dir():
        raise SceneError(f"COLMAP scene folder not found: {root}")
    if normalisation not in NORMALISATIONS:
        raise SceneError(
            f"{root}: unknown normalisation {normalisation!r}; choose one of {', '.join(NORMALISATIONS)}"
        )
    model_dir = find_model_dir(root, sparse_dir)
    reconstruction = read_reconstruction(model_dir)
    images_folder = root / images_dir
    if not images_folder.is_dir():
        raise SceneError(f"image folder not found: {images_folder}")
    registered = [image for image in reconstruction.images.values() if image.has_pose]
    if not registered:
        raise SceneError(f"{model_dir}: the model has no registered images")
    registered.sort(key=lambda image: image.name)

    arrays, masks, paths, intrinsics, world_to_camera = [], [], [], [], []
    for image in registered:
        camera = reconstruction.cameras[image.camera_id]
        K, distortion = _camera_intrinsics(camera, str(model_dir))
        path = images_folder / image.name
        pixels = read_image(path)[..., :3]
        if pixels.shape[:2] != (camera.height, camera.width):
            raise SceneError(
                f"image {path} is {pixels.shape[1]}x{pixels.shape[0]} but its COLMAP camera "
                f"{camera.camera_id} is {camera.width}x{camera.height}"
            )
        mask = None
        if masks_dir is not None:
            mask_path = _find_mask(root / masks_dir, image.name)
            mask = read_mask(mask_path)
            if mask.shape != pixels.shape[:2]:
                raise SceneError(f"mask {mask_path} is {mask.shape[1]}x{mask.shape[0]}, image {path} differs")
        if has_distortion(distortion):
            pixels = undistort_image(pixels, torch.from_numpy(K), distortion).numpy()
            if mask is not None:
                mask = undistort_mask(mask, torch.from_numpy(K), distortion).numpy()
        arrays.append(pixels)
        masks.append(mask)
        paths.append(path)
        intrinsics.append(K)
        world_to_camera.append(_pose_matrix(image))

    world_to_camera_t = torch.from_numpy(np.stack(world_to_camera))
    points, colours = model_points(reconstruction)
    scene_name = name or root.name
    scene_to_world = scene_to_world_for(
        normalisation, world_to_camera_t, points, target_camera_distance, name=str(model_dir)
    )
    return Scene(
        images=stack_images(arrays, paths),
        masks=None if masks_dir is None else torch.from_numpy(np.stack(masks)),
        intrinsics=torch.from_numpy(np.stack(intrinsics)),
        world_to_camera=world_to_camera_t,
        scene_to_world=scene_to_world,
        names=[image.name for image in registered],
        name=scene_name,
        metadata={
            "format": "colmap",
            "root": str(root),
            "model": str(model_dir),
            "normalisation": normalisation,
            "points3D": points,
            "points3D_rgb": colours,
        },
    )


# --------------------------------------------------------------------- writing
def write_colmap(
    scene: Scene,
    root: str | os.PathLike,
    binary: bool = True,
    points: torch.Tensor | None = None,
    colours: torch.Tensor | None = None,
    images_dir: str = "images",
    sparse_dir: str = "sparse",
    masks_dir: str = "masks",
) -> Path:
    """Write ``scene`` as a COLMAP model in the world frame plus its images (PNG or JPEG by name).

    One PINHOLE camera per view (per-view intrinsics; a skew term, tiny in DTU, cannot be represented and is
    dropped), cam_from_world = world_to_camera, and optional 3D ``points`` (P, 3) (world frame) with
    ``colours`` (P, 3) in [0, 1] and empty tracks. Masks, when present, go to ``root/masks_dir/<name>``
    with a .png suffix.
    Model files are written to a temporary folder and moved into ``root/sparse_dir`` one by one.
    Returns the model folder.
    """
    import pycolmap

    root = Path(root)
    model_dir = root / sparse_dir
    mask_names = [str(Path(n).with_suffix(".png")) for n in scene.names]
    duplicate_masks = scene.masks is not None and len(set(mask_names)) != len(mask_names)
    if len(set(scene.names)) != len(scene.names) or duplicate_masks:
        raise SceneError(f"{scene.name}: image names must be unique to write a COLMAP model")
    reconstruction = pycolmap.Reconstruction()
    for index in range(scene.num_views):
        K = scene.intrinsics[index].to(torch.float64).numpy()
        camera = pycolmap.Camera(
            camera_id=index + 1,
            model="PINHOLE",
            width=scene.width,
            height=scene.height,
            params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
        )
        reconstruction.add_camera_with_trivial_rig(camera)
        extrinsics = scene.world_to_camera[index].to(torch.float64).numpy()
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(extrinsics[:3, :3]), extrinsics[:3, 3].copy())
        image = pycolmap.Image(name=scene.names[index], camera_id=index + 1, image_id=index + 1)
        reconstruction.add_image_with_trivial_frame(image, pose)
    if points is not None:
        xyz = torch.as_tensor(points, dtype=torch.float64).numpy()
        rgb = np.zeros_like(xyz, dtype=np.uint8) if colours is None else _colour_bytes(colours)
        for position, colour in zip(xyz, rgb):
            reconstruction.add_point3D(position, pycolmap.Track(), colour)

    for index, image_name in enumerate(scene.names):
        write_image_atomic(root / images_dir / image_name, scene.images[index])
        if scene.masks is not None:
            write_image_atomic(root / masks_dir / mask_names[index], scene.masks[index])

    model_dir.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=model_dir, prefix=".writing-"))
    try:
        if binary:
            reconstruction.write_binary(str(staging))
        else:
            reconstruction.write_text(str(staging))
        written = list(staging.iterdir())
        # A stale model in the other format would shadow or contradict this one: readers prefer .bin.
        other_suffix = ".txt" if binary else ".bin"
        for file in written:
            stale = model_dir / f"{file.stem}{other_suffix}"
            if stale.is_file():
                stale.unlink()
        for file in written:
            os.replace(file, model_dir / file.name)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return model_dir


def _colour_bytes(colours: torch.Tensor) -> np.ndarray:
    values = torch.as_tensor(colours, dtype=torch.float64).clamp(0, 1).numpy()
    return np.round(values * 255.0).astype(np.uint8)
