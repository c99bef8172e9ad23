"""Every experiment composes and resolves, and the overlay groups and value checks behave; the configs are
instantiated and fitted in tests/test_experiments_in_process.py."""

import re
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from sparsecraft.config import CONFIG_DIR, run_id

EXPERIMENTS = sorted(p.stem for p in (CONFIG_DIR / "experiment").glob("*.yaml"))


def compose_with(overrides):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name="config", overrides=overrides, return_hydra_config=True)


@pytest.mark.parametrize("name", sorted(p.stem for p in (CONFIG_DIR / "ablation").glob("*.yaml")))
def test_every_ablation_composes(name):
    cfg = compose_with(["+experiment=demo", f"ablation={name}"])
    OmegaConf.resolve(cfg.system)
    OmegaConf.resolve(cfg.callbacks.progressive)


def test_there_are_experiments():
    assert {"demo", "dtu_3view", "dtu_nvs_3view", "dtu_nvs_6view", "dtu_nvs_9view"} <= set(EXPERIMENTS)


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_experiment_composes_and_resolves(name):
    text = (CONFIG_DIR / "experiment" / f"{name}.yaml").read_text()
    assert text.startswith("# @package _global_")
    cfg = compose_with([f"+experiment={name}", "data.root=/tmp/nowhere"])
    assert cfg.name == name
    # Everything but Hydra's runtime paths resolves.
    OmegaConf.resolve(cfg.model)
    OmegaConf.resolve(cfg.system)
    OmegaConf.resolve(cfg.callbacks.progressive)
    assert cfg.trainer.max_steps > 0


def test_view_counts_drive_schedules():
    three = compose_with(["+experiment=dtu_nvs_3view", "data.root=x"])
    nine = compose_with(["+experiment=dtu_nvs_9view", "data.root=x"])
    assert (three.trainer.max_steps, nine.trainer.max_steps) == (4000, 12000)
    assert three.callbacks.progressive.sdf_levels.update_steps == 100
    assert nine.callbacks.progressive.sdf_levels.update_steps == 300
    assert nine.system.losses.taylor_q.end_step == 12000


def test_debug_fast_and_overrides_compose():
    cfg = compose_with(["+experiment=demo", "debug=fast", "trainer=cpu", "model.opacity=hfneus"])
    assert cfg.trainer.accelerator == "cpu" and cfg.model.opacity == "hfneus"


def test_config_typo_is_rejected_naming_the_key():
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException, match="data.viewz"):
        compose_with(["+experiment=demo", "data.viewz=3"])


def test_run_id_is_a_safe_folder_name():
    assert run_id("") == "default"
    name = run_id("data.root=../shared/data/dtu_scan24,trainer.max_steps=50")
    assert "/" not in name and ".." not in Path(name).parts
    long = run_id("x=" + "a" * 500)
    assert len(long) <= 120 and run_id("x=" + "a" * 499) != long


def test_every_paper_experiment_exists_and_names_an_importable_loader():
    import importlib

    wanted = {"blendedmvs_3view", "tnt_24view", "blender_3view", "colmap_custom", "demo_24view"}
    assert wanted <= set(EXPERIMENTS)
    for name in EXPERIMENTS:
        cfg = compose_with([f"+experiment={name}", "data.root=/tmp/nowhere"])
        for node in (cfg.data.scene_loader, cfg.data.get("test_scene_loader")):
            if node is None:
                continue
            module, _, attribute = node._target_.rpartition(".")
            assert callable(getattr(importlib.import_module(module), attribute)), node._target_


def test_custom_data_schedule_warms_up():
    cfg = compose_with(["+experiment=tnt_24view", "data.root=x"])
    assert cfg.trainer.max_steps == 30000 and cfg.data.views == 24
    assert cfg.system.lr_schedule._target_.endswith("WarmupThenExponentialLR")
    assert cfg.data.scene_loader.normalisation == "points"


DTU_RECON_SCANS = [24, 37, 40, 55, 63, 65, 69, 83, 97, 105, 106, 110, 114, 118, 122]
DTU_NVS_SCANS = [8, 21, 30, 31, 34, 38, 40, 41, 45, 55, 63, 82, 103, 110, 114]


