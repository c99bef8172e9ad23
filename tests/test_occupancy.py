"""Occupancy grid: nerfacc 0.3 EMA-max / threshold semantics, cell lookup, SDF occupancy."""

from __future__ import annotations

import math

import pytest
import torch

from sparsecraft.render.occupancy import OccupancyGrid, is_warmup, sdf_occupancy, should_update


def sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


def test_starts_fully_occupied_and_buffers_are_checkpointed():
    grid = OccupancyGrid(radius=1.0, resolution=8)
    assert grid.occupied_fraction() == 1.0
    state = grid.state_dict()
    assert set(state) == {"occupancy", "binary"}
    assert state["occupancy"].shape == (512,) and state["binary"].shape == (8, 8, 8)
    assert state["binary"].dtype == torch.bool

    grid.update(lambda p: (p[:, 0] > 0).float(), warmup=True, generator=torch.Generator().manual_seed(0))
    restored = OccupancyGrid(radius=1.0, resolution=8)
    restored.load_state_dict(grid.state_dict())
    assert torch.equal(restored.binary, grid.binary)
    assert torch.equal(restored.occupancy, grid.occupancy)
    assert restored.occupied_fraction() == pytest.approx(0.5)


def test_query_maps_points_to_their_cell():
    grid = OccupancyGrid(radius=2.0, resolution=4)  # cells of size 1
    grid.binary.zero_()
    grid.binary[1, 2, 3] = True  # x in [-1, 0), y in [0, 1), z in [1, 2]
    points = torch.tensor(
        [
            [-0.5, 0.5, 1.5],  # inside the cell
            [-0.999, 0.001, 1.999],  # inside, near corners
            [-0.5, 0.5, 2.0],  # on the upper face of the cube: still the last cell
            [0.5, 0.5, 1.5],  # neighbour along x
            [-0.5, 1.5, 1.5],  # neighbour along y
            [-0.5, 0.5, 2.5],  # outside the cube beyond that cell
        ]
    )
    assert grid.query(points).tolist() == [True, True, True, False, False, False]


def test_random_points_fall_inside_their_cells():
    grid = OccupancyGrid(radius=1.5, resolution=5)
    indices = torch.arange(grid.num_cells)
    points = grid.random_points_in_cells(indices, torch.Generator().manual_seed(1))
    found, inside = grid.cell_indices(points)
    assert inside.all()
    assert torch.equal(found, indices)


def test_ema_max_update_semantics():
    grid = OccupancyGrid(radius=1.0, resolution=4, ema_decay=0.9, occ_threshold=0.01)
    gen = torch.Generator().manual_seed(0)
    grid.update(lambda p: torch.full((p.shape[0],), 0.5), warmup=True, generator=gen)
    assert torch.allclose(grid.occupancy, torch.full((64,), 0.5))
    # A smaller new value loses against the decayed old one ...
    grid.update(lambda p: torch.full((p.shape[0],), 0.1), warmup=True, generator=gen)
    assert torch.allclose(grid.occupancy, torch.full((64,), 0.45))
    # ... a larger one replaces it.
    grid.update(lambda p: torch.full((p.shape[0],), 0.8), warmup=True, generator=gen)
    assert torch.allclose(grid.occupancy, torch.full((64,), 0.8))


def test_threshold_is_min_of_mean_and_occ_threshold():
    grid = OccupancyGrid(radius=1.0, resolution=4, occ_threshold=0.01)
    gen = torch.Generator().manual_seed(0)

    # 0.005 on the x > 0 half, 0.02 on the positive octant, 0 elsewhere: the mean (0.0044) is below
    # occ_threshold and becomes the threshold, so the whole x > 0 half is occupied.
    def values(points: torch.Tensor) -> torch.Tensor:
        out = torch.where(points[:, 0] > 0, 0.005, 0.0)
        return torch.where((points > 0).all(dim=-1), 0.02, out)

    grid.update(values, warmup=True, generator=gen)
    mean = grid.occupancy.mean().item()
    threshold = min(mean, 0.01)
    assert torch.equal(grid.binary.view(-1), grid.occupancy > threshold)
    assert mean < 0.01
    assert grid.occupied_fraction() == pytest.approx(0.5)

    # Large values everywhere on one half: the mean exceeds occ_threshold, which then decides.
    low = OccupancyGrid(radius=1.0, resolution=4, occ_threshold=0.01)
    low.update(lambda p: torch.where(p[:, 0] > 0, 0.9, 0.02), warmup=True, generator=gen)
    assert low.occupied_fraction() == 1.0  # 0.02 > min(0.46, 0.01)


