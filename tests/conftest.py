"""Fixtures shared by several test modules."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch


@pytest.fixture(scope="module")
def single_thread():
    """Small tensors and many small ops: on a shared 2-core machine one torch thread avoids the
    oversubscription stalls of intra-op synchronisation (measured ~10x on the hull code)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="session")
def finished_tiny_run(tmp_path_factory) -> Path:
    """The folder of a short but complete run of the real command (training, test views, mesh) on the
    tiny built-in scene, shared by the tests that read a finished run."""
    from tests.test_end_to_end import TINY

    root = tmp_path_factory.mktemp("finished_run")
    run_dir = root / "run"
    env = dict(os.environ, SPARSECRAFT_CACHE=str(root / "cache"))
    command = [sys.executable, "-m", "sparsecraft.run", *TINY, "trainer.max_steps=60"]
    command += ["callbacks.checkpoint.every_n_train_steps=30", f"hydra.run.dir={run_dir}"]
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    return run_dir
