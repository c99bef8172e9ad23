"""Novel-view-synthesis metrics: PSNR, SSIM, LPIPS-VGG and the RegNeRF "average" (method.md §8.4, §0.9).

Images are (H, W, 3) or batched (B, H, W, 3) in [0, 1], torch tensors or numpy arrays. PSNR and SSIM are
computed in float64 on the inputs' device.

Masked ("object") protocols, chosen by ``protocol``:
- "regnerf" (default; RegNeRF/FreeNeRF, what the paper's table relays): the mask is binarised
  (``mask >= mask_threshold``, 1.0 by default as in their ``mask == 1``), PSNR is over the masked pixels,
  SSIM and LPIPS are computed on the whole image after compositing prediction and ground truth on WHITE
  outside the mask.
- "official" (the SparseCraft code): PSNR over pixels with mask > 0, SSIM and LPIPS on
  ``image * m`` with the soft mask m, i.e. composited on BLACK.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import torch

from sparsecraft.errors import EvaluationError
from sparsecraft.eval.lpips_vgg import LpipsVGG, load_lpips_vgg

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

PROTOCOLS = ("regnerf", "official")

# Defaults of skimage.metrics.structural_similarity.
SSIM_WINDOW = 7
SSIM_K1 = 0.01
SSIM_K2 = 0.03


def _as_tensor(image: torch.Tensor | ArrayLike, name: str) -> torch.Tensor:
    tensor = torch.as_tensor(np.asarray(image) if not isinstance(image, torch.Tensor) else image)
    if tensor.dim() < 3 or tensor.shape[-1] != 3:
        raise EvaluationError(f"{name}: expected (H, W, 3) or (B, H, W, 3), got {tuple(tensor.shape)}")
    return tensor.to(torch.float64)


def _as_mask(mask: torch.Tensor | ArrayLike, image: torch.Tensor) -> torch.Tensor:
    mask = torch.as_tensor(np.asarray(mask) if not isinstance(mask, torch.Tensor) else mask)
    mask = mask.to(image.device)
    if mask.dim() == image.dim():  # (..., H, W, 1) or (..., H, W, 3): one value per pixel expected
        mask = mask[..., 0]
    if mask.shape != image.shape[:-1]:
        raise EvaluationError(f"mask shape {tuple(mask.shape)} does not match image {tuple(image.shape)}")
    return mask


def psnr(
    pred: torch.Tensor | ArrayLike, gt: torch.Tensor | ArrayLike, mask: torch.Tensor | ArrayLike | None = None
) -> torch.Tensor:
    """Peak signal-to-noise ratio for data range 1: -10 log10(MSE).

    pred, gt: (..., H, W, 3); mask: (..., H, W) bool (or nonzero = inside), MSE over those pixels and all
    channels only. Returns (...) float64, +inf for identical images.
    """
    pred = _as_tensor(pred, "pred")
    gt = _as_tensor(gt, "gt").to(pred.device)
    if pred.shape != gt.shape:
        raise EvaluationError(f"pred {tuple(pred.shape)} and gt {tuple(gt.shape)} differ in shape")
    squared = (pred - gt).pow(2).mean(dim=-1)  # (..., H, W)
    if mask is None:
        mse = squared.mean(dim=(-2, -1))
    else:
        weight = (_as_mask(mask, pred) != 0).to(squared.dtype)
        count = weight.sum(dim=(-2, -1))
        if bool((count == 0).any()):
            raise EvaluationError("psnr: the mask selects no pixel")
        mse = (squared * weight).sum(dim=(-2, -1)) / count
    return -10.0 * torch.log10(mse)


def ssim_map(pred: torch.Tensor | ArrayLike, gt: torch.Tensor | ArrayLike) -> torch.Tensor:
    """SSIM map of skimage's ``structural_similarity(channel_axis=-1, data_range=1)`` defaults.

    7x7 uniform window, K1 0.01, K2 0.03, sample covariances (N/(N-1)). Only windows that lie fully inside
    the image are returned, which is exactly skimage's crop of (7-1)/2 pixels before averaging.
    pred, gt: (..., H, W, 3), H and W >= 7. Returns (..., H-6, W-6, 3) float64.
    """
    pred, gt = _as_tensor(pred, "pred"), _as_tensor(gt, "gt")
    gt = gt.to(pred.device)
    if pred.shape != gt.shape:
        raise EvaluationError(f"pred {tuple(pred.shape)} and gt {tuple(gt.shape)} differ in shape")
    height, width = pred.shape[-3], pred.shape[-2]
    if height < SSIM_WINDOW or width < SSIM_WINDOW:
        raise EvaluationError(
            f"ssim needs images of at least {SSIM_WINDOW}x{SSIM_WINDOW}, got {height}x{width}"
        )
    batch_shape = pred.shape[:-3]
    # Channels become separate single-channel images: (B*3, 1, H, W).
    x = pred.reshape(-1, height, width, 3).permute(0, 3, 1, 2).reshape(-1, 1, height, width)
    y = gt.reshape(-1, height, width, 3).permute(0, 3, 1, 2).reshape(-1, 1, height, width)
    window_pixels = SSIM_WINDOW * SSIM_WINDOW
    kernel = torch.full((1, 1, SSIM_WINDOW, SSIM_WINDOW), 1.0 / window_pixels, dtype=x.dtype, device=x.device)

    def local_mean(image: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.conv2d(image, kernel)

    mean_x, mean_y = local_mean(x), local_mean(y)
    sample_correction = window_pixels / (window_pixels - 1.0)
    var_x = sample_correction * (local_mean(x * x) - mean_x * mean_x)
    var_y = sample_correction * (local_mean(y * y) - mean_y * mean_y)
    cov_xy = sample_correction * (local_mean(x * y) - mean_x * mean_y)
    c1, c2 = SSIM_K1**2, SSIM_K2**2  # data range 1
    numerator = (2.0 * mean_x * mean_y + c1) * (2.0 * cov_xy + c2)
    denominator = (mean_x.pow(2) + mean_y.pow(2) + c1) * (var_x + var_y + c2)
    values = numerator / denominator  # (B*3, 1, H-6, W-6)
    out_h, out_w = values.shape[-2:]
    values = values.reshape(-1, 3, out_h, out_w).permute(0, 2, 3, 1)
    return values.reshape(*batch_shape, out_h, out_w, 3)


def ssim(
    pred: torch.Tensor | ArrayLike, gt: torch.Tensor | ArrayLike, mask: torch.Tensor | ArrayLike | None = None
) -> torch.Tensor:
    """Mean SSIM, equal to skimage's ``structural_similarity(..., channel_axis=-1, data_range=1.0)``.

    pred, gt: (..., H, W, 3). mask: optional (..., H, W); the SSIM map (windows centred 3 pixels or more
    from the border) is then averaged over masked centres only. Note the NVS "object" protocols do not
    use this: they composite the images instead (see :func:`image_metrics`). Returns (...) float64.
    """
    values = ssim_map(pred, gt).mean(dim=-1)  # (..., H-6, W-6)
    if mask is None:
        return values.mean(dim=(-2, -1))
    border = (SSIM_WINDOW - 1) // 2
    inside = _as_mask(mask, _as_tensor(pred, "pred")) != 0
    inside = inside[..., border:-border, border:-border].to(values.dtype).to(values.device)
    count = inside.sum(dim=(-2, -1))
    if bool((count == 0).any()):
        raise EvaluationError("ssim: the mask selects no window centre")
    return (values * inside).sum(dim=(-2, -1)) / count


def lpips(pred: torch.Tensor | ArrayLike, gt: torch.Tensor | ArrayLike, model: LpipsVGG) -> torch.Tensor:
    """LPIPS-VGG distance. pred, gt: (..., H, W, 3) in [0, 1]. Returns (...) float64 on the CPU.

    Images are moved to the model's device and dtype (the model decides where the network runs).
    """
    pred, gt = _as_tensor(pred, "pred"), _as_tensor(gt, "gt")
    if pred.shape != gt.shape:
        raise EvaluationError(f"pred {tuple(pred.shape)} and gt {tuple(gt.shape)} differ in shape")
    parameter = next(model.parameters())
    batch_shape = pred.shape[:-3]

    def to_nchw(image: torch.Tensor) -> torch.Tensor:
        image = image.reshape(-1, *image.shape[-3:]).permute(0, 3, 1, 2)
        return image.to(device=parameter.device, dtype=parameter.dtype)

    with torch.no_grad():
        distance = model(to_nchw(pred), to_nchw(gt))
    return distance.to(device="cpu", dtype=torch.float64).reshape(batch_shape)


def regnerf_average(psnr_values: ArrayLike, ssim_values: ArrayLike, lpips_values: ArrayLike) -> float:
    """RegNeRF's "average" error: per image the geometric mean of (10^(-PSNR/10), sqrt(1-SSIM), LPIPS),
    then the mean over images. Each argument: a float or a sequence (one value per image)."""
    psnr_values = np.atleast_1d(np.asarray(psnr_values, dtype=np.float64))
    ssim_values = np.atleast_1d(np.asarray(ssim_values, dtype=np.float64))
    lpips_values = np.atleast_1d(np.asarray(lpips_values, dtype=np.float64))
    if not (psnr_values.shape == ssim_values.shape == lpips_values.shape):
        raise EvaluationError(
            f"regnerf_average: {psnr_values.shape} PSNR, {ssim_values.shape} SSIM and "
            f"{lpips_values.shape} LPIPS values do not pair up"
        )
    mse = 10.0 ** (-psnr_values / 10.0)
    dssim = np.sqrt(np.clip(1.0 - ssim_values, 0.0, None))
    per_image = np.cbrt(mse * dssim * lpips_values)
    return float(per_image.mean())


_AUTO_MODEL: dict[str, LpipsVGG | str] = {}


def default_lpips_model() -> LpipsVGG | str:
    """LPIPS-VGG loaded once from the default locations, or the reason it is unavailable (a str)."""
    if "model" not in _AUTO_MODEL:
        try:
            _AUTO_MODEL["model"] = load_lpips_vgg()
        except EvaluationError as error:
            _AUTO_MODEL["model"] = str(error)
    return _AUTO_MODEL["model"]


def composite_for_protocol(
    pred: torch.Tensor | ArrayLike,
    gt: torch.Tensor | ArrayLike,
    mask: torch.Tensor | ArrayLike,
    protocol: str,
    mask_threshold: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The images and PSNR mask of a masked protocol.

    pred, gt: (H, W, 3); mask: (H, W) soft or binary. Returns (pred_composited, gt_composited,
    psnr_mask (H, W) bool); see the module docstring for the two protocols.
    """
    pred = _as_tensor(pred, "pred")
    gt = _as_tensor(gt, "gt").to(pred.device)
    mask = _as_mask(mask, pred)
    if protocol == "regnerf":
        binary = mask if mask.dtype == torch.bool else mask.to(torch.float64) >= mask_threshold
        weight = binary.to(torch.float64)[..., None]
        background = 1.0  # white
        return pred * weight + background * (1 - weight), gt * weight + background * (1 - weight), binary
    if protocol == "official":
        soft = mask.to(torch.float64)[..., None]
        return pred * soft, gt * soft, mask.to(torch.float64) > 0
    raise EvaluationError(f"unknown masked-metric protocol {protocol!r}; expected one of {PROTOCOLS}")


