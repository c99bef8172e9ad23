"""Analytic signed distance functions of a few primitives (torch, batched, dtype/device taken from the input).

Every shape is a small frozen dataclass holding plain Python numbers, so shapes (and the scenes built from
them) pickle and copy cleanly. ``sdf(points: (P, 3)) -> (P,)`` is the exact Euclidean signed distance
(negative inside) for every primitive here; a union of primitives (``min``) is exact outside and a
1-Lipschitz lower bound of the distance inside, which is all sphere tracing and marching cubes need.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]

IDENTITY: Mat3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def rotation_about(axis: Vec3, angle_deg: float) -> Mat3:
    """Rodrigues rotation (3, 3) about ``axis`` by ``angle_deg`` degrees, as nested tuples."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    theta = math.radians(angle_deg)
    cross = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    rot = np.eye(3) + math.sin(theta) * cross + (1.0 - math.cos(theta)) * (cross @ cross)
    return tuple(tuple(float(v) for v in row) for row in rot)  # type: ignore[return-value]


def compose_rotations(first: Mat3, then: Mat3) -> Mat3:
    """The rotation applying ``first`` and then ``then`` (matrix product then @ first)."""
    rot = np.asarray(then, dtype=np.float64) @ np.asarray(first, dtype=np.float64)
    return tuple(tuple(float(v) for v in row) for row in rot)  # type: ignore[return-value]


