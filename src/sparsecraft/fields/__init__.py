"""Neural fields: hash grid encoding, SDF field, disentangled radiance field, background field.

Nothing here imports Lightning, datasets or rendering code; everything runs on CPU and CUDA.
"""

from __future__ import annotations

from sparsecraft.fields.background import BackgroundField, contract_unbounded_sphere, trunc_exp
from sparsecraft.fields.hash_grid import (
    HashGrid,
    HashGridLayout,
    per_level_scale_from_resolutions,
    progressive_active_levels,
    progressive_fd_eps,
    tcnn_level_scales,
)
from sparsecraft.fields.mlp import MLP
from sparsecraft.fields.radiance import RadianceField
from sparsecraft.fields.sdf import SDFField
from sparsecraft.fields.sh import sh_output_dim, spherical_harmonics
from sparsecraft.fields.tcnn_backend import TcnnHashGrid, make_hash_grid, tcnn_available

__all__ = [
    "BackgroundField",
    "HashGrid",
    "HashGridLayout",
    "MLP",
    "RadianceField",
    "SDFField",
    "TcnnHashGrid",
    "contract_unbounded_sphere",
    "make_hash_grid",
    "per_level_scale_from_resolutions",
    "progressive_active_levels",
    "progressive_fd_eps",
    "sh_output_dim",
    "spherical_harmonics",
    "tcnn_available",
    "tcnn_level_scales",
    "trunc_exp",
]
