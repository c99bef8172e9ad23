"""Named and explicit view selections; the DTU few-shot protocols."""

from __future__ import annotations

import numpy as np
import pytest

from sparsecraft.errors import ViewSelectionError
from sparsecraft.scene import splits

DTU_VIEWS = 49


def test_named_dtu_splits():
    assert splits.resolve_views("dtu_recon_set0", DTU_VIEWS) == [23, 24, 33]
    assert splits.resolve_views("dtu_recon_set1", DTU_VIEWS) == [42, 43, 44]
    assert splits.resolve_views("dtu_nvs_3", DTU_VIEWS) == [25, 22, 28]
    assert splits.resolve_views("dtu_nvs_6", DTU_VIEWS) == [25, 22, 28, 40, 44, 48]
    assert splits.resolve_views("dtu_nvs_9", DTU_VIEWS) == [25, 22, 28, 40, 44, 48, 0, 8, 13]
    expected = {"dtu_recon_set0", "dtu_recon_set1", "dtu_nvs_3", "dtu_nvs_6", "dtu_nvs_9"}
    assert set(splits.NAMED_SPLITS) >= expected
    # The dict is a source of truth, not a copy handed out: resolving must not alias it.
    views = splits.resolve_views("dtu_nvs_3", DTU_VIEWS)
    views.append(1)
    assert splits.NAMED_SPLITS["dtu_nvs_3"] == [25, 22, 28]


@pytest.mark.parametrize("name", ["dtu_nvs_3", "dtu_nvs_6", "dtu_nvs_9"])
def test_dtu_nvs_test_views_are_the_25_protocol_views(name):
    test = splits.test_views(name, DTU_VIEWS)
    assert len(test) == 25
    excluded = set(range(3, 8)) | set(range(16, 22)) | set(range(36, 40))
    all_train = {25, 22, 28, 40, 44, 48, 0, 8, 13}
    assert set(test) == set(range(DTU_VIEWS)) - excluded - all_train
    assert test == sorted(test)
    # Same test set whichever number of training views is used (the protocol fixes it).
    assert test == splits.test_views("dtu_nvs_3", DTU_VIEWS)


def test_other_specs_test_on_the_remaining_views():
    remaining = [v for v in range(DTU_VIEWS) if v not in (23, 24, 33)]
    assert splits.test_views("dtu_recon_set0", DTU_VIEWS) == remaining
    assert splits.test_views([1, 3], 5) == [0, 2, 4]
    assert splits.test_views(None, 4) == []


def test_explicit_lists_strings_and_counts():
    assert splits.resolve_views([4, 1, 2], 5) == [4, 1, 2]
    assert splits.resolve_views((0, 3), 5) == [0, 3]
    assert splits.resolve_views(" 4, 1,2 ", 5) == [4, 1, 2]
    assert splits.resolve_views("3", 5) == [3]
    assert splits.resolve_views(None, 3) == [0, 1, 2]
    assert splits.resolve_views("all", 3) == [0, 1, 2]
    # An int N spreads N views evenly, end points included.
    assert splits.resolve_views(3, DTU_VIEWS) == [0, 24, 48]
    assert splits.resolve_views(5, 9) == [0, 2, 4, 6, 8]
    assert splits.resolve_views(1, 9) == [0]
    spread = splits.resolve_views(7, 20)
    assert len(set(spread)) == 7 and spread == sorted(spread)
    gaps = [b - a for a, b in zip(spread, spread[1:])]
    assert max(gaps) - min(gaps) <= 1


def test_unknown_name_names_the_key_and_the_known_splits():
    with pytest.raises(ViewSelectionError, match="dtu_nvs_4") as info:
        splits.resolve_views("dtu_nvs_4", DTU_VIEWS)
    assert "dtu_recon_set0" in str(info.value)


