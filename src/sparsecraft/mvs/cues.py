"""MVS cues (points, normals, colours in the scene frame), the backend dispatcher and the on-disk cache.

``extract_cues(scene, views, cfg)`` checks the view selection, looks the result up in the cache, runs the
backend named by ``cfg.backend`` otherwise, drops points outside the bounding sphere, and refuses (MVSError)
to return fewer than ``cfg.min_points`` points. Configs are small dataclasses, one per backend, so Hydra can
build them with ``_target_``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import logging
import time
import zipfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from sparsecraft.errors import ConfigError, MVSError, OutputError
from sparsecraft.mvs.cloud import MVSCues
from sparsecraft.mvs.colmap_backends import ColmapDenseConfig, ColmapSparseConfig, colmap_dense, colmap_sparse
from sparsecraft.mvs.dense import viewing_angles
from sparsecraft.mvs.file_backend import FileConfig, cues_from_file
from sparsecraft.mvs.patchmatch import PatchMatchConfig, run_patchmatch
from sparsecraft.mvs.planesweep import PlaneSweepConfig, run_planesweep
from sparsecraft.scene.io import atomic_write_bytes

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from sparsecraft.scene.scene import Scene

log = logging.getLogger(__name__)

# Bump when the cache layout changes; edits to the backends' sources change the key by themselves.
CACHE_FORMAT = "mvs-cache-1"

# The one registry of backends: name -> (its config dataclass, the function that runs it on a Scene and
# returns points, normals, colours (M, 3) in the scene frame and an info dict). A config's ``backend``
# field defaults to its name, and a Hydra node is recognised by its ``_target_``.
BACKENDS: dict[str, tuple[type, Callable[..., dict]]] = {
    "patchmatch": (PatchMatchConfig, run_patchmatch),
    "planesweep": (PlaneSweepConfig, run_planesweep),
    "colmap_sparse": (ColmapSparseConfig, colmap_sparse),
    "colmap_dense": (ColmapDenseConfig, colmap_dense),
    "file": (FileConfig, cues_from_file),
}
BACKEND_CONFIGS = {name: config for name, (config, _) in BACKENDS.items()}
MVSConfig = PatchMatchConfig | PlaneSweepConfig | ColmapSparseConfig | ColmapDenseConfig | FileConfig

# Config fields that do not change the backend's output and so stay out of the cache key.
_NOT_IN_KEY = {"cache_dir", "min_points", "device", "chunk", "tile_rows", "workspace", "num_threads"}


# --------------------------------------------------------------------------------------------- config
def make_config(cfg: MVSConfig | Mapping[str, Any] | str | None = None, **overrides: Any) -> MVSConfig:
    """A backend config from a dataclass, a mapping with a ``backend`` key (e.g. a Hydra DictConfig),
    a backend name, or None (the patchmatch default). Unknown keys raise ConfigError naming them."""
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return dataclasses.replace(cfg, **overrides) if overrides else cfg
    if cfg is None:
        values: dict = {}
    elif isinstance(cfg, str):
        values = {"backend": cfg}
    elif isinstance(cfg, Mapping) or hasattr(cfg, "items"):
        values = {str(k): v for k, v in cfg.items() if k != "_target_"}
        target = cfg.get("_target_")
        if target is not None and "backend" not in values:
            values["backend"] = backend_of_target(str(target))
    else:
        raise ConfigError(
            f"mvs: expected a config dataclass, mapping or backend name, got {type(cfg).__name__}"
        )
    values.update(overrides)
    backend = values.get("backend", "patchmatch")
    if backend not in BACKEND_CONFIGS:
        raise ConfigError(f"mvs.backend: unknown backend {backend!r}; known: {', '.join(BACKEND_CONFIGS)}")
    config_type = BACKEND_CONFIGS[backend]
    known = {f.name for f in dataclasses.fields(config_type)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ConfigError(f"mvs ({backend}): unknown key(s) {unknown}; known: {sorted(known)}")
    return config_type(**values)


# ------------------------------------------------------------------------------------------ extraction
def extract_cues(
    scene: Scene,
    views: Sequence[int] | None = None,
    cfg: MVSConfig | Mapping[str, Any] | str | None = None,
    **overrides: Any,
) -> MVSCues:
    """MVS cues of ``scene`` from the views at positions ``views`` (all views when None).

    Returns MVSCues in the scene frame. Raises MVSError for fewer than 2 views, camera centres that (nearly)
    coincide, a backend failure, or fewer than ``cfg.min_points`` points inside the bounding sphere.
    """
    cfg = make_config(cfg, **overrides)
    positions = list(range(scene.num_views)) if views is None else [int(v) for v in views]
    if len(positions) < 2:
        named = [int(scene.view_ids[p]) for p in positions if 0 <= p < scene.num_views]
        raise MVSError(
            f"{cfg.backend}: MVS needs at least 2 training views, got {len(positions)} (view {named}); "
            "give more views (data.views=...) or train without cues (mvs=none)"
        )
    selected = scene.select(positions)
    check_baseline(selected, cfg.backend)
    view_ids = [int(v) for v in selected.view_ids]

    cache_path = None
    if cfg.cache_dir:
        key = cache_key(selected, cfg)
        digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]
        safe_name = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in selected.name)
        cache_path = Path(cfg.cache_dir) / f"{cfg.backend}-{safe_name}-{len(view_ids)}v-{digest}.npz"
        cached = load_cached(cache_path, key)
        if cached is not None:
            cues = MVSCues(**cached, backend=cfg.backend, view_ids=view_ids, from_cache=True)
            return _check_count(cues, cfg, selected)

    start = time.perf_counter()
    result = run_backend(selected, cfg)
    elapsed = time.perf_counter() - start
    points, normals, colours, dropped = clean_cloud(
        result["points"], result["normals"], result["colours"], radius=getattr(cfg, "radius", 1.0)
    )
    info = {k: v for k, v in result.get("info", {}).items() if _jsonable(v)}
    info.update({"seconds": round(elapsed, 3), "num_points": int(points.shape[0]), **dropped})
    cues = MVSCues(points, normals, colours, backend=cfg.backend, view_ids=view_ids, info=info)
    log.info("%s: %d points from views %s in %.1f s", cfg.backend, len(cues), view_ids, elapsed)
    _check_count(cues, cfg, selected)
    if cache_path is not None:
        save_cached(cache_path, key, cues)
    return cues


def backend_of_target(target: str) -> str:
    """The backend whose config class ``target`` (a Hydra ``_target_``) names; ConfigError otherwise."""
    for name, (config, _) in BACKENDS.items():
        if target == f"{config.__module__}.{config.__qualname__}":
            return name
    raise ConfigError(f"mvs._target_: {target!r} is no MVS backend config; known: {', '.join(BACKENDS)}")


def run_backend(scene: Scene, cfg: MVSConfig) -> dict:
    """Run the backend ``cfg.backend`` names (see ``BACKENDS``) on ``scene``."""
    entry = BACKENDS.get(cfg.backend)
    if entry is None or not isinstance(cfg, entry[0]):
        raise ConfigError(f"mvs: no backend {cfg.backend!r} for config type {type(cfg).__name__}")
    return entry[1](scene, cfg)


def check_baseline(scene: Scene, backend: str, relative_tolerance: float = 1e-3) -> None:
    """MVSError when all camera centres (nearly) coincide: depth cannot be triangulated."""
    centres = scene.camera_centres_scene.to(torch.float64)
    spread = torch.cdist(centres, centres).max()
    distance = centres.norm(dim=-1).mean().clamp_min(1e-12)
    if not torch.isfinite(spread) or spread <= relative_tolerance * distance:
        raise MVSError(
            f"{backend}: degenerate baseline, the {len(centres)} camera centres of views "
            f"{scene.view_ids.tolist()} lie within {float(spread):.3g} scene units of each other "
            f"(camera distance {float(distance):.3g}); MVS needs cameras at different positions"
        )


def clean_cloud(
    points: torch.Tensor | ArrayLike,
    normals: torch.Tensor | ArrayLike,
    colours: torch.Tensor | ArrayLike,
    radius: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict[str, int]]:
    """Float32 tensors; drop non-finite entries, zero normals and points outside the sphere of ``radius``;
    normalise normals; clamp colours to [0, 1]. Returns points, normals, colours and a dict of drop counts."""
    points = torch.as_tensor(points, dtype=torch.float32).reshape(-1, 3)
    normals = torch.as_tensor(normals, dtype=torch.float32).reshape(-1, 3)
    colours = torch.as_tensor(colours, dtype=torch.float32).reshape(-1, 3)
    finite = (
        torch.isfinite(points).all(-1) & torch.isfinite(normals).all(-1) & torch.isfinite(colours).all(-1)
    )
    length = normals.norm(dim=-1)
    has_normal = length > 1e-8
    inside = points.norm(dim=-1) <= radius
    keep = finite & has_normal & inside
    dropped = {
        "dropped_non_finite": int((~finite).sum()),
        "dropped_no_normal": int((finite & ~has_normal).sum()),
        "dropped_outside_sphere": int((finite & has_normal & ~inside).sum()),
    }
    normals = normals[keep] / length[keep, None]
    return (
        points[keep].contiguous(),
        normals.contiguous(),
        colours[keep].clamp(0.0, 1.0).contiguous(),
        dropped,
    )


def baseline_angles(scene: Scene) -> list[tuple[int, int, float]]:
    """(view id, view id, degrees) for every pair of views: the angle between their directions from the
    scene centre, which is what makes stereo hard (25-40 degrees is wide, over 60 rarely matches)."""
    angles = viewing_angles(scene.camera_centres_scene)
    ids = [int(v) for v in scene.view_ids]
    return [(ids[i], ids[j], float(angles[i, j])) for i in range(len(ids)) for j in range(i + 1, len(ids))]


def _check_count(cues: MVSCues, cfg: MVSConfig, scene: Scene) -> MVSCues:
    if len(cues) < cfg.min_points:
        detail = ", ".join(f"{k}={v}" for k, v in cues.info.items() if k.startswith("dropped") and v)
        pairs = sorted(baseline_angles(scene), key=lambda pair: pair[2])[:6]
        angles = ", ".join(f"{a}-{b} {degrees:.0f} deg" for a, b, degrees in pairs)
        raise MVSError(
            f"{cfg.backend}: only {len(cues)} points from views {cues.view_ids} (angles between views: "
            f"{angles}), fewer than mvs.min_points={cfg.min_points}" + (f" ({detail})" if detail else "")
            + "; remedies: add views (stereo needs pairs under ~40 deg apart), another backend "
            "(mvs=patchmatch, or mvs=colmap_dense with a CUDA build of pycolmap), your own cloud "
            "(mvs=file mvs.path=cloud.ply), a lower mvs.min_points, or mvs=none (no MVS losses)"
        )  # fmt: skip
    return cues


# ---------------------------------------------------------------------------------------------- cache
# The sources whose edits can change a cached cloud.
_BACKEND_SOURCES = (
    "cues.py", "cloud.py", "dense.py", "patchmatch.py", "planesweep.py", "fusion.py", "normals.py",
    "colmap_backends.py", "file_backend.py", "ply.py", "csrc/slanted_ncc_cpu.cpp",
)  # fmt: skip


def code_digest() -> str:
    """A digest of the backends' sources, so any change to a backend invalidates its cache entries."""
    folder = Path(__file__).parent
    digest = hashlib.sha256(CACHE_FORMAT.encode())
    for path in (folder / name for name in _BACKEND_SOURCES):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def data_digest(scene: Scene, cfg: MVSConfig) -> str:
    """A digest of the selected views' pixels and cameras (one name may label differently made scenes)."""
    digest = hashlib.blake2b(digest_size=16)
    for tensor in (scene.images, scene.intrinsics, scene.scene_to_camera):
        digest.update(np.ascontiguousarray(tensor.detach().cpu().numpy()).tobytes())
    if getattr(cfg, "use_masks", False) and scene.masks is not None:
        digest.update(np.ascontiguousarray(scene.masks.cpu().numpy()).tobytes())
    if isinstance(cfg, FileConfig):
        path = Path(cfg.path)
        stat = path.stat() if path.is_file() else None
        digest.update(
            f"{path.resolve()}|{stat.st_size if stat else -1}|{stat.st_mtime_ns if stat else -1}".encode()
        )
        digest.update(np.ascontiguousarray(scene.scene_to_world.cpu().numpy()).tobytes())
    return digest.hexdigest()


