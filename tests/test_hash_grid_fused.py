"""The fused C++ hash-grid encoder against the pure-torch reference: values, table gradients, masking,
dtypes, the fallbacks it documents, and old checkpoints."""

from __future__ import annotations

import pytest
import torch

from sparsecraft.errors import ConfigError
from sparsecraft.fields import HashGrid, make_hash_grid
from sparsecraft.fields.fused_cpu import FusedHashGrid, fused_extension, fused_unavailable_reason

pytestmark = pytest.mark.skipif(
    fused_extension() is None, reason=f"fused extension not built: {fused_unavailable_reason()}"
)

DEMO = dict(n_levels=12, log2_hashmap_size=16, base_resolution=16, finest_resolution=512)
# Small tables so that coarse levels are dense and fine ones hashed, with collisions.
MIXED = dict(n_levels=8, log2_hashmap_size=12, base_resolution=4, finest_resolution=256)


def twin_grids(config: dict, dtype=torch.float32, **kwargs) -> tuple[HashGrid, FusedHashGrid]:
    torch.manual_seed(0)
    reference = HashGrid(**config, **kwargs).to(dtype)
    fused = FusedHashGrid(**config, **kwargs).to(dtype)
    with torch.no_grad():
        reference.table.uniform_(-1.0, 1.0)  # O(1) values so that a wrong index shows up
        fused.table.copy_(reference.table)
    return reference, fused


def sample_points(n: int, dtype=torch.float32) -> torch.Tensor:
    torch.manual_seed(1)
    faces = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [1.0, 0.3, 0.0], [0.5, 1.0, 1.0]])
    return torch.cat([torch.rand(n, 3), faces]).to(dtype)


def values_and_table_gradients(grid: HashGrid, points: torch.Tensor, upstream: torch.Tensor):
    grid.table.grad = None
    out = grid(points)
    (out * upstream).sum().backward()
    return out.detach(), grid.table.grad.clone()


@pytest.mark.parametrize("config", [MIXED, DEMO, {}], ids=["mixed", "demo", "dtu"])
@pytest.mark.parametrize("active_levels", [None, 3])
def test_fused_matches_torch_values_and_gradients(config, active_levels):
    reference, fused = twin_grids(config)
    if active_levels is not None:
        reference.set_active_levels(active_levels)
        fused.set_active_levels(active_levels)
    points = sample_points(3000)
    upstream = torch.randn(points.shape[0], reference.output_dim)
    expected_out, expected_grad = values_and_table_gradients(reference, points, upstream)
    out, grad = values_and_table_gradients(fused, points, upstream)
    torch.testing.assert_close(out, expected_out, rtol=1e-5, atol=1e-6)
    scale = expected_grad.abs().max()
    torch.testing.assert_close(grad, expected_grad, rtol=1e-5, atol=1e-5 * float(scale))
    if active_levels is not None:
        assert torch.all(out.reshape(len(points), -1, 2)[:, active_levels:] == 0)


def test_fused_matches_torch_in_float64_outside_the_cube_and_with_masking():
    reference, fused = twin_grids(MIXED, dtype=torch.float64, skip_inactive_levels=False)
    reference.set_active_levels(5)
    fused.set_active_levels(5)
    outside = torch.tensor([[-0.3, 0.2, 1.7], [1.2, -0.01, 0.5]], dtype=torch.float64)
    points = torch.cat([sample_points(500, torch.float64), outside])
    upstream = torch.randn(points.shape[0], reference.output_dim, dtype=torch.float64)
    expected_out, expected_grad = values_and_table_gradients(reference, points, upstream)
    out, grad = values_and_table_gradients(fused, points, upstream)
    torch.testing.assert_close(out, expected_out, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(grad, expected_grad, rtol=1e-12, atol=1e-12)


def test_fused_matches_torch_in_float64_on_levels_the_kernel_prefetches():
    # 2^17 entries of 2 float64 features: 2 MB a hashed level, above the kernel's 1 MiB prefetch threshold
    # (the float32 "dtu" case above covers it in single precision); 1003 points end in a partial block.
    config = dict(n_levels=4, log2_hashmap_size=17, base_resolution=16, finest_resolution=1024)
    reference, fused = twin_grids(config, dtype=torch.float64)
    points = sample_points(999, torch.float64)
    upstream = torch.randn(points.shape[0], reference.output_dim, dtype=torch.float64)
    expected_out, expected_grad = values_and_table_gradients(reference, points, upstream)
    out, grad = values_and_table_gradients(fused, points, upstream)
    torch.testing.assert_close(out, expected_out, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(grad, expected_grad, rtol=1e-12, atol=1e-12)


@pytest.mark.slow
def test_fused_table_gradient_passes_gradcheck():
    _, fused = twin_grids(MIXED, dtype=torch.float64)
    points = sample_points(20, torch.float64)

    # fast_mode compares the analytic and numerical vector-Jacobian products along random directions:
    # every table entry still enters, without one numerical derivative per entry (17 s in full mode).
    def encode(table: torch.Tensor) -> torch.Tensor:
        return _encode_with(fused, table, points)

    assert torch.autograd.gradcheck(encode, (fused.table,), fast_mode=True)


def _encode_with(grid: FusedHashGrid, table: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    # gradcheck perturbs its own input: put that tensor in place of the module's table parameter.
    return torch.func.functional_call(grid, {"table": table}, (points,))


def test_input_gradients_take_the_reference_path_and_agree():
    reference, fused = twin_grids(MIXED)
    points = sample_points(200).requires_grad_(True)
    assert fused.fused_kernel(points) is None
    (grad_fused,) = torch.autograd.grad(fused(points).sum(), points, create_graph=True)
    (grad_reference,) = torch.autograd.grad(reference(points).sum(), points, create_graph=True)
    torch.testing.assert_close(grad_fused, grad_reference)
    assert grad_fused.requires_grad, "the autograd-normal path needs a twice-differentiable encoder"


def test_feature_major_checkpoints_load_transposed():
    reference, _ = twin_grids(MIXED)
    old_state = dict(reference.state_dict())
    old_state["table"] = reference.table.detach().t().contiguous()  # the layout before entry-major
    restored = FusedHashGrid(**MIXED)
    restored.load_state_dict(old_state)
    torch.testing.assert_close(restored.table, reference.table)


def test_factory_picks_fused_on_the_cpu_and_names_the_backend_errors():
    assert isinstance(make_hash_grid("auto", "cpu", n_levels=4, log2_hashmap_size=10), FusedHashGrid)
    assert isinstance(make_hash_grid("fused", n_levels=4, log2_hashmap_size=10), FusedHashGrid)
    assert type(make_hash_grid("torch", n_levels=4, log2_hashmap_size=10)) is HashGrid
    with pytest.raises(ConfigError, match="backend"):
        make_hash_grid("numba")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (the Triton kernels)")
def test_fused_grid_on_cuda_runs_triton_and_matches_torch():
    reference, fused = (grid.cuda() for grid in twin_grids(DEMO))
    points = sample_points(20000).cuda()
    assert fused.fused_kernel(points) == "triton"
    upstream = torch.randn(points.shape[0], reference.output_dim, device="cuda")
    expected_out, expected_grad = values_and_table_gradients(reference, points, upstream)
    out, grad = values_and_table_gradients(fused, points, upstream)
    torch.testing.assert_close(out, expected_out, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(grad, expected_grad, rtol=1e-4, atol=1e-4 * float(expected_grad.abs().max()))
