"""Memory of a training step and of an evaluation call, by arithmetic, checked against a measurement.

    python experiments/memory_estimate.py [--device cpu|cuda] [--check-samples 16384]

The arithmetic counts the bytes of the tensors the code keeps for the backward (training) or holds at
once (evaluation), per SDF point, per hash level and per ray sample (see the ``*_BYTES`` constants and
``grid_bytes_per_point``), for the DTU configuration (32 levels, 2^19 entries, 1024 samples per ray,
278,528 samples per step, ``model.eval_max_samples`` per evaluation call) and each hash grid backend.
The check runs one real training step and one evaluation call of the same model at a size this
machine holds and compares the estimate with the measured peak: ``torch.cuda.max_memory_allocated``
on CUDA; on the CPU the rise of the process's peak resident memory (``VmHWM``, reset through
``/proc/self/clear_refs``) in a child process whose allocator returns freed blocks at once.

Results: ``experiments/results/memory.json`` and ``memory.md``; the table also goes into ``speed.md``
(its "Memory" section) when that file exists.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
SECTION = "## Memory (arithmetic, DTU config)"

FLOAT, INDEX64 = 4, 8
# Per SDF point, levels aside, in training: the MLP's saved input (xyz + features), its hidden layer's
# pre-activation and activation (64 each), the 13 output channels and the 16-channel geometry feature.
SDF_MLP_SAVED = (3 + 64 + 64 + 13 + 16) * FLOAT
# Per foreground ray sample in training, fields aside: packed sample layout (t0, t1, ray index), positions,
# directions, the FD gradient and normal, the opacity terms, float64 transmittance, the weights, and the
# radiance MLPs (diffuse 16 -> 3x64 -> 3, specular 44 -> 3x64 -> 1: inputs and ReLU outputs saved).
RENDER_SAVED = (
    (2 * 4 + 8) + 5 * 3 * FLOAT + 8 * FLOAT + 5 * 8 + ((16 + 3 * 64 * 2) + (44 + 3 * 64 * 2)) * FLOAT
)
# Per background sample: its positions, contraction, density MLP (16 levels' features -> 64 -> 8) and
# colour MLP (8 + 25 SH -> 3x64 -> 3), saved as above.
BACKGROUND_MLP_SAVED = (3 * 3 + 64 * 2 + 8 + 33 + 3 * 64 * 2 + 3) * FLOAT


def grid_peak_per_point(backend: str, levels: int, features: int, cuda: bool) -> int:
    """Bytes per point held at once inside one hash grid call (forward, with or without autograd).

    torch encoder, per level: the (3, P) positions, cells, fractions (float) and int64 corners (60 B);
    8 corner indices (int64 on the CPU, int32 on CUDA); 2x3 axis weights and 8 trilinear weights
    (56 B); the gathered corner features (8F floats, the reshape is a view) and their weighted product
    (8F floats); the summed output (F floats). The fused and tcnn encoders hold only their output (F
    floats per level) and the MLP input's copy of it.
    """
    if backend == "torch":
        index = (4 if cuda else INDEX64) * 8
        return levels * (60 + index + 56 + 2 * 8 * features * FLOAT + features * FLOAT)
    return 2 * levels * features * FLOAT


def grid_saved_per_point(backend: str, levels: int, features: int, cuda: bool) -> int:
    """Bytes per point a training forward of the grid leaves for the backward: the torch encoder's corner
    indices and trilinear weights; the fused and tcnn encoders' output (tcnn also keeps its input)."""
    if backend == "torch":
        return levels * ((4 if cuda else INDEX64) * 8 + 8 * FLOAT)
    return levels * features * FLOAT + (12 if backend == "tcnn" else 0)


@dataclass
class Config:
    levels: int = 32
    features: int = 2
    log2_hashmap_size: int = 19
    background_levels: int = 16
    samples_per_step: int = 278_528  # initial_rays * (1024 + 64), the official target
    background_per_ray: int = 64
    rays: int = 256
    eikonal_points: int = 4096
    taylor_pairs: int = 5000
    eval_max_samples: int = 1 << 18


