"""Every experiment config, in process: compose it as a run does, instantiate the data module, model,
system, trainer and callbacks it names, fit two steps on the built-in scene written in that experiment's
dataset layout, then test and export. Fast: tiny sizes, no subprocess."""

from __future__ import annotations

import json

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import open_dict
from tests.test_experiments_on_exported_scenes import TINY_MODEL

from sparsecraft.config import CONFIG_DIR, apply_overlays, check_values, plain_group_choices

pytestmark = pytest.mark.usefixtures("single_thread")

EXPERIMENTS = sorted(path.stem for path in (CONFIG_DIR / "experiment").glob("*.yaml"))
# The layout each experiment reads, and views of the 49 that overlap at 80x60 where its own are not DTU's.
LAYOUTS = {
    "blender_3view": ("blender", ["data.views=[3,4,5]"]),
    "colmap_custom": ("colmap", ["data.views=[4,5,6]"]),
    "tnt_24view": ("colmap", ["data.views=[3,4,5,6,7,8]"]),
    "blendedmvs_3view": ("mvsnet", ["data.views=[4,5,6]"]),
}
BUILT_IN = ["data.scene_loader.width=80", "data.scene_loader.height=60"]


def run_config(overrides: list[str]):
    """The config ``python -m sparsecraft.run <overrides>`` trains with (overlays applied, values checked)."""
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides, return_hydra_config=True)
        choices = dict(cfg.hydra.runtime.choices)
        cfg = apply_overlays(
            cfg, choices, overrides, lambda plain: compose(config_name="config", overrides=plain)
        )
        reference = compose(config_name="config", overrides=plain_group_choices(overrides, set(choices)))
    check_values(cfg, reference)
    with open_dict(cfg):
        del cfg["hydra"]  # as @hydra.main hands it to the run
    return cfg


def test_every_experiment_is_covered():
    dtu = [name for name in EXPERIMENTS if name.startswith("dtu_")]
    assert dtu and set(EXPERIMENTS) == {"demo", "demo_24view", *dtu, *LAYOUTS}


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_experiment_fits_two_steps_tests_and_exports_in_process(
    experiment, scene_layouts, tmp_path, monkeypatch
):
    import lightning as L

    from sparsecraft.callbacks import MeshExport, OccupancyUpdate, ProgressiveSchedule, StageProgress
    from sparsecraft.run import build
    from sparsecraft.system import SparseCraftSystem

    monkeypatch.setenv("SPARSECRAFT_CACHE", str(scene_layouts["cache"]))
    if experiment.startswith("demo"):
        data = BUILT_IN
    elif experiment.startswith("dtu_"):
        data = [f"data.root={scene_layouts['dtu']}"]
    else:
        layout, views = LAYOUTS[experiment]
        data = [f"data.root={scene_layouts[layout]}", *views]
    overrides = [f"+experiment={experiment}", *TINY_MODEL, *data, "trainer.max_steps=2"]
    overrides += ["trainer.val_check_interval=2", "callbacks.checkpoint.every_n_train_steps=2"]
    overrides += ["mvs.min_points=10", f"paths.output_dir={tmp_path}"]
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        bare = compose(config_name="config", overrides=[f"+experiment={experiment}", *data])
    with_cues = bool(bare.get("mvs")) and "_target_" in bare.mvs
    if not with_cues:  # e.g. demo_24view: mvs=none, no key to set
        overrides = [override for override in overrides if not override.startswith("mvs.")]
    elif bare.mvs._target_.endswith("PatchMatchConfig"):
        # Tiny sweeps: the stereo's accuracy has its own tests; here the cues only have to flow.
        overrides += ["+mvs.iterations=1", "+mvs.fine_iterations=1", "+mvs.geometric_iterations=0"]
        overrides += ["+mvs.num_sources=2"]
    cfg = run_config(overrides)

    L.seed_everything(0)
    datamodule, system, trainer, callbacks = build(cfg)
    assert isinstance(system, SparseCraftSystem)
    kinds = {type(callback) for callback in callbacks.values()}
    assert {ProgressiveSchedule, OccupancyUpdate, MeshExport, StageProgress} <= kinds
    datamodule.setup("fit")
    trainer.fit(system, datamodule=datamodule)
    assert trainer.global_step == 2
    logged = trainer.logged_metrics
    assert "val/psnr" in logged
    assert ("val/masked_psnr" in logged) == (datamodule.test_scene.masks is not None)
    assert all(torch.isfinite(p).all() for p in system.parameters())
    trainer.test(system, datamodule=datamodule, verbose=False)
    summary = system.test_summary()
    assert 3.0 < summary["test/psnr"] < 60.0
    assert (tmp_path / "mesh" / "mesh_world.ply").is_file()
    assert (tmp_path / "checkpoints" / "last.ckpt").is_file()
    json.dumps(summary)  # plain numbers, ready for metrics.json
