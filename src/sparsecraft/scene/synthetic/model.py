"""The model of a synthetic scene: solids (``Part``) with procedural textures (``Texture``) and Blinn-Phong
appearance, a light (``Lighting``), and ``SyntheticModel``, their union as one exact SDF with per-point
albedo and specular terms, in the scene frame (z up, object inside the unit sphere)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from sparsecraft.errors import SceneError
from sparsecraft.scene.sdf_shapes import IDENTITY, Mat3, PolylineTube, Shape, Vec3, union
from sparsecraft.scene.synthetic.grid import DistanceGrid

DISTANCE_GRID_SPACING = 0.02


@dataclass(frozen=True)
class Texture:
    """Procedural albedo: two colours blended by a soft pattern, plus a smooth low-frequency variation.

    pattern: "checker_xy" (ground), "checker_3d", "stripes" (along the local z axis), "rings" (around the
    local z axis, ``period`` = number of rings) or "curve" (along a PolylineTube, ``period`` = number of
    bands). ``waves`` holds smooth sinusoids (dx, dy, dz, frequency, phase_r, phase_g, phase_b).
    """

    colour_a: Vec3
    colour_b: Vec3
    pattern: str
    period: float
    centre: Vec3 = (0.0, 0.0, 0.0)
    rotation: Mat3 = IDENTITY
    phase: float = 0.0
    waves: tuple[tuple[float, ...], ...] = ()
    variation: float = 0.08
    sharpness: float = 2.5
    rainbow: float = 0.0

    def pattern_value(self, points: torch.Tensor, curve_u: torch.Tensor | None = None) -> torch.Tensor:
        """The pattern in [-1, 1] at points (P, 3); ``curve_u`` (P,) is needed by the "curve" pattern."""
        local = (points - points.new_tensor(self.centre)) @ points.new_tensor(self.rotation)
        k = math.pi / self.period
        if self.pattern == "checker_xy":
            return torch.sin(k * local[:, 0] + self.phase) * torch.sin(k * local[:, 1] + 0.7 * self.phase)
        if self.pattern == "checker_3d":
            s = torch.sin(k * local + self.phase)
            return s[:, 0] * s[:, 1] * s[:, 2] * 1.5
        if self.pattern == "stripes":
            return torch.sin(k * local[:, 2] + self.phase)
        if self.pattern == "rings":
            angle = torch.atan2(local[:, 1], local[:, 0])
            return torch.sin(self.period * angle + self.phase)
        if self.pattern == "curve" and curve_u is not None:
            return torch.sin(2.0 * math.pi * self.period * curve_u + self.phase)
        raise SceneError(f"texture pattern {self.pattern!r} is unknown or lacks its curve parameter")

    def albedo(self, points: torch.Tensor, shape: Shape) -> torch.Tensor:
        """Albedo (P, 3) in [0.03, 0.97] at points (P, 3) on (or near) ``shape``."""
        curve_u = shape.nearest(points)[1] if isinstance(shape, PolylineTube) else None
        s = self.pattern_value(points, curve_u)
        blend = 0.5 + 0.5 * torch.tanh(self.sharpness * s) / math.tanh(self.sharpness)
        a = points.new_tensor(self.colour_a)
        b = points.new_tensor(self.colour_b)
        colour = a + blend[:, None] * (b - a)
        if self.rainbow > 0 and curve_u is not None:
            offsets = points.new_tensor([0.0, 2.0 * math.pi / 3.0, 4.0 * math.pi / 3.0])
            colour = colour + self.rainbow * torch.cos(2.0 * math.pi * curve_u[:, None] + offsets)
        for wave in self.waves:
            direction = points.new_tensor(wave[:3])
            phases = points.new_tensor(wave[4:7])
            colour = colour + self.variation * torch.sin(wave[3] * (points @ direction)[:, None] + phases)
        return colour.clamp(0.03, 0.97)


@dataclass(frozen=True)
class Part:
    """One solid of a scene with its surface appearance (Blinn-Phong specular strength and exponent)."""

    name: str
    shape: Shape
    texture: Texture
    specular: float
    shininess: float
    # An expensive shape is evaluated exactly only where its distance grid cannot rule it out.
    expensive: bool = False


@dataclass(frozen=True)
class Lighting:
    """A directional light (``direction`` points towards the light) plus ambient, and the sky colours."""

    direction: Vec3 = (-0.35, -0.55, 0.76)
    ambient: float = 0.3
    diffuse: float = 0.75
    sky_top: Vec3 = (0.62, 0.68, 0.78)
    sky_bottom: Vec3 = (0.30, 0.29, 0.29)


@dataclass(frozen=True)
class SyntheticModel:
    """An analytic scene in the scene frame: parts, lighting and the box that contains every surface."""

    name: str
    parts: tuple[Part, ...]
    bounds_min: Vec3
    bounds_max: Vec3
    bounding_radius: float
    lighting: Lighting = Lighting()
    _cache: dict = field(default_factory=dict, compare=False, repr=False, hash=False)

    def sdf(self, points: torch.Tensor) -> torch.Tensor:
        """Exact signed distance of the union of parts (exact outside). points: (P, 3) -> (P,)."""
        return self.sdf_and_labels(points)[0]

    __call__ = sdf

    def sdf_and_labels(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Signed distances (P,) and the index of the nearest part (P,) int64 at points (P, 3).

        An expensive part is evaluated only where its distance grid's lower bound does not already rule
        it out (bound >= the cheap parts' minimum), so the minimum, and the result, stay exact.
        """
        columns: list[torch.Tensor] = [points.new_empty(0)] * len(self.parts)
        current = points.new_full((points.shape[0],), math.inf)
        for index in sorted(range(len(self.parts)), key=lambda i: self.parts[i].expensive):
            part = self.parts[index]
            if part.expensive:
                grid = self.part_grid(index)
                needed = ((grid.lower_bound(points) < current) | ~grid.contains(points)).nonzero()[:, 0]
                value = points.new_full((points.shape[0],), math.inf)
                if needed.numel() > 0:
                    value = value.index_put((needed,), part.shape.sdf(points[needed]))
            else:
                value = part.shape.sdf(points)
            columns[index] = value
            current = torch.minimum(current, value)
        values, labels = torch.stack(columns, dim=-1).min(dim=-1)
        return values, labels

    def albedo(self, points: torch.Tensor, labels: torch.Tensor | None = None) -> torch.Tensor:
        """Diffuse albedo (P, 3) of the nearest part at points (P, 3)."""
        if labels is None:
            labels = self.sdf_and_labels(points)[1]
        out = points.new_zeros(points.shape[0], 3)
        for index, part in enumerate(self.parts):
            chosen = labels == index
            if chosen.any():
                out[chosen] = part.texture.albedo(points[chosen], part.shape)
        return out

    def specular(self, labels: torch.Tensor, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Specular strength (P,) and Blinn-Phong exponent (P,) for part labels (P,)."""
        strength = like.new_tensor([part.specular for part in self.parts])
        exponent = like.new_tensor([part.shininess for part in self.parts])
        return strength[labels], exponent[labels]

    def part_grid(self, index: int) -> DistanceGrid:
        """Distance grid of part ``index`` alone over the bounds (built once per model, then reused)."""
        key = ("part_grid", index)
        if key not in self._cache:
            shape = self.parts[index].shape
            self._cache[key] = DistanceGrid.build(
                shape.sdf, self.bounds_min, self.bounds_max, DISTANCE_GRID_SPACING
            )
        return self._cache[key]

    def distance_grid(self) -> DistanceGrid:
        """The exact SDF sampled on a regular grid over the bounds (built once per model, then reused)."""
        if "grid" not in self._cache:
            cheap = [part.shape for part in self.parts if not part.expensive]
            grid = DistanceGrid.build(
                lambda points: union(cheap, points)[0],
                self.bounds_min,
                self.bounds_max,
                DISTANCE_GRID_SPACING,
            )
            for index, part in enumerate(self.parts):
                if part.expensive:
                    grid.values = torch.minimum(grid.values, self.part_grid(index).values)
            self._cache["grid"] = grid
        return self._cache["grid"]
