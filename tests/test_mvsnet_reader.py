"""The MVSNet-layout reader (BlendedMVS, Tanks and Temples): write-read round trips on the synthetic scene,
the depth-range normalisation, the documented error cases, and the NeuS BlendedMVS layout through
``load_dtu``."""

from __future__ import annotations

import dataclasses
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from sparsecraft.errors import CameraError, SceneError
from sparsecraft.scene.dtu import load_dtu
from sparsecraft.scene.io import write_image_atomic
from sparsecraft.scene.mvsnet import (
    DEFAULT_DEPTH_NUM,
    camera_sphere_depths,
    load_mvsnet,
    parse_cam_file,
    write_mvsnet,
)
from sparsecraft.scene.scene import Scene
from sparsecraft.scene.synthetic import make_synthetic_scene

WIDTH, HEIGHT, NUM_VIEWS = 48, 36, 4


@pytest.fixture(scope="module")
def synthetic() -> Scene:
    """4 views at 48x36 with a coarse GT mesh: rendered in well under a second."""
    return make_synthetic_scene(num_views=NUM_VIEWS, width=WIDTH, height=HEIGHT, mesh_resolution=32)


@pytest.fixture
def written(tmp_path, synthetic) -> Path:
    """The synthetic scene in the BlendedMVS layout with PNG images (lossless) and masks."""
    return write_mvsnet(synthetic, tmp_path / "scene", image_ext="png")


def projections(scene: Scene) -> torch.Tensor:
    """World-frame K [R | t] (N, 3, 4)."""
    return scene.intrinsics.to(torch.float64) @ scene.world_to_camera.to(torch.float64)[:, :3]


def assert_same_projections(loaded: Scene, original: Scene) -> None:
    expected = projections(original)
    error = (projections(loaded) - expected).abs().amax(dim=(1, 2)) / expected.abs().amax(dim=(1, 2))
    assert float(error.max()) <= 1e-4


def scene_frame_of(loaded: Scene, original: Scene, points: torch.Tensor) -> torch.Tensor:
    """Original scene-frame points (P, 3) in the loaded scene's frame, through the common world frame."""
    return loaded.to_scene(original.to_world(points.to(torch.float64)))


def cam_path(root: Path, index: int) -> Path:
    return root / "cams" / f"{index:08d}_cam.txt"


# ------------------------------------------------------------------------------------------- round trips
def test_png_round_trip_is_exact(written, synthetic):
    assert sorted(p.name for p in (written / "cams").iterdir())[0] == "00000000_cam.txt"
    loaded = load_mvsnet(written)
    assert loaded.names == [f"{i:08d}.png" for i in range(NUM_VIEWS)]
    assert_same_projections(loaded, synthetic)
    assert float((loaded.images - synthetic.images).abs().max()) <= 1.0 / 255
    assert torch.equal(loaded.masks, synthetic.masks)
    assert loaded.metadata["format"] == "mvsnet"
    torch.testing.assert_close(
        loaded.metadata["depth_range"], camera_sphere_depths(synthetic), rtol=1e-12, atol=0
    )


def test_jpg_round_trip_and_masked_images_are_skipped(tmp_path, synthetic):
    root = write_mvsnet(synthetic, tmp_path, image_ext="jpg")
    # BlendedMVS ships <id>_masked.jpg next to each image; they are not views.
    shutil.copy(root / "blended_images" / "00000000.jpg", root / "blended_images" / "00000000_masked.jpg")
    (root / "cams" / "pair.txt").write_text("not a pair file\n")  # ignored
    loaded = load_mvsnet(root)
    assert loaded.names == [f"{i:08d}.jpg" for i in range(NUM_VIEWS)]
    assert_same_projections(loaded, synthetic)
    assert float((loaded.images - synthetic.images).abs().mean()) < 0.05  # lossy but close


def test_depth_range_normalisation_bounds_the_object(written, synthetic):
    vertices = synthetic.ground_truth.mesh_vertices
    assert float(vertices.norm(dim=-1).max()) <= 1.0  # the object lies in the original unit sphere
    for target_radius in (1.0, 0.5):
        loaded = load_mvsnet(written, target_radius=target_radius)
        assert float(scene_frame_of(loaded, synthetic, vertices).norm(dim=-1).max()) <= target_radius + 1e-9
        assert float(loaded.camera_centres_scene.norm(dim=-1).min()) > 1.0
        origin = scene_frame_of(loaded, synthetic, torch.zeros(1, 3))
        assert float(origin.norm()) < 0.1
        # The written ranges are the unit sphere's: the sphere of radius 1 maps onto target_radius.
        assert loaded.scene_scale == pytest.approx(synthetic.scene_scale / target_radius, rel=1e-9)
        torch.testing.assert_close(loaded.scene_to_world[:3, :3], loaded.scene_scale * torch.eye(3).double())


