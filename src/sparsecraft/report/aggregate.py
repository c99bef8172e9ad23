"""The cells of the paper tables and how they are aggregated: a table as data (``PaperTable``,
``Column``, ``Best``), means over scans of per-run values (``Aggregate``), and the notes and placeholder
cells shared by every table."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from sparsecraft.report.runs import RunInfo

NOT_AVAILABLE = "n/a"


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
