"""Scenes in the MVSNet camera layout: raw BlendedMVS and the MVSNet-preprocessed Tanks and Temples.

    root/cams/<id>_cam.txt         one camera per view, <id> = 00000000, 00000001, ... (pair.txt is ignored)
    root/blended_images/<id>.jpg   BlendedMVS (its <id>_masked.jpg files are skipped), or
    root/images/<id>.jpg           Tanks and Temples; .png and .jpeg are read too
    root/masks/<id>.<suffix>       optional object masks, any image suffix

A cam file (blank lines are optional):

    extrinsic
    r11 r12 r13 t1                 the 4x4 world-to-camera matrix, OpenCV axes (x right, y down, z forward)
    r21 r22 r23 t2
    r31 r32 r33 t3
    0 0 0 1

    intrinsic
    fx s cx                        the 3x3 K, in pixels of the image with the same <id>
    0 fy cy
    0 0 1

    DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]

The depth hypotheses of MVSNet are DEPTH_MIN + k DEPTH_INTERVAL for k = 0 .. DEPTH_NUM - 1, so a missing
DEPTH_MAX is DEPTH_MIN + DEPTH_INTERVAL (DEPTH_NUM - 1), with DEPTH_NUM = 192 (MVSNet's default number of
planes) when it is missing too. Depths are z-depths along the principal axis, in world units. K is used as
stored: MVSNet's preprocessing takes it from COLMAP, whose pixel convention (pixel centres at +0.5) is ours.

Normalisation (scene_to_world is x -> s x + c, no rotation):
- ``"depth_range"`` (default): c = least-squares point closest to all optical axes (the look-at point);
  s such that the points at DEPTH_MIN and DEPTH_MAX on every camera's principal axis lie within
  ``target_radius`` of c. The depth ranges bracket what each camera sees, so this sphere holds the object;
- ``"cameras"`` / ``"lookat"``: the rules of ``colmap.py`` (camera distance ``target_camera_distance``).

Image resampling is not the reader's job: the datamodule applies ``data.downscale`` (``Scene.downscale``).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from sparsecraft.errors import CameraError, SceneError
from sparsecraft.scene.cameras import camera_centres, similarity_matrix
from sparsecraft.scene.colmap import optical_axes_centre, scene_to_world_for
from sparsecraft.scene.io import (
    IMAGE_SUFFIXES,
    atomic_write_text,
    read_image,
    read_mask,
    stack_images,
    write_image_atomic,
)
from sparsecraft.scene.scene import Scene

log = logging.getLogger(__name__)

NORMALISATIONS = ("depth_range", "cameras", "lookat")
AUTO_IMAGE_DIRS = ("blended_images", "images")  # BlendedMVS first, then Tanks and Temples
CAM_SUFFIX = "_cam.txt"
MASKED_IMAGE_SUFFIX = "_masked"  # BlendedMVS ships <id>_masked.jpg next to <id>.jpg
DEFAULT_DEPTH_NUM = 192
ROTATION_TOLERANCE = 1e-3
BOTTOM_ROW_TOLERANCE = 1e-6
# K's principal point may lie at most this many image sizes outside the image (cx in [-W, 2W]); beyond
# that the cam file was made for other images (a different resolution or crop).
PRINCIPAL_POINT_MARGIN = 1.0
# write_mvsnet: a camera inside (or close to) the bounding sphere still gets a positive DEPTH_MIN.
MIN_NEAR_FRACTION = 1e-3
WRITE_IMAGE_SUFFIXES = ("jpg", "png")
LISTED_NAMES = 5  # how many offending files an error message names


# ----------------------------------------------------------------------------------------- cam files
@dataclass(frozen=True)
class MVSNetCamera:
    """One cam file. world_to_camera: (4, 4) float64 rigid (rotation snapped to the nearest orthonormal
    one); intrinsics: (3, 3) float64 with K[2, 2] = 1; depths in world units along the principal axis."""

    world_to_camera: np.ndarray
    intrinsics: np.ndarray
    depth_min: float
    depth_interval: float
    depth_num: int
    depth_max: float


class _CamLines:
    """A cursor over the non-blank lines of a cam file that keeps line numbers for error messages."""

    def __init__(self, path: Path, text: str) -> None:
        self.path = path
        self.lines = [(n, line.strip()) for n, line in enumerate(text.splitlines(), start=1) if line.strip()]
        self.position = 0

    def take(self, expected: str) -> tuple[int, str]:
        if self.position >= len(self.lines):
            last = self.lines[-1][0] if self.lines else 0
            raise SceneError(f"{self.path}: truncated cam file: expected {expected} after line {last}")
        line = self.lines[self.position]
        self.position += 1
        return line

    def keyword(self, word: str) -> None:
        number, line = self.take(f"the line '{word}'")
        if line.lower() != word:
            raise SceneError(f"{self.path} line {number}: expected the line '{word}', got {line!r}")

    def numbers(self, counts: tuple[int, ...], what: str) -> list[float]:
        expected = f"{' or '.join(map(str, counts))} numbers ({what})"
        number, line = self.take(expected)
        tokens = line.split()
        try:
            values = [float(token) for token in tokens]
        except ValueError:
            values = None
        if values is None or len(values) not in counts:
            raise SceneError(f"{self.path} line {number}: expected {expected}, got {line!r}")
        return values

    def finish(self) -> None:
        if self.position < len(self.lines):
            number, line = self.lines[self.position]
            raise SceneError(f"{self.path} line {number}: unexpected line after the depth range: {line!r}")


def rigid_extrinsic(matrix: np.ndarray, where: str) -> np.ndarray:
    """Check a (4, 4) world-to-camera matrix is rigid and return it with its rotation snapped (4, 4).

    Raises CameraError naming ``where`` for non-finite entries, a bottom row other than 0 0 0 1, or a
    rotation block that is not orthonormal within 1e-3 with determinant +1.
    """
    matrix = np.asarray(matrix, dtype=np.float64)
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        raise CameraError(f"{where}: the extrinsic is not a finite 4x4 matrix")
    if np.abs(matrix[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > BOTTOM_ROW_TOLERANCE:
        raise CameraError(f"{where}: the extrinsic's bottom row is {matrix[3].tolist()}, not 0 0 0 1")
    rotation = matrix[:3, :3]
    error = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    determinant = float(np.linalg.det(rotation))
    if error > ROTATION_TOLERANCE or determinant <= 0:
        raise CameraError(
            f"{where}: the extrinsic is not rigid: its rotation is not orthonormal within "
            f"{ROTATION_TOLERANCE} (max |R^T R - I| = {error:.3g}, det R = {determinant:.6g})"
        )
    # Downstream code inverts extrinsics as rigid transforms: make that exact.
    u, _, vt = np.linalg.svd(rotation)
    snapped = matrix.copy()
    snapped[:3, :3] = u @ vt
    return snapped


def pinhole_intrinsics(matrix: np.ndarray, where: str) -> np.ndarray:
    """Check a (3, 3) K is an upper-triangular pinhole matrix and return it scaled to K[2, 2] = 1.

    Raises CameraError naming ``where`` for non-finite entries, a non-pinhole layout or a non-positive
    focal length.
    """
    K = np.asarray(matrix, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise CameraError(f"{where}: the intrinsic is not a finite 3x3 matrix")
    tolerance = 1e-9 * max(1.0, float(np.abs(K).max()))
    below_diagonal = np.abs(K[[1, 2, 2], [0, 0, 1]]).max()
    if below_diagonal > tolerance or K[2, 2] <= 0:
        raise CameraError(
            f"{where}: the intrinsic {K.tolist()} is not a pinhole matrix [fx s cx; 0 fy cy; 0 0 1]"
        )
    K = K / K[2, 2]
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CameraError(f"{where}: non-positive focal length fx={K[0, 0]}, fy={K[1, 1]}")
    return K


def _depth_range(values: list[float], where: str) -> dict[str, float | int]:
    """DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]] -> the MVSNetCamera depth fields."""
    depth_min, depth_interval = values[0], values[1]
    depth_num = DEFAULT_DEPTH_NUM
    if len(values) >= 3:
        if not values[2].is_integer() or values[2] < 2:
            raise SceneError(f"{where}: DEPTH_NUM must be an integer >= 2, got {values[2]}")
        depth_num = int(values[2])
    depth_max = values[3] if len(values) == 4 else depth_min + depth_interval * (depth_num - 1)
    if not (np.isfinite([depth_min, depth_max]).all() and 0 < depth_min < depth_max):
        raise CameraError(
            f"{where}: the depth range [{depth_min}, {depth_max}] is not a positive interval "
            "(DEPTH_MIN > 0 and DEPTH_MAX > DEPTH_MIN are required)"
        )
    return {
        "depth_min": depth_min,
        "depth_interval": depth_interval,
        "depth_num": depth_num,
        "depth_max": depth_max,
    }


def parse_cam_file(path: str | os.PathLike) -> MVSNetCamera:
    """Read one ``<id>_cam.txt``. SceneError naming the file and line where the text does not parse,
    CameraError naming the file for a degenerate camera or depth range."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as error:
        raise SceneError(f"cannot read cam file {path}: {error}") from error
    lines = _CamLines(path, text)
    lines.keyword("extrinsic")
    extrinsic = [lines.numbers((4,), f"row {row + 1} of the 4x4 extrinsic") for row in range(4)]
    lines.keyword("intrinsic")
    intrinsic = [lines.numbers((3,), f"row {row + 1} of the 3x3 intrinsic") for row in range(3)]
    depths = lines.numbers((2, 3, 4), "DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]")
    lines.finish()
    return MVSNetCamera(
        world_to_camera=rigid_extrinsic(np.array(extrinsic), str(path)),
        intrinsics=pinhole_intrinsics(np.array(intrinsic), str(path)),
        **_depth_range(depths, str(path)),
    )


