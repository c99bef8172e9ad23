"""MVS cue benchmark: backend x scene x view set -> points, accuracy figures, time.

    python experiments/bench_mvs.py                       # patchmatch, planesweep, OpenCV SGBM; every case
    (the SGBM rows need ``pip install opencv-python-headless``; without it they are left out, with a note)
    python experiments/bench_mvs.py --backends patchmatch --cases dtu_scan24,spot_dtu

Cases:
- ``dtu_scan24`` (../shared/data/dtu_scan24, 400x300), the view sets dtu_recon_set0/1 and dtu_nvs_3/6/9:
  points; of the points inside all training masks, the fraction inside the 49-mask visual hull (dilated
  2 px); their coverage of each training mask.
- ``spot_dtu`` (../shared/data/spot_dtu, exact GT mesh), views 23,24,33 and 25,22,28: the cloud scored by
  ../shared/tools/score_mesh.py (visible block, mm; ground disc cropped).
- ``synthetic``: the built-in ``primitives`` scene at the DTU NVS positions (3, 6, 9 views, 400x300):
  median and 90th-percentile distance to the exact surface (fraction of the radius), median normal error.

Every case runs in this process one after another, with the backend's default settings (as a run uses
them), on ``--threads`` threads (all cores by default: run it on an idle machine).
Results: experiments/results/mvs.json and mvs.md.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from sparsecraft.eval.cue_quality import mask_hull_metrics, surface_metrics
from sparsecraft.mvs.cues import extract_cues, make_config
from sparsecraft.scene.io import atomic_write_text
from sparsecraft.scene.splits import NAMED_SPLITS

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
DTU_SETS = ["dtu_recon_set0", "dtu_recon_set1", "dtu_nvs_3", "dtu_nvs_6", "dtu_nvs_9"]
SPOT_SETS = ["dtu_recon_set0", "dtu_nvs_3"]
SYNTHETIC_SETS = ["dtu_nvs_3", "dtu_nvs_6", "dtu_nvs_9"]
# Issue 10's bounds, printed beside the figures.
BOUNDS = {
    "dtu_scan24": "points >= 40000, in hull >= 0.95, every mask covered >= 0.50",
    "spot_dtu": "visible chamfer <= 4.0 mm, median accuracy <= 1.0 mm",
    "synthetic": "median <= 0.005 R, p90 <= 0.02 R, median normal error <= 10 deg",
}


THREADS = {"num_threads": None}


def timed_cues(scene, views, backend):
    started = time.perf_counter()
    if backend == "sgbm":
        cues = sgbm_cues(scene, views)
    else:
        cues = extract_cues(scene, views, make_config(backend, min_points=1, **THREADS))
    return cues, time.perf_counter() - started


def sgbm_cues(scene, views):
    """The comparison the issue asks for: OpenCV's semi-global matching (C++) on rectified pairs, each view
    against its nearest view, then the same depth-map normals and multi-view fusion as our backends. Not
    a package backend: it lost on the table (see mvs.md)."""
    import cv2
    import numpy as np

    from sparsecraft.mvs.cues import MVSCues, clean_cloud
    from sparsecraft.mvs.dense import select_sources, sphere_depth_range, to_gray
    from sparsecraft.mvs.fusion import fuse_depth_maps
    from sparsecraft.mvs.normals import normals_from_depth, smooth_depth
    from sparsecraft.scene.cameras import CameraViews, invert_rigid

    scene = scene.select(list(range(scene.num_views)) if views is None else views)
    gray = (to_gray(scene.images.float()).numpy() * 255).astype(np.uint8)
    k = scene.intrinsics.numpy().astype(np.float64)
    extrinsics = scene.scene_to_camera.numpy().astype(np.float64)
    height, width = gray.shape[1:]
    depths, valids = [], []
    for ref, (src,) in enumerate(select_sources(scene.camera_centres_scene, 1)):
        relative = extrinsics[src] @ np.linalg.inv(extrinsics[ref])
        r1, r2, p1, p2, _, _, _ = cv2.stereoRectify(
            k[ref],
            np.zeros(5),
            k[src],
            np.zeros(5),
            (width, height),
            relative[:3, :3].copy(),
            relative[:3, 3:].copy(),
            flags=0,
            alpha=0,
        )
        maps = [cv2.initUndistortRectifyMap(kk, np.zeros(5), rr, pp, (width, height), cv2.CV_32FC1)
                for kk, rr, pp in ((k[ref], r1, p1), (k[src], r2, p2))]  # fmt: skip
        left, right = (cv2.remap(gray[v], *m, cv2.INTER_LINEAR) for v, m in zip((ref, src), maps))
        # Without CALIB_ZERO_DISPARITY the principal points differ and keep the object centred in both
        # images, so verging cameras give disparities x_l - x_r = (c1 - c2) - P2[axis, 3] / z in a range
        # SGBM can search (with zero-disparity rectification they exceed the image width). Pairs one above
        # the other rectify vertically: SGBM then runs on the transposed images.
        axis = 0 if abs(p2[0, 3]) >= abs(p2[1, 3]) else 1
        offset, tx = p1[axis, 2] - p2[axis, 2], p2[axis, 3]
        near, far, hit = sphere_depth_range(
            scene.intrinsics[ref], scene.scene_to_camera[ref], height, width, 1.0
        )
        bounds = [offset - tx / float(z) for z in (near[hit].min(), far[hit].max())]
        low = int(np.floor(min(bounds)))
        span = int(np.ceil((max(bounds) - low) / 16.0)) * 16
        if axis == 1:
            left, right = left.T.copy(), right.T.copy()
        if low + span >= left.shape[1] - 3:  # OpenCV's own limit: the range must fit in the image
            print(f"sgbm: views {ref}-{src}: disparity range {low}..{low + span} px exceeds the "
                  f"{left.shape[1]} px image; no depth map", flush=True)  # fmt: skip
            depths.append(torch.zeros(height, width))
            valids.append(torch.zeros(height, width, dtype=torch.bool))
            continue
        block = 5
        matcher = cv2.StereoSGBM_create(
            minDisparity=low, numDisparities=max(16, span), blockSize=block, P1=8 * block**2,
            P2=32 * block**2, uniquenessRatio=10, speckleWindowSize=100, speckleRange=2, disp12MaxDiff=1,
            mode=cv2.STEREO_SGBM_MODE_SGBM,
        )  # fmt: skip
        disparity = matcher.compute(left, right).astype(np.float32) / 16.0
        if axis == 1:
            disparity = disparity.T
        rows, cols = np.nonzero(disparity > low)
        z = -tx / (disparity[rows, cols] - offset)
        rectified = np.stack(
            [(cols + 0.5 - p1[0, 2]) / p1[0, 0] * z, (rows + 0.5 - p1[1, 2]) / p1[1, 1] * z, z], -1
        )
        camera = rectified @ r1  # back to the reference camera: R1^T x
        pixels = camera @ k[ref].T
        u = np.floor(pixels[:, 0] / pixels[:, 2]).astype(int)
        v = np.floor(pixels[:, 1] / pixels[:, 2]).astype(int)
        inside = (camera[:, 2] > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        depth = np.full((height, width), np.inf)
        np.minimum.at(depth, (v[inside], u[inside]), camera[inside, 2])
        valid = np.isfinite(depth)
        depths.append(torch.from_numpy(np.where(valid, depth, 0.0)).float())
        valids.append(torch.from_numpy(valid))
    depth, valid = torch.stack(depths), torch.stack(valids)
    camera_to_scene = invert_rigid(scene.scene_to_camera)
    normals, normals_ok = zip(*[
        normals_from_depth(smooth_depth(depth[v], valid[v], 2, 0.01), valid[v], scene.intrinsics[v],
                           camera_to_scene[v].float(), step=3, max_relative_step=0.01)
        for v in range(len(depth))
    ])  # fmt: skip
    fused = fuse_depth_maps(
        depth,
        valid,
        torch.stack(normals),
        torch.stack(normals_ok),
        scene.images.float(),
        CameraViews(scene.intrinsics, scene.scene_to_camera, scene.height, scene.width),
    )
    points, normals, colours, _ = clean_cloud(fused["points"], fused["normals"], fused["colours"])
    return MVSCues(points, normals, colours, backend="sgbm", view_ids=[int(v) for v in scene.view_ids])


def dtu_rows(backend: str) -> list[dict]:
    from sparsecraft.scene.dtu import load_dtu

    scene = load_dtu(SHARED / "data" / "dtu_scan24")
    rows = []
    for name in DTU_SETS:
        views = NAMED_SPLITS[name]
        cues, seconds = timed_cues(scene, views, backend)
        metrics = mask_hull_metrics(scene, cues.points, views)
        rows.append({"case": "dtu_scan24", "views": name, "seconds": seconds, **metrics})
        print_row(backend, rows[-1])
    return rows


def spot_rows(backend: str) -> list[dict]:
    from sparsecraft.scene.dtu import load_dtu

    root = SHARED / "data" / "spot_dtu"
    scene = load_dtu(root)
    rows = []
    for name in SPOT_SETS:
        views = NAMED_SPLITS[name]
        cues, seconds = timed_cues(scene, views, backend)
        with tempfile.TemporaryDirectory() as folder:
            ply = cues.save_ply(Path(folder) / "cues_world.ply", scene)
            out = Path(folder) / "score.json"
            subprocess.run(
                [sys.executable, str(SHARED / "tools" / "score_mesh.py"), str(ply), "--scene", str(root),
                 "--views", ",".join(map(str, views)), "--ground-plane", "scene", "--plane-margin", "0.2",
                 "--json-out", str(out)],
                check=True, capture_output=True, text=True,
            )  # fmt: skip
            visible = json.loads(out.read_text())["visible"]
        rows.append({
            "case": "spot_dtu", "views": name, "seconds": seconds, "points": len(cues),
            "chamfer_mm": visible["chamfer"], "accuracy_mm": visible["accuracy"],
            "completeness_mm": visible["completeness"], "accuracy_median_mm": visible["accuracy_median"],
            "fscore_1mm": visible["fscore"]["1"]["f"], "fscore_2mm": visible["fscore"]["2"]["f"],
        })  # fmt: skip
        print_row(backend, rows[-1])
    return rows


def synthetic_rows(backend: str) -> list[dict]:
    from sparsecraft.scene.synthetic import make_synthetic_scene

    rows = []
    cache = ROOT / ".cache" / "synthetic"
    for name in SYNTHETIC_SETS:
        scene = make_synthetic_scene(
            "primitives", views=NAMED_SPLITS[name], width=400, height=300, cache_dir=cache
        )
        cues, seconds = timed_cues(scene, None, backend)
        metrics = surface_metrics(scene, cues.points, cues.normals)
        rows.append({"case": "synthetic", "views": name, "seconds": seconds, **metrics})
        print_row(backend, rows[-1])
    return rows


CASES = {"dtu_scan24": dtu_rows, "spot_dtu": spot_rows, "synthetic": synthetic_rows}


def summary(row: dict) -> str:
    """The row's figures in one cell."""
    if row["case"] == "dtu_scan24":
        coverage = ", ".join(f"{c:.2f}" for c in row["mask_coverage"])
        return (
            f"{row['points']:,} points ({row['points_on_object']:,} on the object); in hull "
            f"{row['in_hull_fraction']:.3f}; mask coverage {coverage}"
        )
    if row["case"] == "spot_dtu":
        return (
            f"{row['points']:,} points; visible chamfer {row['chamfer_mm']:.2f} mm "
            f"(acc {row['accuracy_mm']:.2f}"
            f" / comp {row['completeness_mm']:.2f}); median acc {row['accuracy_median_mm']:.2f} mm; "
            f"F@1mm {row['fscore_1mm']:.2f}, F@2mm {row['fscore_2mm']:.2f}"
        )
    return (
        f"{row['points']:,} points; median {row['median']:.4f} R, p90 {row['p90']:.4f} R; "
        f"normal error median {row['normal_median_deg']:.1f} deg"
    )


