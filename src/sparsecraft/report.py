"""``python -m sparsecraft.report <multirun dir or run dirs...> [--out PREFIX] [--metrics k1,k2] [--table T]``

Collects ``metrics.json`` of every run below the given folders (a Hydra multirun folder, or several run
folders) and writes one row per run, labelled by the run's command-line overrides, as a markdown table
(printed, and ``PREFIX.md``) and a CSV file (``PREFIX.csv``).

With ``--table T`` it instead prints one of the paper's tables with our numbers beside the published ones
(``sparsecraft.eval.published``), and writes ``PREFIX.md`` and ``PREFIX.json``. T is one of
``dtu_recon`` (tab:reconstruction_comparison), ``dtu_nvs`` (tab:novelview_comparison), ``ablation_losses``
(tab:ablation_chamfer), ``ablation_progressive`` (tab:prog_psnr), ``ablation_taylor`` (tab:taylor_chamfer).
Each run says what it was through Hydra's ``.hydra/config.yaml`` (``name``, ``data.scan``, ``data.root``,
``data.views``) and ``.hydra/hydra.yaml`` (``hydra.runtime.choices.ablation``).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import re
import sys
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import yaml
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from sparsecraft.errors import EvaluationError, SparseCraftError
from sparsecraft.scene.dtu import scan_number

if TYPE_CHECKING:
    from sparsecraft.eval.published import AblationColumn

DEFAULT_METRICS = (
    "mesh/accuracy",
    "mesh/completeness",
    "mesh/overall",
    "mesh/fscore_0.01",
    "test/psnr",
    "test/ssim",
    "test/lpips",
    "test/masked_psnr",
    "time/total_s",
)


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


def format_value(value: object) -> str:
    if isinstance(value, float):
        return f"{value:.4f}"
    return "" if value is None else str(value)


def tables(rows: list[tuple[str, dict]], metrics: list[str]) -> tuple[str, str]:
    """(markdown, csv) texts of one row per run."""
    header = ["run", *metrics]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(header)
    for label, values in rows:
        cells = [format_value(values.get(metric)) for metric in metrics]
        lines.append("| " + " | ".join([label, *cells]) + " |")
        writer.writerow([label, *cells])
    return "\n".join(lines) + "\n", buffer.getvalue()


# ------------------------------------------------------------------ the paper's tables (--table)
TABLE_CHOICES = ("dtu_recon", "dtu_nvs", "ablation_losses", "ablation_progressive", "ablation_taylor")
# Runs without a recorded ablation choice predate the group; its default is the full method.
FULL_METHOD_CHOICES = (None, "full")
EMPTY_CELL = "—"
NOT_AVAILABLE = "n/a"
CHAMFER_UNITS = {"dtu/overall": "mm", "mesh/overall": "fraction of radius"}


def _published() -> ModuleType:
    """``sparsecraft.eval.published``, imported on first use: ``sparsecraft.eval`` imports torch, which the
    per-run CSV report does not need."""
    from sparsecraft.eval import published

    return published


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


@dataclass(frozen=True)
class Best:
    """A published best value of a column and the method(s) that reach it (several on a tie)."""

    value: float
    methods: tuple[str, ...]


@dataclass(frozen=True)
class Column:
    """A table column: the key of its cells in each row, its title, and the decimals of its floats."""

    key: str
    title: str
    digits: int = 2


@dataclass
class PaperTable:
    """A paper table with our row(s): cells are floats, strings, ``Best`` or None (no value)."""

    name: str
    label: str
    title: str
    columns: list[Column]
    rows: list[dict] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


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


def mean(values: Iterable[float]) -> float:
    """The arithmetic mean of a non-empty iterable."""
    values = list(values)
    return sum(values) / len(values)


@dataclass(frozen=True)
class Aggregate:
    """A mean over scans of per-scan means, and how many runs and scans it took."""

    value: float | None
    runs: int
    scans: int


def scan_mean(runs: Iterable[RunInfo], value: Callable[[RunInfo], float | None]) -> Aggregate:
    """Mean over scans of the per-scan mean of ``value(run)``; runs where it is None are left out.

    Averaging per scan first weighs every scan alike, as the paper's per-scene means do, however many
    runs (view sets, repeats) a scan has. A run without a scan number counts as a scene of its own."""
    groups: dict[object, list[float]] = {}
    for run in runs:
        result = value(run)
        if result is not None:
            groups.setdefault(run.scan if run.scan is not None else run.path, []).append(result)
    if not groups:
        return Aggregate(None, 0, 0)
    return Aggregate(
        mean(mean(group) for group in groups.values()), sum(map(len, groups.values())), len(groups)
    )


def best_published(candidates: dict[str, float], higher_is_better: bool) -> Best:
    """The best of ``{method: value}`` and every method that ties it."""
    best = max(candidates.values()) if higher_is_better else min(candidates.values())
    return Best(best, tuple(method for method, value in candidates.items() if value == best))


def runs_text(count: int) -> str:
    """'1 run', '2 runs'."""
    return f"{count} run" if count == 1 else f"{count} runs"


def debug_note(runs: list[RunInfo]) -> list[str]:
    """A warning when runs used a debug preset: their numbers are not from the paper's settings."""
    presets = sorted({run.debug for run in runs if run.debug})
    if not presets:
        return []
    count = sum(1 for run in runs if run.debug)
    return [f"{count} of the {len(runs)} runs used debug preset(s) {', '.join(presets)}: shortened training"]


