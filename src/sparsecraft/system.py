"""SparseCraftSystem: the LightningModule. It orchestrates the pure functions of ``losses``, the model's
rendering and the optimiser; schedules and progress live in typed objects and callbacks."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any

import lightning as L
import torch

from sparsecraft import losses as loss_terms
from sparsecraft.errors import ConfigError, NonFiniteError
from sparsecraft.eval.image_metrics import psnr as psnr_metric
from sparsecraft.model import SparseCraftModel, ViewRender
from sparsecraft.render.opacity import cos_anneal_ratio as cos_anneal
from sparsecraft.render.renderer import next_train_ray_count
from sparsecraft.render.rng import TRAINING_STREAM, random_uniform, step_generator
from sparsecraft.schedules import (
    ConstantSchedule,
    ConstantThenExponentialLR,
    WarmupThenExponentialLR,
    WeightSchedule,
)

if TYPE_CHECKING:
    from lightning.pytorch.utilities.types import STEP_OUTPUT

    from sparsecraft.mvs.pairs import CuePairs
    from sparsecraft.scene.scene import Scene

log = logging.getLogger(__name__)

TAYLOR_FORMS = ("scalar", "projection")


def _zero() -> ConstantSchedule:
    return ConstantSchedule(0.0)


@dataclass
class LossWeights:
    """A weight schedule per loss term; a term whose weight is 0 at a step is not computed."""

    rgb: WeightSchedule = field(default_factory=lambda: ConstantSchedule(1.0))
    eikonal: WeightSchedule = field(default_factory=lambda: ConstantSchedule(0.1))
    specular: WeightSchedule = field(default_factory=_zero)
    taylor_q: WeightSchedule = field(default_factory=_zero)
    taylor_p: WeightSchedule = field(default_factory=_zero)
    mvs_colour: WeightSchedule = field(default_factory=_zero)
    sdf_zero: WeightSchedule = field(default_factory=_zero)
    normal: WeightSchedule = field(default_factory=_zero)
    mask: WeightSchedule = field(default_factory=_zero)

    def at(self, step: int) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)(step)) for f in fields(self)}


@dataclass
class OptimizerSettings:
    """AdamW settings; weight decay is explicit per group (method.md decision 0.4)."""

    lr: float = 0.01
    variance_lr: float = 0.001
    betas: tuple[float, float] = (0.9, 0.99)
    eps: float = 1e-15
    weight_decay: float = 0.01
    variance_weight_decay: float = 0.01
    # torch's fused AdamW kernel: one pass per parameter instead of ~10 elementwise ops over it (the hash
    # tables hold millions of entries). None: wherever it exists (float tensors on the CPU and CUDA).
    fused: bool | None = None


@dataclass
class RayBudget:
    """Rays per step: start at ``initial_rays`` and adapt toward ``target_samples`` samples per step
    (default initial_rays * (samples per ray + background samples)), capped at ``max_rays``."""

    initial_rays: int = 256
    max_rays: int = 1024
    target_samples: int | None = None
    dynamic: bool = True


def all_finite(tensors: list[torch.Tensor]) -> bool:
    """True when no tensor of the list holds a NaN or an infinity (one norm per tensor)."""
    if not tensors:
        return True
    return bool(torch.stack(torch._foreach_norm(tensors)).isfinite().all())


def reshape_optimizer_state(optimizer_state: dict[str, Any], parameters: list[torch.Tensor]) -> None:
    """Give each saved per-parameter state tensor (Adam's moments) its parameter's shape where only the
    layout differs: a hash table saved flat by tcnn and resumed as the torch grid's (N, F), or back.

    optimizer_state: a torch optimiser ``state_dict()`` (modified in place); parameters: the optimiser's
    parameters in the order of its groups.
    """
    for index, state in optimizer_state.get("state", {}).items():
        if not isinstance(index, int) or index >= len(parameters):
            continue
        parameter = parameters[index]
        for key, value in state.items():
            relaid = torch.is_tensor(value) and value.dim() > 0 and value.shape != parameter.shape
            if relaid and value.numel() == parameter.numel():
                state[key] = value.reshape(parameter.shape)


def _refresh_num_rays(module: SparseCraftSystem, incompatible_keys: object) -> None:
    """Keep the Python ray count in step with a loaded ``train_num_rays`` buffer."""
    del incompatible_keys
    module.num_rays = int(module.train_num_rays)


class SparseCraftSystem(L.LightningModule):
    def __init__(
        self,
        model: SparseCraftModel,
        losses: LossWeights,
        optimizer: OptimizerSettings,
        lr_schedule: ConstantThenExponentialLR | WarmupThenExponentialLR,
        rays: RayBudget,
        eikonal_uniform_points: int = 4096,
        taylor_form: str = "projection",
        taylor_pairs: int = 5000,
        cos_anneal_steps: int | None = None,
        random_background: bool = True,
        max_nonfinite_steps: int = 20,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if taylor_form not in TAYLOR_FORMS:
            raise ConfigError(f"system.taylor_form must be one of {TAYLOR_FORMS}, got {taylor_form!r}")
        self.model = model
        self.losses = losses
        self.optimizer_settings = optimizer
        self.lr_schedule = lr_schedule
        self.rays = rays
        self.eikonal_uniform_points = eikonal_uniform_points
        self.taylor_form = taylor_form
        self.taylor_pairs = taylor_pairs
        self.cos_anneal_steps = cos_anneal_steps
        self.random_background = random_background
        # Every draw of a training step comes from step_generator(seed, step): resumes are exact.
        self.seed = int(seed)
        # A step whose loss or gradient is non-finite is skipped; this many in a row stop the run.
        self.max_nonfinite_steps = max_nonfinite_steps
        self.nonfinite_streak = 0
        self.nonfinite_since = 0
        self.skipped_steps = 0
        # Checkpointed so that a resumed run continues with the same ray count; ``num_rays`` is its
        # Python copy, read every step without a host sync.
        self.register_buffer("train_num_rays", torch.tensor(rays.initial_rays, dtype=torch.long))
        self.num_rays = int(rays.initial_rays)
        self.register_load_state_dict_post_hook(_refresh_num_rays)
        # The weighted loss terms of the step in flight, read only when its gradient is non-finite.
        self.step_terms: dict[str, torch.Tensor] = {}
        self.ray_sampler = None
        self.taylor_pool = None
        self.test_results: list[dict] = []
        # The step of the last checkpoint loaded: what the schedules read when a run only evaluates one
        # (fit=false), where the trainer's own step stays 0.
        self.restored_step = 0

    # ------------------------------------------------------------- wiring
    def setup(self, stage: str) -> None:
        datamodule = getattr(self.trainer, "datamodule", None)
        if datamodule is not None:
            self.ray_sampler = datamodule.ray_sampler
            self.taylor_pool = datamodule.taylor_pool

    def on_fit_start(self) -> None:
        if self.ray_sampler is not None:
            self.ray_sampler.to(self.device)

    @property
    def target_samples(self) -> int:
        if self.rays.target_samples is not None:
            return self.rays.target_samples
        per_ray = self.model.num_samples_per_ray
        if self.model.background_field is not None:
            per_ray += self.model.background_samples
        return self.rays.initial_rays * per_ray

    @property
    def logs_this_step(self) -> bool:
        """Whether the logger writes at the current global step (every ``trainer.log_every_n_steps``).
        Scalars are logged only then: under cProfile, 408 self.log calls took 0.48 s of the 8.3 s of 100
        demo steps, since each walks Lightning's result collection."""
        return self.global_step % self.trainer.log_every_n_steps == 0

    @property
    def trained_steps(self) -> int:
        """The optimiser steps behind the weights: the trainer's, or a loaded checkpoint's."""
        return max(int(self.global_step), self.restored_step)

    def current_cos_anneal_ratio(self) -> float:
        end = self.cos_anneal_steps if self.cos_anneal_steps is not None else self.trainer.max_steps
        return cos_anneal(self.trained_steps, end)

    # ----------------------------------------------------------- training
    def training_step(self, batch: torch.Tensor, batch_idx: int) -> torch.Tensor:
        step = self.global_step
        weights = self.losses.at(step)
        generator = step_generator(self.seed, step, TRAINING_STREAM)
        rays = self.ray_sampler.sample(self.num_rays, generator)
        if self.random_background:
            background = random_uniform((3,), self.device, torch.float32, generator)
        else:
            background = torch.zeros(3, device=self.device)
        # The eikonal and Taylor points are drawn first so that their geometry comes from the render's
        # one call of the SDF field (render_rays' extra_points).
        eikonal_points = None
        if weights["eikonal"] > 0 and self.eikonal_uniform_points > 0:
            unit = random_uniform((self.eikonal_uniform_points, 3), self.device, torch.float32, generator)
            eikonal_points = (unit * 2 - 1) * self.model.radius
        cue_terms = ("taylor_q", "taylor_p", "mvs_colour", "sdf_zero", "normal")
        pairs = None
        if self.taylor_pool is not None and any(weights[k] > 0 for k in cue_terms):
            pairs = self.taylor_pool.sample(self.taylor_pairs, device=self.device, generator=generator)
        extra = [eikonal_points] if eikonal_points is not None else []
        if pairs is not None:
            extra += [pairs.query, pairs.point]
        out = self.model.render(
            rays.origins,
            rays.directions,
            cos_anneal_ratio=self.current_cos_anneal_ratio(),
            background_color=background,
            stratified=True,
            generator=generator,
            extra_points=torch.cat(extra) if extra else None,
        )
        n_eikonal = 0 if eikonal_points is None else eikonal_points.shape[0]
        # With masks the target outside them must be the colour an empty pixel renders, the step's
        # background: data.use_masks=true with the system's random background (no protocol=masked)
        # would otherwise ask for black through a random background, which no geometry can give.
        target = rays.target_on(background)
        terms: dict[str, torch.Tensor] = {"rgb": loss_terms.rgb_l1(out.rgb, target)}
        if weights["eikonal"] > 0:
            gradients = [out.sample_gradients]
            if eikonal_points is not None:
                gradients.append(out.extra_geometry[1][:n_eikonal])
            terms["eikonal"] = loss_terms.eikonal(torch.cat(gradients))
        if weights["mask"] > 0:
            if rays.mask is None:
                raise ConfigError(
                    "system.losses.mask is > 0 but the training rays carry no mask: set data.use_masks=true "
                    "(with a scene that has masks) or the mask weight to 0"
                )
            terms["mask"] = loss_terms.mask_bce(out.opacity, rays.mask)
        specular = out.sample_colours.get("specular_logit")
        if weights["specular"] > 0 and specular is not None:
            terms["specular"] = loss_terms.specular_regulariser(specular)
        if pairs is not None:
            pair_geometry = tuple(value[n_eikonal:] for value in out.extra_geometry)
            terms.update(self.cue_losses(weights, pairs, pair_geometry))

        weighted = {name: weights[name] * value for name, value in terms.items()}
        loss = sum(weighted.values())
        # No finiteness test here (a host sync on CUDA every step): a non-finite loss gives non-finite
        # gradients, which on_before_optimizer_step catches; it names the term from step_terms.
        self.step_terms = {name: value.detach() for name, value in weighted.items()}
        if self.logs_this_step:
            self.log("train/loss", loss.detach(), prog_bar=True, on_step=True)
            for name, value in terms.items():
                self.log(f"train/{name}", value.detach(), on_step=True)
            psnr = -10 * torch.log10(((out.rgb - target) ** 2).mean().detach())
            self.log("train/psnr", psnr, prog_bar=True)
            self.log("train/inv_s", self.model.inv_s.detach(), on_step=True)
            self.log("train/num_rays", float(self.num_rays), on_step=True)
            self.log("train/num_samples", float(out.num_samples), on_step=True)

        if self.rays.dynamic:
            # num_samples counts foreground and background samples, like the target.
            self.num_rays = next_train_ray_count(
                self.num_rays, out.num_samples, self.target_samples, self.rays.max_rays
            )
            self.train_num_rays.fill_(self.num_rays)
        return loss

    def skip_nonfinite_step(self, what: str) -> None:
        """Count a skipped step (on_before_optimizer_step has dropped its gradients, so the optimiser step
        Lightning still makes, counted in global_step, changes nothing); stop with NonFiniteError after
        ``max_nonfinite_steps`` in a row."""
        self.nonfinite_streak += 1
        self.skipped_steps += 1
        step = self.global_step
        if self.nonfinite_streak == 1:
            self.nonfinite_since = step
            log.warning("step %d: %s is non-finite, step skipped", step, what)
        if self.nonfinite_streak >= self.max_nonfinite_steps:
            raise NonFiniteError(
                f"steps {self.nonfinite_since} to {step}: {what} non-finite in all of them (skipped); "
                f"{self.last_checkpoint_note()}; lower system.optimizer.lr, or raise "
                "system.max_nonfinite_steps"
            )
        return None

    def last_checkpoint_note(self) -> str:
        callback = getattr(self.trainer, "checkpoint_callback", None)
        last = getattr(callback, "last_model_path", "") or ""
        return f"the last good checkpoint {last} is kept" if last else "no checkpoint was written yet"

    def on_before_optimizer_step(self, optimizer: torch.optim.Optimizer) -> None:
        gradients = [
            p.grad for group in optimizer.param_groups for p in group["params"] if p.grad is not None
        ]
        if not gradients:  # a loss that reaches no parameter: nothing to test or apply
            return
        if all_finite(gradients):
            self.nonfinite_streak = 0
            return
        # Parameters without a gradient are left alone by the optimiser: the step is skipped.
        for group in optimizer.param_groups:
            for parameter in group["params"]:
                parameter.grad = None
        bad = [name for name, value in self.step_terms.items() if not bool(torch.isfinite(value))]
        self.skip_nonfinite_step(f"loss term {bad[0]!r}" if bad else "a gradient")

    def on_train_batch_end(self, outputs: STEP_OUTPUT, batch: torch.Tensor, batch_idx: int) -> None:
        # Finite gradients keep AdamW's update finite (|update| <= lr), so the parameters are checked on
        # the logging steps only (a host sync on CUDA); the checkpoint writer checks every state it saves.
        if not self.logs_this_step:
            return
        if not all_finite([p.detach() for p in self.parameters()]):
            raise NonFiniteError(
                f"step {self.global_step}: the parameters became non-finite after an optimiser step; "
                f"{self.last_checkpoint_note()}; lower system.optimizer.lr"
            )
        if self.skipped_steps:
            self.log("train/skipped_steps", float(self.skipped_steps), on_step=True)

    def cue_losses(
        self,
        weights: dict[str, float],
        pairs: CuePairs,
        geometry: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    ) -> dict[str, torch.Tensor]:
        """Taylor, MVS-colour and direct-supervision terms on pairs (q, p) drawn from the pool.

        geometry: the SDF field's (sdf (2n,), gradient (2n, 3), feature (2n, F)) at cat([q, p]).
        """
        q, p, normal_p, colour_p = pairs.query, pairs.point, pairs.normal, pairs.colour
        n = q.shape[0]
        sdf, gradient, feature = geometry
        sdf_q, sdf_p = sdf[:n], sdf[n:]
        grad_q, grad_p = gradient[:n], gradient[n:]
        terms = {}
        if weights["taylor_q"] > 0:
            if self.taylor_form == "scalar":
                terms["taylor_q"] = loss_terms.taylor_q_scalar(sdf_q, grad_q, q, p)
            else:
                terms["taylor_q"] = loss_terms.taylor_q_projection(sdf_q, grad_q, q, p)
        if weights["taylor_p"] > 0:
            if self.taylor_form == "scalar":
                terms["taylor_p"] = loss_terms.taylor_p_scalar(sdf_q, grad_p, normal_p, q, p)
            else:
                terms["taylor_p"] = loss_terms.taylor_p_projection(sdf_q, normal_p, q, p)
        if weights["mvs_colour"] > 0:
            diffuse = self.model.radiance_field.diffuse_rgb(feature[n:])
            terms["mvs_colour"] = loss_terms.mvs_colour_l1(diffuse, colour_p)
        if weights["sdf_zero"] > 0:
            terms["sdf_zero"] = loss_terms.sdf_zero_at_points(sdf_p)
        if weights["normal"] > 0:
            terms["normal"] = loss_terms.normal_alignment(grad_p, normal_p)
        return terms

    # -------------------------------------------------------- evaluation
    def render_view(self, scene: Scene, index: int) -> ViewRender:
        """Render view ``index`` of ``scene`` (a Scene on any device) as full images on this device, on
        the datamodule's evaluation background, with its evaluation target as ``gt`` and the view's name."""
        datamodule = self.trainer.datamodule
        background = datamodule.mask_background if datamodule.use_masks else 0.0
        out = self.model.render_camera(
            scene.intrinsics[index],
            scene.scene_to_camera[index],
            scene.height,
            scene.width,
            cos_anneal_ratio=self.current_cos_anneal_ratio(),
            background_color=torch.full((3,), background, device=self.device),
            between_chunks=self.stop_on_sigterm,
        )
        bad = int((~torch.isfinite(out.rgb)).any(dim=-1).sum())
        if bad:
            raise NonFiniteError(
                f"view {scene.names[index]}: {bad} rendered pixels are non-finite at step "
                f"{self.trained_steps} (the network diverged); lower system.optimizer.lr"
            )
        out.rgb = out.rgb.clamp(0, 1)
        out.gt = datamodule.evaluation_target(scene, index).to(self.device)
        out.name = scene.names[index]
        return out

    def stop_on_sigterm(self) -> None:
        """Stop a view's render within a chunk of SIGTERM (Lightning checks only between views, and one
        view of a large network takes minutes on a CPU)."""
        from lightning.pytorch.utilities.exceptions import SIGTERMException

        if getattr(self._trainer, "received_sigterm", False):
            raise SIGTERMException

    def validation_step(self, batch: torch.Tensor, batch_idx: int) -> ViewRender:
        scene = self.trainer.datamodule.val_scene
        index = int(batch[0])
        out = self.render_view(scene, index)
        value = psnr_metric(out.rgb, out.gt)
        self.log("val/psnr", float(value), on_epoch=True, batch_size=1)
        if scene.masks is not None:
            # The figure the masked tables report, so its course over training can be read off.
            masked = float(psnr_metric(out.rgb, out.gt, scene.masks[index].to(self.device)))
            self.log("val/masked_psnr", masked, on_epoch=True, batch_size=1)
        return out

    def test_step(self, batch: torch.Tensor, batch_idx: int) -> ViewRender:
        from sparsecraft.eval.image_metrics import image_metrics

        datamodule = self.trainer.datamodule
        scene = datamodule.test_scene
        index = int(batch[0])
        out = self.render_view(scene, index)
        mask = None if scene.masks is None else scene.masks[index].to(self.device)
        metrics = image_metrics(out.rgb, out.gt, mask=mask, lpips_model=datamodule.lpips_model)
        if datamodule.lpips_model is None:
            metrics["lpips_unavailable"] = datamodule.lpips_unavailable
        metrics["view"] = int(scene.view_ids[index])
        self.test_results.append(metrics)
        return out

    def on_test_epoch_start(self) -> None:
        self.test_results = []
        lpips_model = getattr(self.trainer.datamodule, "lpips_model", None)
        if lpips_model is not None:  # VGG on the renders' device, not the images moved to the CPU
            lpips_model.to(self.device)

    def test_summary(self) -> dict[str, float]:
        """Mean of every numeric per-view test metric, prefixed ``test/``."""
        summary: dict[str, float] = {}
        if not self.test_results:
            return summary
        keys = [k for k, v in self.test_results[0].items() if isinstance(v, (int, float)) and k != "view"]
        for key in keys:
            values = [r[key] for r in self.test_results if isinstance(r.get(key), (int, float))]
            summary[f"test/{key}"] = float(sum(values) / len(values))
        for key, value in self.test_results[0].items():
            if isinstance(value, str):
                summary[f"test/{key}"] = value
        return summary

    # -------------------------------------------------------- optimiser
    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self.restored_step = int(checkpoint.get("global_step", 0))
        # Called before the optimiser exists: its parameters, in order, are those of parameter_groups.
        parameters = [p for group in self.parameter_groups() for p in group["params"]]
        for optimizer_state in checkpoint.get("optimizer_states", []):
            reshape_optimizer_state(optimizer_state, parameters)

    def parameter_groups(self) -> list[dict[str, Any]]:
        """AdamW's parameter groups: one per field and one for the variance, with their lr and decay."""
        settings = self.optimizer_settings
        groups = []
        for name in ("sdf_field", "radiance_field", "background_field"):
            module = getattr(self.model, name)
            if module is not None:
                groups.append(
                    {
                        "params": list(module.parameters()),
                        "lr": settings.lr,
                        "weight_decay": settings.weight_decay,
                        "name": name,
                    }
                )
        groups.append(
            {
                "params": [self.model.variance],
                "lr": settings.variance_lr,
                "weight_decay": settings.variance_weight_decay,
                "name": "variance",
            }
        )
        return groups

    def configure_optimizers(self) -> dict[str, Any]:
        settings = self.optimizer_settings
        groups = self.parameter_groups()
        fused = settings.fused
        if fused is None:
            fused = all(
                p.dtype.is_floating_point and p.device.type in ("cpu", "cuda")
                for g in groups
                for p in g["params"]
            )
        optimizer = torch.optim.AdamW(groups, betas=tuple(settings.betas), eps=settings.eps, fused=fused)
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, self.lr_schedule)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}