def print_row(backend: str, row: dict) -> None:
    print(
        f"{backend:11s} {row['case']:11s} {row['views']:15s} {row['seconds']:6.1f} s  {summary(row)}",
        flush=True,
    )


def markdown(results: list[dict], meta: dict) -> str:
    lines = [
        "# MVS cues: backend x scene x view set",
        "",
        f"`{meta['command']}` on {meta['machine']} ({meta['threads']} torch threads), {meta['date']}.",
        "Each cloud is computed once with the backend's defaults (no cache); time is the whole cue",
        "extraction.",
        "",
        "| backend | scene | views | time (s) | figures |",
        "|---|---|---|---|---|",
    ]
    for row in results:
        lines.append(
            f"| {row['backend']} | {row['case']} | {row['views']} | {row['seconds']:.1f} | {summary(row)} |"
        )
    lines += ["", "Bounds (issue 10):", ""]
    lines += [f"- {case}: {bound}" for case, bound in BOUNDS.items()]
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--backends", default="patchmatch,planesweep,sgbm")
    parser.add_argument("--cases", default=",".join(CASES))
    parser.add_argument("--out", default=str(ROOT / "experiments" / "results" / "mvs"))
    parser.add_argument(
        "--threads", type=int, default=os.cpu_count(),
        help="torch threads (default: all cores; a run picks the cores idle at its start, and this "
        "benchmark's own previous case would make that 1)",
    )  # fmt: skip
    args = parser.parse_args()
    THREADS["num_threads"] = args.threads
    backends = args.backends.split(",")
    if "sgbm" in backends and importlib.util.find_spec("cv2") is None:
        print("sgbm rows left out: OpenCV is not installed (pip install opencv-python-headless)")
        backends.remove("sgbm")
    results = []
    for backend in backends:
        for case in args.cases.split(","):
            for row in CASES[case](backend):
                results.append({"backend": backend, **row})
    meta = {
        "command": "python experiments/bench_mvs.py " + " ".join(sys.argv[1:]),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "threads": args.threads,
        "date": time.strftime("%Y-%m-%d"),
    }
    atomic_write_text(
        Path(args.out + ".json"), json.dumps({"meta": meta, "results": results}, indent=2) + "\n"
    )
    atomic_write_text(Path(args.out + ".md"), markdown(results, meta))
    print(f"wrote {args.out}.json and .md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
