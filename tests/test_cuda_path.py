"""The CUDA path, checked on the CPU: what a run resolves on a (mocked) CUDA machine, tiny-cuda-nn's
state and precision through a stand-in module, the evaluation's sample budget, the int32 corner
indices, the cross-backend resume and the host syncs of a training step."""

from __future__ import annotations

import copy
import os
import sys
import types

import pytest
import torch
from omegaconf import OmegaConf
from torch import nn
from torch.func import functional_call

from sparsecraft.devices import resolve_for_device, run_device
from sparsecraft.errors import ConfigError
from sparsecraft.fields import tcnn_backend
from sparsecraft.fields.hash_grid import HashGrid
from sparsecraft.fields.sdf import SDFField
from sparsecraft.render.renderer import render_rays
from sparsecraft.system import reshape_optimizer_state

GRID = dict(n_levels=6, n_features_per_level=2, log2_hashmap_size=12, base_resolution=4, finest_resolution=64)


class StandInEncoding(nn.Module):
    """What ``tinycudann.Encoding`` is to the code: a flat ``params`` vector (tcnn's entry-major layout),
    computed here by the torch grid on that vector so that it runs on the CPU."""

    created: list[dict] = []

    def __init__(self, n_input_dims: int, config: dict, seed: int = 1337, dtype: torch.dtype | None = None):
        super().__init__()
        assert n_input_dims == 3 and config["otype"] == "HashGrid"
        finest = round(config["base_resolution"] * config["per_level_scale"] ** (config["n_levels"] - 1))
        self._grid = [
            HashGrid(
                n_levels=config["n_levels"],
                n_features_per_level=config["n_features_per_level"],
                log2_hashmap_size=config["log2_hashmap_size"],
                base_resolution=config["base_resolution"],
                finest_resolution=finest,
            )
        ]  # a list: not a submodule, so the state holds ``params`` alone, as tcnn's does
        table = self._grid[0].table.detach()
        self.params = nn.Parameter(table.reshape(-1).to(dtype or torch.float16))
        StandInEncoding.created.append({"dtype": dtype, "config": config})

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        grid = self._grid[0]
        table = self.params.float().reshape(grid.table.shape)
        return functional_call(grid, {"table": table}, (x,))


@pytest.fixture
def stand_in_tcnn(monkeypatch):
    module = types.ModuleType("tinycudann")
    module.Encoding = StandInEncoding
    StandInEncoding.created.clear()
    monkeypatch.setitem(sys.modules, "tinycudann", module)
    return StandInEncoding


def dtu_config():
    from hydra import compose, initialize_config_dir

    from sparsecraft.config import CONFIG_DIR

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(
            config_name="config", overrides=["+experiment=dtu_3view", "trainer.deterministic=true"]
        )


def test_a_cuda_run_resolves_tcnn_the_stereo_device_and_determinism(monkeypatch, stand_in_tcnn):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    device = run_device("auto")
    assert device.type == "cuda"
    cfg = dtu_config()
    notes = resolve_for_device(cfg, device)
    assert cfg.model.sdf_field.backend == "tcnn" and cfg.model.background_field.backend == "tcnn"
    assert cfg.mvs.device == "cuda"
    assert cfg.trainer.deterministic == "warn"
    assert any("sdf_field.backend: auto -> tcnn" in note for note in notes)


def test_a_cpu_run_resolves_a_cpu_backend_and_keeps_determinism(monkeypatch, stand_in_tcnn):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    cfg = dtu_config()
    resolve_for_device(cfg, run_device("auto"))
    assert cfg.model.sdf_field.backend in ("fused", "torch")  # tcnn imports, but the run is on the CPU
    assert cfg.mvs.device == "cpu" and cfg.trainer.deterministic is True


def test_asking_for_a_gpu_without_cuda_names_the_key(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ConfigError, match="trainer.accelerator=gpu"):
        run_device("gpu")


def test_tcnn_gets_float32_for_the_sdf_and_its_default_for_the_background(stand_in_tcnn):
    from sparsecraft.fields.background import BackgroundField

    SDFField(backend="tcnn", **GRID)
    BackgroundField(backend="tcnn", **GRID)
    assert [entry["dtype"] for entry in stand_in_tcnn.created] == [torch.float32, None]
    with pytest.raises(ConfigError, match="tcnn_dtype"):
        tcnn_backend.make_hash_grid("tcnn", tcnn_dtype="bfloat17", **GRID)


