"""Random training rays drawn on the training device from a few posed images."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from sparsecraft.render.rng import random_integers
from sparsecraft.scene.cameras import invert_rigid, rays_from_pixels


def on_background(
    colours: torch.Tensor, inside: torch.Tensor, background: torch.Tensor | float
) -> torch.Tensor:
    """colours (..., 3) where ``inside`` (...,) is 1 and ``background`` (3,) or a scalar where it is 0."""
    inside = inside[..., None].to(colours.dtype)
    return colours * inside + background * (1.0 - inside)


@dataclass
class TrainingRays:
    """A batch of R training rays: origins (R, 3), unit directions (R, 3), target colours rgb (R, 3), the
    view each came from (R,), and with masks the mask value (R,) in {0, 1} (else None)."""

    origins: torch.Tensor
    directions: torch.Tensor
    rgb: torch.Tensor
    view: torch.Tensor
    mask: torch.Tensor | None = None

    def target_on(self, background: torch.Tensor) -> torch.Tensor:
        """The target colours (R, 3) with the pixels outside the mask set to ``background`` (3,); without
        masks the colours as they are."""
        if self.mask is None:
            return self.rgb
        return on_background(self.rgb, self.mask, background)


class TrainRaySampler:
    """Draws rays with independent random image and pixel indices (``batch_image_sampling``).

    images: (N, H, W, 3) in [0, 1]; intrinsics: (N, 3, 3); scene_to_camera: (N, 4, 4) rigid, scene frame;
    masks: (N, H, W) bool or None. With ``use_masks`` the target colour outside the mask is
    ``mask_background`` (decision 0.8 of method.md); otherwise masks are ignored in training.
    """

    def __init__(
        self,
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        scene_to_camera: torch.Tensor,
        masks: torch.Tensor | None = None,
        use_masks: bool = False,
        mask_background: float = 0.0,
    ) -> None:
        self.images = images.float()
        self.intrinsics = intrinsics.float()
        self.camera_to_scene = invert_rigid(scene_to_camera.double()).float()
        self.masks = masks
        self.use_masks = use_masks and masks is not None
        self.mask_background = mask_background

    @property
    def device(self) -> torch.device:
        return self.images.device

    def to(self, device: torch.device | str) -> TrainRaySampler:
        self.images = self.images.to(device)
        self.intrinsics = self.intrinsics.to(device)
        self.camera_to_scene = self.camera_to_scene.to(device)
        if self.masks is not None:
            self.masks = self.masks.to(device)
        return self

    def sample(self, num_rays: int, generator: torch.Generator | None = None) -> TrainingRays:
        """``num_rays`` rays; with ``use_masks`` their mask, and the mask background as the target
        colour outside it."""
        n, h, w, _ = self.images.shape
        # A generator on another device than the images (a CPU one for CUDA images) still serves.
        view = random_integers(n, (num_rays,), self.device, generator)
        row = random_integers(h, (num_rays,), self.device, generator)
        col = random_integers(w, (num_rays,), self.device, generator)
        pixels = torch.stack([col.float() + 0.5, row.float() + 0.5], dim=-1)
        origins, directions = rays_from_pixels(pixels, self.intrinsics[view], self.camera_to_scene[view])
        rgb = self.images[view, row, col]
        if not self.use_masks:
            return TrainingRays(origins, directions, rgb, view)
        inside = self.masks[view, row, col].float()
        rgb = on_background(rgb, inside, self.mask_background)
        return TrainingRays(origins, directions, rgb, view, mask=inside)
