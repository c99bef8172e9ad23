"""The patchmatch backend: its geometry helpers against closed forms, analytic planes at wide baselines, the
built-in scene at the DTU novel-view-synthesis positions (issue 10's bounds), and the too-few-points error."""

from __future__ import annotations

import math
import time

import pytest
import torch
import torch.nn.functional as F

from analytic_scenes import plane_cloud_errors, render_plane_scene
from sparsecraft.errors import MVSError
from sparsecraft.eval.cue_quality import surface_metrics
from sparsecraft.mvs import PatchMatchConfig, extract_cues
from sparsecraft.mvs.dense import slanted_window_ncc, window_corners
from sparsecraft.mvs.patchmatch import (
    _SourceDepths,
    face_camera,
    plane_inverse_depth,
    pyramid_sizes,
    random_normals,
    reprojection_error,
)
from sparsecraft.scene.splits import NAMED_SPLITS


# ------------------------------------------------------------------------------------------ helpers
def test_random_normals_face_the_camera_within_the_tilt():
    generator = torch.Generator().manual_seed(0)
    directions = F.normalize(torch.randn(5000, 3, generator=generator), dim=-1)
    normals = random_normals(directions, 60.0, generator)
    assert torch.allclose(normals.norm(dim=-1), torch.ones(5000), atol=1e-5)
    tilt = torch.rad2deg(torch.arccos((-normals * directions).sum(-1).clamp(-1, 1)))
    assert tilt.max() <= 60.0 + 1e-3
    assert tilt.min() < 5.0 and tilt.max() > 55.0  # the whole range is drawn


def test_face_camera_reflects_only_normals_that_face_away():
    directions = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    normals = F.normalize(torch.tensor([[0.3, 0.0, 1.0], [0.3, 0.0, -1.0]]), dim=-1)
    faced = face_camera(normals, directions)
    assert torch.allclose(faced[0], F.normalize(torch.tensor([0.3, 0.0, -1.0]), dim=0))
    assert torch.allclose(faced[1], normals[1])


def test_plane_inverse_depth_meets_the_plane():
    generator = torch.Generator().manual_seed(1)
    normals = F.normalize(torch.randn(100, 3, generator=generator), dim=-1)
    points = torch.randn(100, 3, generator=generator) + torch.tensor([0.0, 0.0, 4.0])
    rays = torch.cat([torch.rand(100, 2, generator=generator) - 0.5, torch.ones(100, 1)], dim=-1)
    inverse = plane_inverse_depth(normals, points, rays)
    ok = inverse.abs() > 1e-3
    hits = rays[ok] / inverse[ok, None]
    assert torch.allclose((normals[ok] * (hits - points[ok])).sum(-1), torch.zeros(int(ok.sum())), atol=1e-3)


def test_pyramid_sizes_halve_to_the_coarse_size():
    assert pyramid_sizes(300, 400, 200) == [(150, 200), (300, 400)]
    assert pyramid_sizes(1200, 1600, 200) == [(150, 200), (300, 400), (600, 800), (1200, 1600)]
    assert pyramid_sizes(120, 160, 200) == [(120, 160)]


