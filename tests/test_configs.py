"""Every experiment composes, and the config groups instantiate the classes they name."""

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from sparsecraft.config import CONFIG_DIR, run_id

EXPERIMENTS = sorted(p.stem for p in (CONFIG_DIR / "experiment").glob("*.yaml"))


def compose_with(overrides):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name="config", overrides=overrides, return_hydra_config=True)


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
