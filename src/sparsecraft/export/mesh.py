"""Mesh extraction: two-pass, block-wise marching cubes of an SDF, vertex normals and colours, written
atomically as PLY in the world frame."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh
from skimage.measure import marching_cubes

from sparsecraft.errors import NonFiniteError, SparseCraftError
from sparsecraft.scene.io import atomic_write_bytes


@dataclass
class Mesh:
    """vertices: (V, 3) float32; faces: (F, 3) int64; normals, colours: (V, 3) float32 or None."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None
    colours: np.ndarray | None = None

    @property
    def is_empty(self) -> bool:
        return self.faces.shape[0] == 0

    def transformed(self, transform: np.ndarray) -> Mesh:
        """Apply a (4, 4) similarity; normals rotate with it."""
        linear = transform[:3, :3]
        vertices = self.vertices @ linear.T + transform[:3, 3]
        normals = None
        if self.normals is not None:
            normals = self.normals @ np.linalg.inv(linear)
            normals /= np.linalg.norm(normals, axis=-1, keepdims=True).clip(1e-12)
        return Mesh(vertices.astype(np.float32), self.faces, normals, self.colours)

    def with_faces(self, face_index: np.ndarray) -> Mesh:
        """The faces ``face_index`` (K,) and the vertices they use, with their normals and colours."""
        faces = self.faces[face_index]
        used, inverse = np.unique(faces.reshape(-1), return_inverse=True)

        def pick(values: np.ndarray | None) -> np.ndarray | None:
            return None if values is None else values[used]

        return Mesh(
            self.vertices[used],
            inverse.reshape(-1, 3).astype(np.int64),
            pick(self.normals),
            pick(self.colours),
        )

    def to_trimesh(self) -> trimesh.Trimesh:
        colours = None if self.colours is None else (np.clip(self.colours, 0, 1) * 255).astype(np.uint8)
        return trimesh.Trimesh(
            self.vertices, self.faces, vertex_normals=self.normals, vertex_colors=colours, process=False
        )


def _grid_axes(lower: np.ndarray, upper: np.ndarray, resolution: int) -> list[np.ndarray]:
    return [np.linspace(lower[i], upper[i], resolution) for i in range(3)]


def _lattice_points(xs: np.ndarray, ys: np.ndarray, zs: np.ndarray) -> torch.Tensor:
    """(X, Y, Z, 3) float32 lattice of the axes' coordinates."""
    axes = [torch.as_tensor(values, dtype=torch.float32) for values in (xs, ys, zs)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)


@torch.no_grad()
def _evaluate_points(
    sdf_fn: Callable[[torch.Tensor], torch.Tensor],
    points: torch.Tensor,
    device: torch.device | str,
    chunk: int,
) -> np.ndarray:
    """sdf_fn over points (P, 3) in chunks -> (P,) float32; NonFiniteError when any value is not finite."""
    values = torch.cat([sdf_fn(part.to(device)).float().cpu() for part in points.split(chunk)])
    bad = int((~torch.isfinite(values)).sum())
    if bad:
        raise NonFiniteError(
            f"mesh extraction: the SDF is non-finite at {bad} lattice points (the network diverged)"
        )
    return values.numpy()


def _evaluate_block(
    sdf_fn: Callable[[torch.Tensor], torch.Tensor],
    xs: np.ndarray,
    ys: np.ndarray,
    zs: np.ndarray,
    device: torch.device | str,
    chunk: int,
    shell: SurfaceShell | None = None,
) -> np.ndarray:
    """sdf_fn on the lattice of the axes -> (X, Y, Z) float32; with a ``shell``, only at the samples it
    puts near the surface, its stand-in values elsewhere."""
    if shell is None:
        points = _lattice_points(xs, ys, zs).reshape(-1, 3)
        return _evaluate_points(sdf_fn, points, device, chunk).reshape(len(xs), len(ys), len(zs))
    values, near = shell.stand_in(xs, ys, zs)
    if near.any():
        points = _lattice_points(xs, ys, zs)[torch.from_numpy(near)]
        values[near] = _evaluate_points(sdf_fn, points, device, chunk)
    return values


@dataclass
class SdfLattice:
    """SDF samples on a regular lattice: values (Nx, Ny, Nz) at lower + index * spacing."""

    values: np.ndarray
    lower: np.ndarray
    spacing: np.ndarray

    def cell_min_abs(self) -> np.ndarray:
        """(Nx-1, Ny-1, Nz-1): the smallest |SDF| among each lattice cell's 8 corners."""
        magnitude = np.abs(self.values)
        nx, ny, nz = (count - 1 for count in magnitude.shape)
        corners = [
            magnitude[a : a + nx, b : b + ny, c : c + nz] for a in (0, 1) for b in (0, 1) for c in (0, 1)
        ]
        return np.minimum.reduce(corners)

    def may_hold_surface(self, box_lower: np.ndarray, box_upper: np.ndarray, margin: float) -> bool:
        """False when every lattice sample around the box is farther than ``margin`` from the zero set
        by its |SDF|: then no surface crosses the box (for an SDF whose slope stays below
        margin / (half a cell diagonal), which a margin of a few cell diagonals leaves to spare)."""
        first = np.floor((box_lower - self.lower) / self.spacing).astype(int) - 1
        last = np.ceil((box_upper - self.lower) / self.spacing).astype(int) + 1
        first = np.clip(first, 0, np.array(self.values.shape) - 1)
        last = np.clip(last, 0, np.array(self.values.shape) - 1)
        around = self.values[first[0] : last[0] + 1, first[1] : last[1] + 1, first[2] : last[2] + 1]
        return bool(np.abs(around).min() <= margin)