def lpips_reasons(runs: Iterable[RunInfo], value: Callable[[RunInfo], float | None]) -> list[str]:
    """The distinct ``test/lpips_unavailable`` reasons of the runs where ``value`` (their LPIPS) is None."""
    reasons = []
    for run in runs:
        reason = run.metrics.get("test/lpips_unavailable")
        if value(run) is None and isinstance(reason, str) and reason not in reasons:
            reasons.append(reason)
    return reasons


def lpips_cell(cell: Aggregate, runs: list[RunInfo]) -> float | str | None:
    """A cell that needs LPIPS: the mean where runs measured it, ``n/a`` where there are runs but none
    measured it (no LPIPS weights), None (printed —) where there are no runs."""
    if cell.value is not None or not runs:
        return cell.value
    return NOT_AVAILABLE


# ---- dtu_recon: tab:reconstruction_comparison
def is_recon_run(run: RunInfo) -> bool:
    """A full-method DTU reconstruction run on one of the paper's 15 scans, with its Chamfer."""
    return (
        run.ablation in FULL_METHOD_CHOICES
        and run.nvs_views is None
        and run.scan in _published().DTU_RECON_SCANS
        and number(run.metrics, "dtu/overall") is not None
    )


def recon_run_counts(runs: list[RunInfo], scans: Iterable[int]) -> str:
    """'scan 24: 2 runs (dtu_recon_set0, dtu_recon_set1); ...' for the footnote."""
    parts = []
    for scan in scans:
        views = [str(run.views) for run in runs if run.scan == scan]
        if views:
            parts.append(f"{scan}: {runs_text(len(views))} ({', '.join(sorted(views))})")
    return "; ".join(parts)


def dtu_recon_table(found: list[RunInfo]) -> PaperTable:
    """Our DTU 3-view Chamfer per scan beside SparseCraft, COLMAP and the best published baseline."""
    paper = _published()
    runs = [run for run in found if is_recon_run(run)]
    columns = [Column("method", "Chamfer (mm) ↓")]
    columns += [Column(str(scan), str(scan)) for scan in paper.DTU_RECON_SCANS] + [Column("mean", "Mean")]
    ours: dict = {"method": "ours"}
    present = []
    for scan in paper.DTU_RECON_SCANS:
        cell = scan_mean(
            [run for run in runs if run.scan == scan], lambda r: number(r.metrics, "dtu/overall")
        )
        ours[str(scan)] = cell.value
        if cell.value is not None:
            present.append(scan)
    ours["mean"] = mean(ours[str(scan)] for scan in present) if present else None
    rows = [ours]
    for method in (paper.SPARSECRAFT, "COLMAP"):
        row = paper.recon_row(method)
        rows.append(
            {"method": f"{method} (paper)", **{str(s): v for s, v in row.by_scan().items()}, "mean": row.mean}
        )
    baselines = [row for row in paper.DTU_RECON if row.method != paper.SPARSECRAFT]
    best: dict = {"method": "best baseline (paper)"}
    for index, scan in enumerate(paper.DTU_RECON_SCANS):
        best[str(scan)] = best_published({row.method: row.chamfer[index] for row in baselines}, False)
    best["mean"] = best_published({row.method: row.mean for row in baselines}, False)
    rows.append(best)
    notes = [f"each 'ours' cell is the mean of the runs of that scan: {recon_run_counts(runs, present)}"]
    if len(present) < len(paper.DTU_RECON_SCANS):
        same_scans = mean(paper.recon_row(paper.SPARSECRAFT).by_scan()[scan] for scan in present)
        notes.append(
            f"'ours' Mean: mean over {len(present)} of {len(paper.DTU_RECON_SCANS)} scans "
            f"(published SparseCraft over the same scans: {same_scans:.2f}); the paper's Means are over "
            "all 15"
        )
    if len(runs) < len(found):
        notes.append(
            f"{len(found) - len(runs)} of {len(found)} runs left out (not a full-method DTU reconstruction "
            "run with dtu/overall on one of the 15 scans)"
        )
    notes += debug_note(runs)
    return PaperTable(
        "dtu_recon",
        "tab:reconstruction_comparison",
        "DTU 3-view surface reconstruction",
        columns,
        rows,
        notes,
    )


