"""Speed benchmark (issue 14): every figure next to its baseline, measured in the same run.

    python experiments/bench_speed.py            # everything (about 22 minutes on 2 idle cores)
    python experiments/bench_speed.py encoder    # one section: encoder | train | demo | eval | view
    python experiments/bench_speed.py preset     # the two preset=cpu runs on dtu_scan24 (~27 minutes)
    python experiments/bench_speed.py fitted     # the official network's view of a trained scene (~7 min)

Sections:
- encoder: hash-grid forward + backward (M points/s), pure torch against the fused C++ encoder, at the
  demo config (12 levels, 2^16) and the DTU config (32 levels, 2^19), 2^17 uniform points;
- train: training steps/s in process (steps after a warm-up), the path before issue 14 (torch encoder,
  unfused AdamW) against today's defaults, at the demo config and the official DTU network, both on
  the built-in scene; the official network with all 32 levels active (its steady state);
- demo: ``python -m sparsecraft.run +experiment=demo`` end to end: the code of the last commit before
  issue 14 (a git worktree, run with this venv), today's code with the torch encoder and unfused
  AdamW, and today's defaults: wall time and quality (Chamfer, PSNR); two rounds of the three side
  by side, each speed-up against its own round's baseline;
- eval: with the demo run's checkpoint: one 400x300 test view (every ray shaded, chunks of 2048, as
  before; and with early termination, chunks of 8192) and mesh export (the old two full passes at
  256^3; the culled passes at 256^3 and 512^3);
- view: the official DTU network at a trained sharpness (its sphere init with inv_s set to what
  training learns, and the occupancy grid estimated from it): one 400x300 view of the built-in scene,
  where the train section's view is the worst case of a network after a few steps; the commit before
  the evaluation's last changes against today, side by side;
- preset (not in the default set, ~27 minutes): ``+experiment=dtu_3view preset=cpu`` and
  ``+experiment=dtu_nvs_3view preset=cpu`` on ``../shared/data/dtu_scan24``, cues computed in the run.
- fitted (not in the default set; it runs the second preset run first where that is missing): the
  official DTU network with its SDF fitted to that preset run's trained SDF and its sharpness: one
  400x300 test view of dtu_scan24, FITTED_BASELINE_COMMIT against today, side by side.

Threads: 2 everywhere (``num_threads=2``), so that rows compare like with like; run it on an idle
machine. Results: ``experiments/results/speed.json`` and ``speed.md``.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from benchmark_runs import run_command
from results_files import kept_sections

from sparsecraft.scene.io import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
RUNS = ROOT / "outputs" / "benchmarks" / "speed"
THREADS = 2
BEFORE = [
    "model.sdf_field.backend=torch",
    "model.background_field.backend=torch",
    "system.optimizer.fused=false",
]
DEMO_BEFORE = ["model.sdf_field.backend=torch", "system.optimizer.fused=false"]
ENCODER_CONFIGS = {
    "demo (12 levels, 2^16)": dict(
        n_levels=12, log2_hashmap_size=16, base_resolution=16, finest_resolution=512
    ),
    "DTU (32 levels, 2^19)": dict(),
}


def best_of(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        function()
        times.append(time.perf_counter() - started)
    return min(times)


def bench_encoder() -> list[dict]:
    from sparsecraft.fields import HashGrid
    from sparsecraft.fields.fused_cpu import FusedHashGrid

    rows = []
    points = torch.rand(1 << 17, 3, generator=torch.Generator().manual_seed(0))
    for name, config in ENCODER_CONFIGS.items():
        row = {"config": name, "points": points.shape[0]}
        for label, grid_type in (("torch", HashGrid), ("fused", FusedHashGrid)):
            grid = grid_type(**config)

            def step(grid=grid):
                grid.table.grad = None
                grid(points).sum().backward()

            step()
            row[f"{label}_mpts_per_s"] = round(points.shape[0] / best_of(step, 5) / 1e6, 3)
        row["speed_up"] = round(row["fused_mpts_per_s"] / row["torch_mpts_per_s"], 2)
        print(f"encoder {name}: {row}", flush=True)
        rows.append(row)
    return rows


def in_process_steps_per_s(overrides: list[str], warmup: int, measured: int) -> float:
    """Lightning fit of ``warmup + measured`` steps (no logger, checkpoints, exports or renders);
    steps/s over the last ``measured``."""
    import lightning as L
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from sparsecraft.config import CONFIG_DIR
    from sparsecraft.run import build

    quiet = [
        "logger=none",
        "callbacks.mesh_export=null",
        "callbacks.checkpoint=null",
        "callbacks.validation_images=null",
        "callbacks.test_renders=null",
        "callbacks.lr_monitor=null",
        f"trainer.max_steps={warmup + measured}",
        "trainer.val_check_interval=100000",
        "callbacks.progress_bar=null",
        "+trainer.enable_progress_bar=false",
    ]
    with initialize_config_dir(str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("config", overrides=overrides + quiet)
    OmegaConf.set_struct(cfg, False)
    cfg.paths.output_dir = str(RUNS / "in_process")

    class StepTimer(L.Callback):
        started = finished = None

        def on_train_batch_start(self, trainer, *args):
            if trainer.global_step == warmup:
                self.started = time.perf_counter()

        def on_train_batch_end(self, trainer, *args):
            if trainer.global_step == warmup + measured:
                self.finished = time.perf_counter()

    L.seed_everything(0, verbose=False)
    datamodule, system, trainer, _ = build(cfg)
    timer = StepTimer()
    trainer.callbacks.append(timer)
    trainer.fit(system, datamodule=datamodule)
    return measured / (timer.finished - timer.started), system.model, datamodule


def render_seconds(
    model, scene, height: int, width: int, chunk: int, termination: float | None, wave_samples: int = 4
) -> float:
    """Wall time of one evaluation render of the first view of ``scene`` at height x width, stopping rays
    at transmittance ``termination`` checked every ``wave_samples`` samples."""
    from sparsecraft.mvs.dense import resized_intrinsics
    from sparsecraft.scene.cameras import image_rays

    intrinsics = resized_intrinsics(scene.intrinsics[0], (height, width), (scene.height, scene.width))
    origins, directions = image_rays(intrinsics, scene.scene_to_camera[0], height, width)
    model.eval_chunk, model.eval_termination, model.eval_wave_samples = chunk, termination, wave_samples
    started = time.perf_counter()
    model.render_image(origins, directions, cos_anneal_ratio=1.0, background_color=torch.zeros(3))
    return time.perf_counter() - started


def bench_train() -> list[dict]:
    cases = {
        "demo network, built-in scene (steps 200-300)": (["+experiment=demo"], DEMO_BEFORE, 200, 100),
        "official DTU network, built-in scene, 32 levels": (
            [
                "callbacks.progressive.sdf_levels.start_level=32",
                "callbacks.progressive.background_levels.start_level=16",
                "data.scene_loader.width=400",
                "data.scene_loader.height=300",
            ],
            BEFORE,
            3,
            6,
        ),
    }
    rows = []
    for name, (overrides, before, warmup, measured) in cases.items():
        row = {"case": name}
        row["before_steps_per_s"] = round(in_process_steps_per_s(overrides + before, warmup, measured)[0], 3)
        now, model, datamodule = in_process_steps_per_s(overrides, warmup, measured)
        row["now_steps_per_s"] = round(now, 3)
        row["speed_up"] = round(row["now_steps_per_s"] / row["before_steps_per_s"], 2)
        if "official" in name:
            # The network after its few steps, its occupancy grid still that of the sphere init at a low
            # sharpness: most of the cube is occupied, the worst case for a render. The path before
            # (torch encoder, every sample shaded, 2048 rays a chunk) needs over 24 GB for this at
            # 1024 samples per ray and was killed here; the README gave ~7 min per view for it.
            model.eval()
            row["occupied_fraction"] = round(model.occupancy_grid.occupied_fraction(), 3)
            scene = datamodule.val_scene
            row["view_400x300_now_s"] = round(render_seconds(model, scene, 300, 400, 8192, 1e-4), 1)
            row["view_400x300_waves_64_s"] = round(render_seconds(model, scene, 300, 400, 8192, 1e-4, 64), 1)
        print(f"train {name}: {row}", flush=True)
        rows.append(row)
    return rows


# The sharpness inv_s that training learns: 613 in the dtu_scan24 25,22,28 preset=cpu run at its last
# step (seed 42, 2026-12-18); the rows around it show how the view's time depends on it.
TRAINED_SHARPNESS = (300.0, 613.0, 1200.0)
# The last commit before the evaluation's grouped grid lookups, background behind visible rays only and
# cache-sized field calls: the view section's baseline.
VIEW_BASELINE_COMMIT = "11132db"

# Run in a subprocess on a source tree (PYTHONPATH), so that both trees execute the same measurement.
VIEW_SCRIPT = """
import json, math, sys, time
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from sparsecraft.config import CONFIG_DIR
from sparsecraft.scene.cameras import image_rays

