"""The default stereo (patchmatch) on real data at 400x300 (issue 10): DTU scan 24 on every view set the
experiments use, and spot_dtu (a textured object on the DTU rig) scored against its exact mesh."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import time

import pytest
from tests.shared_data import DTU_SCAN24, SCORE_MESH, SPOT_DTU

from sparsecraft.eval.cue_quality import mask_hull_metrics
from sparsecraft.mvs import PatchMatchConfig, extract_cues
from sparsecraft.scene.splits import NAMED_SPLITS

DTU_ROOT = DTU_SCAN24
SPOT_ROOT = SPOT_DTU

# Stereo on the real scans at 400x300: 20-40 s a view set on 2 cores, so the whole module is in the slow
# tier (the fast tier's stereo tests run on the built-in scene: test_mvs_patchmatch.py).
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def dtu_scene():
    from sparsecraft.scene.dtu import load_dtu

    if not DTU_ROOT.is_dir():
        pytest.skip(f"{DTU_ROOT} not present (the shared DTU scan)")
    return load_dtu(DTU_ROOT)


# The 6- and 9-view sets (100 and 175 s of a 20-minute suite on a slow day) are held to the same bounds by
# experiments/bench_mvs.py; their views include those of dtu_nvs_3, the sparsest and hardest set.
@pytest.mark.parametrize("split", ["dtu_recon_set0", "dtu_recon_set1", "dtu_nvs_3"])
def test_cues_lie_in_the_visual_hull_and_cover_every_training_mask(dtu_scene, split):
    views = NAMED_SPLITS[split]
    start = time.perf_counter()
    cues = extract_cues(dtu_scene, views, PatchMatchConfig(num_threads=2))
    metrics = mask_hull_metrics(dtu_scene, cues.points, views)
    print(f"\nDTU scan24 {split} {views}: {time.perf_counter() - start:.1f} s, {metrics}")
    assert metrics["points"] >= 40_000
    # Of the points on the object (inside every training mask), those outside the 49-mask hull are wrong.
    assert metrics["in_hull_fraction"] >= 0.95
    assert min(metrics["mask_coverage"]) >= 0.50


@pytest.fixture(scope="module")
def spot_score(tmp_path_factory):
    """score(split) -> the scorer's visible block (mm) for the cues of that view set, computed once."""
    if not (SPOT_ROOT.is_dir() and SCORE_MESH.is_file()):
        pytest.skip(f"{SPOT_ROOT} or {SCORE_MESH} not present")
    if importlib.util.find_spec("embreex") is None:
        pytest.skip("embreex (the scorer's ray caster for the visible variant) is not installed")
    from sparsecraft.scene.dtu import load_dtu

    scene = load_dtu(SPOT_ROOT)
    scores: dict[str, dict] = {}

    def score(split: str) -> dict:
        if split not in scores:
            views = NAMED_SPLITS[split]
            cues = extract_cues(scene, views, PatchMatchConfig(num_threads=2))
            folder = tmp_path_factory.mktemp(split)
            ply = cues.save_ply(folder / "cues_world.ply", scene)
            subprocess.run(
                [sys.executable, str(SCORE_MESH), str(ply), "--scene", str(SPOT_ROOT), "--views",
                 ",".join(map(str, views)), "--ground-plane", "scene", "--plane-margin", "0.2", "--json-out",
                 str(folder / "score.json")],
                check=True, capture_output=True, text=True,
            )  # fmt: skip
            scores[split] = json.loads((folder / "score.json").read_text())["visible"]
            print(f"\nspot_dtu {split}: {len(cues)} points, visible {scores[split]}")
        return scores[split]

    return score


@pytest.mark.parametrize("split", ["dtu_recon_set0", "dtu_nvs_3"])
def test_cues_on_spot_have_a_sub_millimetre_median_error(spot_score, split):
    assert spot_score(split)["accuracy_median"] <= 1.0


@pytest.mark.parametrize("split", ["dtu_recon_set0", "dtu_nvs_3"])
def test_cues_on_spot_have_a_visible_chamfer_under_4mm(spot_score, split):
    assert spot_score(split)["chamfer"] <= 4.0