def _tensor(values: Vec3 | tuple[Vec3, ...], like: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(values, dtype=like.dtype, device=like.device)


def to_local(points: torch.Tensor, centre: Vec3, rotation: Mat3) -> torch.Tensor:
    """Coordinates of world points in a frame with origin ``centre`` and axes = columns of ``rotation``.

    points: (P, 3). Returns (P, 3). ``rotation`` maps local to world, so local = R^T (p - c).
    """
    return (points - _tensor(centre, points)) @ _tensor(rotation, points)


def rounded_box_distance(excess: torch.Tensor, rounding: float) -> torch.Tensor:
    """Signed distance (P,) to a box with edges rounded by ``rounding``, from how far each point lies
    beyond the inner box (the box shrunk by ``rounding``) along each of its D axes, ``excess`` (P, D):
    the distance to the inner box (outside) or minus the depth in it (inside), less ``rounding``."""
    outside = excess.clamp(min=0.0).norm(dim=-1)
    inside = excess.max(dim=-1).values.clamp(max=0.0)
    return outside + inside - rounding


class Shape:
    """Base class: a solid with an analytic signed distance."""

    def sdf(self, points: torch.Tensor) -> torch.Tensor:  # pragma: no cover - interface
        """points: (P, 3) -> signed distances (P,)."""
        raise NotImplementedError


@dataclass(frozen=True)
class Sphere(Shape):
    centre: Vec3
    radius: float

    def sdf(self, points: torch.Tensor) -> torch.Tensor:
        return (points - _tensor(self.centre, points)).norm(dim=-1) - self.radius


@dataclass(frozen=True)
class PosedShape(Shape):
    """A solid whose distance is written in its own frame: origin ``centre``, axes the columns of
    ``rotation`` (see :func:`to_local`). ``rotation`` is keyword-only so that it can stay last in every
    subclass's constructor, after the subclass's own sizes."""

    centre: Vec3
    rotation: Mat3 = field(default=IDENTITY, kw_only=True)

    def local_sdf(self, local: torch.Tensor) -> torch.Tensor:  # pragma: no cover - interface
        """local: (P, 3) points in the shape's frame -> signed distances (P,)."""
        raise NotImplementedError

    def sdf(self, points: torch.Tensor) -> torch.Tensor:
        return self.local_sdf(to_local(points, self.centre, self.rotation))


@dataclass(frozen=True)
class RoundedShape(PosedShape):
    """A posed solid whose edges are rounded by ``rounding`` with its outer size kept: the distance to
    the solid shrunk by ``rounding``, less ``rounding`` (:func:`rounded_box_distance`). ``rounding`` is
    keyword-only, like ``rotation``, because a dataclass puts a base's fields before the subclass's sizes."""

    rounding: float = field(kw_only=True)

    def inner_excess(self, local: torch.Tensor) -> torch.Tensor:  # pragma: no cover - interface
        """local: (P, 3) -> each point's excess over the shrunk solid along each of its D axes (P, D)."""
        raise NotImplementedError

    def local_sdf(self, local: torch.Tensor) -> torch.Tensor:
        return rounded_box_distance(self.inner_excess(local), self.rounding)


@dataclass(frozen=True)
class RoundedBox(RoundedShape):
    """Box with half extents ``half_size`` whose edges are rounded with ``rounding`` (outer size kept)."""

    half_size: Vec3

    def inner_excess(self, local: torch.Tensor) -> torch.Tensor:
        inner_box = _tensor(self.half_size, local) - self.rounding
        return local.abs() - inner_box


@dataclass(frozen=True)
class Torus(PosedShape):
    """Torus around the local z axis: tube of radius ``minor`` around a circle of radius ``major``."""

    major: float
    minor: float

    def local_sdf(self, local: torch.Tensor) -> torch.Tensor:
        ring = local[:, :2].norm(dim=-1) - self.major
        return torch.stack([ring, local[:, 2]], dim=-1).norm(dim=-1) - self.minor


@dataclass(frozen=True)
class Capsule(Shape):
    """All points within ``radius`` of the segment ``start``-``end``."""

    start: Vec3
    end: Vec3
    radius: float

    def sdf(self, points: torch.Tensor) -> torch.Tensor:
        a = _tensor(self.start, points)
        ba = _tensor(self.end, points) - a
        pa = points - a
        h = ((pa @ ba) / (ba @ ba)).clamp(0.0, 1.0)
        return (pa - h[:, None] * ba).norm(dim=-1) - self.radius


@dataclass(frozen=True)
class RoundedCylinder(RoundedShape):
    """Cylinder around the local z axis (radius, half height) with edges rounded by ``rounding``."""

    radius: float
    half_height: float

    def inner_excess(self, local: torch.Tensor) -> torch.Tensor:
        radial = local[:, :2].norm(dim=-1) - (self.radius - self.rounding)
        axial = local[:, 2].abs() - (self.half_height - self.rounding)
        return torch.stack([radial, axial], dim=-1)


@dataclass(frozen=True)
class PolylineTube(Shape):
    """All points within ``radius`` of a closed polyline (exact distance to the polyline, minus radius).

    vertices: M points of the closed loop (segment i joins vertex i to vertex (i + 1) mod M).
    Queries inside a box around the curve look up, per cell of size ``cell_size``, the few segments that
    can be nearest to any point of that cell (segments within d_min(cell centre) + one cell diagonal of
    the centre: exact by the triangle inequality), so the cost per point is ~10 segments, not M.
    """

    vertices: tuple[Vec3, ...]
    radius: float
    cell_size: float = 0.03
    margin: float = 0.3
    _cache: dict = field(default_factory=dict, compare=False, repr=False, hash=False)

    def _segments(self, like: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Segment starts a (M, 3), directions ba (M, 3) and 1 / |ba|^2 (M,) in ``like``'s dtype/device."""
        key = ("segments", like.dtype, like.device)
        if key not in self._cache:
            a = _tensor(self.vertices, like)
            ba = torch.roll(a, shifts=-1, dims=0) - a
            self._cache[key] = (a, ba, 1.0 / (ba * ba).sum(-1))
        return self._cache[key]

    def _all_segment_distances(self, points: torch.Tensor) -> torch.Tensor:
        """Distances (P, M) from points (P, 3) to every segment (direct formula, no cancellation)."""
        a, ba, inv_len2 = self._segments(points)
        pa = points[:, None, :] - a
        h = ((pa * ba).sum(-1) * inv_len2).clamp(0.0, 1.0)
        return (pa - h[..., None] * ba).norm(dim=-1)

    def _cells(self, like: torch.Tensor) -> dict:
        """Cell grid over the curve's box (+ margin) with per-cell candidate segments in CSR form."""
        key = ("cells", like.device)
        if key not in self._cache:
            curve = torch.tensor(self.vertices, dtype=torch.float64)
            lo = curve.min(dim=0).values - self.margin
            counts = torch.ceil((curve.max(dim=0).values + self.margin - lo) / self.cell_size).long()
            axes = [
                (torch.arange(int(n), dtype=torch.float64) + 0.5) * self.cell_size + o
                for o, n in zip(lo, counts)
            ]
            centres = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
            shell = self.cell_size * math.sqrt(3.0) + 1e-6  # twice the half diagonal, plus rounding slack
            rows = []
            for start in range(0, centres.shape[0], 4096):
                dist = self._all_segment_distances(centres[start : start + 4096])
                rows.append(dist <= dist.min(dim=-1, keepdim=True).values + shell)
            candidates = torch.cat(rows)
            per_cell = candidates.sum(dim=-1)
            offsets = torch.cumsum(per_cell, 0) - per_cell
            self._cache[key] = {
                "lo": lo.to(like.device),
                "counts": counts.to(like.device),
                "per_cell": per_cell.to(like.device),
                "offsets": offsets.to(like.device),
                "segments": candidates.nonzero()[:, 1].to(like.device),  # row-major: grouped by cell
            }
        return self._cache[key]

    def _nearest_all(self, points: torch.Tensor, chunk: int = 4096) -> tuple[torch.Tensor, torch.Tensor]:
        """Brute force over all segments (for points outside the cell grid)."""
        a, ba, inv_len2 = self._segments(points)
        distances, params = [], []
        for start in range(0, points.shape[0], chunk):
            p = points[start : start + chunk]
            pa = p[:, None, :] - a
            h = ((pa * ba).sum(-1) * inv_len2).clamp(0.0, 1.0)
            dist, index = (pa - h[..., None] * ba).norm(dim=-1).min(dim=-1)
            distances.append(dist)
            params.append((index.to(p.dtype) + h.gather(1, index[:, None])[:, 0]) / a.shape[0])
        return torch.cat(distances), torch.cat(params)

    def _nearest_cells(
        self, points: torch.Tensor, cell_ids: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Exact nearest distance (P,) and curve parameter (P,) using the candidates of each point's cell."""
        cells = self._cells(points)
        a, ba, inv_len2 = self._segments(points)
        count = cells["per_cell"][cell_ids]
        pair_point = torch.repeat_interleave(torch.arange(points.shape[0], device=points.device), count)
        first_pair = torch.cumsum(count, 0) - count
        pair_rank = torch.arange(pair_point.shape[0], device=points.device) - first_pair[pair_point]
        segment = cells["segments"][cells["offsets"][cell_ids][pair_point] + pair_rank]
        pa = points[pair_point] - a[segment]
        seg = ba[segment]
        h = ((pa * seg).sum(-1) * inv_len2[segment]).clamp(0.0, 1.0)
        dist = (pa - h[:, None] * seg).norm(dim=-1)
        inf = torch.full((points.shape[0],), math.inf, dtype=points.dtype, device=points.device)
        nearest = inf.scatter_reduce(0, pair_point, dist, reduce="amin")
        winner = dist.detach() == nearest.detach()[pair_point]
        param = torch.zeros_like(nearest).scatter(
            0, pair_point[winner], ((segment.to(points.dtype) + h) / a.shape[0])[winner].detach()
        )
        return nearest, param

    def nearest(self, points: torch.Tensor, chunk: int = 131072) -> tuple[torch.Tensor, torch.Tensor]:
        """Distance to the polyline (P,) and the curve parameter u in [0, 1) of the nearest point (P,)."""
        cells = self._cells(points)
        lo = cells["lo"].to(points.dtype)
        ijk = torch.floor((points.detach() - lo) / self.cell_size).long()
        inside = ((ijk >= 0) & (ijk < cells["counts"])).all(dim=-1)
        ny, nz = int(cells["counts"][1]), int(cells["counts"][2])
        cell_ids = (ijk[:, 0] * ny + ijk[:, 1]) * nz + ijk[:, 2]
        distance = points.new_zeros(points.shape[0])
        param = points.new_zeros(points.shape[0])
        index_in = inside.nonzero()[:, 0]
        for start in range(0, index_in.shape[0], chunk):
            index = index_in[start : start + chunk]
            d, u = self._nearest_cells(points[index], cell_ids[index])
            distance = distance.index_put((index,), d)
            param[index] = u
        index_out = (~inside).nonzero()[:, 0]
        if index_out.numel() > 0:
            d, u = self._nearest_all(points[index_out])
            distance = distance.index_put((index_out,), d)
            param[index_out] = u
        return distance, param

    def sdf(self, points: torch.Tensor) -> torch.Tensor:
        return self.nearest(points)[0] - self.radius


def torus_knot_curve(
    p: int,
    q: int,
    major: float,
    minor: float,
    num_points: int,
    centre: Vec3 = (0.0, 0.0, 0.0),
    rotation: Mat3 = IDENTITY,
) -> tuple[Vec3, ...]:
    """Vertices (num_points, 3) of a (p, q) torus knot winding around a torus (major, minor radii)."""
    phi = np.linspace(0.0, 2.0 * np.pi, num_points, endpoint=False)
    ring = major + minor * np.cos(q * phi)
    curve = np.stack([ring * np.cos(p * phi), ring * np.sin(p * phi), minor * np.sin(q * phi)], axis=-1)
    curve = curve @ np.asarray(rotation, dtype=np.float64).T + np.asarray(centre, dtype=np.float64)
    return tuple(tuple(float(v) for v in row) for row in curve)  # type: ignore[return-value]


def union(shapes: list[Shape] | tuple[Shape, ...], points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed distance of the union (P,) and the index of the closest shape (P,) int64."""
    stacked = torch.stack([shape.sdf(points) for shape in shapes], dim=-1)
    values, labels = stacked.min(dim=-1)
    return values, labels