class SurfaceShell:
    """The points of a fine lattice that a coarse one puts near the surface, and a stand-in for the rest.

    Every corner of a fine cube that the surface crosses lies within a fine cell diagonal of it. A point
    in a coarse cell whose 8 corners all have |SDF| above the coarse diagonal plus that lies farther from
    the surface (for an SDF of slope <= 1; the margin is doubled, as for whole blocks, since the eikonal
    loss keeps the slope near 1, not below it). Such a point gets its cell's sign and that lower bound
    instead of an evaluation: no fine cube with one of them as a corner holds surface, so marching cubes
    makes the same triangles from the values of the points that were evaluated.
    """

    def __init__(self, coarse: SdfLattice, fine_diagonal: float) -> None:
        self.coarse = coarse
        self.cell_min = coarse.cell_min_abs()
        # The corners of a far cell share one sign (a sign change would put the surface between them).
        self.cell_sign = np.sign(coarse.values[:-1, :-1, :-1]).astype(np.float32)
        self.margin = 2.0 * (float(np.linalg.norm(coarse.spacing)) + fine_diagonal)

    def _cells(self, coordinates: np.ndarray, axis: int) -> np.ndarray:
        index = np.floor((coordinates - self.coarse.lower[axis]) / self.coarse.spacing[axis]).astype(int)
        return np.clip(index, 0, self.cell_min.shape[axis] - 1)

    def stand_in(self, xs: np.ndarray, ys: np.ndarray, zs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For the lattice of the axes: the stand-in values (X, Y, Z) float32 and which samples are near
        the surface (X, Y, Z) bool, those to evaluate instead."""
        cells = np.ix_(self._cells(xs, 0), self._cells(ys, 1), self._cells(zs, 2))
        bound = self.cell_min[cells]
        return (self.cell_sign[cells] * bound).astype(np.float32), bound <= self.margin


def marching_cubes_blocks(
    sdf_fn: Callable[[torch.Tensor], torch.Tensor],
    lower: np.ndarray,
    upper: np.ndarray,
    resolution: int,
    block_size: int = 64,
    device: torch.device | str = "cpu",
    chunk: int = 262144,
    coarse: SdfLattice | None = None,
    keep_values: bool = False,
    on_block: Callable[[int, int], None] | None = None,
) -> tuple[Mesh, SdfLattice | None]:
    """Zero level set of ``sdf_fn`` on a resolution^3 lattice over the box [lower, upper].

    The lattice is processed in blocks of ``block_size``^3 samples that overlap by one sample, so that
    neighbouring blocks produce the same boundary vertices, which are merged afterwards. Blocks without a
    sign change are skipped; with a ``coarse`` lattice, blocks it shows to be far from the surface
    (2 coarse cell diagonals) are not even evaluated, and in the others only the samples it puts near
    the surface are (``SurfaceShell``). sdf_fn maps (P, 3) to (P,). Returns the Mesh, with
    outward faces, and with ``keep_values`` the whole lattice of SDF values (else None). ``on_block``
    is called with (blocks evaluated, blocks to evaluate) after each block.
    """
    axes = _grid_axes(lower, upper, resolution)
    spacing = (upper - lower) / (resolution - 1)
    starts = list(range(0, resolution - 1, block_size - 1))
    values_all = np.empty((resolution,) * 3, np.float32) if keep_values else None
    margin = 2.0 * float(np.linalg.norm(coarse.spacing)) if coarse is not None else 0.0
    blocks = []
    for i in starts:
        for j in starts:
            for k in starts:
                xs = axes[0][i : i + block_size]
                ys = axes[1][j : j + block_size]
                zs = axes[2][k : k + block_size]
                if min(len(xs), len(ys), len(zs)) < 2:
                    continue
                box_lower = np.array([xs[0], ys[0], zs[0]])
                box_upper = np.array([xs[-1], ys[-1], zs[-1]])
                if coarse is not None and not coarse.may_hold_surface(box_lower, box_upper, margin):
                    continue
                blocks.append(((i, j, k), (xs, ys, zs), box_lower))
    shell = None if coarse is None else SurfaceShell(coarse, float(np.linalg.norm(spacing)))
    vertices, faces, offset = [], [], 0
    for done, ((i, j, k), (xs, ys, zs), box_lower) in enumerate(blocks, start=1):
        values = _evaluate_block(sdf_fn, xs, ys, zs, device, chunk, shell)
        if values_all is not None:
            values_all[i : i + len(xs), j : j + len(ys), k : k + len(zs)] = values
        if on_block is not None:
            on_block(done, len(blocks))
        if values.min() > 0 or values.max() < 0:
            continue
        # Marching cubes on -sdf so that faces wind outward for an inside-negative SDF.
        verts, tris, _, _ = marching_cubes(-values, level=0.0, spacing=tuple(spacing))
        vertices.append(verts + box_lower)
        faces.append(tris + offset)
        offset += verts.shape[0]
    lattice = SdfLattice(values_all, np.asarray(lower, float), spacing) if keep_values else None
    if not vertices:
        return Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64)), lattice
    merged = trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces), process=False)
    merged.merge_vertices(digits_vertex=int(max(0, -np.log10(spacing.min() * 1e-3))))
    merged.remove_unreferenced_vertices()
    return Mesh(merged.vertices.astype(np.float32), merged.faces.astype(np.int64)), lattice


DEFAULT_COARSE_RESOLUTION = 128


def carved_sdf(
    sdf_fn: Callable[[torch.Tensor], torch.Tensor],
    region: Callable[[torch.Tensor], torch.Tensor],
    floor: float,
) -> Callable[[torch.Tensor], torch.Tensor]:
    """``sdf_fn`` raised to at least ``floor`` (> 0) outside ``region`` (points (P, 3) -> (P,) bool), so
    that marching cubes finds no surface there; inside, the SDF is unchanged."""

    def carved(points: torch.Tensor) -> torch.Tensor:
        values = sdf_fn(points)
        return torch.where(region(points), values, values.clamp(min=floor))

    return carved


def extract_mesh(
    sdf_fn: Callable[[torch.Tensor], torch.Tensor],
    radius: float,
    resolution: int = 512,
    coarse_resolution: int | None = None,
    block_size: int = 64,
    device: torch.device | str = "cpu",
    on_block: Callable[[int, int], None] | None = None,
) -> Mesh:
    """Two passes (method.md s8.1): the whole cube [-R, R]^3 at ``coarse_resolution`` (default
    min(resolution, 128)), then the first mesh's bounding box grown by 10% per side (clamped to the
    cube) at ``resolution``, evaluated only in the blocks that the coarse lattice puts near the
    surface. Returns the scene-frame mesh (possibly empty). ``on_block``: the fine pass's progress
    (see ``marching_cubes_blocks``)."""
    cube_lower, cube_upper = np.full(3, -radius), np.full(3, radius)
    coarse_resolution = coarse_resolution or min(resolution, DEFAULT_COARSE_RESOLUTION)
    first, lattice = marching_cubes_blocks(
        sdf_fn, cube_lower, cube_upper, coarse_resolution, block_size, device, keep_values=True
    )
    if first.is_empty:
        return first
    lower, upper = first.vertices.min(axis=0), first.vertices.max(axis=0)
    margin = 0.1 * (upper - lower)
    lower = np.maximum(lower - margin, cube_lower)
    upper = np.minimum(upper + margin, cube_upper)
    mesh, _ = marching_cubes_blocks(
        sdf_fn, lower, upper, resolution, block_size, device, coarse=lattice, on_block=on_block
    )
    return mesh


@torch.no_grad()
def attach_normals_and_colours(
    mesh: Mesh,
    geometry_fn: Callable[[torch.Tensor], tuple],
    diffuse_fn: Callable[[torch.Tensor], torch.Tensor] | None,
    device: torch.device | str = "cpu",
    chunk: int = 65536,
) -> Mesh:
    """Vertex normals from the SDF gradient and diffuse vertex colours from the radiance field.

    geometry_fn: (P, 3) -> (sdf (P,), gradient (P, 3), feature (P, F)); diffuse_fn: feature -> (P, 3).
    """
    if mesh.is_empty:
        return mesh
    normals, colours = [], []
    for part in torch.from_numpy(mesh.vertices).split(chunk):
        _, gradient, feature = geometry_fn(part.to(device))
        normals.append(torch.nn.functional.normalize(gradient, dim=-1).cpu())
        if diffuse_fn is not None:
            colours.append(diffuse_fn(feature).clamp(0, 1).cpu())
    return Mesh(
        mesh.vertices,
        mesh.faces,
        torch.cat(normals).numpy().astype(np.float32),
        torch.cat(colours).numpy().astype(np.float32) if colours else None,
    )


def write_mesh_atomic(mesh: Mesh, path: str | Path) -> Path:
    """Write a PLY through a temporary file in the same folder and rename it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if mesh.is_empty:
        raise SparseCraftError(f"refusing to write an empty mesh to {path}: the SDF has no zero crossing")
    return atomic_write_bytes(path, mesh.to_trimesh().export(file_type="ply"))
