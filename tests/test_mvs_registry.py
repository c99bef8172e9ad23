"""One registry of stereo backends: every conf/mvs group builds its backend's config from ``_target_``
alone, and names resolve both ways."""

from __future__ import annotations

import dataclasses

import pytest
from hydra.utils import instantiate
from omegaconf import OmegaConf

from sparsecraft.config import CONFIG_DIR
from sparsecraft.errors import ConfigError
from sparsecraft.mvs.cues import BACKEND_CONFIGS, BACKENDS, backend_of_target, make_config

GROUPS = sorted(path.stem for path in (CONFIG_DIR / "mvs").glob("*.yaml") if path.stem != "none")


def test_every_group_is_a_registered_backend_and_says_so_once():
    assert set(GROUPS) == set(BACKENDS) == set(BACKEND_CONFIGS)
    for name in GROUPS:
        node = OmegaConf.load(CONFIG_DIR / "mvs" / f"{name}.yaml")
        assert "backend" not in node, f"conf/mvs/{name}.yaml repeats the backend its _target_ names"
        assert backend_of_target(node._target_) == name
        config_type, run = BACKENDS[name]
        assert dataclasses.fields(config_type) and callable(run)
        assert config_type().backend == name


def test_a_hydra_node_and_its_instance_give_the_same_config():
    node = OmegaConf.create({"_target_": "sparsecraft.mvs.planesweep.PlaneSweepConfig", "min_points": 7})
    from_node = make_config(node)
    assert type(from_node).__name__ == "PlaneSweepConfig" and from_node.min_points == 7
    assert make_config(instantiate(node)) == from_node
    with pytest.raises(ConfigError, match="no MVS backend config"):
        make_config({"_target_": "sparsecraft.mvs.cues.MVSCues"})
    with pytest.raises(ConfigError, match="unknown backend 'sgbm'"):
        make_config("sgbm")
