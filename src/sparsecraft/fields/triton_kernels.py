"""Triton kernels of the fused hash-grid encoder; imported only through :mod:`fused_triton`, which
keeps Triton optional. Integer work is in int64 and masked to 32 bits, which gives tcnn's uint32
wrap-around exactly as the torch encoder does."""

import triton
import triton.language as tl


@triton.jit
def level_cells(points, n_points, scales, resolutions, offsets, sizes, n_dense, BLOCK: tl.constexpr):
    """For this program's block of points (axis 0) and level (axis 1): the point offsets and mask,
    the level, and its cells (int64), fractions and index constants."""
    offs = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
    mask = offs < n_points
    level = tl.program_id(1)
    scale = tl.load(scales + level)
    resolution = tl.load(resolutions + level).to(tl.int64)
    dense = level < n_dense
    x = tl.load(points + offs * 3 + 0, mask=mask, other=0.0) * scale + 0.5
    y = tl.load(points + offs * 3 + 1, mask=mask, other=0.0) * scale + 0.5
    z = tl.load(points + offs * 3 + 2, mask=mask, other=0.0) * scale + 0.5
    fx, fy, fz = tl.floor(x), tl.floor(y), tl.floor(z)
    cell = (fx.to(tl.int64), fy.to(tl.int64), fz.to(tl.int64))
    fraction = (x - fx, y - fy, z - fz)
    strides = (tl.where(dense, resolution, 2654435761), tl.where(dense, resolution * resolution, 805459861))
    table = (dense, tl.load(sizes + level).to(tl.int64), tl.load(offsets + level).to(tl.int64))
    return offs, mask, level, cell, fraction, strides, table


@triton.jit
def corner_slot_weight(cell, fraction, strides, table, CORNER: tl.constexpr):
    """Table row and trilinear weight of corner CORNER (bits dx dy dz) of each point's cell."""
    dx: tl.constexpr = (CORNER >> 2) & 1
    dy: tl.constexpr = (CORNER >> 1) & 1
    dz: tl.constexpr = CORNER & 1
    cx, cy, cz = cell[0] + dx, cell[1] + dy, cell[2] + dz
    dense, size, offset = table[0], table[1], table[2]
    key_dense = (cx + cy * strides[0] + cz * strides[1]) & 0xFFFFFFFF
    key_hashed = (cx ^ (cy * strides[0]) ^ (cz * strides[1])) & 0xFFFFFFFF
    slot = offset + tl.where(dense, key_dense, key_hashed) % size
    wx = fraction[0] if dx else 1.0 - fraction[0]
    wy = fraction[1] if dy else 1.0 - fraction[1]
    wz = fraction[2] if dz else 1.0 - fraction[2]
    return slot, wx * wy * wz


@triton.jit
def encode_kernel(
    points, rows, table, scales, resolutions, offsets, sizes, n_dense, n_points, row,
    N_FEATURES: tl.constexpr, BLOCK: tl.constexpr, BACKWARD: tl.constexpr,
):  # fmt: skip
    """One program per (block of points, level). Forward: ``rows`` (P, row) gets each point's
    trilinear mix of its 8 corners' ``table`` rows. Backward: ``rows`` is the upstream gradient and
    each corner's weighted share is added to ``table`` (the table gradient) atomically."""
    offs, mask, level, cell, fraction, strides, table_level = level_cells(
        points, n_points, scales, resolutions, offsets, sizes, n_dense, BLOCK
    )
    for f in tl.static_range(N_FEATURES):
        column = rows + offs * row + level * N_FEATURES + f
        if BACKWARD:
            upstream = tl.load(column, mask=mask, other=0.0)
        else:
            value = tl.zeros((BLOCK,), dtype=tl.float32)
        for corner in tl.static_range(8):
            slot, weight = corner_slot_weight(cell, fraction, strides, table_level, corner)
            entry = table + slot * N_FEATURES + f
            if BACKWARD:
                tl.atomic_add(entry, weight * upstream, mask=mask)
            else:
                value += weight * tl.load(entry, mask=mask, other=0.0)
        if not BACKWARD:
            tl.store(column, value, mask=mask)
