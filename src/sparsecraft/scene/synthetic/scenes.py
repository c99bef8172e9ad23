"""The built-in synthetic scenes by name: "primitives" (a sphere, a rounded box, a torus and a capsule) and
"glossy" (a shiny torus knot), each standing on a textured ground disc, built once per name and seed (the
seed changes the textures only)."""

from __future__ import annotations

import functools

import numpy as np

from sparsecraft.errors import SceneError
from sparsecraft.scene.sdf_shapes import (
    Capsule,
    PolylineTube,
    RoundedBox,
    RoundedCylinder,
    Shape,
    Sphere,
    Torus,
    Vec3,
    rotation_about,
    torus_knot_curve,
)
from sparsecraft.scene.synthetic.model import Part, SyntheticModel, Texture

GROUND_TOP = -0.3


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


def _random_texture(
    rng: np.random.Generator, colour_a: Vec3, colour_b: Vec3, pattern: str, period: float, **options: object
) -> Texture:
    """A texture whose phase and waves are drawn from ``rng``, in that order (it fixes each seed's look)."""
    phase = float(rng.uniform(0, 2 * np.pi))
    return Texture(colour_a, colour_b, pattern, period, phase=phase, waves=_smooth_waves(rng), **options)


def _primitive_part(name: str, shape: Shape, texture: Texture) -> Part:
    """One of the four primitives, which share a moderate specular highlight."""
    return Part(name, shape, texture, specular=0.2, shininess=32.0)


def _build_primitives(seed: int) -> SyntheticModel:
    rng = np.random.default_rng(seed)
    ground = _ground_part(rng)
    sphere_shape = Sphere(centre=(-0.3, 0.12, GROUND_TOP + 0.25), radius=0.26)
    sphere_texture = _random_texture(rng, (0.80, 0.25, 0.20), (0.95, 0.80, 0.35), "checker_3d", 0.13)
    box_shape = RoundedBox(
        centre=(0.3, 0.18, GROUND_TOP + 0.195),
        half_size=(0.16, 0.16, 0.2),
        rounding=0.04,
        rotation=rotation_about((0.0, 0.0, 1.0), 30.0),
    )
    box_texture = _random_texture(
        rng, (0.20, 0.45, 0.75), (0.85, 0.90, 0.95), "stripes", 0.07, centre=(0.3, 0.18, GROUND_TOP)
    )
    torus_rotation = rotation_about((1.0, 0.0, 0.0), 70.0)
    torus_centre = (0.05, -0.4, GROUND_TOP + 0.235)
    torus_shape = Torus(centre=torus_centre, major=0.19, minor=0.07, rotation=torus_rotation)
    torus_texture = _random_texture(
        rng,
        (0.25, 0.65, 0.30),
        (0.90, 0.90, 0.55),
        "rings",
        9.0,
        centre=torus_centre,
        rotation=torus_rotation,
    )
    capsule_shape = Capsule(start=(-0.02, 0.5, GROUND_TOP + 0.06), end=(-0.02, 0.5, 0.3), radius=0.08)
    capsule_texture = _random_texture(rng, (0.55, 0.30, 0.70), (0.95, 0.75, 0.85), "stripes", 0.09)
    sphere = _primitive_part("sphere", sphere_shape, sphere_texture)
    box = _primitive_part("box", box_shape, box_texture)
    torus = _primitive_part("torus", torus_shape, torus_texture)
    capsule = _primitive_part("capsule", capsule_shape, capsule_texture)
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
        _random_texture(
            rng, (0.55, 0.45, 0.40), (0.80, 0.75, 0.70), "curve", 14.0, variation=0.05, rainbow=0.22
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
