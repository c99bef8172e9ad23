"""How much of a run's masked test PSNR is lost on surface that no training view frames.

    python experiments/psnr_by_coverage.py outputs/<name>/<overrides>     # a finished run with test renders

For every test view, the pixels of its object mask are split by where their ray first enters the visual
hull of all the scene's masks (carved on a voxel grid, inside the run's bounding sphere): inside at least
one training image, or outside all of them (surface no training ray can have reached, so a few-view
method can only guess it). Printed per view, worst first: the share of mask pixels outside the training
frusta, the masked PSNR of the run's saved render (8-bit PNGs, so it can differ from the run's own float
figure in the second decimal) and the masked PSNR over the framed pixels alone. The hull only bounds the
surface from outside, so a pixel counted as framed can still be one the training views see at a grazing
angle or not at all (occluded).

Two more columns say where the rest goes: ``empty`` is the share of the masked squared error on pixels the
render leaves empty (every channel at most ``EMPTY_LEVEL`` where the ground truth is not dark: geometry
missing from the reconstruction, at the silhouette or inside it), and ``bias`` is the mean signed colour
error over the mask (prediction minus ground truth: a view rendered too bright or too dark). ``edge`` is
the share of the masked squared error on the mask's outermost pixels (those with one of their eight
neighbours outside it): a silhouette drawn too small or too soft.

Results: ``experiments/results/coverage.json`` and ``.md`` (the last run analysed).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import scipy.ndimage
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from sparsecraft.callbacks.mesh_export import constrained_region
from sparsecraft.eval.dtu_clean import dilate_masks
from sparsecraft.eval.image_metrics import psnr
from sparsecraft.scene.cameras import image_rays
from sparsecraft.scene.io import atomic_write_text, read_image
from sparsecraft.scene.visual_hull import (
    carve_visual_hull,
    first_occupied_points,
    voxel_centres,
)

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
# A rendered pixel counts as empty when all its channels are at most this and the ground truth's mean is
# above DARK_TARGET (the test renders composite on black).
EMPTY_LEVEL = 0.02
DARK_TARGET = 0.05


def coverage_rows(run_dir: Path, resolution: int) -> list[dict]:
    cfg = OmegaConf.load(run_dir / "config.yaml")
    datamodule = instantiate(cfg.data, cues=None)
    datamodule.load_splits()
    train, test = datamodule.train_scene, datamodule.test_scene
    full = datamodule.full_scene.downscale(datamodule.downscale)
    if full.masks is None or test.masks is None:
        raise SystemExit(f"{run_dir}: the scene has no object masks; this split needs them")
    # A small dilation: the hull stands in for the surface here, so it should stay tight.
    hull_masks = torch.from_numpy(np.stack(dilate_masks(full.masks.numpy(), size=5)))
    hull = carve_visual_hull(hull_masks, full.intrinsics, full.scene_to_camera, resolution)
    # Only the bounding sphere is reconstructed: the hull left uncarved beyond it (space few views see)
    # would otherwise be taken for the surface.
    hull &= voxel_centres(resolution).norm(dim=-1) <= float(cfg.model.radius)
    # The mesh export's "seen" region: inside at least one training image.
    in_training_frustum = constrained_region(train, "seen", False, "cpu")
    rows = []
    for index in range(test.num_views):
        stem = Path(test.names[index]).stem
        pred_path = run_dir / "renders" / f"{stem}_pred.png"
        if not pred_path.is_file():
            raise SystemExit(f"{pred_path}: no test render (run the test stage first)")
        pred = torch.from_numpy(read_image(pred_path)[..., :3]).double()
        target = datamodule.evaluation_target(test, index).double()
        mask = test.masks[index].bool()
        origins, directions = image_rays(test.intrinsics[index], test.scene_to_camera[index], *mask.shape)
        entry, hit = first_occupied_points(hull, (origins[mask].double(), directions[mask].double()))
        framed = in_training_frustum(entry)
        unframed = torch.zeros_like(mask)
        unframed[mask] = hit & ~framed
        squared = (pred - target).pow(2).mean(dim=-1)
        empty = mask & (pred.amax(dim=-1) <= EMPTY_LEVEL) & (target.mean(dim=-1) > DARK_TARGET)
        # border_value=1: an object cut by the image's border has no silhouette there.
        interior = scipy.ndimage.binary_erosion(mask.numpy(), structure=np.ones((3, 3), bool), border_value=1)
        edge = mask & ~torch.from_numpy(interior)
        rows.append(
            {
                "view": int(test.view_ids[index]),
                "unframed_share": float(unframed[mask].float().mean()),
                "masked_psnr": float(psnr(pred, target, mask)),
                "framed_masked_psnr": float(psnr(pred, target, mask & ~unframed)),
                "empty_error_share": float(squared[empty].sum() / squared[mask].sum()),
                "edge_error_share": float(squared[edge].sum() / squared[mask].sum()),
                "colour_bias": float((pred - target)[mask].mean()),
            }
        )
    return rows


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--resolution", type=int, default=200, help="visual-hull voxels per axis")
    args = parser.parse_args(argv)
    rows = coverage_rows(args.run_dir, args.resolution)
    rows.sort(key=lambda row: row["masked_psnr"])
    mean = {key: float(np.mean([row[key] for row in rows])) for key in rows[0] if key != "view"}

    def line(label: object, row: dict) -> str:
        return (
            f"| {label} | {row['unframed_share']:.3f} | {row['masked_psnr']:.2f} "
            f"| {row['framed_masked_psnr']:.2f} | {row['empty_error_share']:.3f} "
            f"| {row['edge_error_share']:.3f} | {row['colour_bias']:+.3f} |"
        )

    command = f"python experiments/psnr_by_coverage.py {args.run_dir}"
    lines = [
        f"# Masked test PSNR by training-frustum coverage: `{command}`",
        "",
        f"Visual hull of all the scene's masks on {args.resolution}^3 voxels, inside the bounding sphere. "
        "`outside` = share of the test mask's pixels whose ray first enters the hull outside every "
        "training image. `empty` = share of the masked squared error on pixels the render leaves empty; "
        "`edge` = the same on the mask's outermost pixels; `bias` = mean signed colour error over the mask.",
        "",
        "| view | outside | masked PSNR | masked PSNR, framed pixels only | empty | edge | bias |",
        "|---|---|---|---|---|---|---|",
        *[line(row["view"], row) for row in rows],
        line("mean", mean),
    ]
    report = "\n".join(lines) + "\n"
    print(report)
    RESULTS.mkdir(parents=True, exist_ok=True)
    atomic_write_text(RESULTS / "coverage.md", report)
    payload = {"run_dir": str(args.run_dir), "resolution": args.resolution, "views": rows, "mean": mean}
    atomic_write_text(RESULTS / "coverage.json", json.dumps(payload, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
