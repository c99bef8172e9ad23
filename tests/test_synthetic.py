"""Built-in synthetic scenes: exact ground truth must agree with itself, with the SDF and with the cameras."""

from __future__ import annotations

import time

import pytest
import torch
import torch.nn.functional as F

from sparsecraft.errors import SceneError, ViewSelectionError
from sparsecraft.scene import synthetic as syn
from sparsecraft.scene.cameras import apply_transform, camera_centres, invert_rigid, pixel_grid, project

WIDTH, HEIGHT = 160, 120
VIEWS = [23, 24, 33]


pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.fixture(scope="module", params=syn.synthetic_scene_names())
def scene(request):
    return syn.make_synthetic_scene(request.param, width=WIDTH, height=HEIGHT, views=VIEWS)


def back_project(scene, view: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Scene-frame points (M, 3) float64 of view ``view``'s GT depth and their pixel indices (M,)."""
    depth = scene.ground_truth.depth[view].double().reshape(-1)
    valid = (depth > 0).nonzero()[:, 0]
    pixels = pixel_grid(scene.height, scene.width, dtype=torch.float64).reshape(-1, 2)[valid]
    k = scene.intrinsics[view]
    camera = (
        torch.stack(
            [
                (pixels[:, 0] - k[0, 2]) / k[0, 0],
                (pixels[:, 1] - k[1, 2]) / k[1, 1],
                torch.ones(len(valid), dtype=k.dtype),
            ],
            dim=-1,
        )
        * depth[valid, None]
    )
    return apply_transform(invert_rigid(scene.scene_to_camera[view]), camera), valid


def bilinear(image: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
    """Bilinear samples (P,) of image (H, W) at continuous pixels (P, 2) (centres at +0.5)."""
    h, w = image.shape
    grid = torch.stack([pixels[:, 0] / w * 2 - 1, pixels[:, 1] / h * 2 - 1], dim=-1).view(1, -1, 1, 2)
    return F.grid_sample(image[None, None].double(), grid.double(), align_corners=False).view(-1)


def test_depth_reprojects_consistently_between_views(scene):
    gt = scene.ground_truth
    for source, target in [(0, 1), (0, 2), (2, 1)]:
        points, _ = back_project(scene, source)
        pixels, depth = project(
            points, scene.intrinsics[target : target + 1], scene.scene_to_camera[target : target + 1]
        )
        pixels, depth = pixels[0], depth[0]
        # Keep pixels whose four bilinear neighbours all see a surface at similar depth (no boundary).
        target_depth = gt.depth[target].double()
        corners = torch.floor(pixels - 0.5).long()
        inside = (
            (corners[:, 0] >= 0)
            & (corners[:, 1] >= 0)
            & (corners[:, 0] < WIDTH - 1)
            & (corners[:, 1] < HEIGHT - 1)
        )
        corners, pixels, depth = corners[inside], pixels[inside], depth[inside]
        neighbours = torch.stack(
            [target_depth[corners[:, 1] + dy, corners[:, 0] + dx] for dy in (0, 1) for dx in (0, 1)], dim=-1
        )
        smooth = (neighbours.min(dim=-1).values > 0) & (
            neighbours.max(-1).values - neighbours.min(-1).values < 0.03
        )
        sampled = bilinear(gt.depth[target], pixels[smooth])
        error = (sampled - depth[smooth]).abs()
        visible = error < 0.05  # the rest is occluded in the target view
        assert smooth.sum() > 0.3 * len(points)
        assert visible.float().mean() > 0.6
        assert error[visible].median() < 0.005 * 1.0  # 0.5% of the scene radius
        assert error[visible].median() < 5e-4  # in fact close to exact


def test_masks_agree_with_depth_normals_and_albedo(scene):
    gt = scene.ground_truth
    assert scene.masks.dtype == torch.bool and scene.images.dtype == torch.float32
    assert torch.equal(scene.masks, gt.depth > 0)
    assert torch.equal(scene.masks, gt.normals.norm(dim=-1) > 0)
    assert torch.equal(scene.masks, gt.albedo.abs().sum(-1) > 0)
    assert 0.2 < scene.masks.float().mean() < 0.9  # object and ground fill part of each image
    assert scene.images.min() >= 0 and scene.images.max() <= 1
    # Depth lies between the camera distance minus and plus the bounding radius.
    radius = syn.scene_bounding_radius(scene.metadata["synthetic"])
    hit_depth = gt.depth[scene.masks]
    assert hit_depth.min() > syn.CAMERA_DISTANCE - radius and hit_depth.max() < syn.CAMERA_DISTANCE + radius


def test_hit_points_lie_on_the_zero_set(scene):
    for view in range(scene.num_views):
        points, _ = back_project(scene, view)
        assert scene.ground_truth.sdf(points).abs().max() < 5e-4


def test_normals_are_unit_and_match_finite_difference_gradient(scene):
    gt = scene.ground_truth
    points, valid = back_project(scene, 1)
    normals = gt.normals[1].reshape(-1, 3)[valid].double()
    assert torch.allclose(normals.norm(dim=-1), torch.ones(len(valid), dtype=torch.float64), atol=1e-5)
    step = 1e-6
    offsets = torch.eye(3, dtype=torch.float64) * step
    gradient = torch.stack(
        [(gt.sdf(points + offsets[i]) - gt.sdf(points - offsets[i])) / (2 * step) for i in range(3)], dim=-1
    )
    cosine = (F.normalize(gradient, dim=-1) * normals).sum(-1).clamp(-1, 1)
    angle = torch.rad2deg(torch.acos(cosine))
    assert angle.median() < 0.05 and torch.quantile(angle.float(), 0.99) < 0.2
    assert (angle > 1.0).float().mean() < 0.005  # only points on creases where two parts meet


def test_albedo_is_the_model_albedo_at_hit_points(scene):
    points, valid = back_project(scene, 0)
    model = syn.synthetic_model(scene.metadata["synthetic"], scene.metadata["seed"])
    expected = model.albedo(points.float())
    assert torch.allclose(scene.ground_truth.albedo[0].reshape(-1, 3)[valid], expected, atol=2e-3)


def test_world_frame_is_consistent_with_scene_frame(scene):
    layout = syn.camera_layout(width=WIDTH, height=HEIGHT, views=VIEWS)
    assert torch.allclose(scene.scene_to_camera, layout.scene_to_camera, atol=1e-9)
    assert scene.scene_scale == pytest.approx(syn.WORLD_SCALE)
    assert scene.scene_to_world[:3, 3].abs().max() > 1.0  # a real translation, not the identity
    # Projecting a point in the world frame with the world extrinsics gives the same pixel, with the depth
    # scaled by the similarity's scale.
    points, _ = back_project(scene, 0)
    points = points[::50]
    pix_scene, depth_scene = project(points, scene.intrinsics, scene.scene_to_camera)
    pix_world, depth_world = project(scene.to_world(points), scene.intrinsics, scene.world_to_camera)
    assert torch.allclose(pix_scene, pix_world, atol=1e-6)
    assert torch.allclose(depth_world, depth_scene * syn.WORLD_SCALE, rtol=1e-9)
    assert torch.allclose(scene.camera_centres_scene.norm(dim=-1), torch.full((3,), 2.8, dtype=torch.float64))
    assert torch.allclose(scene.to_scene(camera_centres(scene.world_to_camera)), scene.camera_centres_scene)
    assert scene.names == [f"{v:06d}.png" for v in VIEWS] and scene.view_ids.tolist() == VIEWS


def test_camera_layout_is_dtu_like():
    layout = syn.camera_layout(width=400, height=300)
    assert layout.view_ids.tolist() == list(range(49))
    centres = layout.centres
    assert torch.allclose(centres.norm(dim=-1), torch.full((49,), syn.CAMERA_DISTANCE, dtype=torch.float64))
    assert torch.allclose(camera_centres(layout.scene_to_camera), centres, atol=1e-9)
    elevation = torch.rad2deg(torch.asin(centres[:, 2] / centres.norm(dim=-1)))
    azimuth = torch.rad2deg(torch.atan2(centres[:, 0], -centres[:, 1]))
    assert elevation.min() > 5 and elevation.max() < 60
    assert azimuth.abs().max() <= 60 and azimuth.min() < -45 and azimuth.max() > 45
    # Every camera looks at the origin, and the scene's up axis points up in every image.
    pix, depth = project(
        torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.3]], dtype=torch.float64),
        layout.intrinsics,
        layout.scene_to_camera,
    )
    assert torch.allclose(
        pix[:, 0], torch.tensor([200.0, 150.0], dtype=torch.float64).expand(49, 2), atol=1e-9
    )
    assert (pix[:, 1, 1] < pix[:, 0, 1] - 10).all() and (depth > 0).all()
    focal = layout.intrinsics[:, 0, 0] / 400
    assert ((focal >= 1.2) & (focal <= 1.4)).all()
    # Consecutive ids are neighbours (serpentine rows); 23, 24 and 33 form a close frontal triplet.
    steps = (centres[1:] - centres[:-1]).norm(dim=-1)
    assert steps.max() < 0.6
    assert (centres[[23, 24, 33]] - centres[[24, 33, 23]]).norm(dim=-1).max() < 0.65