def _rotation(axis, degrees) -> torch.Tensor:
    axis = torch.nn.functional.normalize(torch.tensor(axis, dtype=torch.float64), dim=0)
    cross = torch.tensor([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    angle = math.radians(degrees)
    return torch.eye(3, dtype=torch.float64) + math.sin(angle) * cross + (1 - math.cos(angle)) * cross @ cross


def test_depth_range_normalisation_with_cameras_off_target(tmp_path, synthetic):
    """Cameras turned by 1-2.5 degrees no longer look at the origin: the look-at point moves and the
    bracketed region grows, but the object stays inside and the centre stays near the origin."""
    world_to_camera = synthetic.world_to_camera.clone()
    tilts = [((1, 0, 0), 2.0), ((0, 1, 0), -1.5), ((1, 1, 0), 1.0), ((0, 1, 1), 2.5)]
    for index, (axis, degrees) in enumerate(tilts):
        world_to_camera[index, :3] = _rotation(axis, degrees) @ world_to_camera[index, :3]
    tilted = dataclasses.replace(synthetic, world_to_camera=world_to_camera)
    loaded = load_mvsnet(write_mvsnet(tilted, tmp_path, image_ext="png"))
    vertices = scene_frame_of(loaded, tilted, synthetic.ground_truth.mesh_vertices)
    assert float(vertices.norm(dim=-1).max()) <= 1.0
    assert float(scene_frame_of(loaded, tilted, torch.zeros(1, 3)).norm()) < 0.1
    assert float(loaded.camera_centres_scene.norm(dim=-1).min()) > 1.0


def test_cameras_normalisation(written, synthetic):
    loaded = load_mvsnet(written, normalisation="cameras")
    assert_same_projections(loaded, synthetic)
    assert float(loaded.camera_centres_scene.norm(dim=-1).max()) == pytest.approx(3.0)
    with pytest.raises(SceneError, match="unknown normalisation"):
        load_mvsnet(written, normalisation="points")


def test_tanks_and_temples_layout(tmp_path, synthetic):
    """images/ instead of blended_images/, two-number depth lines without blank lines, no masks."""
    root = write_mvsnet(
        dataclasses.replace(synthetic, masks=None), tmp_path, image_ext="jpg", images_dir="images"
    )
    first = parse_cam_file(cam_path(root, 0))
    for index in range(NUM_VIEWS):
        lines = [line for line in cam_path(root, index).read_text().splitlines() if line.strip()]
        lines[-1] = " ".join(lines[-1].split()[:2])
        cam_path(root, index).write_text("\n".join(lines) + "\n")
    loaded = load_mvsnet(root)
    assert loaded.masks is None and loaded.metadata["images"] == str(root / "images")
    assert_same_projections(loaded, synthetic)
    camera = parse_cam_file(cam_path(root, 0))
    assert camera.depth_num == DEFAULT_DEPTH_NUM
    assert camera.depth_max == pytest.approx(first.depth_max, rel=1e-12)
    assert camera.depth_max == pytest.approx(
        camera.depth_min + camera.depth_interval * (DEFAULT_DEPTH_NUM - 1)
    )
    assert load_mvsnet(root, load_masks=False, images_dir="images").num_views == NUM_VIEWS


def test_hydra_config_instantiates_the_reader(written):
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    from sparsecraft.config import CONFIG_DIR

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose(config_name="config", overrides=["data=mvsnet", f"data.root={written}"])
    assert cfg.data.views == 3 and cfg.data.root == str(written)
    scene = instantiate(cfg.data.scene_loader)(cfg.data.root)
    assert scene.num_views == NUM_VIEWS and scene.metadata["normalisation"] == "depth_range"


# ----------------------------------------------------------------------------------------------- errors
def test_missing_folders(tmp_path, written):
    with pytest.raises(SceneError, match="nowhere"):
        load_mvsnet(tmp_path / "nowhere")
    (written / "blended_images").rename(written / "photos")
    with pytest.raises(SceneError, match="blended_images") as error:
        load_mvsnet(written)
    assert str(written / "images") in str(error.value)
    assert load_mvsnet(written, images_dir="photos").num_views == NUM_VIEWS
    (written / "cams").rename(written / "cameras")
    with pytest.raises(SceneError, match="cams"):
        load_mvsnet(written, images_dir="photos")


def test_truncated_and_garbled_cam_files(written):
    path = cam_path(written, 1)
    text = path.read_text()
    path.write_text("\n".join(text.splitlines()[:8]) + "\n")  # stops inside the intrinsic
    with pytest.raises(SceneError, match=r"00000001_cam\.txt.*truncated.*row 2 of the 3x3 intrinsic"):
        load_mvsnet(written)
    path.write_text(text.replace("extrinsic", "extrinsics"))
    with pytest.raises(SceneError, match=r"00000001_cam\.txt line 1.*'extrinsic'"):
        load_mvsnet(written)
    lines = text.splitlines()
    lines[2] = lines[2].rsplit(" ", 1)[0] + " nan?"
    path.write_text("\n".join(lines))
    with pytest.raises(SceneError, match=r"00000001_cam\.txt line 3: expected 4 numbers"):
        load_mvsnet(written)


def test_images_and_cams_must_pair_up(written):
    cam_path(written, 2).unlink()
    with pytest.raises(SceneError, match=r"without a cam file.*00000002\.png"):
        load_mvsnet(written)
    (written / "blended_images" / "00000002.png").unlink()
    (written / "blended_images" / "00000003.png").unlink()
    with pytest.raises(SceneError, match=r"without an image.*00000003_cam\.txt"):
        load_mvsnet(written)


def _edit_cam(path: Path, line_index: int, edit) -> None:
    lines = path.read_text().splitlines()
    values = [float(v) for v in lines[line_index].split()]
    lines[line_index] = " ".join(repr(v) for v in edit(values))
    path.write_text("\n".join(lines) + "\n")


def test_non_rigid_extrinsic_is_a_camera_error(written):
    _edit_cam(cam_path(written, 0), 1, lambda row: [1.01 * v for v in row[:3]] + row[3:])
    with pytest.raises(CameraError, match=r"00000000_cam\.txt.*orthonormal"):
        load_mvsnet(written)
    _edit_cam(cam_path(written, 0), 1, lambda row: [v / 1.01 for v in row[:3]] + row[3:])
    _edit_cam(cam_path(written, 0), 4, lambda row: [0.0, 0.0, 0.0, 0.0])  # singular
    with pytest.raises(CameraError, match=r"00000000_cam\.txt.*bottom row"):
        load_mvsnet(written)


def test_principal_point_and_depth_range_are_checked(written):
    _edit_cam(cam_path(written, 3), 7, lambda row: [row[0], row[1], 10.0 * WIDTH])
    with pytest.raises(CameraError, match=r"00000003_cam\.txt.*principal point.*00000003\.png"):
        load_mvsnet(written)
    _edit_cam(cam_path(written, 3), 7, lambda row: [row[0], row[1], WIDTH / 2])
    _edit_cam(cam_path(written, 2), 11, lambda row: [-1.0, *row[1:]])
    with pytest.raises(CameraError, match=r"00000002_cam\.txt.*depth range"):
        load_mvsnet(written)


def test_masks_must_match_images(written):
    write_image_atomic(written / "masks" / "00000001.png", np.ones((HEIGHT + 2, WIDTH), dtype=bool))
    with pytest.raises(SceneError, match=r"masks.00000001\.png"):
        load_mvsnet(written)
    (written / "masks" / "00000001.png").unlink()
    with pytest.raises(SceneError, match=r"00000001\.png"):
        load_mvsnet(written)
    assert load_mvsnet(written, load_masks=False).masks is None
    shutil.rmtree(written / "masks")
    assert load_mvsnet(written).masks is None


# ------------------------------------------------------------------------ NeuS BlendedMVS through load_dtu
def test_load_dtu_reads_the_neus_blendedmvs_layout(tmp_path, synthetic):
    """cameras_sphere.npz with world_mat_i = K [R | t] and scale_mat_i, image/000.jpg .., mask/000.png .."""
    padded = torch.eye(4, dtype=torch.float64).repeat(NUM_VIEWS, 1, 1)
    padded[:, :3, :3] = synthetic.intrinsics
    world_mats = (padded @ synthetic.world_to_camera).numpy()
    arrays = {}
    for index in range(NUM_VIEWS):
        arrays[f"world_mat_{index}"] = world_mats[index]
        arrays[f"scale_mat_{index}"] = synthetic.scene_to_world.numpy()
        write_image_atomic(tmp_path / "image" / f"{index:03d}.jpg", synthetic.images[index])
        write_image_atomic(tmp_path / "mask" / f"{index:03d}.png", synthetic.masks[index])
    np.savez(tmp_path / "cameras_sphere.npz", **arrays)
    loaded = load_dtu(tmp_path)
    assert loaded.names == [f"{i:03d}.jpg" for i in range(NUM_VIEWS)]
    assert_same_projections(loaded, synthetic)
    torch.testing.assert_close(loaded.scene_to_camera, synthetic.scene_to_camera, atol=1e-9, rtol=0)
    assert torch.equal(loaded.masks, synthetic.masks)
    assert float((loaded.images - synthetic.images).abs().mean()) < 0.05
