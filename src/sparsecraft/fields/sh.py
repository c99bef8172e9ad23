"""Real spherical harmonics of unit directions, in tiny-cuda-nn's ``SphericalHarmonics`` convention.

``degree`` counts bands as tcnn does: degree 4 means l = 0..3, i.e. 16 values. The basis is orthonormal
on the unit sphere, ordered by l then m = -l..l, with the Condon-Shortley phase (so l=1 is
``(-c y, c z, -c x)``), which is the sign convention of tcnn's encoding. tcnn takes directions remapped
to [0, 1] and maps them back internally; this function takes the unit directions themselves.
"""

from __future__ import annotations

import torch

from sparsecraft.errors import ConfigError

MAX_SH_DEGREE = 5

# The normalisation constants K_l^m of each band l, in the order the basis below first uses them, as
# literals the way tcnn's own SH code writes them: one table instead of seventeen names. Their closed
# forms live in tests/test_fields.py, which checks that every literal is its closed form to the bit.
SH_NORMALISATION: tuple[tuple[float, ...], ...] = (
    (0.28209479177387814,),
    (0.4886025119029199,),
    (1.0925484305920792, 0.31539156525252005, 0.5462742152960396),
    (0.5900435899266435, 2.890611442640554, 0.4570457994644658, 0.3731763325901154, 1.445305721320277),
    (
        2.5033429417967046,
        1.7701307697799304,
        0.9461746957575601,
        0.6690465435572892,
        0.10578554691520431,
        0.47308734787878004,
        0.6258357354491761,
    ),
)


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
    (c0,) = SH_NORMALISATION[0]
    values = [torch.full_like(x, c0)]
    if degree > 1:
        (c1,) = SH_NORMALISATION[1]
        values += [-c1 * y, c1 * z, -c1 * x]
    if degree > 2:
        c2_xy, c2_z, c2_x2y2 = SH_NORMALISATION[2]
        xx, yy, zz = x * x, y * y, z * z
        values += [
            c2_xy * x * y,
            -c2_xy * y * z,
            c2_z * (3.0 * zz - 1.0),
            -c2_xy * x * z,
            c2_x2y2 * (xx - yy),
        ]
    if degree > 3:
        c3_3, c3_2, c3_1, c3_0, c3_2b = SH_NORMALISATION[3]
        values += [
            c3_3 * y * (yy - 3.0 * xx),
            c3_2 * x * y * z,
            c3_1 * y * (1.0 - 5.0 * zz),
            c3_0 * z * (5.0 * zz - 3.0),
            c3_1 * x * (1.0 - 5.0 * zz),
            c3_2b * z * (xx - yy),
            c3_3 * x * (3.0 * yy - xx),
        ]
    if degree > 4:
        c4_4, c4_3, c4_2, c4_1, c4_0, c4_2b, c4_4b = SH_NORMALISATION[4]
        values += [
            c4_4 * x * y * (xx - yy),
            c4_3 * y * z * (yy - 3.0 * xx),
            c4_2 * x * y * (7.0 * zz - 1.0),
            c4_1 * y * z * (3.0 - 7.0 * zz),
            c4_0 * (35.0 * zz * zz - 30.0 * zz + 3.0),
            c4_1 * x * z * (3.0 - 7.0 * zz),
            c4_2b * (xx - yy) * (7.0 * zz - 1.0),
            c4_3 * x * z * (3.0 * yy - xx),
            c4_4b * (xx * (xx - 3.0 * yy) - yy * (3.0 * xx - yy)),
        ]
    return torch.stack(values, dim=-1)
