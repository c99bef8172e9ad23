"""planesweep on the real DTU scan 24, views 23, 24, 33 at 400x300 (issue #4): the cloud must lie inside
the visual hull of all 49 masks and cover the objects of the training views."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from sparsecraft.mvs import PlaneSweepConfig, extract_cues
from sparsecraft.scene.cameras import project

DTU_ROOT = Path("/work/shared/data/dtu_scan24")
TRAIN_VIEWS = [23, 24, 33]

pytestmark = pytest.mark.skipif(not DTU_ROOT.is_dir(), reason=f"{DTU_ROOT} not present")


def mask_lookup(masks: torch.Tensor, pixels: torch.Tensor):
    """masks: (N, H, W) bool; pixels: (N, P, 2). Returns (inside image, on mask), each (N, P)."""
    _, height, width = masks.shape
    cols, rows = pixels[..., 0].floor().long(), pixels[..., 1].floor().long()
    inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    views = torch.arange(len(masks))[:, None]
    return inside, masks[views, rows.clamp(0, height - 1), cols.clamp(0, width - 1)]


def test_planesweep_points_lie_in_the_visual_hull_and_cover_the_masks():
    from sparsecraft.scene.dtu import load_dtu

    scene = load_dtu(DTU_ROOT)
    assert scene.masks is not None and scene.num_views == 49
    start = time.perf_counter()
    # One thread: multi-threaded small tensor operations stall on CPUs shared with other busy jobs.
    cues = extract_cues(scene, TRAIN_VIEWS, PlaneSweepConfig(num_threads=1))
    seconds = time.perf_counter() - start

    pixels, depth = project(cues.points.double(), scene.intrinsics, scene.scene_to_camera)
    inside, on_mask = mask_lookup(scene.masks, pixels)
    train = torch.tensor(TRAIN_VIEWS)
    in_train_masks = (inside[train] & on_mask[train]).all(0)
    # The visual hull of all 49 masks, dilated by 2 pixels, evaluated exactly per point: a point is in
    # the hull when it lands on the dilated mask of every view it projects into (views that do not see
    # it do not carve, as in scene.visual_hull.carve_visual_hull).
    dilated = F.max_pool2d(scene.masks[:, None].float(), 5, stride=1, padding=2)[:, 0] > 0
    inside_d, on_dilated = mask_lookup(dilated, pixels)
    in_hull = ((on_dilated | ~inside_d) & (depth > 0)).all(0)
    hull_fraction = float(in_hull[in_train_masks].float().mean())

    coverages = []
    for view in TRAIN_VIEWS:
        covered = torch.zeros_like(scene.masks[view])
        cols = pixels[view, in_train_masks, 0].floor().long()
        rows = pixels[view, in_train_masks, 1].floor().long()
        covered[rows, cols] = True
        coverages.append(float((covered & scene.masks[view]).sum() / scene.masks[view].sum()))
    print(
        f"\nDTU scan24 views {TRAIN_VIEWS} 400x300: {len(cues)} points ({int(in_train_masks.sum())} in all "
        f"training masks) in {seconds:.1f} s; inside hull {hull_fraction:.4f}; mask coverage "
        f"{[round(c, 3) for c in coverages]}; {cues.info}"
    )
    assert int(in_train_masks.sum()) > 10_000
    assert hull_fraction >= 0.95
    assert min(coverages) >= 0.50
