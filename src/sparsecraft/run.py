"""Entry point: ``python -m sparsecraft.run +experiment=NAME [overrides]``.

Compose the config, instantiate data, model, system and trainer, fit (resuming from ``last.ckpt``), test,
export the mesh, evaluate it, and write ``metrics.json``. Library errors become one line on stderr and a
non-zero exit status here, and nowhere else.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from sparsecraft.config import (
    CONFIG_DIR,
    apply_overlays,
    check_values,
    hydra_error_message,
    plain_group_choices,
)
from sparsecraft.devices import HASH_GRID_FIELDS, configure_matmul_precision, resolve_for_device, run_device
from sparsecraft.errors import CheckpointError, ConfigError, Interrupted, SparseCraftError, error_line
from sparsecraft.progress import STAGES, RunProgress
from sparsecraft.scene.io import atomic_write_text, stale_temporaries
from sparsecraft.threads import cpu_threads

if TYPE_CHECKING:
    from collections.abc import Callable

    import lightning as L
    from hydra.conf import HydraConf

    from sparsecraft.data.datamodule import SceneDataModule
    from sparsecraft.export.mesh import Mesh
    from sparsecraft.system import SparseCraftSystem

log = logging.getLogger("sparsecraft")


def write_json_atomic(path: Path, payload: dict) -> None:
    atomic_write_text(path, json.dumps(payload, indent=2, sort_keys=True))


def model_identity(model: dict) -> dict:
    """The model config without what a checkpoint does not depend on: the evaluation render settings
    (``eval_*``), the hash grids' backends and tcnn precision (every backend loads the others' tables)
    and the device hint."""
    identity = {key: value for key, value in model.items() if not key.startswith("eval_")}
    for name in HASH_GRID_FIELDS:
        if isinstance(identity.get(name), dict):
            identity[name] = {
                key: value
                for key, value in identity[name].items()
                if key not in ("backend", "tcnn_dtype", "device")
            }
    return identity


def hash_grid_backends(model: dict) -> dict[str, str]:
    """{field name: its hash grid backend} of a model config (a plain dict)."""
    return {
        name: model[name].get("backend") for name in HASH_GRID_FIELDS if isinstance(model.get(name), dict)
    }


def remove_stale_temporaries(output_dir: Path) -> None:
    """Delete the half-written files of an earlier run of this folder that was killed while writing
    (never a finished output; a checkpoint's is as large as the checkpoint)."""
    for stale in stale_temporaries(output_dir):
        log.info("removing %s, left by a run killed while writing it", stale)
        stale.unlink(missing_ok=True)


def check_resumable(output_dir: Path, resolved: dict) -> None:
    """A run folder's checkpoint can only resume the same model: refuse, naming the differing keys,
    when ``config.yaml`` there describes another one."""
    saved_file = output_dir / "config.yaml"
    if not saved_file.exists():
        return
    saved = OmegaConf.to_container(OmegaConf.load(saved_file), resolve=False)
    model = resolved.get("model", {})
    saved_identity, identity = model_identity(saved.get("model", {})), model_identity(model)
    differing = sorted(
        f"model.{key}"
        for key in set(saved_identity) | set(identity)
        if saved_identity.get(key) != identity.get(key)
    )
    saved_backends, backends = hash_grid_backends(saved.get("model", {})), hash_grid_backends(model)
    moved = [
        f"model.{name}.backend {backend} -> {backends[name]}"
        for name, backend in saved_backends.items()
        if name in backends and backends[name] != backend
    ]
    if moved and not differing:
        log.warning("resuming on another hash grid backend (%s): the tables are converted", ", ".join(moved))
    if differing:
        raise CheckpointError(
            f"{output_dir / 'checkpoints' / 'last.ckpt'} was trained with another model config "
            f"({', '.join(differing)} differ): pass resume=false to start over, or choose another name="
        )
    changed = sorted(k for k in set(saved) | set(resolved) if saved.get(k) != resolved.get(k))
    if changed:
        log.warning("resuming with changed config sections: %s", ", ".join(changed))


def instantiate_node(node: DictConfig, name: str, **kwargs: Any) -> Any:
    """hydra.utils.instantiate that names the config group when the node does not fit its target."""
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    try:
        return instantiate(node, **kwargs)
    except InstantiationException as error:
        raise ConfigError(
            f"config group '{name}' does not instantiate: {error}".replace("\n", " ")
        ) from error


def build(cfg: DictConfig) -> tuple[SceneDataModule, SparseCraftSystem, L.Trainer, dict[str, L.Callback]]:
    """Instantiate (datamodule, system, trainer, callbacks) from a composed config."""
    import lightning as L

    from sparsecraft.callbacks import AtomicCheckpointIO

    # mvs=none leaves the group empty (a preset may still add keys to it): no cues then.
    mvs_settings = instantiate_node(cfg.mvs, "mvs") if cfg.get("mvs") and "_target_" in cfg.mvs else None
    datamodule = instantiate_node(cfg.data, "data", cues=mvs_settings)
    model = instantiate_node(cfg.model, "model")
    system = instantiate_node(cfg.system, "system", model=model)
    loggers = [
        instantiate_node(node, f"logger.{key}") for key, node in (cfg.get("logger") or {}).items() if node
    ]
    callbacks = {}
    for key, node in (cfg.get("callbacks") or {}).items():
        if node is None or (key == "viewer" and not cfg.get("viewer", False)):
            continue
        callback = instantiate_node(node, f"callbacks.{key}")
        if isinstance(callback, L.pytorch.callbacks.LearningRateMonitor) and not loggers:
            continue  # it needs a logger to write to
        callbacks[key] = callback
    trainer = instantiate_node(
        cfg.trainer,
        "trainer",
        callbacks=list(callbacks.values()),
        logger=loggers if loggers else False,
        plugins=[AtomicCheckpointIO()],
    )
    return datamodule, system, trainer, callbacks


def mesh_metrics(scene_mesh: Mesh | None, datamodule: SceneDataModule, samples: int) -> dict[str, float]:
    """Chamfer scores of the scene-frame mesh against the exact GT of a synthetic scene, restricted to
    what the training views see (see eval.chamfer.synthetic_mesh_scores); empty for real data."""
    from sparsecraft.eval.chamfer import synthetic_mesh_scores

    train = datamodule.train_scene
    gt = datamodule.full_scene.ground_truth
    if gt is None or scene_mesh is None:
        return {}
    scores = synthetic_mesh_scores(
        scene_mesh.vertices,
        scene_mesh.faces,
        gt.mesh_vertices,
        gt.mesh_faces,
        train.intrinsics,
        train.scene_to_camera,
        train.height,
        train.width,
        n_points=samples,
    )
    return {f"mesh/{key}": float(value) for key, value in scores.items()}


def dtu_metrics(
    scene_mesh: Mesh,
    datamodule: SceneDataModule,
    eval_dir: str,
    output_dir: Path,
    backend: str,
    face_test: str = "faces",
) -> dict:
    """The DTU protocol on the exported mesh: SparseNeuS cleaning with the training views' masks, the
    cleaned mesh written to ``mesh/mesh_dtu_clean.ply`` (millimetres), then DTUeval-python's Chamfer
    against the official files in ``eval_dir``. Returns ``dtu/*`` scores."""
    from sparsecraft.eval.dtu import evaluate_dtu
    from sparsecraft.eval.dtu_clean import clean_dtu_mesh
    from sparsecraft.export.mesh import Mesh, write_mesh_atomic
    from sparsecraft.scene.dtu import scan_number

    train = datamodule.train_scene
    if train.masks is None:
        raise ConfigError("evaluation.dtu_eval_dir needs the object masks of the training views (mask/)")
    scan = scan_number(datamodule.scan, datamodule.root)
    if scan is None:
        raise ConfigError(
            f"evaluation.dtu_eval_dir is set but the scan number is unknown: set data.scan "
            f"(the folder {datamodule.root!r} holds no 'scan<N>')"
        )
    projections = (train.intrinsics @ train.scene_to_camera[:, :3, :]).double().numpy()
    cleaned = clean_dtu_mesh(
        scene_mesh.vertices,
        scene_mesh.faces,
        [mask.numpy() for mask in train.masks],
        projections,
        train.scene_to_world.double().numpy(),
        backend=backend,
        face_test=face_test,
    )
    if len(cleaned.faces):
        write_mesh_atomic(
            Mesh(cleaned.vertices.astype("float32"), cleaned.faces),
            output_dir / "mesh" / "mesh_dtu_clean.ply",
        )
    scores = evaluate_dtu((cleaned.vertices, cleaned.faces), scan, eval_dir)
    metrics = {f"dtu/{key}": float(value) for key, value in scores.items()}
    metrics.update({f"dtu/clean_{key}": int(value) for key, value in cleaned.stats.items()})
    metrics["dtu/scan"] = scan
    return metrics


def print_summary(metrics: dict, output_dir: Path) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"sparsecraft: {output_dir}")
    table.add_column("metric")
    table.add_column("value", justify="right")
    notes = []
    for key in sorted(metrics):
        value = metrics[key]
        if key.endswith("_unavailable"):  # a reason, kept in metrics.json for the reports
            name = key.rpartition("/")[2].removesuffix("_unavailable")
            notes.append(f"{name} not computed: {value}")
            continue
        table.add_row(key, f"{value:.4f}" if isinstance(value, float) else str(value))
    console = Console()
    console.print(table)
    for note in notes:
        console.print(f"warning: {note}")
    mesh = metrics.get("mesh/path")
    if mesh and mesh != "none":
        console.print(f"mesh:        {mesh}")
    console.print(f"metrics:     {output_dir / 'metrics.json'}")
    if (output_dir / "tb").is_dir():
        console.print(f"TensorBoard: tensorboard --logdir {output_dir / 'tb'}")
    console.print(f"viewer:      python -m sparsecraft.view {output_dir}")


