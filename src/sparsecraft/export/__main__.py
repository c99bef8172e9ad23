"""``python -m sparsecraft.export <run_dir or checkpoint> [--resolution N] [--out PATH]``

Rebuilds the model from the run's resolved ``config.yaml``, loads the checkpoint (``last.ckpt`` of a run
directory by default), applies the progressive levels of the checkpoint's step, and writes the mesh in
the world frame (and the scene frame) as PLY.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from omegaconf import OmegaConf

from sparsecraft.cli import run_command
from sparsecraft.errors import CheckpointError, SparseCraftError

if TYPE_CHECKING:
    from sparsecraft.model import SparseCraftModel


def locate(target: str) -> tuple[Path, Path]:
    """(run_dir, checkpoint) for a run directory or a checkpoint file inside ``<run>/checkpoints/``."""
    path = Path(target)
    if path.is_dir():
        checkpoint = path / "checkpoints" / "last.ckpt"
        run_dir = path
    elif path.is_file():
        checkpoint = path
        run_dir = path.parent.parent if path.parent.name == "checkpoints" else path.parent
    else:
        raise CheckpointError(f"{path}: no such run directory or checkpoint")
    if not checkpoint.is_file():
        raise CheckpointError(f"{checkpoint}: checkpoint not found")
    if not (run_dir / "config.yaml").is_file():
        raise CheckpointError(f"{run_dir / 'config.yaml'}: the run's resolved config is missing")
    return run_dir, checkpoint


def load_model(run_dir: Path, checkpoint: Path, device: str = "cpu") -> tuple[SparseCraftModel, int]:
    """The SparseCraftModel of a run at the checkpoint's step, and that step."""
    from hydra.utils import instantiate

    cfg = OmegaConf.load(run_dir / "config.yaml")
    model = instantiate(cfg.model)
    state = torch.load(checkpoint, map_location=device, weights_only=False)
    weights = {k[len("model.") :]: v for k, v in state["state_dict"].items() if k.startswith("model.")}
    model.load_state_dict(weights)
    step = int(state.get("global_step", 0))
    progressive = instantiate(cfg.callbacks.progressive)
    background = None if progressive.background_levels is None else progressive.background_levels(step)
    model.set_progress(progressive.sdf_levels(step), background, progressive.eps_at(step))
    return model.to(device).eval(), step


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sparsecraft.export", description=__doc__.splitlines()[0])
    parser.add_argument("target", help="run directory or checkpoint file")
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--coarse-resolution", type=int, default=None)
    parser.add_argument("--out", type=Path, default=None, help="output PLY (world frame)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args(argv)
    return run_command("sparsecraft.export", lambda: export_meshes(args))


def export_meshes(args: argparse.Namespace) -> str:
    """Write the mesh of ``args.target`` in the world and the scene frame; returns the summary line."""
    from sparsecraft.callbacks.mesh_export import export_model_mesh
    from sparsecraft.export.mesh import write_mesh_atomic

    run_dir, checkpoint = locate(args.target)
    model, step = load_model(run_dir, checkpoint, args.device)
    mesh = export_model_mesh(model, args.resolution, args.coarse_resolution, args.device)
    if mesh.is_empty:
        raise SparseCraftError(f"{checkpoint}: the SDF has no zero crossing; nothing to export")
    scene_file = run_dir / "scene.json"
    if not scene_file.is_file():
        raise CheckpointError(f"{scene_file}: missing, so the world frame of this run is unknown")
    scene_to_world = np.asarray(json.loads(scene_file.read_text())["scene_to_world"])
    out = Path(args.out or run_dir / "mesh" / f"mesh_world_step{step}_res{args.resolution}.ply")
    write_mesh_atomic(mesh.transformed(scene_to_world), out)
    write_mesh_atomic(mesh, out.with_name(f"{out.stem}_scene.ply"))
    return f"{out}: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces (step {step})"


if __name__ == "__main__":
    sys.exit(main())