def cache_key(scene: Scene, cfg: MVSConfig) -> dict:
    """What a cached cloud depends on: scene name, view ids, image size, backend parameters, code, data."""
    params = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in _NOT_IN_KEY}
    return {
        "scene": scene.name,
        "views": [int(v) for v in scene.view_ids],
        "size": [int(scene.height), int(scene.width)],
        "backend": cfg.backend,
        "params": params,
        "code": code_digest(),
        "data": data_digest(scene, cfg),
    }


def load_cached(path: Path, key: dict) -> dict | None:
    """The cached arrays when ``path`` holds an entry with exactly this key, else None (a damaged or
    foreign file is ignored and will be overwritten)."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            if json.loads(str(data["key"])) != json.loads(json.dumps(key, sort_keys=True)):
                return None
            return {
                "points": torch.from_numpy(data["points"].astype(np.float32)),
                "normals": torch.from_numpy(data["normals"].astype(np.float32)),
                "colours": torch.from_numpy(data["colours"].astype(np.float32)),
                "info": json.loads(str(data["info"])),
            }
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as error:  # truncated: a bad zip
        log.warning("ignoring unreadable MVS cache entry %s (recomputed): %s", path, error)
        return None


def save_cached(path: Path, key: dict, cues: MVSCues) -> None:
    """Write the entry atomically (temporary file in the same folder, then rename)."""
    buffer = io.BytesIO()
    np.savez(
        buffer,
        points=cues.points.numpy(),
        normals=cues.normals.numpy(),
        colours=cues.colours.numpy(),
        key=np.array(json.dumps(key, sort_keys=True)),
        info=np.array(json.dumps(cues.info, sort_keys=True)),
    )
    try:
        atomic_write_bytes(path, buffer.getvalue())
    except OutputError as error:  # a cache that cannot be written only costs the next run the time
        log.warning("MVS cues not cached: %s", error)


def _jsonable(value: object) -> bool:
    try:
        json.dumps(value)
    except (TypeError, ValueError):
        return False
    return True