# ---- dtu_nvs: tab:novelview_comparison
NVS_KEYS = {
    "psnr": "test/masked_psnr",
    "ssim": "test/masked_ssim",
    "lpips": "test/masked_lpips",
    "average": "test/masked_average",
}
NVS_DIGITS = {"psnr": 2, "ssim": 3, "lpips": 3, "average": 3}


def is_nvs_run(run: RunInfo) -> bool:
    """A full-method run of the DTU novel-view protocol at 3, 6 or 9 views, with its masked PSNR."""
    return (
        run.ablation in FULL_METHOD_CHOICES
        and run.nvs_views in _published().NVS_VIEWS
        and number(run.metrics, NVS_KEYS["psnr"]) is not None
    )


def run_average(run: RunInfo) -> float | None:
    """A run's RegNeRF Average: its ``test/masked_average`` (the mean over test images of the per-image
    geometric mean), else recomputed from its mean masked PSNR / SSIM / LPIPS when those are there."""
    stored = number(run.metrics, NVS_KEYS["average"])
    if stored is not None:
        return stored
    parts = [number(run.metrics, NVS_KEYS[metric]) for metric in ("psnr", "ssim", "lpips")]
    if None in parts:
        return None
    from sparsecraft.eval.image_metrics import regnerf_average

    return regnerf_average(*parts)


def nvs_value(metric: str) -> Callable[[RunInfo], float | None]:
    """The per-run value of an NVS metric (``run_average`` for the Average)."""
    if metric == "average":
        return run_average
    return lambda run: number(run.metrics, NVS_KEYS[metric])


