"""A run stopped and resumed from its checkpoint ends where a run never stopped ends: every random draw
of a step comes from a generator keyed by (seed, step), and the pair pool by its refresh step."""

from __future__ import annotations

import lightning as L
import pytest
import torch
from tests.test_end_to_end import TINY
from tests.test_experiments_in_process import run_config

from sparsecraft.render.rng import TRAINING_STREAM, step_generator
from sparsecraft.run import build


def test_step_generators_depend_on_seed_step_and_stream_only():
    draw = lambda *key: torch.rand(4, generator=step_generator(*key))  # noqa: E731
    assert torch.equal(draw(0, 5, TRAINING_STREAM), draw(0, 5, TRAINING_STREAM))
    assert not torch.equal(draw(0, 5, TRAINING_STREAM), draw(0, 6, TRAINING_STREAM))
    assert not torch.equal(draw(0, 5, TRAINING_STREAM), draw(1, 5, TRAINING_STREAM))
    assert not torch.equal(draw(0, 5, 1), draw(0, 5, 2))


class StopAt(L.Callback):
    """Ends fit after ``step`` (its checkpoint written first), as a kill right after it would."""

    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if trainer.global_step >= self.step:
            trainer.should_stop = True


@pytest.mark.slow
def test_a_resumed_run_ends_with_the_parameters_of_an_uninterrupted_one(
    tmp_path, monkeypatch, single_thread, warm_cache
):
    monkeypatch.setenv("SPARSECRAFT_CACHE", str(warm_cache))
    overrides = [*TINY, "trainer.max_steps=12", "logger=none", "test=false", "callbacks.mesh_export=null"]
    # Cues, occupancy refreshes (every 16 steps, a full sweep in warm-up) and a pool refresh at step 8.
    overrides += ["trainer.val_check_interval=1000", "callbacks.checkpoint.every_n_train_steps=5"]
    overrides += ["callbacks.occupancy.every_n_steps=3", "callbacks.progressive.pool_every_n_steps=8"]

    def fit(output_dir, stop_at=None, resume=False):
        cfg = run_config([*overrides, f"paths.output_dir={output_dir}"])
        L.seed_everything(0)
        datamodule, system, trainer, _ = build(cfg)
        if stop_at is not None:
            trainer.callbacks.append(StopAt(stop_at))
        checkpoint = str(output_dir / "checkpoints" / "last.ckpt") if resume else None
        trainer.fit(system, datamodule=datamodule, ckpt_path=checkpoint)
        return trainer, {name: value.detach().clone() for name, value in system.state_dict().items()}

    _, uninterrupted = fit(tmp_path / "a")
    stopped, _ = fit(tmp_path / "b", stop_at=5)
    assert stopped.global_step == 5
    resumed, state = fit(tmp_path / "b", resume=True)
    assert resumed.global_step == 12
    assert state.keys() == uninterrupted.keys()
    for name, value in uninterrupted.items():
        torch.testing.assert_close(state[name], value, rtol=1e-5, atol=1e-6, msg=name)
