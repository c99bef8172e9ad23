"""Photos -> poses -> mesh on a real capture: ``python experiments/bench_prepare.py [--skip-run]``.

Takes the 49 photos of ``../shared/data/dtu_scan24`` without their cameras, runs
``python -m sparsecraft.prepare`` (pycolmap SfM) on them, aligns the recovered cameras to DTU's known
ones by the similarity that best maps the camera centres (Umeyama, scikit-image), and reports the pose
errors (rotation in degrees, centre in millimetres, the DTU frame's unit) and the focal length error.
Then trains the few-shot method on the prepared folder with views chosen for coverage
(``data.views=coverage:3``, ``preset=cpu``) and reports its test views and mesh.

Results: ``experiments/results/prepare.json`` and ``.md``; folders under ``outputs/benchmarks/prepare``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from sparsecraft.scene.io import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]
SCAN = ROOT.parent / "shared" / "data" / "dtu_scan24"
WORK = ROOT / "outputs" / "benchmarks" / "prepare"
RESULTS = ROOT / "experiments" / "results"
RUN_OVERRIDES = ["+experiment=colmap_custom", "preset=cpu", "data.views=coverage:3"]


def rotation_angle_deg(rotation: np.ndarray) -> float:
    """Angle of a (3, 3) rotation in degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0))))


def pose_errors(known, recovered) -> tuple[dict, np.ndarray]:
    """Errors of the recovered cameras after the centre similarity that maps them onto the known ones,
    and that (4, 4) similarity. known, recovered: Scenes; images are matched by name."""
    from skimage.transform import SimilarityTransform

    from sparsecraft.scene.cameras import camera_centres

    index = {name: i for i, name in enumerate(known.names)}
    pairs = [(index[name], j) for j, name in enumerate(recovered.names) if name in index]
    known_w2c = known.world_to_camera[[i for i, _ in pairs]].double().numpy()
    recovered_w2c = recovered.world_to_camera[[j for _, j in pairs]].double().numpy()
    known_centres = camera_centres(torch.from_numpy(known_w2c)).numpy()
    recovered_centres = camera_centres(torch.from_numpy(recovered_w2c)).numpy()
    alignment = SimilarityTransform.from_estimate(recovered_centres, known_centres)
    if not alignment:
        raise RuntimeError("the similarity alignment of the camera centres failed")
    matrix = alignment.params
    scale = np.cbrt(np.linalg.det(matrix[:3, :3]))
    rotation = matrix[:3, :3] / scale
    aligned_centres = recovered_centres @ matrix[:3, :3].T + matrix[:3, 3]
    centre_mm = np.linalg.norm(aligned_centres - known_centres, axis=1)
    # A camera's rotation in the aligned frame: R_rec R_align^T.
    angles = [
        rotation_angle_deg(k[:3, :3] @ (r[:3, :3] @ rotation.T).T) for k, r in zip(known_w2c, recovered_w2c)
    ]
    known_focal = known.intrinsics[[i for i, _ in pairs], 0, 0].double().numpy()
    recovered_focal = recovered.intrinsics[[j for _, j in pairs], 0, 0].double().numpy()
    focal_error = np.abs(recovered_focal / known_focal - 1.0) * 100.0
    return {
        "registered": len(pairs),
        "of": known.num_views,
        "rotation_deg_median": float(np.median(angles)),
        "rotation_deg_max": float(np.max(angles)),
        "centre_mm_median": float(np.median(centre_mm)),
        "centre_mm_max": float(np.max(centre_mm)),
        "focal_error_pct_median": float(np.median(focal_error)),
        "alignment_scale": float(scale),
    }, matrix


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-run", action="store_true", help="SfM and pose errors only")
    parser.add_argument("--report-only", action="store_true", help="rewrite prepare.md from prepare.json")
    args = parser.parse_args()
    if args.report_only:
        result = json.loads((RESULTS / "prepare.json").read_text())
        if "run" in result and not result["run"]["training_views"].startswith("training photos"):
            result["run"]["training_views"] = training_views(WORK / "prepared")
            atomic_write_text(RESULTS / "prepare.json", json.dumps(result, indent=2) + "\n")
        write_report(result)
        return 0

    from sparsecraft.scene.colmap import load_colmap
    from sparsecraft.scene.dtu import load_dtu

    photos, prepared, run_dir = WORK / "photos", WORK / "prepared", WORK / "run"
    shutil.rmtree(WORK, ignore_errors=True)
    photos.mkdir(parents=True)
    for image in sorted((SCAN / "image").glob("*.png")):
        shutil.copy2(image, photos / image.name)  # the photos only: no cameras, no masks
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    started = time.time()
    command = [sys.executable, "-m", "sparsecraft.prepare", f"images={photos}", f"out={prepared}"]
    subprocess.run(command, check=True, env=env, cwd=ROOT)
    sfm_seconds = time.time() - started
    known = load_dtu(str(SCAN))
    recovered = load_colmap(str(prepared), normalisation="lookat")
    errors, alignment = pose_errors(known, recovered)
    result = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch": torch.__version__},
        "load_average_at_start": os.getloadavg()[0],
        "scene": "dtu_scan24 (49 photos, cameras withheld)",
        "prepare_command": "python -m sparsecraft.prepare images=photos out=prepared",
        "sfm_seconds": round(sfm_seconds, 1),
        "poses": errors,
    }
    if not args.skip_run:
        command = [sys.executable, "-m", "sparsecraft.run", *RUN_OVERRIDES, f"data.root={prepared}"]
        command += [f"hydra.run.dir={run_dir}", "resume=false"]
        started = time.time()
        subprocess.run(command, check=True, env=env, cwd=ROOT)
        metrics = json.loads((run_dir / "metrics.json").read_text())
        import trimesh

        mesh = trimesh.load(run_dir / "mesh" / "mesh_world_clean.ply", process=False)
        mesh.apply_transform(alignment)  # COLMAP's frame -> DTU's (mm)
        result["run"] = {
            "command": "python -m sparsecraft.run " + " ".join(RUN_OVERRIDES) + " data.root=prepared",
            "training_views": training_views(prepared),
            "wall_s": round(time.time() - started, 1),
            "test_psnr": metrics.get("test/psnr"),
            "test_ssim": metrics.get("test/ssim"),
            "test_lpips": metrics.get("test/lpips"),
            "clean_mesh_faces": int(len(mesh.faces)),
            "clean_mesh_extent_mm": [round(float(v), 1) for v in mesh.extents],
        }
    RESULTS.mkdir(parents=True, exist_ok=True)
    atomic_write_text(RESULTS / "prepare.json", json.dumps(result, indent=2) + "\n")
    write_report(result)
    return 0


