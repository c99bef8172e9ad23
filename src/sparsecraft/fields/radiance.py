"""Disentangled colour: a view-independent diffuse MLP plus a scalar view-dependent specular term.

Method brief section 1.2: rgb = sigmoid(g_diff(F) + g_spec(F, SH(d), n)), with the specular logit
broadcast over the three channels. Both MLPs use ReLU, Kaiming-uniform weights, zero biases and no weight
norm. ``diffuse_rgb`` (sigmoid of the diffuse logits alone) is what the MVS colour loss compares with.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from sparsecraft.fields.mlp import MLP
from sparsecraft.fields.sh import sh_output_dim, spherical_harmonics


class RadianceField(nn.Module):
    """forward(feature (P, feature_dim), directions (P, 3), normals (P, 3)) -> dict of

    - ``rgb`` (P, 3) in (0, 1),
    - ``diffuse_logits`` (P, 3),
    - ``specular_logit`` (P, 1).

    directions: ray directions (normalised here); normals: unit surface normals from the SDF gradient.
    """

    def __init__(
        self, feature_dim: int = 16, sh_degree: int = 4, hidden_dim: int = 64, n_hidden_layers: int = 3
    ) -> None:
        super().__init__()
        self.feature_dim = int(feature_dim)
        self.sh_degree = int(sh_degree)
        self.diffuse = MLP(self.feature_dim, 3, hidden_dim, n_hidden_layers, activation="relu")
        specular_in = self.feature_dim + sh_output_dim(self.sh_degree) + 3
        self.specular = MLP(specular_in, 1, hidden_dim, n_hidden_layers, activation="relu")

    def diffuse_rgb(self, feature: torch.Tensor) -> torch.Tensor:
        """feature: (P, feature_dim) -> view-independent colour (P, 3) in (0, 1)."""
        return torch.sigmoid(self.diffuse(feature))

    def forward(
        self, feature: torch.Tensor, directions: torch.Tensor, normals: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        diffuse_logits = self.diffuse(feature)
        direction_code = spherical_harmonics(F.normalize(directions, dim=-1), self.sh_degree)
        specular_input = torch.cat([feature, direction_code.to(feature.dtype), normals], dim=-1)
        specular_logit = self.specular(specular_input)
        rgb = torch.sigmoid(diffuse_logits + specular_logit)
        return {"rgb": rgb, "diffuse_logits": diffuse_logits, "specular_logit": specular_logit}