def test_reprojection_error_is_zero_on_agreement_and_grows_with_a_wrong_depth():
    k = torch.tensor([[100.0, 0.0, 40.0], [0.0, 100.0, 30.0], [0.0, 0.0, 1.0]])
    angle = math.radians(20.0)
    # Reference to source rotation: the source sits 20 degrees round the point (0, 0, 3), looking at it.
    rotation = torch.tensor(
        [[math.cos(angle), 0.0, math.sin(angle)], [0.0, 1.0, 0.0], [-math.sin(angle), 0.0, math.cos(angle)]]
    )
    centre = torch.tensor([3.0 * math.sin(angle), 0.0, 3.0 - 3.0 * math.cos(angle)])
    translation = -rotation @ centre
    rows, cols = torch.meshgrid(torch.arange(60), torch.arange(80), indexing="ij")
    source_rays = torch.stack([cols + 0.5, rows + 0.5, torch.ones(60, 80)], -1) @ torch.linalg.inv(k).T
    # The reference's plane z = 3 in source coordinates: (R n) . x = 3 + (R n) . t.
    normal_s = rotation @ torch.tensor([0.0, 0.0, 1.0])
    source_depth = (3.0 + normal_s @ translation) / (source_rays @ normal_s)
    assert (source_depth > 0).all()
    geometry = _SourceDepths(
        depth=source_depth[None], intrinsics=k[None], inverse_intrinsics=torch.linalg.inv(k)[None],
        rotation=rotation[None], translation=translation[None], ref_intrinsics=k,
    )  # fmt: skip
    rows, cols = torch.tensor([30, 20, 40]), torch.tensor([40, 30, 50])
    centre_rays = torch.stack([cols + 0.5, rows + 0.5, torch.ones(3)], -1) @ torch.linalg.inv(k).T
    right = torch.full((1, 3), 1.0 / 3.0)
    wrong = torch.full((1, 3), 1.0 / 3.6)
    assert reprojection_error(geometry, centre_rays, right, rows, cols).max() < 1.0  # the source's pixel size
    assert reprojection_error(geometry, centre_rays, wrong, rows, cols).min() > 3.0


def test_slanted_window_ncc_is_a_correlation_on_flat_sources():
    # A flat source window has a float32 variance of rounding noise: it must score near 0, never above 1.
    sources = torch.full((1, 20, 20), 0.7)
    weights = torch.full((4, 9), 1.0 / 9.0)
    ref = torch.randn(4, 9)
    weighted_ref = weights * (ref - ref.mean(1, keepdim=True))
    ref_norm = (weighted_ref * (ref - ref.mean(1, keepdim=True))).sum(1).sqrt()
    offsets = torch.stack(torch.meshgrid(torch.arange(3.0) - 1, torch.arange(3.0) - 1, indexing="xy"), -1)
    pixels = offsets.reshape(1, 9, 2) + torch.tensor(
        [[[10.0, 10.0]], [[5.0, 7.0]], [[12.0, 9.0]], [[8.0, 8.0]]]
    )
    projected = torch.cat([pixels, torch.ones(4, 9, 1)], -1)[None]  # z = 1 rays straight onto the source
    ncc = slanted_window_ncc(
        weights, weighted_ref, ref_norm, sources, projected, torch.zeros(1, 3), torch.ones(4, 9),
        torch.ones(2, 4), window_corners(3),
    )  # fmt: skip
    assert ncc.abs().max() < 0.05


# ----------------------------------------------------------------------------------- analytic planes
@pytest.mark.slow
@pytest.mark.parametrize("normal", [[0.0, 0.0, -1.0], [0.6, 0.0, -0.8], [0.0, -0.5, -0.866]])
def test_patchmatch_recovers_planes_at_wide_baselines(normal):
    # 35 degrees between the outer views, as on the DTU novel-view-synthesis sets.
    scene = render_plane_scene(normal, azimuths=(-17.5, 0.0, 17.5))
    # The stereo alone: the dominant-plane snap would put every point of this one-plane scene on its plane.
    cues = extract_cues(scene, None, PatchMatchConfig(min_points=500, num_threads=1, plane_snap_px=None))
    errors = plane_cloud_errors(scene, cues, normal)
    assert len(cues) > 5000
    assert errors["distance_median"] < 0.002 and errors["distance_p90"] < 0.006
    # The plane's own normal (not depth-map differences): a few degrees off at most.
    assert errors["normal_median_deg"] < 5.0
    assert errors["facing_away"] < 0.01
    assert errors["colour_mean"] < 0.03 and errors["colour_p90"] < 0.06


