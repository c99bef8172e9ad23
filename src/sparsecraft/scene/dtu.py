"""DTU scans in the IDR / NeuS layout.

    root/image/*.png            the views, sorted by name (view i is the i-th file)
    root/mask/*.png             optional binary object masks, sorted by name (same order and count)
    root/cameras_sphere.npz     world_mat_i (K [R | t], DTU millimetres -> pixels) and scale_mat_i
                                (normalised unit-sphere frame -> millimetres); ``cameras.npz`` is the fallback

The world frame is DTU's (millimetres). K and world_to_camera come from decomposing world_mat_i;
scene_to_world is scale_mat_0 (all scale_mat_i must agree: they do in DTU, and a scene has one frame).
"""

from __future__ import annotations

import os
import re
import zipfile
from pathlib import Path

import numpy as np
import torch

from sparsecraft.errors import SceneError
from sparsecraft.scene.cameras import decompose_projection
from sparsecraft.scene.io import list_images, read_image, read_mask, stack_images
from sparsecraft.scene.scene import Scene

SCALE_MAT_RELATIVE_TOLERANCE = 1e-6


def scan_number(scan: object, root: str | os.PathLike | None) -> int | None:
    """The DTU scan of a data config: ``scan`` (24, "24" or "scan24"), else the last ``scan<N>`` in the
    scene folder's own name (``/data/dtu/scan24``, ``dtu_scan24``), else in its whole path; None if none."""
    if isinstance(scan, int) and not isinstance(scan, bool):
        return scan
    if isinstance(scan, str):
        match = re.fullmatch(r"(?:scan)?(\d+)", scan.strip())
        if match:
            return int(match.group(1))
    if root is None:
        return None
    for text in (Path(root).name, str(root)):
        found = re.findall(r"scan(\d+)", text)
        if found:
            return int(found[-1])
    return None


def _find_cameras_file(root: Path, cameras_file: str) -> Path:
    candidates = [root / cameras_file]
    if cameras_file == "cameras_sphere.npz":
        candidates.append(root / "cameras.npz")
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise SceneError(f"camera file not found: {' or '.join(str(c) for c in candidates)}")


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path) as archive:
            return {key: archive[key] for key in archive.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:  # a truncated npz is a bad zip
        raise SceneError(f"cannot read camera file {path}: {error}") from error


def _camera_matrices(cameras: dict[str, np.ndarray], index: int, path: Path) -> tuple[np.ndarray, np.ndarray]:
    world_key, scale_key = f"world_mat_{index}", f"scale_mat_{index}"
    for key in (world_key, scale_key):
        if key not in cameras:
            raise SceneError(f"{path}: key {key} missing")
    return np.asarray(cameras[world_key], dtype=np.float64), np.asarray(cameras[scale_key], dtype=np.float64)


def _common_scale_mat(scale_mats: list[np.ndarray], path: Path) -> np.ndarray:
    reference = scale_mats[0]
    tolerance = SCALE_MAT_RELATIVE_TOLERANCE * max(1.0, float(np.abs(reference).max()))
    for index, scale_mat in enumerate(scale_mats):
        if scale_mat.shape != (4, 4) or not np.all(np.isfinite(scale_mat)):
            raise SceneError(f"{path}: scale_mat_{index} is not a finite 4x4 matrix")
        if np.abs(scale_mat - reference).max() > tolerance:
            raise SceneError(
                f"{path}: scale_mat_{index} differs from scale_mat_0; one scene frame is required"
            )
    linear = reference[:3, :3]
    scale = abs(np.linalg.det(linear)) ** (1.0 / 3.0)
    gram = linear.T @ linear
    if scale <= 0 or not np.allclose(gram, scale**2 * np.eye(3), rtol=1e-5, atol=1e-8 * scale**2):
        raise SceneError(f"{path}: scale_mat_0 is not a similarity (uniform scale, rotation, translation)")
    return reference


def _count_cameras(cameras: dict[str, np.ndarray]) -> int:
    return sum(1 for key in cameras if key.startswith("world_mat_") and not key.startswith("world_mat_inv"))


def load_dtu(
    root: str | os.PathLike,
    cameras_file: str = "cameras_sphere.npz",
    load_masks: bool = True,
    name: str | None = None,
) -> Scene:
    """Read a DTU scan in the IDR / NeuS layout.

    Raises SceneError naming the path for a missing folder, camera file or image folder, an image count
    that differs from the camera count, an unreadable image or a mask whose size differs from its image;
    CameraError naming the key (``world_mat_7``) for a degenerate camera. Masks are read when
    ``load_masks`` and ``root/mask`` exists, else ``Scene.masks`` is None.
    """
    root = Path(root)
    if not root.is_dir():
        raise SceneError(f"DTU scene folder not found: {root}")
    cameras_path = _find_cameras_file(root, cameras_file)
    cameras = _load_npz(cameras_path)
    image_paths = list_images(root / "image")
    num_cameras = _count_cameras(cameras)
    if num_cameras != len(image_paths):
        # A gap in world_mat_0, world_mat_1, ... is a damaged file rather than a missing image: name it.
        missing = [f"world_mat_{i}" for i in range(len(image_paths)) if f"world_mat_{i}" not in cameras]
        raise SceneError(
            f"{len(image_paths)} images in {root / 'image'} but {num_cameras} cameras (world_mat_i) "
            f"in {cameras_path}" + (f" ({', '.join(missing[:3])} missing)" if missing else "")
        )

    intrinsics, world_to_camera, scale_mats = [], [], []
    for index in range(len(image_paths)):
        world_mat, scale_mat = _camera_matrices(cameras, index, cameras_path)
        K, extrinsics = decompose_projection(world_mat, name=f"{cameras_path}: world_mat_{index}")
        intrinsics.append(K)
        world_to_camera.append(extrinsics)
        scale_mats.append(scale_mat)
    scene_to_world = _common_scale_mat(scale_mats, cameras_path)

    arrays = [read_image(path)[..., :3] for path in image_paths]
    images = stack_images(arrays, image_paths)

    masks = None
    mask_folder = root / "mask"
    if load_masks and mask_folder.is_dir():
        mask_paths = list_images(mask_folder)
        if len(mask_paths) != len(image_paths):
            raise SceneError(f"{len(mask_paths)} masks in {mask_folder} but {len(image_paths)} images")
        mask_arrays = []
        for mask_path, image_path, image in zip(mask_paths, image_paths, arrays):
            mask = read_mask(mask_path)
            if mask.shape != image.shape[:2]:
                raise SceneError(
                    f"mask {mask_path} is {mask.shape[1]}x{mask.shape[0]}, "
                    f"image {image_path} is {image.shape[1]}x{image.shape[0]}"
                )
            mask_arrays.append(mask)
        masks = torch.from_numpy(np.stack(mask_arrays))

    return Scene(
        images=images,
        masks=masks,
        intrinsics=torch.from_numpy(np.stack(intrinsics)),
        world_to_camera=torch.from_numpy(np.stack(world_to_camera)),
        scene_to_world=torch.from_numpy(scene_to_world.copy()),
        names=[path.name for path in image_paths],
        name=name or root.name,
        metadata={"format": "dtu", "root": str(root), "cameras_file": str(cameras_path)},
    )
