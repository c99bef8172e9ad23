"""End-to-end runs of the real command on tiny built-in scenes (CPU, minutes)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

# A small but complete configuration: the full method on 9 views of the synthetic scene at 80x60.
TINY = [
    "+experiment=demo",
    "data.views=9",
    "data.max_test_views=2",
    "data.scene_loader.width=80",
    "data.scene_loader.height=60",
    "mvs.min_points=200",
    "model.num_samples_per_ray=128",
    "model.sdf_field.n_levels=8",
    "model.sdf_field.finest_resolution=256",
    "system.rays.target_samples=1500",
    "system.rays.max_rays=256",
    "system.eikonal_uniform_points=256",
    "logger=tensorboard",
    "callbacks.mesh_export.resolution=64",
    "callbacks.mesh_export.coarse_resolution=32",
    "chamfer_samples=10000",
]


def run_command(run_dir: Path, cache: Path, *overrides: str, **popen) -> subprocess.Popen:
    env = dict(os.environ, SPARSECRAFT_CACHE=str(cache), PYTHONUNBUFFERED="1")
    command = [sys.executable, "-m", "sparsecraft.run", *TINY, *overrides, f"hydra.run.dir={run_dir}"]
    return subprocess.Popen(
        command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **popen
    )


def finish(process: subprocess.Popen, timeout: float = 600) -> str:
    output, _ = process.communicate(timeout=timeout)
    assert process.returncode == 0, output[-4000:]
    return output


def scalars(run_dir: Path, tag: str) -> list[tuple[int, float]]:
    """(step, value) of every logged event of ``tag``, over all event files of the run."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir / "tb"))
    events.Reload()
    return [(event.step, event.value) for event in events.Scalars(tag)]


@pytest.mark.slow
def test_training_lowers_the_loss_and_recovers_the_surface(tmp_path, warm_cache):
    run_dir = tmp_path / "run"
    overrides = ("trainer.max_steps=250", "callbacks.progressive.sdf_levels.update_steps=20")
    finish(run_command(run_dir, warm_cache, *overrides))
    metrics = json.loads((run_dir / "metrics.json").read_text())
    # The photometric term falls (the total rises with the Taylor weights' ramp 0.001 -> 1); it is
    # logged every 10 steps from 256 rays, so means of several values: 0.095 -> 0.064 in calibration.
    rgb = [value for _, value in scalars(run_dir, "train/rgb")]
    assert sum(rgb[-10:]) / 10 < 0.8 * sum(rgb[:3]) / 3
    assert metrics["global_step"] == 250
    # After one step this run scores Chamfer 0.053, F-score(2% of the radius) 0.06 and 12.0 dB. After
    # 250 steps, seeds 0-3 and 42 of this commit and of the one before it (ten runs): Chamfer
    # 0.027-0.035, F-score 0.23-0.41, 17.2-19.2 dB. The bounds lie between the two groups; the former
    # 0.25 and 18.0 dB sat inside the trained runs' spread, and 6 of the 10 runs missed one of them.
    assert metrics["mesh/overall"] < 0.038
    assert metrics["mesh/fscore_0.02"] > 0.2
    assert metrics["test/psnr"] > 16.5
    for name in ("mesh/mesh_world.ply", "mesh/mesh_scene.ply", "config.yaml", "checkpoints/last.ckpt"):
        assert (run_dir / name).is_file(), name
    assert len(list((run_dir / "renders").glob("*_pred.png"))) == 2

    # The standalone export re-extracts the mesh of the checkpoint, in the world frame.
    exported = tmp_path / "export" / "mesh.ply"
    command = [
        sys.executable,
        "-m",
        "sparsecraft.export",
        str(run_dir),
        "--resolution",
        "48",
        "--out",
        str(exported),
    ]
    subprocess.run(command, check=True, timeout=300, capture_output=True)
    import trimesh

    world, trained = trimesh.load(exported), trimesh.load(run_dir / "mesh" / "mesh_world.ply")
    assert abs(world.bounds - trained.bounds).max() < 0.1 * (trained.bounds[1] - trained.bounds[0]).max()

    # The report turns the run folder into a table.
    command = [sys.executable, "-m", "sparsecraft.report", str(tmp_path), "--out", str(tmp_path / "table")]
    subprocess.run(command, check=True, timeout=120, capture_output=True)
    assert "mesh/overall" in (tmp_path / "table.md").read_text()
    assert len((tmp_path / "table.csv").read_text().splitlines()) == 2


