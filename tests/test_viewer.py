"""The browser viewer: its camera conversions, and a served finished run (no browser needed)."""

from __future__ import annotations

import socket
import struct
import urllib.request

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from sparsecraft.eval.image_metrics import psnr
from sparsecraft.mvs.ply import read_ply
from sparsecraft.scene.cameras import (
    image_rays,
    intrinsics_from_fov,
    intrinsics_matrix,
    invert_rigid,
    look_at,
    vertical_fov,
)
from sparsecraft.view import (
    camera_pose,
    open_run,
    run_mesh_path,
    scene_to_camera_from_pose,
    scene_up_direction,
)


def random_rigid(generator: torch.Generator) -> torch.Tensor:
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=generator, dtype=torch.float64))
    q = q * torch.sign(torch.linalg.det(q))
    transform = torch.eye(4, dtype=torch.float64)
    transform[:3, :3] = q
    transform[:3, 3] = torch.randn(3, generator=generator, dtype=torch.float64)
    return transform


def test_a_pose_survives_the_round_trip_through_viser():
    generator = torch.Generator().manual_seed(0)
    for _ in range(10):
        scene_to_camera = random_rigid(generator)
        wxyz, position = camera_pose(scene_to_camera)
        assert torch.allclose(scene_to_camera_from_pose(wxyz, position), scene_to_camera, atol=1e-9)


def test_the_field_of_view_gives_back_the_pinhole_it_came_from():
    intrinsics = intrinsics_matrix(300.0, 300.0, 200.0, 150.0)
    rebuilt, width = intrinsics_from_fov(vertical_fov(intrinsics, 300), 400 / 300, 300)
    assert width == 400
    assert torch.allclose(rebuilt, intrinsics)
    # Half the height: the same view at half the resolution.
    half, half_width = intrinsics_from_fov(vertical_fov(intrinsics, 300), 400 / 300, 150)
    assert half_width == 200 and torch.allclose(half, intrinsics * torch.tensor([[0.5], [0.5], [1.0]]))


def test_the_browser_camera_casts_the_rays_of_the_scene_camera_it_shows():
    eye = torch.tensor([1.5, -2.0, 1.0], dtype=torch.float64)
    scene_to_camera = look_at(eye[None], torch.zeros(1, 3, dtype=torch.float64), torch.tensor([[0, 0, 1.0]]))[
        0
    ]
    intrinsics = intrinsics_matrix(70.0, 70.0, 40.0, 30.0)
    wxyz, position = camera_pose(scene_to_camera)
    rebuilt, width = intrinsics_from_fov(vertical_fov(intrinsics, 60), 80 / 60, 60)
    origins, directions = image_rays(rebuilt, scene_to_camera_from_pose(wxyz, position), 60, width)
    want_origins, want_directions = image_rays(intrinsics, scene_to_camera, 60, 80)
    assert torch.allclose(origins, want_origins, atol=1e-5)
    assert torch.allclose(directions, want_directions, atol=1e-5)