def test_too_few_points_names_views_angles_and_remedies():
    scene = render_plane_scene([0.0, 0.0, -1.0], size=(64, 48), azimuths=(-17.5, 0.0, 17.5))
    with pytest.raises(MVSError) as error:
        extract_cues(scene, None, PatchMatchConfig(min_points=10_000_000, num_threads=1))
    message = str(error.value)
    directions = F.normalize(scene.camera_centres_scene, dim=-1)
    outer = math.degrees(math.acos(float(directions[0] @ directions[2])))
    assert 33.0 < outer < 35.5  # the cameras sit 35 degrees apart in azimuth, a little above the plane
    assert "views [0, 1, 2]" in message and f"0-2 {outer:.0f} deg" in message
    assert "mvs=none" in message and "mvs.min_points" in message


# ------------------------------------------------------------------------ built-in scene, NVS positions
# The widest baselines (3 views) at the experiments' 400x300; the denser 6- and 9-view sets at 200x150,
# which halves their time (the real scan's tests keep 400x300 for every set).
@pytest.mark.parametrize(
    ("split", "width", "height"),
    [
        pytest.param("dtu_nvs_3", 400, 300, marks=pytest.mark.slow),
        pytest.param("dtu_nvs_6", 200, 150, marks=pytest.mark.slow),
        pytest.param("dtu_nvs_9", 200, 150, marks=pytest.mark.slow),
    ],
)
def test_patchmatch_on_the_synthetic_scene_at_the_nvs_positions(split, width, height, tmp_path_factory):
    from sparsecraft.scene.synthetic import make_synthetic_scene

    cache = tmp_path_factory.getbasetemp() / "synthetic-cache"
    scene = make_synthetic_scene(
        "primitives", views=NAMED_SPLITS[split], width=width, height=height, cache_dir=cache
    )
    start = time.perf_counter()
    cues = extract_cues(scene, None, PatchMatchConfig(num_threads=2))
    metrics = surface_metrics(scene, cues.points, cues.normals)
    elapsed = time.perf_counter() - start
    print(f"\npatchmatch primitives {split} {width}x{height}: {elapsed:.1f} s, {metrics}")
    assert metrics["points"] >= 20_000
    assert metrics["median"] <= 0.005
    assert metrics["p90"] <= 0.02
    assert metrics["normal_median_deg"] <= 10.0


def test_the_cpp_ncc_scores_as_the_torch_function_on_patchmatch_windows(monkeypatch):
    # The extension must compute the torch reference's function on the windows PatchMatch really scores
    # (slanted planes, sources at a 35-degree baseline, windows leaving the image), plus planes behind
    # the camera.
    from sparsecraft.mvs import dense

    if dense.ncc_extension() is None:
        pytest.skip("the C++ ZNCC cannot be built here (no compiler): the torch function is used")
    calls = []

    def recording(*args):
        calls.append(args)
        return slanted_window_ncc(*args, kernel="torch")

    monkeypatch.setattr(dense, "slanted_window_ncc", recording)
    scene = render_plane_scene([0.6, 0.0, -0.8], size=(64, 48), azimuths=(-17.5, 0.0, 17.5))
    config = PatchMatchConfig(
        min_points=1, num_threads=1, iterations=1, fine_iterations=1, geometric_iterations=0
    )
    extract_cues(scene, None, config)
    assert len(calls) >= 6
    *head, inverse_depth, corners = calls[-1]
    behind = (*head, -inverse_depth, corners)
    for args in calls[:: len(calls) // 6]:
        expected = slanted_window_ncc(*args, kernel="torch")
        scores = slanted_window_ncc(*args)
        assert scores.shape == expected.shape and scores.dtype == torch.float32
        scored = expected > -1
        # Windows whose corner sits within rounding of the half-pixel margin may flip; no others.
        assert (scored != (scores > -1)).float().mean() < 1e-3
        both = scored & (scores > -1)
        assert both.float().mean() > 0.3
        assert (scores[both] - expected[both]).abs().max() < 1e-4
    assert (slanted_window_ncc(*behind, kernel="torch") == -1).all()
    assert (slanted_window_ncc(*behind) == -1).all()