def test_out_of_range_names_key_and_range():
    with pytest.raises(ViewSelectionError, match=r"dtu_nvs_3.*28.*\[0, 27\)"):
        splits.resolve_views("dtu_nvs_3", 27)
    with pytest.raises(ViewSelectionError, match=r"\[0, 5\)"):
        splits.resolve_views([1, 5], 5)
    with pytest.raises(ViewSelectionError, match=r"-1"):
        splits.resolve_views("-1,2", 5)
    with pytest.raises(ViewSelectionError):
        splits.test_views("dtu_nvs_9", 20)


@pytest.mark.parametrize("spec", [[1, 1], [], 0, 6, -2, True, "1,,2", [1.5, 2], [True, 2], "a,b"])
def test_invalid_specs_raise(spec):
    with pytest.raises(ViewSelectionError):
        splits.resolve_views(spec, 5)


def test_scene_root_from_dataset_root_and_scan():
    from pathlib import Path

    from sparsecraft.data.datamodule import resolve_scene_root
    from sparsecraft.errors import ConfigError

    assert resolve_scene_root("/data/x", "/ignored", 5) == "/data/x"
    assert Path(resolve_scene_root(None, "/data/DTU", 24)) == Path("/data/DTU/scan24")
    assert resolve_scene_root(None, None, 24) is None  # synthetic scenes need no folder
    with pytest.raises(ConfigError, match="data.scan"):
        resolve_scene_root(None, "/data/DTU", None)


def test_a_scene_folder_loader_without_a_folder_names_the_keys():
    from functools import partial

    from sparsecraft.data.datamodule import SceneDataModule
    from sparsecraft.errors import ConfigError
    from sparsecraft.scene.dtu import load_dtu

    datamodule = SceneDataModule(scene_loader=partial(load_dtu, cameras_file="cameras_sphere.npz"))
    with pytest.raises(ConfigError, match="data.root is not set.*data.dataset_root"):
        datamodule.load_scene()


def ring(count: int, elevation_deg: float = 30.0, step_deg: float = 10.0) -> np.ndarray:
    azimuths = np.radians(np.arange(count) * step_deg)
    elevation = np.radians(elevation_deg)
    return np.stack(
        [
            np.cos(azimuths) * np.cos(elevation),
            np.sin(azimuths) * np.cos(elevation),
            np.full(count, np.sin(elevation)),
        ],
        axis=1,
    )


def angles_deg(directions: np.ndarray, chosen: list[int]) -> np.ndarray:
    unit = directions[chosen] / np.linalg.norm(directions[chosen], axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(unit @ unit.T, -1, 1)))


def test_coverage_views_start_central_and_spread_within_the_stereo_angle():
    directions = ring(13)  # azimuths 0..120 degrees, 10 apart (~8.7 degrees of angle at 30 elevation)
    chosen = splits.coverage_views(directions, 3, max_angle_deg=25.0)
    assert chosen[0] == 6  # the middle of the arc
    angles = angles_deg(directions, chosen)
    np.fill_diagonal(angles, np.inf)
    assert (angles.min(axis=1) <= 25.0).all()  # each view has a stereo partner
    assert (
        np.isfinite(angles).sum() == 6 and angles[np.isfinite(angles)].max() > 34.0
    )  # spread: 40 of azimuth
    # A wider stereo angle spreads further; one view is the central one.
    assert sorted(splits.coverage_views(directions, 3, max_angle_deg=60.0)) == [0, 6, 12]
    assert splits.coverage_views(directions, 1) == [6]


def test_coverage_is_a_view_spec_that_needs_the_cameras():
    directions = ring(13)
    assert splits.resolve_views("coverage:3", 13, directions) == splits.coverage_views(directions, 3)
    train = splits.resolve_views("coverage:3", 13, directions)
    assert splits.test_views("coverage:3", 13, directions) == [v for v in range(13) if v not in train]
    with pytest.raises(ViewSelectionError, match="needs the scene's cameras"):
        splits.resolve_views("coverage:3", 13)
    with pytest.raises(ViewSelectionError, match="coverage:N"):
        splits.resolve_views("coverage:three", 13, directions)
    with pytest.raises(ViewSelectionError, match="cannot pick 20 views"):
        splits.resolve_views("coverage:20", 13, directions)
