"""Image and mask files, atomic writes, and lens undistortion on load.

Images are float32 arrays in [0, 1] of shape (H, W, 3) or (H, W, 4); masks are bool (H, W). Every
reader raises SceneError naming the offending file; every writer goes through a temporary file in the
destination folder and ``os.replace`` so a crash never leaves a half-written file behind.
"""

from __future__ import annotations

import io
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image, UnidentifiedImageError

from sparsecraft.errors import OutputError, SceneError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")


# ------------------------------------------------------------------ reading
def _pil_to_float(image: Image.Image) -> np.ndarray:
    """PIL image -> float32 (H, W, 3) or (H, W, 4) in [0, 1], whatever the PIL mode."""
    if image.mode in ("I;16", "I;16B", "I;16L", "I"):
        grey = np.asarray(image, dtype=np.float64)
        grey = grey / (65535.0 if grey.max() > 255 or image.mode.startswith("I;16") else 255.0)
        return np.repeat(grey[..., None], 3, axis=-1).astype(np.float32)
    if image.mode == "P":
        image = image.convert("RGBA" if "transparency" in image.info else "RGB")
    elif image.mode == "LA":
        image = image.convert("RGBA")
    elif image.mode not in ("RGB", "RGBA"):
        image = image.convert("RGB")
    return np.asarray(image, dtype=np.float32) / 255.0


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image file as float32 (H, W, 3) or (H, W, 4) in [0, 1] (alpha kept when present)."""
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"image file not found: {path}")
    try:
        with Image.open(path) as image:
            image.load()
            return _pil_to_float(image)
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as error:
        raise SceneError(f"cannot read image {path}: {error}") from error


def read_mask(path: str | os.PathLike) -> np.ndarray:
    """Read a mask file as bool (H, W): a pixel is inside when its (max colour channel) value exceeds 0.5.

    An alpha channel in a mask file is ignored: masks are stored as grey or colour values.
    """
    values = read_image(path)
    return values[..., :3].max(axis=-1) > 0.5


def list_images(folder: str | os.PathLike) -> list[Path]:
    """Image files of ``folder`` sorted by name. Raises SceneError when the folder is missing or empty."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SceneError(f"image folder not found: {folder}")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix in IMAGE_SUFFIXES)
    if not files:
        raise SceneError(f"no image files (.png / .jpg) in {folder}")
    return files


def stack_images(arrays: Sequence[np.ndarray], paths: Sequence[Path]) -> torch.Tensor:
    """Stack equally sized (H, W, C) arrays into (N, H, W, C); SceneError naming the first odd file."""
    first = arrays[0].shape[:2]
    for array, path in zip(arrays, paths):
        if array.shape[:2] != first:
            raise SceneError(
                f"image {path} is {array.shape[1]}x{array.shape[0]}, but {paths[0]} is {first[1]}x{first[0]}"
            )
    return torch.from_numpy(np.stack(arrays))


# ------------------------------------------------------------------ writing
def current_umask() -> int:
    """The process's file-creation mask (read by setting it and putting it back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# The ending of the atomic writer's temporary files (``.NAME.XXXXXXXX.tmp`` beside ``NAME``).
TEMPORARY_SUFFIX = ".tmp"


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder and ``os.replace``, with the
    mode a plain ``open`` would give (0666 less the umask: mkstemp's temporary file is owner-only).

    Raises OutputError naming ``path`` when it cannot be written (a full disk, no permission); an
    earlier file at ``path`` is then left as it was."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        handle, temporary = tempfile.mkstemp(
            dir=path.parent, prefix=f".{path.name}.", suffix=TEMPORARY_SUFFIX
        )
    except OSError as error:
        raise unwritable(path, error) from error
    try:
        with os.fdopen(handle, "wb") as stream:
            stream.write(data)
            stream.flush()
            os.fsync(stream.fileno())
        os.chmod(temporary, 0o666 & ~current_umask())
        os.replace(temporary, path)
    except BaseException as error:
        if os.path.exists(temporary):
            os.unlink(temporary)
        if isinstance(error, OSError):
            raise unwritable(path, error) from error
        raise
    return path


def unwritable(path: Path, error: OSError) -> OutputError:
    """The error of an output that cannot be written, naming it and the system's reason."""
    return OutputError(f"cannot write {path}: {error.strerror or error}")