@functools.lru_cache(maxsize=16)
def plain_experiment(group_choices: tuple[str, ...]) -> DictConfig:
    """The config ``group_choices`` compose without overlays or values (read-only). Both the preset's
    rescaling and the value check need it, and a Hydra composition costs ~0.25 s on a CPU; cached for the
    process, since the config files do not change under a run (or a sweep's jobs)."""
    from hydra import compose

    composed = compose(config_name="config", overrides=list(group_choices))
    OmegaConf.set_readonly(composed, True)
    return composed


def train(cfg: DictConfig) -> dict:
    from hydra.core.hydra_config import HydraConfig

    hydra_config = HydraConfig.get()
    choices = dict(hydra_config.runtime.choices)
    task = list(hydra_config.overrides.task)
    cfg = apply_overlays(cfg, choices, task, lambda overrides: plain_experiment(tuple(overrides)))
    check_values(cfg, plain_experiment(tuple(plain_group_choices(task, set(choices)))))
    with cpu_threads(cfg.get("num_threads")), RunProgress(run_stages(cfg)):
        log.info("torch CPU threads: %d", torch.get_num_threads())
        return _train(cfg, hydra_config)


def run_stages(cfg: DictConfig) -> tuple[str, ...]:
    """The stages this run goes through, in order (the names of ``sparsecraft.progress.STAGES``)."""
    wanted = {
        "cues": bool(cfg.get("mvs")) and "_target_" in cfg.mvs,
        "training": bool(cfg.fit),
        "mesh": bool(cfg.export_mesh) and bool((cfg.get("callbacks") or {}).get("mesh_export")),
        "test views": bool(cfg.test),
    }
    return tuple(stage for stage in STAGES if wanted[stage])


