"""``python -m sparsecraft.view RUN_DIR [--host H] [--port P]``: look at a run in the browser (viser).

Shows the training and test cameras as frusta with their images, the cue cloud in its colours, the
run's mesh and its loss curve, and renders the model from the browser's camera when asked (chunked,
no-grad, ``--render-height`` pixels tall). Everything is drawn in the scene frame (the unit sphere the
model is trained in). The same viewer serves a run while it trains: ``viewer=true`` on the command line
(``sparsecraft.callbacks.LiveViewer``). Serves on localhost unless ``--host`` says otherwise.
"""

from __future__ import annotations

import argparse
import logging
import queue
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from sparsecraft.cli import command_error
from sparsecraft.errors import CheckpointError, SparseCraftError
from sparsecraft.scene.cameras import intrinsics_from_fov, invert_rigid, vertical_fov
from sparsecraft.scene.io import to_uint8

log = logging.getLogger(__name__)

# (intrinsics (3, 3), scene_to_camera (4, 4), height, width) -> rgb (H, W, 3) float in [0, 1]
RenderFn = Callable[[torch.Tensor, torch.Tensor, int, int], torch.Tensor]

FRUSTUM_IMAGE_WIDTH = 160
TRAIN_COLOUR = (230, 80, 40)
TEST_COLOUR = (60, 120, 230)
HOME_DISTANCE_FACTOR = 1.3
HOME_AZIMUTH_DEG = 70.0


