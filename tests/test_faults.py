"""Fault injection: non-finite training, damaged or unwritable checkpoints. Each case ends with one line
naming the step, file or key, a non-zero exit, no traceback, and nothing good lost."""

from __future__ import annotations

import errno
import hashlib
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from tests.test_end_to_end import TINY

from sparsecraft.callbacks.checkpoint_io import AtomicCheckpointIO, check_checkpoint, nonfinite_tensors
from sparsecraft.errors import CheckpointError, NonFiniteError


def run(run_dir: Path, cache: Path, *overrides: str, timeout: float = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, SPARSECRAFT_CACHE=str(cache), PYTHONUNBUFFERED="1")
    command = [sys.executable, "-m", "sparsecraft.run", *TINY, *overrides, f"hydra.run.dir={run_dir}"]
    return subprocess.run(command, env=env, capture_output=True, text=True, timeout=timeout)


def error_line(result: subprocess.CompletedProcess) -> str:
    """The one error line of a failed run; asserts the exit status and that no traceback was printed."""
    assert result.returncode == 2, result.stderr[-3000:]
    assert "Traceback" not in result.stderr and "Traceback" not in result.stdout, result.stderr[-3000:]
    lines = [line for line in result.stderr.splitlines() if line.startswith("sparsecraft: error:")]
    assert len(lines) == 1, result.stderr[-3000:]
    return lines[0]


@pytest.mark.slow
def test_non_finite_losses_are_skipped_then_stop_the_run_naming_the_step_and_term(tmp_path, warm_cache):
    run_dir = tmp_path / "run"
    overrides = (
        "trainer.max_steps=40",
        "callbacks.checkpoint.every_n_train_steps=5",
        "system.max_nonfinite_steps=5",
    )
    good = run(run_dir, warm_cache, *overrides, "trainer.max_steps=10", "test=false", "export_mesh=false")
    assert good.returncode == 0, good.stderr[-3000:]
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    (run_dir / "metrics.json").unlink()
    # From step 10 on, the colour loss is multiplied by NaN: every step is skipped, the fifth stops.
    line = error_line(run(run_dir, warm_cache, *overrides, "system.losses.rgb.value=nan"))
    assert "steps 10 to 14: loss term 'rgb' non-finite in all of them" in line
    assert f"the last good checkpoint {checkpoint} is kept" in line
    check_checkpoint(checkpoint)  # still there, finite, loadable
    assert not (run_dir / "metrics.json").exists()


@pytest.mark.slow
def test_a_diverged_network_ends_with_one_line_and_writes_only_finite_checkpoints(tmp_path, warm_cache):
    run_dir = tmp_path / "run"
    # lr=1e6 drives the weights to ~1e6: training losses may stay finite, the renders overflow.
    line = error_line(run(run_dir, warm_cache, "trainer.max_steps=30", "system.optimizer.lr=1e6"))
    assert "non-finite" in line and ("step" in line or "view" in line)
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    if checkpoint.exists():
        check_checkpoint(checkpoint)
    assert not (run_dir / "metrics.json").exists()