def test_tables_move_between_the_torch_and_tcnn_grids(stand_in_tcnn):
    torch.manual_seed(0)
    points = torch.rand(500, 3)
    torch_field = SDFField(backend="torch", **GRID)
    with torch.no_grad():
        torch_field.encoding.table.normal_()
    tcnn_field = SDFField(backend="tcnn", **GRID)
    assert "encoding.encoding.params" in tcnn_field.state_dict()
    tcnn_field.load_state_dict(torch_field.state_dict())
    torch.testing.assert_close(tcnn_field.sdf(points), torch_field.sdf(points))
    # And back, into a fresh torch grid.
    again = SDFField(backend="torch", **GRID)
    again.load_state_dict(tcnn_field.state_dict())
    torch.testing.assert_close(again.encoding.table, torch_field.encoding.table)
    smaller = SDFField(backend="torch", **{**GRID, "log2_hashmap_size": 10})
    with pytest.raises(ConfigError, match="another hash grid size"):
        smaller.load_state_dict(tcnn_field.state_dict())


def test_adam_state_of_a_flat_table_resumes_on_the_torch_layout():
    torch.manual_seed(0)
    flat = nn.Parameter(torch.randn(40))
    table = nn.Parameter(flat.detach().reshape(20, 2).clone())
    gradients = [torch.randn(40) for _ in range(3)]
    flat_adam = torch.optim.AdamW([flat], lr=0.1)
    for gradient in gradients[:2]:
        flat.grad = gradient.clone()
        flat_adam.step()
    state = copy.deepcopy(flat_adam.state_dict())  # as a checkpoint holds it: not the optimiser's own dicts
    reshape_optimizer_state(state, [table])
    table_adam = torch.optim.AdamW([table], lr=0.1)
    table_adam.load_state_dict(state)
    with torch.no_grad():
        table.copy_(flat.reshape(20, 2))
    flat.grad, table.grad = gradients[2].clone(), gradients[2].reshape(20, 2).clone()
    flat_adam.step()
    table_adam.step()
    torch.testing.assert_close(table.detach(), flat.detach().reshape(20, 2))


def test_resuming_on_another_backend_is_allowed_and_another_model_is_not(tmp_path):
    from sparsecraft.errors import CheckpointError
    from sparsecraft.run import check_resumable

    saved = {
        "model": {"radius": 1.0, "sdf_field": {"backend": "tcnn", "n_levels": 32, "tcnn_dtype": "float32"}}
    }
    (tmp_path / "config.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(saved)))
    check_resumable(tmp_path, {"model": {"radius": 1.0, "sdf_field": {"backend": "fused", "n_levels": 32}}})
    with pytest.raises(CheckpointError, match="model.sdf_field"):
        check_resumable(
            tmp_path, {"model": {"radius": 1.0, "sdf_field": {"backend": "fused", "n_levels": 16}}}
        )


def test_the_sample_budget_bounds_every_field_call_and_keeps_the_image():
    from tests.test_render import DIAGONAL_STEP, camera_rays, position_colour, sphere_grid, sphere_sdf

    step, inv_s = DIAGONAL_STEP, torch.tensor(2000.0)
    origins, directions = camera_rays(24)
    common = dict(
        radius=1.0, step_size=step, background_color=torch.tensor([0.2, 0.3, 0.4]),
        occupancy_grid=sphere_grid(step, 2000.0, resolution=64),
    )  # fmt: skip
    calls = []

    def recorded_sdf(points):
        calls.append(points.shape[0])
        return sphere_sdf(points)

    full = render_rays(origins, directions, sphere_sdf, position_colour, inv_s, **common)
    budget = 700
    bounded = render_rays(
        origins, directions, recorded_sdf, position_colour, inv_s,
        termination_threshold=0.0, max_shaded_samples=budget, **common,
    )  # fmt: skip
    assert full.num_samples_foreground > 5 * budget  # so the budget did split the waves
    assert calls and max(calls) <= budget
    for key in ("rgb", "opacity", "depth", "normal"):
        torch.testing.assert_close(getattr(bounded, key), getattr(full, key), rtol=1e-5, atol=1e-5)


def test_int32_corner_indices_give_the_same_values_and_gradients_and_halve_the_saved_index(monkeypatch):
    torch.manual_seed(0)
    grid = HashGrid(n_levels=8, log2_hashmap_size=14, finest_resolution=512)
    with torch.no_grad():
        grid.table.normal_()
    points = torch.rand(3000, 3, requires_grad=True)

    def run():
        saved = []
        with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t) or t, lambda t: t):
            out = grid(points)
        (out * torch.linspace(-1, 1, out.shape[1])).sum().backward()
        table_grad, point_grad = grid.table.grad.clone(), points.grad.clone()
        grid.table.grad = points.grad = None
        index_bytes = sum(t.numel() * t.element_size() for t in saved if not t.dtype.is_floating_point)
        return out.detach(), table_grad, point_grad, index_bytes

    out64, table_grad64, point_grad64, bytes64 = run()
    monkeypatch.setattr(HashGrid, "index_dtype", lambda self, device: torch.int32)  # what CUDA uses
    out32, table_grad32, point_grad32, bytes32 = run()
    assert torch.equal(out32, out64)
    torch.testing.assert_close(table_grad32, table_grad64)
    assert torch.equal(point_grad32, point_grad64)
    assert bytes64 >= 8 * 8 * 8 * 3000 and bytes32 <= 0.5 * bytes64 + 1024