@pytest.mark.parametrize(
    "table,experiment,sweeps",
    [
        (
            "dtu_recon",
            "dtu_3view",
            {"data.scan": DTU_RECON_SCANS, "data.views": ["dtu_recon_set0", "dtu_recon_set1"]},
        ),
        ("dtu_nvs", "dtu_nvs_3view", {"data.scan": DTU_NVS_SCANS}),
        (
            "ablation_losses",
            "dtu_3view",
            {
                "data.scan": DTU_RECON_SCANS,
                "ablation": ["full", "tay_pq", "tay_p_col", "tay_p", "tay_q", "col", "no_progressive_none"],
            },
        ),
        (
            "ablation_progressive",
            "dtu_3view",
            {
                "data.scan": DTU_RECON_SCANS,
                "ablation": ["no_progressive_none", "no_progressive", "none", "full"],
            },
        ),
        (
            "ablation_taylor",
            "dtu_3view",
            {"data.scan": DTU_RECON_SCANS, "ablation": ["sdf_loss", "tay_p", "tay_p_normal", "tay_pq"]},
        ),
    ],
)
def test_table_configs_sweep_the_paper_lists(table, experiment, sweeps):
    cfg = compose_with([f"+experiment={experiment}", f"+table={table}", "data.dataset_root=/data"])
    params = cfg.hydra.sweeper.params
    assert set(params) == set(sweeps)
    for key, values in sweeps.items():
        assert [v.strip() for v in str(params[key]).split(",")] == [str(v) for v in values]
    assert f"table_{table}" in cfg.hydra.sweep.dir
    for ablation in sweeps.get("ablation", []):
        assert (CONFIG_DIR / "ablation" / f"{ablation}.yaml").is_file()


@pytest.mark.parametrize("launcher,target", [("slurm", "submitit"), ("local_parallel", "joblib")])
def test_launcher_configs_compose(launcher, target):
    pytest.importorskip(
        {
            "slurm": "hydra_plugins.hydra_submitit_launcher",
            "local_parallel": "hydra_plugins.hydra_joblib_launcher",
        }[launcher]
    )
    cfg = compose_with(["+experiment=demo", f"hydra/launcher={launcher}"])
    assert target in cfg.hydra.launcher._target_.lower()


def overlaid(overrides):
    """The config a run trains with: composition, then the debug / preset overlays and user values."""
    from sparsecraft.config import apply_overlays

    cfg = compose_with(overrides)
    choices = dict(cfg.hydra.runtime.choices)
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return apply_overlays(
            cfg, choices, overrides, lambda plain: compose(config_name="config", overrides=plain)
        )


def level_completion_fraction(cfg, levels_key, schedule):
    return schedule.update_steps * OmegaConf.select(cfg, levels_key) / cfg.trainer.max_steps


def test_cpu_preset_rescales_the_whole_schedule_to_its_step_count():
    official = compose_with(["+experiment=dtu_3view", "data.root=x"])
    cpu = overlaid(["+experiment=dtu_3view", "preset=cpu", "data.root=x"])
    assert cpu.trainer.max_steps == 2000 and cpu.model.sdf_field.n_levels == 16
    ratio = cpu.trainer.max_steps / official.trainer.max_steps
    assert cpu.system.lr_schedule.constant_steps == official.system.lr_schedule.constant_steps * ratio
    assert cpu.system.losses.specular.start_step == official.system.losses.specular.start_step * ratio
    assert (
        cpu.callbacks.progressive.pool_every_n_steps
        == official.callbacks.progressive.pool_every_n_steps * ratio
    )
    assert cpu.trainer.val_check_interval == official.trainer.val_check_interval * ratio
    for levels_key, name in (
        ("model.sdf_field.n_levels", "sdf_levels"),
        ("model.background_field.n_levels", "background_levels"),
    ):
        before = level_completion_fraction(official, levels_key, official.callbacks.progressive[name])
        after = level_completion_fraction(cpu, levels_key, cpu.callbacks.progressive[name])
        assert after == pytest.approx(before), name
    # Ramps tied to the last step follow by interpolation.
    assert cpu.system.losses.taylor_q.end_step == cpu.trainer.max_steps


def test_cpu_preset_keeps_switched_off_parts_off_and_user_values_win():
    blender = overlaid(["+experiment=blender_3view", "preset=cpu", "data.root=x"])
    assert blender.model.background_field is None
    chosen = overlaid(
        ["+experiment=dtu_nvs_3view", "preset=cpu", "data.root=x", "trainer.max_steps=1000",
         "callbacks.progressive.sdf_levels.update_steps=7", "model.sdf_field.n_levels=12"]
    )  # fmt: skip
    assert chosen.trainer.max_steps == 1000 and chosen.model.sdf_field.n_levels == 12
    assert chosen.callbacks.progressive.sdf_levels.update_steps == 7
    # The schedule follows the user's step count, not the preset's.
    assert chosen.system.lr_schedule.constant_steps == 2000 * 1000 // 4000


