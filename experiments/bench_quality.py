"""Quality on real-looking scenes: mesh and cue-cloud Chamfer, rendered views, wall time.

    python experiments/bench_quality.py                     # every case below (~10 min each, 2 cores)
    python experiments/bench_quality.py spot_set0_masked    # some of them; other rows are kept

Each case is one ``python -m sparsecraft.run`` under ``preset=cpu`` (run folders under
``outputs/benchmarks/quality/``), tested on the 25 novel-view-synthesis test views of DTU (every view
but the nine NVS training views and the excluded 3-7, 16-21, 36-39) whatever it trained on. Where the
scene has an exact GT mesh (``spot_dtu``), the raw mesh, the cleaned mesh (``mesh_world_clean.ply``,
the surface the training views see: the one the protocol scores) and the run's cue cloud are scored
with ``../shared/tools/score_mesh.py`` (visible variant, ground disc cropped), and the largest piece of
the raw mesh outside the training views' visual hull is measured.

Results: ``experiments/results/quality.json`` and ``.md``.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
import trimesh
from results_files import kept_sections

from sparsecraft.scene.io import atomic_write_text
from sparsecraft.scene.splits import test_views

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
RUNS = ROOT / "outputs" / "benchmarks" / "quality"
RESULTS = ROOT / "experiments" / "results"
SCORE_TOOL = SHARED / "tools" / "score_mesh.py"
NVS_TEST_VIEWS = test_views("dtu_nvs_3", 49)
EXPERIMENTS = {"dtu_recon_set0": "dtu_3view", "dtu_nvs_3": "dtu_nvs_3view"}
VIEW_NUMBERS = {"dtu_recon_set0": "23,24,33", "dtu_nvs_3": "25,22,28"}
SCENES = ("spot_dtu", "dtu_scan24")
PROTOCOLS = ("masked", "paper")


def case_name(scene: str, views: str, protocol: str) -> str:
    short = {"spot_dtu": "spot", "dtu_scan24": "scan24"}[scene]
    return f"{short}_{'set0' if views == 'dtu_recon_set0' else 'nvs3'}_{protocol}"


CASES = {
    case_name(scene, views, protocol): (scene, views, protocol)
    for protocol in PROTOCOLS
    for scene in SCENES
    for views in EXPERIMENTS
}


def overrides(scene: str, views: str, protocol: str) -> list[str]:
    chosen = [
        f"+experiment={EXPERIMENTS[views]}",
        "preset=cpu",
        # Relative to the repository root, where every run starts (as bench_speed's): the recorded
        # command then reads the same on any machine.
        f"data.root=../shared/data/{scene}",
        f"data.views={views}",
        "data.downscale=1",
        "data.test_view_spec=dtu_nvs_test",
    ]
    if protocol == "masked":
        chosen.append("protocol=masked")
    return chosen


def score(path: Path, scene_dir: Path, views: str, out: Path) -> dict | None:
    """The visible block of score_mesh.py for a mesh or point cloud (None when the tool is absent)."""
    if not SCORE_TOOL.exists() or not path.exists():
        return None
    command = [sys.executable, str(SCORE_TOOL), str(path), "--scene", str(scene_dir), "--views", views]
    command += ["--ground-plane", "scene", "--plane-margin", "0.2", "--json-out", str(out)]
    subprocess.run(command, check=True, capture_output=True, text=True)
    visible = json.loads(out.read_text())["visible"]
    return {
        "chamfer": visible["chamfer"],
        "accuracy": visible["accuracy"],
        "completeness": visible["completeness"],
        "f1mm": visible["fscore"]["1"]["f"],
        "f2mm": visible["fscore"]["2"]["f"],
    }


def outside_hull_share(run_dir: Path, scene_dir: Path, views: str) -> float:
    """Largest piece of the raw mesh outside the training views' visual hull, as a share of its faces."""
    from sparsecraft.eval.dtu_clean import (
        _cameras_from_projections,
        dtu_projections,
        largest_piece_outside_hull,
    )

    mesh = trimesh.load(run_dir / "mesh" / "mesh_scene.ply", process=False)
    view_ids = [int(v) for v in views.split(",")]
    projections, _ = dtu_projections(np.load(scene_dir / "cameras_sphere.npz"), view_ids)
    from PIL import Image

    masks = [np.asarray(Image.open(scene_dir / "mask" / f"{v:03d}.png"))[..., 0] > 127 for v in view_ids]
    return largest_piece_outside_hull(
        mesh.vertices, mesh.faces, masks, _cameras_from_projections(projections)
    )


