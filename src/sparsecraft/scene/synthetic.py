"""Built-in synthetic scenes with exact ground truth: the package's demo and the basis of end-to-end tests.

A scene is an analytic SDF (a union of primitives standing on a textured ground disc) in the *scene frame*
(z up, object inside the unit sphere), seen by 49 cameras laid out like DTU's: a frontal partial hemisphere
of 5 rows at distance 2.8, all looking at the origin. Views are rendered by sphere tracing in torch with
Lambertian + ambient + Blinn-Phong shading, and come with exact z-depth, normals, albedo and masks. The
ground-truth mesh is marching cubes of the exact SDF. The world frame of the returned Scene is a similarity
of the scene frame (millimetre-like units), as a real dataset's would be.

Main entry point: :func:`make_synthetic_scene`.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import math
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from sparsecraft.errors import SceneError, ViewSelectionError
from sparsecraft.scene.cameras import image_rays, intrinsics_matrix, look_at, similarity_matrix
from sparsecraft.scene.io import atomic_write_bytes
from sparsecraft.scene.scene import GroundTruth, Scene
from sparsecraft.scene.sdf_shapes import (
    IDENTITY,
    Capsule,
    Mat3,
    PolylineTube,
    RoundedBox,
    RoundedCylinder,
    Shape,
    Sphere,
    Torus,
    Vec3,
    compose_rotations,
    rotation_about,
    torus_knot_curve,
    union,
)

# Bump whenever geometry, textures, shading or the camera layout change: it keys the on-disk caches.
CODE_VERSION = "synthetic-v1"

# ------------------------------------------------------------------------------------------ camera layout
# Five rows of elevation (degrees above the ground plane), lowest first; the rows hold 10, 9, 10, 10, 10
# cameras in serpentine order, so consecutive ids are neighbours and, as on DTU, views 23, 24 (middle row)
# and 33 (just above 24) form a close frontal triplet, and 42, 43, 44 a frontal triplet on the top row.
LAYOUT_ROW_COUNTS = (10, 9, 10, 10, 10)
LAYOUT_ROW_ELEVATIONS_DEG = (12.0, 21.0, 30.0, 39.0, 48.0)
LAYOUT_ROW_AZIMUTH_HALF_SPAN_DEG = (56.0, 52.0, 48.0, 44.0, 40.0)
NUM_LAYOUT_VIEWS = sum(LAYOUT_ROW_COUNTS)
CAMERA_DISTANCE = 2.8
FOCAL_OVER_WIDTH = 1.3
# Scene z is up; cameras sit on the -y side of the object (azimuth 0 looks along +y).
WORLD_UP = (0.0, 0.0, 1.0)

# The world frame is a similarity of the scene frame, like DTU millimetres: x_world = s R x_scene + t.
WORLD_SCALE = 100.0
WORLD_ROTATION: Mat3 = compose_rotations(
    rotation_about((1.0, 0.0, 0.0), 90.0), rotation_about((0.0, 0.0, 1.0), 25.0)
)
WORLD_TRANSLATION = (35.0, -20.0, 610.0)

GROUND_TOP = -0.3
DISTANCE_GRID_SPACING = 0.02


# ----------------------------------------------------------------------------------------------- textures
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


def _smooth_waves(rng: np.random.Generator, count: int = 3) -> tuple[tuple[float, ...], ...]:
    """Random low-frequency sinusoids (unit direction, frequency 2-5 rad per scene unit, RGB phases)."""
    waves = []
    for _ in range(count):
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        frequency = rng.uniform(2.0, 5.0)
        phases = rng.uniform(0.0, 2.0 * np.pi, size=3)
        waves.append(tuple(float(v) for v in (*direction, frequency, *phases)))
    return tuple(waves)


# ------------------------------------------------------------------------------------------- scene model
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


_GEOMETRY_CACHES: dict[str, dict] = {}


def _geometry_cache(name: str) -> dict:
    """Grids depend on the geometry only, which the seed does not change: share them across seeds."""
    return _GEOMETRY_CACHES.setdefault(name, {})


def _ground_part(rng: np.random.Generator) -> Part:
    shape = RoundedCylinder(centre=(0.0, 0.0, GROUND_TOP - 0.02), radius=0.9, half_height=0.02, rounding=0.01)
    texture = Texture(
        colour_a=(0.82, 0.74, 0.60),
        colour_b=(0.33, 0.26, 0.22),
        pattern="checker_xy",
        period=0.15,
        phase=float(rng.uniform(0.0, 2.0 * np.pi)),
        rotation=rotation_about((0.0, 0.0, 1.0), float(rng.uniform(-10.0, 10.0))),
        waves=_smooth_waves(rng),
        variation=0.07,
    )
    return Part("ground", shape, texture, specular=0.06, shininess=12.0)


def _build_primitives(seed: int) -> SyntheticModel:
    rng = np.random.default_rng(seed)
    ground = _ground_part(rng)
    sphere = Part(
        "sphere",
        Sphere(centre=(-0.3, 0.12, GROUND_TOP + 0.25), radius=0.26),
        Texture(
            (0.80, 0.25, 0.20),
            (0.95, 0.80, 0.35),
            "checker_3d",
            period=0.13,
            phase=float(rng.uniform(0, 2 * np.pi)),
            waves=_smooth_waves(rng),
        ),
        specular=0.2,
        shininess=32.0,
    )
    box = Part(
        "box",
        RoundedBox(
            centre=(0.3, 0.18, GROUND_TOP + 0.195),
            half_size=(0.16, 0.16, 0.2),
            rounding=0.04,
            rotation=rotation_about((0.0, 0.0, 1.0), 30.0),
        ),
        Texture(
            (0.20, 0.45, 0.75),
            (0.85, 0.90, 0.95),
            "stripes",
            period=0.07,
            centre=(0.3, 0.18, GROUND_TOP),
            phase=float(rng.uniform(0, 2 * np.pi)),
            waves=_smooth_waves(rng),
        ),
        specular=0.2,
        shininess=32.0,
    )
    torus_rotation = rotation_about((1.0, 0.0, 0.0), 70.0)
    torus = Part(
        "torus",
        Torus(centre=(0.05, -0.4, GROUND_TOP + 0.235), major=0.19, minor=0.07, rotation=torus_rotation),
        Texture(
            (0.25, 0.65, 0.30),
            (0.90, 0.90, 0.55),
            "rings",
            period=9.0,
            centre=(0.05, -0.4, GROUND_TOP + 0.235),
            rotation=torus_rotation,
            phase=float(rng.uniform(0, 2 * np.pi)),
            waves=_smooth_waves(rng),
        ),
        specular=0.2,
        shininess=32.0,
    )
    capsule = Part(
        "capsule",
        Capsule(start=(-0.02, 0.5, GROUND_TOP + 0.06), end=(-0.02, 0.5, 0.3), radius=0.08),
        Texture(
            (0.55, 0.30, 0.70),
            (0.95, 0.75, 0.85),
            "stripes",
            period=0.09,
            phase=float(rng.uniform(0, 2 * np.pi)),
            waves=_smooth_waves(rng),
        ),
        specular=0.2,
        shininess=32.0,
    )
    return SyntheticModel(
        _cache=_geometry_cache("primitives"),
        name="primitives",
        parts=(ground, sphere, box, torus, capsule),
        bounds_min=(-0.93, -0.93, GROUND_TOP - 0.07),
        bounds_max=(0.93, 0.93, 0.43),
        bounding_radius=0.97,
    )


KNOT_TUBE_RADIUS = 0.075


def _knot_vertices(num_points: int = 160) -> tuple[Vec3, ...]:
    """A (2, 3) torus knot tilted by 25 degrees, lifted so that its tube just touches the ground disc."""
    rotation = rotation_about((1.0, 0.0, 0.0), 25.0)
    curve = np.asarray(
        torus_knot_curve(2, 3, major=0.34, minor=0.15, num_points=num_points, rotation=rotation)
    )
    lift = GROUND_TOP - 0.005 + KNOT_TUBE_RADIUS - curve[:, 2].min()
    curve[:, 2] += lift
    return tuple(tuple(float(v) for v in row) for row in curve)  # type: ignore[return-value]


@functools.lru_cache(maxsize=1)
def _knot_shape() -> PolylineTube:
    # One shared instance, so that its segment lookup table is built once per process, not per seed.
    return PolylineTube(vertices=_knot_vertices(), radius=KNOT_TUBE_RADIUS)


def _build_glossy(seed: int) -> SyntheticModel:
    rng = np.random.default_rng(seed)
    ground = _ground_part(rng)
    knot = Part(
        "knot",
        _knot_shape(),
        Texture(
            (0.55, 0.45, 0.40),
            (0.80, 0.75, 0.70),
            "curve",
            period=14.0,
            phase=float(rng.uniform(0, 2 * np.pi)),
            waves=_smooth_waves(rng),
            variation=0.05,
            rainbow=0.22,
        ),
        specular=0.7,
        shininess=90.0,
        expensive=True,
    )
    return SyntheticModel(
        _cache=_geometry_cache("glossy"),
        name="glossy",
        parts=(ground, knot),
        bounds_min=(-0.93, -0.93, GROUND_TOP - 0.07),
        bounds_max=(0.93, 0.93, max(v[2] for v in knot.shape.vertices) + KNOT_TUBE_RADIUS + 0.05),
        bounding_radius=0.97,
    )


_BUILDERS = {"primitives": _build_primitives, "glossy": _build_glossy}
_MODELS: dict[tuple[str, int], SyntheticModel] = {}
_MESHES: dict[tuple[str, int], tuple[torch.Tensor, torch.Tensor]] = {}


def synthetic_scene_names() -> list[str]:
    """Names accepted by :func:`make_synthetic_scene`."""
    return list(_BUILDERS)


def _check_name(name: str) -> None:
    if name not in _BUILDERS:
        raise SceneError(
            f"unknown synthetic scene {name!r}; known scenes: {', '.join(synthetic_scene_names())}"
        )


def synthetic_model(name: str = "primitives", seed: int = 0) -> SyntheticModel:
    """The analytic model of a named scene (cached per name and seed; the seed only changes textures)."""
    _check_name(name)
    key = (name, int(seed))
    if key not in _MODELS:
        _MODELS[key] = _BUILDERS[name](int(seed))
    return _MODELS[key]


def scene_bounding_radius(name: str = "primitives") -> float:
    """Radius of a sphere about the origin that contains every surface of the scene (scene units)."""
    return synthetic_model(name).bounding_radius


# --------------------------------------------------------------------------------- distance grid / tracing
@dataclass
class DistanceGrid:
    """The exact SDF sampled at grid nodes origin + spacing * (i, j, k); values: (Nx, Ny, Nz) float32.

    Trilinear interpolation of a 1-Lipschitz function is within one cell diagonal of it, so
    ``interpolated - diagonal`` is a safe sphere-tracing step that costs one lookup instead of an exact
    evaluation. (The best single-corner Lipschitz bound is tighter but several times slower on CPU.)
    """

    origin: tuple[float, float, float]
    spacing: float
    values: torch.Tensor

    @classmethod
    def build(
        cls,
        sdf: Callable[[torch.Tensor], torch.Tensor],
        bounds_min: Vec3,
        bounds_max: Vec3,
        spacing: float,
        chunk: int = 262144,
    ) -> DistanceGrid:
        lo = np.asarray(bounds_min, dtype=np.float64)
        counts = np.ceil((np.asarray(bounds_max, dtype=np.float64) - lo) / spacing).astype(int) + 1
        nodes = grid_nodes(tuple(lo), spacing, tuple(int(c) for c in counts))
        values = torch.cat([sdf(nodes[i : i + chunk]) for i in range(0, nodes.shape[0], chunk)])
        return cls(tuple(float(v) for v in lo), float(spacing), values.reshape(*counts.tolist()).float())

    @property
    def diagonal(self) -> float:
        return self.spacing * math.sqrt(3.0)

    def contains(self, points: torch.Tensor) -> torch.Tensor:
        """Whether points (P, 3) lie inside the grid's box (P,) bool."""
        lo = points.new_tensor(self.origin)
        hi = lo + (points.new_tensor(self.values.shape) - 1.0) * self.spacing
        return ((points >= lo) & (points <= hi)).all(dim=-1)

    def interpolate(self, points: torch.Tensor) -> torch.Tensor:
        """Trilinear interpolation (P,) at points (P, 3), clamped to the grid's box."""
        points = points.detach()
        extent = (points.new_tensor(self.values.shape) - 1.0) * self.spacing
        coords = (2.0 * (points - points.new_tensor(self.origin)) / extent - 1.0).clamp(-1.0, 1.0)
        volume = self.values.to(points.device, points.dtype).permute(2, 1, 0)[
            None, None
        ]  # (1, 1, Nz, Ny, Nx)
        sampled = F.grid_sample(volume, coords.view(1, -1, 1, 1, 3), mode="bilinear", align_corners=True)
        return sampled.view(-1)

    def lower_bound(self, points: torch.Tensor) -> torch.Tensor:
        """A lower bound (P,) of the SDF at points (P, 3) inside the grid (outside: see ``contains``)."""
        return self.interpolate(points) - self.diagonal