def table_bytes(config: Config) -> int:
    """One copy of the SDF and background hash tables (the DTU resolutions: 4 -> 2048 and 4 -> 64)."""
    from sparsecraft.fields.hash_grid import (
        grid_resolution,
        level_table_sizes,
        per_level_scale_from_resolutions,
        tcnn_level_scales,
    )

    entries = 0
    for levels, finest in ((config.levels, 2048), (config.background_levels, 64)):
        scale = per_level_scale_from_resolutions(4, finest, levels)
        resolutions = [grid_resolution(value) for value in tcnn_level_scales(levels, 4, scale)]
        entries += sum(level_table_sizes(resolutions, config.log2_hashmap_size))
    return entries * config.features * FLOAT


def training_step_bytes(config: Config, backend: str, cuda: bool) -> dict[str, int]:
    """Peak bytes of one training step, the larger of two moments, plus the parameters' copies:

    - inside the render call's hash grid forward, its 7 points per foreground sample (the largest call;
      the eikonal and Taylor-pair calls come after it);
    - at the start of the backward: what every call saved, plus the gradients of the tables.
    """
    background_samples = config.rays * config.background_per_ray
    foreground = config.samples_per_step - background_samples
    render_points = 7 * foreground
    all_points = render_points + 7 * config.eikonal_points + 7 * 2 * config.taylor_pairs
    render_forward = render_points * grid_peak_per_point(backend, config.levels, config.features, cuda)
    saved_per_point = grid_saved_per_point(backend, config.levels, config.features, cuda) + SDF_MLP_SAVED
    saved = all_points * saved_per_point + foreground * RENDER_SAVED
    background_grid = grid_saved_per_point(backend, config.background_levels, config.features, cuda)
    saved += background_samples * (background_grid + BACKGROUND_MLP_SAVED)
    # The backward frees each op's saved tensors as it passes it, so what it adds at its start is the
    # last op's gradients (small) and, dense from the first grid backward on, the tables' gradients.
    backward = table_bytes(config)
    return {
        "render_forward": render_forward,
        "saved": saved,
        "backward": backward,
        "peak": max(render_forward, saved + backward),
        "parameters": 3 * table_bytes(config),  # the tables and AdamW's two moments
    }


def eval_call_bytes(config: Config, backend: str, cuda: bool) -> dict[str, int]:
    """Peak bytes of one evaluation call of the fields on ``eval_max_samples`` samples (no autograd):
    the encoder's largest set for its 7 points per sample, the SDF MLP's input and hidden layer, the
    radiance MLPs' widest layers, and the parameters (no gradient)."""
    points = 7 * config.eval_max_samples
    encoder = points * grid_peak_per_point(backend, config.levels, config.features, cuda)
    mlp = points * (3 + config.levels * config.features + 2 * 64 + 16) * FLOAT
    radiance = config.eval_max_samples * (44 + 2 * 64) * FLOAT
    return {"encoder": encoder, "mlps": mlp + radiance, "parameters": table_bytes(config)}


def table(config: Config) -> list[dict]:
    rows = []
    for backend, device in (
        ("torch", "cpu"),
        ("fused", "cpu"),
        ("torch", "cuda"),
        ("fused", "cuda"),
        ("tcnn", "cuda"),
    ):
        cuda = device == "cuda"
        train = training_step_bytes(config, backend, cuda)
        evaluation = eval_call_bytes(config, backend, cuda)
        rows.append(
            {
                "backend": backend,
                "device": device,
                "train_step_gib": round((train["peak"] + train["parameters"]) / 2**30, 2),
                "train_render_forward_gib": round(train["render_forward"] / 2**30, 2),
                "train_saved_gib": round(train["saved"] / 2**30, 2),
                "eval_call_gib": round(sum(evaluation.values()) / 2**30, 2),
            }
        )
    return rows