def run_case(name: str) -> dict:
    scene, views, protocol = CASES[name]
    run_dir = RUNS / name
    command = [sys.executable, "-m", "sparsecraft.run", *overrides(scene, views, protocol)]
    command += [f"hydra.run.dir={run_dir}", "resume=false"]
    started = time.time()
    result = subprocess.run(command, capture_output=True, text=True, cwd=ROOT)
    wall = time.time() - started
    if result.returncode != 0:
        raise RuntimeError(f"{name} failed:\n{result.stderr[-3000:]}")
    metrics = json.loads((run_dir / "metrics.json").read_text())
    row = {
        "case": name,
        "scene": scene,
        "views": VIEW_NUMBERS[views],
        "protocol": protocol,
        "command": "python -m sparsecraft.run " + " ".join(overrides(scene, views, protocol)),
        "wall_s": round(wall, 1),
        "fit_s": round(metrics["time/fit_s"], 1),
        "steps": metrics["global_step"],
        "masked_psnr": metrics.get("test/masked_psnr"),
        "masked_ssim": metrics.get("test/masked_ssim"),
        "masked_lpips": metrics.get("test/masked_lpips"),
        "psnr": metrics.get("test/psnr"),
        "test_views": len(NVS_TEST_VIEWS),
    }
    scene_dir = SHARED / "data" / scene
    if (scene_dir / "gt_mesh_world.ply").exists():
        numbers = VIEW_NUMBERS[views]
        for label, path in (
            ("mesh", run_dir / "mesh" / "mesh_world.ply"),
            ("clean", run_dir / "mesh" / "mesh_world_clean.ply"),
            ("cues", run_dir / "mvs" / "cues_world.ply"),
        ):
            scores = score(path, scene_dir, numbers, run_dir / f"score_{label}.json")
            for key, value in (scores or {}).items():
                row[f"{label}_{key}"] = value
        if row.get("clean_chamfer") and row.get("cues_chamfer"):
            row["clean_to_cues"] = row["clean_chamfer"] / row["cues_chamfer"]
        row["outside_hull_share"] = outside_hull_share(run_dir, scene_dir, numbers)
    print(f"{name}: {json.dumps(row)}", flush=True)
    return row


def cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.3g}" if abs(value) < 1000 else f"{value:.0f}"
    return str(value)


def markdown(rows: list[dict], machine: dict) -> str:
    mesh_columns = [
        ("clean_chamfer", "mesh CD"),
        ("clean_accuracy", "acc"),
        ("clean_completeness", "comp"),
        ("clean_f1mm", "F@1"),
        ("clean_f2mm", "F@2"),
        ("cues_chamfer", "cues CD"),
        ("cues_accuracy", "acc"),
        ("cues_completeness", "comp"),
        ("cues_f1mm", "F@1"),
        ("cues_f2mm", "F@2"),
        ("clean_to_cues", "mesh/cues"),
        ("mesh_chamfer", "raw mesh CD"),
        ("outside_hull_share", "outside hull"),
    ]
    image_columns = [
        ("masked_psnr", "masked PSNR"),
        ("masked_ssim", "masked SSIM"),
        ("masked_lpips", "masked LPIPS"),
        ("psnr", "PSNR"),
        ("fit_s", "fit s"),
        ("wall_s", "wall s"),
    ]
    lines = [
        "# Quality: `python experiments/bench_quality.py`",
        "",
        f"Machine: {machine}. Every run `preset=cpu` (2000 steps), tested on the {len(NVS_TEST_VIEWS)} "
        "DTU NVS test views. Protocols: `masked` = `protocol=masked` (object masks, no background field); "
        "`paper` = the paper's (no masks, learned background).",
        "",
        "## Meshes (mm, visible part, ground disc cropped; `../shared/tools/score_mesh.py`)",
        "",
        "`mesh` = the cleaned mesh `mesh/mesh_world_clean.ply` (the surface the training views see, the "
        "protocol's); `cues` = the run's cue cloud `mvs/cues_world.ply`; `raw mesh CD` = the whole "
        "exported mesh; `outside hull` = the largest piece of the raw mesh outside the training views' "
        "visual hull, as a share of its faces.",
        "",
        "| case | " + " | ".join(label for _, label in mesh_columns) + " |",
        "|---" * (len(mesh_columns) + 1) + "|",
    ]
    for row in rows:
        if "clean_chamfer" in row or "mesh_chamfer" in row:
            lines.append(f"| {row['case']} | " + " | ".join(cell(row.get(k)) for k, _ in mesh_columns) + " |")
    lines += [
        "",
        "## Rendered test views",
        "",
        "| case | " + " | ".join(label for _, label in image_columns) + " |",
        "|---" * (len(image_columns) + 1) + "|",
    ]
    for row in rows:
        lines.append(f"| {row['case']} | " + " | ".join(cell(row.get(k)) for k, _ in image_columns) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str]) -> int:
    chosen = argv or list(CASES)
    unknown = [name for name in chosen if name not in CASES]
    if unknown:
        print(f"unknown case(s) {unknown}; known: {', '.join(CASES)}", file=sys.stderr)
        return 2
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / "quality.json"
    previous = json.loads(path.read_text()) if path.exists() else {"runs": []}
    rows = {row["case"]: row for row in previous["runs"]}
    machine = {
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "load_average_at_start": round(os.getloadavg()[0], 2),
    }
    for name in chosen:
        rows[name] = run_case(name)
        ordered = [rows[name] for name in CASES if name in rows]
        atomic_write_text(path, json.dumps({"machine": machine, "runs": ordered}, indent=2))
        written = markdown(ordered, machine)
        report = RESULTS / "quality.md"
        previous = report.read_text() if report.exists() else ""
        atomic_write_text(report, written + kept_sections(previous, written))
    print((RESULTS / "quality.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