def image_metrics(
    pred: torch.Tensor | ArrayLike,
    gt: torch.Tensor | ArrayLike,
    mask: torch.Tensor | ArrayLike | None = None,
    lpips_model: LpipsVGG | str | None = None,
    protocol: str = "regnerf",
    mask_threshold: float = 1.0,
) -> dict[str, float | str]:
    """All NVS metrics of one image pair.

    pred, gt: (H, W, 3) in [0, 1]; mask: optional (H, W) object mask in [0, 1] or bool.
    lpips_model: an LpipsVGG, "auto" (load from the default places, once), or None (no LPIPS).
    Returns floats: psnr, ssim, and with LPIPS lpips and average (RegNeRF); with a mask also masked_psnr,
    masked_ssim, masked_lpips, masked_average. When "auto" finds no weights, the LPIPS keys are replaced
    by ``lpips_unavailable`` holding the reason.
    """
    if protocol not in PROTOCOLS:
        raise EvaluationError(f"unknown masked-metric protocol {protocol!r}; expected one of {PROTOCOLS}")
    pred, gt = _as_tensor(pred, "pred"), _as_tensor(gt, "gt")
    if pred.dim() != 3:
        raise EvaluationError(f"image_metrics takes one (H, W, 3) image, got {tuple(pred.shape)}")
    model: LpipsVGG | None = None
    results: dict[str, float | str] = {}
    if isinstance(lpips_model, str):
        if lpips_model != "auto":
            raise EvaluationError(f"lpips_model must be an LpipsVGG, 'auto' or None, got {lpips_model!r}")
        loaded = default_lpips_model()
        if isinstance(loaded, str):
            results["lpips_unavailable"] = loaded
        else:
            model = loaded
    elif lpips_model is not None:
        model = lpips_model

    def add(
        prefix: str, image_a: torch.Tensor, image_b: torch.Tensor, psnr_mask: torch.Tensor | None = None
    ) -> None:
        results[prefix + "psnr"] = float(psnr(image_a, image_b, psnr_mask))
        results[prefix + "ssim"] = float(ssim(image_a, image_b))
        if model is not None:
            results[prefix + "lpips"] = float(lpips(image_a, image_b, model))
            results[prefix + "average"] = regnerf_average(
                results[prefix + "psnr"], results[prefix + "ssim"], results[prefix + "lpips"]
            )

    add("", pred, gt)
    if mask is not None:
        pred_masked, gt_masked, psnr_mask = composite_for_protocol(pred, gt, mask, protocol, mask_threshold)
        if protocol == "regnerf":
            add("masked_", pred_masked, gt_masked, psnr_mask)
        else:  # the official code takes PSNR on the raw images, over pixels with a nonzero mask
            add("masked_", pred_masked, gt_masked)
            results["masked_psnr"] = float(psnr(pred, gt, psnr_mask))
            if model is not None:
                results["masked_average"] = regnerf_average(
                    results["masked_psnr"], results["masked_ssim"], results["masked_lpips"]
                )
    for key, value in results.items():
        if isinstance(value, float) and math.isnan(value):
            raise EvaluationError(f"image_metrics: {key} is NaN (non-finite input?)")
    return results
