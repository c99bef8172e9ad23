"""Fixtures shared by several test modules."""

from __future__ import annotations

import os
import shutil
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


@pytest.fixture
def warm_cache(finished_tiny_run, tmp_path) -> Path:
    """A copy, for this test's runs to read and write, of the cache the finished tiny run filled: the
    built-in scene's renders at 80x60 and the TINY command's cues. A run that starts from it skips ~15 s
    of scene rendering and stereo (the cold path is the finished run's own); its other configs still
    compute and cache their own entries."""
    return Path(shutil.copytree(finished_tiny_run.parent / "cache", tmp_path / "cache"))


def write_dtu(scene, root: Path) -> Path:
    """Write a Scene in DTU's IDR / NeuS layout (``cameras_sphere.npz`` with ``world_mat_i`` = K [R|t] in
    the world frame and ``scale_mat_i`` = scene_to_world, ``image/``, ``mask/``): what
    ``sparsecraft.scene.dtu.load_dtu`` reads, so that the DTU experiments run without the real scan."""
    import numpy as np

    from sparsecraft.scene.io import write_image_atomic

    root.mkdir(parents=True, exist_ok=True)
    cameras = {}
    for index in range(scene.num_views):
        projection = np.eye(4)
        projection[:3, :4] = scene.intrinsics[index].numpy() @ scene.world_to_camera[index, :3, :].numpy()
        cameras[f"world_mat_{index}"] = projection
        cameras[f"scale_mat_{index}"] = scene.scene_to_world.numpy()
        name = f"{index:06d}.png"
        write_image_atomic(root / "image" / name, scene.images[index])
        if scene.masks is not None:
            write_image_atomic(root / "mask" / name, scene.masks[index])
    np.savez(root / "cameras_sphere.npz", **cameras)
    return root


@pytest.fixture(scope="session")
def scene_layouts(tmp_path_factory) -> dict[str, Path]:
    """The built-in primitives scene (DTU's 49 camera positions, 80x60) written in every dataset layout
    the experiments read: {"dtu", "blender", "colmap", "mvsnet": folder}, plus "cache" (its cache)."""
    from sparsecraft.scene.blender import write_blender
    from sparsecraft.scene.colmap import write_colmap
    from sparsecraft.scene.mvsnet import write_mvsnet
    from sparsecraft.scene.synthetic import make_synthetic_scene

    root = tmp_path_factory.mktemp("layouts")
    scene = make_synthetic_scene("primitives", num_views=49, width=80, height=60, cache_dir=root / "cache")
    write_dtu(scene, root / "dtu")
    write_blender(scene.select(list(range(40))), root / "blender", split="train")
    write_blender(scene.select(list(range(40, 49))), root / "blender", split="test")
    gt = scene.ground_truth
    surface = torch.as_tensor(gt.mesh_vertices[:: max(len(gt.mesh_vertices) // 3000, 1)], dtype=torch.float64)
    world_points = surface @ scene.scene_to_world[:3, :3].T + scene.scene_to_world[:3, 3]
    write_colmap(scene, root / "colmap", points=world_points, colours=torch.full_like(world_points, 0.5))
    write_mvsnet(scene, root / "mvsnet", image_ext="png")
    return {"dtu": root / "dtu", "blender": root / "blender", "colmap": root / "colmap",
            "mvsnet": root / "mvsnet", "cache": root / "cache"}  # fmt: skip
