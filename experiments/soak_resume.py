"""Soak check of kill -9 / resume: one run killed at random moments, resumed each time by the same
command, against the same run left alone.

    python experiments/soak_resume.py              # 20 kills (about 10 min on 2 cores)
    python experiments/soak_resume.py --kills 5

Both runs are the demo at a reduced size (80x60 images, 300 steps, a checkpoint every 10 steps). A kill
lands at a uniformly random moment between 2 s and 12 s after a start (startup, stereo, training, mesh
export or testing), SIGKILL to the whole process group. After the last kill the run is resumed until it
finishes. The table compares the final step and metrics.json with the uninterrupted run's, and, for the
scale of noise, with the same run at another seed (``seed=43``).

Results: ``experiments/results/faults.md`` and ``faults.json``; runs under ``outputs/benchmarks/faults/``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from sparsecraft.scene.io import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]
RUNS = ROOT / "outputs" / "benchmarks" / "faults"
RESULTS = ROOT / "experiments" / "results"
OVERRIDES = [
    "+experiment=demo",
    "data.scene_loader.width=80",
    "data.scene_loader.height=60",
    "data.max_test_views=2",
    "trainer.max_steps=300",
    "callbacks.checkpoint.every_n_train_steps=10",
    "callbacks.mesh_export.resolution=96",
    "callbacks.mesh_export.coarse_resolution=48",
    "logger=none",
]
COMPARED = ("global_step", "test/psnr", "test/ssim", "mesh/overall", "mesh/fscore_0.01")


def command(run_dir: Path, resume: bool, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "sparsecraft.run",
        *OVERRIDES,
        *extra,
        f"hydra.run.dir={run_dir}",
        f"resume={'true' if resume else 'false'}",
    ]


def start(run_dir: Path, resume: bool) -> subprocess.Popen:
    return subprocess.Popen(
        command(run_dir, resume),
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def checkpoint_step(run_dir: Path) -> int | None:
    import torch

    path = run_dir / "checkpoints" / "last.ckpt"
    if not path.exists():
        return None
    return int(torch.load(path, map_location="cpu", weights_only=False)["global_step"])


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    rng = random.Random(args.seed)

    reference_dir, soak_dir = RUNS / "uninterrupted", RUNS / "killed"
    shutil.rmtree(RUNS, ignore_errors=True)  # a folder left by an earlier soak would be resumed
    started = time.time()
    reference = subprocess.run(command(reference_dir, resume=False), cwd=ROOT, capture_output=True, text=True)
    if reference.returncode != 0:
        print(reference.stderr[-3000:], file=sys.stderr)
        return 1
    reference_seconds = time.time() - started
    other_seed_dir = RUNS / "other_seed"
    other = subprocess.run(
        command(other_seed_dir, False, "seed=43"), cwd=ROOT, capture_output=True, text=True
    )
    if other.returncode != 0:
        print(other.stderr[-3000:], file=sys.stderr)
        return 1

    kills = []
    for index in range(args.kills):
        process = start(soak_dir, resume=index > 0)
        delay = rng.uniform(2.0, 12.0)
        time.sleep(delay)
        finished = process.poll() is not None
        if not finished:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
        kills.append({"kill": index + 1, "after_s": round(delay, 1), "finished_before": finished,
                      "checkpoint_step": checkpoint_step(soak_dir)})  # fmt: skip
        print(kills[-1], flush=True)
    final = subprocess.run(command(soak_dir, resume=True), cwd=ROOT, capture_output=True, text=True)
    if final.returncode != 0:
        print(final.stderr[-3000:], file=sys.stderr)
        return 1

    expected = json.loads((reference_dir / "metrics.json").read_text())
    got = json.loads((soak_dir / "metrics.json").read_text())
    other_seed = json.loads((other_seed_dir / "metrics.json").read_text())
    rows = [
        {
            "metric": key,
            "uninterrupted": expected.get(key),
            "killed_and_resumed": got.get(key),
            "difference": got.get(key) - expected.get(key),
            "other_seed_difference": other_seed.get(key) - expected.get(key),
        }
        for key in COMPARED
    ]
    machine = {"platform": platform.platform(), "cpus": os.cpu_count()}
    results = {
        "machine": machine,
        "command": "python -m sparsecraft.run " + " ".join(OVERRIDES),
        "kills": kills,
        "comparison": rows,
        "uninterrupted_s": round(reference_seconds, 1),
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    atomic_write_text(RESULTS / "faults.json", json.dumps(results, indent=2))
    lines = [
        "# Kill -9 soak: `python experiments/soak_resume.py`",
        "",
        f"Machine: {machine}. Run: `{results['command']}` (uninterrupted: {reference_seconds:.0f} s).",
        f"{len(kills)} SIGKILLs at random moments (2-12 s after each start), each followed by the same "
        "command; then one last resume to the end.",
        "",
        "| metric | uninterrupted | killed and resumed | difference | seed 43 minus uninterrupted |",
        "|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['metric']} | {row['uninterrupted']:.6g} | {row['killed_and_resumed']:.6g} | "
            f"{row['difference']:.3g} | {row['other_seed_difference']:.3g} |"
        )
    lines += ["", "| kill | after s | run had finished | checkpoint step |", "|---|---|---|---|"]
    for kill in kills:
        lines.append(
            f"| {kill['kill']} | {kill['after_s']} | {kill['finished_before']} | {kill['checkpoint_step']} |"
        )
    atomic_write_text(RESULTS / "faults.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
