"""Reading run folders for the report: each run's ``metrics.json``, the overrides that label it, and what
it was (``RunInfo``: scene, scan, views, ablation and debug choices) from Hydra's files below it."""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import yaml
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from sparsecraft.errors import EvaluationError
from sparsecraft.scene.dtu import scan_number


def run_label(run_dir: Path) -> str:
    """The overrides that made this run, from Hydra's ``.hydra/overrides.yaml`` (else the folder name)."""
    overrides_file = run_dir / ".hydra" / "overrides.yaml"
    if overrides_file.is_file():
        overrides = [str(item) for item in OmegaConf.load(overrides_file)]
        return " ".join(overrides) or run_dir.name
    return run_dir.name


def collect(folders: list[Path]) -> list[tuple[str, dict]]:
    rows = []
    for folder in folders:
        for metrics_file in sorted(folder.rglob("metrics.json")):
            rows.append((run_label(metrics_file.parent), json.loads(metrics_file.read_text())))
    return rows


@dataclass(frozen=True)
class RunInfo:
    """One run folder: its metrics and what it was (from Hydra's files).

    scan: the DTU scan number (None for synthetic or unknown scenes); views: ``data.views`` as written;
    nvs_views: 3 / 6 / 9 for a run of the DTU novel-view protocol, else None; ablation / debug: Hydra's
    choices of those groups (None when not recorded).
    """

    path: Path
    metrics: dict
    name: str | None
    scan: int | None
    views: object
    nvs_views: int | None
    ablation: str | None
    debug: str | None


def read_yaml_mapping(path: Path) -> dict:
    """A YAML file as a plain dict, interpolations left as text ({} when the file is missing).

    Hydra's ``.hydra/config.yaml`` keeps ``${...}`` unresolved, and resolvers such as ``hydra:`` fail
    outside a Hydra run: the keys we need are read without resolving anything."""
    if not path.is_file():
        return {}
    try:
        loaded = OmegaConf.to_container(OmegaConf.load(path), resolve=False)
    except (OSError, yaml.YAMLError, OmegaConfBaseException) as error:
        raise EvaluationError(f"cannot read {path}: {error}".replace("\n", " ")) from error
    return loaded if isinstance(loaded, dict) else {}


def nvs_view_count(views: object, name: object) -> int | None:
    """3 / 6 / 9 for a run of the DTU novel-view protocol (``data.views=dtu_nvs_N``), else None.

    A named split decides; only an unnamed selection (an int, a list) falls back on the experiment name
    ``dtu_nvs_<N>view``."""
    if isinstance(views, str) and not re.fullmatch(r"[\d,\s]*", views):
        match = re.fullmatch(r"dtu_nvs_(\d+)", views.strip())
        return int(match.group(1)) if match else None
    match = re.fullmatch(r"dtu_nvs_(\d+)view", name) if isinstance(name, str) else None
    return int(match.group(1)) if match else None


def read_run(run_dir: Path) -> RunInfo:
    """The ``RunInfo`` of a folder holding ``metrics.json`` (and, normally, ``.hydra/``)."""
    metrics_file = run_dir / "metrics.json"
    try:
        metrics = json.loads(metrics_file.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise EvaluationError(f"cannot read {metrics_file}: {error}") from error
    if not isinstance(metrics, dict):
        raise EvaluationError(f"{metrics_file} holds no JSON object")
    config = read_yaml_mapping(run_dir / ".hydra" / "config.yaml")
    if not config:  # a run made without Hydra's folder: the resolved copy run.py writes
        config = read_yaml_mapping(run_dir / "config.yaml")
    hydra_config = read_yaml_mapping(run_dir / ".hydra" / "hydra.yaml").get("hydra") or {}
    choices = (hydra_config.get("runtime") or {}).get("choices") or {}
    data = config.get("data") if isinstance(config.get("data"), dict) else {}
    name = config.get("name")
    scan = scan_number(data.get("scan"), data.get("root") if isinstance(data.get("root"), str) else None)
    if scan is None:  # run.py records the scan its DTU evaluation used (runs without Hydra's files)
        scan = scan_number(metrics.get("dtu/scan"), None)
    return RunInfo(
        path=run_dir,
        metrics=metrics,
        name=name if isinstance(name, str) else None,
        scan=scan,
        views=data.get("views"),
        nvs_views=nvs_view_count(data.get("views"), name),
        ablation=choices.get("ablation"),
        debug=choices.get("debug"),
    )


def read_runs(folder: Path) -> list[RunInfo]:
    """Every run below ``folder`` (found by its ``metrics.json``), in path order."""
    return [read_run(metrics_file.parent) for metrics_file in sorted(folder.rglob("metrics.json"))]


def number(metrics: dict, key: str) -> float | None:
    """``metrics[key]`` as a finite float, else None (missing, a string, NaN)."""
    value = metrics.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return None
    return float(value)


def first_number(metrics: dict, keys: Iterable[str]) -> float | None:
    """The first of ``keys`` that ``metrics`` holds as a number."""
    for key in keys:
        value = number(metrics, key)
        if value is not None:
            return value
    return None
