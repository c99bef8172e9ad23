"""The planesweep backend: pure helpers against closed forms, the whole pipeline on analytically rendered
planes (exact geometry), and the accuracy bounds of issue #4 on the built-in synthetic scene."""

from __future__ import annotations

import time

import pytest
import torch
import torch.nn.functional as F

from analytic_scenes import plane_cloud_errors, render_plane_scene
from sparsecraft.mvs import PlaneSweepConfig, extract_cues
from sparsecraft.mvs.dense import box_filter, select_sources, sphere_depth_range
from sparsecraft.mvs.fusion import dominant_plane, fuse_depth_maps, snap_to_dominant_plane, voxel_merge
from sparsecraft.mvs.normals import backproject_depth, normals_from_depth, smooth_depth
from sparsecraft.scene.cameras import CameraViews, intrinsics_matrix, invert_rigid, look_at, pixel_grid


# ----------------------------------------------------------------------------------------- helpers
def test_box_filter_matches_brute_force():
    image = torch.rand(2, 9, 11)
    filtered = box_filter(image, 3)
    for b, r, c in [(0, 4, 5), (1, 0, 0), (1, 8, 10), (0, 0, 6)]:
        patch = image[b, max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2]
        assert filtered[b, r, c] == pytest.approx(float(patch.mean()), abs=1e-6)


def test_sphere_depth_range_matches_ray_marching():
    eye = torch.tensor([[0.3, -0.2, -2.5]], dtype=torch.float64)
    scene_to_camera = look_at(eye, torch.zeros(3), torch.tensor([0.0, -1.0, 0.0]))[0]
    k = intrinsics_matrix(60.0, 60.0, 20.0, 15.0)
    near, far, hit = sphere_depth_range(k, scene_to_camera, 30, 40, radius=1.0)
    # March each ray finely and read where it is inside the sphere (z-depths in camera coordinates).
    pixels = pixel_grid(30, 40, dtype=torch.float64).reshape(-1, 2)
    rays = torch.cat([pixels, torch.ones_like(pixels[:, :1])], -1) @ torch.linalg.inv(k).T  # z = 1
    depths = torch.linspace(0.5, 4.5, 8001, dtype=torch.float64)
    cam_to_scene = invert_rigid(scene_to_camera)
    points = (rays[:, None] * depths[None, :, None]) @ cam_to_scene[:3, :3].T + cam_to_scene[:3, 3]
    inside = points.norm(dim=-1) <= 1.0
    brute_hit = inside.any(1)
    assert torch.equal(brute_hit, hit.reshape(-1)) or (brute_hit ^ hit.reshape(-1)).sum() <= 2
    both = brute_hit & hit.reshape(-1)
    first = depths[inside.float().argmax(1)]
    last = depths[inside.shape[1] - 1 - inside.flip(1).float().argmax(1)]
    assert torch.allclose(near.reshape(-1)[both], first[both], atol=2e-3)
    assert torch.allclose(far.reshape(-1)[both], last[both], atol=2e-3)


def test_select_sources_picks_angular_neighbours():
    angles = torch.deg2rad(torch.tensor([0.0, 10.0, 25.0, 60.0, 61.0]))
    centres = torch.stack([torch.cos(angles), torch.sin(angles), torch.zeros_like(angles)], -1) * 3.0
    sources = select_sources(centres, 2)
    assert sources[0] == [1, 2]
    assert sources[3] == [4, 2]
    assert sources[2] == [1, 0]