torch.set_num_threads(int(sys.argv[1]))
with initialize_config_dir(str(CONFIG_DIR), version_base="1.3"):
    overrides = ["data.scene_loader.width=400", "data.scene_loader.height=300", "mvs=none"]
    cfg = compose("config", overrides=overrides)
cfg.paths.output_dir = sys.argv[2]
datamodule = instantiate(cfg.data, cues=None)
datamodule.setup("test")
scene = datamodule.test_scene
origins, directions = image_rays(scene.intrinsics[0], scene.scene_to_camera[0], 300, 400)
seconds = {}
for sharpness in json.loads(sys.argv[3]):
    torch.manual_seed(0)
    model = instantiate(cfg.model).eval()
    levels = model.sdf_field.encoding.n_levels
    model.set_progress(levels, None, model.sdf_field.progressive_fd_eps(levels))
    with torch.no_grad():
        model.variance.fill_(math.log(sharpness) / 10.0)
        for _ in range(4):
            model.update_occupancy(warmup=True, generator=torch.Generator().manual_seed(0))
    started = time.perf_counter()
    model.render_image(origins, directions, cos_anneal_ratio=1.0, background_color=torch.zeros(3))
    seconds[sharpness] = [time.perf_counter() - started, model.occupancy_grid.occupied_fraction()]
