"""How good an MVS cue cloud is: against object masks (real scans without GT geometry) and against the exact
surface of a synthetic scene. Used by the MVS tests and by ``experiments/bench_mvs.py``."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F

from sparsecraft.scene.cameras import project

if TYPE_CHECKING:
    from sparsecraft.scene.scene import Scene


def _mask_lookup(masks: torch.Tensor, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """masks: (N, H, W) bool; pixels: (N, P, 2). Returns (inside the image, on the mask), each (N, P)."""
    _, height, width = masks.shape
    cols, rows = pixels[..., 0].floor().long(), pixels[..., 1].floor().long()
    inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    views = torch.arange(len(masks))[:, None]
    return inside, masks[views, rows.clamp(0, height - 1), cols.clamp(0, width - 1)]


def mask_hull_metrics(
    scene: Scene, points: torch.Tensor, train_views: list[int], dilation_px: int = 2
) -> dict:
    """Cue points against the masks of every view of ``scene`` (points (M, 3) in its scene frame).

    Of the points that project inside all training masks (the object, not the table): the fraction that lies
    inside the visual hull of all the scene's masks dilated by ``dilation_px`` (a point is inside when it
    lands on the dilated mask of every view it projects into), and the fraction of each training mask's
    pixels that such a point covers. ``train_views`` are indices into the scene's views.
    """
    pixels, depth = project(points.double(), scene.intrinsics, scene.scene_to_camera)
    inside, on_mask = _mask_lookup(scene.masks, pixels)
    train = torch.tensor(train_views)
    on_object = (inside[train] & on_mask[train]).all(0)
    size = 2 * dilation_px + 1
    dilated = F.max_pool2d(scene.masks[:, None].float(), size, stride=1, padding=dilation_px)[:, 0] > 0
    inside_dilated, on_dilated = _mask_lookup(dilated, pixels)
    in_hull = ((on_dilated | ~inside_dilated) & (depth > 0)).all(0)
    coverages = []
    for view in train_views:
        covered = torch.zeros_like(scene.masks[view])
        covered[pixels[view, on_object, 1].floor().long(), pixels[view, on_object, 0].floor().long()] = True
        coverages.append(float((covered & scene.masks[view]).sum() / scene.masks[view].sum()))
    return {
        "points": int(points.shape[0]),
        "points_on_object": int(on_object.sum()),
        "in_hull_fraction": float(in_hull[on_object].float().mean()) if bool(on_object.any()) else 0.0,
        "mask_coverage": coverages,
    }


def surface_metrics(scene: Scene, points: torch.Tensor, normals: torch.Tensor) -> dict:
    """Cue points (M, 3) and normals (M, 3) against a synthetic scene's exact SDF, in units of the scene
    radius: median and 90th-percentile |SDF|, and the median angle (degrees) between the normals and the SDF
    gradient (NaN for an empty cloud)."""
    if points.shape[0] == 0:
        return {"points": 0, "median": math.nan, "p90": math.nan, "normal_median_deg": math.nan}
    points = points.double().requires_grad_(True)
    sdf = scene.ground_truth.sdf(points)
    (gradient,) = torch.autograd.grad(sdf.sum(), points)
    distance = sdf.detach().abs()
    cosine = (F.normalize(gradient, dim=-1) * normals.double()).sum(-1).clamp(-1, 1)
    return {
        "points": int(points.shape[0]),
        "median": float(distance.median()),
        "p90": float(distance.quantile(0.9)),
        "normal_median_deg": float(torch.rad2deg(torch.arccos(cosine)).median()),
    }