def test_normals_from_depth_of_a_plane_are_exact():
    k = intrinsics_matrix(80.0, 80.0, 32.0, 24.0)
    normal = F.normalize(torch.tensor([0.3, -0.2, -1.0], dtype=torch.float64), dim=0)
    pixels = pixel_grid(48, 64, dtype=torch.float64)
    rays = torch.cat([pixels, torch.ones_like(pixels[..., :1])], -1) @ torch.linalg.inv(k).T
    depth = (-2.0 / (rays @ normal)).float()  # plane n.X = -2 in camera coordinates (n faces the camera)
    valid = torch.ones_like(depth, dtype=torch.bool)
    camera_to_scene = invert_rigid(
        look_at(torch.tensor([[1.0, 2.0, -3.0]]), torch.zeros(3), torch.tensor([0, -1.0, 0]))[0]
    )
    normals, ok = normals_from_depth(depth, valid, k, camera_to_scene.float(), step=2)
    expected = (camera_to_scene[:3, :3] @ normal).float()
    assert ok[4:-4, 4:-4].all()
    error = torch.rad2deg(torch.arccos((normals[ok] @ expected).clamp(-1, 1)))
    assert error.max() < 0.1
    smoothed = smooth_depth(depth, valid, 2, 0.01)
    # A plane's inverse depth is affine in the pixels, its depth nearly so: the window mean barely moves it.
    assert torch.allclose(smoothed[3:-3, 3:-3], depth[3:-3, 3:-3], rtol=1e-3)
    jump = depth.clone()
    jump[:, 32:] += 0.5  # an occlusion edge: smoothing must not blend across it
    smoothed = smooth_depth(jump, valid, 2, 0.01)
    assert (smoothed[3:-3, 30:34] - jump[3:-3, 30:34]).abs().max() < 0.01  # blending would move it ~0.2


def test_voxel_merge_is_the_weighted_mean_per_voxel():
    points = torch.tensor([[0.01, 0.01, 0.01], [0.02, 0.03, 0.04], [0.51, 0.0, 0.0]])
    normals = torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    colours = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.5, 0.5, 0.5]])
    weights = torch.tensor([1.0, 3.0, 2.0])
    merged, merged_normals, merged_colours, total = voxel_merge(points, normals, colours, weights, 0.1)
    order = torch.argsort(merged[:, 0])
    assert torch.allclose(merged[order[0]], (points[0] + 3 * points[1]) / 4)
    assert torch.allclose(merged_colours[order[0]], torch.tensor([0.25, 0.0, 0.75]))
    assert torch.allclose(merged_normals[order[0]], F.normalize(torch.tensor([0.0, 3.0, 1.0]), dim=0))
    assert torch.allclose(total[order], torch.tensor([4.0, 2.0]))


def test_fusion_keeps_agreeing_pixels_and_drops_a_contradicted_one():
    scene = render_plane_scene([0.0, 0.0, -1.0], size=(48, 36), azimuths=(-5.0, 5.0))
    scene_to_camera = scene.scene_to_camera.float()
    depth, valid = [], []
    for view in range(2):
        pixels = pixel_grid(36, 48, dtype=torch.float64)
        rays = (
            torch.cat([pixels, torch.ones_like(pixels[..., :1])], -1)
            @ torch.linalg.inv(scene.intrinsics[view]).T
        )
        cam_to_scene = invert_rigid(scene.scene_to_camera[view])
        # Plane z = 0 of the scene frame: solve for the camera z-depth of each pixel's ray.
        directions = rays @ cam_to_scene[:3, :3].T
        depth.append((-cam_to_scene[2, 3] / directions[..., 2]).float())
        valid.append(torch.ones(36, 48, dtype=torch.bool))
    depth, valid = torch.stack(depth), torch.stack(valid)
    depth[0, 18, 24] *= 1.05  # a wrong estimate the other view contradicts
    normals = torch.zeros(2, 36, 48, 3)
    normals[..., 2] = -1.0
    cameras = CameraViews(scene.intrinsics, scene_to_camera, scene.height, scene.width)
    fused = fuse_depth_maps(depth, valid, normals, valid, scene.images, cameras, voxel_size=0.0)
    assert fused["points"][:, 2].abs().max() < 1e-3  # every kept point lies on the plane
    wrong = backproject_depth(depth[0], scene.intrinsics[0], invert_rigid(scene_to_camera[0]))[18, 24]
    assert (fused["points"] - wrong).norm(dim=-1).min() > 0.01  # the contradicted pixel is gone
    assert len(fused["points"]) > 0.5 * valid.sum()


