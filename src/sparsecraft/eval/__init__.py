"""Evaluation: NVS image metrics (PSNR, SSIM, LPIPS-VGG, RegNeRF average), Chamfer distances and the DTU
cleaning + evaluation protocol. Knows nothing of training or Lightning.

The functions ``image_metrics.image_metrics`` and ``chamfer.chamfer`` are not re-exported here: a
package attribute of the same name would shadow their modules (``import sparsecraft.eval.chamfer``).
"""

from __future__ import annotations

from sparsecraft.eval.chamfer import (
    CameraViews,
    nearest_distances,
    rasterize_first_hit,
    sample_mesh_surface,
    visible_surface_points,
)
from sparsecraft.eval.dtu import evaluate_dtu
from sparsecraft.eval.dtu_clean import CleanedMesh, clean_dtu_mesh, dtu_projections
from sparsecraft.eval.image_metrics import lpips, psnr, regnerf_average, ssim
from sparsecraft.eval.lpips_vgg import LpipsVGG, load_lpips_vgg

__all__ = [
    "CameraViews",
    "CleanedMesh",
    "LpipsVGG",
    "clean_dtu_mesh",
    "dtu_projections",
    "evaluate_dtu",
    "load_lpips_vgg",
    "lpips",
    "nearest_distances",
    "psnr",
    "rasterize_first_hit",
    "regnerf_average",
    "sample_mesh_surface",
    "ssim",
    "visible_surface_points",
]