def interrupted(trainer: L.Trainer, last: Path, signal_name: str, save: bool) -> Interrupted:
    """The error that ends a run stopped by a signal, after writing ``last`` (during training)."""
    import signal

    if save:
        trainer.save_checkpoint(last)
    where = "training" if save else "testing"
    return Interrupted(
        f"{signal_name} during {where} at step {trainer.global_step}: checkpoint {last} "
        f"{'written' if save else 'kept'}; the same command resumes",
        128 + int(getattr(signal, signal_name)),
    )


def _train(cfg: DictConfig, hydra_config: HydraConf) -> dict:
    output_dir = Path(hydra_config.runtime.output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(output_dir)
    last = output_dir / "checkpoints" / "last.ckpt"
    evaluates_only = not cfg.fit and bool(cfg.test or cfg.export_mesh)
    if evaluates_only and not (cfg.resume and last.exists()):
        reason = "resume=false" if last.exists() else "there is none"
        raise ConfigError(
            f"fit=false evaluates the run's checkpoint {last}, but {reason}: point hydra.run.dir at a "
            "trained run (with resume=true), or train it (fit=true)"
        )
    # Imported after the checks above, which then answer without Lightning's ~3 s import.
    import lightning as L

    from sparsecraft.callbacks.checkpoint_io import check_checkpoint

    device = run_device(cfg.trainer.get("accelerator", "auto"))
    for note in resolve_for_device(cfg, device):
        log.info(note)
    configure_matmul_precision(device)
    resolved = OmegaConf.to_container(cfg, resolve=True)
    saved_state = None
    if cfg.resume and last.exists():
        check_resumable(output_dir, resolved)
        saved_state = check_checkpoint(last)
    atomic_write_text(output_dir / "config.yaml", OmegaConf.to_yaml(resolved))
    L.seed_everything(cfg.seed, workers=True)
    started = time.time()
    datamodule, system, trainer, callbacks = build(cfg)
    datamodule.setup("fit")
    scene_to_world = datamodule.train_scene.scene_to_world.tolist()
    write_json_atomic(
        output_dir / "scene.json", {"scene_to_world": scene_to_world, "name": datamodule.train_scene.name}
    )
    checkpoint = str(last) if cfg.resume and last.exists() else None
    if evaluates_only:
        load_trained_weights(system, saved_state, last)
    elif checkpoint:
        log.info("resuming from %s", checkpoint)
    timings = {"time/setup_s": time.time() - started}
    if cfg.fit:
        fit_started = time.time()
        run_stage(trainer, last, True, trainer.fit, system, datamodule=datamodule, ckpt_path=checkpoint)
        timings["time/fit_s"] = time.time() - fit_started
    metrics: dict = {"global_step": system.trained_steps}
    if cfg.test:
        test_started = time.time()
        run_stage(trainer, last, False, trainer.test, system, datamodule=datamodule, verbose=False)
        metrics.update(system.test_summary())
        timings["time/test_s"] = time.time() - test_started
    exporter = callbacks.get("mesh_export")
    if cfg.export_mesh and exporter is not None:
        mesh_started = time.time()
        if exporter.scene_mesh is None:
            exporter.export(system, datamodule)
        metrics.update(mesh_metrics(exporter.scene_mesh, datamodule, cfg.chamfer_samples))
        metrics["mesh/path"] = str(exporter.world_path) if exporter.world_path else "none"
        evaluation = cfg.get("evaluation") or {}
        if evaluation.get("dtu_eval_dir") and exporter.scene_mesh is None:
            metrics["dtu/scores_unavailable"] = "the SDF has no zero crossing: no mesh to score"
        elif evaluation.get("dtu_eval_dir"):
            metrics.update(
                dtu_metrics(
                    exporter.scene_mesh,
                    datamodule,
                    evaluation.dtu_eval_dir,
                    output_dir,
                    evaluation.get("ray_backend", "auto"),
                    evaluation.get("face_test", "faces"),
                )
            )
        timings["time/mesh_metrics_s"] = time.time() - mesh_started
    metrics.update(timings)
    metrics["time/total_s"] = time.time() - started
    write_json_atomic(output_dir / "metrics.json", metrics)
    print_summary(metrics, output_dir)
    return metrics


def run_stage(
    trainer: L.Trainer, last: Path, save: bool, stage: Callable[..., object], *args: Any, **kwargs: Any
) -> None:
    """``stage(*args, **kwargs)``, a Lightning stage (``trainer.fit`` or ``trainer.test``); SIGTERM or
    Ctrl-C during it ends the run with one line, after writing ``last`` when ``save`` (training)."""
    from lightning.pytorch.utilities.exceptions import SIGTERMException

    try:
        stage(*args, **kwargs)
    except SIGTERMException:
        raise interrupted(trainer, last, "SIGTERM", save=save) from None
    if trainer.interrupted:  # Lightning turns Ctrl-C into a graceful end of the stage
        raise interrupted(trainer, last, "SIGINT", save=save)


def load_trained_weights(system: SparseCraftSystem, state: dict[str, Any], checkpoint: Path) -> None:
    """fit=false: the run evaluates (tests, exports) the weights of its folder's checkpoint ``state``
    (read by ``check_checkpoint``), which ``trainer.test`` alone would not load, so they load here, with
    the step the schedules read."""
    system.on_load_checkpoint(state)
    system.load_state_dict(state["state_dict"])
    log.info("evaluating %s (step %d) without training", checkpoint, system.trained_steps)


@hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="config")
def hydra_main(cfg: DictConfig) -> float | None:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    try:
        metrics = train(cfg)
    except SparseCraftError as error:
        message = error_line(error)
        print(message, file=sys.stderr)
        if HydraConfig.get().mode == RunMode.MULTIRUN:
            # One failed job of a sweep is recorded in its folder; the other jobs still run.
            output_dir = Path(HydraConfig.get().runtime.output_dir)
            atomic_write_text(output_dir / "error.txt", message + "\n")
            return None
        sys.exit(getattr(error, "exit_code", 2))
    return metrics.get("test/psnr")


def main() -> None:
    """The command. A misspelt key or group choice ends like the run's own errors, with one line and
    exit status 2, where Hydra would print several lines and exit 1 (a run folder that cannot be
    written ends so in ``config.RunFolderCheck``)."""
    from hydra.errors import CompactHydraException

    asked = os.environ.get("HYDRA_FULL_ERROR")
    os.environ["HYDRA_FULL_ERROR"] = "1"  # Hydra then raises its errors instead of printing them
    try:
        hydra_main()
    except CompactHydraException as error:
        if asked == "1":  # the user asked for Hydra's full report
            raise
        print(error_line(hydra_error_message(error)), file=sys.stderr)
        sys.exit(2)
    finally:
        if asked is None:
            os.environ.pop("HYDRA_FULL_ERROR", None)
        else:
            os.environ["HYDRA_FULL_ERROR"] = asked


if __name__ == "__main__":
    main()
