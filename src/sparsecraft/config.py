"""Config helpers shared by every entry point: the config folder, resolvers, and composition."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

from omegaconf import OmegaConf

CONFIG_DIR = Path(__file__).resolve().parents[2] / "conf"
MAX_RUN_ID_LENGTH = 120


def run_id(override_dirname: str) -> str:
    """A folder name for a set of command-line overrides: readable, no path separators, bounded length
    (long ones end in a hash so that distinct commands never share a folder)."""
    if not override_dirname:
        return "default"
    safe = re.sub(r"[^A-Za-z0-9_.,=+-]+", "_", override_dirname).strip("._") or "run"
    if len(safe) > MAX_RUN_ID_LENGTH:
        digest = hashlib.sha1(override_dirname.encode()).hexdigest()[:10]
        safe = f"{safe[: MAX_RUN_ID_LENGTH - 11]}-{digest}"
    return safe


def register_resolvers() -> None:
    if not OmegaConf.has_resolver("sc_run_id"):
        OmegaConf.register_new_resolver("sc_run_id", run_id)


register_resolvers()


def apply_debug_preset(cfg, choice: str | None):
    """Merge the chosen ``conf/debug/<choice>.yaml`` once more on top of the composed config.

    ``+experiment=NAME`` is appended after every default, so it would otherwise override the debug
    preset; debug presets are meant to win (``+experiment=demo debug=fast`` must be fast).
    """
    if not choice:
        return cfg
    preset = OmegaConf.load(CONFIG_DIR / "debug" / f"{choice}.yaml")
    preset.pop("defaults", None)
    struct = OmegaConf.is_struct(cfg)
    OmegaConf.set_struct(cfg, False)
    merged = OmegaConf.merge(cfg, preset)
    OmegaConf.set_struct(merged, struct)
    return merged
