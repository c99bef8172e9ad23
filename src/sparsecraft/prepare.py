"""Structure from motion for photos without poses: ``python -m sparsecraft.prepare images=DIR out=DIR``.

Runs pycolmap's SIFT extraction, exhaustive matching and incremental mapping, and writes the layout
``sparsecraft.scene.colmap.load_colmap`` reads: ``out/images`` (copies of the photos) and the largest
model in ``out/sparse/0``. Options (``key=value``): ``single_camera`` (true: one shared camera, as for
photos from one device; default true), ``camera_model`` (default SIMPLE_RADIAL), ``num_threads``.
"""

from __future__ import annotations

import logging
import shutil
import sys
import tempfile
from pathlib import Path

from sparsecraft.cli import run_key_value_command
from sparsecraft.errors import ConfigError, SceneError

log = logging.getLogger("sparsecraft.prepare")


def run_sfm(
    images: str | Path,
    out: str | Path,
    single_camera: bool = True,
    camera_model: str = "SIMPLE_RADIAL",
    num_threads: int = -1,
) -> Path:
    """Estimate poses and intrinsics of the photos in ``images``; returns the model folder ``out/sparse/0``.

    Raises SceneError naming the folder when it holds fewer than 2 images or when mapping registers fewer
    than 2 of them, and ConfigError for an unknown camera model.
    """
    import pycolmap

    from sparsecraft.scene.io import list_images

    images, out = Path(images), Path(out)
    if not images.is_dir():
        raise SceneError(f"image folder not found: {images}")
    photos = list_images(images)
    if len(photos) < 2:
        raise SceneError(f"{images}: structure from motion needs at least 2 images, found {len(photos)}")
    image_dir = out / "images"
    image_dir.mkdir(parents=True, exist_ok=True)
    if image_dir.resolve() != images.resolve():
        for photo in photos:
            shutil.copy2(photo, image_dir / photo.name)
    names = [photo.name for photo in photos]

    database = out / "database.db"
    if database.exists():
        database.unlink()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = num_threads
    mode = pycolmap.CameraMode.SINGLE if single_camera else pycolmap.CameraMode.PER_IMAGE
    try:
        pycolmap.extract_features(
            database, image_dir, image_names=names, camera_mode=mode, reader_options=reader,
            extraction_options=extraction,
        )  # fmt: skip
    except (ValueError, RuntimeError) as error:
        raise ConfigError(f"camera_model={camera_model!r}: feature extraction failed: {error}") from error
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = num_threads
    pycolmap.match_exhaustive(database, matching_options=matching)

    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = num_threads
    with tempfile.TemporaryDirectory(dir=out, prefix=".mapping-") as scratch:
        models = pycolmap.incremental_mapping(database, image_dir, scratch, options=options)
        if not models:
            raise SceneError(f"{images}: structure from motion registered no images (too few matches)")
        best = max(models.values(), key=lambda model: model.num_reg_images())
        if best.num_reg_images() < 2:
            raise SceneError(f"{images}: structure from motion registered only {best.num_reg_images()} image")
        model_dir = out / "sparse" / "0"
        staging = out / "sparse" / ".0.tmp"
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True)
        best.write(staging)
        shutil.rmtree(model_dir, ignore_errors=True)
        staging.replace(model_dir)
    registered, points = best.num_reg_images(), best.num_points3D()
    log.info("registered %d of %d images, %d points -> %s", registered, len(photos), points, model_dir)
    return model_dir


def main(argv: list[str] | None = None) -> int:
    """``python -m sparsecraft.prepare images=DIR out=DIR [single_camera=true] [camera_model=...]``."""
    return run_key_value_command("sparsecraft.prepare", __doc__, prepare_scene, argv)


def prepare_scene(argv: list[str]) -> str:
    """Run structure from motion as the ``key=value`` tokens ``argv`` say; returns the summary line."""
    known = {"images", "out", "single_camera", "camera_model", "num_threads"}
    options: dict[str, str] = {}
    for token in argv:
        key, sep, value = token.partition("=")
        if not sep or key not in known:
            raise ConfigError(f"argument {token!r}: expected key=value with key in {sorted(known)}")
        options[key] = value
    for key in ("images", "out"):
        if key not in options:
            raise ConfigError(f"missing {key}=DIR (python -m sparsecraft.prepare images=DIR out=DIR)")
    threads = options.get("num_threads", "-1")
    if not threads.lstrip("-").isdigit():
        raise ConfigError(f"num_threads={threads!r}: expected an integer")
    model_dir = run_sfm(
        options["images"], options["out"],
        single_camera=options.get("single_camera", "true").lower() in ("1", "true", "yes"),
        camera_model=options.get("camera_model", "SIMPLE_RADIAL"),
        num_threads=int(threads),
    )  # fmt: skip
    return f"COLMAP model written to {model_dir}; images in {Path(options['out']) / 'images'}"


if __name__ == "__main__":
    sys.exit(main())