def format_cam_file(
    world_to_camera: np.ndarray, intrinsics: np.ndarray, depth_min: float, depth_max: float, depth_num: int
) -> str:
    """The text of a cam file with all four depth values. world_to_camera: (4, 4); intrinsics: (3, 3).
    Numbers are written with repr, which reads back to the same float64."""

    def rows(matrix: np.ndarray) -> list[str]:
        return [" ".join(repr(float(value)) for value in row) for row in np.asarray(matrix, dtype=np.float64)]

    interval = (depth_max - depth_min) / (depth_num - 1)
    depth_line = f"{float(depth_min)!r} {float(interval)!r} {int(depth_num)} {float(depth_max)!r}"
    lines = ["extrinsic", *rows(world_to_camera), "", "intrinsic", *rows(intrinsics), "", depth_line, ""]
    return "\n".join(lines)


# --------------------------------------------------------------------------------------- file listing
def _view_order(stem: str) -> tuple[int, int, str]:
    """Sort key: numeric ids by value (robust to unpadded ids), then other names alphabetically."""
    return (0, int(stem), "") if stem.isdigit() else (1, 0, stem)


def _names(paths: list[Path]) -> str:
    shown = ", ".join(str(p) for p in paths[:LISTED_NAMES])
    return shown + (f" and {len(paths) - LISTED_NAMES} more" if len(paths) > LISTED_NAMES else "")