@pytest.mark.slow
def test_a_training_step_syncs_the_host_at_most_three_times(tmp_path, single_thread, monkeypatch, warm_cache):
    import lightning as L
    from tests.host_syncs import HostSyncCounter
    from tests.test_end_to_end import TINY
    from tests.test_experiments_in_process import run_config

    from sparsecraft.run import build

    monkeypatch.setenv("SPARSECRAFT_CACHE", str(warm_cache))
    without_cues = [override for override in TINY if not override.startswith("mvs.")] + ["mvs=none"]
    cfg = run_config(
        [*without_cues, "trainer.max_steps=14", "logger=none", "test=false", "callbacks.mesh_export=null"]
        + [f"paths.output_dir={tmp_path}", "trainer.val_check_interval=1000"]
    )
    datamodule, system, trainer, _ = build(cfg)
    counted = {}

    class CountSyncs(L.Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            if trainer.global_step in (11, 12, 13):  # not a logging step (every 10)
                self.counter = HostSyncCounter().__enter__()

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            if getattr(self, "counter", None) is not None:
                self.counter.__exit__(None, None, None)
                counted[trainer.global_step] = self.counter
                self.counter = None

    trainer.callbacks.append(CountSyncs())
    trainer.fit(system, datamodule=datamodule)
    assert len(counted) == 3
    for step, counter in counted.items():
        # Marching's sample count, its kept-sample indices and the gradients' finiteness test.
        assert counter.total <= 3, (step, dict(counter.sites))


def test_the_memory_arithmetic_of_the_torch_grid_matches_a_measured_peak():
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root / "experiments"))
    import memory_estimate

    points, levels = 40_000, 16
    code = (
        "import torch; from sparsecraft.fields.hash_grid import HashGrid; "
        "import memory_estimate as m; from pathlib import Path; "
        f"grid = HashGrid(n_levels={levels}); x = torch.rand({points}, 3); "
        "Path('/proc/self/clear_refs').write_text('5'); start = m._status_bytes('VmRSS'); grid(x); "
        "print(m._status_bytes('VmHWM') - start)"
    )
    env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536", "MALLOC_TRIM_THRESHOLD_": "0"}
    env["PYTHONPATH"] = str(root / "experiments")
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120
    )
    assert result.returncode == 0, result.stderr[-2000:]
    measured = int(result.stdout.strip().splitlines()[-1]) / points
    estimate = memory_estimate.grid_peak_per_point("torch", levels, 2, cuda=False)
    assert 0.85 < estimate / measured < 1.2, (estimate, measured)


@pytest.mark.slow
def test_a_run_records_the_backend_it_resolved(finished_tiny_run):
    saved = OmegaConf.load(finished_tiny_run / "config.yaml")
    assert saved.model.sdf_field.backend in ("fused", "torch")


@pytest.mark.slow
def test_a_torch_grid_checkpoint_resumes_training_on_the_tcnn_grid(
    tmp_path, monkeypatch, stand_in_tcnn, warm_cache
):
    import lightning as L
    from tests.test_end_to_end import TINY
    from tests.test_experiments_in_process import run_config

    from sparsecraft.run import build

    monkeypatch.setenv("SPARSECRAFT_CACHE", str(warm_cache))
    base = [override for override in TINY if not override.startswith("mvs.")] + ["mvs=none", "logger=none"]
    base += ["test=false", "callbacks.mesh_export=null", f"paths.output_dir={tmp_path}"]
    base += ["trainer.val_check_interval=1000", "callbacks.checkpoint.every_n_train_steps=4"]
    cfg = run_config([*base, "trainer.max_steps=4", "model.sdf_field.backend=torch"])
    L.seed_everything(0)
    datamodule, system, trainer, _ = build(cfg)
    trainer.fit(system, datamodule=datamodule)
    checkpoint = tmp_path / "checkpoints" / "last.ckpt"
    trained_table = system.model.sdf_field.encoding.table.detach().clone()

    cfg = run_config([*base, "trainer.max_steps=6", "model.sdf_field.backend=tcnn"])
    datamodule, system, trainer, _ = build(cfg)
    restored = {}

    class Restored(L.Callback):
        def on_train_start(self, trainer, pl_module):
            restored["params"] = pl_module.model.sdf_field.encoding.flat_params().detach().clone()
            restored["step"] = trainer.global_step

    trainer.callbacks.append(Restored())
    trainer.fit(system, datamodule=datamodule, ckpt_path=str(checkpoint))
    assert type(system.model.sdf_field.encoding).__name__ == "TcnnHashGrid"
    assert restored["step"] == 4 and trainer.global_step == 6
    torch.testing.assert_close(restored["params"], trained_table.reshape(-1))
    moments = trainer.optimizers[0].state[system.model.sdf_field.encoding.flat_params()]
    assert moments["exp_avg"].shape == restored["params"].shape