def test_debug_overlay_does_not_override_the_users_values():
    cfg = overlaid(["+experiment=demo", "debug=fast", "trainer.max_steps=35", "mvs.min_points=12345"])
    assert cfg.trainer.max_steps == 35 and cfg.mvs.min_points == 12345
    assert overlaid(["+experiment=demo", "debug=fast"]).trainer.max_steps == 20


def test_masked_protocol_trains_on_masks_without_a_background_field_under_the_preset():
    cfg = overlaid(["+experiment=dtu_3view", "protocol=masked", "preset=cpu", "data.root=x"])
    assert cfg.data.use_masks and cfg.mvs.use_masks and cfg.system.losses.mask.value > 0
    assert cfg.model.background_field is None and cfg.callbacks.progressive.background_levels is None
    assert not cfg.system.random_background and cfg.trainer.max_steps == 2000
    paper = overlaid(["+experiment=dtu_3view", "preset=cpu", "data.root=x"])
    assert not paper.data.use_masks and not paper.mvs.use_masks and paper.model.background_field is not None
    user = overlaid(
        ["+experiment=dtu_3view", "protocol=masked", "system.losses.mask.value=0.3", "data.root=x"]
    )
    assert user.system.losses.mask.value == 0.3


@pytest.mark.parametrize(
    "override, message",
    [
        ("trainer.max_steps=abc", "trainer.max_steps: expected a number, got 'abc'"),
        ("system.random_background=3", "system.random_background: expected true or false, got 3"),
        ("mvs=file", "mvs.path must be set"),
    ],
)
def test_values_of_the_wrong_kind_or_missing_name_the_key(override, message):
    from sparsecraft.config import check_values
    from sparsecraft.errors import ConfigError

    overrides = ["+experiment=demo", override]
    with pytest.raises(ConfigError, match=re.escape(message)):
        groups_only = [o for o in overrides if "." not in o.partition("=")[0]]
        check_values(overlaid(overrides), compose_with(groups_only))
    check_values(overlaid(["+experiment=demo", "trainer.max_steps=50.0"]), compose_with(["+experiment=demo"]))


def test_a_view_spec_may_be_a_count_a_list_or_a_name():
    from sparsecraft.config import check_values

    reference = compose_with(["+experiment=colmap_custom"])
    assert reference.data.views == 3
    for spec in ("data.views=coverage:3", "data.views=[4,9,17]", "data.views=dtu_recon_set0"):
        cfg = overlaid(["+experiment=colmap_custom", "data.root=x", spec])
        check_values(cfg, reference)
    assert (
        overlaid(["+experiment=colmap_custom", "data.root=x", "data.views=coverage:3"]).data.views
        == "coverage:3"
    )


def test_the_plain_experiment_is_composed_once_per_process_and_read_only():
    """The preset's rescaling and the value check share one composition of the group choices."""
    from omegaconf.errors import ReadonlyConfigError

    from sparsecraft.run import plain_experiment

    choices = ("+experiment=dtu_nvs_3view",)
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        fresh = compose(config_name="config", overrides=list(choices))
        first = plain_experiment(choices)
        assert plain_experiment(choices) is first
    assert OmegaConf.to_yaml(first) == OmegaConf.to_yaml(fresh)
    assert first.trainer.max_steps == 4000
    with pytest.raises(ReadonlyConfigError):
        first.trainer.max_steps = 1


@pytest.mark.parametrize("experiment", ["dtu_3view", "dtu_nvs_3view"])
def test_cpu_preset_keeps_the_systems_eikonal_points_and_taylor_pairs(experiment):
    # Cut for speed they cost dtu_scan24 0.1-0.7 dB of masked PSNR (quality.md, twentieth stop).
    official = compose_with([f"+experiment={experiment}", "data.root=x"])
    cpu = overlaid([f"+experiment={experiment}", "preset=cpu", "data.root=x"])
    for key in ("eikonal_uniform_points", "taylor_pairs"):
        assert cpu.system[key] == official.system[key], key
