"""Triton kernels of the fused hash-grid encoder; imported only through :mod:`fused_triton`, which
keeps Triton optional. Integer work is in int64 and masked to 32 bits, which gives tcnn's uint32
wrap-around exactly as the torch encoder does."""

import triton
import triton.language as tl


@triton.jit
def corner_slots(points, offs, mask, level, scales, resolutions, offsets, sizes, n_dense):
    """Cells (int64), fractions and index constants of a block of points at one level."""
    scale = tl.load(scales + level)
    resolution = tl.load(resolutions + level).to(tl.int64)
    size = tl.load(sizes + level).to(tl.int64)
    offset = tl.load(offsets + level).to(tl.int64)
    dense = level < n_dense
    x = tl.load(points + offs * 3 + 0, mask=mask, other=0.0) * scale + 0.5
    y = tl.load(points + offs * 3 + 1, mask=mask, other=0.0) * scale + 0.5
    z = tl.load(points + offs * 3 + 2, mask=mask, other=0.0) * scale + 0.5
    fx, fy, fz = tl.floor(x), tl.floor(y), tl.floor(z)
    stride_y = tl.where(dense, resolution, 2654435761)
    stride_z = tl.where(dense, resolution * resolution, 805459861)
    return (
        fx.to(tl.int64), fy.to(tl.int64), fz.to(tl.int64), x - fx, y - fy, z - fz,
        stride_y, stride_z, dense, size, offset,
    )  # fmt: skip


@triton.jit
def slot_of(cx, cy, cz, stride_y, stride_z, dense, size, offset):
    key_dense = (cx + cy * stride_y + cz * stride_z) & 0xFFFFFFFF
    key_hashed = (cx ^ (cy * stride_y) ^ (cz * stride_z)) & 0xFFFFFFFF
    return offset + tl.where(dense, key_dense, key_hashed) % size


@triton.jit
def forward_kernel(
    points, table, out, scales, resolutions, offsets, sizes, n_dense, n_points, row,
    N_FEATURES: tl.constexpr, BLOCK: tl.constexpr,
):  # fmt: skip
    block = tl.program_id(0)
    level = tl.program_id(1)
    offs = block * BLOCK + tl.arange(0, BLOCK)
    mask = offs < n_points
    cx, cy, cz, wx, wy, wz, sy, sz, dense, size, offset = corner_slots(
        points, offs, mask, level, scales, resolutions, offsets, sizes, n_dense
    )
    for f in tl.static_range(N_FEATURES):
        value = tl.zeros((BLOCK,), dtype=tl.float32)
        for corner in tl.static_range(8):
            dx, dy, dz = (corner >> 2) & 1, (corner >> 1) & 1, corner & 1
            slot = slot_of(cx + dx, cy + dy, cz + dz, sy, sz, dense, size, offset)
            weight = (wx if dx else 1.0 - wx) * (wy if dy else 1.0 - wy) * (wz if dz else 1.0 - wz)
            entry = tl.load(table + slot * N_FEATURES + f, mask=mask, other=0.0)
            value += weight * entry
        tl.store(out + offs * row + level * N_FEATURES + f, value, mask=mask)


@triton.jit
def backward_kernel(
    points, grad_out, grad_table, scales, resolutions, offsets, sizes, n_dense, n_points, row,
    N_FEATURES: tl.constexpr, BLOCK: tl.constexpr,
):  # fmt: skip
    block = tl.program_id(0)
    level = tl.program_id(1)
    offs = block * BLOCK + tl.arange(0, BLOCK)
    mask = offs < n_points
    cx, cy, cz, wx, wy, wz, sy, sz, dense, size, offset = corner_slots(
        points, offs, mask, level, scales, resolutions, offsets, sizes, n_dense
    )
    for f in tl.static_range(N_FEATURES):
        upstream = tl.load(grad_out + offs * row + level * N_FEATURES + f, mask=mask, other=0.0)
        for corner in tl.static_range(8):
            dx, dy, dz = (corner >> 2) & 1, (corner >> 1) & 1, corner & 1
            slot = slot_of(cx + dx, cy + dy, cz + dz, sy, sz, dense, size, offset)
            weight = (wx if dx else 1.0 - wx) * (wy if dy else 1.0 - wy) * (wz if dz else 1.0 - wz)
            tl.atomic_add(grad_table + slot * N_FEATURES + f, weight * upstream, mask=mask)
