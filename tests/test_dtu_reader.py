"""The DTU (IDR / NeuS layout) reader on the real scan 24, its visual hull, and its error cases."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from tests.shared_data import DTU_SCAN24

from sparsecraft.errors import CameraError, SceneError
from sparsecraft.scene import splits
from sparsecraft.scene.dtu import load_dtu
from sparsecraft.scene.visual_hull import carve_visual_hull, mask_iou, render_hull_masks

pytestmark = pytest.mark.skipif(not DTU_SCAN24.is_dir(), reason="DTU scan 24 is not available")


@pytest.fixture(scope="module")
def scan24():
    return load_dtu(DTU_SCAN24)


def test_all_views_load_at_400x300(scan24):
    assert scan24.num_views == 49
    assert tuple(scan24.images.shape) == (49, 300, 400, 3)
    assert scan24.images.dtype == torch.float32
    assert 0.0 <= float(scan24.images.min()) and float(scan24.images.max()) <= 1.0
    assert scan24.masks is not None and scan24.masks.dtype == torch.bool
    assert tuple(scan24.masks.shape) == (49, 300, 400)
    # Masks are object masks: neither empty nor the whole image.
    coverage = scan24.masks.float().mean(dim=(1, 2))
    assert float(coverage.min()) > 0.02 and float(coverage.max()) < 0.9
    assert scan24.names == [f"{i:06d}.png" for i in range(49)]
    assert scan24.names[23] == "000023.png"


def test_decomposed_cameras_reproduce_world_mats(scan24):
    """K @ world_to_camera must equal world_mat_i up to its projective scale, for every view."""
    cameras = np.load(DTU_SCAN24 / "cameras_sphere.npz")
    points = np.random.default_rng(0).normal(size=(20, 3)) * 100.0 + np.array([0.0, 0.0, 600.0])
    homogeneous = np.concatenate([points, np.ones((20, 1))], axis=1)
    for i in range(scan24.num_views):
        expected = (cameras[f"world_mat_{i}"][:3] @ homogeneous.T).T
        expected = expected[:, :2] / expected[:, 2:]
        K = scan24.intrinsics[i].numpy()
        w2c = scan24.world_to_camera[i].numpy()
        got = (K @ (w2c[:3, :3] @ points.T + w2c[:3, 3:])).T
        np.testing.assert_allclose(got[:, :2] / got[:, 2:], expected, atol=1e-6)
        np.testing.assert_allclose(w2c[:3, :3] @ w2c[:3, :3].T, np.eye(3), atol=1e-9)
        assert np.linalg.det(w2c[:3, :3]) > 0


def test_scene_frame_cameras_and_projection(scan24):
    distances = scan24.camera_centres_scene.norm(dim=-1)
    assert float(distances.min()) >= 2.5 and float(distances.max()) <= 3.2
    # The npz stores float32: compare in float64 from there on.
    archive = np.load(DTU_SCAN24 / "cameras_sphere.npz")
    cameras = {key: archive[key].astype(np.float64) for key in archive.files}
    np.testing.assert_allclose(scan24.scene_to_world.numpy(), cameras["scale_mat_0"])
    # world_mat @ scale_mat projects scene-frame points exactly like K @ scene_to_camera.
    points = np.random.default_rng(1).uniform(-0.5, 0.5, size=(30, 3))
    homogeneous = np.concatenate([points, np.ones((30, 1))], axis=1)
    for i in (0, 17, 48):
        expected = (cameras[f"world_mat_{i}"] @ cameras[f"scale_mat_{i}"] @ homogeneous.T)[:3].T
        rigid = scan24.scene_to_camera[i].numpy()
        np.testing.assert_allclose(rigid[:3, :3] @ rigid[:3, :3].T, np.eye(3), atol=1e-9)
        camera = (rigid[:3, :3] @ points.T + rigid[:3, 3:]).T
        got = (scan24.intrinsics[i].numpy() @ camera.T).T
        np.testing.assert_allclose(got[:, :2] / got[:, 2:], expected[:, :2] / expected[:, 2:], atol=1e-6)
        assert np.all(camera[:, 2] > 0)


def test_visual_hull_of_all_masks_reprojects_onto_every_mask(scan24, single_thread):
    occupancy = carve_visual_hull(scan24.masks, scan24.intrinsics, scan24.scene_to_camera, resolution=64)
    fraction = float(occupancy.float().mean())
    assert 0.01 < fraction < 0.5
    # Render at half resolution (the hull's voxels span ~4 pixels there) to keep the test fast.
    half = scan24.downscale(2)
    rendered = render_hull_masks(occupancy, half.intrinsics, half.scene_to_camera, half.height, half.width)
    iou = mask_iou(rendered, half.masks)
    assert float(iou.mean()) >= 0.9, iou
    assert float(iou.min()) >= 0.8, iou
    # The same hull seen through the wrong cameras does not match: the score discriminates.
    views = torch.tensor([0, 10, 20, 30, 40])
    shuffled = render_hull_masks(
        occupancy, half.intrinsics[views], half.scene_to_camera[views.roll(2)], half.height, half.width
    )
    assert float(mask_iou(shuffled, half.masks[views]).mean()) < 0.8


def test_named_splits_select_the_right_files(scan24):
    chosen = scan24.select(splits.resolve_views("dtu_recon_set0", scan24.num_views))
    assert chosen.names == ["000023.png", "000024.png", "000033.png"]
    assert chosen.view_ids.tolist() == [23, 24, 33]
    nvs = scan24.select(splits.resolve_views("dtu_nvs_3", scan24.num_views))
    assert nvs.names == ["000025.png", "000022.png", "000028.png"]
    torch.testing.assert_close(nvs.images[0], scan24.images[25])
    torch.testing.assert_close(nvs.world_to_camera[2], scan24.world_to_camera[28])
    held_out = scan24.select(splits.test_views("dtu_nvs_3", scan24.num_views))
    assert held_out.num_views == 25 and "000003.png" not in held_out.names and "000001.png" in held_out.names


# ----------------------------------------------------------------------------------------- errors
def _small_copy(tmp_path: Path, views=(0, 1, 2)) -> Path:
    """A 3-view copy of scan 24 (images, masks, renumbered cameras) under tmp_path/scan."""
    root = tmp_path / "scan"
    (root / "image").mkdir(parents=True)
    (root / "mask").mkdir()
    cameras = np.load(DTU_SCAN24 / "cameras_sphere.npz")
    subset = {}
    for new, old in enumerate(views):
        shutil.copy(DTU_SCAN24 / "image" / f"{old:06d}.png", root / "image" / f"{old:06d}.png")
        shutil.copy(DTU_SCAN24 / "mask" / f"{old:03d}.png", root / "mask" / f"{old:03d}.png")
        for key in ("world_mat", "scale_mat"):
            subset[f"{key}_{new}"] = cameras[f"{key}_{old}"]
    np.savez(root / "cameras_sphere.npz", **subset)
    return root


def test_small_copy_loads_and_matches_full_scan(tmp_path, scan24):
    root = _small_copy(tmp_path, views=(5, 9, 30))
    scene = load_dtu(root)
    assert scene.names == ["000005.png", "000009.png", "000030.png"]
    torch.testing.assert_close(scene.world_to_camera, scan24.world_to_camera[[5, 9, 30]])
    torch.testing.assert_close(scene.masks, scan24.masks[[5, 9, 30]])
    assert load_dtu(root, load_masks=False).masks is None


def test_cameras_npz_fallback(tmp_path):
    root = _small_copy(tmp_path)
    (root / "cameras_sphere.npz").rename(root / "cameras.npz")
    assert load_dtu(root).num_views == 3
    assert load_dtu(root, cameras_file="cameras.npz").num_views == 3


def test_missing_folder_and_files(tmp_path):
    with pytest.raises(SceneError, match="nowhere"):
        load_dtu(tmp_path / "nowhere")
    root = _small_copy(tmp_path)
    (root / "cameras_sphere.npz").unlink()
    with pytest.raises(SceneError, match="cameras_sphere.npz"):
        load_dtu(root)
    root = _small_copy(tmp_path / "second")
    shutil.rmtree(root / "image")
    with pytest.raises(SceneError, match=str(root / "image")):
        load_dtu(root)


def test_removed_image_is_a_count_mismatch(tmp_path):
    root = _small_copy(tmp_path)
    (root / "image" / "000001.png").unlink()
    with pytest.raises(SceneError) as info:
        load_dtu(root)
    message = str(info.value)
    assert "2 images" in message and "3 cameras" in message and "cameras_sphere.npz" in message


def test_corrupted_image_names_the_file(tmp_path):
    root = _small_copy(tmp_path)
    (root / "image" / "000002.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")
    with pytest.raises(SceneError, match="000002.png"):
        load_dtu(root)


def test_degenerate_camera_names_the_key(tmp_path):
    root = _small_copy(tmp_path)
    cameras = dict(np.load(root / "cameras_sphere.npz"))
    cameras["world_mat_1"] = np.zeros((4, 4))
    np.savez(root / "cameras_sphere.npz", **cameras)
    with pytest.raises(CameraError, match="world_mat_1"):
        load_dtu(root)


def test_mask_size_mismatch_names_the_mask(tmp_path):
    from PIL import Image

    root = _small_copy(tmp_path)
    Image.new("L", (200, 150), 255).save(root / "mask" / "001.png")
    with pytest.raises(SceneError, match="001.png"):
        load_dtu(root)
    # Without masks the scene still loads.
    assert load_dtu(root, load_masks=False).num_views == 3


def test_differing_scale_mats_are_rejected(tmp_path):
    root = _small_copy(tmp_path)
    cameras = dict(np.load(root / "cameras_sphere.npz"))
    cameras["scale_mat_2"] = cameras["scale_mat_2"] * np.diag([1.01, 1.01, 1.01, 1.0])
    np.savez(root / "cameras_sphere.npz", **cameras)
    with pytest.raises(SceneError, match="scale_mat_2"):
        load_dtu(root)