def stale_temporaries(folder: str | os.PathLike) -> list[Path]:
    """The temporary files ``atomic_write_bytes`` left in ``folder`` and below when its process was
    killed mid-write (``.NAME.XXXXXXXX.tmp``): never a finished output, and a checkpoint's is large."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(path for path in folder.rglob(f".*{TEMPORARY_SUFFIX}") if path.is_file())


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def to_uint8(array: np.ndarray | torch.Tensor) -> np.ndarray:
    """Float values in [0, 1] (any shape) -> rounded uint8; uint8 input passes through."""
    if isinstance(array, torch.Tensor):
        array = array.detach().cpu().numpy()
    array = np.asarray(array)
    if array.dtype == np.uint8:
        return array
    if array.dtype == bool:
        return array.astype(np.uint8) * 255
    return np.round(np.clip(array, 0.0, 1.0) * 255.0).astype(np.uint8)


def write_image_atomic(path: str | os.PathLike, array: np.ndarray | torch.Tensor) -> Path:
    """Write an image (H, W), (H, W, 3) or (H, W, 4) (float in [0, 1], bool or uint8) atomically.

    The format follows the suffix (PNG unless the name ends in .jpg / .jpeg).
    """
    path = Path(path)
    pixels = to_uint8(array)
    if pixels.ndim == 3 and pixels.shape[-1] == 1:
        pixels = pixels[..., 0]
    if pixels.ndim not in (2, 3) or (pixels.ndim == 3 and pixels.shape[-1] not in (3, 4)):
        raise SceneError(
            f"cannot write {path}: image shape {pixels.shape} is not (H, W), (H, W, 3) or (H, W, 4)"
        )
    image_format = "JPEG" if path.suffix.lower() in (".jpg", ".jpeg") else "PNG"
    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, format=image_format)
    return atomic_write_bytes(path, buffer.getvalue())


# ------------------------------------------------------------- undistortion
def distort_normalised(
    points: torch.Tensor, k1: float = 0.0, k2: float = 0.0, p1: float = 0.0, p2: float = 0.0, k3: float = 0.0
) -> torch.Tensor:
    """The OpenCV / COLMAP radial-tangential lens model on normalised image coordinates.

    points: (..., 2) undistorted (x, y) = (X/Z, Y/Z). Returns the distorted coordinates (..., 2).
    """
    x, y = points[..., 0], points[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    x_distorted = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    y_distorted = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return torch.stack([x_distorted, y_distorted], dim=-1)


def has_distortion(coefficients: dict[str, float]) -> bool:
    return any(abs(float(coefficients.get(key, 0.0))) > 0.0 for key in ("k1", "k2", "k3", "p1", "p2"))


def undistort_image(
    image: torch.Tensor | np.ndarray, intrinsics: torch.Tensor, coefficients: dict[str, float]
) -> torch.Tensor:
    """Resample a distorted image to the pinhole camera with the same ``intrinsics``.

    Inverse mapping: every output pixel centre is back-projected with K^-1, pushed through the lens model
    and looked up bilinearly in the distorted input. Output pixels whose source falls outside the input
    are 0. image: (H, W, C) float; intrinsics: (3, 3); coefficients: any of k1, k2, k3, p1, p2.
    Returns (H, W, C) float32.
    """
    image = torch.as_tensor(image, dtype=torch.float32)
    height, width = image.shape[:2]
    intrinsics = torch.as_tensor(intrinsics, dtype=torch.float64)
    fx, fy, skew = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 1]
    cx, cy = intrinsics[0, 2], intrinsics[1, 2]
    rows, cols = torch.meshgrid(
        torch.arange(height, dtype=torch.float64) + 0.5,
        torch.arange(width, dtype=torch.float64) + 0.5,
        indexing="ij",
    )
    y = (rows - cy) / fy
    x = (cols - cx - skew * y) / fx
    params = {key: float(coefficients.get(key, 0.0)) for key in ("k1", "k2", "k3", "p1", "p2")}
    distorted = distort_normalised(torch.stack([x, y], dim=-1), **params)
    source_x = fx * distorted[..., 0] + skew * distorted[..., 1] + cx
    source_y = fy * distorted[..., 1] + cy
    # grid_sample with align_corners=False puts pixel centres at +0.5, the convention used here.
    grid = torch.stack([2.0 * source_x / width - 1.0, 2.0 * source_y / height - 1.0], dim=-1).float()
    sampled = F.grid_sample(
        image.permute(2, 0, 1)[None], grid[None], mode="bilinear", padding_mode="zeros", align_corners=False
    )
    return sampled[0].permute(1, 2, 0).contiguous()


def undistort_mask(
    mask: torch.Tensor | np.ndarray, intrinsics: torch.Tensor, coefficients: dict[str, float]
) -> torch.Tensor:
    """Undistort a bool mask (H, W) like ``undistort_image`` and threshold at 0.5. Returns bool (H, W)."""
    mask = torch.as_tensor(np.asarray(mask), dtype=torch.float32)[..., None]
    return undistort_image(mask, intrinsics, coefficients)[..., 0] > 0.5
