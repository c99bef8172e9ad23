"""The Triton hash-grid kernels (the CUDA path) against the pure-torch encoder, run on the CPU through
Triton's interpreter (TRITON_INTERPRET=1, set in a child process before Triton is imported)."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.skipif(importlib.util.find_spec("triton") is None, reason="triton not installed")

CHECK = textwrap.dedent(
    """
    import torch
    from sparsecraft.fields import HashGrid
    from sparsecraft.fields.fused_cpu import FusedHashGrid

    torch.manual_seed(0)
    for config in ({"n_levels": 6, "log2_hashmap_size": 10, "base_resolution": 4, "finest_resolution": 128},
                   {"n_levels": 4, "n_features_per_level": 4, "log2_hashmap_size": 8, "base_resolution": 8,
                    "finest_resolution": 64}):
        reference, fused = HashGrid(**config), FusedHashGrid(**config)
        with torch.no_grad():
            reference.table.uniform_(-1.0, 1.0)
            fused.table.copy_(reference.table)
        for active in (config["n_levels"], 2):
            reference.set_active_levels(active)
            fused.set_active_levels(active)
            points = torch.cat([torch.rand(300, 3), torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])])
            assert fused.fused_kernel(points) == "triton", fused.fused_kernel(points)
            upstream = torch.randn(points.shape[0], reference.output_dim)
            outputs, grads = [], []
            for grid in (reference, fused):
                grid.table.grad = None
                out = grid(points)
                (out * upstream).sum().backward()
                outputs.append(out.detach())
                grads.append(grid.table.grad.clone())
            torch.testing.assert_close(outputs[1], outputs[0], rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(grads[1], grads[0], rtol=1e-5, atol=1e-5)
    print("triton kernels agree")
    """
)


@pytest.mark.slow
def test_triton_kernels_match_the_torch_encoder_in_the_interpreter():
    env = dict(os.environ, TRITON_INTERPRET="1")
    result = subprocess.run(
        [sys.executable, "-c", CHECK], capture_output=True, text=True, env=env, timeout=600
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "triton kernels agree" in result.stdout