def _files_by_stem(folder: Path, skip_masked: bool) -> dict[str, Path]:
    """Image files of ``folder`` keyed by stem; SceneError naming both files when two share a stem."""
    files: dict[str, Path] = {}
    for path in sorted(folder.iterdir()):
        if not path.is_file() or path.suffix not in IMAGE_SUFFIXES:
            continue
        if skip_masked and path.stem.endswith(MASKED_IMAGE_SUFFIX):
            continue
        if path.stem in files:
            raise SceneError(f"two image files for view {path.stem}: {files[path.stem]} and {path}")
        files[path.stem] = path
    return files


def _images_folder(root: Path, images_dir: str) -> Path:
    """``root/images_dir``, or for "auto" the first of blended_images/ and images/ that exists."""
    if images_dir != "auto":
        folder = root / images_dir
        if not folder.is_dir():
            raise SceneError(f"image folder not found: {folder}")
        return folder
    candidates = [root / name for name in AUTO_IMAGE_DIRS]
    for candidate in candidates:
        if candidate.is_dir():
            return candidate
    raise SceneError(
        f"no image folder in {root}: looked for {candidates[0]} (BlendedMVS) and {candidates[1]} "
        "(Tanks and Temples); set data.scene_loader.images_dir for another name"
    )


def _cam_files(folder: Path) -> dict[str, Path]:
    files = {p.name[: -len(CAM_SUFFIX)]: p for p in folder.iterdir() if p.name.endswith(CAM_SUFFIX)}
    if not files:
        raise SceneError(f"no cam files (<id>{CAM_SUFFIX}) in {folder}")
    return files


