"""The DTU protocol on a synthetic evaluation folder and synthetic cameras (no DTU download needed)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io
import torch
import trimesh

from sparsecraft.errors import EvaluationError
from sparsecraft.eval.dtu import (
    dtu_scores,
    evaluate_dtu,
    find_dtu_eval_files,
    radius_downsample,
    sample_mesh_dtu,
)
from sparsecraft.eval.dtu_clean import (
    MaskedViews,
    clean_dtu_mesh,
    dilate_masks,
    dtu_projections,
    ellipse_kernel,
    face_components,
    faces_hit_in_masks,
    ray_backend,
)
from sparsecraft.scene.cameras import camera_centres, intrinsics_matrix, look_at

SCAN = 24
RADIUS_MM = 10.0
CENTRE_MM = np.array([5.0, -3.0, 40.0])


def write_eval_folder(root, gt_points, layout="official", obs_mask=None):
    """stl, ObsMask and Plane files for scan 24 in one of the layouts the evaluator accepts."""
    stl_dir, mask_dir = {
        "official": (root / "Points" / "stl", root / "ObsMask"),
        "mvs": (root / "MVS Data" / "Points" / "stl", root / "MVS Data" / "ObsMask"),
        "flat": (root, root),
    }[layout]
    stl_dir.mkdir(parents=True, exist_ok=True)
    mask_dir.mkdir(parents=True, exist_ok=True)
    trimesh.PointCloud(gt_points).export(stl_dir / f"stl{SCAN:03d}_total.ply")
    bounding_box = np.stack([CENTRE_MM - 30.0, CENTRE_MM + 30.0])
    resolution = 5.0
    if obs_mask is None:
        obs_mask = np.ones((13, 13, 13), dtype=np.uint8)  # voxels round((p - BB0) / 5) in 0..12
    scipy.io.savemat(
        mask_dir / f"ObsMask{SCAN}_10.mat",
        {"ObsMask": obs_mask, "BB": bounding_box, "Res": np.array([[resolution]])},
    )
    # Ground plane z = centre_z - radius - 2 (normal up): everything on the sphere is above it.
    plane = np.array([[0.0], [0.0], [1.0], [-(CENTRE_MM[2] - RADIUS_MM - 2.0)]])
    scipy.io.savemat(mask_dir / f"Plane{SCAN}.mat", {"P": plane})
    return root


@pytest.fixture(scope="module")
def gt_mesh():
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=RADIUS_MM)
    mesh.apply_translation(CENTRE_MM)
    return mesh


@pytest.fixture(scope="module")
def gt_points(gt_mesh):
    # A DTU-like 0.2 mm ground-truth cloud, decimated in a different random order than the prediction.
    return radius_downsample(sample_mesh_dtu(gt_mesh.vertices, gt_mesh.faces, 0.2), 0.2, seed=123)


@pytest.fixture(scope="module")
def eval_dir(tmp_path_factory, gt_points):
    return write_eval_folder(tmp_path_factory.mktemp("dtu_eval"), gt_points)


def test_ground_truth_mesh_scores_near_zero(gt_mesh, eval_dir):
    scores = evaluate_dtu(gt_mesh, SCAN, eval_dir)
    assert scores["overall"] <= 0.05
    assert scores["fscore_1"] > 0.99 and scores["fscore_2"] > 0.99
    assert scores["n_points_observed"] == scores["n_points"] > 10_000


def test_offset_mesh_scores_the_offset(gt_mesh, eval_dir):
    offset = trimesh.Trimesh(gt_mesh.vertices + 1.0 * gt_mesh.vertex_normals, gt_mesh.faces, process=False)
    scores = evaluate_dtu((offset.vertices, offset.faces), SCAN, eval_dir)
    for key in ("accuracy", "completeness", "overall"):
        assert scores[key] == pytest.approx(1.0, rel=0.1)
    assert scores["precision_2"] > 0.99 and scores["precision_1"] < 0.7


def test_removing_part_of_the_mesh_raises_completeness_only(gt_mesh, eval_dir):
    full = evaluate_dtu(gt_mesh, SCAN, eval_dir)
    keep = gt_mesh.triangles_center[:, 2] < CENTRE_MM[2] + 0.5 * RADIUS_MM  # cut off the top cap
    partial = evaluate_dtu((gt_mesh.vertices, gt_mesh.faces[keep]), SCAN, eval_dir)
    assert partial["completeness"] > full["completeness"] + 0.3
    assert partial["accuracy"] == pytest.approx(full["accuracy"], abs=0.02)
    assert partial["recall_1"] < 0.9 < full["recall_1"]


def test_observation_mask_and_ground_plane_select_points(gt_mesh, gt_points):
    data = radius_downsample(sample_mesh_dtu(gt_mesh.vertices, gt_mesh.faces, 0.2), 0.2, seed=0)
    low = CENTRE_MM - 30.0
    obs = np.ones((13, 13, 13), dtype=bool)
    junk = CENTRE_MM + np.array([20.0, 20.0, 0.0]) + np.random.default_rng(0).normal(0, 0.5, (2000, 3))
    junk_voxels = np.unique(np.around((junk - low) / 5.0).astype(int), axis=0)
    plane = np.array([0.0, 0.0, 1.0, -(CENTRE_MM[2] - RADIUS_MM - 2.0)])
    base = dtu_scores(data, gt_points, obs, np.stack([low, low + 60]), 5.0, plane)
    with_junk = dtu_scores(np.vstack([data, junk]), gt_points, obs, np.stack([low, low + 60]), 5.0, plane)
    assert with_junk["accuracy"] > base["accuracy"] + 1  # observed junk counts (it is < 20 mm away) ...
    obs[tuple(junk_voxels.T)] = False
    masked = dtu_scores(np.vstack([data, junk]), gt_points, obs, np.stack([low, low + 60]), 5.0, plane)
    assert masked["accuracy"] == pytest.approx(base["accuracy"], abs=1e-12)  # ... unobserved junk does not
    assert masked["n_points_observed"] == base["n_points_observed"]
    # Completeness counts only GT points above the plane: cut the prediction and the plane together.
    upper = data[data[:, 2] > CENTRE_MM[2]]
    below_counted = dtu_scores(upper, gt_points, np.ones_like(obs), np.stack([low, low + 60]), 5.0, plane)
    plane_mid = np.array([0.0, 0.0, 1.0, -CENTRE_MM[2]])
    below_ignored = dtu_scores(upper, gt_points, np.ones_like(obs), np.stack([low, low + 60]), 5.0, plane_mid)
    assert below_counted["completeness"] > 1.0 and below_ignored["completeness"] < 0.05


@pytest.mark.parametrize("layout", ["mvs", "flat"])
def test_other_layouts_are_found(tmp_path, gt_points, layout):
    root = write_eval_folder(tmp_path, gt_points[:100], layout=layout)
    files = find_dtu_eval_files(root, SCAN)
    assert files["stl"].name == "stl024_total.ply" and files["plane"].name == "Plane24.mat"


def test_missing_file_is_named(tmp_path, gt_points):
    root = write_eval_folder(tmp_path, gt_points[:100])
    (root / "ObsMask" / f"Plane{SCAN}.mat").unlink()
    with pytest.raises(EvaluationError, match=f"Plane{SCAN}.mat") as error:
        evaluate_dtu(np.zeros((10, 3)), SCAN, root)
    assert "ObsMask24_10.mat" not in str(error.value)  # only what is missing is named
    with pytest.raises(EvaluationError, match="does not exist"):
        find_dtu_eval_files(tmp_path / "nowhere", SCAN)


def test_dtu_sampling_spacing_and_vertices():
    triangle = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    points = sample_mesh_dtu(triangle, np.array([[0, 1, 2]]), density=0.2)
    assert np.allclose(points[:3], triangle)  # vertices come first
    grid = points[3:]
    # Right isosceles triangle, legs 2: thr = 0.2, 10 x 10 cells, centres with s + t < 1: 45 points.
    assert len(grid) == 45
    assert np.allclose(np.sort(np.unique(np.round(grid[:, 0], 9)))[:2], [0.1, 0.3])
    assert np.all(grid[:, 0] + grid[:, 1] < 2.0)


def test_radius_downsample_equals_the_sequential_greedy_pass():
    rng = np.random.default_rng(2)
    points = rng.random((1500, 3)) * np.array([3.0, 3.0, 0.3])
    radius = 0.15
    kept = radius_downsample(points, radius, seed=7)
    # The official loop, in the same shuffled order.
    shuffled = points[np.random.default_rng(7).permutation(len(points))]
    distances = np.linalg.norm(shuffled[:, None] - shuffled[None], axis=-1)
    keep = np.ones(len(shuffled), dtype=bool)
    for current in range(len(shuffled)):
        if keep[current]:
            keep[distances[current] <= radius] = False
            keep[current] = True
    assert np.array_equal(kept, shuffled[keep])
    assert len(kept) < 0.8 * len(points)


def test_ellipse_kernel_is_a_symmetric_disc():
    kernel = ellipse_kernel(11)
    assert kernel.shape == (11, 11) and kernel[5].all() and kernel[:, 5].all()
    # OpenCV's rule is mirror-symmetric but not transpose-symmetric (single pixels top and bottom only).
    assert np.array_equal(kernel, kernel[::-1]) and np.array_equal(kernel, kernel[:, ::-1])
    rows, cols = np.nonzero(kernel)
    assert np.hypot(rows - 5, cols - 5).max() <= 5.5 and not kernel[0, 0]
    grown = dilate_masks([np.pad(np.ones((1, 1), dtype=np.uint8) * 255, 10)])[0]
    assert np.array_equal(grown[5:16, 5:16], kernel) and grown.sum() == kernel.sum()


# --- cleaning -------------------------------------------------------------------------------------------

IMAGE_SIZE = 200
FOCAL = 300.0


def synthetic_cleaning_scene():
    """Three cameras around a unit-frame sphere, exact silhouette masks, and three distractors."""
    angles = np.radians([-15.0, 0.0, 15.0])
    eyes = torch.tensor(np.stack([3 * np.sin(angles), np.zeros(3), 3 * np.cos(angles)], axis=1))
    world_to_camera = look_at(eyes, torch.zeros(3), torch.tensor([0.0, 1.0, 0.0]))
    intrinsics = intrinsics_matrix(FOCAL, FOCAL, IMAGE_SIZE / 2, IMAGE_SIZE / 2)
    # IDR-style projections of the normalised frame: P = K [R | t] (world_mat @ scale_mat in DTU).
    projections = np.stack([(intrinsics @ w2c[:3]).numpy() for w2c in world_to_camera])

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.5)  # 1280 faces: the object
    side_box = trimesh.creation.box(extents=(0.15, 0.15, 0.15))  # in the images, outside the masks
    side_box.apply_translation([0.75, 0.75, 0.0])
    mean_direction = eyes.mean(dim=0).numpy() / np.linalg.norm(eyes.mean(dim=0).numpy())
    hidden = trimesh.creation.icosphere(subdivisions=3, radius=0.15)  # inside the masks, behind the sphere
    hidden.apply_translation(-0.9 * mean_direction)
    floater = trimesh.creation.icosphere(subdivisions=1, radius=0.05)  # 80 faces, in front: seen but small
    floater.apply_translation(0.7 * mean_direction + np.array([0.2, 0.1, 0.0]))
    parts = [sphere, side_box, hidden, floater]
    mesh = trimesh.util.concatenate(parts)
    part_of_face = np.concatenate([np.full(len(part.faces), k) for k, part in enumerate(parts)])

    # Masks: pixel centres whose ray meets the object sphere (the DTU masks' role).
    rows, cols = np.mgrid[0:IMAGE_SIZE, 0:IMAGE_SIZE]
    masks = []
    for eye, w2c in zip(eyes.numpy(), world_to_camera.numpy()):
        directions_cam = np.stack(
            [
                (cols + 0.5 - IMAGE_SIZE / 2) / FOCAL,
                (rows + 0.5 - IMAGE_SIZE / 2) / FOCAL,
                np.ones_like(cols, dtype=float),
            ],
            axis=-1,
        )
        directions = directions_cam @ w2c[:3, :3]  # rows are camera axes: R^T d
        directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
        closest = -(directions @ eye)
        miss_distance = np.linalg.norm(eye + closest[..., None] * directions, axis=-1)
        masks.append(((miss_distance < 0.5) * 255).astype(np.uint8))
    return mesh, part_of_face, np.stack(masks), projections, world_to_camera


def test_cleaning_keeps_seen_object_faces_and_drops_the_rest():
    mesh, part_of_face, masks, projections, world_to_camera = synthetic_cleaning_scene()
    scale_mat = np.diag([200.0, 200.0, 200.0, 1.0])
    scale_mat[:3, 3] = [10.0, -20.0, 600.0]
    cleaned = clean_dtu_mesh(mesh.vertices, mesh.faces, masks, projections, scale_mat, backend="raster")

    # Preconditions of the scene: the box is outside every dilated mask, the hidden sphere inside all.
    dilated = dilate_masks(masks)
    for part, expect_inside in ((1, False), (2, True)):
        vertices = mesh.vertices[np.unique(mesh.faces[part_of_face == part])]
        for mask, projection in zip(dilated, projections):
            pixel = vertices @ projection[:, :3].T + projection[:, 3]
            col, row = (pixel[:, :2] / pixel[:, 2:]).T.astype(int)
            assert np.all(mask[row.clip(0, 199), col.clip(0, 199)] == expect_inside)

    kept_parts = part_of_face[cleaned.face_index]
    assert set(kept_parts) == {0}  # only the object survives
    assert set(part_of_face[cleaned.raw_face_index]) == {0, 3}  # the floater is dropped by size alone
    assert cleaned.stats["faces_after_vertex_cull"] > cleaned.stats["faces_after_ray_cull"]

    # Kept object faces face some camera (first hits on a convex body always do) ...
    centres = camera_centres(world_to_camera).numpy()
    object_faces = np.nonzero(part_of_face == 0)[0]
    to_cameras = centres[None] - mesh.triangles_center[object_faces][:, None]  # (F, 3 cams, 3)
    facing = np.einsum("fk,fck->fc", mesh.face_normals[object_faces], to_cameras).max(axis=1)
    kept = np.isin(object_faces, cleaned.face_index)
    assert np.all(facing[kept] > 0)
    # ... and nearly all clearly front-facing ones are kept (a few hide behind the floater).
    cosine = facing / np.linalg.norm(to_cameras, axis=-1).min(axis=1)
    assert kept[cosine > 0.3].mean() > 0.97 and kept.sum() < 0.75 * len(object_faces)

    # The result is in millimetres: scale_mat applied to the kept vertices.
    kept_vertices = mesh.vertices[np.unique(mesh.faces[cleaned.face_index])]
    assert np.allclose(cleaned.vertices, kept_vertices * 200.0 + [10.0, -20.0, 600.0])
    assert len(cleaned.faces) == len(cleaned.face_index) and cleaned.faces.max() == len(cleaned.vertices) - 1


def test_embree_and_raster_ray_culls_agree():
    if ray_backend("auto") != "embree":
        pytest.skip("embreex is not installed")
    mesh, _, masks, projections, _ = synthetic_cleaning_scene()
    from sparsecraft.eval.dtu_clean import _cameras_from_projections

    views = MaskedViews(dilate_masks(masks), _cameras_from_projections(projections))
    raster = faces_hit_in_masks(mesh.vertices, mesh.faces, views, backend="raster")
    embree = faces_hit_in_masks(mesh.vertices, mesh.faces, views, backend="embree")
    assert np.mean(raster == embree) > 0.99


def test_projections_from_a_cameras_file_and_missing_keys():
    cameras = {"world_mat_3": np.eye(4) * 2, "scale_mat_3": np.diag([5.0, 5.0, 5.0, 1.0])}
    projections, scale = dtu_projections(cameras, [3])
    assert projections.shape == (1, 3, 4) and np.allclose(projections[0, :3, :3], np.eye(3) * 10)
    assert np.allclose(scale, cameras["scale_mat_3"])
    with pytest.raises(EvaluationError, match="world_mat_4"):
        dtu_projections(cameras, [4])


def test_face_components_follow_shared_edges():
    a = trimesh.creation.icosphere(subdivisions=1)
    b = trimesh.creation.box()
    b.apply_translation([5, 0, 0])
    mesh = trimesh.util.concatenate([a, b])
    labels = face_components(mesh.faces)
    assert len(np.unique(labels)) == 2 and np.bincount(labels).tolist() in ([80, 12], [12, 80])


def test_run_scores_a_mesh_with_the_dtu_protocol(tmp_path):
    """The run's DTU step: cleaning with the training masks in the scene frame, millimetres through the
    scene's similarity, the scan number from the folder name, the cleaned mesh written."""
    from types import SimpleNamespace

    from sparsecraft.errors import ConfigError
    from sparsecraft.export.mesh import Mesh
    from sparsecraft.run import dtu_metrics
    from sparsecraft.scene.dtu import scan_number
    from sparsecraft.scene.scene import Scene
    from sparsecraft.scene.synthetic import world_extrinsics

    mesh, part_of_face, masks, _, scene_to_camera = synthetic_cleaning_scene()
    sphere_faces = mesh.faces[part_of_face == 0]
    used = np.unique(sphere_faces)
    remap = np.full(len(mesh.vertices), -1)
    remap[used] = np.arange(len(used))
    sphere = Mesh(mesh.vertices[used].astype(np.float32), remap[sphere_faces])
    scale = 10.0  # mm per scene unit: the object sphere has a 5 mm radius around CENTRE_MM
    scene_to_world = torch.eye(4, dtype=torch.float64)
    scene_to_world[:3, :3] *= scale
    scene_to_world[:3, 3] = torch.tensor(CENTRE_MM)
    scene = Scene(
        images=torch.zeros(3, IMAGE_SIZE, IMAGE_SIZE, 3),
        intrinsics=intrinsics_matrix(FOCAL, FOCAL, IMAGE_SIZE / 2, IMAGE_SIZE / 2).expand(3, 3, 3).clone(),
        world_to_camera=world_extrinsics(scene_to_camera, scene_to_world),
        scene_to_world=scene_to_world,
        names=["a", "b", "c"],
        masks=torch.from_numpy(masks > 0),
    )
    assert torch.allclose(scene.scene_to_camera, scene_to_camera, atol=1e-9)
    gt_mm = sample_mesh_dtu(sphere.vertices * scale + CENTRE_MM, sphere.faces, 0.2)
    eval_folder = write_eval_folder(tmp_path / "eval", radius_downsample(gt_mm, 0.2, seed=5))
    datamodule = SimpleNamespace(train_scene=scene, scan=None, root=str(tmp_path / f"scan{SCAN}"))

    metrics = dtu_metrics(sphere, datamodule, str(eval_folder), tmp_path / "run", "raster")
    assert metrics["dtu/scan"] == SCAN
    # The seen half is kept: it lies on the GT, while the unseen back half is missing from the prediction.
    assert metrics["dtu/accuracy"] < 0.05
    assert metrics["dtu/completeness"] > 10 * metrics["dtu/accuracy"]
    assert 0 < metrics["dtu/clean_faces_out"] < len(sphere.faces)
    cleaned = trimesh.load(tmp_path / "run" / "mesh" / "mesh_dtu_clean.ply", process=False)
    assert len(cleaned.faces) == metrics["dtu/clean_faces_out"]
    assert np.linalg.norm(cleaned.vertices - CENTRE_MM, axis=1).max() < scale * 0.5 * 1.01

    # One rule for the scan number, here and in the report tables.
    assert scan_number(37, "/data/anything") == 37
    assert scan_number("scan40", None) == 40 and scan_number("40", None) == 40
    assert scan_number(None, "/data/dtu/scan24") == 24 and scan_number(None, "/data/dtu_scan24") == 24
    assert scan_number(None, "/data/scan9_set/scan24") == 24 and scan_number(None, "/data/dtu_bunny") is None
    unnamed = SimpleNamespace(train_scene=scene, scan=None, root=str(tmp_path / "dtu_bunny"))
    with pytest.raises(ConfigError, match="data.scan"):
        dtu_metrics(sphere, unnamed, str(eval_folder), tmp_path / "run", "raster")
