"""The paper's tables built from runs (``--table``): DTU reconstruction (tab:reconstruction_comparison),
DTU novel views (tab:novelview_comparison) and the ablations (tab:ablation_chamfer, tab:prog_psnr,
tab:taylor_chamfer), our numbers beside the published ones, with notes on which runs each cell took."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

from sparsecraft.errors import EvaluationError
from sparsecraft.report.aggregate import (
    NOT_AVAILABLE,
    Aggregate,
    Column,
    PaperTable,
    best_published,
    debug_note,
    lpips_cell,
    lpips_reasons,
    mean,
    runs_text,
    scan_mean,
)
from sparsecraft.report.runs import RunInfo, first_number, number, read_runs

if TYPE_CHECKING:
    from sparsecraft.eval.published import AblationColumn

TABLE_CHOICES = ("dtu_recon", "dtu_nvs", "ablation_losses", "ablation_progressive", "ablation_taylor")
# Runs without a recorded ablation choice predate the group; its default is the full method.
FULL_METHOD_CHOICES = (None, "full")
CHAMFER_UNITS = {"dtu/overall": "mm", "mesh/overall": "fraction of radius"}


def _published() -> ModuleType:
    """``sparsecraft.eval.published``, imported on first use: ``sparsecraft.eval`` imports torch, which the
    per-run CSV report does not need."""
    from sparsecraft.eval import published

    return published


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
