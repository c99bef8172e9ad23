"""Blender (NeRF synthetic) and instant-ngp ``transforms*.json`` scenes.

Keys read, global or per frame (a frame's key overrides the global key of the same name):
- focal length: ``fl_x`` / ``fl_y`` in pixels, else ``camera_angle_x`` / ``camera_angle_y`` (full field of
  view in radians, fx = w / (2 tan(angle_x / 2))); fy defaults to fx;
- principal point ``cx`` / ``cy`` (default w / 2, h / 2) in our convention (pixel centres at +0.5);
  ``w`` / ``h`` must match the image file when given; ``skew`` (written by ``write_blender``) is optional;
- lens distortion ``k1 k2 k3 p1 p2`` (OpenCV radial-tangential, as instant-ngp): images and masks are
  undistorted on load to the pinhole camera with the same focal lengths and principal point;
- ``transform_matrix``: OpenGL camera-to-world (x right, y up, z backward), converted to OpenCV
  world-to-camera; ``file_path`` relative to the JSON file, with or without an extension.

RGBA images: alpha > 0.5 becomes the mask and the RGB values are kept as stored, without compositing on a
background (Blender renders store un-premultiplied colour; callers choose their background).

Normalisation (scene_to_world, x -> s x + c):
- ``"auto"`` (default): the ``sparsecraft_scene_to_world`` matrix when the JSON holds one (written by
  ``write_blender``, so exports round-trip exactly), else ``"lookat"``;
- ``"lookat"``: c = least-squares point closest to all optical axes; ``"cameras"``: c = mean camera centre;
  for both, s puts the mean camera distance at ``target_camera_distance`` (3.0) -- for NeRF synthetic
  scenes (cameras at radius 4, objects within about 1.3 of the origin) objects land within about radius 1;
- ``object_radius``: when given, s = object_radius (the sphere of that radius around c becomes the unit
  sphere) and c follows the rule (``"lookat"`` unless ``"cameras"`` is asked).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import torch

from sparsecraft.errors import CameraError, SceneError
from sparsecraft.scene.cameras import OPENGL_TO_OPENCV, camera_centres, similarity_matrix
from sparsecraft.scene.colmap import optical_axes_centre
from sparsecraft.scene.io import (
    IMAGE_SUFFIXES,
    atomic_write_text,
    has_distortion,
    read_image,
    stack_images,
    undistort_image,
    write_image_atomic,
)
from sparsecraft.scene.scene import Scene

STORED_NORMALISATION_KEY = "sparsecraft_scene_to_world"
ROTATION_TOLERANCE = 1e-4
DISTORTION_KEYS = ("k1", "k2", "k3", "p1", "p2")


def _find_transforms(root: Path, split: str, transforms_file: str | None) -> Path:
    candidates = [root / transforms_file] if transforms_file else [root / f"transforms_{split}.json"]
    if not transforms_file:
        candidates.append(root / "transforms.json")
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise SceneError(f"transforms file not found: {' or '.join(str(c) for c in candidates)}")


def _resolve_image_path(folder: Path, file_path: str, where: str) -> Path:
    path = Path(file_path)
    path = path if path.is_absolute() else folder / path
    if path.suffix in IMAGE_SUFFIXES and path.is_file():
        return path
    for suffix in IMAGE_SUFFIXES:
        candidate = path.with_name(path.name + suffix)
        if candidate.is_file():
            return candidate
    raise SceneError(f"{where}: image {file_path!r} not found (looked for {path} with and without .png/.jpg)")


def _intrinsics(keys: dict, width: int, height: int, where: str) -> np.ndarray:
    """K (3, 3) from merged global + per-frame keys."""
    try:
        if "fl_x" in keys:
            fx = float(keys["fl_x"])
        elif "camera_angle_x" in keys:
            fx = 0.5 * width / math.tan(0.5 * float(keys["camera_angle_x"]))
        else:
            raise SceneError(f"{where}: neither fl_x nor camera_angle_x is given")
        if "fl_y" in keys:
            fy = float(keys["fl_y"])
        elif "camera_angle_y" in keys:
            fy = 0.5 * height / math.tan(0.5 * float(keys["camera_angle_y"]))
        else:
            fy = fx
        cx = float(keys.get("cx", 0.5 * width))
        cy = float(keys.get("cy", 0.5 * height))
        skew = float(keys.get("skew", 0.0))
    except (TypeError, ValueError) as error:
        raise SceneError(f"{where}: malformed intrinsics: {error}") from error
    if not (fx > 0 and fy > 0 and all(math.isfinite(v) for v in (fx, fy, cx, cy, skew))):
        raise CameraError(f"{where}: degenerate intrinsics fx={fx}, fy={fy}, cx={cx}, cy={cy}")
    return np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def opengl_camera_to_world_to_opencv(transform_matrix: object, where: str) -> np.ndarray:
    """OpenGL camera-to-world (3, 4) or (4, 4) -> OpenCV world-to-camera (4, 4).

    The rotation block must be orthonormal within 1e-4 (it is then snapped to the nearest rotation);
    otherwise CameraError naming ``where``.
    """
    try:
        matrix = np.asarray(transform_matrix, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise CameraError(f"{where}: transform_matrix is not a numeric matrix") from error
    if matrix.shape not in ((3, 4), (4, 4)) or not np.all(np.isfinite(matrix)):
        raise CameraError(
            f"{where}: transform_matrix must be a finite 3x4 or 4x4 matrix, got shape {matrix.shape}"
        )
    camera_to_world = np.eye(4)
    camera_to_world[:3, :4] = matrix[:3, :4]
    camera_to_world = camera_to_world @ OPENGL_TO_OPENCV.numpy()
    rotation = camera_to_world[:3, :3]
    if np.abs(rotation.T @ rotation - np.eye(3)).max() > ROTATION_TOLERANCE or np.linalg.det(rotation) <= 0:
        raise CameraError(f"{where}: transform_matrix rotation is not orthonormal (degenerate camera)")
    u, _, vt = np.linalg.svd(rotation)
    rotation = u @ vt
    world_to_camera = np.eye(4)
    world_to_camera[:3, :3] = rotation.T
    world_to_camera[:3, 3] = -rotation.T @ camera_to_world[:3, 3]
    return world_to_camera


def _blender_normalisation(
    world_to_camera: torch.Tensor,
    rule: str,
    stored: object,
    target_camera_distance: float,
    object_radius: float | None,
    where: str,
) -> torch.Tensor:
    if rule not in ("auto", "lookat", "cameras"):
        raise SceneError(f"{where}: unknown normalisation {rule!r}; choose auto, lookat or cameras")
    if rule == "auto" and stored is not None and object_radius is None:
        matrix = torch.as_tensor(np.asarray(stored, dtype=np.float64))
        if matrix.shape != (4, 4) or not torch.isfinite(matrix).all():
            raise SceneError(f"{where}: {STORED_NORMALISATION_KEY} must be a finite 4x4 matrix")
        return matrix
    centres = camera_centres(world_to_camera)
    centre = centres.mean(dim=0) if rule == "cameras" else optical_axes_centre(world_to_camera, where)
    if object_radius is not None:
        scale = float(object_radius)
    else:
        scale = float((centres - centre).norm(dim=-1).mean()) / target_camera_distance
    if not scale > 0:
        raise SceneError(f"{where}: cannot normalise (scale {scale})")
    return similarity_matrix(scale, translation=centre)


def load_blender(
    root: str | os.PathLike,
    split: str = "train",
    transforms_file: str | None = None,
    normalisation: str = "auto",
    target_camera_distance: float = 3.0,
    object_radius: float | None = None,
    name: str | None = None,
) -> Scene:
    """Read ``root/transforms_{split}.json`` (falling back to ``root/transforms.json``), or
    ``root/transforms_file`` when given. See the module docstring for keys and normalisation.

    Masks come from the alpha channels when every image has one, else ``Scene.masks`` is None.
    Raises SceneError naming the file for missing / malformed JSON or images, CameraError naming the frame
    for a degenerate camera.
    """
    root = Path(root)
    if not root.is_dir():
        raise SceneError(f"Blender scene folder not found: {root}")
    json_path = _find_transforms(root, split, transforms_file)
    try:
        meta = json.loads(json_path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as error:
        raise SceneError(f"cannot read {json_path}: {error}") from error
    frames = meta.get("frames") if isinstance(meta, dict) else None
    if not isinstance(frames, list) or not frames:
        raise SceneError(f"{json_path}: no 'frames' list")
    global_keys = {key: value for key, value in meta.items() if key != "frames"}

    arrays, alphas, paths, intrinsics, world_to_camera = [], [], [], [], []
    for index, frame in enumerate(frames):
        where = f"{json_path} frame {index}"
        if not isinstance(frame, dict) or "file_path" not in frame or "transform_matrix" not in frame:
            raise SceneError(f"{where}: a frame needs 'file_path' and 'transform_matrix'")
        where = f"{json_path} frame {index} ({frame['file_path']})"
        keys = {**global_keys, **frame}
        path = _resolve_image_path(json_path.parent, str(frame["file_path"]), where)
        pixels = read_image(path)
        height, width = pixels.shape[:2]
        if ("w" in keys and int(keys["w"]) != width) or ("h" in keys and int(keys["h"]) != height):
            raise SceneError(
                f"{where}: image {path} is {width}x{height}, the JSON says {keys.get('w')}x{keys.get('h')}"
            )
        K = _intrinsics(keys, width, height, where)
        distortion = {key: float(keys[key]) for key in DISTORTION_KEYS if key in keys}
        if keys.get("is_fisheye"):
            raise SceneError(f"{where}: fisheye cameras are not supported")
        if has_distortion(distortion):
            pixels = undistort_image(pixels, torch.from_numpy(K), distortion).numpy()
        arrays.append(pixels[..., :3])
        alphas.append(pixels[..., 3] > 0.5 if pixels.shape[-1] == 4 else None)
        paths.append(path)
        intrinsics.append(K)
        world_to_camera.append(opengl_camera_to_world_to_opencv(frame["transform_matrix"], where))

    world_to_camera_t = torch.from_numpy(np.stack(world_to_camera))
    scene_to_world = _blender_normalisation(
        world_to_camera_t,
        normalisation,
        meta.get(STORED_NORMALISATION_KEY),
        target_camera_distance,
        object_radius,
        str(json_path),
    )
    masks = None
    if all(alpha is not None for alpha in alphas):
        masks = torch.from_numpy(np.stack(alphas))
    return Scene(
        images=stack_images(arrays, paths),
        masks=masks,
        intrinsics=torch.from_numpy(np.stack(intrinsics)),
        world_to_camera=world_to_camera_t,
        scene_to_world=scene_to_world,
        names=[path.name for path in paths],
        name=name or root.name,
        metadata={"format": "blender", "root": str(root), "transforms": str(json_path), "split": split},
    )


def write_blender(scene: Scene, root: str | os.PathLike, split: str = "train") -> Path:
    """Write ``root/transforms_{split}.json`` and ``root/{split}/<stem>.png`` (RGBA when the scene has masks).

    Every frame carries its own ``fl_x fl_y cx cy w h`` (and ``skew`` when non-zero); the global
    ``camera_angle_x`` of the first view keeps plain NeRF readers working when all views share it. Poses
    are the world frame's; scene_to_world is stored under ``sparsecraft_scene_to_world``. Returns the JSON
    path.
    """
    root = Path(root)
    stems = [Path(n).stem for n in scene.names]
    if len(set(stems)) != len(stems):
        raise SceneError(f"{scene.name}: image names must have unique stems to write a Blender scene")
    intrinsics = scene.intrinsics.to(torch.float64)
    camera_to_world = torch.linalg.inv(scene.world_to_camera.to(torch.float64)) @ OPENGL_TO_OPENCV
    frames = []
    for index, stem in enumerate(stems):
        image = scene.images[index]
        if scene.masks is not None:
            image = torch.cat([image, scene.masks[index, ..., None].to(image.dtype)], dim=-1)
        write_image_atomic(root / split / f"{stem}.png", image)
        K = intrinsics[index]
        frame = {
            "file_path": f"./{split}/{stem}",
            "transform_matrix": camera_to_world[index].tolist(),
            "fl_x": float(K[0, 0]),
            "fl_y": float(K[1, 1]),
            "cx": float(K[0, 2]),
            "cy": float(K[1, 2]),
            "w": scene.width,
            "h": scene.height,
        }
        if float(K[0, 1]) != 0.0:
            frame["skew"] = float(K[0, 1])
        frames.append(frame)
    meta = {
        "camera_angle_x": 2.0 * math.atan(0.5 * scene.width / float(intrinsics[0, 0, 0])),
        STORED_NORMALISATION_KEY: scene.scene_to_world.to(torch.float64).tolist(),
        "frames": frames,
    }
    return atomic_write_text(root / f"transforms_{split}.json", json.dumps(meta, indent=2))