# ----------------------------------------------------------------------------------------- measurement
def measure(backend: str, samples: int, levels: int, mode: str) -> dict:
    """One training step (mode 'train') or one evaluation call ('eval') of the DTU model with ``levels``
    levels and about ``samples`` foreground samples; returns the peak bytes above the start."""
    import torch
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    from sparsecraft.config import CONFIG_DIR

    cuda = torch.cuda.is_available() and os.environ.get("MEMORY_DEVICE", "cpu") == "cuda"
    device = torch.device("cuda" if cuda else "cpu")
    overrides = [
        "+experiment=dtu_3view",
        f"model.sdf_field.n_levels={levels}",
        f"model.sdf_field.backend={backend}",
    ]
    overrides.append(f"model.background_field.backend={backend}")
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    model = instantiate(cfg.model).to(device)
    torch.manual_seed(0)
    # Rays from a sphere of radius 3 toward points near the centre: about 600 of the 1024 steps each
    # cross the cube, all occupied (a fresh grid). Evaluation shades waves of 64 steps of every ray: with
    # samples / 64 rays one wave is one call of ``samples`` samples.
    rays = max(1, samples // 600 if mode == "train" else samples // 64)
    origins = torch.nn.functional.normalize(torch.randn(rays, 3, device=device), dim=-1) * 3.0
    targets = (torch.rand(rays, 3, device=device) - 0.5) * 0.5
    directions = torch.nn.functional.normalize(targets - origins, dim=-1)
    background = torch.zeros(3, device=device)
    start = peak_reset(device)
    if mode == "train":
        out = model.render(origins, directions, cos_anneal_ratio=1.0, background_color=background)
        loss = out.rgb.abs().mean() + (out.sample_gradients.norm(dim=-1) - 1).square().mean()
        eikonal = torch.rand(cfg.system.eikonal_uniform_points, 3, device=device) * 2 - 1
        loss = loss + (model.geometry(eikonal)[1].norm(dim=-1) - 1).square().mean()
        pairs = torch.rand(2 * cfg.system.taylor_pairs, 3, device=device) * 2 - 1
        loss = loss + model.geometry(pairs)[0].abs().mean()
        loss.backward()
        foreground = out.num_samples_foreground
    else:
        model.eval_termination = None
        model.eval_max_samples = samples
        with torch.no_grad():
            out = model.render_image(origins, directions, cos_anneal_ratio=1.0, background_color=background)
        foreground = samples  # the largest call: one wave of 64 steps of every ray
    peak = peak_read(device) - start
    return {"backend": backend, "mode": mode, "levels": levels, "rays": rays, "foreground": foreground,
            "measured_bytes": peak, "device": device.type}  # fmt: skip


def peak_reset(device) -> int:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        return torch.cuda.memory_allocated()
    Path("/proc/self/clear_refs").write_text("5")  # the peak resident size restarts from the current one
    return _status_bytes("VmRSS")


def peak_read(device) -> int:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize()
        return torch.cuda.max_memory_allocated()
    return _status_bytes("VmHWM")


def _status_bytes(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f"/proc/self/status has no {field}")


def measured_in_child(backend: str, samples: int, levels: int, mode: str, device: str) -> dict:
    """``measure`` in a fresh process: glibc then returns every block above 64 KiB to the system when it is
    freed, so the resident peak follows the tensors alive."""
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="65536", MALLOC_TRIM_THRESHOLD_="0", MEMORY_DEVICE=device)
    code = (
        "import json, sys; sys.path.insert(0, 'experiments'); import memory_estimate as m; "
        f"print(json.dumps(m.measure({backend!r}, {samples}, {levels}, {mode!r})))"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=env)
    if result.returncode != 0:
        raise RuntimeError(result.stderr.strip().splitlines()[-1])
    return json.loads(result.stdout.strip().splitlines()[-1])