def camera_pose(scene_to_camera: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """viser's (wxyz quaternion, position) of the camera-to-scene transform of an OpenCV (4, 4) extrinsic
    (viser's cameras use the OpenCV axes too, so no flip)."""
    from viser.transforms import SO3

    camera_to_scene = invert_rigid(scene_to_camera.to(torch.float64)).numpy()
    return SO3.from_matrix(camera_to_scene[:3, :3]).wxyz, camera_to_scene[:3, 3]


def scene_to_camera_from_pose(wxyz, position) -> torch.Tensor:
    """(4, 4) OpenCV extrinsic of a viser camera pose (the inverse of ``camera_pose``)."""
    from viser.transforms import SO3

    camera_to_scene = np.eye(4)
    camera_to_scene[:3, :3] = SO3(np.asarray(wxyz, dtype=np.float64)).as_matrix()
    camera_to_scene[:3, 3] = np.asarray(position, dtype=np.float64)
    return invert_rigid(torch.from_numpy(camera_to_scene))


def scene_up_direction(scene_to_camera: torch.Tensor) -> np.ndarray:
    """(3,) unit mean 'up' of cameras (N, 4, 4): the negated image y axis, in the scene frame."""
    up = -invert_rigid(scene_to_camera.to(torch.float64))[:, :3, 1].mean(dim=0)
    return (up / up.norm().clamp_min(1e-12)).numpy()


def home_position(centres: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Where a browser starts: (3,) beside the cameras (N, 3), HOME_AZIMUTH_DEG around ``up`` from their
    mean direction and HOME_DISTANCE_FACTOR as far, so that the object is not behind their images."""
    mean = centres.mean(axis=0)
    distance = np.linalg.norm(centres, axis=1).mean()
    forward = mean / max(np.linalg.norm(mean), 1e-12)
    side = np.cross(up, forward)
    side /= max(np.linalg.norm(side), 1e-12)
    angle = np.radians(HOME_AZIMUTH_DEG)
    direction = np.cos(angle) * forward + np.sin(angle) * side
    return HOME_DISTANCE_FACTOR * distance * direction / np.linalg.norm(direction)


class RunViewer:
    """A viser server showing one run.

    render_fn: renders the model for a camera (see ``RenderFn``), or None (no render button).
    deferred: queue render requests for ``serve_pending`` (called by the training loop, which owns the
        model) instead of rendering in the server's thread.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8080,
        render_height: int = 120,
        render_fn: RenderFn | None = None,
        deferred: bool = False,
        title: str = "sparsecraft",
    ) -> None:
        import viser

        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.render_height = render_height
        self.render_fn = render_fn
        self.deferred = deferred
        self.pending: queue.Queue = queue.Queue(maxsize=1)
        self.render_lock = threading.Lock()
        self.frusta: dict[str, object] = {}
        self.cloud = None
        self.mesh = None
        self.mesh_faces = 0
        self.renders = 0
        # The camera of the last render: a live run renders it again after each validation.
        self.last_camera: tuple[torch.Tensor, torch.Tensor, int, int] | None = None
        self.home_position: np.ndarray | None = None
        self.server.gui.configure_theme(titlebar_content=None, control_width="medium")
        self.status = self.server.gui.add_markdown(f"**{title}**")
        self.loss_plot = None
        self.render_image = None
        if render_fn is not None:
            self.height_slider = self.server.gui.add_slider(
                "Render height", min=30, max=600, step=10, initial_value=render_height
            )
            button = self.server.gui.add_button("Render this view")
            button.on_click(lambda event: self.request_render(event.client))
            self.render_image = self.server.gui.add_image(
                np.zeros((render_height, render_height * 4 // 3, 3), np.uint8), label="Render"
            )
        self.layer_toggles = {
            layer: self.server.gui.add_checkbox(label, initial_value=True)
            for layer, label in (("cameras", "Cameras"), ("cues", "Cue cloud"), ("mesh", "Mesh"))
        }
        for layer, toggle in self.layer_toggles.items():
            toggle.on_update(lambda _event, layer=layer: self._show_layer(layer))
        self.server.on_client_connect(self._place_new_client)

    def _layer_handles(self, layer: str) -> list:
        handles = {"cameras": list(self.frusta.values()), "cues": [self.cloud], "mesh": [self.mesh]}[layer]
        return [handle for handle in handles if handle is not None]

    def _show_layer(self, layer: str) -> None:
        for handle in self._layer_handles(layer):
            handle.visible = self.layer_toggles[layer].value

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.port}"

    def close(self) -> None:
        self.server.stop()

    # ------------------------------------------------------------------ content
    def show_status(self, text: str) -> None:
        self.status.content = text

    def show_cameras(self, scene, role: str, colour: tuple[int, int, int]) -> None:
        """One frustum per view of ``scene`` under ``/cameras/<role>/``, with its image."""
        poses = scene.scene_to_camera
        stride = max(1, scene.width // FRUSTUM_IMAGE_WIDTH)
        for index in range(scene.num_views):
            wxyz, position = camera_pose(poses[index])
            name = f"/cameras/{role}/view_{int(scene.view_ids[index]):03d}"
            self.frusta[name] = self.server.scene.add_camera_frustum(
                name,
                fov=vertical_fov(scene.intrinsics[index], scene.height),
                aspect=scene.width / scene.height,
                scale=0.12,
                thickness=0.006,
                color=colour,
                image=to_uint8(scene.images[index, ::stride, ::stride]),
                wxyz=wxyz,
                position=position,
            )
        if role == "train":
            self.home_position = home_position(scene.camera_centres_scene.numpy(), scene_up_direction(poses))
            self.server.scene.set_up_direction(tuple(scene_up_direction(poses)))

    def show_cloud(self, points: np.ndarray, colours: np.ndarray) -> None:
        """points, colours: (M, 3) float; colours in [0, 1]."""
        self.cloud = self.server.scene.add_point_cloud(
            "/cues", points.astype(np.float32), to_uint8(colours), point_size=0.006, point_shape="circle"
        )

    def show_mesh(self, mesh) -> None:
        """A ``sparsecraft.export.mesh.Mesh`` in the scene frame (replaces the previous one)."""
        if mesh.is_empty:
            return
        self.mesh = self.server.scene.add_mesh_trimesh("/mesh", mesh.to_trimesh())
        self.mesh.visible = self.layer_toggles["mesh"].value  # a refreshed mesh keeps the layer's state
        self.mesh_faces = len(mesh.faces)

    def show_losses(self, steps: np.ndarray, losses: np.ndarray) -> None:
        """The training loss curve (steps, values), drawn or updated in the panel."""
        if len(steps) == 0:
            return
        data = (np.asarray(steps, np.float64), np.asarray(losses, np.float64))
        if self.loss_plot is None:
            from viser import uplot

            self.loss_plot = self.server.gui.add_uplot(
                data,
                (uplot.Series(label="step"), uplot.Series(label="train/loss", stroke="#e65028", width=2)),
                title="train/loss",
                scales={"x": uplot.Scale(time=False), "y": uplot.Scale(distr=3)},
                aspect=1.6,
            )
        else:
            self.loss_plot.data = data

    # ---------------------------------------------------------------- rendering
    def camera_of(self, client) -> tuple[torch.Tensor, torch.Tensor, int, int]:
        """(intrinsics, scene_to_camera, height, width) of a browser client's current view."""
        height = int(self.height_slider.value) if self.render_fn is not None else self.render_height
        intrinsics, width = intrinsics_from_fov(float(client.camera.fov), float(client.camera.aspect), height)
        return (
            intrinsics,
            scene_to_camera_from_pose(client.camera.wxyz, client.camera.position),
            height,
            width,
        )

    def request_render(self, client) -> None:
        camera = self.camera_of(client)
        if not self.deferred:
            self.render(*camera)
            return
        try:
            self.pending.put_nowait(camera)
            self.show_status("render queued: it runs between training steps")
        except queue.Full:
            pass

    def serve_pending(self) -> None:
        """Render a queued request, if any (the training loop calls this between steps)."""
        try:
            camera = self.pending.get_nowait()
        except queue.Empty:
            return
        self.render(*camera)

    def render(self, intrinsics, scene_to_camera, height: int, width: int) -> np.ndarray:
        """Render with ``render_fn`` and show it in the panel; returns the uint8 image (H, W, 3)."""
        with self.render_lock:
            start = time.perf_counter()
            image = to_uint8(self.render_fn(intrinsics, scene_to_camera, height, width))
            self.renders += 1
            self.last_camera = (intrinsics, scene_to_camera, height, width)
        if self.render_image is not None:
            self.render_image.image = image
        self.show_status(f"rendered {width}x{height} in {time.perf_counter() - start:.1f} s")
        return image

    def _place_new_client(self, client) -> None:
        """Start each browser behind the training cameras, looking at the scene's centre."""
        if self.home_position is None:
            return
        client.camera.position = tuple(self.home_position)
        client.camera.look_at = (0.0, 0.0, 0.0)


# ---------------------------------------------------------------------- a finished run
def loss_curve(tb_dir: Path, tag: str = "train/loss") -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of one TensorBoard scalar of a run; empty arrays when it has none."""
    if not tb_dir.is_dir():
        return np.zeros(0), np.zeros(0)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    steps: list[float] = []
    values: list[float] = []
    for events in sorted({path.parent for path in tb_dir.rglob("events.out.tfevents.*")}):
        accumulator = EventAccumulator(str(events), size_guidance={"scalars": 0})
        accumulator.Reload()
        if tag in accumulator.Tags()["scalars"]:
            for event in accumulator.Scalars(tag):
                steps.append(event.step)
                values.append(event.value)
    order = np.argsort(steps, kind="stable")
    return np.asarray(steps)[order], np.asarray(values)[order]


def model_renderer(model, cos_anneal_ratio: Callable[[], float], device) -> RenderFn:
    """A ``RenderFn`` for a SparseCraftModel on ``device`` (black background, like the test renders)."""

    def render(intrinsics, scene_to_camera, height, width):
        out = model.render_camera(
            intrinsics,
            scene_to_camera,
            height,
            width,
            cos_anneal_ratio=cos_anneal_ratio(),
            background_color=torch.zeros(3, device=device),
        )
        return out.rgb

    return render


def run_mesh_path(run_dir: Path) -> Path | None:
    """The run's scene-frame mesh (the exported one, whole), else its cleaned part, else None."""
    for name in ("mesh_scene.ply", "mesh_scene_clean.ply"):
        if (run_dir / "mesh" / name).is_file():
            return run_dir / "mesh" / name
    return None


def open_run(run_dir: Path, host: str, port: int, render_height: int, device: str) -> RunViewer:
    """A viewer of a finished (or interrupted) run: cameras, cues, mesh, loss curve, and renders from
    the last checkpoint when there is one."""
    import trimesh
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from sparsecraft.export.__main__ import load_model
    from sparsecraft.export.mesh import Mesh
    from sparsecraft.mvs.ply import read_ply
    from sparsecraft.render.opacity import cos_anneal_ratio

    config_file = run_dir / "config.yaml"
    if not config_file.is_file():
        raise CheckpointError(f"{config_file}: not a run directory (its resolved config is missing)")
    cfg = OmegaConf.load(config_file)
    datamodule = instantiate(cfg.data)
    datamodule.load_splits()
    render_fn = None
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    step = None
    if checkpoint.is_file():
        model, step = load_model(run_dir, checkpoint, device)
        anneal_end = cfg.system.get("cos_anneal_steps") or cfg.trainer.max_steps
        ratio = cos_anneal_ratio(step, int(anneal_end))
        render_fn = model_renderer(model, lambda: ratio, device)
    viewer = RunViewer(host, port, render_height, render_fn, title=f"sparsecraft: {run_dir.name}")
    viewer.show_cameras(datamodule.train_scene, "train", TRAIN_COLOUR)
    if datamodule.test_scene is not datamodule.train_scene:
        viewer.show_cameras(datamodule.test_scene, "test", TEST_COLOUR)
    cues_file = run_dir / "mvs" / "cues_world.ply"
    if cues_file.is_file():
        cloud = read_ply(cues_file)
        points = datamodule.train_scene.to_scene(torch.as_tensor(cloud.points, dtype=torch.float64))
        viewer.show_cloud(points.numpy(), cloud.colours)
    mesh_file = run_mesh_path(run_dir)
    if mesh_file is not None:
        loaded = trimesh.load(mesh_file, process=False)
        colours = None
        if loaded.visual.kind == "vertex":
            colours = np.asarray(loaded.visual.vertex_colors[:, :3], np.float32) / 255.0
        viewer.show_mesh(
            Mesh(np.asarray(loaded.vertices, np.float32), np.asarray(loaded.faces), None, colours)
        )
    viewer.show_losses(*loss_curve(run_dir / "tb"))
    parts = [f"**{run_dir.name}**", f"step {step}" if step is not None else "no checkpoint: no renders"]
    if mesh_file is not None:
        parts.append(f"mesh `{mesh_file.name}`")
    viewer.show_status(" · ".join(parts))
    return viewer


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sparsecraft.view", description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, help="a run's output folder (with config.yaml)")
    parser.add_argument("--host", default="127.0.0.1", help="address to serve on (0.0.0.0: every one)")
    parser.add_argument("--port", type=int, default=8080)
    parser.add_argument("--render-height", type=int, default=120, help="pixels of a render on demand")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args(argv)
    try:
        viewer = open_run(args.run_dir, args.host, args.port, args.render_height, args.device)
    except (SparseCraftError, OSError) as error:
        return command_error("sparsecraft.view", error)
    print(f"sparsecraft.view: serving {args.run_dir} at {viewer.url} (Ctrl-C to stop)", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        viewer.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