def test_view_selection_is_spread_deterministic_and_validated():
    three, six = syn.spread_view_ids(3), syn.spread_view_ids(6)
    assert three == syn.spread_view_ids(3) and len(set(six)) == 6 and set(three) <= set(six)
    assert syn.spread_view_ids(49) == list(range(49))
    directions = F.normalize(syn.layout_camera_centres(), dim=-1)

    # Farthest-point sampling: the 9 chosen views are better spread than 9 consecutive ones.
    def min_gap(ids):
        d = directions[ids]
        gaps = 1 - d @ d.T + 2 * torch.eye(len(ids), dtype=d.dtype)
        return gaps.min()

    assert min_gap(syn.spread_view_ids(9)) > 3 * min_gap(list(range(20, 29)))
    for bad in (0, 50):
        with pytest.raises(ViewSelectionError):
            syn.spread_view_ids(bad)
    with pytest.raises(ViewSelectionError):
        syn.camera_layout(views=[3, 49])
    with pytest.raises(ViewSelectionError):
        syn.camera_layout(views=[3, 3])


def test_unknown_scene_name_raises_scene_error_listing_names():
    with pytest.raises(SceneError) as info:
        syn.make_synthetic_scene("teapot", num_views=3, width=16, height=12)
    for name in syn.synthetic_scene_names():
        assert name in str(info.value)