def dtu_nvs_table(found: list[RunInfo]) -> PaperTable:
    """Our masked PSNR / SSIM / LPIPS / Average at 3, 6, 9 views beside SparseCraft and the best baseline.

    Ours is the mean over scans per view count. The Average is the mean of the runs' own
    ``test/masked_average`` (per image, then averaged), not RegNeRF's formula applied to the mean PSNR /
    SSIM / LPIPS: the published Averages follow the former (SparseCraft's 20.55 / 0.832 / 0.116 at 3 views
    would give 0.075 by the formula, the paper prints 0.084)."""
    paper = _published()
    runs = [run for run in found if is_nvs_run(run)]
    keys = [(metric, views) for metric in paper.NVS_METRICS for views in paper.NVS_VIEWS]
    columns = [Column("method", "Object metrics")]
    columns += [
        Column(f"{m}_{v}", f"{m.upper() if m != 'average' else 'Average'} {v}v", NVS_DIGITS[m])
        for m, v in keys
    ]
    ours: dict = {"method": "ours"}
    notes, reasons = [], []
    for views in paper.NVS_VIEWS:
        at_views = [run for run in runs if run.nvs_views == views]
        for metric in paper.NVS_METRICS:
            cell = scan_mean(at_views, nvs_value(metric))
            ours[f"{metric}_{views}"] = (
                cell.value if metric in ("psnr", "ssim") else lpips_cell(cell, at_views)
            )
        lpips_runs = scan_mean(at_views, nvs_value("lpips")).runs
        reasons += [r for r in lpips_reasons(at_views, nvs_value("lpips")) if r not in reasons]
        if at_views:
            scans = {run.scan for run in at_views if run.scan is not None}
            on_protocol = scans & set(paper.DTU_NVS_SCANS)
            text = f"{views} views: {runs_text(len(at_views))} on {len(on_protocol)} of "
            text += f"{len(paper.DTU_NVS_SCANS)} protocol scans"
            off_protocol = sorted(scans - set(paper.DTU_NVS_SCANS))
            if off_protocol:
                text += f" (plus scans outside the protocol: {', '.join(map(str, off_protocol))})"
            if 0 < lpips_runs < len(at_views):
                text += f"; LPIPS and Average over the {lpips_runs} runs that have LPIPS"
            notes.append(text)
    rows = [ours]
    row = paper.nvs_row(paper.SPARSECRAFT)
    rows.append({"method": f"{paper.SPARSECRAFT} (paper)", **{f"{m}_{v}": row.value(m, v) for m, v in keys}})
    baselines = [r for r in paper.DTU_NVS if r.method != paper.SPARSECRAFT]
    best: dict = {"method": "best baseline (paper)"}
    for metric, views in keys:
        candidates = {r.method: r.value(metric, views) for r in baselines}
        best[f"{metric}_{views}"] = best_published(candidates, paper.HIGHER_IS_BETTER[metric])
    rows.append(best)
    notes.append("ours: mean over scans of each scan's mean; Average: mean of the runs' test/masked_average")
    if reasons:
        notes.append(f"LPIPS {NOT_AVAILABLE}: {'; '.join(reasons)}")
    if len(runs) < len(found):
        notes.append(
            f"{len(found) - len(runs)} of {len(found)} runs left out (not a full-method dtu_nvs_N run)"
        )
    notes += debug_note(runs)
    return PaperTable("dtu_nvs", "tab:novelview_comparison", "DTU novel view synthesis", columns, rows, notes)


# ---- ablation tables: tab:ablation_chamfer, tab:prog_psnr, tab:taylor_chamfer
def ablation_columns(table: str) -> tuple[str, tuple[AblationColumn, ...]]:
    """(the paper's label, its columns) of an ablation report table."""
    return _published().ABLATION_TABLES[table]


def is_ablation_run(run: RunInfo, table: str) -> bool:
    """A run of one of the table's ablation choices with a Chamfer or a PSNR."""
    _, published_columns = ablation_columns(table)
    return run.ablation in {column.ablation for column in published_columns} and (
        first_number(run.metrics, CHAMFER_UNITS) is not None or ablation_psnr(run) is not None
    )


def geometry_runs(runs: list[RunInfo]) -> list[RunInfo]:
    """The runs an ablation's Chamfer comes from: its reconstruction (non-NVS) runs, else all of them."""
    return [run for run in runs if run.nvs_views is None] or runs


def image_runs(runs: list[RunInfo]) -> list[RunInfo]:
    """The runs an ablation's PSNR / LPIPS come from: the paper's are 3-view NVS numbers, so its 3-view
    NVS runs; else its other runs (their held-out views), else all of them."""
    return (
        [run for run in runs if run.nvs_views == 3] or [run for run in runs if run.nvs_views is None] or runs
    )


def ablation_psnr(run: RunInfo) -> float | None:
    """A run's PSNR for an ablation row: masked (the paper's object PSNR) where measured, else full-image."""
    return first_number(run.metrics, ("test/masked_psnr", "test/psnr"))


def ablation_lpips(run: RunInfo) -> float | None:
    """A run's LPIPS for an ablation row: masked where measured, else full-image."""
    return first_number(run.metrics, ("test/masked_lpips", "test/lpips"))


def ablation_chamfer(runs: list[RunInfo]) -> tuple[Aggregate, str | None]:
    """Our Chamfer of one ablation and its unit: ``dtu/overall`` (mm) where a run has it, else
    ``mesh/overall`` of synthetic runs (a fraction of the scene radius). Units are never mixed."""
    for key, unit in CHAMFER_UNITS.items():
        cell = scan_mean(runs, lambda run, key=key: number(run.metrics, key))
        if cell.value is not None:
            return cell, unit
    return Aggregate(None, 0, 0), None