@pytest.mark.slow
def test_a_truncated_checkpoint_names_the_file_and_resume_false(tmp_path, warm_cache):
    run_dir = tmp_path / "run"
    overrides = ("trainer.max_steps=10", "callbacks.checkpoint.every_n_train_steps=5", "test=false")
    first = run(run_dir, warm_cache, *overrides, "trainer.max_steps=5", "export_mesh=false")
    assert first.returncode == 0, first.stderr[-3000:]
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    data = checkpoint.read_bytes()
    checkpoint.write_bytes(data[: len(data) // 2])
    line = error_line(run(run_dir, warm_cache, *overrides, "trainer.max_steps=5", "export_mesh=false"))
    assert str(checkpoint) in line and "resume=false" in line
    assert checkpoint.read_bytes() == data[: len(data) // 2]  # left for the user to inspect
    again = run(run_dir, warm_cache, *overrides, "export_mesh=false", "resume=false")
    assert again.returncode == 0, again.stderr[-3000:]


def checkpoint_with(value: float) -> dict:
    weights = torch.ones(4)
    weights[1] = value
    return {"global_step": 7, "state_dict": {"model.w": weights}, "optimizer_states": [{"state": {}}]}


def test_checkpoint_writer_refuses_non_finite_state_and_keeps_the_last_good_file(tmp_path):
    io = AtomicCheckpointIO()
    path = tmp_path / "checkpoints" / "last.ckpt"
    io.save_checkpoint(checkpoint_with(2.0), path)
    good = path.read_bytes()
    assert nonfinite_tensors(checkpoint_with(float("nan"))) == ["state_dict.model.w"]
    with pytest.raises(
        NonFiniteError, match=r"step 7: refusing .*the last good checkpoint .*last\.ckpt is kept"
    ):
        io.save_checkpoint(checkpoint_with(float("inf")), path)
    assert path.read_bytes() == good and sorted(os.listdir(path.parent)) == ["last.ckpt"]
    check_checkpoint(path)


def test_checkpoint_writer_names_an_unwritable_folder(tmp_path):
    blocker = tmp_path / "checkpoints"
    blocker.write_text("a file where the folder should be")
    with pytest.raises(CheckpointError, match=r"cannot write the checkpoint .*last\.ckpt"):
        AtomicCheckpointIO().save_checkpoint(checkpoint_with(1.0), blocker / "last.ckpt")


def test_check_checkpoint_names_damaged_and_non_finite_files(tmp_path):
    path = tmp_path / "last.ckpt"
    torch.save(checkpoint_with(float("nan")), path)
    with pytest.raises(
        CheckpointError, match=r"last\.ckpt: the checkpoint holds non-finite values .*resume=false"
    ):
        check_checkpoint(path)
    path.write_bytes(b"not a zip archive")
    with pytest.raises(CheckpointError, match=r"last\.ckpt: the checkpoint cannot be read .*resume=false"):
        check_checkpoint(path)


@pytest.mark.slow
def test_sigterm_during_training_writes_the_checkpoint_and_exits_143(tmp_path, warm_cache):
    import signal
    import time

    run_dir = tmp_path / "run"
    env = dict(os.environ, SPARSECRAFT_CACHE=str(warm_cache), PYTHONUNBUFFERED="1")
    overrides = ["trainer.max_steps=400", "callbacks.checkpoint.every_n_train_steps=1000"]
    command = [sys.executable, "-m", "sparsecraft.run", *TINY, *overrides, f"hydra.run.dir={run_dir}"]
    process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while time.time() < deadline and process.poll() is None:
        if (run_dir / "tb").exists() and any((run_dir / "tb").iterdir()):
            break
        time.sleep(0.2)
    time.sleep(3)  # well into training, before any periodic checkpoint
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 128 + signal.SIGTERM, stderr[-3000:]
    assert "Traceback" not in stderr
    line = [entry for entry in stderr.splitlines() if entry.startswith("sparsecraft: error:")][-1]
    assert "SIGTERM during training" in line and "last.ckpt written" in line
    step = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)[
        "global_step"
    ]
    assert 0 < step < 400


def test_checkpoints_and_cache_files_follow_the_umask(tmp_path):
    from sparsecraft.scene.synthetic.cache import _save_npz

    previous = os.umask(0o027)
    try:
        AtomicCheckpointIO().save_checkpoint(checkpoint_with(1.0), tmp_path / "last.ckpt")
        _save_npz(tmp_path / "cache.npz", {"a": torch.ones(2).numpy()})
    finally:
        os.umask(previous)
    for name in ("last.ckpt", "cache.npz"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o640, name


# ===================================================================================================
# The fault-injection suite: bad inputs, typos, unwritable or full disks, kills, damaged caches, each on
# a tiny DTU-layout scene. Every failing case asserts the exit status, one last line
# ``sparsecraft: error: ...`` naming the file or key, no traceback, and unchanged input files.
# ===================================================================================================
TRACEBACK = "Traceback (most recent call last)"
# Layout positions of the tiny scene: view 0 is tested, views 1-3 (positions 23, 24, 33: DTU's set 0,
# close enough for stereo) train.
SCENE_POSITIONS = [22, 23, 24, 33]
TRAIN_VIEWS = "data.views=[1,2,3]"
# A complete run in seconds: 4 steps at 40x30 with the smallest network, no cues unless a case asks.
TINY_RUN = [
    "trainer.max_steps=4",
    "trainer.val_check_interval=4",
    "callbacks.checkpoint.every_n_train_steps=2",
    "callbacks.mesh_export.resolution=32",
    "callbacks.mesh_export.coarse_resolution=16",
    "callbacks.progressive.sdf_levels.update_steps=1",
    "chamfer_samples=2000",
    "logger=none",
    "num_threads=1",
    "data.max_test_views=1",
    "model.num_samples_per_ray=32",
    "model.background_samples=4",
    "model.sdf_field.n_levels=4",
    "model.sdf_field.log2_hashmap_size=12",
    "model.sdf_field.finest_resolution=64",
    "model.background_field.n_levels=4",
    "model.background_field.log2_hashmap_size=12",
    "model.occupancy_grid.resolution=16",
    "system.rays.initial_rays=64",
    "system.rays.max_rays=64",
    "system.rays.target_samples=500",
    "system.eikonal_uniform_points=64",
    "system.taylor_pairs=64",
]
NO_CUES = "mvs=none"
CUES = ["mvs=patchmatch", "mvs.min_points=10"]


def scene_run(root: Path, run_dir: Path, *overrides: str) -> list[str]:
    """The overrides of a tiny run of the DTU 3-view experiment on the scene ``root``."""
    command = ["+experiment=dtu_3view", f"data.root={root}", TRAIN_VIEWS, "data.test_view_spec=[0]"]
    return [*command, *TINY_RUN, *overrides, f"hydra.run.dir={run_dir}"]


def file_hashes(folder: Path) -> dict[str, str]:
    """sha256 of every file under ``folder``, by relative path."""
    return {
        str(path.relative_to(folder)): hashlib.sha256(path.read_bytes()).hexdigest()
        for path in sorted(folder.rglob("*"))
        if path.is_file()
    }


def error_line_of(status: int, stderr: str, expected_status: int = 2) -> str:
    """The run's one error line: asserts the exit status, that it is the last line on stderr, that it is
    the only one, and that no traceback was printed."""
    assert status == expected_status, stderr[-3000:]
    assert TRACEBACK not in stderr, stderr[-3000:]
    lines = stderr.strip().splitlines()
    assert lines and lines[-1].startswith("sparsecraft: error: "), stderr[-3000:]
    assert sum(line.startswith("sparsecraft: error:") for line in lines) == 1, stderr[-3000:]
    return lines[-1]


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory) -> Path:
    """The built-in scene, 4 views at 40x30, written in DTU's layout (once per module)."""
    from tests.conftest import write_dtu

    from sparsecraft.scene.synthetic import make_synthetic_scene

    root = tmp_path_factory.mktemp("tiny_scene")
    scene = make_synthetic_scene(
        "primitives", width=40, height=30, views=SCENE_POSITIONS, cache_dir=root / "cache"
    )
    return write_dtu(scene, root / "scene")


@pytest.fixture(scope="module")
def shared_cache(tmp_path_factory) -> Path:
    """One SPARSECRAFT_CACHE for the module's runs (cues computed once)."""
    return tmp_path_factory.mktemp("cache")


@pytest.fixture
def scene(tiny_scene, tmp_path) -> Path:
    """A copy of the tiny scene that a case may damage."""
    return Path(shutil.copytree(tiny_scene, tmp_path / "scene"))


def run_in_process(overrides: list[str], monkeypatch: pytest.MonkeyPatch) -> int:
    """``python -m sparsecraft.run OVERRIDES`` in this process; returns its exit status. The logging
    handlers Hydra installs for the run are removed afterwards."""
    from sparsecraft import run

    handlers, level = list(logging.root.handlers), logging.root.level
    monkeypatch.setattr(sys, "argv", ["sparsecraft.run", *overrides])
    try:
        run.main()
        return 0
    except SystemExit as exit:
        return 0 if exit.code is None else exit.code if isinstance(exit.code, int) else 1
    finally:
        for handler in set(logging.root.handlers) - set(handlers):
            handler.close()
        logging.root.handlers[:] = handlers
        logging.root.setLevel(level)


@pytest.fixture
def cli(monkeypatch, capsys, shared_cache):
    """The command in this process: ``cli(*overrides)`` returns (exit status, stderr)."""
    monkeypatch.setenv("SPARSECRAFT_CACHE", str(shared_cache))

    def call(*overrides: str) -> tuple[int, str]:
        capsys.readouterr()
        status = run_in_process(list(overrides), monkeypatch)
        return status, capsys.readouterr().err

    return call


def truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


# What a case does to its copy of the scene (a function of the scene folder).
def truncated(name: str):
    return lambda root: truncate(root / name)


def emptied(name: str):
    return lambda root: (root / name).write_bytes(b"")


def removed(name: str):
    return lambda root: shutil.rmtree(root / name) if (root / name).is_dir() else (root / name).unlink()


def resized(name: str, width: int = 20, height: int = 15):
    def damage(root: Path) -> None:
        from PIL import Image

        Image.new("RGB", (width, height), (128, 128, 128)).save(root / name)

    return damage


def cameras_edited(edit):
    def damage(root: Path) -> None:
        path = root / "cameras_sphere.npz"
        with np.load(path) as archive:
            cameras = {key: archive[key] for key in archive.files}
        edit(cameras)
        np.savez(path, **cameras)

    return damage


def set_nan(cameras: dict) -> None:
    cameras["world_mat_2"][1, 1] = np.nan


def make_singular(cameras: dict) -> None:
    cameras["world_mat_3"][:3, 2] = cameras["world_mat_3"][:3, 0]  # two equal columns


def ply_with(rows: list[str]):
    header = ["ply", "format ascii 1.0", f"element vertex {len(rows)}"]
    header += ["property float x", "property float y", "property float z", "end_header"]
    return lambda root: (root / "cloud.ply").write_text("\n".join(header + rows) + "\n")


def no_images(root: Path) -> None:
    for path in (root / "image").iterdir():
        path.unlink()


def case(name: str, damage, overrides: str, *words: str):
    """A bad-input case: what it does to the scene copy (None: nothing), its overrides (space-separated;
    {root} is the scene folder) and the words its error line must hold."""
    return pytest.param(damage, overrides.split(), words, id=name)


CLOUD = "mvs=file mvs.path={root}/cloud.ply"
# fmt: off
BAD_INPUTS = [
    # images
    case("truncated_png", truncated("image/000001.png"), "", "cannot read image {root}/image/000001.png"),
    case("zero_byte_png", emptied("image/000002.png"), "", "cannot read image {root}/image/000002.png"),
    case("png_wrong_size", resized("image/000003.png"), "", "{root}/image/000003.png is 20x15", "40x30"),
    case("no_images", no_images, "", "no image files (.png / .jpg) in {root}/image"),
    # masks
    case("truncated_mask", truncated("mask/000001.png"), "", "cannot read image {root}/mask/000001.png"),
    case("mask_wrong_size", resized("mask/000002.png"), "", "mask {root}/mask/000002.png is 20x15"),
    # cameras
    case("nan_world_mat", cameras_edited(set_nan), "", "{root}/cameras_sphere.npz: world_mat_2",
         "non-finite"),
    case("singular_world_mat", cameras_edited(make_singular), "", "{root}/cameras_sphere.npz: world_mat_3",
         "singular"),
    case("no_scale_mat_key", cameras_edited(lambda c: c.pop("scale_mat_1")), "",
         "{root}/cameras_sphere.npz: key scale_mat_1 missing"),
    case("no_world_mat_key", cameras_edited(lambda c: c.pop("world_mat_1")), "",
         "{root}/cameras_sphere.npz (world_mat_1 missing)"),
    case("truncated_cameras", truncated("cameras_sphere.npz"), "",
         "cannot read camera file {root}/cameras_sphere.npz"),
    case("no_cameras", removed("cameras_sphere.npz"), "", "camera file not found: {root}/cameras_sphere.npz"),
    # views
    case("view_out_of_range", None, "data.views=[1,2,9]", "view 9 out of range [0, 4)"),
    case("duplicate_view", None, "data.views=[1,2,2]", "repeated view indices [1, 2, 2]"),
    case("non_integer_view", None, "data.views=[1,2.5,3]", "view selection [1, 2.5, 3]: expected"),
    case("unknown_view_split", None, "data.views=set0", "unknown view split 'set0'"),
    # point clouds
    case("empty_ply", ply_with([]), CLOUD, "{root}/cloud.ply: the PLY file holds no points"),
    case("zero_byte_ply", emptied("cloud.ply"), CLOUD, "{root}/cloud.ply: not a PLY file"),
    case("nan_ply", ply_with(["nan nan nan"] * 5), CLOUD, "{root}/cloud.ply: all 5 points are NaN"),
    case("garbled_ply", ply_with(["0 0 0", "1 x 2"]), CLOUD, "{root}/cloud.ply: malformed vertex rows"),
    case("no_ply", None, "mvs=file mvs.path={root}/absent.ply", "{root}/absent.ply: PLY file not found"),
    case("ply_path_unset", None, "mvs=file", "mvs.path must be set"),
    # typos
    case("unknown_key", None, "trainer.max_stepz=3", "trainer.max_stepz: no such config key",
         "did you mean trainer.max_steps?"),
    case("unknown_group_choice", None, "mvs=patchmach", "mvs=patchmach: no such option",
         "did you mean mvs=patchmatch?"),
    case("wrong_value_type", None, "trainer.max_steps=abc", "trainer.max_steps: expected a number",
         "got 'abc'"),
    case("unparsable_override", None, "data.views=[1,2", "cannot parse the override 'data.views=[1,2'"),
    # missing folders
    case("no_data_root", None, "data.root={root}/absent", "DTU scene folder not found: {root}/absent"),
    case("no_image_folder", removed("image"), "", "image folder not found: {root}/image"),
]
UNWRITABLE = [
    # (what is made read-only, under tmp_path; the words of the line, {run} is the run folder)
    pytest.param("outputs", ["cannot create the run folder {run}: Permission denied"],
                 id="run_folder_parent"),
    pytest.param("outputs/run", ["cannot write in the run folder {run}"], id="run_folder"),
    pytest.param("outputs/run/checkpoints", ["cannot write the checkpoint {run}/checkpoints/last.ckpt",
                                             "Permission denied"], id="checkpoint_folder"),
]
DISK_FULL = [
    # (the output whose write finds the disk full; the words of the line, {run} is the run folder)
    pytest.param("config.yaml", "cannot write {run}/config.yaml", id="config"),
    pytest.param("checkpoints/last.ckpt", "cannot write the checkpoint {run}/checkpoints/last.ckpt",
                 id="checkpoint"),
    pytest.param("mesh/mesh_world.ply", "cannot write {run}/mesh/mesh_world.ply", id="mesh"),
    pytest.param("renders/000000_pred.png", "cannot write {run}/renders/000000_pred.png", id="renders"),
    pytest.param("metrics.json", "cannot write {run}/metrics.json", id="metrics"),
]
# fmt: on


@pytest.mark.parametrize(("damage", "overrides", "words"), BAD_INPUTS)
def test_bad_input_ends_with_one_line_naming_it(scene, tmp_path, cli, damage, overrides, words):
    if damage is not None:
        damage(scene)
    before = file_hashes(scene)
    extra = [override.format(root=scene) for override in overrides]
    if not any(override.startswith("mvs=") for override in extra):
        extra.insert(0, NO_CUES)
    status, stderr = cli(*scene_run(scene, tmp_path / "run", *extra))
    line = error_line_of(status, stderr)
    for word in words:
        assert word.format(root=scene) in line, line
    assert file_hashes(scene) == before


def cli_subprocess(*overrides: str, cache: Path, **popen) -> subprocess.Popen:
    """The real command, ``python -m sparsecraft.run``, output to pipes."""
    env = dict(os.environ, SPARSECRAFT_CACHE=str(cache), PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    command = [sys.executable, "-m", "sparsecraft.run", *overrides]
    return subprocess.Popen(
        command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **popen
    )


@pytest.mark.slow
def test_the_real_command_prints_one_line_and_no_traceback(scene, tmp_path, shared_cache):
    truncate(scene / "image" / "000002.png")
    before = file_hashes(scene)
    process = cli_subprocess(*scene_run(scene, tmp_path / "run", NO_CUES), cache=shared_cache)
    stdout, stderr = process.communicate(timeout=300)
    assert TRACEBACK not in stdout
    line = error_line_of(process.returncode, stderr)
    assert f"cannot read image {scene}/image/000002.png" in line
    assert file_hashes(scene) == before


def test_paths_with_spaces_work(tiny_scene, tmp_path, cli):
    root = Path(shutil.copytree(tiny_scene, tmp_path / "my scenes" / "scan 24"))
    before = file_hashes(root)
    run_dir = tmp_path / "my runs" / "run 1"
    status, stderr = cli(*scene_run(root, run_dir, NO_CUES))
    assert status == 0, stderr[-3000:]
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["global_step"] == 4 and metrics["mesh/path"] == str(run_dir / "mesh" / "mesh_world.ply")
    assert (run_dir / "checkpoints" / "last.ckpt").is_file()
    assert file_hashes(root) == before


# ------------------------------------------------------------------------------ unwritable outputs
def without_root_privileges() -> dict:
    """Popen arguments that run a child without the privileges that let root write anywhere: as root,
    the capabilities that bypass file modes are dropped from the child's bounding set before it runs
    Python (it keeps uid 0, so it can still read this root-only interpreter, where ``nobody`` could
    not); as another user nothing is needed. Skips the test where neither is possible."""
    if os.geteuid() != 0:
        return {}
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    pr_capbset_drop, dac_override, dac_read_search, fowner = 24, 1, 2, 3

    def drop() -> None:
        for capability in (dac_override, dac_read_search, fowner):
            if libc.prctl(pr_capbset_drop, capability, 0, 0, 0) != 0:
                raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP)")

    try:  # an exception in preexec_fn comes back as SubprocessError
        subprocess.run(["true"], preexec_fn=drop, check=True)
    except (OSError, subprocess.SubprocessError):
        pytest.skip("running as root without CAP_SETPCAP: cannot drop the file-permission capabilities")
    return {"preexec_fn": drop}


def read_only(folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    folder.chmod(0o555)


@pytest.mark.slow
@pytest.mark.parametrize(("locked", "words"), UNWRITABLE)
def test_unwritable_outputs_end_with_one_line_naming_the_folder(scene, tmp_path, shared_cache, locked, words):
    popen = without_root_privileges()
    run_dir = tmp_path / "outputs" / "run"
    read_only(tmp_path / locked)
    before = file_hashes(scene)
    try:
        process = cli_subprocess(*scene_run(scene, run_dir, NO_CUES), cache=shared_cache, **popen)
        _, stderr = process.communicate(timeout=300)
    finally:
        (tmp_path / locked).chmod(0o755)  # so that pytest can remove it
    line = error_line_of(process.returncode, stderr)
    for word in words:
        assert word.format(run=run_dir) in line, line
    assert file_hashes(scene) == before
    assert not (run_dir / "metrics.json").exists()


# ---------------------------------------------------------------------------------------- kill -9
# The real command in a child whose os.fsync, the last step of the atomic writer before its rename,
# stops for good at the write of the file NAME after SKIP earlier writes of it, and says so by creating
# MARKER: the parent's SIGKILL then lands while that file is being written, every time.
STOP_IN_WRITE = """
import os, sys, time
from pathlib import Path
marker, name, skip = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3])
real_fsync, seen = os.fsync, []
def fsync(fd):
    written = Path(os.readlink(f"/proc/self/fd/{fd}")).name
    if written.startswith(f".{name}."):
        seen.append(written)
        if len(seen) > skip:
            marker.write_text(written)
            time.sleep(600)
    real_fsync(fd)
os.fsync = fsync
sys.argv = ["sparsecraft.run", *sys.argv[4:]]
from sparsecraft.run import main
main()
"""


def kill_while_writing(name: str, skip: int, overrides: list[str], tmp_path: Path, cache: Path) -> str:
    """Run the command until it writes ``name`` for the (skip + 1)-th time, SIGKILL it there; returns
    the temporary file it was writing."""
    marker = tmp_path / "writing"
    env = dict(os.environ, SPARSECRAFT_CACHE=str(cache), OMP_NUM_THREADS="1")
    command = [sys.executable, "-c", STOP_IN_WRITE, str(marker), name, str(skip), *overrides]
    with open(tmp_path / "killed.log", "w") as log:
        process = subprocess.Popen(command, env=env, stdout=log, stderr=log, start_new_session=True)
        deadline = time.time() + 300
        while not marker.exists() and process.poll() is None and time.time() < deadline:
            time.sleep(0.1)
        assert marker.exists(), (tmp_path / "killed.log").read_text()[-3000:]
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
    return marker.read_text()


KILLS = [
    # The second checkpoint (step 4): the run resumes from the first (step 2) and trains on.
    pytest.param("checkpoints/last.ckpt", 1, id="checkpoint_write"),
    # After training: the scene-frame mesh is written, the world-frame one is being written.
    pytest.param("mesh/mesh_world.ply", 0, id="mesh_export"),
]


@pytest.mark.slow
@pytest.mark.parametrize(("output", "skip"), KILLS)
def test_kill_9_while_writing_then_the_same_command_finishes(scene, tmp_path, shared_cache, output, skip):
    import trimesh

    run_dir = tmp_path / "run"
    overrides = scene_run(scene, run_dir, NO_CUES)
    before = file_hashes(scene)
    temporary = (
        run_dir
        / Path(output).parent
        / kill_while_writing(Path(output).name, skip, overrides, tmp_path, shared_cache)
    )
    assert temporary.is_file()  # what a kill mid-write leaves
    assert not (run_dir / "metrics.json").exists()
    process = cli_subprocess(*overrides, cache=shared_cache)
    stdout, stderr = process.communicate(timeout=300)
    assert process.returncode == 0, stderr[-3000:]
    assert "resuming from" in stdout and f"removing {temporary}" in stdout
    assert json.loads((run_dir / "metrics.json").read_text())["global_step"] == 4
    check_checkpoint(run_dir / "checkpoints" / "last.ckpt")
    assert torch.load(run_dir / "checkpoints" / "last.ckpt", weights_only=False)["global_step"] == 4
    for mesh in ("mesh_world.ply", "mesh_scene.ply"):
        assert len(trimesh.load(run_dir / "mesh" / mesh).faces) > 0
    assert not [path for path in run_dir.rglob("*") if path.name.endswith(".tmp")]
    assert file_hashes(scene) == before


# ------------------------------------------------------------------------------ damaged cue cache
def garble(path: Path) -> None:
    path.write_bytes(b"\x00garbage, not an npz archive" * 10)


CUES_ONLY = [*CUES, "fit=false", "test=false", "export_mesh=false"]


@pytest.fixture(scope="module")
def cue_cache(tiny_scene, tmp_path_factory) -> Path:
    """A cache holding the tiny scene's cues (one entry), made once, copied by each case."""
    root = tmp_path_factory.mktemp("cue_cache")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("SPARSECRAFT_CACHE", str(root / "cache"))
        assert run_in_process(scene_run(tiny_scene, root / "run", *CUES_ONLY), patch) == 0
    return root / "cache"


@pytest.mark.parametrize(
    "damage",
    [truncate, garble, lambda path: path.write_bytes(b"")],
    ids=["truncated", "garbage", "zero_bytes"],
)
def test_a_damaged_cue_cache_is_recomputed(tiny_scene, cue_cache, tmp_path, cli, monkeypatch, damage):
    cache = Path(shutil.copytree(cue_cache, tmp_path / "cache"))
    (entry,) = (cache / "mvs").glob("patchmatch-*.npz")
    with np.load(entry) as archive:
        points = archive["points"].copy()
    damage(entry)
    before = file_hashes(tiny_scene)
    monkeypatch.setenv("SPARSECRAFT_CACHE", str(cache))
    status, stderr = cli(*scene_run(tiny_scene, tmp_path / "run", *CUES_ONLY))
    assert status == 0, stderr[-3000:]
    log = (tmp_path / "run" / "run.log").read_text()
    assert f"ignoring unreadable MVS cache entry {entry} (recomputed)" in log
    with np.load(entry) as archive:  # written again, whole
        assert np.array_equal(archive["points"], points)
    assert file_hashes(tiny_scene) == before


# ------------------------------------------------------------------------------------- disk full
@pytest.fixture(scope="module")
def finished_run(tiny_scene, tmp_path_factory, shared_cache) -> Path:
    """A finished tiny run (checkpoint, mesh, renders, metrics), run once, copied by each case."""
    run_dir = tmp_path_factory.mktemp("finished") / "run"
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("SPARSECRAFT_CACHE", str(shared_cache))
        assert run_in_process(scene_run(tiny_scene, run_dir, NO_CUES), patch) == 0
    return run_dir


def full_disk_for(name: str, monkeypatch) -> None:
    """Writes of files called ``name`` fail as on a full disk, at the atomic writer's fsync (after its
    data went to the temporary file, as a full disk reports it); everything else is written."""
    real_fsync = os.fsync

    def fsync(fd: int) -> None:
        if Path(os.readlink(f"/proc/self/fd/{fd}")).name.startswith(f".{name}."):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)


@pytest.mark.parametrize(("target", "words"), DISK_FULL)
def test_a_full_disk_ends_with_one_line_and_loses_no_earlier_output(
    finished_run, tiny_scene, tmp_path, cli, monkeypatch, target, words
):
    run_dir = Path(shutil.copytree(finished_run, tmp_path / "run"))
    outputs = file_hashes(run_dir)
    before = file_hashes(tiny_scene)
    full_disk_for(Path(target).name, monkeypatch)
    status, stderr = cli(*scene_run(tiny_scene, run_dir, NO_CUES, "resume=false"))
    line = error_line_of(status, stderr)
    assert f"{words.format(run=run_dir)}: No space left on device" in line, line
    after = file_hashes(run_dir)
    assert after[target] == outputs[target] and after["metrics.json"] == outputs["metrics.json"]
    assert set(after) == set(outputs)  # nothing lost, and no last-v1.ckpt beside
    assert not [path for path in run_dir.rglob("*") if path.name.endswith(".tmp")]
    check_checkpoint(run_dir / "checkpoints" / "last.ckpt")
    assert file_hashes(tiny_scene) == before