def test_same_seed_gives_identical_images_and_seed_changes_texture_only():
    first = syn.make_synthetic_scene("primitives", views=[24], width=80, height=60, seed=3)
    again = syn.make_synthetic_scene("primitives", views=[24], width=80, height=60, seed=3)
    other = syn.make_synthetic_scene("primitives", views=[24], width=80, height=60, seed=4)
    assert torch.equal(first.images, again.images) and torch.equal(
        first.ground_truth.depth, again.ground_truth.depth
    )
    assert not torch.equal(first.images, other.images)
    assert torch.equal(first.ground_truth.depth, other.ground_truth.depth)


def test_cache_round_trip_is_identical_and_faster(tmp_path):
    kwargs = dict(name="glossy", views=[24, 33], width=WIDTH, height=HEIGHT, seed=0, cache_dir=tmp_path)
    start = time.perf_counter()
    rendered = syn.make_synthetic_scene(**kwargs)
    render_time = time.perf_counter() - start
    files = sorted(tmp_path.glob("*.npz"))
    assert len(files) == 2  # renders and mesh
    start = time.perf_counter()
    loaded = syn.make_synthetic_scene(**kwargs)
    load_time = time.perf_counter() - start
    assert load_time < render_time
    assert torch.equal(rendered.images, loaded.images) and torch.equal(rendered.masks, loaded.masks)
    for key in ("depth", "normals", "albedo", "mesh_vertices", "mesh_faces"):
        assert torch.equal(getattr(rendered.ground_truth, key), getattr(loaded.ground_truth, key))
    assert torch.equal(rendered.world_to_camera, loaded.world_to_camera)
    # A different key (another size) is a different file; a corrupt file is re-rendered, not fatal.
    syn.make_synthetic_scene(**{**kwargs, "width": 80, "height": 60})
    assert len(list(tmp_path.glob("*.npz"))) == 3
    render_file = next(f for f in files if "mesh" not in f.name)
    render_file.write_bytes(b"not an npz")
    assert torch.equal(syn.make_synthetic_scene(**kwargs).images, rendered.images)
    assert not list(tmp_path.glob("*.tmp"))