def _matched_stems(
    images: dict[str, Path], cams: dict[str, Path], cams_folder: Path, images_folder: Path
) -> list[str]:
    """The view stems in order; SceneError naming every image without a cam file and vice versa."""
    without_cam = sorted(set(images) - set(cams), key=_view_order)
    if without_cam:
        paths = [images[s] for s in without_cam]
        raise SceneError(f"{len(paths)} image(s) without a cam file in {cams_folder}: {_names(paths)}")
    without_image = sorted(set(cams) - set(images), key=_view_order)
    if without_image:
        paths = [cams[s] for s in without_image]
        raise SceneError(f"{len(paths)} cam file(s) without an image in {images_folder}: {_names(paths)}")
    return sorted(images, key=_view_order)


# ------------------------------------------------------------------------------------ images and masks
def _check_principal_point(K: np.ndarray, width: int, height: int, cam_path: Path, image_path: Path) -> None:
    """CameraError when K's principal point lies far outside the image: the cam file is for other images."""
    cx, cy = float(K[0, 2]), float(K[1, 2])
    margin_x, margin_y = PRINCIPAL_POINT_MARGIN * width, PRINCIPAL_POINT_MARGIN * height
    if not (-margin_x <= cx <= width + margin_x and -margin_y <= cy <= height + margin_y):
        raise CameraError(
            f"{cam_path}: principal point ({cx:.1f}, {cy:.1f}) lies far outside the {width}x{height} image "
            f"{image_path}; the cam file is for images of another size"
        )


def _read_images(
    stems: list[str], image_files: dict[str, Path], cameras: list[MVSNetCamera], cam_files: dict[str, Path]
) -> torch.Tensor:
    """Images (N, H, W, 3) float32 in view order, each checked against its camera's principal point."""
    arrays, paths = [], []
    for stem, camera in zip(stems, cameras):
        path = image_files[stem]
        pixels = read_image(path)[..., :3]
        _check_principal_point(camera.intrinsics, pixels.shape[1], pixels.shape[0], cam_files[stem], path)
        arrays.append(pixels)
        paths.append(path)
    return stack_images(arrays, paths)


def _read_masks(
    folder: Path, stems: list[str], image_paths: list[Path], size: tuple[int, int]
) -> torch.Tensor | None:
    """Masks (N, H, W) bool matched to the images by stem, or None when ``folder`` does not exist.

    size: (H, W) of the images. SceneError naming the file for a missing or extra mask or a size mismatch.
    """
    if not folder.is_dir():
        return None
    files = _files_by_stem(folder, skip_masked=False)
    missing = [path for stem, path in zip(stems, image_paths) if stem not in files]
    if missing:
        raise SceneError(
            f"{len(files)} masks in {folder} for {len(stems)} images: no mask <stem>.png/.jpg for "
            f"{_names(missing)}"
        )
    extra = sorted(set(files) - set(stems), key=_view_order)
    if extra:
        orphans = _names([files[stem] for stem in extra])
        raise SceneError(f"{len(files)} masks in {folder} for {len(stems)} images: no image for {orphans}")
    masks = []
    for stem, image_path in zip(stems, image_paths):
        mask = read_mask(files[stem])
        if mask.shape != size:
            raise SceneError(
                f"mask {files[stem]} is {mask.shape[1]}x{mask.shape[0]}, "
                f"image {image_path} is {size[1]}x{size[0]}"
            )
        masks.append(mask)
    return torch.from_numpy(np.stack(masks))


# ------------------------------------------------------------------------------------- normalisation
def depth_range_points(world_to_camera: torch.Tensor, depth_range: torch.Tensor) -> torch.Tensor:
    """The points at DEPTH_MIN and DEPTH_MAX on each camera's principal axis.

    world_to_camera: (N, 4, 4) rigid; depth_range: (N, 2) (min, max) z-depths. Returns (2N, 3) float64,
    the near points first.
    """
    world_to_camera = world_to_camera.to(torch.float64)
    depth_range = depth_range.to(torch.float64)
    centres = camera_centres(world_to_camera)
    axes = world_to_camera[:, 2, :3]  # unit z axis of each camera in world coordinates
    near = centres + depth_range[:, :1] * axes
    far = centres + depth_range[:, 1:] * axes
    return torch.cat([near, far])