def grid_nodes(origin: Vec3, spacing: float, counts: tuple[int, int, int]) -> torch.Tensor:
    """Nodes (Nx * Ny * Nz, 3) float32 of a regular grid, x slowest (matches values.reshape(Nx, Ny, Nz))."""
    axes = [torch.arange(n, dtype=torch.float64) * spacing + o for o, n in zip(origin, counts)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3).float()


def ray_box(
    origins: torch.Tensor, directions: torch.Tensor, lo: Vec3, hi: Vec3
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Slab intersection of rays (R, 3) with an axis-aligned box. Returns t_near, t_far (R,) and hits (R,)."""
    inv = 1.0 / torch.where(directions.abs() < 1e-12, torch.full_like(directions, 1e-12), directions)
    t0 = (origins.new_tensor(lo) - origins) * inv
    t1 = (origins.new_tensor(hi) - origins) * inv
    t_near = torch.minimum(t0, t1).max(dim=-1).values.clamp(min=0.0)
    t_far = torch.maximum(t0, t1).min(dim=-1).values
    return t_near, t_far, t_far > t_near


def sphere_trace(
    model: SyntheticModel,
    origins: torch.Tensor,
    directions: torch.Tensor,
    max_steps: int = 400,
    hit_eps: float = 5e-5,
    switch_distance: float = 0.01,
) -> tuple[torch.Tensor, torch.Tensor]:
    """First intersections of rays with the model's surface.

    origins, directions: (R, 3) (unit directions). Returns ray parameters t (R,) and hit flags (R,) bool.
    Far from surfaces the step is the distance grid's lower bound (one lookup); only rays within about
    two grid cells of a surface evaluate the exact SDF. Rays are compacted every step, so finished rays
    cost nothing.
    """
    t_near, t_far, crosses = ray_box(origins, directions, model.bounds_min, model.bounds_max)
    t = t_near.clone()
    hit = torch.zeros_like(crosses)
    alive = crosses.nonzero()[:, 0]
    grid = model.distance_grid()
    for _ in range(max_steps):
        if alive.numel() == 0:
            break
        t_alive = t[alive]
        points = origins[alive] + t_alive[:, None] * directions[alive]
        step = grid.lower_bound(points)
        near = step < switch_distance
        if near.any():
            step[near] = model.sdf(points[near])
        # A grid bound is never below switch_distance, so only exact values can end a ray.
        done = step < hit_eps
        hit[alive[done]] = True
        t_alive = torch.where(done, t_alive, t_alive + step.clamp(min=0.0))
        t[alive] = t_alive
        alive = alive[~done & (t_alive <= t_far[alive])]
    if alive.numel() > 0:
        # Rays out of steps (grazing a surface): accept those that ended on it.
        points = origins[alive] + t[alive, None] * directions[alive]
        hit[alive[model.sdf(points).abs() < 1e-3]] = True
    return t, hit


def sdf_normals(sdf: Callable[[torch.Tensor], torch.Tensor], points: torch.Tensor) -> torch.Tensor:
    """Unit normals (P, 3) from the exact (autograd) gradient of ``sdf`` at points (P, 3), in float64."""
    with torch.enable_grad():
        query = points.detach().double().requires_grad_(True)
        (gradient,) = torch.autograd.grad(sdf(query).sum(), query)
    return F.normalize(gradient, dim=-1)


def shade(
    model: SyntheticModel,
    points: torch.Tensor,
    normals: torch.Tensor,
    view_directions: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Lambertian + ambient albedo plus a Blinn-Phong highlight.

    points, normals: (P, 3); view_directions: (P, 3) unit rays from the camera. Returns rgb (P, 3) in
    [0, 1] and albedo (P, 3).
    """
    labels = model.sdf_and_labels(points)[1]
    albedo = model.albedo(points, labels)
    light = F.normalize(normals.new_tensor(model.lighting.direction), dim=0)
    n_dot_l = (normals @ light).clamp(min=0.0)
    half = F.normalize(light - view_directions, dim=-1)
    strength, exponent = model.specular(labels, normals)
    highlight = strength * (normals * half).sum(-1).clamp(min=0.0) ** exponent * (n_dot_l > 0)
    lit = albedo * (model.lighting.ambient + model.lighting.diffuse * n_dot_l)[:, None] + highlight[:, None]
    return lit.clamp(0.0, 1.0), albedo


def background(model: SyntheticModel, directions: torch.Tensor) -> torch.Tensor:
    """Smooth sky gradient (R, 3) by the rays' (R, 3) elevation."""
    weight = (0.5 + 0.8 * directions[:, 2]).clamp(0.0, 1.0)[:, None]
    top = directions.new_tensor(model.lighting.sky_top)
    bottom = directions.new_tensor(model.lighting.sky_bottom)
    return bottom + weight * (top - bottom)


def render_view(
    model: SyntheticModel, intrinsics: torch.Tensor, scene_to_camera: torch.Tensor, height: int, width: int
) -> dict[str, torch.Tensor]:
    """Render one view of the model.

    intrinsics: (3, 3); scene_to_camera: (4, 4) rigid OpenCV extrinsics in the scene frame. Returns
    ``rgb`` (H, W, 3) in [0, 1], ``mask`` (H, W) bool, ``depth`` (H, W) z-depth in scene units (0 on
    misses), ``normals`` (H, W, 3) unit (0 on misses) and ``albedo`` (H, W, 3) (0 on misses), float32.
    """
    origins, directions = image_rays(intrinsics, scene_to_camera, height, width)
    origins, directions = origins.reshape(-1, 3), directions.reshape(-1, 3)
    t, hit = sphere_trace(model, origins, directions)
    rgb = background(model, directions)
    normals = torch.zeros_like(rgb)
    albedo = torch.zeros_like(rgb)
    depth = torch.zeros_like(t)
    if hit.any():
        points = origins[hit] + t[hit, None] * directions[hit]
        hit_normals = sdf_normals(model.sdf, points).float()
        rgb[hit], albedo[hit] = shade(model, points, hit_normals, directions[hit])
        normals[hit] = hit_normals
        axis = scene_to_camera[2, :3].to(directions.dtype)
        depth[hit] = t[hit] * (directions[hit] @ axis)
    return {
        "rgb": rgb.reshape(height, width, 3),
        "mask": hit.reshape(height, width),
        "depth": depth.reshape(height, width),
        "normals": normals.reshape(height, width, 3),
        "albedo": albedo.reshape(height, width, 3),
    }


# ------------------------------------------------------------------------------------------ camera layout
class CameraLayout(NamedTuple):
    """Cameras of a synthetic scene in the scene frame.

    view_ids: (N,) int64 positions in the 49-camera layout; intrinsics: (N, 3, 3) float64;
    scene_to_camera: (N, 4, 4) float64 rigid OpenCV extrinsics; centres: (N, 3) float64.
    """

    view_ids: torch.Tensor
    intrinsics: torch.Tensor
    scene_to_camera: torch.Tensor
    centres: torch.Tensor


def layout_camera_centres() -> torch.Tensor:
    """Centres (49, 3) float64 of the DTU-like layout, in view-id order (serpentine rows, lowest first)."""
    centres = []
    for row, (count, elevation, half_span) in enumerate(
        zip(LAYOUT_ROW_COUNTS, LAYOUT_ROW_ELEVATIONS_DEG, LAYOUT_ROW_AZIMUTH_HALF_SPAN_DEG)
    ):
        azimuths = np.linspace(-half_span, half_span, count)
        if row % 2 == 1:
            azimuths = azimuths[::-1]
        el = math.radians(elevation)
        for az in np.radians(azimuths):
            # Azimuth 0 is the front direction (-y); positive azimuth moves to the camera's right (+x).
            centres.append((math.cos(el) * math.sin(az), -math.cos(el) * math.cos(az), math.sin(el)))
    return torch.tensor(centres, dtype=torch.float64) * CAMERA_DISTANCE


def spread_view_ids(num_views: int) -> list[int]:
    """``num_views`` evenly spread layout positions: farthest-point sampling of the viewing directions,
    starting from the most central camera (so a smaller selection is a prefix of a larger one). Sorted."""
    if not 1 <= num_views <= NUM_LAYOUT_VIEWS:
        raise ViewSelectionError(f"synthetic scenes have {NUM_LAYOUT_VIEWS} views; num_views={num_views}")
    directions = F.normalize(layout_camera_centres(), dim=-1)
    mean = F.normalize(directions.mean(dim=0), dim=0)
    chosen = [int(torch.argmax(directions @ mean))]
    nearest = 1.0 - directions @ directions[chosen[0]]
    while len(chosen) < num_views:
        pick = int(torch.argmax(nearest))
        chosen.append(pick)
        nearest = torch.minimum(nearest, 1.0 - directions @ directions[pick])
    return sorted(chosen)


def _orient_upright(world_to_camera: torch.Tensor) -> torch.Tensor:
    """Turn cameras (N, 4, 4) 180 degrees about their optical axis where the image's down axis points
    up in the scene, so that the scene's z axis appears up in every image whatever look_at's convention."""
    down_is_up = world_to_camera[:, 1, :3] @ world_to_camera.new_tensor(WORLD_UP) > 0
    flip = torch.diag(world_to_camera.new_tensor([-1.0, -1.0, 1.0, 1.0]))
    return torch.where(down_is_up[:, None, None], flip @ world_to_camera, world_to_camera)


def camera_layout(
    num_views: int = NUM_LAYOUT_VIEWS, width: int = 400, height: int = 300, views: list[int] | None = None
) -> CameraLayout:
    """The cameras alone: ``views`` (layout positions) if given, else ``num_views`` spread positions."""
    if width <= 0 or height <= 0:
        raise SceneError(f"synthetic scene image size must be positive, got {width}x{height}")
    if views is None:
        view_ids = spread_view_ids(num_views)
    else:
        view_ids = [int(v) for v in views]
        if not view_ids:
            raise ViewSelectionError("synthetic scene: empty view selection")
        bad = [v for v in view_ids if not 0 <= v < NUM_LAYOUT_VIEWS]
        if bad:
            raise ViewSelectionError(f"synthetic scene: view {bad[0]} out of range [0, {NUM_LAYOUT_VIEWS})")
        if len(set(view_ids)) != len(view_ids):
            raise ViewSelectionError(f"synthetic scene: repeated views in {view_ids}")
    centres = layout_camera_centres()[view_ids]
    extrinsics = _orient_upright(look_at(centres, torch.zeros(3), torch.tensor(WORLD_UP)))
    focal = FOCAL_OVER_WIDTH * width
    intrinsics = (
        intrinsics_matrix(focal, focal, width / 2.0, height / 2.0).expand(len(view_ids), 3, 3).clone()
    )
    return CameraLayout(torch.tensor(view_ids, dtype=torch.long), intrinsics, extrinsics, centres)


def scene_to_world_transform() -> torch.Tensor:
    """(4, 4) float64 similarity from the scene frame to the synthetic 'world' (millimetre-like) frame."""
    return similarity_matrix(WORLD_SCALE, WORLD_ROTATION, WORLD_TRANSLATION)


def world_extrinsics(scene_to_camera: torch.Tensor, scene_to_world: torch.Tensor) -> torch.Tensor:
    """Rigid world-to-camera (N, 4, 4) whose camera frame is in world units, such that Scene.scene_to_camera
    gives back ``scene_to_camera`` (N, 4, 4): W = diag(s, s, s, 1) @ E @ S^-1."""
    scale = float(torch.linalg.det(scene_to_world[:3, :3]).abs() ** (1.0 / 3.0))
    scaling = torch.diag(scene_to_world.new_tensor([scale, scale, scale, 1.0]))
    return scaling @ scene_to_camera @ torch.linalg.inv(scene_to_world)


# ------------------------------------------------------------------------------------------------ GT mesh
def exact_sdf_mesh(model: SyntheticModel, resolution: int = 192) -> tuple[torch.Tensor, torch.Tensor]:
    """Marching cubes of the exact SDF with about ``resolution`` cells along the longest side of the bounds.

    The exact SDF is evaluated only in a band around the surface; elsewhere the trilinearly upsampled
    distance grid is used, whose sign is right wherever it exceeds one coarse cell diagonal.
    Returns vertices (V, 3) float32 and faces (F, 3) int64 with outward (counter-clockwise) winding.
    """
    from skimage.measure import marching_cubes

    grid = model.distance_grid()
    extent = max(hi - lo for lo, hi in zip(model.bounds_min, model.bounds_max))
    factor = max(1, math.ceil(grid.spacing * resolution / extent))
    spacing = grid.spacing / factor
    fine_counts = tuple((n - 1) * factor + 1 for n in grid.values.shape)
    volume = F.interpolate(grid.values[None, None], size=fine_counts, mode="trilinear", align_corners=True)[
        0, 0
    ]
    band = (volume.abs() <= 1.01 * grid.diagonal).nonzero()
    for start in range(0, band.shape[0], 262144):
        index = band[start : start + 262144]
        points = (index.double() * spacing + torch.tensor(grid.origin, dtype=torch.float64)).float()
        volume[index[:, 0], index[:, 1], index[:, 2]] = model.sdf(points)
    vertices, faces, _, _ = marching_cubes(
        volume.numpy(), level=0.0, spacing=(spacing,) * 3, gradient_direction="descent"
    )
    vertices = torch.from_numpy(vertices.astype(np.float32)) + torch.tensor(grid.origin, dtype=torch.float32)
    return vertices, torch.from_numpy(faces.astype(np.int64))


def ground_truth_mesh(
    name: str = "primitives", resolution: int = 192, cache_dir: str | Path | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """GT mesh of a named scene in the scene frame (memoised, and cached on disk under ``cache_dir``)."""
    _check_name(name)
    key = (name, int(resolution))
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"synthetic-{name}-mesh{resolution}-{_digest({'v': CODE_VERSION})}.npz"
    if key not in _MESHES and path is not None:
        arrays = _load_cache_npz(path, {"vertices", "faces"})
        if arrays is not None:
            _MESHES[key] = (torch.from_numpy(arrays["vertices"]), torch.from_numpy(arrays["faces"]))
    if key not in _MESHES:
        _MESHES[key] = exact_sdf_mesh(synthetic_model(name), resolution)
    vertices, faces = _MESHES[key]
    if path is not None and not path.is_file():
        _save_npz(path, {"vertices": vertices.numpy(), "faces": faces.numpy()})
    return vertices, faces


# -------------------------------------------------------------------------------------------------- cache
def _digest(key: dict) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write an npz atomically (:func:`sparsecraft.scene.io.atomic_write_bytes`)."""
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write_bytes(path, buffer.getvalue())


def _load_cache_npz(path: Path, required: set[str]) -> dict[str, np.ndarray] | None:
    """The arrays of a cache file, or None when it is missing or unreadable (it is then rebuilt)."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            if not required.issubset(data.files):
                return None
            return {key: data[key] for key in data.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError):
        return None


def _render_views(
    model: SyntheticModel, layout: CameraLayout, height: int, width: int
) -> dict[str, np.ndarray]:
    views = [
        render_view(model, layout.intrinsics[i], layout.scene_to_camera[i], height, width)
        for i in range(len(layout.view_ids))
    ]
    return {key: torch.stack([view[key] for view in views]).numpy() for key in views[0]}


# ------------------------------------------------------------------------------------------- entry point
def make_synthetic_scene(
    name: str = "primitives",
    num_views: int = NUM_LAYOUT_VIEWS,
    width: int = 400,
    height: int = 300,
    seed: int = 0,
    cache_dir: str | Path | None = None,
    views: list[int] | None = None,
    mesh_resolution: int = 192,
) -> Scene:
    """A rendered synthetic scene with exact ground truth.

    ``views`` picks layout positions (e.g. [23, 24, 33]); otherwise ``num_views`` evenly spread positions.
    The same arguments give identical arrays; with ``cache_dir`` the renders and the GT mesh are stored as
    npz files and loaded on the next call. Raises SceneError for an unknown name (listing the known ones)
    and ViewSelectionError for a bad view selection.
    """
    model = synthetic_model(name, seed)
    layout = camera_layout(num_views, width, height, views)
    view_ids = layout.view_ids.tolist()
    key = {
        "name": name,
        "views": view_ids,
        "width": width,
        "height": height,
        "seed": int(seed),
        "v": CODE_VERSION,
    }
    required = {"rgb", "mask", "depth", "normals", "albedo", "key"}
    arrays = None
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"synthetic-{name}-{len(view_ids)}v-{width}x{height}-{_digest(key)}.npz"
        arrays = _load_cache_npz(path, required)
        if arrays is not None and str(arrays["key"]) != json.dumps(key, sort_keys=True):
            arrays = None
    if arrays is None:
        arrays = _render_views(model, layout, height, width)
        if path is not None:
            _save_npz(path, {**arrays, "key": np.array(json.dumps(key, sort_keys=True))})
    vertices, faces = ground_truth_mesh(name, mesh_resolution, cache_dir)
    scene_to_world = scene_to_world_transform()
    ground_truth = GroundTruth(
        depth=torch.from_numpy(arrays["depth"]),
        normals=torch.from_numpy(arrays["normals"]),
        albedo=torch.from_numpy(arrays["albedo"]),
        mesh_vertices=vertices,
        mesh_faces=faces,
        sdf=model.sdf,
    )
    return Scene(
        images=torch.from_numpy(arrays["rgb"]),
        masks=torch.from_numpy(arrays["mask"]),
        intrinsics=layout.intrinsics.clone(),
        world_to_camera=world_extrinsics(layout.scene_to_camera, scene_to_world),
        scene_to_world=scene_to_world,
        names=[f"{v:06d}.png" for v in view_ids],
        view_ids=layout.view_ids.clone(),
        name=f"synthetic-{name}",
        ground_truth=ground_truth,
        metadata={
            "synthetic": name,
            "seed": int(seed),
            "code_version": CODE_VERSION,
            "bounding_radius": model.bounding_radius,
            "light_direction": model.lighting.direction,
        },
    )
