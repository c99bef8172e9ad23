"""Volume rendering against closed forms and brute force, with analytic SDFs (sphere, plane)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from sparsecraft.errors import ConfigError
from sparsecraft.render import (
    OccupancyGrid,
    accumulate_along_rays,
    cos_anneal_ratio,
    density_alpha,
    hfneus_alpha,
    march_background,
    march_rays,
    neus_alpha,
    next_train_ray_count,
    opacity_alpha,
    ray_aabb_intersect,
    render_rays,
    render_rays_chunked,
    sdf_occupancy,
    transmittance_weights,
)
from sparsecraft.render.marching import coarse_group_steps
from sparsecraft.render.rays import RayBundle, RaySamples

SPHERE_RADIUS = 0.5
DIAGONAL_STEP = 2.0 * math.sqrt(3.0) / 1024  # the DTU render step: 1024 samples across the cube diagonal


def sphere_sdf(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    norm = points.norm(dim=-1)
    return norm - SPHERE_RADIUS, points / norm.clamp_min(1e-12)[:, None], points


def constant_colour(feature: torch.Tensor, directions: torch.Tensor, normals: torch.Tensor) -> dict:
    return {"rgb": torch.full((feature.shape[0], 3), 0.7)}


def position_colour(feature: torch.Tensor, directions: torch.Tensor, normals: torch.Tensor) -> dict:
    return {"rgb": 0.5 + 0.25 * torch.tanh(2.0 * feature)}


def camera_rays(n_side: int, half_width: float = 0.8) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays from one eye through a square of the z = 0 plane wider than the sphere (some miss it)."""
    u = torch.linspace(-half_width, half_width, n_side)
    y, x = torch.meshgrid(u, u, indexing="ij")
    targets = torch.stack([x.reshape(-1), y.reshape(-1), torch.zeros(n_side * n_side)], dim=-1)
    origins = torch.tensor([0.3, 0.2, 2.5]).expand_as(targets).clone()
    return origins, F.normalize(targets - origins, dim=-1)