@pytest.mark.parametrize("name", syn.synthetic_scene_names())
def test_mesh_lies_on_zero_set_with_outward_faces(name):
    vertices, faces = syn.ground_truth_mesh(name)
    model = syn.synthetic_model(name)
    assert vertices.dtype == torch.float32 and faces.dtype == torch.int64 and len(faces) > 10000
    extent = max(hi - lo for lo, hi in zip(model.bounds_min, model.bounds_max))
    spacing = extent / 192
    distance = model.sdf(vertices.double()).abs()
    assert distance.max() < 0.5 * spacing
    assert torch.quantile(distance.float(), 0.99) < 0.05 * spacing  # sharper only at creases
    radius = syn.scene_bounding_radius(name)
    assert radius - 0.03 < vertices.norm(dim=-1).max() <= radius
    # Faces wind counter-clockwise seen from outside: face normals follow the SDF gradient.
    tri = vertices[faces].double()
    face_normals = F.normalize(torch.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=-1), dim=-1)
    gradient = syn.sdf_normals(model.sdf, tri.mean(dim=1))
    assert ((face_normals * gradient).sum(-1) > 0.5).float().mean() > 0.99


@pytest.mark.parametrize("name", syn.synthetic_scene_names())
def test_bounds_contain_every_surface(name):
    # The tracer and the mesh only look inside the bounds: the SDF must be positive on the bounds' faces.
    model = syn.synthetic_model(name)
    lo, hi = torch.tensor(model.bounds_min), torch.tensor(model.bounds_max)
    u = torch.linspace(0, 1, 60)
    a, b = torch.meshgrid(u, u, indexing="ij")
    faces = []
    for axis in range(3):
        others = [i for i in range(3) if i != axis]
        for value in (lo[axis], hi[axis]):
            points = torch.empty(a.numel(), 3)
            points[:, axis] = value
            points[:, others[0]] = lo[others[0]] + a.reshape(-1) * (hi - lo)[others[0]]
            points[:, others[1]] = lo[others[1]] + b.reshape(-1) * (hi - lo)[others[1]]
            faces.append(points)
    assert model.sdf(torch.cat(faces)).min() > 0.01


def test_polyline_tube_matches_brute_force():
    tube = syn.synthetic_model("glossy").parts[1].shape
    generator = torch.Generator().manual_seed(0)
    points = (torch.rand(4000, 3, generator=generator) * 2 - 1) * torch.tensor([1.2, 1.2, 0.8])
    a = torch.tensor(tube.vertices)
    ba = torch.roll(a, -1, 0) - a
    pa = points[:, None] - a
    h = ((pa * ba).sum(-1) / (ba * ba).sum(-1)).clamp(0, 1)
    brute = (pa - h[..., None] * ba).norm(dim=-1).min(dim=-1).values - tube.radius
    assert torch.allclose(tube.sdf(points), brute, atol=1e-6)


def test_views_traced_together_equal_each_view_traced_alone():
    # One sphere trace over several views' rays must not mix them: every image, and its depth along its
    # own camera's axis, as when the view is rendered on its own.
    model = syn.synthetic_model("primitives", 0)
    layout = syn.camera_layout(3, 40, 30, VIEWS)
    together = syn.render_views(model, layout.intrinsics, layout.scene_to_camera, 30, 40)
    for index in range(3):
        alone = syn.render_view(model, layout.intrinsics[index], layout.scene_to_camera[index], 30, 40)
        assert alone["mask"].any()
        for key, image in alone.items():
            assert torch.equal(together[key][index], image), key