print("VIEW_RESULT " + json.dumps(seconds))
"""


def commit_tree(commit: str) -> Path:
    """A worktree of ``commit`` under outputs/ (created once), run with this venv."""
    tree = RUNS / f"tree_{commit}"
    if not (tree / "src" / "sparsecraft").is_dir():
        tree.parent.mkdir(parents=True, exist_ok=True)
        # A worktree whose folder was deleted stays registered until pruned, and would block the add.
        subprocess.run(["git", "worktree", "prune"], cwd=ROOT, check=True)
        subprocess.run(["git", "worktree", "add", "--detach", str(tree), commit], cwd=ROOT, check=True)
    return tree


def view_seconds(tree: Path) -> dict[float, list[float]]:
    """{sharpness: [seconds, occupied fraction]} of VIEW_SCRIPT run on the sources of ``tree``."""
    env = dict(os.environ, PYTHONPATH=str(tree / "src"), OMP_NUM_THREADS=str(THREADS))
    command = [
        sys.executable,
        "-c",
        VIEW_SCRIPT,
        str(THREADS),
        str(RUNS / "view"),
        json.dumps(TRAINED_SHARPNESS),
    ]
    result = subprocess.run(command, capture_output=True, text=True, cwd=tree, env=env)
    lines = [line for line in result.stdout.splitlines() if line.startswith("VIEW_RESULT ")]
    if result.returncode != 0 or not lines:
        raise RuntimeError(f"view measurement on {tree} failed:\n{result.stderr[-3000:]}")
    return {float(key): value for key, value in json.loads(lines[-1][len("VIEW_RESULT ") :]).items()}


def bench_view() -> list[dict]:
    """The official network's 400x300 view at trained sharpnesses, VIEW_BASELINE_COMMIT against this
    tree side by side: its sphere init (a round object filling ~40% of the view) with inv_s set, and
    the occupancy grid estimated from that SDF as the warm-up does, so that the samples shaded are
    those of a converged surface, not of the blurry start the train section renders."""
    before = view_seconds(commit_tree(VIEW_BASELINE_COMMIT))
    now = view_seconds(ROOT)
    rows = []
    for sharpness in TRAINED_SHARPNESS:
        rows.append(
            {
                "case": f"official DTU network, sphere init, inv_s {sharpness:g}",
                "occupied_fraction": round(now[sharpness][1], 4),
                f"commit_{VIEW_BASELINE_COMMIT}_s": round(before[sharpness][0], 1),
                "now_s": round(now[sharpness][0], 1),
                "speed_up": round(before[sharpness][0] / now[sharpness][0], 2),
            }
        )
        print(f"view {rows[-1]}", flush=True)
    return rows


# The "fitted" section: the official DTU network (+experiment=dtu_nvs_3view without the preset) whose SDF
# is fitted to the SDF of the preset section's trained dtu_scan24 run, so that its test view shades the
# samples of a trained real scene (training the official network itself takes hours here). Its
# baseline is the last commit before the encoder's prefetching and the per-wave sample lists.
FITTED_BASELINE_COMMIT = "62d64ed"
FITTED_TEACHER = "dtu_nvs_3view"
FIT_STEPS = 400
FIT_POINTS = 65536


def fit_official_to_run(run_dir: Path, out: Path) -> dict:
    """Fit the official network's SDF to the SDF of the trained run in ``run_dir`` (L1 on points: a
    quarter uniform in the cube, the rest in the run's occupied grid cells), copy its sharpness, estimate
    the occupancy grid as the warm-up does, and save the state dict to ``out``. Returns the fit's
    figures: steps, seconds, and the L1 error on fresh points in the teacher's occupied cells."""
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    from sparsecraft.config import CONFIG_DIR
    from sparsecraft.export.__main__ import load_model

    teacher, _ = load_model(run_dir, run_dir / "checkpoints" / "last.ckpt")
    with initialize_config_dir(str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("config", overrides=[f"+experiment={FITTED_TEACHER}", "mvs=none"])
    torch.manual_seed(0)
    student = instantiate(cfg.model)
    levels = student.sdf_field.encoding.n_levels
    student.set_progress(
        levels, student.background_field.encoding.n_levels, student.sdf_field.progressive_fd_eps(levels)
    )
    optimizer = torch.optim.Adam(student.sdf_field.parameters(), lr=1e-2, betas=(0.9, 0.99), eps=1e-15)
    generator = torch.Generator().manual_seed(0)
    occupied = torch.nonzero(teacher.occupancy_grid.binary.reshape(-1)).squeeze(1)

    def points(n_near: int, n_uniform: int) -> torch.Tensor:
        cells = occupied[torch.randint(len(occupied), (n_near,), generator=generator)]
        near = teacher.occupancy_grid.random_points_in_cells(cells, generator=generator)
        uniform = (torch.rand(n_uniform, 3, generator=generator) * 2.0 - 1.0) * teacher.radius
        return torch.cat([near, uniform])  # the grid's points are in scene units already

    started = time.perf_counter()
    for _ in range(FIT_STEPS):
        batch = points(FIT_POINTS * 3 // 4, FIT_POINTS // 4)
        with torch.no_grad():
            target = teacher.sdf_field.sdf(batch)
        loss = (student.sdf_field.sdf(batch) - target).abs().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    seconds = time.perf_counter() - started
    with torch.no_grad():
        check = points(FIT_POINTS, 0)
        near_error = float((student.sdf_field.sdf(check) - teacher.sdf_field.sdf(check)).abs().mean())
        student.variance.copy_(teacher.variance)
        for _ in range(4):
            student.update_occupancy(warmup=True, generator=torch.Generator().manual_seed(0))
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(student.state_dict(), out)
    return {
        "fit_steps": FIT_STEPS,
        "fit_s": round(seconds, 1),
        "near_surface_l1": round(near_error, 5),
        "teacher_inv_s": round(float(teacher.inv_s.detach()), 1),
        "occupied_fraction": round(student.occupancy_grid.occupied_fraction(), 4),
    }


# Run in a subprocess on a source tree (PYTHONPATH), as VIEW_SCRIPT: argv = threads, run dir of the
# teacher, fitted state dict, experiment, repetitions, compare (1 or 0). Prints the seconds of each
# repetition and, with compare, how the fitted network's view agrees with the teacher's own render: the
# shares of pixels with opacity above 0.5 and the median depth difference where both are.
FITTED_VIEW_SCRIPT = """
import json, sys, time
from pathlib import Path
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from omegaconf import OmegaConf
from sparsecraft.config import CONFIG_DIR
from sparsecraft.export.__main__ import load_model
from sparsecraft.mvs.dense import resized_intrinsics
from sparsecraft.scene.cameras import image_rays

torch.set_num_threads(int(sys.argv[1]))
run_dir = Path(sys.argv[2])
with initialize_config_dir(str(CONFIG_DIR), version_base="1.3"):
    cfg = compose("config", overrides=["+experiment=" + sys.argv[4], "mvs=none"])
model = instantiate(cfg.model)
model.load_state_dict(torch.load(sys.argv[3]))
levels, background_levels = model.sdf_field.encoding.n_levels, model.background_field.encoding.n_levels
model.set_progress(levels, background_levels, model.sdf_field.progressive_fd_eps(levels))
model.eval()
datamodule = instantiate(OmegaConf.load(run_dir / "config.yaml").data, cues=None)
datamodule.setup("test")
scene = datamodule.test_scene
intrinsics = resized_intrinsics(scene.intrinsics[0], (300, 400), (scene.height, scene.width))
origins, directions = image_rays(intrinsics, scene.scene_to_camera[0], 300, 400)
seconds = []
for _ in range(int(sys.argv[5])):
    started = time.perf_counter()
    view = model.render_image(origins, directions, cos_anneal_ratio=1.0, background_color=torch.zeros(3))
    seconds.append(time.perf_counter() - started)
result = {"seconds": seconds}
if sys.argv[6] == "1":
    teacher, _ = load_model(run_dir, run_dir / "checkpoints" / "last.ckpt")
    black = torch.zeros(3)
    reference = teacher.render_image(origins, directions, cos_anneal_ratio=1.0, background_color=black)
    both = (view.opacity > 0.5) & (reference.opacity > 0.5)
    result["opaque_share"] = float((view.opacity > 0.5).float().mean())
    result["teacher_opaque_share"] = float((reference.opacity > 0.5).float().mean())
    result["depth_median_abs_diff"] = float((view.depth - reference.depth)[both].abs().median())
print("FITTED_RESULT " + json.dumps(result))
"""
FITTED_REPETITIONS = 2


def fitted_view(tree: Path, run_dir: Path, state: Path, compare: bool) -> dict:
    """FITTED_VIEW_SCRIPT's result on the sources of ``tree`` (with the teacher comparison: ``compare``)."""
    env = dict(os.environ, PYTHONPATH=str(tree / "src"), OMP_NUM_THREADS=str(THREADS))
    command = [sys.executable, "-c", FITTED_VIEW_SCRIPT, str(THREADS), str(run_dir), str(state)]
    command += [FITTED_TEACHER, str(FITTED_REPETITIONS), "1" if compare else "0"]
    # cwd: the teacher run's config names its data relative to the repository root.
    result = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, env=env)
    lines = [line for line in result.stdout.splitlines() if line.startswith("FITTED_RESULT ")]
    if result.returncode != 0 or not lines:
        raise RuntimeError(f"fitted view on {tree} failed:\n{result.stderr[-3000:]}")
    return json.loads(lines[-1][len("FITTED_RESULT ") :])


def bench_fitted() -> list[dict]:
    """The official network's 400x300 test view with a trained real scene's geometry (see
    FITTED_BASELINE_COMMIT), the baseline commit and this tree side by side, twice each."""
    run_dir = RUNS / f"preset_{FITTED_TEACHER}"
    if not (run_dir / "checkpoints" / "last.ckpt").exists():
        bench_preset([FITTED_TEACHER])
    state = RUNS / "view_fitted" / "official_fitted.pt"
    fit = fit_official_to_run(run_dir, state)
    print(f"fitted {fit}", flush=True)
    # The teacher's render and the agreement do not depend on the tree: this tree's run alone makes them.
    before = fitted_view(commit_tree(FITTED_BASELINE_COMMIT), run_dir, state, compare=False)
    now = fitted_view(ROOT, run_dir, state, compare=True)
    row = {
        "case": f"official DTU network fitted to the preset {FITTED_TEACHER} run on dtu_scan24, test view 0",
        **fit,
        "opaque_share": round(now["opaque_share"], 3),
        "teacher_opaque_share": round(now["teacher_opaque_share"], 3),
        "depth_median_abs_diff": round(now["depth_median_abs_diff"], 4),
        f"commit_{FITTED_BASELINE_COMMIT}_s": " / ".join(f"{s:.1f}" for s in before["seconds"]),
        "now_s": " / ".join(f"{s:.1f}" for s in now["seconds"]),
        "speed_up": round(min(before["seconds"]) / min(now["seconds"]), 2),
    }
    print(f"fitted {row}", flush=True)
    return [row]


# The last commit before issue 14's work: its demo is the "today" of the issue's speed targets.
BASELINE_COMMIT = "e7e2777"


def baseline_tree() -> Path:
    """A worktree of BASELINE_COMMIT under outputs/ (created once), run with this venv."""
    return commit_tree(BASELINE_COMMIT)


def run_demo(label: str, extra: list[str], tree: Path = ROOT) -> dict:
    run_dir = RUNS / f"demo_{label}"
    threads = [f"num_threads={THREADS}"] if tree == ROOT else []  # the baseline has no such key
    command = run_command(["+experiment=demo", *threads, *extra], run_dir)
    env = dict(os.environ, PYTHONPATH=str(tree / "src"), OMP_NUM_THREADS=str(THREADS))
    started = time.time()
    result = subprocess.run(command, capture_output=True, text=True, cwd=tree, env=env)
    wall = time.time() - started
    if result.returncode != 0:
        raise RuntimeError(f"demo ({label}) failed:\n{result.stderr[-3000:]}")
    metrics = json.loads((run_dir / "metrics.json").read_text())
    row = {
        "run": label,
        "overrides": " ".join(extra),
        "wall_s": round(wall, 1),
        "fit_s": round(metrics["time/fit_s"], 1),
        "steps_per_s": round(metrics["global_step"] / metrics["time/fit_s"], 2),
        "test_s": round(metrics["time/test_s"], 1),
        "chamfer": metrics.get("mesh/overall"),
        "psnr": metrics.get("test/psnr"),
        "run_dir": str(run_dir.relative_to(ROOT)),
    }
    print(f"demo {label}: {row}", flush=True)
    return row


# The box's speed drifts (up to 1.6x between runs minutes apart): the three demo runs go side by side
# in each round, and each row's speed-up is against the baseline of its own round.
DEMO_ROUNDS = 2


def bench_demo() -> list[dict]:
    rows = []
    for round_number in range(1, DEMO_ROUNDS + 1):
        runs = [
            run_demo(f"commit_{BASELINE_COMMIT}", [], baseline_tree()),
            run_demo("before", DEMO_BEFORE),
            run_demo("now", []),
        ]
        for row in runs:
            row["round"] = round_number
            row["speed_up_vs_commit"] = round(row["steps_per_s"] / runs[0]["steps_per_s"], 2)
        rows += runs
    return rows


def test_scene(run_dir: Path):
    """The test scene of a finished run (its config's data section, without cues)."""
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(run_dir / "config.yaml")
    datamodule = instantiate(cfg.data, cues=None)
    datamodule.setup("test")
    return datamodule.test_scene


def old_mesh_passes(sdf_fn, radius: float, resolution: int):
    """Mesh export as it was before issue 14: the whole cube, then the bounding box, both in full."""
    from sparsecraft.export.mesh import marching_cubes_blocks

    lower, upper = np.full(3, -radius), np.full(3, radius)
    first, _ = marching_cubes_blocks(sdf_fn, lower, upper, resolution, block_size=128)
    box_lower, box_upper = first.vertices.min(axis=0), first.vertices.max(axis=0)
    margin = 0.1 * (box_upper - box_lower)
    box_lower, box_upper = np.maximum(box_lower - margin, lower), np.minimum(box_upper + margin, upper)
    mesh, _ = marching_cubes_blocks(sdf_fn, box_lower, box_upper, resolution, block_size=128)
    return mesh


@contextmanager
def torch_encoders(model):
    """Run ``model`` with the pure-torch encoder (the state before issue 14) for the block: a fused
    grid is a HashGrid subclass with the same parameters, so its class is swapped back and forth."""
    from sparsecraft.fields import HashGrid

    grids = [m for m in model.modules() if isinstance(m, HashGrid)]
    classes = [type(g) for g in grids]
    for grid in grids:
        grid.__class__ = HashGrid
    try:
        yield model
    finally:
        for grid, cls in zip(grids, classes):
            grid.__class__ = cls


def bench_eval(run_dir: Path) -> list[dict]:
    from sparsecraft.callbacks.mesh_export import export_model_mesh
    from sparsecraft.export.__main__ import load_model

    model, _ = load_model(run_dir, run_dir / "checkpoints" / "last.ckpt")
    scene = test_scene(run_dir)
    with torch_encoders(model):
        before = render_seconds(model, scene, 300, 400, 2048, None)
    now = render_seconds(model, scene, 300, 400, 8192, 1e-4)
    long_waves = render_seconds(model, scene, 300, 400, 8192, 1e-4, 64)
    rows = [
        {
            "what": "one 400x300 test view, demo network",
            "before_s": round(before, 2),
            "now_s": round(now, 2),
            "speed_up": round(before / now, 2),
            "note": "before: torch encoder, every ray shaded, chunks of 2048 rays",
        },
        {
            "what": "the same view, termination checked every 64 samples (before) or 4 (now)",
            "before_s": round(long_waves, 2),
            "now_s": round(now, 2),
            "speed_up": round(long_waves / now, 2),
            "note": "model.eval_wave_samples: the samples of a wave behind the surface are shaded",
        },
    ]
    for row in rows:
        print(f"eval {row}", flush=True)
    with torch.no_grad(), torch_encoders(model):
        old = best_of(lambda: old_mesh_passes(model.sdf_field.sdf, model.radius, 256), 1)
    with torch.no_grad():
        new_256 = best_of(lambda: export_model_mesh(model, 256, None, "cpu"), 1)
        new_512 = best_of(lambda: export_model_mesh(model, 512, None, "cpu"), 1)
    rows.append(
        {
            "what": "mesh export 256^3, demo network",
            "before_s": round(old, 1),
            "now_s": round(new_256, 1),
            "speed_up": round(old / new_256, 2),
            "note": "before: torch encoder, two full passes, without vertex colours",
        }
    )
    rows.append(
        {
            "what": "mesh export 512^3, demo network",
            "before_s": None,
            "now_s": round(new_512, 1),
            "speed_up": None,
            "note": "before: over 14 min (issue 14), not re-run",
        }
    )
    for row in rows[-2:]:
        print(f"eval {row}", flush=True)
    return rows


# mvs.cache_dir=null: the stereo cues are computed in the run, as on a first run.
PRESET_RUNS = {
    "dtu_3view": [
        "+experiment=dtu_3view", "preset=cpu", "data.root=../shared/data/dtu_scan24", "mvs.cache_dir=null",
    ],
    "dtu_nvs_3view": [
        "+experiment=dtu_nvs_3view", "preset=cpu", "data.root=../shared/data/dtu_scan24", "data.downscale=1",
        "mvs.cache_dir=null",
    ],
}  # fmt: skip


def bench_preset(names: list[str] | None = None) -> list[dict]:
    """The ``preset=cpu`` runs on dtu_scan24 (both, or those ``names``) end to end, stereo cues included."""
    rows = []
    for name, overrides in PRESET_RUNS.items():
        if names is not None and name not in names:
            continue
        run_dir = RUNS / f"preset_{name}"
        command = run_command(overrides, run_dir)
        shutil.rmtree(run_dir, ignore_errors=True)
        started = time.time()
        result = subprocess.run(command, capture_output=True, text=True, cwd=ROOT)
        wall = time.time() - started
        if result.returncode != 0:
            raise RuntimeError(f"preset {name} failed:\n{result.stderr[-3000:]}")
        metrics = json.loads((run_dir / "metrics.json").read_text())
        rows.append(
            {
                "run": " ".join(overrides),
                "wall_min": round(wall / 60, 1),
                "setup_s": round(metrics["time/setup_s"], 1),
                "fit_s": round(metrics["time/fit_s"], 1),
                "test_s": round(metrics["time/test_s"], 1),
                "test_views": len(list((run_dir / "renders").glob("*_pred.png"))),
                "masked_psnr": metrics.get("test/masked_psnr"),
                "masked_ssim": metrics.get("test/masked_ssim"),
                "psnr": metrics.get("test/psnr"),
            }
        )
        print(f"preset {rows[-1]}", flush=True)
    return rows


def cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def table(rows: list[dict], columns: list[str]) -> str:
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        lines.append("| " + " | ".join(cell(row.get(c)) for c in columns) + " |")
    return "\n".join(lines)


# What a run without arguments measures; ``preset`` (~27 minutes) only when named.
DEFAULT_SECTIONS = ("encoder", "train", "demo", "eval", "view")
NAMED_SECTIONS = ("preset", "fitted")


def main(argv: list[str]) -> int:
    sections = argv or list(DEFAULT_SECTIONS)
    unknown = set(sections) - {*DEFAULT_SECTIONS, *NAMED_SECTIONS}
    if unknown:
        print(
            f"unknown section(s) {sorted(unknown)}: {' | '.join([*DEFAULT_SECTIONS, *NAMED_SECTIONS])}",
            file=sys.stderr,
        )
        return 2
    torch.set_num_threads(THREADS)
    RESULTS.mkdir(parents=True, exist_ok=True)
    previous = json.loads((RESULTS / "speed.json").read_text()) if (RESULTS / "speed.json").exists() else {}
    results = dict(previous)
    results["machine"] = {
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "threads": THREADS,
        "load_average_at_start": os.getloadavg()[0],
    }
    if "encoder" in sections:
        results["encoder"] = bench_encoder()
    if "train" in sections:
        results["train"] = bench_train()
    if "demo" in sections:
        results["demo"] = bench_demo()
    if "view" in sections:
        results["view"] = bench_view()
    if "preset" in sections:
        results["preset"] = bench_preset()
    if "fitted" in sections:
        results["fitted"] = bench_fitted()
    if "eval" in sections:
        demo_now = RUNS / "demo_now"
        if not (demo_now / "checkpoints" / "last.ckpt").exists():
            print(
                "eval needs the demo section's run first (outputs/benchmarks/speed/demo_now)", file=sys.stderr
            )
            return 2
        results["eval"] = bench_eval(demo_now)
    atomic_write_text(RESULTS / "speed.json", json.dumps(results, indent=2))
    parts = [f"Machine: {results['machine']}", ""]
    if "encoder" in results:
        parts += ["## Hash grid, forward + backward (M points/s)", ""]
        parts.append(
            table(
                results["encoder"], ["config", "points", "torch_mpts_per_s", "fused_mpts_per_s", "speed_up"]
            )
        )
    if "train" in results:
        parts += ["", "## Training steps/s (in process)", ""]
        columns = ["case", "before_steps_per_s", "now_steps_per_s", "speed_up"]
        view_columns = ["occupied_fraction", "view_400x300_now_s", "view_400x300_waves_64_s"]
        parts.append(table(results["train"], columns + view_columns))
    if "demo" in results:
        parts += ["", "## `+experiment=demo` end to end", ""]
        parts.append(
            table(
                results["demo"],
                ["round", "run", "overrides", "wall_s", "fit_s", "steps_per_s", "speed_up_vs_commit"]
                + ["test_s", "chamfer", "psnr"],
            )
        )
    if "preset" in results:
        parts += ["", "## `preset=cpu` on dtu_scan24, end to end (cues, training, mesh, test views)", ""]
        columns = [
            "run",
            "wall_min",
            "setup_s",
            "fit_s",
            "test_s",
            "test_views",
            "masked_psnr",
            "masked_ssim",
        ]
        parts.append(table(results["preset"], columns + ["psnr"]))
    if "eval" in results:
        parts += ["", "## Evaluation", ""]
        parts.append(table(results["eval"], ["what", "before_s", "now_s", "speed_up", "note"]))
    if "view" in results:
        parts += ["", "## A 400x300 view of the official network at a trained sharpness", ""]
        columns = ["case", "occupied_fraction", f"commit_{VIEW_BASELINE_COMMIT}_s", "now_s", "speed_up"]
        parts.append(table(results["view"], columns))
    if "fitted" in results:
        parts += ["", "## A 400x300 test view of the official network with a trained scene's geometry", ""]
        columns = ["case", "fit_steps", "fit_s", "near_surface_l1", "teacher_inv_s", "occupied_fraction"]
        columns += ["opaque_share", "teacher_opaque_share", "depth_median_abs_diff"]
        columns += [f"commit_{FITTED_BASELINE_COMMIT}_s", "now_s", "speed_up"]
        parts.append(table(results["fitted"], columns))
    markdown = "\n".join(parts) + "\n"
    previous = (RESULTS / "speed.md").read_text() if (RESULTS / "speed.md").exists() else ""
    # The Memory section is memory_estimate.py's: kept as it is.
    markdown += kept_sections(previous, markdown)
    atomic_write_text(RESULTS / "speed.md", markdown)
    print(markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
