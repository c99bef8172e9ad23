"""Every loss term of SparseCraft as a pure function of tensors (no modules, no Lightning).

Notation: ``q`` are query points near the surface, ``p`` their nearest MVS points, ``n_p`` the MVS
normals at ``p``. The cue tensors (q, p, n_p, colours) are data: no gradient flows into them.
"""

from __future__ import annotations

import torch

# Guards every division by a squared gradient norm (method.md decision 0.2).
GRADIENT_EPS = 1e-8


def rgb_l1(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Photometric L1. predicted, target: (R, 3). Returns a scalar."""
    return (predicted - target).abs().mean()


def eikonal(gradients: torch.Tensor) -> torch.Tensor:
    """Eikonal term mean (|grad f| - 1)^2. gradients: (S, 3). Returns a scalar (0 for S = 0)."""
    if gradients.shape[0] == 0:
        return gradients.sum() * 0.0
    return ((gradients.norm(dim=-1) - 1.0) ** 2).mean()


def specular_regulariser(specular_logits: torch.Tensor) -> torch.Tensor:
    """Mean absolute pre-sigmoid specular logit. specular_logits: (S, 1) or (S,). Returns a scalar."""
    if specular_logits.numel() == 0:
        return specular_logits.sum() * 0.0
    return specular_logits.abs().mean()


def mask_bce(opacity: torch.Tensor, mask: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    """Binary cross-entropy between the foreground opacity (R,) and the object mask (R,) in {0, 1}.

    Only with masks (data.use_masks): without it, a dark surface outside the mask reproduces a black
    background as well as empty space does, and the geometry grows skirts there. The clamp keeps the
    log finite for fully transparent or opaque rays."""
    # Written out rather than F.binary_cross_entropy, which refuses to run under CUDA autocast.
    opacity = opacity.clamp(eps, 1.0 - eps)
    mask = mask.to(opacity.dtype)
    return -(mask * torch.log(opacity) + (1.0 - mask) * torch.log1p(-opacity)).mean()


def taylor_q_scalar(
    sdf_q: torch.Tensor, grad_q: torch.Tensor, q: torch.Tensor, p: torch.Tensor
) -> torch.Tensor:
    """Paper's L_tay(q) = |f(q) + grad f(q)^T (p - q)|: the first-order expansion around q must vanish at p.

    sdf_q: (P,); grad_q: (P, 3); q, p: (P, 3). Returns a scalar.
    """
    residual = sdf_q + (grad_q * (p - q)).sum(dim=-1)
    return residual.abs().mean()


def taylor_q_projection(
    sdf_q: torch.Tensor, grad_q: torch.Tensor, q: torch.Tensor, p: torch.Tensor
) -> torch.Tensor:
    """Official code's form: one Newton step from q, q - f(q) grad / |grad|^2, must land on p.

    sdf_q: (P,); grad_q: (P, 3); q, p: (P, 3). Returns the mean Euclidean distance (scalar).
    """
    step = sdf_q[:, None] * grad_q / (grad_q.pow(2).sum(dim=-1, keepdim=True) + GRADIENT_EPS)
    return (p - (q - step)).norm(dim=-1).mean()


def taylor_p_scalar(
    sdf_q: torch.Tensor, grad_p: torch.Tensor, normal_p: torch.Tensor, q: torch.Tensor, p: torch.Tensor
) -> torch.Tensor:
    """Paper's L_tay(p) = |f(q) - |grad f(p)| n_MVS(p)^T (q - p)|: the expansion around p, with the SDF
    gradient direction replaced by the MVS normal.

    sdf_q: (P,); grad_p: (P, 3); normal_p: (P, 3) unit; q, p: (P, 3). Returns a scalar.
    """
    residual = sdf_q - grad_p.norm(dim=-1) * (normal_p * (q - p)).sum(dim=-1)
    return residual.abs().mean()


def taylor_p_projection(
    sdf_q: torch.Tensor, normal_p: torch.Tensor, q: torch.Tensor, p: torch.Tensor
) -> torch.Tensor:
    """Official code's form: q moved by f(q) against the MVS normal must land on p (|grad f(p)| ~ 1 by
    the eikonal term, so it is dropped).

    sdf_q: (P,); normal_p: (P, 3) unit; q, p: (P, 3). Returns the mean Euclidean distance (scalar).
    """
    return (p - (q - sdf_q[:, None] * normal_p)).norm(dim=-1).mean()


def mvs_colour_l1(diffuse_rgb_p: torch.Tensor, colour_p: torch.Tensor) -> torch.Tensor:
    """Diffuse-colour supervision at MVS points. diffuse_rgb_p, colour_p: (P, 3). Returns a scalar."""
    return (diffuse_rgb_p - colour_p).abs().mean()


def sdf_zero_at_points(sdf_p: torch.Tensor) -> torch.Tensor:
    """Direct-supervision baseline: MVS points lie on the zero level set, mean |f(p)|. sdf_p: (P,)."""
    return sdf_p.abs().mean()


def normal_alignment(grad_p: torch.Tensor, normal_p: torch.Tensor) -> torch.Tensor:
    """Direct-supervision baseline: grad f(p)/|grad f(p)| should equal n_MVS(p), as mean (1 - cosine).

    grad_p: (P, 3); normal_p: (P, 3) unit. Returns a scalar in [0, 2].
    """
    unit = grad_p / (grad_p.norm(dim=-1, keepdim=True) + GRADIENT_EPS)
    return (1.0 - (unit * normal_p).sum(dim=-1)).mean()
