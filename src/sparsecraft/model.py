"""SparseCraftModel: the fields, the occupancy grid and the learned variance, wired to the renderer.

It only composes: the maths is in ``fields/`` and ``render/``. No Lightning here.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from sparsecraft.errors import ConfigError
from sparsecraft.render.occupancy import OccupancyGrid, sdf_occupancy
from sparsecraft.render.renderer import RayRender, render_rays, render_rays_chunked


@dataclass
class ViewRender:
    """An evaluation render of a view (or any grid of rays): rgb (..., 3), foreground opacity (...),
    depth (...), normal (..., 3); the system adds the target image ``gt`` (..., 3) and the view's ``name``."""

    rgb: torch.Tensor
    opacity: torch.Tensor
    depth: torch.Tensor
    normal: torch.Tensor
    gt: torch.Tensor | None = None
    name: str | None = None


def marching_step(radius: float, samples_per_ray: int) -> float:
    """The constant marching step that puts ``samples_per_ray`` samples along the diagonal of the cube
    [-radius, radius]^3 (method.md s2)."""
    return math.sqrt(3.0) * 2.0 * radius / samples_per_ray


# Samples one call of the fields gets in evaluation renders when model.eval_max_samples is null. On a CPU
# a call of 16,384 keeps its activations in cache: side by side, the official network's 400x300 view
# took 10-12 s against 16-20 s at 262,144 (the preset's 3.6-4.5 s against 4.8-5.0); a GPU wants
# large calls.
CPU_EVAL_SAMPLES_PER_CALL = 1 << 14
GPU_EVAL_SAMPLES_PER_CALL = 1 << 18


def eval_samples_per_call(device: torch.device) -> int:
    """The default bound on the samples of one evaluation call of the fields on ``device``."""
    return CPU_EVAL_SAMPLES_PER_CALL if device.type == "cpu" else GPU_EVAL_SAMPLES_PER_CALL


