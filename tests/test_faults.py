"""Fault injection: non-finite training, damaged or unwritable checkpoints. Each case ends with one line
naming the step, file or key, a non-zero exit, no traceback, and nothing good lost."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tests.test_end_to_end import TINY

from sparsecraft.callbacks.checkpoint_io import AtomicCheckpointIO, check_checkpoint, nonfinite_tensors
from sparsecraft.errors import CheckpointError, NonFiniteError


def run(run_dir: Path, cache: Path, *overrides: str, timeout: float = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, SPARSECRAFT_CACHE=str(cache), PYTHONUNBUFFERED="1")
    command = [sys.executable, "-m", "sparsecraft.run", *TINY, *overrides, f"hydra.run.dir={run_dir}"]
    return subprocess.run(command, env=env, capture_output=True, text=True, timeout=timeout)


def error_line(result: subprocess.CompletedProcess) -> str:
    """The one error line of a failed run; asserts the exit status and that no traceback was printed."""
    assert result.returncode == 2, result.stderr[-3000:]
    assert "Traceback" not in result.stderr and "Traceback" not in result.stdout, result.stderr[-3000:]
    lines = [line for line in result.stderr.splitlines() if line.startswith("sparsecraft: error:")]
    assert len(lines) == 1, result.stderr[-3000:]
    return lines[0]


@pytest.mark.slow
def test_non_finite_losses_are_skipped_then_stop_the_run_naming_the_step_and_term(tmp_path):
    run_dir = tmp_path / "run"
    overrides = (
        "trainer.max_steps=40",
        "callbacks.checkpoint.every_n_train_steps=5",
        "system.max_nonfinite_steps=5",
    )
    good = run(
        run_dir, tmp_path / "cache", *overrides, "trainer.max_steps=10", "test=false", "export_mesh=false"
    )
    assert good.returncode == 0, good.stderr[-3000:]
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    (run_dir / "metrics.json").unlink()
    # From step 10 on, the colour loss is multiplied by NaN: every step is skipped, the fifth stops.
    line = error_line(run(run_dir, tmp_path / "cache", *overrides, "system.losses.rgb.value=nan"))
    assert "steps 10 to 14: loss term 'rgb' non-finite in all of them" in line
    assert f"the last good checkpoint {checkpoint} is kept" in line
    check_checkpoint(checkpoint)  # still there, finite, loadable
    assert not (run_dir / "metrics.json").exists()


@pytest.mark.slow
def test_a_diverged_network_ends_with_one_line_and_writes_only_finite_checkpoints(tmp_path):
    run_dir = tmp_path / "run"
    # lr=1e6 drives the weights to ~1e6: training losses may stay finite, the renders overflow.
    line = error_line(run(run_dir, tmp_path / "cache", "trainer.max_steps=30", "system.optimizer.lr=1e6"))
    assert "non-finite" in line and ("step" in line or "view" in line)
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    if checkpoint.exists():
        check_checkpoint(checkpoint)
    assert not (run_dir / "metrics.json").exists()


@pytest.mark.slow
def test_a_truncated_checkpoint_names_the_file_and_resume_false(tmp_path):
    run_dir = tmp_path / "run"
    overrides = ("trainer.max_steps=10", "callbacks.checkpoint.every_n_train_steps=5", "test=false")
    first = run(run_dir, tmp_path / "cache", *overrides, "trainer.max_steps=5", "export_mesh=false")
    assert first.returncode == 0, first.stderr[-3000:]
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    data = checkpoint.read_bytes()
    checkpoint.write_bytes(data[: len(data) // 2])
    line = error_line(
        run(run_dir, tmp_path / "cache", *overrides, "trainer.max_steps=5", "export_mesh=false")
    )
    assert str(checkpoint) in line and "resume=false" in line
    assert checkpoint.read_bytes() == data[: len(data) // 2]  # left for the user to inspect
    again = run(run_dir, tmp_path / "cache", *overrides, "export_mesh=false", "resume=false")
    assert again.returncode == 0, again.stderr[-3000:]


def checkpoint_with(value: float) -> dict:
    weights = torch.ones(4)
    weights[1] = value
    return {"global_step": 7, "state_dict": {"model.w": weights}, "optimizer_states": [{"state": {}}]}


def test_checkpoint_writer_refuses_non_finite_state_and_keeps_the_last_good_file(tmp_path):
    io = AtomicCheckpointIO()
    path = tmp_path / "checkpoints" / "last.ckpt"
    io.save_checkpoint(checkpoint_with(2.0), path)
    good = path.read_bytes()
    assert nonfinite_tensors(checkpoint_with(float("nan"))) == ["state_dict.model.w"]
    with pytest.raises(
        NonFiniteError, match=r"step 7: refusing .*the last good checkpoint .*last\.ckpt is kept"
    ):
        io.save_checkpoint(checkpoint_with(float("inf")), path)
    assert path.read_bytes() == good and sorted(os.listdir(path.parent)) == ["last.ckpt"]
    check_checkpoint(path)


def test_checkpoint_writer_names_an_unwritable_folder(tmp_path):
    blocker = tmp_path / "checkpoints"
    blocker.write_text("a file where the folder should be")
    with pytest.raises(CheckpointError, match=r"cannot write the checkpoint .*last\.ckpt"):
        AtomicCheckpointIO().save_checkpoint(checkpoint_with(1.0), blocker / "last.ckpt")


def test_check_checkpoint_names_damaged_and_non_finite_files(tmp_path):
    path = tmp_path / "last.ckpt"
    torch.save(checkpoint_with(float("nan")), path)
    with pytest.raises(
        CheckpointError, match=r"last\.ckpt: the checkpoint holds non-finite values .*resume=false"
    ):
        check_checkpoint(path)
    path.write_bytes(b"not a zip archive")
    with pytest.raises(CheckpointError, match=r"last\.ckpt: the checkpoint cannot be read .*resume=false"):
        check_checkpoint(path)


@pytest.mark.slow
def test_sigterm_during_training_writes_the_checkpoint_and_exits_143(tmp_path):
    import signal
    import time

    run_dir = tmp_path / "run"
    env = dict(os.environ, SPARSECRAFT_CACHE=str(tmp_path / "cache"), PYTHONUNBUFFERED="1")
    overrides = ["trainer.max_steps=400", "callbacks.checkpoint.every_n_train_steps=1000"]
    command = [sys.executable, "-m", "sparsecraft.run", *TINY, *overrides, f"hydra.run.dir={run_dir}"]
    process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while time.time() < deadline and process.poll() is None:
        if (run_dir / "tb").exists() and any((run_dir / "tb").iterdir()):
            break
        time.sleep(0.2)
    time.sleep(3)  # well into training, before any periodic checkpoint
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 128 + signal.SIGTERM, stderr[-3000:]
    assert "Traceback" not in stderr
    line = [entry for entry in stderr.splitlines() if entry.startswith("sparsecraft: error:")][-1]
    assert "SIGTERM during training" in line and "last.ckpt written" in line
    step = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)[
        "global_step"
    ]
    assert 0 < step < 400


def test_checkpoints_and_cache_files_follow_the_umask(tmp_path):
    from sparsecraft.scene.synthetic import _save_npz

    previous = os.umask(0o027)
    try:
        AtomicCheckpointIO().save_checkpoint(checkpoint_with(1.0), tmp_path / "last.ckpt")
        _save_npz(tmp_path / "cache.npz", {"a": torch.ones(2).numpy()})
    finally:
        os.umask(previous)
    for name in ("last.ckpt", "cache.npz"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o640, name