def test_up_is_the_mean_of_the_cameras_negative_image_y():
    eyes = torch.tensor([[2.0, 0, 1], [0, 2.0, 1], [-2.0, 0, 1]], dtype=torch.float64)
    poses = look_at(eyes, torch.zeros(3, 3, dtype=torch.float64), torch.tensor([[0, 0, 1.0]]).expand(3, 3))
    up = scene_up_direction(poses)
    assert up[2] > 0.9
    # The camera's -y axis is the world up projected off the viewing direction.
    assert np.allclose(
        -invert_rigid(poses)[0, :3, 1].numpy() @ np.array([0, 0, 1.0]), np.sqrt(0.8), atol=1e-6
    )


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.mark.slow
def test_the_viewer_serves_a_finished_run(finished_tiny_run):
    import viser
    import zstandard
    from websockets.sync.client import connect

    port = free_port()
    viewer = open_run(finished_tiny_run, "127.0.0.1", port, 60, "cpu")
    try:
        assert viewer.port == port
        page = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10)
        assert page.status == 200 and b"<html" in page.read().lower()
        # A browser client announces viser's version as its websocket subprotocol; the server answers
        # with the whole scene: (uncompressed size, compressed size) as two uint64, then zstd(msgpack).
        subprotocol = f"viser-v{viser.__version__}"
        with connect(f"ws://127.0.0.1:{port}", subprotocols=[subprotocol], open_timeout=10) as socket_client:
            first = socket_client.recv(timeout=10)
        size = struct.unpack("<Q", first[:8])[0]
        payload = zstandard.ZstdDecompressor().decompress(first[16:], max_output_size=size)
        for name in (*viewer.frusta, "/cues", "/mesh"):
            assert name.encode() in payload, name
        # The 9 training and 2 test cameras of the run, its whole cue cloud and its mesh.
        assert sum(name.startswith("/cameras/train/") for name in viewer.frusta) == 9
        assert sum(name.startswith("/cameras/test/") for name in viewer.frusta) == 2
        cues = read_ply(finished_tiny_run / "mvs" / "cues_world.ply")
        assert len(viewer.cloud.points) == len(cues.points)
        mesh = trimesh.load(run_mesh_path(finished_tiny_run), process=False)
        assert run_mesh_path(finished_tiny_run).name == "mesh_scene.ply"
        assert viewer.mesh_faces == len(mesh.faces) > 100
        steps, losses = viewer.loss_plot.data
        assert steps[-1] >= 50 and np.isfinite(losses).all()
        # A render from a test camera's pose and field of view is the run's own test render of that view.
        name = sorted(name for name in viewer.frusta if name.startswith("/cameras/test/"))[0]
        frustum = viewer.frusta[name]
        pose = scene_to_camera_from_pose(frustum.wxyz, frustum.position)
        intrinsics, width = intrinsics_from_fov(frustum.fov, frustum.aspect, 60)
        image = viewer.render(intrinsics, pose, 60, width)
        view_number = int(name.split("_")[-1])
        expected = np.asarray(Image.open(finished_tiny_run / "renders" / f"{view_number:06d}_pred.png"))
        assert image.shape == expected.shape
        score = psnr(torch.from_numpy(image / 255.0), torch.from_numpy(expected / 255.0))
        assert score > 35.0, score
        assert viewer.renders == 1
    finally:
        viewer.close()


@pytest.mark.slow
def test_viewer_true_serves_while_the_run_trains(tmp_path, warm_cache):
    import os
    import subprocess
    import sys
    import time

    from tests.test_end_to_end import TINY

    port = free_port()
    run_dir = tmp_path / "run"
    env = dict(os.environ, SPARSECRAFT_CACHE=str(warm_cache))
    command = [sys.executable, "-m", "sparsecraft.run", *TINY, "trainer.max_steps=200", "test=false"]
    command += [
        "export_mesh=false",
        "viewer=true",
        f"callbacks.viewer.port={port}",
        f"hydra.run.dir={run_dir}",
    ]
    process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    served = None
    try:
        deadline = time.time() + 300
        while process.poll() is None and time.time() < deadline:
            try:
                served = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2).status
                break
            except OSError:
                time.sleep(0.5)
        output, _ = process.communicate(timeout=600)
    finally:
        process.kill()
    assert process.returncode == 0, output[-3000:]
    assert served == 200, output[-3000:]
    assert f"viewer: http://127.0.0.1:{port}" in (run_dir / "run.log").read_text()


def test_deferred_renders_wait_for_the_training_loop_and_layers_toggle():
    from types import SimpleNamespace

    from sparsecraft.export.mesh import Mesh
    from sparsecraft.view import RunViewer

    calls = []

    def render_fn(intrinsics, scene_to_camera, height, width):
        calls.append((height, width))
        return torch.full((height, width, 3), 0.5)

    viewer = RunViewer("127.0.0.1", free_port(), 40, render_fn, deferred=True)
    try:
        client = SimpleNamespace(
            camera=SimpleNamespace(fov=0.8, aspect=1.5, wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, -3.0))
        )
        viewer.request_render(client)
        viewer.request_render(client)  # one request waits at a time
        assert calls == [] and viewer.pending.qsize() == 1
        viewer.serve_pending()
        assert calls == [(40, 60)] and viewer.renders == 1 and viewer.last_camera[2:] == (40, 60)
        viewer.serve_pending()  # nothing queued: nothing rendered
        assert len(calls) == 1
        # A hidden layer stays hidden when a new mesh arrives.
        triangle = Mesh(np.eye(3, dtype=np.float32), np.array([[0, 1, 2]]))
        viewer.show_mesh(triangle)
        viewer.layer_toggles["mesh"].value = False
        viewer._show_layer("mesh")
        assert viewer.mesh.visible is False
        viewer.show_mesh(triangle)
        assert viewer.mesh.visible is False and viewer.mesh_faces == 1
    finally:
        viewer.close()
