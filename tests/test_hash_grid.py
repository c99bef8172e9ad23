"""Hash grid: brute-force agreement, tcnn layout facts, level masking and the progressive schedule."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from sparsecraft.errors import ConfigError
from sparsecraft.fields import (
    HashGrid,
    make_hash_grid,
    per_level_scale_from_resolutions,
    progressive_active_levels,
    progressive_fd_eps,
    tcnn_available,
)

PRIMES = (1, 2654435761, 805459861)
# Method brief section 1.1 (computed there in real arithmetic).
DTU_RESOLUTIONS = [4, 5, 6, 8, 9, 11, 14, 17, 21, 25, 30, 37, 45, 55, 67, 82, 101, 123, 150, 184, 224,
                   274, 335, 410, 501, 613, 749, 916, 1120, 1370, 1675, 2048]  # fmt: skip


pytestmark = pytest.mark.usefixtures("single_thread")


def brute_force_encoding(grid: HashGrid, points: np.ndarray) -> np.ndarray:
    """One point, one level, one corner at a time, in the float32 arithmetic tcnn uses for positions."""
    table = grid.table.detach().double().numpy()
    out = np.zeros((len(points), grid.n_levels * grid.n_features_per_level))
    for p, point in enumerate(points.astype(np.float32)):
        for level in range(grid.n_levels):
            scale = np.float32(grid.level_scales[level].item())
            res = grid.level_resolutions[level]
            size = grid.level_table_sizes[level]
            offset = grid.level_offsets[level]
            position = point * scale + np.float32(0.5)
            cell = np.floor(position)
            fraction = (position - cell).astype(np.float64)
            cell = cell.astype(np.int64)
            for corner in itertools.product((0, 1), repeat=3):
                c = [int(cell[d]) + corner[d] for d in range(3)]
                if res**3 <= size:
                    index = (c[0] + c[1] * res + c[2] * res * res) & 0xFFFFFFFF
                else:
                    index = ((c[0] * PRIMES[0]) ^ (c[1] * PRIMES[1]) ^ (c[2] * PRIMES[2])) & 0xFFFFFFFF
                index %= size
                weight = 1.0
                for d in range(3):
                    weight *= fraction[d] if corner[d] else 1.0 - fraction[d]
                f0 = level * grid.n_features_per_level
                out[p, f0 : f0 + grid.n_features_per_level] += weight * table[offset + index, :]
    return out


def mixed_grid(**kwargs) -> HashGrid:
    grid = HashGrid(n_levels=8, n_features_per_level=2, log2_hashmap_size=12, base_resolution=4,
                    finest_resolution=256, **kwargs)  # fmt: skip
    with torch.no_grad():
        grid.table.uniform_(-1.0, 1.0)  # O(1) values so that a wrong index shows up
    return grid


def test_grid_matches_brute_force_on_dense_and_hashed_levels():
    torch.manual_seed(0)
    grid = mixed_grid()
    assert 0 < grid.n_dense_levels < grid.n_levels, "config must exercise both indexings"
    points = torch.rand(50, 3)
    # Faces and corners of the cube: the upper vertex index reaches res and wraps like tcnn.
    corners = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [1.0, 0.3, 0.0], [0.5, 1.0, 1.0]])
    points = torch.cat([points, corners])
    expected = brute_force_encoding(grid, points.numpy())
    with torch.no_grad():
        actual = grid(points).double().numpy()
    assert actual.shape == (len(points), 16)
    np.testing.assert_allclose(actual, expected, atol=1e-6, rtol=0)


def test_grid_outside_unit_cube_wraps_like_uint32():
    torch.manual_seed(1)
    grid = mixed_grid()
    points = torch.tensor([[-0.3, 0.2, 1.7], [1.2, -0.01, 0.5]])
    expected = brute_force_encoding(grid, points.numpy())
    with torch.no_grad():
        np.testing.assert_allclose(grid(points).double().numpy(), expected, atol=1e-6, rtol=0)


def test_dtu_resolutions_table_sizes_and_parameter_counts():
    grid = HashGrid()  # DTU defaults: 32 levels, F=2, 2^19, base 4, finest 2048
    assert math.isclose(grid.per_level_scale, 1.222914, rel_tol=1e-6)
    assert grid.output_dim == 64
    assert grid.level_resolutions[:31] == DTU_RESOLUTIONS[:31]
    # tcnn evaluates the scale in float32: s rounds up, level 31 has scale 2047.0027 > 2047, so its
    # vertex count is 2049; the brief's 2048 is the real-valued ceil(4 * s^31 - 1) + 1.
    assert grid.level_resolutions[31] == 2049
    real_valued = [math.ceil(4 * 2 ** (level * math.log2(2048 / 4) / 31) - 1) + 1 for level in range(32)]
    assert real_valued == DTU_RESOLUTIONS
    # Dense iff res^3 <= 2^19, i.e. res <= 80.
    assert grid.n_dense_levels == sum(r <= 80 for r in DTU_RESOLUTIONS)
    assert grid.n_entries * 2 == pytest.approx(19.17e6, rel=1e-3)
    background = HashGrid(n_levels=16, log2_hashmap_size=19, base_resolution=4, finest_resolution=64)
    assert math.isclose(background.per_level_scale, 1.20303, rel_tol=1e-5)
    assert background.n_dense_levels == 16
    assert background.n_entries * 2 == pytest.approx(1.27e6, rel=1e-2)


@pytest.mark.parametrize("skip_inactive_levels", [True, False])
def test_level_mask_zeroes_outputs_and_gradients(skip_inactive_levels):
    torch.manual_seed(2)
    grid = mixed_grid(skip_inactive_levels=skip_inactive_levels)
    grid.set_active_levels(3)
    points = torch.rand(64, 3)
    out = grid(points)
    features_per_level = out.reshape(64, grid.n_levels, 2)
    assert torch.all(features_per_level[:, 3:] == 0)
    assert torch.all(features_per_level[:, :3].abs().sum(dim=(0, 2)) > 0)
    (out * torch.randn_like(out)).sum().backward()
    grad_norm_per_level = [
        grid.table.grad[offset : offset + size].abs().sum().item()
        for offset, size in zip(grid.level_offsets, grid.level_table_sizes)
    ]
    assert all(g > 0 for g in grad_norm_per_level[:3])
    assert all(g == 0 for g in grad_norm_per_level[3:])


def test_skipping_inactive_levels_equals_computing_then_masking():
    torch.manual_seed(3)
    skipping = mixed_grid(skip_inactive_levels=True)
    masking = mixed_grid(skip_inactive_levels=False)
    masking.load_state_dict(skipping.state_dict())
    points = torch.rand(40, 3, requires_grad=True)
    for grid in (skipping, masking):
        grid.set_active_levels(5)
    out_skip, out_mask = skipping(points), masking(points)
    torch.testing.assert_close(out_skip, out_mask, rtol=0, atol=0)
    weights = torch.randn_like(out_skip)
    grad_skip = torch.autograd.grad((out_skip * weights).sum(), [points, skipping.table])
    grad_mask = torch.autograd.grad((out_mask * weights).sum(), [points, masking.table])
    for a, b in zip(grad_skip, grad_mask):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)


def test_active_levels_survive_a_state_dict_round_trip():
    grid = mixed_grid()
    grid.set_active_levels(4)
    restored = mixed_grid()
    assert restored.n_active_levels == 8
    restored.load_state_dict(grid.state_dict())
    assert restored.n_active_levels == 4 and int(restored.active_levels) == 4
    points = torch.rand(10, 3)
    torch.testing.assert_close(restored(points), grid(points))
    with pytest.raises(ConfigError):
        grid.set_active_levels(9)


def _significant_digits(text: str) -> int:
    return len(text.replace(".", "").lstrip("0"))


# (step, active levels, eps as printed in method brief section 3); DTU 3 views: update_steps 100.
EPS_TABLE = [(0, 1, "0.5"), (500, 6, "0.183"), (1000, 11, "0.0668"), (1500, 16, "0.0244"),
             (2000, 21, "0.0089"), (2500, 26, "0.0033"), (3000, 31, "0.0012"), (3100, 32, "0.00098"),
             (3999, 32, "0.00098")]  # fmt: skip


@pytest.mark.parametrize(("step", "levels", "eps_text"), EPS_TABLE)
def test_progressive_schedule_reproduces_the_eps_table(step, levels, eps_text):
    per_level_scale = per_level_scale_from_resolutions(4, 2048, 32)
    active = progressive_active_levels(step, start_level=1, start_step=0, update_steps=100, n_levels=32)
    assert active == levels
    eps = progressive_fd_eps(active, 4, per_level_scale, radius=1.0)
    digits = _significant_digits(eps_text)
    assert float(f"{eps:.{digits}g}") == float(eps_text)


def test_progressive_schedule_other_settings():
    # Background grid, 3 views: 16 levels, update every 200 steps, full at step 3000.
    assert progressive_active_levels(2999, update_steps=200, n_levels=16) == 15
    assert progressive_active_levels(3000, update_steps=200, n_levels=16) == 16
    # Before start_step the start level holds; radius scales eps linearly.
    assert progressive_active_levels(50, start_level=2, start_step=100, update_steps=10, n_levels=8) == 2
    assert progressive_fd_eps(1, 4, 1.3, radius=2.5) == pytest.approx(2 * 2.5 / 4)


def test_factory_backends():
    assert isinstance(make_hash_grid("auto", "cpu", n_levels=4, log2_hashmap_size=10), HashGrid)
    assert isinstance(make_hash_grid("torch", n_levels=4, log2_hashmap_size=10), HashGrid)
    with pytest.raises(ConfigError):
        make_hash_grid("cuda-magic")
    if not tcnn_available():
        with pytest.raises(ConfigError):
            make_hash_grid("tcnn")


@pytest.mark.skipif(not (tcnn_available() and torch.cuda.is_available()), reason="tinycudann/CUDA missing")
def test_tcnn_grid_matches_torch_grid():
    kwargs = dict(n_levels=8, n_features_per_level=2, log2_hashmap_size=12, base_resolution=4,
                  finest_resolution=256)  # fmt: skip
    device = torch.device("cuda")
    reference = HashGrid(**kwargs).to(device)
    accelerated = make_hash_grid("tcnn", device, **kwargs)
    assert accelerated.level_resolutions == reference.level_resolutions
    with torch.no_grad():
        reference.table.uniform_(-1.0, 1.0)
        flat = accelerated.flat_params()
        assert flat.numel() == reference.flat_params().numel()
        flat.copy_(reference.flat_params().to(flat.dtype))
        round_trip = HashGrid(**kwargs).to(device)
        round_trip.load_flat_params(flat)
        torch.testing.assert_close(round_trip.table, reference.table.to(flat.dtype).float())
    points = torch.rand(4096, 3, device=device)
    tolerance = 1e-5 if accelerated.flat_params().dtype == torch.float32 else 2e-2
    torch.testing.assert_close(accelerated(points), reference(points), atol=tolerance, rtol=tolerance)
    accelerated.set_active_levels(3)
    reference.set_active_levels(3)
    torch.testing.assert_close(accelerated(points), reference(points), atol=tolerance, rtol=tolerance)
