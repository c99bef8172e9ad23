"""Run named configurations of ``sparsecraft.run`` one after another, measure them, print a table and
write JSON. Each run is a subprocess under ``/usr/bin/time -v`` when available (peak RSS).

    python experiments/benchmark_runs.py core       # the demo; without MVS on 3 and 24 views; demo_24view
    python experiments/benchmark_runs.py ablation   # (a) no MVS, (b) direct SDF + normal, (c) full method

Results: ``experiments/results/<suite>.json`` and ``.md``; run folders under ``outputs/benchmarks/``.
"""

from __future__ import annotations

import json
import os
import platform
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

from sparsecraft.scene.io import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]
SUITES = {
    "core": {
        "demo_full": ["+experiment=demo"],
        "demo_3view_no_mvs": ["+experiment=demo", "ablation=none"],
        "demo_24view_no_mvs": ["+experiment=demo", "ablation=none", "data.views=24"],
        # The same 24 views with a schedule long enough for them (issue 3's dense-view targets).
        "demo_24view": ["+experiment=demo_24view"],
    },
    "ablation": {
        "a_no_mvs": ["+experiment=demo", "ablation=none"],
        "b_direct_sdf_normal": ["+experiment=demo", "ablation=sdf_normal"],
        "c_full": ["+experiment=demo", "ablation=full"],
    },
}
COLUMNS = [
    ("wall_s", "wall s"),
    ("steps_per_s", "steps/s"),
    ("samples_per_s", "samples/s"),
    ("peak_rss_mb", "peak RSS MB"),
    ("mesh/accuracy", "acc"),
    ("mesh/completeness", "comp"),
    ("mesh/overall", "chamfer"),
    ("mesh/fscore_0.01", "F@1%"),
    ("test/psnr", "PSNR"),
    ("test/masked_psnr", "masked PSNR"),
    ("test/ssim", "SSIM"),
]


def mean_samples_per_step(run_dir: Path) -> float | None:
    try:
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    except ImportError:
        return None
    events = EventAccumulator(str(run_dir / "tb"))
    events.Reload()
    if "train/num_samples" not in events.Tags().get("scalars", []):
        return None
    values = [event.value for event in events.Scalars("train/num_samples")]
    return sum(values) / len(values)


def run_command(overrides: list[str], run_dir: Path) -> list[str]:
    """``python -m sparsecraft.run`` with ``overrides`` into ``run_dir``, starting over."""
    return [sys.executable, "-m", "sparsecraft.run", *overrides, f"hydra.run.dir={run_dir}", "resume=false"]


def run_one(name: str, overrides: list[str], suite: str) -> dict:
    run_dir = ROOT / "outputs" / "benchmarks" / suite / name
    command = run_command(overrides, run_dir)
    timer = ["/usr/bin/time", "-v"] if shutil.which("/usr/bin/time") else []
    started = time.time()
    result = subprocess.run(timer + command, capture_output=True, text=True, cwd=ROOT)
    wall = time.time() - started
    if result.returncode != 0:
        raise RuntimeError(f"{name} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}")
    metrics = json.loads((run_dir / "metrics.json").read_text())
    # The recorded files are named from the repository root, so the JSON holds no machine's folders
    # (a run without a mesh export records "none", which stays as it is).
    mesh_path = Path(metrics.get("mesh/path", "none"))
    if mesh_path.is_absolute():
        metrics["mesh/path"] = str(mesh_path.relative_to(ROOT))
    rss = re.search(r"Maximum resident set size \(kbytes\): (\d+)", result.stderr)
    steps = metrics.get("global_step", 0)
    samples = mean_samples_per_step(run_dir)
    fit_seconds = metrics.get("time/fit_s")
    row = {
        "name": name,
        "command": " ".join(["python -m sparsecraft.run", *overrides]),
        "wall_s": round(wall, 1),
        "fit_s": fit_seconds,
        "steps_per_s": round(steps / fit_seconds, 3) if fit_seconds else None,
        "samples_per_s": round(samples * steps / fit_seconds) if fit_seconds and samples else None,
        "peak_rss_mb": round(int(rss.group(1)) / 1024) if rss else None,
        **metrics,
    }
    print(f"{name}: {json.dumps({k: row.get(k) for k, _ in COLUMNS})}", flush=True)
    return row


def markdown(rows: list[dict]) -> str:
    lines = ["| run | " + " | ".join(label for _, label in COLUMNS) + " |", "|---" * (len(COLUMNS) + 1) + "|"]
    for row in rows:
        cells = []
        for key, _ in COLUMNS:
            value = row.get(key)
            cells.append(f"{value:.4f}" if isinstance(value, float) and value < 100 else str(value))
        lines.append(f"| {row['name']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in SUITES:
        print(
            f"usage: python experiments/benchmark_runs.py {{{'|'.join(SUITES)}}} [name ...]", file=sys.stderr
        )
        return 2
    suite = argv[0]
    chosen = argv[1:] or list(SUITES[suite])
    rows = [run_one(name, SUITES[suite][name], suite) for name in chosen]
    machine = {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()}
    table = markdown(rows)
    print(table)
    results = ROOT / "experiments" / "results"
    results.mkdir(parents=True, exist_ok=True)
    atomic_write_text(results / f"{suite}.json", json.dumps({"machine": machine, "runs": rows}, indent=2))
    atomic_write_text(results / f"{suite}.md", f"Machine: {machine}\n\n{table}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
