"""The ground-truth mesh of the synthetic scenes: marching cubes of the exact SDF, memoised per scene and
resolution and cached on disk."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from sparsecraft.scene.synthetic.cache import CODE_VERSION, _digest, _load_cache_npz, _save_npz
from sparsecraft.scene.synthetic.model import SyntheticModel
from sparsecraft.scene.synthetic.scenes import _check_name, synthetic_model

_MESHES: dict[tuple[str, int], tuple[torch.Tensor, torch.Tensor]] = {}


def exact_sdf_mesh(model: SyntheticModel, resolution: int = 192) -> tuple[torch.Tensor, torch.Tensor]:
    """Marching cubes of the exact SDF with about ``resolution`` cells along the longest side of the bounds.

    The exact SDF is evaluated only in a band around the surface; elsewhere the trilinearly upsampled
    distance grid is used, whose sign is right wherever it exceeds one coarse cell diagonal.
    Returns vertices (V, 3) float32 and faces (F, 3) int64 with outward (counter-clockwise) winding.
    """
    from skimage.measure import marching_cubes

    grid = model.distance_grid()
    extent = max(hi - lo for lo, hi in zip(model.bounds_min, model.bounds_max))
    factor = max(1, math.ceil(grid.spacing * resolution / extent))
    spacing = grid.spacing / factor
    fine_counts = tuple((n - 1) * factor + 1 for n in grid.values.shape)
    volume = F.interpolate(grid.values[None, None], size=fine_counts, mode="trilinear", align_corners=True)[
        0, 0
    ]
    band = (volume.abs() <= 1.01 * grid.diagonal).nonzero()
    for start in range(0, band.shape[0], 262144):
        index = band[start : start + 262144]
        points = (index.double() * spacing + torch.tensor(grid.origin, dtype=torch.float64)).float()
        volume[index[:, 0], index[:, 1], index[:, 2]] = model.sdf(points)
    vertices, faces, _, _ = marching_cubes(
        volume.numpy(), level=0.0, spacing=(spacing,) * 3, gradient_direction="descent"
    )
    vertices = torch.from_numpy(vertices.astype(np.float32)) + torch.tensor(grid.origin, dtype=torch.float32)
    return vertices, torch.from_numpy(faces.astype(np.int64))


def ground_truth_mesh(
    name: str = "primitives", resolution: int = 192, cache_dir: str | Path | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """GT mesh of a named scene in the scene frame (memoised, and cached on disk under ``cache_dir``)."""
    _check_name(name)
    key = (name, int(resolution))
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"synthetic-{name}-mesh{resolution}-{_digest({'v': CODE_VERSION})}.npz"
    if key not in _MESHES and path is not None:
        arrays = _load_cache_npz(path, {"vertices", "faces"})
        if arrays is not None:
            _MESHES[key] = (torch.from_numpy(arrays["vertices"]), torch.from_numpy(arrays["faces"]))
    if key not in _MESHES:
        _MESHES[key] = exact_sdf_mesh(synthetic_model(name), resolution)
    vertices, faces = _MESHES[key]
    if path is not None and not path.is_file():
        _save_npz(path, {"vertices": vertices.numpy(), "faces": faces.numpy()})
    return vertices, faces
