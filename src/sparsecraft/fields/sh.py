"""Real spherical harmonics of unit directions, in tiny-cuda-nn's ``SphericalHarmonics`` convention.

``degree`` counts bands as tcnn does: degree 4 means l = 0..3, i.e. 16 values. The basis is orthonormal
on the unit sphere, ordered by l then m = -l..l, with the Condon-Shortley phase (so l=1 is
``(-c y, c z, -c x)``), which is the sign convention of tcnn's encoding. tcnn takes directions remapped
to [0, 1] and maps them back internally; this function takes the unit directions themselves.
"""

from __future__ import annotations

import math

import torch

from sparsecraft.errors import ConfigError

MAX_SH_DEGREE = 5

# Normalisation constants K_l^m written out from their closed forms.
_C0 = 0.5 * math.sqrt(1.0 / math.pi)
_C1 = math.sqrt(3.0 / (4.0 * math.pi))
_C2_XY = 0.5 * math.sqrt(15.0 / math.pi)
_C2_Z = 0.25 * math.sqrt(5.0 / math.pi)
_C2_X2Y2 = 0.25 * math.sqrt(15.0 / math.pi)
_C3_3 = 0.25 * math.sqrt(35.0 / (2.0 * math.pi))
_C3_2 = 0.5 * math.sqrt(105.0 / math.pi)
_C3_1 = 0.25 * math.sqrt(21.0 / (2.0 * math.pi))
_C3_0 = 0.25 * math.sqrt(7.0 / math.pi)
_C3_2B = 0.25 * math.sqrt(105.0 / math.pi)
_C4_4 = 0.75 * math.sqrt(35.0 / math.pi)
_C4_3 = 0.75 * math.sqrt(35.0 / (2.0 * math.pi))
_C4_2 = 0.75 * math.sqrt(5.0 / math.pi)
_C4_1 = 0.75 * math.sqrt(5.0 / (2.0 * math.pi))
_C4_0 = (3.0 / 16.0) * math.sqrt(1.0 / math.pi)
_C4_2B = (3.0 / 8.0) * math.sqrt(5.0 / math.pi)
_C4_4B = (3.0 / 16.0) * math.sqrt(35.0 / math.pi)


def sh_output_dim(degree: int) -> int:
    """Number of SH values for ``degree`` bands: degree^2."""
    return degree * degree


def spherical_harmonics(directions: torch.Tensor, degree: int = 4) -> torch.Tensor:
    """Real SH basis of unit directions.

    directions: (P, 3) unit vectors. Returns (P, degree^2), ordered l = 0..degree-1, m = -l..l.
    """
    if not 1 <= degree <= MAX_SH_DEGREE:
        raise ConfigError(f"spherical harmonics degree must be in [1, {MAX_SH_DEGREE}], got {degree}")
    if directions.shape[-1] != 3:
        raise ValueError(f"spherical_harmonics expects (P, 3) directions, got {tuple(directions.shape)}")
    x, y, z = directions.unbind(-1)
    values = [torch.full_like(x, _C0)]
    if degree > 1:
        values += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree > 2:
        xx, yy, zz = x * x, y * y, z * z
        values += [
            _C2_XY * x * y,
            -_C2_XY * y * z,
            _C2_Z * (3.0 * zz - 1.0),
            -_C2_XY * x * z,
            _C2_X2Y2 * (xx - yy),
        ]
    if degree > 3:
        values += [
            _C3_3 * y * (yy - 3.0 * xx),
            _C3_2 * x * y * z,
            _C3_1 * y * (1.0 - 5.0 * zz),
            _C3_0 * z * (5.0 * zz - 3.0),
            _C3_1 * x * (1.0 - 5.0 * zz),
            _C3_2B * z * (xx - yy),
            _C3_3 * x * (3.0 * yy - xx),
        ]
    if degree > 4:
        values += [
            _C4_4 * x * y * (xx - yy),
            _C4_3 * y * z * (yy - 3.0 * xx),
            _C4_2 * x * y * (7.0 * zz - 1.0),
            _C4_1 * y * z * (3.0 - 7.0 * zz),
            _C4_0 * (35.0 * zz * zz - 30.0 * zz + 3.0),
            _C4_1 * x * z * (3.0 - 7.0 * zz),
            _C4_2B * (xx - yy) * (7.0 * zz - 1.0),
            _C4_3 * x * z * (3.0 * yy - xx),
            _C4_4B * (xx * (xx - 3.0 * yy) - yy * (3.0 * xx - yy)),
        ]
    return torch.stack(values, dim=-1)
