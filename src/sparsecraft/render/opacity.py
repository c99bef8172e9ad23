"""Per-sample opacity models: SDF -> discrete alpha, behind one interface (method.md sections 0.1, 2).

``neus``: the NeuS discrete opacity with cosine annealing (the official SparseCraft code).
``hfneus``: the HF-NeuS transparency T = sigmoid(s f) of the paper (Sec. 3.1); its density is
sigma = -T'/T = s (1 - sigmoid(s f)) (-df/dt), with df/dt replaced by the annealed cosine.
All tensors are packed samples (S,); ``inv_s`` is the scalar sharpness s.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F

from sparsecraft.errors import ConfigError

# The sharpness s of the logistic CDF: a learnable scalar tensor, or a plain number in tests and tools.
Sharpness = torch.Tensor | float


def cos_anneal_ratio(step: int, anneal_end_steps: int) -> float:
    """r = min(1, step / end); an end of 0 (or less) means no annealing, r = 1."""
    if anneal_end_steps <= 0:
        return 1.0
    return min(1.0, step / anneal_end_steps)


def annealed_cos(cos: torch.Tensor, cos_anneal_ratio: float) -> torch.Tensor:
    """iter_cos = -[relu(-cos/2 + 1/2) (1 - r) + relu(-cos) r], always <= 0.

    Early (r = 0) every sample acts as if entering the surface, so back-facing samples still get
    gradient; at r = 1 it is -relu(-cos), the true slope for entering rays. cos: (S,).
    """
    r = cos_anneal_ratio
    return -(F.relu(-cos * 0.5 + 0.5) * (1.0 - r) + F.relu(-cos) * r)


def neus_alpha(
    sdf: torch.Tensor, cos: torch.Tensor, deltas: torch.Tensor, inv_s: Sharpness, cos_anneal_ratio: float
) -> torch.Tensor:
    """NeuS discrete opacity (S,) in [0, 1].

    sdf: (S,) at midpoints; cos: (S,) dot(direction, unit normal); deltas: (S,) segment lengths.
    The SDF at the segment ends is extrapolated with the annealed slope:
    prev = sdf - iter_cos * delta / 2, next = sdf + iter_cos * delta / 2, and
    alpha = clip((sigmoid(s prev) - sigmoid(s next) + 1e-5) / (sigmoid(s prev) + 1e-5), 0, 1).
    """
    iter_cos = annealed_cos(cos, cos_anneal_ratio)
    prev_cdf = torch.sigmoid((sdf - iter_cos * deltas * 0.5) * inv_s)
    next_cdf = torch.sigmoid((sdf + iter_cos * deltas * 0.5) * inv_s)
    return ((prev_cdf - next_cdf + 1e-5) / (prev_cdf + 1e-5)).clamp(0.0, 1.0)


def hfneus_alpha(
    sdf: torch.Tensor, cos: torch.Tensor, deltas: torch.Tensor, inv_s: Sharpness, cos_anneal_ratio: float
) -> torch.Tensor:
    """HF-NeuS opacity (S,) in [0, 1): alpha = 1 - exp(-s (1 - sigmoid(s sdf)) (-iter_cos) delta).

    Same arguments as ``neus_alpha``. The density is the one whose transmittance is sigmoid(s f),
    evaluated at the midpoint (one-point quadrature per segment).
    """
    iter_cos = annealed_cos(cos, cos_anneal_ratio)
    density = inv_s * (1.0 - torch.sigmoid(sdf * inv_s)) * (-iter_cos)
    return density_alpha(density, deltas)


def density_alpha(density: torch.Tensor, deltas: torch.Tensor) -> torch.Tensor:
    """Opacity of a homogeneous segment, 1 - exp(-density * delta). density, deltas: (S,)."""
    return 1.0 - torch.exp(-density * deltas)


OpacityModel = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, Sharpness, float], torch.Tensor]

OPACITY_MODELS: dict[str, OpacityModel] = {"neus": neus_alpha, "hfneus": hfneus_alpha}


def opacity_alpha(
    model: str,
    sdf: torch.Tensor,
    cos: torch.Tensor,
    deltas: torch.Tensor,
    inv_s: Sharpness,
    cos_anneal_ratio: float,
) -> torch.Tensor:
    """Alpha (S,) of the opacity model named by the config key ``model.opacity``."""
    return get_opacity_model(model)(sdf, cos, deltas, inv_s, cos_anneal_ratio)


def get_opacity_model(model: str) -> OpacityModel:
    """The opacity function for a name; ConfigError naming ``model.opacity`` when unknown."""
    if model not in OPACITY_MODELS:
        raise ConfigError(
            f"model.opacity: unknown opacity model {model!r}; expected one of {sorted(OPACITY_MODELS)}"
        )
    return OPACITY_MODELS[model]