@pytest.mark.slow
def test_a_killed_run_resumes_from_last_checkpoint_and_finishes(tmp_path, warm_cache):
    run_dir = tmp_path / "run"
    overrides = (
        "trainer.max_steps=60",
        "callbacks.checkpoint.every_n_train_steps=10",
        "callbacks.progressive.sdf_levels.update_steps=10",
        "test=false",
    )
    process = run_command(run_dir, warm_cache, *overrides, start_new_session=True)
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    deadline = time.time() + 400
    while time.time() < deadline and process.poll() is None:
        if checkpoint.exists():
            import torch

            try:
                step = torch.load(checkpoint, map_location="cpu", weights_only=False)["global_step"]
            except Exception:  # noqa: BLE001 - the file may be mid-rename; try again
                step = 0
            if step >= 20:
                break
        time.sleep(0.5)
    assert process.poll() is None, "the run ended before it could be killed"
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    assert not (run_dir / "metrics.json").exists()
    output = finish(run_command(run_dir, warm_cache, *overrides))
    assert "resuming from" in output
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["global_step"] == 60
    # The schedules continued where they stopped: every logged level count, before and after the kill,
    # is 1 + step // 10, up to the last step.
    levels = scalars(run_dir, "train/active_levels")
    assert levels and max(step for step, _ in levels) >= 50
    assert all(value == min(1 + step // 10, 12) for step, value in levels)


@pytest.mark.slow
def test_bad_input_gives_one_line_error_and_nonzero_exit(tmp_path):
    env = dict(os.environ, SPARSECRAFT_CACHE=str(tmp_path / "cache"))
    command = [
        sys.executable,
        "-m",
        "sparsecraft.run",
        "+experiment=dtu_3view",
        f"data.root={tmp_path / 'missing'}",
        f"hydra.run.dir={tmp_path / 'run'}",
    ]
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode != 0
    lines = [line for line in result.stderr.splitlines() if "sparsecraft: error" in line]
    assert len(lines) == 1 and "missing" in lines[0]


@pytest.mark.slow
def test_fit_false_evaluates_the_trained_checkpoint(finished_tiny_run, tmp_path):
    # A finished run evaluated again without training (fit=false) must score its trained weights, at
    # the step they were trained to, not the freshly initialised network trainer.test alone would use.
    import shutil

    run_dir = tmp_path / "again"
    shutil.copytree(finished_tiny_run, run_dir)
    (run_dir / "metrics.json").unlink()
    shutil.rmtree(run_dir / "renders")
    cache = finished_tiny_run.parent / "cache"
    result = run_command(run_dir, cache, "trainer.max_steps=60", "fit=false").communicate(timeout=600)[0]
    assert "evaluating" in result and "without training" in result, result[-2000:]
    trained = json.loads((finished_tiny_run / "metrics.json").read_text())
    again = json.loads((run_dir / "metrics.json").read_text())
    assert again["global_step"] == trained["global_step"] == 60
    assert abs(again["test/psnr"] - trained["test/psnr"]) < 0.05, (again["test/psnr"], trained["test/psnr"])
    assert abs(again["mesh/overall"] - trained["mesh/overall"]) <= 0.05 * trained["mesh/overall"]


def test_fit_false_without_a_checkpoint_names_it(tmp_path):
    process = run_command(tmp_path / "empty", tmp_path / "cache", "fit=false")
    output = process.communicate(timeout=300)[0]
    assert process.returncode == 2
    last_line = output.strip().splitlines()[-1]
    assert last_line.startswith("sparsecraft: error: fit=false evaluates the run's checkpoint"), last_line
    assert str(tmp_path / "empty" / "checkpoints" / "last.ckpt") in last_line
    assert "Traceback" not in output
