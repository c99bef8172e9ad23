"""Mesh extraction: the coarse lattice only culls blocks and samples far from the surface, so the fine
mesh is the one the full lattice gives, small parts included, for a fraction of the SDF evaluations."""

from __future__ import annotations

import numpy as np
import torch

from sparsecraft.export.mesh import extract_mesh, marching_cubes_blocks

BIG_CENTRE, BIG_RADIUS = torch.tensor([-0.2, 0.1, 0.0]), 0.45
# A sphere thinner than two coarse cells (a coarse cell is 2 / 47 = 0.043 at coarse resolution 48).
SMALL_CENTRE, SMALL_RADIUS = torch.tensor([0.55, -0.5, 0.4]), 0.03


def two_spheres(points: torch.Tensor) -> torch.Tensor:
    big = (points - BIG_CENTRE).norm(dim=-1) - BIG_RADIUS
    small = (points - SMALL_CENTRE).norm(dim=-1) - SMALL_RADIUS
    return torch.minimum(big, small)


class CountingSdf:
    def __init__(self) -> None:
        self.points = 0

    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        self.points += points.shape[0]
        return two_spheres(points)


def test_culled_fine_pass_equals_the_full_lattice_and_keeps_small_parts():
    lower, upper = np.full(3, -1.0), np.full(3, 1.0)
    _, coarse = marching_cubes_blocks(two_spheres, lower, upper, 48, block_size=32, keep_values=True)
    culled_sdf, full_sdf = CountingSdf(), CountingSdf()
    culled, _ = marching_cubes_blocks(culled_sdf, lower, upper, 160, block_size=17, coarse=coarse)
    reference, _ = marching_cubes_blocks(full_sdf, lower, upper, 160, block_size=17)
    assert culled.faces.shape == reference.faces.shape
    np.testing.assert_array_equal(np.sort(culled.vertices, axis=0), np.sort(reference.vertices, axis=0))
    near_small = np.linalg.norm(culled.vertices - SMALL_CENTRE.numpy(), axis=1) < 2 * SMALL_RADIUS
    assert near_small.sum() > 20, "the small sphere must survive the coarse cull"
    # Only the samples within 2 (coarse + fine cell diagonals) = 0.19 of the surface are evaluated, plus
    # the rest of their coarse cells: a shell of about 0.26 either side of the big sphere's, 18% of the
    # lattice by volume (blocks alone, with their corners far from it, evaluated 34%).
    assert culled_sdf.points < 0.25 * full_sdf.points


def test_extract_mesh_two_passes_find_both_parts():
    mesh = extract_mesh(two_spheres, 1.0, resolution=160, coarse_resolution=48, block_size=32)
    assert two_spheres(torch.from_numpy(mesh.vertices).double()).abs().max() < 2e-3
    near_small = np.linalg.norm(mesh.vertices - SMALL_CENTRE.numpy(), axis=1) < 2 * SMALL_RADIUS
    assert near_small.sum() > 20


def test_carving_removes_the_surface_outside_the_region_and_keeps_the_rest_unchanged():
    from sparsecraft.export.mesh import carved_sdf

    def region(points):  # everything but a box around the small sphere
        return ~((points - SMALL_CENTRE).abs() < 0.1).all(dim=-1)

    carved = extract_mesh(carved_sdf(two_spheres, region, 2.0 / 96), 1.0, resolution=96, coarse_resolution=48)
    near_small = np.linalg.norm(carved.vertices - SMALL_CENTRE.numpy(), axis=1) < 0.1
    assert not near_small.any()
    # The big sphere is left whole: on the surface, with its full area.
    area = carved.to_trimesh().area
    assert abs(area - 4 * np.pi * BIG_RADIUS**2) < 0.01 * area
    assert two_spheres(torch.from_numpy(carved.vertices).double()).abs().max() < 5e-3
