"""The dataset experiments run end to end on the built-in scene written in each dataset's own layout
(Blender, COLMAP, MVSNet): no download, the same command users run, tiny sizes."""

import json
import os
import subprocess
import sys

import pytest
import torch

from sparsecraft.scene.blender import write_blender
from sparsecraft.scene.colmap import write_colmap
from sparsecraft.scene.mvsnet import write_mvsnet
from sparsecraft.scene.synthetic import make_synthetic_scene

# The experiments' schedules and data settings, with a network and sample budget a CPU runs in seconds.
TINY_MODEL = [
    "trainer.max_steps=20",
    "trainer.val_check_interval=10",
    "callbacks.checkpoint.every_n_train_steps=10",
    "callbacks.mesh_export.resolution=48",
    "callbacks.mesh_export.coarse_resolution=32",
    "chamfer_samples=5000",
    "logger=none",
    "data.downscale=1",
    "data.max_test_views=1",
    "model.num_samples_per_ray=96",
    "model.background_samples=8",
    "model.sdf_field.n_levels=6",
    "model.sdf_field.log2_hashmap_size=14",
    "model.sdf_field.finest_resolution=128",
    "model.occupancy_grid.resolution=32",
    "system.rays.max_rays=256",
    "system.rays.target_samples=1500",
    "system.eikonal_uniform_points=128",
    "system.taylor_pairs=128",
    "mvs.min_points=20",
]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """The primitives scene (12 views, 80x60) in the Blender (train/test), COLMAP and MVSNet layouts."""
    root = tmp_path_factory.mktemp("exported")
    scene = make_synthetic_scene("primitives", num_views=12, width=80, height=60, cache_dir=root / "cache")
    write_blender(scene.select(list(range(9))), root / "blender", split="train")
    write_blender(scene.select([9, 10, 11]), root / "blender", split="test")
    gt = scene.ground_truth
    surface = torch.as_tensor(gt.mesh_vertices[:: max(len(gt.mesh_vertices) // 3000, 1)], dtype=torch.float64)
    world_points = surface @ scene.scene_to_world[:3, :3].T + scene.scene_to_world[:3, 3]
    write_colmap(scene, root / "colmap", points=world_points, colours=torch.full_like(world_points, 0.5))
    write_mvsnet(scene, root / "mvsnet", image_ext="png")
    return root, [name.rsplit(".", 1)[0] for name in scene.select([9, 10, 11]).names]


@pytest.mark.slow
@pytest.mark.parametrize(
    "experiment,folder,extra",
    [
        # Neighbouring views: the stereo cues need overlap at 80x60.
        ("blender_3view", "blender", ["data.views=[3,4,5]"]),
        ("colmap_custom", "colmap", ["data.views=[4,5,6]"]),
        ("tnt_24view", "colmap", ["data.views=[3,4,5,6,7,8]"]),
        ("blendedmvs_3view", "mvsnet", ["data.views=[4,5,6]"]),
    ],
)
def test_experiment_runs_on_its_layout(exported, tmp_path, experiment, folder, extra):
    root, test_split_names = exported
    run_dir = tmp_path / "run"
    command = [
        sys.executable,
        "-m",
        "sparsecraft.run",
        f"+experiment={experiment}",
        f"data.root={root / folder}",
        *TINY_MODEL,
        *extra,
        f"hydra.run.dir={run_dir}",
    ]
    env = dict(os.environ, SPARSECRAFT_CACHE=str(root / "cache"))
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, (result.stdout + result.stderr)[-4000:]
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["global_step"] == 20
    assert 5.0 < metrics["test/psnr"] < 60.0
    assert (run_dir / "mesh" / "mesh_world.ply").is_file()
    assert (run_dir / "mvs" / "cues_world.ply").is_file()
    if experiment == "blender_3view":
        # Scored on transforms_test.json's views (max_test_views=1 keeps one), not held-out train frames.
        rendered = [p.name.removesuffix("_pred.png") for p in (run_dir / "renders").glob("*_pred.png")]
        assert rendered and set(rendered) <= set(test_split_names)
