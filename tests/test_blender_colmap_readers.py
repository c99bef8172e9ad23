"""Blender / instant-ngp and COLMAP readers: write-read round trips, normalisation rules, undistortion."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from sparsecraft.errors import CameraError, SceneError
from sparsecraft.scene.blender import load_blender, write_blender
from sparsecraft.scene.cameras import (
    camera_centres,
    image_rays,
    look_at,
    project,
    similarity_matrix,
)
from sparsecraft.scene.colmap import load_colmap, optical_axes_centre, write_colmap
from sparsecraft.scene.io import (
    atomic_write_text,
    distort_normalised,
    read_image,
    read_mask,
    undistort_image,
    write_image_atomic,
)
from sparsecraft.scene.scene import Scene
from sparsecraft.scene.visual_hull import (
    carve_visual_hull,
    first_occupied_points,
    mask_iou,
    render_hull_masks,
    voxel_centres,
)

HEIGHT, WIDTH = 48, 64
WORLD_SCALE = 2.7
WORLD_CENTRE = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)


def _rotation(axis, degrees) -> torch.Tensor:
    axis = torch.nn.functional.normalize(torch.tensor(axis, dtype=torch.float64), dim=0)
    angle = math.radians(degrees)
    cross = torch.tensor([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return torch.eye(3, dtype=torch.float64) + math.sin(angle) * cross + (1 - math.cos(angle)) * cross @ cross


WORLD_ROTATION = _rotation((0.3, -0.5, 0.8), 40.0)


ANGLES = torch.linspace(0, 2 * math.pi, 6, dtype=torch.float64)[:5]
RADII = torch.tensor([2.4, 2.5, 2.6, 2.7, 2.8], dtype=torch.float64)
HEIGHTS = torch.tensor([0.3, -0.2, 0.8, 0.1, -0.5], dtype=torch.float64)
EYES = torch.stack([RADII * torch.cos(ANGLES), RADII * torch.sin(ANGLES), HEIGHTS], dim=-1)
DISTANCES = EYES.norm(dim=-1)  # camera distances to the scene origin


def synthetic_scene(with_masks: bool = True) -> Scene:
    """5 cameras looking at the scene origin from 2.4-2.9 units, in a world frame x_w = s Q x_s + c."""
    eyes = EYES
    scene_to_camera = look_at(eyes, torch.zeros(3), torch.tensor([0.0, 0.0, 1.0]))
    scene_to_world = similarity_matrix(WORLD_SCALE, WORLD_ROTATION, WORLD_CENTRE)
    # W2C @ S2W = s [R_e | t_e]  =>  R = R_e Q^T, t = s t_e - R c.
    world_to_camera = scene_to_camera.clone()
    world_to_camera[:, :3, :3] = scene_to_camera[:, :3, :3] @ WORLD_ROTATION.T
    world_to_camera[:, :3, 3] = WORLD_SCALE * scene_to_camera[:, :3, 3] - (
        world_to_camera[:, :3, :3] @ WORLD_CENTRE
    )
    intrinsics = torch.zeros(5, 3, 3, dtype=torch.float64)
    for i in range(5):
        intrinsics[i] = torch.tensor(
            [[60.0 + 5 * i, 0.0, 32.0 + 0.5 * i], [0.0, 58.0 + 3 * i, 24.0 - 0.3 * i], [0.0, 0.0, 1.0]]
        )
    generator = torch.Generator().manual_seed(0)
    rows = torch.linspace(0, 1, HEIGHT)[:, None, None]
    cols = torch.linspace(0, 1, WIDTH)[None, :, None]
    images = []
    for i in range(5):
        base = torch.cat([rows.expand(HEIGHT, WIDTH, 1), cols.expand(HEIGHT, WIDTH, 1)], dim=-1)
        blue = torch.rand(HEIGHT, WIDTH, 1, generator=generator) * (0.2 + 0.15 * i)
        images.append(torch.cat([base * (1 - 0.1 * i), blue], dim=-1))
    yy, xx = torch.meshgrid(torch.arange(HEIGHT), torch.arange(WIDTH), indexing="ij")
    masks = torch.stack([(xx - 30 - 2 * i) ** 2 + (yy - 22) ** 2 < (12 + i) ** 2 for i in range(5)])
    return Scene(
        images=torch.stack(images).float(),
        masks=masks if with_masks else None,
        intrinsics=intrinsics,
        world_to_camera=world_to_camera,
        scene_to_world=scene_to_world,
        names=[f"view_{i:02d}.png" for i in range(5)],
        name="synthetic",
    )


def test_synthetic_scene_construction():
    scene = synthetic_scene()
    expected = look_at(scene.camera_centres_scene, torch.zeros(3), torch.tensor([0.0, 0.0, 1.0]))
    torch.testing.assert_close(scene.scene_to_camera, expected, atol=1e-9, rtol=0)
    torch.testing.assert_close(
        scene.camera_centres_scene.norm(dim=-1),
        DISTANCES,
        atol=1e-6,
        rtol=0,
    )


def assert_same_cameras_and_images(loaded: Scene, original: Scene):
    assert loaded.names == original.names
    torch.testing.assert_close(loaded.intrinsics, original.intrinsics, atol=1e-5, rtol=0)
    torch.testing.assert_close(loaded.world_to_camera, original.world_to_camera, atol=1e-5, rtol=0)
    assert float((loaded.images - original.images).abs().max()) <= 0.5 / 255 + 1e-6


# ----------------------------------------------------------------------------------------- blender
def test_blender_round_trip(tmp_path):
    original = synthetic_scene()
    json_path = write_blender(original, tmp_path)
    assert json_path.name == "transforms_train.json"
    loaded = load_blender(tmp_path)
    assert_same_cameras_and_images(loaded, original)
    assert torch.equal(loaded.masks, original.masks)  # alpha channel -> mask
    torch.testing.assert_close(loaded.scene_to_world, original.scene_to_world, atol=1e-9, rtol=0)
    torch.testing.assert_close(loaded.scene_to_camera, original.scene_to_camera, atol=1e-5, rtol=0)


def test_blender_lookat_normalisation_is_a_closed_form(tmp_path):
    original = synthetic_scene(with_masks=False)
    write_blender(original, tmp_path)
    loaded = load_blender(tmp_path, normalisation="lookat")
    assert loaded.masks is None
    # All optical axes pass through the world image of the scene origin.
    torch.testing.assert_close(loaded.scene_to_world[:3, 3], WORLD_CENTRE, atol=1e-6, rtol=0)
    distances = loaded.camera_centres_scene.norm(dim=-1)
    assert float(distances.mean()) == pytest.approx(3.0, abs=1e-6)
    # Distances keep their ratios (a similarity), scaled to mean 3.
    expected = DISTANCES * 3.0 / DISTANCES.mean()
    torch.testing.assert_close(distances, expected, atol=1e-6, rtol=0)
    with_radius = load_blender(tmp_path, normalisation="lookat", object_radius=0.5)
    assert with_radius.scene_scale == pytest.approx(0.5)
    cameras_rule = load_blender(tmp_path, normalisation="cameras")
    centres = camera_centres(original.world_to_camera)
    torch.testing.assert_close(cameras_rule.scene_to_world[:3, 3], centres.mean(dim=0), atol=1e-6, rtol=0)


def _opengl_camera_to_world(eye: torch.Tensor) -> torch.Tensor:
    """Blender's convention written out by hand: columns right, up, backward (away from the target at
    the origin), position; world +z is up."""
    backward = torch.nn.functional.normalize(eye, dim=0)
    right = torch.nn.functional.normalize(
        torch.linalg.cross(torch.tensor([0.0, 0.0, 1.0], dtype=eye.dtype), backward), dim=0
    )
    up = torch.linalg.cross(backward, right)
    matrix = torch.eye(4, dtype=eye.dtype)
    matrix[:3, 0], matrix[:3, 1], matrix[:3, 2], matrix[:3, 3] = right, up, backward, eye
    return matrix


def test_blender_nerf_synthetic_keys(tmp_path):
    """camera_angle_x only, file paths with extensions, RGB images, OpenGL poses written by hand."""
    angle = 0.69
    frames = []
    eyes = torch.tensor([[4.0, 0.0, 1.0], [0.0, 4.0, 1.5], [-4.0, 0.5, 0.5]], dtype=torch.float64)
    for i in range(3):
        image = np.full((HEIGHT, WIDTH, 3), 0.1 * (i + 1), dtype=np.float32)
        write_image_atomic(tmp_path / "train" / f"r_{i}.png", image)
        frames.append(
            {"file_path": f"./train/r_{i}.png", "transform_matrix": _opengl_camera_to_world(eyes[i]).tolist()}
        )
    frames[2]["camera_angle_x"] = 0.5  # per-frame override
    (tmp_path / "transforms_train.json").write_text(json.dumps({"camera_angle_x": angle, "frames": frames}))
    scene = load_blender(tmp_path)
    focal = 0.5 * WIDTH / math.tan(0.5 * angle)
    torch.testing.assert_close(
        scene.intrinsics[0],
        torch.tensor([[focal, 0, WIDTH / 2], [0, focal, HEIGHT / 2], [0, 0, 1]], dtype=torch.float64),
    )
    assert float(scene.intrinsics[2, 0, 0]) == pytest.approx(0.5 * WIDTH / math.tan(0.25))
    torch.testing.assert_close(camera_centres(scene.world_to_camera), eyes, atol=1e-9, rtol=0)
    # OpenCV semantics: the origin (looked at) projects onto the principal point in front of the camera,
    # a point above it (world +z) appears higher (smaller y), a point to the camera's right at larger x.
    for i in range(3):
        right = _opengl_camera_to_world(eyes[i])[:3, 0]
        targets = torch.stack(
            [torch.zeros(3, dtype=torch.float64), torch.tensor([0.0, 0.0, 0.3]), 0.3 * right]
        )
        pixels, depth = project(targets, scene.intrinsics[i : i + 1], scene.world_to_camera[i : i + 1])
        torch.testing.assert_close(pixels[0, 0], scene.intrinsics[i, :2, 2], atol=1e-9, rtol=0)
        assert bool((depth > 0).all())
        assert float(pixels[0, 1, 1]) < float(pixels[0, 0, 1]) - 1.0
        assert float(pixels[0, 2, 0]) > float(pixels[0, 0, 0]) + 1.0
    assert scene.masks is None and scene.names == ["r_0.png", "r_1.png", "r_2.png"]
    # The three cameras look at the origin: the look-at rule finds it, mean distance 3.
    torch.testing.assert_close(
        scene.scene_to_world[:3, 3], torch.zeros(3, dtype=torch.float64), atol=1e-9, rtol=0
    )
    assert float(scene.camera_centres_scene.norm(dim=-1).mean()) == pytest.approx(3.0)
    # A transforms.json (instant-ngp) is the fallback for any split.
    (tmp_path / "transforms_train.json").rename(tmp_path / "transforms.json")
    assert load_blender(tmp_path, split="val").num_views == 3


def test_blender_errors(tmp_path):
    with pytest.raises(SceneError, match="transforms_train.json"):
        load_blender(tmp_path)
    write_blender(synthetic_scene(), tmp_path)
    meta = json.loads((tmp_path / "transforms_train.json").read_text())
    broken = json.loads(json.dumps(meta))
    broken["frames"][3]["transform_matrix"][0][0] = 5.0
    (tmp_path / "transforms_bad.json").write_text(json.dumps(broken))
    with pytest.raises(CameraError, match="frame 3"):
        load_blender(tmp_path, transforms_file="transforms_bad.json")
    missing = json.loads(json.dumps(meta))
    missing["frames"][1]["file_path"] = "./train/absent"
    (tmp_path / "transforms_missing.json").write_text(json.dumps(missing))
    with pytest.raises(SceneError, match="absent"):
        load_blender(tmp_path, transforms_file="transforms_missing.json")
    (tmp_path / "train" / "view_02.png").write_bytes(b"garbage")
    with pytest.raises(SceneError, match="view_02.png"):
        load_blender(tmp_path)


# ------------------------------------------------------------------------------------------ colmap
@pytest.mark.parametrize("binary", [True, False])
def test_colmap_round_trip(tmp_path, binary):
    original = synthetic_scene()
    model_dir = write_colmap(original, tmp_path, binary=binary)
    suffix = ".bin" if binary else ".txt"
    assert (model_dir / f"cameras{suffix}").is_file() and (model_dir / f"images{suffix}").is_file()
    loaded = load_colmap(tmp_path, masks_dir="masks")
    assert_same_cameras_and_images(loaded, original)
    assert torch.equal(loaded.masks, original.masks)
    # Rule "cameras": centre = mean camera centre, farthest camera at distance 3.
    centres = camera_centres(original.world_to_camera)
    torch.testing.assert_close(loaded.scene_to_world[:3, 3], centres.mean(dim=0), atol=1e-6, rtol=0)
    assert float(loaded.camera_centres_scene.norm(dim=-1).max()) == pytest.approx(3.0, abs=1e-6)
    torch.testing.assert_close(
        loaded.scene_to_world[:3, :3], loaded.scene_scale * torch.eye(3, dtype=torch.float64)
    )


def test_colmap_model_in_sparse_0_and_lookat_rule(tmp_path):
    original = synthetic_scene(with_masks=False)
    write_colmap(original, tmp_path, sparse_dir="sparse/0")
    loaded = load_colmap(tmp_path, normalisation="lookat")
    assert_same_cameras_and_images(loaded, original)
    assert loaded.masks is None
    torch.testing.assert_close(loaded.scene_to_world[:3, 3], WORLD_CENTRE, atol=1e-6, rtol=0)
    assert float(loaded.camera_centres_scene.norm(dim=-1).mean()) == pytest.approx(3.0, abs=1e-6)
    # Camera poses relative to the object survive renormalisation up to the known similarity:
    # the loaded scene frame is the original one rotated by Q and scaled to a mean distance of 3.
    expected_centres = original.camera_centres_scene @ WORLD_ROTATION.T * (3.0 / DISTANCES.mean())
    torch.testing.assert_close(loaded.camera_centres_scene, expected_centres, atol=1e-5, rtol=0)


def test_colmap_points_rule(tmp_path):
    generator = torch.Generator().manual_seed(3)
    directions = torch.nn.functional.normalize(
        torch.randn(400, 3, generator=generator, dtype=torch.float64), dim=1
    )
    radii = torch.rand(400, 1, generator=generator, dtype=torch.float64) ** (1 / 3)
    world_points = WORLD_CENTRE + WORLD_SCALE * radii * directions
    outliers = WORLD_CENTRE + 50.0 * torch.randn(8, 3, generator=generator, dtype=torch.float64)
    points = torch.cat([world_points, outliers])
    write_colmap(synthetic_scene(with_masks=False), tmp_path, points=points, colours=torch.rand(408, 3))
    loaded = load_colmap(tmp_path, normalisation="points")
    assert loaded.metadata["points3D"].shape == (408, 3)
    scene_points = loaded.to_scene(points)
    inside = float((scene_points.norm(dim=-1) <= 0.9 + 1e-9).double().mean())
    assert 0.95 <= inside <= 0.96
    # The robust centre ignores the far outliers: it stays near the ball's centre.
    assert float((loaded.scene_to_world[:3, 3] - WORLD_CENTRE).norm()) < 0.2 * WORLD_SCALE


def test_colmap_errors(tmp_path):
    with pytest.raises(SceneError, match="sparse"):
        load_colmap(tmp_path)
    write_colmap(synthetic_scene(), tmp_path)
    with pytest.raises(SceneError, match="unknown normalisation"):
        load_colmap(tmp_path, normalisation="median")
    with pytest.raises(SceneError, match="masks_missing"):
        load_colmap(tmp_path, masks_dir="masks_missing")
    (tmp_path / "images" / "view_01.png").unlink()
    with pytest.raises(SceneError, match="view_01.png"):
        load_colmap(tmp_path)


def test_colmap_unsupported_model_is_named(tmp_path):
    import pycolmap

    write_colmap(synthetic_scene(with_masks=False), tmp_path)
    reconstruction = pycolmap.Reconstruction(str(tmp_path / "sparse"))
    camera = reconstruction.cameras[2]
    fisheye = pycolmap.Camera(
        camera_id=2,
        model="OPENCV_FISHEYE",
        width=WIDTH,
        height=HEIGHT,
        params=list(camera.params) + [0.0, 0.0, 0.0, 0.0],
    )
    reconstruction.cameras[2] = fisheye
    reconstruction.write_binary(str(tmp_path / "sparse"))
    with pytest.raises(SceneError, match="OPENCV_FISHEYE"):
        load_colmap(tmp_path)


def test_optical_axes_centre_rejects_parallel_cameras():
    eyes = torch.tensor([[0.0, 0.0, -3.0], [1.0, 0.0, -3.0], [0.0, 1.0, -3.0]], dtype=torch.float64)
    world_to_camera = look_at(
        eyes, eyes + torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), torch.tensor([0.0, -1.0, 0.0])
    )
    with pytest.raises(SceneError, match="parallel"):
        optical_axes_centre(world_to_camera)


# ------------------------------------------------------------------------------------ distortion
DIST_H, DIST_W = 72, 96
DIST_K = torch.tensor([[70.0, 0.0, 47.0], [0.0, 68.0, 36.5], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _pattern(points: torch.Tensor) -> torch.Tensor:
    """A smooth checkerboard on normalised coordinates (..., 2) -> (..., 3) in [0, 1]."""
    value = 0.5 + 0.45 * torch.sin(2 * math.pi * points[..., 0] / 0.3) * torch.cos(
        2 * math.pi * points[..., 1] / 0.25
    )
    return torch.stack([value, 1.0 - value, 0.5 + 0.4 * torch.sin(3.0 * points[..., 0])], dim=-1)


def _normalised_pixel_centres(K: torch.Tensor) -> torch.Tensor:
    rows, cols = torch.meshgrid(
        torch.arange(DIST_H, dtype=torch.float64) + 0.5,
        torch.arange(DIST_W, dtype=torch.float64) + 0.5,
        indexing="ij",
    )
    return torch.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1]], dim=-1)


def _render_pair(K: torch.Tensor, coefficients: dict[str, float]) -> tuple[torch.Tensor, torch.Tensor]:
    """(pinhole, distorted) renderings of the pattern for camera K. Each distorted pixel's undistorted
    coordinate comes from inverting the lens model by fixed-point iteration."""
    distorted_points = _normalised_pixel_centres(K)
    undistorted = distorted_points.clone()
    for _ in range(100):
        undistorted = undistorted - (distort_normalised(undistorted, **coefficients) - distorted_points)
    assert float((distort_normalised(undistorted, **coefficients) - distorted_points).abs().max()) < 1e-10
    return _pattern(distorted_points).float(), _pattern(undistorted).float()


def _error(a: torch.Tensor, b: torch.Tensor) -> float:
    margin = 3  # bilinear sampling and zero padding at the border
    return float((a - b)[margin:-margin, margin:-margin].abs().mean())


def test_zero_distortion_is_the_identity():
    image = torch.rand(DIST_H, DIST_W, 3, generator=torch.Generator().manual_seed(1))
    # float32 sampling grid: ~1e-6 pixel position error.
    torch.testing.assert_close(undistort_image(image, DIST_K, {}), image, atol=2e-5, rtol=0)


def test_distort_normalised_closed_form():
    point = torch.tensor([[0.3, -0.2]], dtype=torch.float64)
    r2 = 0.13
    radial = 1 + 0.1 * r2 + 0.01 * r2**2
    expected = [
        0.3 * radial + 2 * 0.001 * 0.3 * -0.2 + 0.002 * (r2 + 2 * 0.09),
        -0.2 * radial + 0.001 * (r2 + 2 * 0.04) + 2 * 0.002 * 0.3 * -0.2,
    ]
    got = distort_normalised(point, k1=0.1, k2=0.01, p1=0.001, p2=0.002)[0]
    torch.testing.assert_close(got, torch.tensor(expected, dtype=torch.float64))


def test_blender_undistorts_instant_ngp_lens(tmp_path):
    coefficients = {"k1": -0.2, "k2": 0.03, "p1": 0.004, "p2": -0.003}
    pinhole, distorted = _render_pair(DIST_K, coefficients)
    write_image_atomic(tmp_path / "images" / "a.png", distorted)
    meta = {
        **{"fl_x": 70.0, "fl_y": 68.0, "cx": 47.0, "cy": 36.5, "w": DIST_W, "h": DIST_H},
        **coefficients,
        "frames": [{"file_path": "images/a", "transform_matrix": torch.eye(4).tolist()}],
    }
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(SceneError, match="parallel"):  # one camera has no look-at point
        load_blender(tmp_path)
    scene = load_blender(tmp_path, normalisation="cameras", object_radius=1.0)
    torch.testing.assert_close(scene.intrinsics[0], DIST_K)
    before, after = _error(distorted, pinhole), _error(scene.images[0], pinhole)
    assert before > 0.05
    assert after < 0.01 and after < 0.1 * before


def test_colmap_undistorts_simple_radial(tmp_path):
    import pycolmap

    K = DIST_K.clone()
    K[1, 1] = 70.0  # SIMPLE_RADIAL has one focal length
    pinhole, distorted = _render_pair(K, {"k1": -0.15})
    write_image_atomic(tmp_path / "images" / "a.png", distorted)
    reconstruction = pycolmap.Reconstruction()
    camera = pycolmap.Camera(
        camera_id=1, model="SIMPLE_RADIAL", width=DIST_W, height=DIST_H, params=[70.0, 47.0, 36.5, -0.15]
    )
    reconstruction.add_camera_with_trivial_rig(camera)
    write_image_atomic(tmp_path / "images" / "b.png", distorted)
    for image_id, name, x in ((1, "a.png", 0.0), (2, "b.png", 0.5)):
        image = pycolmap.Image(name=name, camera_id=1, image_id=image_id)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), np.array([x, 0.0, 3.0]))
        reconstruction.add_image_with_trivial_frame(image, pose)
    (tmp_path / "sparse").mkdir()
    reconstruction.write_binary(str(tmp_path / "sparse"))
    scene = load_colmap(tmp_path)
    torch.testing.assert_close(scene.intrinsics[0], K)
    stored = torch.from_numpy(read_image(tmp_path / "images" / "a.png"))
    before, after = _error(stored, pinhole), _error(scene.images[0], pinhole)
    assert before > 0.03
    assert after < 0.01 and after < 0.15 * before


# ------------------------------------------------------------------------------ image files (io)
def test_image_modes_and_atomic_writes(tmp_path):
    from PIL import Image

    rgba = np.zeros((4, 5, 4), dtype=np.uint8)
    rgba[..., 0] = 255
    rgba[1:3, 1:4, 3] = 255
    Image.fromarray(rgba).save(tmp_path / "rgba.png")
    Image.fromarray(np.full((4, 5), 128, dtype=np.uint8)).save(tmp_path / "grey.png")
    Image.fromarray(np.full((4, 5), 40000, dtype=np.uint16)).save(tmp_path / "grey16.png")
    loaded = read_image(tmp_path / "rgba.png")
    assert loaded.shape == (4, 5, 4) and loaded.dtype == np.float32
    assert loaded[0, 0, 0] == 1.0 and loaded[0, 0, 3] == 0.0 and loaded[1, 1, 3] == 1.0
    grey = read_image(tmp_path / "grey.png")
    assert grey.shape == (4, 5, 3) and np.allclose(grey, 128 / 255)
    assert np.allclose(read_image(tmp_path / "grey16.png"), 40000 / 65535)
    # A mask file's alpha is ignored; grey values threshold at one half.
    assert read_mask(tmp_path / "grey.png").all() and read_mask(tmp_path / "rgba.png").all()
    with pytest.raises(SceneError, match="absent.png"):
        read_image(tmp_path / "absent.png")
    target = tmp_path / "out" / "written.png"
    write_image_atomic(target, torch.rand(6, 7, 3))
    write_image_atomic(target, np.ones((6, 7), dtype=bool))
    assert [p.name for p in target.parent.iterdir()] == ["written.png"]
    assert read_mask(target).all()
    atomic_write_text(tmp_path / "note.txt", "ok")
    assert (tmp_path / "note.txt").read_text() == "ok"


# ----------------------------------------------------------------- visual hull (analytic sphere)
def test_visual_hull_of_a_sphere():
    radius, height, width, focal = 0.5, 48, 64, 60.0
    directions = [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0.6, 0.6, 0.53], [-0.5, 0.3, -0.81]]
    eyes = 3.0 * torch.nn.functional.normalize(torch.tensor(directions, dtype=torch.float64), dim=-1)
    scene_to_camera = look_at(eyes, torch.zeros(3), torch.tensor([0.0, 0.0, 1.0]))
    intrinsics = torch.tensor([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]], dtype=torch.float64)
    intrinsics = intrinsics.expand(6, 3, 3).clone()
    # Exact masks: a pixel-centre ray hits the sphere when its distance to the centre is below the radius.
    masks = []
    for view in range(6):
        origins, directions = image_rays(intrinsics[view], scene_to_camera[view], height, width)
        along = -(origins * directions).sum(dim=-1, keepdim=True)
        masks.append((origins + along * directions).norm(dim=-1) < radius)
    masks = torch.stack(masks)
    occupancy = carve_visual_hull(masks, intrinsics, scene_to_camera, resolution=40)
    centres = voxel_centres(40).reshape(-1, 3)
    norms = centres.norm(dim=-1)
    kept = occupancy.reshape(-1)
    # The hull contains the sphere (away from a pixel's footprint) and nothing far outside it.
    assert bool(kept[norms < radius - 0.05].all())
    assert not bool(kept[norms > 0.8].any())
    rendered = render_hull_masks(occupancy, intrinsics, scene_to_camera, height, width)
    iou = mask_iou(rendered, masks)
    assert float(iou.min()) > 0.85
    assert float(mask_iou(masks[0], masks[0])) == 1.0 and float(mask_iou(masks[0], ~masks[0])) == 0.0


def test_rays_first_enter_a_voxel_sphere_at_its_surface():
    resolution, radius = 64, 0.5
    voxel = 2.0 / resolution
    occupancy = voxel_centres(resolution).norm(dim=-1) < radius
    generator = torch.Generator().manual_seed(0)
    origins = 3.0 * torch.nn.functional.normalize(
        torch.randn(400, 3, generator=generator, dtype=torch.float64), dim=-1
    )
    targets = 0.8 * (torch.rand(400, 3, generator=generator, dtype=torch.float64) - 0.5)
    directions = torch.nn.functional.normalize(targets - origins, dim=-1)
    first, hit = first_occupied_points(occupancy, (origins, directions), steps_per_voxel=4)
    along = -(origins * directions).sum(dim=-1, keepdim=True)
    closest = (origins + along * directions).norm(dim=-1)
    # A ray that passes well inside the sphere enters it, one that passes well outside does not, and an
    # entry lies on the voxelised surface: within a voxel's diagonal inside, a step outside.
    assert bool(hit[closest < radius - 2 * voxel].all()) and not bool(hit[closest > radius + 2 * voxel].any())
    entry = first[hit].norm(dim=-1)
    assert float(entry.min()) > radius - 3**0.5 * voxel and float(entry.max()) < radius + 3**0.5 * voxel
    assert torch.equal(first[~hit], origins[~hit])
    empty_first, empty_hit = first_occupied_points(occupancy, (origins[:0], directions[:0]))
    assert empty_first.shape == (0, 3) and empty_hit.shape == (0,)


def test_test_split_from_its_own_file_shares_the_training_frame(tmp_path):
    """data.test_scene_loader (Blender's transforms_test.json): the test cameras are put in the training
    scene's frame even when the split's own normalisation would differ."""
    from functools import partial

    from sparsecraft.data.datamodule import SceneDataModule

    scene = synthetic_scene()
    write_blender(scene.select([0, 1, 2]), tmp_path, split="train")
    write_blender(scene.select([3, 4]), tmp_path, split="test")
    datamodule = SceneDataModule(
        scene_loader=partial(load_blender, split="train", normalisation="lookat"),
        test_scene_loader=partial(load_blender, split="test", normalisation="cameras"),
        root=str(tmp_path),
        views="all",
        max_test_views=None,
    )
    datamodule.setup("fit")
    assert datamodule.test_scene.names == scene.names[3:]
    torch.testing.assert_close(datamodule.test_scene.scene_to_world, datamodule.train_scene.scene_to_world)
    # The same world cameras, so the test cameras sit where the training frame puts them.
    own_frame = load_blender(tmp_path, split="test", normalisation="cameras")
    assert not torch.allclose(own_frame.scene_to_world, datamodule.train_scene.scene_to_world)
    torch.testing.assert_close(datamodule.test_scene.world_to_camera, own_frame.world_to_camera)
    expected = scene.select([3, 4]).camera_centres_scene
    ratio = datamodule.test_scene.camera_centres_scene.norm(dim=-1) / expected.norm(dim=-1)
    relative = datamodule.train_scene.camera_centres_scene.norm(dim=-1) / scene.select(
        [0, 1, 2]
    ).camera_centres_scene.norm(dim=-1)
    torch.testing.assert_close(ratio, relative[:2], atol=1e-6, rtol=0)