def ablation_table(table: str, found: list[RunInfo]) -> PaperTable:
    """One row per published ablation column: its config name, the published numbers and ours."""
    label, published_columns = ablation_columns(table)
    runs = [run for run in found if is_ablation_run(run, table)]
    has_psnr = any(column.psnr is not None for column in published_columns)
    has_lpips = any(column.lpips is not None for column in published_columns)
    columns = [Column("paper", "paper column"), Column("ablation", "ablation (ours)")]
    columns += [Column("chamfer_paper", "Chamfer paper (mm) ↓"), Column("chamfer_ours", "Chamfer ours ↓", 3)]
    columns += [Column("chamfer_unit", "Chamfer unit (ours)")]
    if has_psnr:
        columns += [Column("psnr_paper", "PSNR paper ↑"), Column("psnr_ours", "PSNR ours ↑")]
    if has_lpips:
        columns += [Column("lpips_paper", "LPIPS paper ↓", 3), Column("lpips_ours", "LPIPS ours ↓", 3)]
    columns += [Column("runs", "runs (geometry / images)")]
    rows, reasons = [], []
    for published_column in published_columns:
        group = [run for run in runs if run.ablation == published_column.ablation]
        geometry, images = geometry_runs(group), image_runs(group)
        chamfer, unit = ablation_chamfer(geometry)
        row = {"paper": published_column.label, "ablation": published_column.ablation}
        row |= {
            "chamfer_paper": published_column.chamfer,
            "chamfer_ours": chamfer.value,
            "chamfer_unit": unit,
        }
        psnr = scan_mean(images, ablation_psnr)
        if has_psnr:
            row |= {"psnr_paper": published_column.psnr, "psnr_ours": psnr.value}
        if has_lpips:
            lpips = scan_mean(images, ablation_lpips)
            row |= {"lpips_paper": published_column.lpips, "lpips_ours": lpips_cell(lpips, images)}
            reasons += [r for r in lpips_reasons(images, ablation_lpips) if r not in reasons]
        row["runs"] = f"{chamfer.runs} / {psnr.runs}" if group else "0"
        rows.append(row)
    notes = [
        "ours: mean over the runs of each ablation choice (per scan first); Chamfer from reconstruction runs "
        "(dtu/overall, mm; or mesh/overall of synthetic runs, a fraction of the scene radius, not comparable "
        "to the paper's mm), PSNR / LPIPS from 3-view NVS runs where there are any (masked where measured)"
    ]
    if reasons:
        notes.append(f"LPIPS {NOT_AVAILABLE}: {'; '.join(reasons)}")
    left_out = sorted({run.ablation or "unrecorded" for run in found if not is_ablation_run(run, table)})
    if left_out:
        notes.append(
            f"{len(found) - len(runs)} of {len(found)} runs left out (ablation choice not in this "
            f"table, or no metric): {', '.join(left_out)}"
        )
    notes += debug_note(runs)
    titles = {
        "ablation_losses": "Ablation of the MVS regularisation losses",
        "ablation_progressive": "Ablation of progressive encoding and MVS losses",
        "ablation_taylor": "Taylor losses vs direct MVS supervision",
    }
    return PaperTable(table, label, titles[table], columns, rows, notes)


# What each table needs of a run, for the error naming a folder that has none.
LOOKED_FOR = {
    "dtu_recon": "runs with dtu/overall in metrics.json, a DTU scan of the paper's 15 (data.scan or scanN in "
    "data.root) and ablation full",
    "dtu_nvs": "runs with test/masked_psnr in metrics.json, data.views dtu_nvs_3/6/9 and ablation full",
}


def usable(table: str, run: RunInfo) -> bool:
    """Whether ``run`` contributes to ``table``."""
    if table == "dtu_recon":
        return is_recon_run(run)
    if table == "dtu_nvs":
        return is_nvs_run(run)
    return is_ablation_run(run, table)


def looked_for(table: str) -> str:
    """What ``table`` needs of a run, in words."""
    if table in LOOKED_FOR:
        return LOOKED_FOR[table]
    _, published_columns = ablation_columns(table)
    choices = ", ".join(column.ablation for column in published_columns)
    return f"runs whose .hydra/hydra.yaml ablation choice is one of {choices}, with a Chamfer or PSNR metric"