def training_views(prepared: Path) -> str:
    """The photos ``data.views=coverage:3`` picks on the prepared folder (as the run's loader sees it)."""
    from sparsecraft.scene.colmap import load_colmap
    from sparsecraft.scene.splits import resolve_views

    scene = load_colmap(str(prepared), normalisation="lookat")
    chosen = resolve_views("coverage:3", scene.num_views, scene.camera_centres_scene.numpy())
    return "training photos " + ", ".join(scene.names[i] for i in chosen)


def write_report(result: dict) -> None:
    poses = result["poses"]
    lines = [
        "# Photos -> poses -> mesh: `python experiments/bench_prepare.py`",
        "",
        f"Machine: {result['machine']}, load average at start {result['load_average_at_start']:.2f}. "
        "The 49 photos of `dtu_scan24` without their cameras; poses from `python -m sparsecraft.prepare` "
        "(pycolmap SIFT, exhaustive matching, incremental mapping), compared with DTU's cameras after the "
        "similarity that best maps the camera centres (millimetres: DTU's frame).",
        "",
        "| SfM s | registered | rotation median / max (deg) | centre median / max (mm) | focal error |",
        "|---|---|---|---|---|",
        f"| {result['sfm_seconds']} | {poses['registered']} / {poses['of']} | "
        f"{poses['rotation_deg_median']:.3f} / {poses['rotation_deg_max']:.3f} | "
        f"{poses['centre_mm_median']:.2f} / {poses['centre_mm_max']:.2f} | "
        f"{poses['focal_error_pct_median']:.2f}% |",
    ]
    if "run" in result:
        run = result["run"]
        lines += [
            "",
            f"Few-shot run: `{run['command']}` ({run['training_views']}).",
            "",
            "| wall s | test PSNR | SSIM | LPIPS | cleaned mesh faces | mesh extent (mm) |",
            "|---|---|---|---|---|---|",
            f"| {run['wall_s']} | {run['test_psnr']:.2f} | {run['test_ssim']:.3f} | "
            f"{run['test_lpips'] if run['test_lpips'] is None else round(run['test_lpips'], 3)} | "
            f"{run['clean_mesh_faces']} | {run['clean_mesh_extent_mm']} |",
        ]
    atomic_write_text(RESULTS / "prepare.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
