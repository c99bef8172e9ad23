"""Training rays: pixel colours, and with masks the background colour and the mask itself."""

import torch

from sparsecraft.data.rays import TrainRaySampler


def test_masked_rays_carry_the_mask_and_the_background_colour():
    generator = torch.Generator().manual_seed(0)
    images = torch.rand(2, 6, 8, 3, generator=generator)
    masks = torch.zeros(2, 6, 8, dtype=torch.bool)
    masks[:, 2:5, 3:7] = True
    intrinsics = torch.tensor([[10.0, 0, 4], [0, 10.0, 3], [0, 0, 1]], dtype=torch.float64).expand(2, 3, 3)
    extrinsics = torch.eye(4, dtype=torch.float64).expand(2, 4, 4).clone()
    extrinsics[:, 2, 3] = 3.0
    sampler = TrainRaySampler(
        images, intrinsics, extrinsics, masks=masks, use_masks=True, mask_background=1.0
    )
    batch = sampler.sample(4096, generator=torch.Generator().manual_seed(1))
    inside = batch.mask > 0.5
    assert 0 < inside.float().mean() < 1
    assert torch.all(batch.rgb[~inside] == 1.0)
    assert torch.all(batch.rgb[inside] < 1.0)

    unmasked = TrainRaySampler(images, intrinsics, extrinsics, masks=masks, use_masks=False)
    plain = unmasked.sample(64, generator=torch.Generator().manual_seed(1))
    assert plain.mask is None


def test_the_target_outside_the_mask_is_the_steps_background():
    generator = torch.Generator().manual_seed(0)
    images = torch.rand(1, 6, 8, 3, generator=generator) * 0.5 + 0.25
    masks = torch.zeros(1, 6, 8, dtype=torch.bool)
    masks[:, 1:4, 2:6] = True
    intrinsics = torch.tensor([[[10.0, 0, 4], [0, 10.0, 3], [0, 0, 1]]], dtype=torch.float64)
    extrinsics = torch.eye(4, dtype=torch.float64)[None].clone()
    sampler = TrainRaySampler(images, intrinsics, extrinsics, masks=masks, use_masks=True)
    batch = sampler.sample(512, generator=torch.Generator().manual_seed(2))
    background = torch.tensor([0.9, 0.1, 0.6])
    target = batch.target_on(background)
    inside = batch.mask > 0.5
    assert 0 < inside.float().mean() < 1
    assert torch.equal(target[inside], batch.rgb[inside])
    assert torch.allclose(target[~inside], background.expand(int((~inside).sum()), 3))

    unmasked = TrainRaySampler(images, intrinsics, extrinsics).sample(64, torch.Generator().manual_seed(2))
    assert torch.equal(unmasked.target_on(background), unmasked.rgb)
