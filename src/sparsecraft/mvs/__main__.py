"""Standalone MVS cue extraction: ``python -m sparsecraft.mvs data=... views=... mvs=... out=DIR``.

Keys (``key=value`` tokens):
  data       a built-in synthetic scene name (``primitives``), ``dtu:<folder>`` (IDR/NeuS layout) or
             ``colmap:<folder>`` (a COLMAP model in <folder>/sparse with images in <folder>/images)
  views      (or data.views) comma-separated view indices, a named split (``dtu_recon_set0``), a count N
             (N views spread evenly) or ``all``; default all views of the scene
  mvs        backend: patchmatch (default), planesweep, colmap_sparse, colmap_dense, file
  mvs.<key>  any field of the backend's config (``mvs.window=9``, ``mvs.path=cloud.ply``)
  data.width / data.height / data.seed (synthetic scenes), data.downscale (any scene)
  out        output folder (default ``outputs/mvs``); receives ``<backend>_<N>v.ply`` (world frame) and
             ``<backend>_<N>v.json`` (the summary)
  cache_dir  cue cache folder (default: none)
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import yaml

from sparsecraft.cli import run_key_value_command
from sparsecraft.errors import ConfigError

if TYPE_CHECKING:
    from sparsecraft.scene.scene import Scene

log = logging.getLogger("sparsecraft.mvs")

_TOP_KEYS = {
    "data", "views", "data.views", "mvs", "out", "cache_dir", "data.width", "data.height", "data.seed",
    "data.downscale",
}  # fmt: skip


def parse_arguments(argv: list[str]) -> tuple[dict, dict]:
    """Split ``key=value`` tokens into top-level options and ``mvs.<field>`` overrides (values parsed as
    YAML scalars: numbers, true/false, null). Raises ConfigError naming a malformed or unknown token."""
    options: dict = {}
    overrides: dict = {}
    for token in argv:
        if "=" not in token:
            raise ConfigError(
                f"argument {token!r}: expected key=value (see python -m sparsecraft.mvs --help)"
            )
        key, raw = token.split("=", 1)
        key = key.strip().lstrip("+")
        value = yaml.safe_load(raw) if raw.strip() else None
        if key.startswith("mvs.") and key != "mvs.backend":
            overrides[key[4:]] = value
        elif key in _TOP_KEYS or key == "mvs.backend":
            options["mvs" if key == "mvs.backend" else key] = (
                raw if key in ("data", "views", "data.views") else value
            )
        else:
            raise ConfigError(
                f"argument {key!r}: unknown key; known: {', '.join(sorted(_TOP_KEYS))}, mvs.<field>"
            )
    return options, overrides


def load_scene(options: dict) -> tuple[Scene, list[int]]:
    """The scene named by ``data`` and the view positions to use."""
    from sparsecraft.scene.splits import resolve_views

    data = str(options.get("data", "primitives"))
    spec = options.get("views", options.get("data.views"))
    spec = None if spec is None else str(spec)
    if spec is not None and spec.strip().isdigit() and "," not in spec:
        spec = int(spec)  # a bare count: that many views spread evenly
    if data.startswith("dtu:"):
        from sparsecraft.scene.dtu import load_dtu

        scene = load_dtu(data[4:])
        views = resolve_views(spec, scene.num_views)
    elif data.startswith("colmap:"):
        from sparsecraft.scene.colmap import load_colmap

        scene = load_colmap(data[7:])
        views = resolve_views(spec, scene.num_views)
    else:
        from sparsecraft.scene.synthetic import NUM_LAYOUT_VIEWS, make_synthetic_scene

        # Render only the selected layout positions.
        layout_views = resolve_views(spec, NUM_LAYOUT_VIEWS)
        scene = make_synthetic_scene(
            data, views=layout_views, width=int(options.get("data.width", 400)),
            height=int(options.get("data.height", 300)), seed=int(options.get("data.seed", 0)),
        )  # fmt: skip
        views = list(range(scene.num_views))
    downscale = options.get("data.downscale")
    if downscale:
        scene = scene.downscale(float(downscale))
    return scene, views


def main(argv: list[str] | None = None) -> int:
    """Run the command; returns the exit status (0, or 2 with a one-line error on stderr)."""
    return run_key_value_command("sparsecraft.mvs", __doc__, extract_and_write, argv)


def extract_and_write(argv: list[str]) -> str:
    """Extract the cues the ``key=value`` tokens ``argv`` ask for and write their PLY and JSON summary;
    returns the summary line."""
    from sparsecraft.mvs.cues import extract_cues, make_config

    options, overrides = parse_arguments(argv)
    if options.get("cache_dir"):
        overrides.setdefault("cache_dir", str(options["cache_dir"]))
    cfg = make_config(str(options.get("mvs", "patchmatch")), **overrides)
    scene, views = load_scene(options)
    cues = extract_cues(scene, views, cfg)
    out = Path(str(options.get("out", "outputs/mvs")))
    stem = f"{cfg.backend}_{len(views)}v"
    ply_path = cues.save_ply(out / f"{stem}.ply", scene)
    summary = {
        "scene": scene.name,
        "view_ids": cues.view_ids,
        "backend": cfg.backend,
        "num_points": len(cues),
        "from_cache": cues.from_cache,
        "ply": str(ply_path),
        "frame": "world",
        "info": cues.info,
    }
    _write_json(out / f"{stem}.json", summary)
    source = "from the cache" if cues.from_cache else f"in {cues.info.get('seconds', 0.0):.1f} s"
    return f"{scene.name}: {len(cues)} {cfg.backend} points from views {cues.view_ids} {source} -> {ply_path}"


def _write_json(path: Path, payload: dict) -> None:
    from sparsecraft.scene.io import atomic_write_text

    atomic_write_text(path, json.dumps(payload, indent=2, sort_keys=True))


if __name__ == "__main__":
    sys.exit(main())