def normalise_depth_range(
    world_to_camera: torch.Tensor, depth_range: torch.Tensor, target_radius: float = 1.0, name: str = "scene"
) -> torch.Tensor:
    """scene_to_world (4, 4): centre = look-at point, scale such that every point of
    ``depth_range_points`` lies within ``target_radius`` of it (see the module docstring).

    world_to_camera: (N, 4, 4); depth_range: (N, 2) in world units.
    """
    try:
        centre = optical_axes_centre(world_to_camera, name)
    except SceneError as error:
        raise SceneError(
            f"{name}: the optical axes are (nearly) parallel, so the depth-range rule has no centre; "
            "use data.scene_loader.normalisation=cameras"
        ) from error
    radius = float((depth_range_points(world_to_camera, depth_range) - centre).norm(dim=-1).max())
    if not radius > 0:
        raise SceneError(f"{name}: the depth ranges span a single point; cannot normalise")
    scale = radius / target_radius
    distances = (camera_centres(world_to_camera.to(torch.float64)) - centre).norm(dim=-1) / scale
    if float(distances.min()) <= target_radius:
        # Rendering assumes cameras outside the bounding sphere; loose depth ranges break that.
        log.warning(
            "%s: a camera lies %.3g scene units from the centre, inside the bounding sphere of radius %.3g "
            "(its depth range reaches behind it); consider normalisation=cameras",
            name,
            float(distances.min()),
            target_radius,
        )
    return similarity_matrix(scale, translation=centre)


def _check_options(root: Path, normalisation: str, target_radius: float) -> None:
    if normalisation not in NORMALISATIONS:
        raise SceneError(
            f"{root}: unknown normalisation {normalisation!r}; choose one of {', '.join(NORMALISATIONS)}"
        )
    if not target_radius > 0:
        raise SceneError(f"{root}: target_radius must be positive, got {target_radius}")


# --------------------------------------------------------------------------------------------- reading
def load_mvsnet(
    root: str | os.PathLike,
    images_dir: str = "auto",
    cams_dir: str = "cams",
    normalisation: str = "depth_range",
    target_radius: float = 1.0,
    load_masks: bool = True,
    masks_dir: str = "masks",
    target_camera_distance: float = 3.0,
    name: str | None = None,
) -> Scene:
    """Read a scene in the MVSNet layout (see the module docstring), views ordered by id.

    ``images_dir="auto"`` picks blended_images/ (BlendedMVS) or else images/ (Tanks and Temples). Masks are
    read when ``load_masks`` and ``root/masks_dir`` exists, else ``Scene.masks`` is None.
    ``metadata["depth_range"]`` is (N, 2) float64 (DEPTH_MIN, DEPTH_MAX) in world units.
    Raises SceneError naming the path for a missing folder, a cam file that does not parse (with its line),
    an image without a cam file or the reverse, or a mask that is missing or of another size; CameraError
    naming the cam file for a non-rigid extrinsic, a degenerate K or depth range, or a principal point far
    outside its image.
    """
    root = Path(root)
    if not root.is_dir():
        raise SceneError(f"MVSNet scene folder not found: {root}")
    _check_options(root, normalisation, target_radius)
    cams_folder = root / cams_dir
    if not cams_folder.is_dir():
        raise SceneError(f"cams folder not found: {cams_folder} (expected <id>{CAM_SUFFIX} files)")
    images_folder = _images_folder(root, images_dir)
    image_files = _files_by_stem(images_folder, skip_masked=True)
    if not image_files:
        raise SceneError(f"no image files (.png / .jpg) in {images_folder}")
    cam_files = _cam_files(cams_folder)
    stems = _matched_stems(image_files, cam_files, cams_folder, images_folder)
    # Cameras first: a broken cam file fails before any image is decoded.
    cameras = [parse_cam_file(cam_files[stem]) for stem in stems]
    images = _read_images(stems, image_files, cameras, cam_files)
    image_paths = [image_files[stem] for stem in stems]
    masks = None
    if load_masks:
        masks = _read_masks(root / masks_dir, stems, image_paths, tuple(images.shape[1:3]))

    world_to_camera = torch.from_numpy(np.stack([camera.world_to_camera for camera in cameras]))
    depth_range = torch.tensor([[c.depth_min, c.depth_max] for c in cameras], dtype=torch.float64)
    if normalisation == "depth_range":
        scene_to_world = normalise_depth_range(world_to_camera, depth_range, target_radius, str(cams_folder))
    else:
        scene_to_world = scene_to_world_for(
            normalisation, world_to_camera, None, target_camera_distance, name=str(cams_folder)
        )
    return Scene(
        images=images,
        masks=masks,
        intrinsics=torch.from_numpy(np.stack([camera.intrinsics for camera in cameras])),
        world_to_camera=world_to_camera,
        scene_to_world=scene_to_world,
        names=[path.name for path in image_paths],
        name=name or root.name,
        metadata={
            "format": "mvsnet",
            "root": str(root),
            "cams": str(cams_folder),
            "images": str(images_folder),
            "normalisation": normalisation,
            "depth_range": depth_range,
        },
    )