def build_table(table: str, folders: list[Path]) -> PaperTable:
    """The paper table ``table`` with the runs below ``folders``; every folder must contribute a run."""
    found: list[RunInfo] = []
    seen: set[Path] = set()
    for folder in folders:
        runs = read_runs(folder)
        if not any(usable(table, run) for run in runs):
            detail = f"{len(runs)} metrics.json found, none usable" if runs else "no metrics.json below it"
            raise EvaluationError(
                f"no usable runs for --table {table} in {folder} ({detail}): looked for {looked_for(table)}"
            )
        for run in runs:
            # Nested or repeated folders must not count a run twice.
            if run.path.resolve() not in seen:
                seen.add(run.path.resolve())
                found.append(run)
    if table == "dtu_recon":
        return dtu_recon_table(found)
    if table == "dtu_nvs":
        return dtu_nvs_table(found)
    return ablation_table(table, found)


def format_cell(value: object, digits: int) -> str:
    """A cell as markdown text: floats at ``digits`` decimals, ``Best`` with its method(s), None as —."""
    if value is None:
        return EMPTY_CELL
    if isinstance(value, Best):
        return f"{value.value:.{digits}f} ({' / '.join(value.methods)})"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def table_markdown(table: PaperTable) -> str:
    """The table as markdown: a title naming the paper's label, the rows, then the notes as a list."""
    lines = [f"### {table.title} (paper: {table.label})", ""]
    lines.append("| " + " | ".join(column.title for column in table.columns) + " |")
    lines.append("|" + "---|" * len(table.columns))
    for row in table.rows:
        cells = [format_cell(row.get(column.key), column.digits) for column in table.columns]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [""] + [f"- {note}" for note in table.notes]
    return "\n".join(lines) + "\n"


def json_cell(value: object) -> object:
    """A cell as JSON: numbers at full precision, ``Best`` as {value, methods}."""
    if isinstance(value, Best):
        return {"value": value.value, "methods": list(value.methods)}
    return value


def table_json(table: PaperTable) -> str:
    """The table's numbers as JSON (the same cells as the markdown, unrounded)."""
    payload = {
        "table": table.name,
        "paper_label": table.label,
        "title": table.title,
        "columns": [{"key": column.key, "title": column.title} for column in table.columns],
        "rows": [{key: json_cell(value) for key, value in row.items()} for row in table.rows],
        "notes": table.notes,
    }
    return json.dumps(payload, indent=2, ensure_ascii=False) + "\n"


def suffixed(prefix: Path, suffix: str) -> Path:
    """``PREFIX`` + ``suffix``, keeping any dot already in the prefix (``table.v2`` -> ``table.v2.md``)."""
    return prefix.with_name(prefix.name + suffix)


def write_table(table: PaperTable, prefix: Path) -> None:
    """``PREFIX.md`` and ``PREFIX.json``, each written through a temporary file and ``os.replace``."""
    from sparsecraft.scene.io import atomic_write_text

    atomic_write_text(suffixed(prefix, ".md"), table_markdown(table))
    atomic_write_text(suffixed(prefix, ".json"), table_json(table))


def report_table(table: str, folders: list[Path], out: Path | None) -> int:
    """``--table``: print the paper table (and write it); library errors become one line and status 2."""
    try:
        result = build_table(table, folders)
        print(table_markdown(result))
        if out is not None:
            write_table(result, out)
    except SparseCraftError as error:
        print(f"sparsecraft: error: {error}".replace("\n", " "), file=sys.stderr)
        return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sparsecraft.report", description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path)
    parser.add_argument(
        "--out", type=Path, default=None, help="write PREFIX.md and PREFIX.csv (PREFIX.json with --table)"
    )
    parser.add_argument("--metrics", default=",".join(DEFAULT_METRICS))
    parser.add_argument(
        "--table",
        choices=TABLE_CHOICES,
        default=None,
        help="print this paper table with our numbers beside it",
    )
    args = parser.parse_args(argv)
    missing = [str(f) for f in args.folders if not f.is_dir()]
    if missing:
        print(f"sparsecraft.report: error: no such folder: {', '.join(missing)}", file=sys.stderr)
        return 2
    if args.table is not None:
        return report_table(args.table, args.folders, args.out)
    rows = collect(args.folders)
    if not rows:
        print(
            f"sparsecraft.report: error: no metrics.json below {', '.join(map(str, args.folders))}",
            file=sys.stderr,
        )
        return 2
    markdown, comma_separated = tables(rows, args.metrics.split(","))
    print(markdown)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.with_suffix(".md").write_text(markdown)
        args.out.with_suffix(".csv").write_text(comma_separated)
    return 0


if __name__ == "__main__":
    sys.exit(main())
