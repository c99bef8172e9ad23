"""``python -m sparsecraft.report <multirun dir or run dirs...> [--out PREFIX] [--metrics k1,k2]``

Collects ``metrics.json`` of every run below the given folders (a Hydra multirun folder, or several run
folders) and writes one row per run, labelled by the run's command-line overrides, as a markdown table
(printed, and ``PREFIX.md``) and a CSV file (``PREFIX.csv``).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
from pathlib import Path

from omegaconf import OmegaConf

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


def format_value(value) -> str:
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sparsecraft.report", description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, default=None, help="write PREFIX.md and PREFIX.csv")
    parser.add_argument("--metrics", default=",".join(DEFAULT_METRICS))
    args = parser.parse_args(argv)
    missing = [str(f) for f in args.folders if not f.is_dir()]
    if missing:
        print(f"sparsecraft.report: error: no such folder: {', '.join(missing)}", file=sys.stderr)
        return 2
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