# --------------------------------------------------------------------------------------------- writing
def camera_sphere_depths(scene: Scene, radius: float = 1.0) -> torch.Tensor:
    """(N, 2) float64 (near, far) z-depths in world units of the scene-frame sphere of ``radius`` about
    the origin: z_c -/+ radius, z_c being the origin's depth in each camera (the exact range of z over the
    sphere). A camera inside or near the sphere gets near = 1e-3 far so that DEPTH_MIN stays positive.
    SceneError when the sphere lies entirely behind a camera."""
    centre_depth = scene.scene_to_camera[:, 2, 3].to(torch.float64)
    far = centre_depth + radius
    behind = (far <= 0).nonzero().flatten().tolist()
    if behind:
        raise SceneError(f"{scene.name}: the sphere of radius {radius} lies behind camera {behind[0]}")
    near = torch.maximum(centre_depth - radius, MIN_NEAR_FRACTION * far)
    return torch.stack([near, far], dim=-1) * scene.scene_scale


def write_mvsnet(
    scene: Scene,
    root: str | os.PathLike,
    image_ext: str = "jpg",
    images_dir: str = "blended_images",
    cams_dir: str = "cams",
    masks_dir: str = "masks",
    radius: float = 1.0,
    depth_num: int = DEFAULT_DEPTH_NUM,
) -> Path:
    """Write ``scene`` in the MVSNet layout: view i (in scene order) becomes id ``{i:08d}``.

    Cameras are the world frame's (world_to_camera, intrinsics); the depth line holds all four values,
    the range being ``camera_sphere_depths(scene, radius)`` with ``depth_num`` planes. Images go to
    ``root/images_dir/<id>.<image_ext>`` (jpg or png), masks (when present) to ``root/masks_dir/<id>.png``.
    No pair.txt is written. Raises CameraError for a non-rigid world_to_camera (the format cannot hold
    it). Returns ``root``.
    """
    root = Path(root)
    suffix = image_ext.lower().lstrip(".")
    if suffix not in WRITE_IMAGE_SUFFIXES:
        raise SceneError(f"image_ext must be one of {', '.join(WRITE_IMAGE_SUFFIXES)}, got {image_ext!r}")
    if depth_num < 2:
        raise SceneError(f"depth_num must be at least 2, got {depth_num}")
    depth_range = camera_sphere_depths(scene, radius).numpy()
    world_to_camera = scene.world_to_camera.to(torch.float64).numpy()
    intrinsics = scene.intrinsics.to(torch.float64).numpy()
    for index in range(scene.num_views):
        stem = f"{index:08d}"
        extrinsic = rigid_extrinsic(world_to_camera[index], f"{scene.name} view {index}")
        near, far = (float(v) for v in depth_range[index])
        text = format_cam_file(extrinsic, intrinsics[index], near, far, depth_num)
        atomic_write_text(root / cams_dir / f"{stem}{CAM_SUFFIX}", text)
        write_image_atomic(root / images_dir / f"{stem}.{suffix}", scene.images[index])
        if scene.masks is not None:
            write_image_atomic(root / masks_dir / f"{stem}.png", scene.masks[index])
    return root