def test_non_warmup_update_draws_uniform_and_occupied_cells_and_keeps_others():
    grid = OccupancyGrid(radius=1.0, resolution=8)
    gen = torch.Generator().manual_seed(3)
    grid.update(lambda p: torch.where(p[:, 0] > 0.75, 1.0, 0.0), warmup=True, generator=gen)
    occupied = grid.binary.view(-1).clone()
    n_occupied = int(occupied.sum())
    quarter = grid.num_cells // 4
    assert 0 < n_occupied < quarter

    indices = grid.cells_to_update(warmup=False, generator=gen)
    assert indices.shape[0] == quarter + n_occupied
    assert occupied[indices[quarter:]].all()  # every currently occupied cell is re-evaluated

    # A step with new values 0: only evaluated cells decay, others keep their value.
    before = grid.occupancy.clone()
    gen_a = torch.Generator().manual_seed(5)
    evaluated = grid.cells_to_update(warmup=False, generator=gen_a)
    grid.update(lambda p: torch.zeros(p.shape[0]), warmup=False, generator=torch.Generator().manual_seed(5))
    touched = torch.zeros(grid.num_cells, dtype=torch.bool)
    touched[evaluated] = True
    assert torch.equal(grid.occupancy[~touched], before[~touched])
    assert torch.allclose(grid.occupancy[touched], before[touched] * grid.ema_decay)


def test_more_occupied_cells_than_a_quarter_are_subsampled():
    grid = OccupancyGrid(radius=1.0, resolution=4)  # starts all occupied: 64 > 16
    indices = grid.cells_to_update(warmup=False, generator=torch.Generator().manual_seed(0))
    assert indices.shape[0] == 32


def test_update_is_reproducible_and_independent_of_eval_chunk():
    def values(points: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(10 * points.sum(dim=-1))

    a = OccupancyGrid(radius=1.0, resolution=16, eval_chunk=65536)
    b = OccupancyGrid(radius=1.0, resolution=16, eval_chunk=1000)
    a.update(values, warmup=True, generator=torch.Generator().manual_seed(7))
    b.update(values, warmup=True, generator=torch.Generator().manual_seed(7))
    assert torch.allclose(a.occupancy, b.occupancy, rtol=1e-5, atol=1e-7)


def test_sdf_occupancy_closed_form():
    inv_s, step = 50.0, 0.02
    sdf = torch.tensor([0.0, 0.01, -0.01, 0.3, -0.5])
    got = sdf_occupancy(sdf, inv_s, step)
    for value, alpha in zip(sdf.tolist(), got.tolist()):
        prev, nxt = sigmoid(inv_s * (value + step / 2)), sigmoid(inv_s * (value - step / 2))
        expected = min(max((prev - nxt + 1e-5) / (prev + 1e-5), 0.0), 1.0)
        assert alpha == pytest.approx(expected, abs=1e-6)
    assert got[-1] == pytest.approx(1.0)  # deep inside: occupied
    assert got[3] < 1e-3  # far outside: empty


def test_sphere_grid_empties_far_cells_and_keeps_the_shell_and_interior():
    radius_sphere, inv_s, step = 0.5, 200.0, 0.01
    grid = OccupancyGrid(radius=1.0, resolution=32)
    gen = torch.Generator().manual_seed(0)
    for _ in range(4):
        grid.update(lambda p: sdf_occupancy(p.norm(dim=-1) - radius_sphere, inv_s, step), True, gen)
    centres = (grid.cell_coords(torch.arange(grid.num_cells)).float() + 0.5) * grid.cell_size - 1.0
    distance = centres.norm(dim=-1) - radius_sphere
    half_diagonal = 0.5 * math.sqrt(3) * grid.cell_size
    binary = grid.binary.view(-1)
    assert not binary[distance > 2 * half_diagonal].any()  # far outside: empty
    assert binary[distance.abs() < 0.25 * grid.cell_size].all()  # cells on the surface
    assert binary[distance < -half_diagonal].all()  # interior stays occupied (alpha = 1 inside)
    assert grid.occupied_fraction() < 0.12  # sphere volume is 6.5% of the cube


def test_schedule_helpers():
    assert [s for s in range(50) if should_update(s)] == [0, 16, 32, 48]
    assert [s for s in range(10) if should_update(s, every_n=4)] == [0, 4, 8]
    assert is_warmup(0) and is_warmup(255) and not is_warmup(256)
    assert is_warmup(9, warmup_steps=10) and not is_warmup(10, warmup_steps=10)