def check(device: str, samples: int, levels: int) -> list[dict]:
    """Estimate against measurement for the backends that run here, at the measured sample counts."""
    rows = []
    backends = ["torch", "fused"] + (["tcnn"] if device == "cuda" else [])
    for backend in backends:
        for mode in ("train", "eval"):
            try:
                measured = measured_in_child(backend, samples, levels, mode, device)
            except RuntimeError as error:
                rows.append({"backend": backend, "mode": mode, "error": str(error)})
                continue
            cuda = device == "cuda"
            foreground = measured["foreground"]
            config = Config(levels=levels, rays=measured["rays"], eval_max_samples=foreground)
            config.samples_per_step = foreground + measured["rays"] * config.background_per_ray
            if mode == "train":  # no optimiser here, and the tables exist before the measurement
                estimate = training_step_bytes(config, backend, cuda)["peak"]
            else:
                parts = eval_call_bytes(config, backend, cuda)
                estimate = parts["encoder"] + parts["mlps"]
            rows.append(
                {
                    **measured,
                    "estimate_bytes": estimate,
                    "estimate_over_measured": round(estimate / max(measured["measured_bytes"], 1), 2),
                }
            )
    return rows


def markdown(dtu: list[dict], checks: list[dict], config: Config) -> str:
    lines = [
        SECTION,
        "",
        f"Per training step ({config.samples_per_step:,} samples, {config.rays} rays, 7 SDF points per "
        f"sample with finite differences) and per evaluation call ({config.eval_max_samples:,} samples, "
        "`model.eval_max_samples`), from `experiments/memory_estimate.py`'s arithmetic:",
        "",
        "| backend | device | train step GiB | in the render's grid forward | saved for backward "
        "| eval call GiB |",
        "|---|---|---|---|---|---|",
    ]
    for row in dtu:
        lines.append(
            f"| {row['backend']} | {row['device']} | {row['train_step_gib']} | "
            f"{row['train_render_forward_gib']} | {row['train_saved_gib']} | "
            f"{row['eval_call_gib']} |"
        )
    lines += ["", "Checked against a measured peak (same code path, smaller sample counts):", ""]
    lines += [
        "| backend | mode | device | levels | foreground samples | measured MiB | estimate MiB "
        "| estimate / measured |"
    ]
    lines += ["|---|---|---|---|---|---|---|---|"]
    for row in checks:
        if "error" in row:
            lines.append(f"| {row['backend']} | {row['mode']} | | | | error: {row['error']} | | |")
            continue
        lines.append(
            f"| {row['backend']} | {row['mode']} | {row['device']} | {row['levels']} "
            f"| {row['foreground']:,} | "
            f"{row['measured_bytes'] / 2**20:.0f} | {row['estimate_bytes'] / 2**20:.0f} | "
            f"{row['estimate_over_measured']} |"
        )
    return "\n".join(lines) + "\n"


def section_of(text: str) -> str:
    """The Memory section of a results file ('' when it has none), up to the next section."""
    if SECTION not in text:
        return ""
    rest = text[text.index(SECTION) :]
    following = rest.find("\n## ", len(SECTION))
    return rest if following < 0 else rest[: following + 1]


def replace_section(text: str, section: str) -> str:
    """``text`` with its Memory section replaced by ``section`` (appended when it has none)."""
    old = section_of(text)
    if not old:
        return text.rstrip("\n") + "\n\n" + section
    return text.replace(
        old, section.rstrip("\n") + "\n\n" if text.index(old) + len(old) < len(text) else section
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--check-samples", type=int, default=16384)
    parser.add_argument("--check-levels", type=int, default=32)
    parser.add_argument("--out-dir", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    sys.path.insert(0, str(ROOT / "src"))
    from sparsecraft.scene.io import atomic_write_text

    config = Config()
    dtu = table(config)
    checks = check(args.device, args.check_samples, args.check_levels)
    text = markdown(dtu, checks, config)
    print(text)
    payload = {"config": asdict(config), "dtu": dtu, "checks": checks}
    atomic_write_text(args.out_dir / f"memory_{args.device}.json", json.dumps(payload, indent=2))
    atomic_write_text(args.out_dir / f"memory_{args.device}.md", text)
    speed = args.out_dir / "speed.md"
    if speed.exists() and args.device == "cpu":
        atomic_write_text(speed, replace_section(speed.read_text(), text))
    return 1 if any("error" in row for row in checks) else 0


if __name__ == "__main__":
    sys.exit(main())