class SparseCraftModel(nn.Module):
    """SDF field + radiance field (+ optional background field) rendered by occupancy-grid marching.

    sdf_field: exposes ``sdf(points)``, ``sdf_gradient_feature(points, fd_eps)``, ``set_active_levels``.
    radiance_field: ``forward(feature, directions, normals) -> {"rgb", "specular_logit", ...}``,
    ``diffuse_rgb(feature)``.
    background_field: ``forward(points, directions) -> (density, rgb)`` or None (then the background is
    the fill colour alone).
    """

    def __init__(
        self,
        sdf_field: nn.Module,
        radiance_field: nn.Module,
        occupancy_grid: OccupancyGrid,
        background_field: nn.Module | None = None,
        radius: float = 1.0,
        opacity: str = "neus",
        num_samples_per_ray: int = 1024,
        background_samples: int = 64,
        background_far: float = 10.0,
        variance_init: float = 0.3,
        eval_chunk: int = 8192,
        occupancy_skips_interior: bool = True,
        eval_termination: float | None = 1e-4,
        eval_max_samples: int | None = None,
        eval_num_samples_per_ray: int | None = None,
        eval_wave_samples: int = 4,
    ) -> None:
        super().__init__()
        self.sdf_field = sdf_field
        self.radiance_field = radiance_field
        self.background_field = background_field
        self.occupancy_grid = occupancy_grid
        self.radius = radius
        self.opacity = opacity
        self.num_samples_per_ray = num_samples_per_ray
        # Constant marching step: num_samples_per_ray steps along the cube's diagonal (method.md s2).
        self.step_size = marching_step(radius, num_samples_per_ray)
        # Evaluation renders may march finer than training: at a coarse step the few samples inside the
        # surface's opacity band alias its colour and depth (measured on DTU: +0.18 dB masked PSNR at 512
        # samples over 256 with the same weights).
        if eval_num_samples_per_ray is not None and eval_num_samples_per_ray < 1:
            raise ConfigError(
                f"model.eval_num_samples_per_ray must be >= 1 or null, got {eval_num_samples_per_ray}"
            )
        self.eval_step_size = marching_step(radius, eval_num_samples_per_ray or num_samples_per_ray)
        self.background_samples = background_samples
        self.background_far = background_far
        self.eval_chunk = eval_chunk
        self.eval_termination = eval_termination
        if eval_max_samples is not None and eval_max_samples < 1:
            raise ConfigError(f"model.eval_max_samples must be >= 1 or null, got {eval_max_samples}")
        self.eval_max_samples = eval_max_samples
        # Early termination is checked between waves of this many samples per ray: the samples of a wave
        # that lie behind the surface are shaded all the same. With waves of 64 about half of all shaded
        # samples were (dtu_scan24, preset=cpu: 48% had transmittance below 1e-4); waves of 4 render the
        # same view in 0.63x the time (7.2 against 11.4 s a view on that preset's checkpoint).
        if eval_wave_samples < 1:
            raise ConfigError(f"model.eval_wave_samples must be >= 1, got {eval_wave_samples}")
        self.eval_wave_samples = eval_wave_samples
        self.occupancy_skips_interior = occupancy_skips_interior
        # inv_s = exp(10 v), learned (method.md s1.3).
        self.variance = nn.Parameter(torch.tensor(float(variance_init)))

    @property
    def inv_s(self) -> torch.Tensor:
        return torch.exp(self.variance * 10.0).clamp(1e-6, 1e6)

    def set_progress(self, sdf_levels: int, background_levels: int | None, fd_eps: float) -> None:
        """Apply the progressive schedule: active hash levels and the finite-difference step."""
        self.sdf_field.set_active_levels(sdf_levels)
        if self.background_field is not None and background_levels is not None:
            self.background_field.set_active_levels(background_levels)
        self.sdf_field.fd_eps = fd_eps

    # ------------------------------------------------------------ callables
    def geometry(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """points: (P, 3) -> sdf (P,), gradient (P, 3), feature (P, F)."""
        return self.sdf_field.sdf_gradient_feature(points)

    def colour(self, feature: torch.Tensor, directions: torch.Tensor, normals: torch.Tensor) -> dict:
        return self.radiance_field(feature, directions, normals)

    @torch.no_grad()
    def occupancy_eval(self, points: torch.Tensor) -> torch.Tensor:
        """Occupancy value of points (P, 3): NeuS alpha of a normal-aligned step (method.md s2).

        With ``occupancy_skips_interior`` the alpha is taken of |sdf|, so cells deep inside the object are
        empty as well as those far outside: a ray's transmittance is already ~0 once it has crossed the
        surface band, and an exiting crossing has NeuS alpha 0, so the image is unchanged while the
        samples inside solid objects (most of them early in training) are never evaluated. The official
        code marks the interior occupied (``occupancy_skips_interior: false``).
        """
        sdf = self.sdf_field.sdf(points)
        if self.occupancy_skips_interior:
            sdf = sdf.abs()
        return sdf_occupancy(sdf, self.inv_s, self.step_size)

    def update_occupancy(self, warmup: bool, generator: torch.Generator | None = None) -> None:
        self.occupancy_grid.update(self.occupancy_eval, warmup=warmup, generator=generator)

    # ------------------------------------------------------------ rendering
    def _render_kwargs(
        self, cos_anneal_ratio: float, background_color: torch.Tensor, stratified: bool, step_size: float
    ) -> dict:
        return dict(
            sdf_fn=self.geometry,
            color_fn=self.colour,
            inv_s=self.inv_s,
            radius=self.radius,
            step_size=step_size,
            occupancy_grid=self.occupancy_grid,
            opacity_model=self.opacity,
            cos_anneal_ratio=cos_anneal_ratio,
            stratified=stratified,
            background_fn=self.background_field,
            background_samples=self.background_samples,
            background_far=self.background_far,
            background_color=background_color,
        )

    def render(
        self,
        origins: torch.Tensor,
        directions: torch.Tensor,
        *,
        cos_anneal_ratio: float,
        background_color: torch.Tensor,
        stratified: bool = True,
        generator: torch.Generator | None = None,
        extra_points: torch.Tensor | None = None,
    ) -> RayRender:
        """Training render of rays (R, 3), (R, 3) with per-sample outputs for the losses; the geometry
        of ``extra_points`` (E, 3), evaluated with the samples, is ``extra_geometry``."""
        kwargs = self._render_kwargs(cos_anneal_ratio, background_color, stratified, self.step_size)
        return render_rays(origins, directions, generator=generator, extra_points=extra_points, **kwargs)

    def render_camera(
        self,
        intrinsics: torch.Tensor,
        scene_to_camera: torch.Tensor,
        height: int,
        width: int,
        *,
        cos_anneal_ratio: float,
        background_color: torch.Tensor,
        between_chunks: Callable[[], None] | None = None,
    ) -> ViewRender:
        """Evaluation render of a whole pinhole view: intrinsics (3, 3), OpenCV scene_to_camera (4, 4);
        images (H, W, ...) on ``background_color``'s device."""
        from sparsecraft.scene.cameras import image_rays

        origins, directions = image_rays(intrinsics, scene_to_camera, height, width)
        device = background_color.device
        return self.render_image(
            origins.to(device),
            directions.to(device),
            cos_anneal_ratio=cos_anneal_ratio,
            background_color=background_color,
            between_chunks=between_chunks,
        )

    @torch.no_grad()
    def render_image(
        self,
        origins: torch.Tensor,
        directions: torch.Tensor,
        *,
        cos_anneal_ratio: float,
        background_color: torch.Tensor,
        between_chunks: Callable[[], None] | None = None,
    ) -> ViewRender:
        """Evaluation render of rays (..., 3) in chunks, as images of the rays' shape. ``between_chunks``:
        called before each chunk (may raise to stop)."""
        shape = origins.shape[:-1]
        kwargs = self._render_kwargs(cos_anneal_ratio, background_color, False, self.eval_step_size)
        out = render_rays_chunked(
            origins.reshape(-1, 3),
            directions.reshape(-1, 3),
            chunk=self.eval_chunk,
            # Threshold 0 (no early termination) still shades in waves: max_shaded_samples bounds the
            # memory of every call of the fields, whatever the rays' sample counts.
            termination_threshold=self.eval_termination or 0.0,
            max_shaded_samples=self.eval_max_samples or eval_samples_per_call(origins.device),
            wave_steps=self.eval_wave_samples,
            between_chunks=between_chunks,
            **kwargs,
        )
        return ViewRender(
            rgb=out.rgb.reshape(*shape, 3),
            opacity=out.opacity.reshape(shape),
            depth=out.depth.reshape(shape),
            normal=out.normal.reshape(*shape, 3),
        )