@pytest.mark.parametrize("normal", [[0.0, 0.0, -1.0], [0.6, 0.0, -0.8], [0.0, -0.5, -0.866]])
def test_planesweep_recovers_analytic_planes(normal):
    scene = render_plane_scene(normal)
    cues = extract_cues(scene, None, PlaneSweepConfig(min_points=500, num_threads=1))
    errors = plane_cloud_errors(scene, cues, normal)
    assert len(cues) > 5000
    assert errors["distance_median"] < 0.002 and errors["distance_p90"] < 0.006
    assert errors["normal_median_deg"] < 3.0
    assert errors["facing_away"] < 0.01
    assert errors["colour_mean"] < 0.03 and errors["colour_p90"] < 0.06


# ---------------------------------------------------------------------------- synthetic scene (#4)
@pytest.fixture(scope="module")
def primitives_scene(tmp_path_factory):
    from sparsecraft.scene.synthetic import make_synthetic_scene

    cache = tmp_path_factory.getbasetemp() / "synthetic-cache"
    return make_synthetic_scene("primitives", views=[23, 24, 33], width=400, height=300, cache_dir=cache)


def surface_metrics(scene, cues) -> dict:
    """Distances to the exact surface, normal errors against the SDF gradient, and colour errors against
    the shaded images and the albedo at the nearest surface point, in the views where it is visible."""
    gt = scene.ground_truth
    points = cues.points.double().requires_grad_(True)
    sdf = gt.sdf(points)
    (gradient,) = torch.autograd.grad(sdf.sum(), points)
    sdf, gradient = sdf.detach(), F.normalize(gradient, dim=-1)
    angle = torch.rad2deg(torch.arccos((gradient * cues.normals.double()).sum(-1).clamp(-1, 1)))
    surface = points.detach() - sdf[:, None] * gradient  # nearest surface point (first order)
    shaded_sum = torch.zeros(len(surface), 3, dtype=torch.float64)
    albedo_sum = torch.zeros_like(shaded_sum)
    count = torch.zeros(len(surface), dtype=torch.float64)
    from sparsecraft.scene.cameras import project

    pixels, depth = project(surface, scene.intrinsics, scene.scene_to_camera)
    for view in range(scene.num_views):
        col = pixels[view, :, 0].floor().long().clamp(0, scene.width - 1)
        row = pixels[view, :, 1].floor().long().clamp(0, scene.height - 1)
        gt_depth = gt.depth[view][row, col].double()
        seen = (gt_depth > 0) & ((depth[view] - gt_depth).abs() < 0.01)
        shaded_sum += seen[:, None] * scene.images[view][row, col].double()
        albedo_sum += seen[:, None] * gt.albedo[view][row, col].double()
        count += seen
    seen = count > 0
    shaded = shaded_sum[seen] / count[seen, None]
    albedo = albedo_sum[seen] / count[seen, None]
    colours = cues.colours.double()[seen]
    return {
        "count": len(cues),
        "median": float(sdf.abs().median()),
        "p90": float(sdf.abs().quantile(0.9)),
        "normal_median": float(angle.median()),
        "colour_vs_shaded": float((colours - shaded).abs().mean()),
        "colour_vs_albedo": float((colours - albedo).abs().mean()),
        "shading_gap": float((shaded - albedo).abs().mean()),
    }


@pytest.mark.slow
def test_planesweep_on_the_synthetic_scene(primitives_scene):
    start = time.perf_counter()
    cues = extract_cues(primitives_scene, None, PlaneSweepConfig(num_threads=1))
    seconds = time.perf_counter() - start
    metrics = surface_metrics(primitives_scene, cues)
    print(f"\nplanesweep primitives 3 views 400x300: {seconds:.1f} s, {metrics}, timings {cues.info}")
    assert metrics["count"] >= 20_000
    assert metrics["median"] <= 0.005
    assert metrics["p90"] <= 0.02
    assert metrics["normal_median"] <= 15.0
    # The images are shaded (ambient + Lambert + highlight), so a colour read from them cannot equal the
    # albedo: the colour must match the shaded appearance, and differ from the albedo by no more than the
    # shading itself does (plus a small margin).
    assert metrics["colour_vs_shaded"] <= 0.05
    assert metrics["colour_vs_albedo"] <= metrics["shading_gap"] + 0.02
    assert cues.points.dtype == torch.float32 and cues.points.norm(dim=-1).max() <= 1.0
    assert torch.allclose(cues.normals.norm(dim=-1), torch.ones(len(cues)), atol=1e-4)


