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
from pathlib import Path

from sparsecraft.cli import command_error
from sparsecraft.errors import SparseCraftError
from sparsecraft.report.aggregate import Aggregate, Best, Column, PaperTable
from sparsecraft.report.paper_tables import (
    TABLE_CHOICES,
    ablation_table,
    build_table,
    dtu_nvs_table,
    dtu_recon_table,
)
from sparsecraft.report.render import table_json, table_markdown, tables, write_table
from sparsecraft.report.runs import RunInfo, collect, read_run, read_runs, run_label

__all__ = [
    "DEFAULT_METRICS",
    "TABLE_CHOICES",
    "Aggregate",
    "Best",
    "Column",
    "PaperTable",
    "RunInfo",
    "ablation_table",
    "build_table",
    "collect",
    "dtu_nvs_table",
    "dtu_recon_table",
    "main",
    "read_run",
    "read_runs",
    "report_table",
    "run_label",
    "table_json",
    "table_markdown",
    "tables",
    "write_table",
]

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


def report_table(table: str, folders: list[Path], out: Path | None) -> int:
    """``--table``: print the paper table (and write it); library errors become one line and status 2."""
    try:
        result = build_table(table, folders)
        print(table_markdown(result))
        if out is not None:
            write_table(result, out)
    except SparseCraftError as error:
        return command_error("sparsecraft.report", error)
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
        return command_error("sparsecraft.report", f"no such folder: {', '.join(missing)}")
    if args.table is not None:
        return report_table(args.table, args.folders, args.out)
    rows = collect(args.folders)
    if not rows:
        folders = ", ".join(map(str, args.folders))
        return command_error("sparsecraft.report", f"no metrics.json below {folders}")
    markdown, comma_separated = tables(rows, args.metrics.split(","))
    print(markdown)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.with_suffix(".md").write_text(markdown)
        args.out.with_suffix(".csv").write_text(comma_separated)
    return 0
