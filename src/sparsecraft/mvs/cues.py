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
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from sparsecraft.errors import ConfigError, MVSError
from sparsecraft.mvs.colmap_backends import ColmapDenseConfig, ColmapSparseConfig
from sparsecraft.mvs.file_backend import FileConfig
from sparsecraft.mvs.patchmatch import PatchMatchConfig
from sparsecraft.mvs.planesweep import PlaneSweepConfig, viewing_angles
from sparsecraft.scene.io import atomic_write_bytes

log = logging.getLogger(__name__)

# Bump when the cache layout changes; edits to the backends' sources change the key by themselves.
CACHE_FORMAT = "mvs-cache-1"

BACKEND_CONFIGS = {
    "patchmatch": PatchMatchConfig,
    "planesweep": PlaneSweepConfig,
    "colmap_sparse": ColmapSparseConfig,
    "colmap_dense": ColmapDenseConfig,
    "file": FileConfig,
}
MVSConfig = PatchMatchConfig | PlaneSweepConfig | ColmapSparseConfig | ColmapDenseConfig | FileConfig

# Config fields that do not change the backend's output and so stay out of the cache key.
_NOT_IN_KEY = {"cache_dir", "min_points", "device", "chunk", "tile_rows", "workspace", "num_threads"}


@dataclass
class MVSCues:
    """An oriented, coloured point cloud.

    points: (M, 3) float32; normals: (M, 3) float32 unit; colours: (M, 3) float32 in [0, 1].
    frame: "scene" (the normalised training frame, the default) or "world" (the input data's frame).
    from_cache: whether extract_cues loaded it from the cache. info: backend diagnostics (counts, timings).
    """

    points: torch.Tensor
    normals: torch.Tensor
    colours: torch.Tensor
    frame: str = "scene"
    backend: str = ""
    view_ids: list[int] = field(default_factory=list)
    from_cache: bool = False
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def to_world(self, scene) -> MVSCues:
        """The same cloud in the scene's world frame (points by the similarity, normals by its rotation)."""
        if self.frame == "world":
            return self
        points, normals = transform_cloud(scene.scene_to_world, self.points, self.normals)
        return dataclasses.replace(self, points=points, normals=normals, frame="world")

    def to_scene(self, scene) -> MVSCues:
        """The same cloud in the scene (training) frame."""
        if self.frame == "scene":
            return self
        points, normals = transform_cloud(scene.world_to_scene, self.points, self.normals)
        return dataclasses.replace(self, points=points, normals=normals, frame="scene")

    def save_ply(self, path: str | os.PathLike, scene) -> Path:
        """Write the cloud in the WORLD frame (where users overlay it on their data) as a binary PLY."""
        from sparsecraft.mvs.ply import write_ply

        world = self.to_world(scene)
        return write_ply(path, world.points, world.normals, world.colours)


def transform_cloud(similarity: torch.Tensor, points: torch.Tensor, normals: torch.Tensor):
    """Apply a (4, 4) similarity to points (M, 3) and its rotation to normals (M, 3). Returns float32."""
    similarity = similarity.to(torch.float64)
    scale = torch.linalg.det(similarity[:3, :3]).abs() ** (1.0 / 3.0)
    rotation = similarity[:3, :3] / scale
    new_points = points.to(torch.float64) @ similarity[:3, :3].T + similarity[:3, 3]
    new_normals = torch.nn.functional.normalize(normals.to(torch.float64) @ rotation.T, dim=-1)
    return new_points.float(), new_normals.float()


# --------------------------------------------------------------------------------------------- config
def make_config(cfg=None, **overrides) -> MVSConfig:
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
def extract_cues(scene, views: Sequence[int] | None = None, cfg=None, **overrides) -> MVSCues:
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


def run_backend(scene, cfg: MVSConfig) -> dict:
    """Dispatch on the config's exact type (ColmapDenseConfig extends ColmapSparseConfig); each backend
    returns points, normals, colours (M, 3) in the scene frame and an info dict."""
    from sparsecraft.mvs.colmap_backends import colmap_dense, colmap_sparse
    from sparsecraft.mvs.file_backend import cues_from_file
    from sparsecraft.mvs.patchmatch import run_patchmatch
    from sparsecraft.mvs.planesweep import run_planesweep

    backends = {
        PatchMatchConfig: run_patchmatch,
        PlaneSweepConfig: run_planesweep,
        ColmapSparseConfig: colmap_sparse,
        ColmapDenseConfig: colmap_dense,
        FileConfig: cues_from_file,
    }
    backend = backends.get(type(cfg))
    if backend is None:
        raise ConfigError(f"mvs: no backend for config type {type(cfg).__name__}")
    return backend(scene, cfg)


def check_baseline(scene, backend: str, relative_tolerance: float = 1e-3) -> None:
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


def clean_cloud(points, normals, colours, radius: float = 1.0):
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


def baseline_angles(scene) -> list[tuple[int, int, float]]:
    """(view id, view id, degrees) for every pair of views: the angle between their directions from the
    scene centre, which is what makes stereo hard (25-40 degrees is wide, over 60 rarely matches)."""
    angles = viewing_angles(scene.camera_centres_scene)
    ids = [int(v) for v in scene.view_ids]
    return [(ids[i], ids[j], float(angles[i, j])) for i in range(len(ids)) for j in range(i + 1, len(ids))]


def _check_count(cues: MVSCues, cfg: MVSConfig, scene) -> MVSCues:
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
    "cues.py", "patchmatch.py", "planesweep.py", "fusion.py", "normals.py", "colmap_backends.py",
    "file_backend.py", "ply.py",
)  # fmt: skip


def code_digest() -> str:
    """A digest of the backends' sources, so any change to a backend invalidates its cache entries."""
    folder = Path(__file__).parent
    digest = hashlib.sha256(CACHE_FORMAT.encode())
    for path in (folder / name for name in _BACKEND_SOURCES):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def data_digest(scene, cfg: MVSConfig) -> str:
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


def cache_key(scene, cfg: MVSConfig) -> dict:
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
    except (OSError, KeyError, ValueError) as error:
        log.warning("ignoring unreadable MVS cache entry %s: %s", path, error)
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
    atomic_write_bytes(path, buffer.getvalue())


def _jsonable(value) -> bool:
    try:
        json.dumps(value)
    except (TypeError, ValueError):
        return False
    return True