def noisy_ground_and_ball(
    ground_points: int, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """A disc on the plane z = -0.5 with depth noise of 0.002 (normals tilted by the noise) and a ball of
    radius 0.3 above it: points (M, 3) and normals (M, 3), the ground first."""
    disc = torch.rand(ground_points, 2, generator=generator) * 1.2 - 0.6
    noise = 0.002 * torch.randn(ground_points, generator=generator)
    ground = torch.cat([disc, (-0.5 + noise)[:, None]], dim=-1)
    ground_normals = F.normalize(
        torch.randn(ground_points, 3, generator=generator) * 0.1 + torch.tensor([0, 0, 1.0]), dim=-1
    )
    directions = F.normalize(torch.randn(3000, 3, generator=generator), dim=-1)
    ball = 0.3 * directions  # centred on the origin, 0.2 above the ground
    return torch.cat([ground, ball]), torch.cat([ground_normals, directions])


def test_dominant_plane_finds_the_ground_under_noise():
    points, _ = noisy_ground_and_ball(4000, torch.Generator().manual_seed(0))
    normal, offset, inliers = dominant_plane(points, tolerance=0.006)
    assert abs(abs(float(normal[2])) - 1.0) < 1e-3
    assert abs(float(offset * normal[2].sign()) - 0.5) < 5e-4
    assert int(inliers[:4000].sum()) > 3950 and int(inliers[4000:].sum()) == 0


def test_snap_puts_the_ground_on_its_plane_and_leaves_the_object():
    points, normals = noisy_ground_and_ball(4000, torch.Generator().manual_seed(1))
    flipped = normals.clone()
    flipped[:10] *= -1  # normals facing down keep facing down
    snapped_points, snapped_normals, count = snap_to_dominant_plane(points, flipped, 0.006, min_share=0.15)
    assert count > 3950
    ground = (points[:4000, 2] + 0.5).abs() < 0.005  # clear of the tolerance, whatever the fit
    assert (snapped_points[:4000][ground, 2] + 0.5).abs().max() < 2e-4
    assert torch.equal(snapped_points[4000:], points[4000:]) and torch.equal(
        snapped_normals[4000:], normals[4000:]
    )
    torch.testing.assert_close(
        snapped_normals[10:4000][ground[10:]],
        torch.tensor([[0.0, 0.0, 1.0]]).expand(int(ground[10:].sum()), 3),
        atol=1e-3,
        rtol=0,
    )
    assert (snapped_normals[:10, 2] < -0.999).all()
    # No plane holds 15% of a ball's points: nothing moves.
    ball, ball_normals = points[4000:], normals[4000:]
    unchanged, _, none = snap_to_dominant_plane(ball, ball_normals, 0.006, min_share=0.15)
    assert none == 0 and torch.equal(unchanged, ball)


def test_a_plane_through_the_object_is_not_snapped():
    """A floor with the ball sunk half into it: the points off the plane lie on both sides, so it is no
    support and nothing moves, however many points it holds."""
    points, normals = noisy_ground_and_ball(4000, torch.Generator().manual_seed(2))
    points[4000:, 2] -= 0.5  # the ball's centre on the floor
    unchanged, _, count = snap_to_dominant_plane(points, normals, 0.006, min_share=0.15)
    assert count == 0 and torch.equal(unchanged, points)


def test_a_cloud_on_a_line_has_no_plane_to_snap_to():
    points = torch.zeros(50, 3)
    points[:, 0] = torch.linspace(-0.5, 0.5, 50)
    normal, _, inliers = dominant_plane(points, tolerance=0.01)
    assert not inliers.any() and torch.equal(normal, torch.zeros(3))
    unchanged, _, count = snap_to_dominant_plane(points, torch.ones(50, 3), 0.01, min_share=0.15)
    assert count == 0 and torch.equal(unchanged, points)