def sphere_entry(origins: torch.Tensor, directions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Analytic first ray-sphere distance (R,) and discriminant (R,) (> 0 where the ray hits)."""
    half_b = (origins * directions).sum(dim=-1)
    discriminant = half_b**2 - ((origins * origins).sum(dim=-1) - SPHERE_RADIUS**2)
    return -half_b - discriminant.clamp_min(0).sqrt(), discriminant


def sphere_grid(step: float, inv_s: float, resolution: int, n_updates: int = 16) -> OccupancyGrid:
    """Grid after the warmup updates of training (every 16 steps during the first 256)."""
    grid = OccupancyGrid(radius=1.0, resolution=resolution)
    generator = torch.Generator().manual_seed(0)
    for _ in range(n_updates):
        grid.update(lambda p: sdf_occupancy(sphere_sdf(p)[0], inv_s, step), warmup=True, generator=generator)
    return grid


def loop_weights(alpha: list[float], ray_indices: list[int]) -> list[float]:
    weights, transmittance, previous_ray = [], 1.0, None
    for a, ray in zip(alpha, ray_indices):
        if ray != previous_ray:
            transmittance, previous_ray = 1.0, ray
        weights.append(a * transmittance)
        transmittance *= 1.0 - a
    return weights


def sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


# ----------------------------------------------------------------------------------------------- marching


def random_rays(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    origins = (torch.rand(n, 3, generator=generator) * 2 - 1) * 2.5
    directions = F.normalize(torch.randn(n, 3, generator=generator), dim=-1)
    directions[:6] = torch.tensor(
        [[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0], [0, 0, -1.0]]
    )
    origins[:6] = torch.tensor(
        [[-2.0, 0.3, -0.2], [2.0, 0.5, 0.5], [0.1, -3, 0.9], [0.0, 0.0, 0.0], [0.2, 0.2, -1.5], [1.5, 0, 0]]
    )
    return origins, directions


def test_ray_aabb_intersect_matches_brute_force():
    origins, directions = random_rays(300, seed=0)
    t_near, t_far, hit = ray_aabb_intersect(origins, directions, radius=1.0)
    spacing = 5e-4
    t = torch.arange(0, 9.0, spacing)
    points = origins[:, None] + directions[:, None] * t[None, :, None]
    inside = (points.abs() <= 1.0).all(dim=-1)
    brute_hit = inside.sum(dim=-1) >= 2
    assert hit.sum() > 50 and (~hit).sum() > 50
    assert torch.equal(hit[brute_hit], torch.ones(int(brute_hit.sum()), dtype=torch.bool))
    # A missed-by-brute-force ray may only be a hit over a segment shorter than the spacing.
    assert ((t_far - t_near)[hit & ~brute_hit] < 2 * spacing).all()
    first = t[inside.float().argmax(dim=-1)]
    last = t[inside.shape[1] - 1 - inside.flip(-1).float().argmax(dim=-1)]
    assert torch.allclose(t_near[brute_hit], first[brute_hit], atol=spacing + 1e-5)
    assert torch.allclose(t_far[brute_hit], last[brute_hit], atol=spacing + 1e-5)
    # Origins inside the cube start at 0 (near_min); the axis-aligned ray from the centre exits at 1.
    assert torch.all(t_near[(origins.abs() <= 1).all(-1)] == 0)
    assert t_far[3].item() == pytest.approx(1.0)


def test_degenerate_rays_get_no_samples():
    origins = torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.0, 0.0]])
    directions = torch.tensor([[0.0, 0.0, 0.0], [float("nan"), 0.0, 1.0], [0.0, 0.0, 1.0]])
    t_near, t_far, hit = ray_aabb_intersect(origins, directions, radius=1.0)
    assert hit.tolist() == [False, False, True]
    samples = march_rays(origins, directions, t_near, t_far, 0.125)
    assert samples.counts().tolist() == [0, 0, 8]


def test_march_rays_constant_steps_inside_the_box():
    origins, directions = random_rays(200, seed=1)
    t_near, t_far, hit = ray_aabb_intersect(origins, directions, radius=1.0)
    step = 0.05
    samples = march_rays(origins, directions, t_near, t_far, step)
    counts = samples.counts()
    assert (counts[~hit] == 0).all()
    assert torch.all(samples.ray_indices[1:] >= samples.ray_indices[:-1])
    assert torch.allclose(samples.deltas, torch.full_like(samples.deltas, step), atol=1e-5)
    near, far = t_near[samples.ray_indices], t_far[samples.ray_indices]
    assert (samples.t_starts >= near - 1e-6).all() and (samples.t_ends <= far + 1e-6).all()
    # The first sample starts at t_near, and no further whole step fits before t_far.
    first = torch.cumsum(counts, 0) - counts
    has = counts > 0
    assert torch.allclose(samples.t_starts[first[has]], t_near[has], atol=1e-6)
    assert (t_near[hit] + (counts[hit] + 1) * step > t_far[hit] - 1e-5).all()
    # Within a ray consecutive samples are one step apart.
    same_ray = samples.ray_indices[1:] == samples.ray_indices[:-1]
    gaps = (samples.t_starts[1:] - samples.t_starts[:-1])[same_ray]
    assert torch.allclose(gaps, torch.full_like(gaps, step), atol=1e-5)


def test_march_rays_stratified_jitter():
    origins, directions = random_rays(100, seed=2)
    t_near, t_far, _ = ray_aabb_intersect(origins, directions, radius=1.0)
    step = 0.04

    def offsets(seed: int) -> tuple[torch.Tensor, RaySamples]:
        samples = march_rays(
            origins,
            directions,
            t_near,
            t_far,
            step,
            stratified=True,
            generator=torch.Generator().manual_seed(seed),
        )
        counts = samples.counts()
        first = (torch.cumsum(counts, 0) - counts)[counts > 0]
        return samples.t_starts[first] - t_near[counts > 0], samples

    offsets_a, samples_a = offsets(0)
    offsets_again, samples_again = offsets(0)
    offsets_b, _ = offsets(1)
    assert (offsets_a >= -1e-6).all() and (offsets_a < step + 1e-6).all()
    assert offsets_a.std() > 0.2 * step  # really jittered, not a constant shift
    assert torch.equal(samples_a.t_starts, samples_again.t_starts)
    assert not torch.allclose(offsets_a[:20], offsets_b[:20])
    near, far = t_near[samples_a.ray_indices], t_far[samples_a.ray_indices]
    assert (samples_a.t_starts >= near - 1e-6).all() and (samples_a.t_ends <= far + 1e-6).all()
    assert torch.allclose(samples_a.deltas, torch.full_like(samples_a.deltas, step), atol=1e-5)


def test_march_rays_chunks_and_grid_filter_match_brute_force():
    origins, directions = random_rays(150, seed=3)
    t_near, t_far, _ = ray_aabb_intersect(origins, directions, radius=1.0)
    grid = OccupancyGrid(radius=1.0, resolution=8)
    grid.binary.copy_(torch.rand(8, 8, 8, generator=torch.Generator().manual_seed(0)) > 0.6)
    step = 0.03
    dense = march_rays(origins, directions, t_near, t_far, step)
    for occupancy in (None, grid):
        whole = march_rays(origins, directions, t_near, t_far, step, occupancy_grid=occupancy)
        for grouped in (False, True):
            chunked = march_rays(
                origins, directions, t_near, t_far, step, occupancy_grid=occupancy, chunk_samples=37,
                group_lookups=grouped,
            )  # fmt: skip
            assert torch.equal(whole.ray_indices, chunked.ray_indices)
            assert torch.equal(whole.t_starts, chunked.t_starts)
            assert torch.equal(whole.t_ends, chunked.t_ends)
    keep = grid.query(dense.positions(RayBundle(origins, directions)))
    assert 0 < keep.sum() < len(dense)
    assert torch.equal(whole.ray_indices, dense.ray_indices[keep])
    assert torch.equal(whole.t_starts, dense.t_starts[keep])


@pytest.mark.parametrize("stratified", [False, True])
def test_grouped_grid_lookups_keep_exactly_the_occupied_steps(stratified):
    """Isolated occupied cells (the case a coarse test could miss), rays of several lengths and
    directions not of unit length: the samples are those of a lookup per step."""
    origins, directions = random_rays(400, seed=5)
    directions[::3] *= 1.7
    t_near, t_far, _ = ray_aabb_intersect(origins, directions, radius=1.0)
    grid = OccupancyGrid(radius=1.0, resolution=32)
    grid.binary.copy_(torch.rand(32, 32, 32, generator=torch.Generator().manual_seed(1)) > 0.98)
    step = 0.004
    assert coarse_group_steps(grid.cell_size, step, directions) >= 4
    options = dict(stratified=stratified, max_samples_per_ray=700)
    dense = march_rays(
        origins, directions, t_near, t_far, step, generator=torch.Generator().manual_seed(2), **options
    )
    kept = march_rays(
        origins, directions, t_near, t_far, step, occupancy_grid=grid,
        generator=torch.Generator().manual_seed(2), group_lookups=True, **options,
    )  # fmt: skip
    occupied = grid.query(dense.positions(RayBundle(origins, directions)))
    assert 100 < int(occupied.sum()) < len(dense) // 10
    assert torch.equal(kept.ray_indices, dense.ray_indices[occupied])
    assert torch.equal(kept.t_starts, dense.t_starts[occupied])
    assert torch.equal(kept.t_ends, dense.t_ends[occupied])


def test_the_dilated_grid_follows_changes_of_the_binary_grid():
    grid = OccupancyGrid(radius=1.0, resolution=8)
    grid.binary.zero_()
    assert not grid.dilated_binary().any()
    grid.binary[3, 4, 5] = True
    dilated = grid.dilated_binary()
    assert int(dilated.sum()) == 27 and bool(dilated[2:5, 3:6, 4:7].all())
    # A point just outside the cube counts as in its nearest (border) cell.
    grid.binary.zero_()
    grid.binary[7, 0, 0] = True
    assert grid.query_dilated(torch.tensor([[1.05, -1.02, -0.9]])).item()
    assert not grid.query(torch.tensor([[1.05, -1.02, -0.9]])).item()


def test_march_rays_caps_samples_per_ray():
    origins, directions = random_rays(50, seed=4)
    t_near, t_far, _ = ray_aabb_intersect(origins, directions, radius=1.0)
    full = march_rays(origins, directions, t_near, t_far, 0.02)
    capped = march_rays(origins, directions, t_near, t_far, 0.02, max_samples_per_ray=10)
    assert torch.equal(capped.counts(), full.counts().clamp(max=10))
    step_index = torch.round((full.t_starts - t_near[full.ray_indices]) / 0.02)
    assert torch.equal(capped.t_starts, full.t_starts[step_index < 10])


def test_march_background_uniform_in_disparity():
    n_rays, n_samples, far = 40, 16, 10.0
    generator = torch.Generator().manual_seed(0)
    origins = torch.zeros(n_rays, 3)
    t_start = 0.5 + 2.5 * torch.rand(n_rays, generator=generator)
    for stratified in (False, True):
        samples = march_background(
            origins, origins, t_start, far, n_samples, stratified=stratified, generator=generator
        )
        assert torch.equal(samples.counts(), torch.full((n_rays,), n_samples))
        starts = samples.t_starts.view(n_rays, n_samples)
        ends = samples.t_ends.view(n_rays, n_samples)
        assert torch.allclose(starts[:, 0], t_start)
        assert torch.allclose(ends[:, -1], torch.full((n_rays,), far))
        assert torch.equal(starts[:, 1:], ends[:, :-1])  # contiguous tiling of [t_start, far]
        assert (ends > starts).all()
        fraction = (1 / starts - 1 / t_start[:, None]) / (1 / far - 1 / t_start[:, None])
        k = torch.arange(n_samples, dtype=torch.float32)
        if stratified:
            interior = fraction[:, 1:] * n_samples - k[1:]
            assert (interior >= -0.5 - 1e-4).all() and (interior < 0.5 + 1e-4).all()
            assert interior.std() > 0.2
        else:
            assert torch.allclose(fraction, (k / n_samples).expand_as(fraction), atol=1e-5)
    with pytest.raises(ConfigError):
        march_background(origins, origins, t_start, math.inf, n_samples)


def test_ray_samples_geometry():
    bundle = RayBundle(torch.tensor([[0.0, 0, 0], [1.0, 1, 1]]), torch.tensor([[1.0, 0, 0], [0, 0, -1.0]]))
    samples = RaySamples(
        torch.tensor([0, 1, 1]), torch.tensor([0.0, 1.0, 2.0]), torch.tensor([0.5, 2.0, 4.0]), n_rays=2
    )
    assert torch.allclose(samples.midpoints, torch.tensor([0.25, 1.5, 3.0]))
    assert torch.allclose(samples.deltas, torch.tensor([0.5, 1.0, 2.0]))
    expected = torch.tensor([[0.25, 0, 0], [1.0, 1.0, -0.5], [1.0, 1.0, -2.0]])
    assert torch.allclose(samples.positions(bundle), expected)


# ------------------------------------------------------------------------------------------------ opacity


def plane_ray_samples(step: float = 0.01):
    """A ray crossing the plane n.x = c at an angle; returns sdf at midpoints, cos, deltas, edges, sdf(t)."""
    normal = F.normalize(torch.tensor([0.3, -0.2, 1.0]), dim=0)
    offset = 0.1
    origin = torch.tensor([0.1, 0.2, 1.5])
    direction = F.normalize(torch.tensor([0.2, 0.1, -1.0]), dim=0)
    t_starts = torch.arange(0.5, 2.5, step)
    t_ends = t_starts + step
    cos = float(direction @ normal)

    def sdf_at(t: float) -> float:
        return float(normal @ origin) - offset + cos * t

    mid = 0.5 * (t_starts + t_ends)
    sdf = torch.tensor([sdf_at(t) for t in mid.tolist()])
    return sdf, torch.full_like(sdf, cos), t_ends - t_starts, t_starts, t_ends, cos, sdf_at


@pytest.mark.parametrize("ratio", [1.0, 0.3, 0.0])
def test_neus_alpha_on_a_plane_matches_closed_form(ratio):
    sdf, cos_t, deltas, t_starts, t_ends, cos, sdf_at = plane_ray_samples()
    inv_s = 40.0
    assert cos < 0
    alpha = neus_alpha(sdf, cos_t, deltas, torch.tensor(inv_s), ratio)
    # By hand: the annealed slope, then the SDF extrapolated to both segment ends.
    slope = -(max(-cos * 0.5 + 0.5, 0.0) * (1 - ratio) + max(-cos, 0.0) * ratio)
    for i, (t0, t1) in enumerate(zip(t_starts.tolist(), t_ends.tolist())):
        mid_sdf = sdf_at(0.5 * (t0 + t1))
        prev = sigmoid(inv_s * (mid_sdf - slope * (t1 - t0) / 2))
        nxt = sigmoid(inv_s * (mid_sdf + slope * (t1 - t0) / 2))
        expected = min(max((prev - nxt + 1e-5) / (prev + 1e-5), 0.0), 1.0)
        assert alpha[i].item() == pytest.approx(expected, abs=2e-6)
    if ratio == 1.0:
        # True slope: prev/next are the SDF at the segment ends, and the transmittance telescopes to
        # T(t) = sigmoid(s f(t)) / sigmoid(s f(t_0)) (up to the 1e-5 stabiliser).
        ray = torch.zeros(len(sdf), dtype=torch.long)
        _, transmittance = transmittance_weights(alpha, ray, 1)
        expected_t = torch.tensor(
            [sigmoid(inv_s * sdf_at(t)) / sigmoid(inv_s * sdf_at(0.5)) for t in t_starts.tolist()]
        )
        assert torch.allclose(transmittance, expected_t, atol=2e-3)


def test_neus_alpha_back_facing_is_negligible_after_annealing():
    sdf, cos_t, deltas, *_ = plane_ray_samples()
    # With the fully annealed slope a back-facing sample has iter_cos = 0: only the stabiliser is
    # left, 1e-5 / (sigmoid(s f) + 1e-5), tiny outside (and 1 deep inside, as in NeuS).
    alpha = neus_alpha(sdf, -cos_t, deltas, torch.tensor(40.0), 1.0)
    outside = sdf > 0.1
    assert outside.sum() > 10 and alpha[outside].max() < 2e-5
    assert alpha[sdf < -0.5].min() > 0.99


@pytest.mark.parametrize("model", ["hfneus", "neus"])
def test_transmittance_is_monotone_and_weights_peak_at_the_surface(model):
    sdf, cos_t, deltas, t_starts, t_ends, cos, sdf_at = plane_ray_samples(step=0.005)
    inv_s = 50.0
    alpha = opacity_alpha(model, sdf, cos_t, deltas, torch.tensor(inv_s), 1.0)
    ray = torch.zeros(len(sdf), dtype=torch.long)
    weights, transmittance = transmittance_weights(alpha, ray, 1)
    assert (transmittance[1:] <= transmittance[:-1] + 1e-7).all()
    t_surface = -sdf_at(0.0) / cos
    t_peak = (0.5 * (t_starts + t_ends))[weights.argmax()].item()
    assert abs(t_peak - t_surface) <= 0.005
    assert weights.sum().item() == pytest.approx(1.0, abs=1e-3)
    if model == "hfneus":
        # HF-NeuS: the transparency is sigmoid(s f) (normalised at the first sample) up to quadrature.
        expected = torch.tensor(
            [sigmoid(inv_s * sdf_at(t)) / sigmoid(inv_s * sdf_at(0.5)) for t in t_starts.tolist()]
        )
        assert torch.allclose(transmittance, expected, atol=1e-2)


def test_opacity_dispatch_and_unknown_model():
    sdf, cos_t, deltas, *_ = plane_ray_samples()
    inv_s = torch.tensor(30.0)
    assert torch.equal(
        opacity_alpha("neus", sdf, cos_t, deltas, inv_s, 0.5), neus_alpha(sdf, cos_t, deltas, inv_s, 0.5)
    )
    assert torch.equal(
        opacity_alpha("hfneus", sdf, cos_t, deltas, inv_s, 0.5), hfneus_alpha(sdf, cos_t, deltas, inv_s, 0.5)
    )
    with pytest.raises(ConfigError, match="model.opacity"):
        opacity_alpha("volsdf", sdf, cos_t, deltas, inv_s, 0.5)


def test_cos_anneal_ratio_and_density_alpha():
    assert cos_anneal_ratio(0, 100) == 0.0
    assert cos_anneal_ratio(25, 100) == 0.25
    assert cos_anneal_ratio(150, 100) == 1.0
    assert cos_anneal_ratio(7, 0) == 1.0
    density = torch.tensor([0.0, 0.5, 3.0, 40.0])
    delta = torch.tensor([0.2, 0.2, 0.1, 0.05])
    assert torch.allclose(density_alpha(density, delta), 1 - torch.exp(-density * delta))
    # Splitting a homogeneous segment in two and compositing gives the alpha of the whole.
    half = density_alpha(density, delta / 2)
    assert torch.allclose(1 - (1 - half) ** 2, density_alpha(density, delta), atol=1e-6)


# ---------------------------------------------------------------------------------------------- composite


def test_transmittance_weights_match_a_loop():
    generator = torch.Generator().manual_seed(0)
    counts = [0, 3, 1, 0, 50, 7, 0, 200]
    ray_indices = torch.repeat_interleave(torch.arange(len(counts)), torch.tensor(counts))
    alpha = torch.rand(len(ray_indices), generator=generator) * 0.3
    alpha[5] = 1.0  # a fully opaque sample blocks the rest of its ray
    alpha[6] = 0.0
    weights, transmittance = transmittance_weights(alpha, ray_indices, len(counts))
    expected = torch.tensor(loop_weights(alpha.tolist(), ray_indices.tolist()))
    assert torch.allclose(weights, expected, atol=1e-6, rtol=0)
    assert torch.allclose(weights, alpha * transmittance, atol=1e-7)
    opacity = accumulate_along_rays(weights, None, ray_indices, len(counts))[:, 0]
    assert (opacity <= 1 + 1e-6).all()
    assert torch.equal(opacity[torch.tensor(counts) == 0], torch.zeros(3))
    products = [1 - torch.prod(1 - alpha[ray_indices == r]).item() for r in range(len(counts))]
    assert torch.allclose(opacity, torch.tensor(products), atol=1e-6)


def test_transmittance_weights_are_exact_over_many_long_rays():
    generator = torch.Generator().manual_seed(1)
    n_rays, length = 500, 600
    alpha = torch.rand(n_rays, length, generator=generator) * 0.02
    dense_t = torch.cumprod(torch.cat([torch.ones(n_rays, 1), 1 - alpha[:, :-1]], dim=1), dim=1)
    ray_indices = torch.arange(n_rays).repeat_interleave(length)
    weights, transmittance = transmittance_weights(alpha.reshape(-1), ray_indices, n_rays)
    assert torch.allclose(transmittance, dense_t.reshape(-1), atol=1e-6, rtol=0)
    assert torch.allclose(weights, (alpha * dense_t).reshape(-1), atol=1e-6, rtol=0)


def test_transmittance_weights_gradients():
    generator = torch.Generator().manual_seed(2)
    ray_indices = torch.tensor([0, 0, 0, 2, 2, 3, 3, 3, 3])
    alpha = (0.05 + 0.9 * torch.rand(9, generator=generator, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(lambda a: transmittance_weights(a, ray_indices, 4)[0], (alpha,))
    weights, _ = transmittance_weights(alpha.float(), ray_indices, 4)
    weights.sum().backward()
    assert alpha.grad is not None and torch.isfinite(alpha.grad).all() and alpha.grad.abs().sum() > 0


def test_accumulate_along_rays_matches_a_loop():
    generator = torch.Generator().manual_seed(3)
    ray_indices = torch.tensor([0, 0, 2, 2, 2, 4])
    weights = torch.rand(6, generator=generator)
    values = torch.randn(6, 3, generator=generator)
    out = accumulate_along_rays(weights, values, ray_indices, 5)
    expected = torch.zeros(5, 3)
    for w, v, r in zip(weights, values, ray_indices.tolist()):
        expected[r] += w * v
    assert torch.allclose(out, expected, atol=1e-6)
    assert accumulate_along_rays(weights, None, ray_indices, 5).shape == (5, 1)


# ---------------------------------------------------------------------------------------------- rendering


@pytest.mark.parametrize("colour_fn", [constant_colour, position_colour])
def test_occupancy_skipping_matches_dense_rendering(colour_fn):
    # Coarse step: the 1e-5 alpha floor of every skipped NeuS sample stays below 1e-3 per ray.
    step, inv_s = 2.0 * math.sqrt(3.0) / 128, 100.0
    origins, directions = camera_rays(32)
    grid = sphere_grid(step, inv_s, resolution=32)
    common = dict(radius=1.0, step_size=step, background_color=torch.tensor([0.2, 0.3, 0.4]))
    dense = render_rays(origins, directions, sphere_sdf, colour_fn, torch.tensor(inv_s), **common)
    skipped = render_rays(
        origins, directions, sphere_sdf, colour_fn, torch.tensor(inv_s), occupancy_grid=grid, **common
    )
    assert (dense.rgb - skipped.rgb).abs().max() < 1e-3
    assert dense.num_samples > 4 * skipped.num_samples


def test_occupancy_skipping_at_the_training_step_size():
    step, inv_s = DIAGONAL_STEP, 2000.0
    origins, directions = camera_rays(16)
    grid = sphere_grid(step, inv_s, resolution=64)
    common = dict(radius=1.0, step_size=step, background_color=torch.tensor([0.2, 0.3, 0.4]))
    dense = render_rays(origins, directions, sphere_sdf, position_colour, torch.tensor(inv_s), **common)
    skipped = render_rays(
        origins, directions, sphere_sdf, position_colour, torch.tensor(inv_s), occupancy_grid=grid, **common
    )
    assert dense.num_samples > 6 * skipped.num_samples
    diff = (dense.rgb - skipped.rgb).abs().amax(dim=-1)
    on_sphere = dense.opacity > 0.5
    assert diff[on_sphere].max() < 1e-3
    # Rays off the sphere differ only by the 1e-5 alpha floor of each skipped sample.
    n_skipped = torch.bincount(dense.ray_indices, minlength=256) - torch.bincount(
        skipped.ray_indices, minlength=256
    )
    assert (diff <= 1e-3 + 1.1e-5 * n_skipped).all()
    # The skipped samples carried almost no weight.
    t_near, t_far, _ = ray_aabb_intersect(origins, directions, 1.0)
    samples = march_rays(origins, directions, t_near, t_far, step)
    dropped = ~grid.query(samples.positions(RayBundle(origins, directions)))
    assert dense.sample_weights[dropped].max() < 1e-2


@pytest.mark.parametrize("use_grid", [False, True])
def test_rendered_depth_and_normal_of_a_sphere(use_grid):
    step, inv_s = DIAGONAL_STEP, 2000.0
    origins, directions = camera_rays(16)
    grid = sphere_grid(step, inv_s, resolution=64) if use_grid else None
    out = render_rays(
        origins,
        directions,
        sphere_sdf,
        constant_colour,
        torch.tensor(inv_s),
        radius=1.0,
        step_size=step,
        occupancy_grid=grid,
    )
    t_hit, discriminant = sphere_entry(origins, directions)
    clear_hit = discriminant > 0.01  # grazing rays are only partly opaque
    missed = discriminant < -0.01
    assert clear_hit.sum() > 50 and missed.sum() > 20
    assert (out.opacity[clear_hit] > 0.999).all()
    assert (out.opacity[missed] < 0.02).all()
    assert (out.depth - t_hit)[clear_hit].abs().max() < 3e-3
    true_normal = F.normalize(origins + directions * t_hit[:, None], dim=-1)
    cosine = (out.normal * true_normal).sum(dim=-1)[clear_hit]
    assert (cosine > 1 - 1e-4).all()


def test_background_compositing_closed_form():
    density_value, bg_colour, fill = 0.3, torch.tensor([0.1, 0.9, 0.5]), torch.tensor([1.0, 0.0, 0.0])
    far, near = 10.0, 0.1

    def background(points: torch.Tensor, directions: torch.Tensor):
        return torch.full((points.shape[0],), density_value), bg_colour.expand(points.shape[0], 3)

    origins = torch.tensor([[0.0, 0.0, 3.0], [0.0, 3.0, 3.0], [0.0, 0.0, 0.0]])
    directions = F.normalize(torch.tensor([[0.0, 0.0, -1.0], [0.0, 1.0, 0.3], [1.0, 0.0, 0.0]]), dim=-1)
    out = render_rays(
        origins,
        directions,
        sphere_sdf,
        constant_colour,
        torch.tensor(1000.0),
        radius=1.0,
        step_size=0.01,
        background_fn=background,
        background_samples=32,
        background_far=far,
        background_near=near,
        background_color=fill,
    )
    _, t_exit, hit = ray_aabb_intersect(origins, directions, 1.0)
    assert hit.tolist() == [True, False, True]
    t_start = torch.where(hit, t_exit, torch.full_like(t_exit, near))
    opacity_bg = 1 - torch.exp(-density_value * (far - t_start))
    expected_bg = opacity_bg[:, None] * bg_colour + (1 - opacity_bg[:, None]) * fill
    assert torch.allclose(out.opacity_background, opacity_bg, atol=1e-5)
    assert torch.allclose(out.rgb_background, expected_bg, atol=1e-5)
    # The missed ray sees only the background; the others C_fg + C_bg (1 - O_fg).
    assert out.opacity[1] == 0 and torch.allclose(out.rgb[1], expected_bg[1], atol=1e-5)
    o_fg = out.opacity[[0, 2]]
    assert (o_fg > 0.999).all()
    expected = out.rgb_foreground[[0, 2]] + expected_bg[[0, 2]] * (1 - o_fg[:, None])
    assert torch.allclose(out.rgb[[0, 2]], expected, atol=1e-6)
    assert out.num_samples_background == 3 * 32
    assert out.num_samples == out.num_samples_foreground + 96

    plain = render_rays(
        origins,
        directions,
        sphere_sdf,
        constant_colour,
        torch.tensor(1000.0),
        radius=1.0,
        step_size=0.01,
        background_color=fill,
    )
    assert torch.equal(plain.rgb[1], fill)


def test_render_outputs_and_gradients():
    radius = torch.nn.Parameter(torch.tensor(0.5))
    tint = torch.nn.Parameter(torch.tensor([0.2, 0.4, 0.6]))

    def sdf_fn(points):
        norm = points.norm(dim=-1)
        return norm - radius, points / norm[:, None], points

    def colour_fn(feature, directions, normals):
        specular = (directions * normals).sum(-1, keepdim=True)
        return {"rgb": torch.sigmoid(tint + specular), "specular_logit": specular}

    origins, directions = camera_rays(6)
    for model in ("neus", "hfneus"):
        out = render_rays(
            origins,
            directions,
            sdf_fn,
            colour_fn,
            torch.tensor(200.0),
            radius=1.0,
            step_size=0.02,
            opacity_model=model,
            cos_anneal_ratio=0.5,
            stratified=True,
            generator=torch.Generator().manual_seed(0),
        )
        n = out.num_samples_foreground
        assert out.sample_gradients.shape == (n, 3) and out.sample_colours["specular_logit"].shape == (n, 1)
        assert out.ray_indices.shape == (n,) and out.num_samples == n
        assert out.rgb.shape == (36, 3) and out.depth.shape == (36,) and out.normal.shape == (36, 3)
        radius.grad = tint.grad = None
        out.rgb.sum().backward()
        assert radius.grad is not None and torch.isfinite(radius.grad) and radius.grad != 0
        assert tint.grad is not None and (tint.grad != 0).all()
    with pytest.raises(ConfigError, match="model.opacity"):
        render_rays(
            origins,
            directions,
            sdf_fn,
            colour_fn,
            torch.tensor(200.0),
            radius=1.0,
            step_size=0.02,
            opacity_model="nope",
        )


def test_render_handles_rays_without_samples():
    origins = torch.tensor([[0.0, 3.0, 3.0]])
    directions = torch.tensor([[0.0, 1.0, 0.0]])

    def failing_sdf(points):
        raise AssertionError("the field must not be called without samples")

    out = render_rays(
        origins,
        directions,
        failing_sdf,
        constant_colour,
        torch.tensor(10.0),
        radius=1.0,
        step_size=0.01,
        background_color=torch.tensor([0.3, 0.3, 0.3]),
    )
    assert out.num_samples == 0 and torch.allclose(out.rgb, torch.tensor([[0.3, 0.3, 0.3]]))


def test_extra_points_share_the_samples_field_call_and_leave_the_render_unchanged():
    calls = []

    def counting_sdf(points):
        calls.append(points.shape[0])
        return sphere_sdf(points)

    origins, directions = camera_rays(9)
    extra = torch.tensor([[0.5, 0.0, 0.0], [0.0, 0.0, 0.2], [0.9, -0.9, 0.9]])
    kwargs = dict(radius=1.0, step_size=0.02, stratified=True)
    plain = render_rays(
        origins, directions, counting_sdf, position_colour, torch.tensor(100.0), **kwargs,
        generator=torch.Generator().manual_seed(3),
    )  # fmt: skip
    with_extra = render_rays(
        origins, directions, counting_sdf, position_colour, torch.tensor(100.0), **kwargs,
        generator=torch.Generator().manual_seed(3), extra_points=extra,
    )  # fmt: skip
    n = plain.num_samples_foreground
    assert n > 0 and calls == [n, n + 3] and plain.extra_geometry is None
    for key in ("rgb", "opacity", "depth", "normal", "sample_sdf", "sample_gradients"):
        assert torch.equal(getattr(plain, key), getattr(with_extra, key)), key
    for got, expected in zip(with_extra.extra_geometry, sphere_sdf(extra), strict=True):
        assert torch.equal(got, expected)
    # Rays with no sample: the field is called for the extra points alone.
    calls.clear()
    missed = render_rays(
        torch.tensor([[0.0, 3.0, 3.0]]), torch.tensor([[0.0, 1.0, 0.0]]), counting_sdf, constant_colour,
        torch.tensor(10.0), radius=1.0, step_size=0.01, extra_points=extra,
    )  # fmt: skip
    assert calls == [3] and torch.equal(missed.extra_geometry[0], sphere_sdf(extra)[0])
    with pytest.raises(ValueError, match="extra_points"):
        render_rays(
            origins, directions, sphere_sdf, constant_colour, torch.tensor(10.0), radius=1.0,
            step_size=0.02, termination_threshold=1e-4, extra_points=extra,
        )  # fmt: skip


def test_chunked_rendering_matches_unchunked():
    origins, directions = camera_rays(17)
    step, inv_s = 0.01, torch.tensor(300.0)
    kwargs = dict(
        radius=1.0,
        step_size=step,
        background_color=torch.tensor([0.1, 0.2, 0.3]),
        background_fn=lambda p, d: (torch.full((p.shape[0],), 0.1), torch.sigmoid(p)),
    )
    full = render_rays(origins, directions, sphere_sdf, position_colour, inv_s, **kwargs)
    chunked = render_rays_chunked(origins, directions, sphere_sdf, position_colour, inv_s, chunk=50, **kwargs)
    for key in ("rgb", "opacity", "depth", "normal"):
        assert torch.allclose(getattr(full, key), getattr(chunked, key), atol=1e-6), key
    assert chunked.num_samples == full.num_samples
    # The per-sample outputs are left empty.
    assert chunked.ray_indices.numel() == 0 and chunked.sample_gradients.shape == (0, 3)
    assert chunked.sample_sdf.numel() == 0 and chunked.sample_weights.numel() == 0
    assert not chunked.sample_colours
    assert not chunked.rgb.requires_grad


def test_next_train_ray_count():
    # 256 rays gave 100000 samples for a 278528 target: n_new = int(256 * 2.78528) = 713,
    # n = int(0.9 * 256 + 71.3) = 301.
    assert next_train_ray_count(256, 100_000, 278_528, 1024) == 301
    # Far too few samples: the increase is capped by max_rays.
    assert next_train_ray_count(1000, 1000, 278_528, 1024) == 1024
    # Too many samples: shrink, n_new = int(512 * 0.5) = 256, n = int(460.8 + 25.6) = 486.
    assert next_train_ray_count(512, 557_056, 278_528, 1024) == 486
    # No samples at all counts as one; never fewer than one ray.
    assert next_train_ray_count(10, 0, 5, 1024) == 14
    assert next_train_ray_count(1, 10**9, 1, 1024) == 1


def render_sphere_in_grid(**options):
    """The sphere through its occupancy grid, seen by camera_rays(24), with render_rays ``options``."""
    step, inv_s = DIAGONAL_STEP, 2000.0
    origins, directions = camera_rays(24)
    grid = sphere_grid(step, inv_s, resolution=64)
    return render_rays(
        origins, directions, sphere_sdf, position_colour, torch.tensor(inv_s), radius=1.0, step_size=step,
        background_color=torch.tensor([0.2, 0.3, 0.4]), occupancy_grid=grid, **options,
    )  # fmt: skip


@pytest.mark.parametrize("wave_steps", [1, 4, 7, 64])
def test_early_termination_changes_pixels_by_at_most_the_threshold(wave_steps):
    full = render_sphere_in_grid()
    exact = render_sphere_in_grid(termination_threshold=0.0, wave_steps=wave_steps)
    for key in ("rgb", "opacity", "depth", "normal"):
        torch.testing.assert_close(getattr(exact, key), getattr(full, key), rtol=1e-5, atol=1e-5)
    threshold = 1e-4
    terminated = render_sphere_in_grid(termination_threshold=threshold, wave_steps=wave_steps)
    # Colours are at most 1 and the background fill too: the dropped light is below the threshold.
    assert (terminated.rgb - full.rgb).abs().max() <= threshold + 1e-6
    assert (terminated.opacity - full.opacity).abs().max() <= threshold + 1e-6
    # The grid keeps a band at the front and one at the back of the sphere; the back one is never shaded.
    assert terminated.num_samples_foreground < 0.6 * full.num_samples_foreground


def _direction_background(points: torch.Tensor, directions: torch.Tensor):
    """A background field whose colour varies with the direction (so skipping it would show)."""
    return torch.full((points.shape[0],), 0.4), 0.5 + 0.5 * directions


def test_evaluation_marches_the_background_only_behind_rays_the_foreground_leaves_visible():
    options = dict(background_fn=_direction_background, background_samples=16)
    full = render_sphere_in_grid(**options)
    terminated = render_sphere_in_grid(termination_threshold=1e-4, **options)
    # The foreground's dropped samples and the skipped background each change a pixel by < 1e-4.
    assert (terminated.rgb - full.rgb).abs().max() <= 2e-4 + 1e-6
    seen = (1.0 - terminated.opacity) > 1e-4
    assert 0 < int(seen.sum()) < seen.numel()
    assert terminated.num_samples_background == 16 * int(seen.sum()) < full.num_samples_background
    torch.testing.assert_close(terminated.rgb_background[seen], full.rgb_background[seen])
    torch.testing.assert_close(terminated.opacity_background[seen], full.opacity_background[seen])
    assert (terminated.opacity_background[~seen] == 0).all()
    # Field calls of at most 50 samples (the background's too) give the same pixels.
    small_calls = render_sphere_in_grid(termination_threshold=1e-4, max_shaded_samples=50, **options)
    torch.testing.assert_close(small_calls.rgb, terminated.rgb, rtol=1e-5, atol=1e-6)
    assert small_calls.num_samples_background == terminated.num_samples_background
    # Threshold 0 (no early termination) skips it only behind exactly opaque rays: the same pixels.
    exact = render_sphere_in_grid(termination_threshold=0.0, **options)
    assert exact.num_samples_background == 16 * int((exact.opacity < 1).sum())
    torch.testing.assert_close(exact.rgb, full.rgb, rtol=1e-5, atol=1e-5)


def test_short_waves_shade_fewer_samples_behind_the_surface_for_the_same_pixels():
    long_waves = render_sphere_in_grid(termination_threshold=1e-4, wave_steps=64)
    short_waves = render_sphere_in_grid(termination_threshold=1e-4, wave_steps=4)
    # Both stop a ray within a wave of its transmittance falling below the threshold, so the pixels
    # agree to the threshold; the short waves stop within 4 samples instead of up to 64.
    assert (short_waves.rgb - long_waves.rgb).abs().max() <= 1e-4 + 1e-6
    assert short_waves.num_samples_foreground < 0.5 * long_waves.num_samples_foreground


class _SphereField(torch.nn.Module):
    """The exact sphere as a stand-in for the SDF field (what SparseCraftModel calls of it)."""

    fd_eps = None

    def sdf_gradient_feature(self, points: torch.Tensor):
        return sphere_sdf(points)

    def sdf(self, points: torch.Tensor) -> torch.Tensor:
        return sphere_sdf(points)[0]

    def set_active_levels(self, levels: int) -> None:
        pass


class _ConstantRadiance(torch.nn.Module):
    def forward(self, feature, directions, normals) -> dict:
        return constant_colour(feature, directions, normals)


def _sphere_model(eval_samples: int | None):
    from sparsecraft.model import SparseCraftModel

    model = SparseCraftModel(
        _SphereField(), _ConstantRadiance(), OccupancyGrid(radius=1.0, resolution=8),
        num_samples_per_ray=48, variance_init=math.log(2000.0) / 10.0, eval_num_samples_per_ray=eval_samples,
    )  # fmt: skip
    return model.eval()


def test_evaluation_renders_march_at_their_own_density_and_training_keeps_its_own():
    origins, directions = camera_rays(16)
    t_hit, discriminant = sphere_entry(origins, directions)
    clear_hit = discriminant > 0.01
    errors, train_samples = {}, {}
    for eval_samples in (None, 1024):
        model = _sphere_model(eval_samples)
        image = model.render_image(origins, directions, cos_anneal_ratio=1.0, background_color=torch.zeros(3))
        errors[eval_samples] = (image.depth - t_hit)[clear_hit].abs().max().item()
        train = model.render(
            origins, directions, cos_anneal_ratio=1.0, background_color=torch.zeros(3), stratified=False
        )
        train_samples[eval_samples] = train.num_samples_foreground
    # 48 samples across the diagonal put one or two samples in the opacity band: the depth is off by a
    # good part of the 0.072 step; at 1024 it is within the fine step.
    assert errors[None] > 0.01 and errors[1024] < 3e-3, errors
    assert train_samples[None] == train_samples[1024]
    with pytest.raises(ConfigError, match="model.eval_num_samples_per_ray"):
        _sphere_model(0)


def test_a_wave_or_a_field_call_of_no_samples_is_refused_by_name():
    from sparsecraft.model import SparseCraftModel

    with pytest.raises(ConfigError, match="model.eval_max_samples"):
        SparseCraftModel(
            _SphereField(), _ConstantRadiance(), OccupancyGrid(radius=1.0, resolution=8), eval_max_samples=0
        )
    with pytest.raises(ConfigError, match="model.eval_wave_samples"):
        SparseCraftModel(
            _SphereField(), _ConstantRadiance(), OccupancyGrid(radius=1.0, resolution=8), eval_wave_samples=0
        )
