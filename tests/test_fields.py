"""SDF, radiance and background fields: gradients, sphere init, shapes, contraction, SH basis."""

from __future__ import annotations

import math
import pathlib

import numpy as np
import pytest
import torch
from torch.nn.utils import parametrize

import sparsecraft.fields as fields_package
from sparsecraft.errors import ConfigError
from sparsecraft.fields import (
    MLP,
    BackgroundField,
    RadianceField,
    SDFField,
    contract_unbounded_sphere,
    spherical_harmonics,
    trunc_exp,
)
from sparsecraft.fields.mlp import fibonacci_directions
from sparsecraft.fields.sh import SH_NORMALISATION

SMALL_GRID = dict(n_levels=4, n_features_per_level=2, log2_hashmap_size=10, base_resolution=4,
                  finest_resolution=32)  # fmt: skip


pytestmark = pytest.mark.usefixtures("single_thread")


def randomise_grid(field: SDFField, scale: float = 0.5) -> None:
    """Non-zero table and first-layer feature weights (zero after the sphere init), so that the
    encoding, not just the xyz input, shapes the field."""
    first = field.mlp.layers[0]
    with torch.no_grad():
        field.encoding.table.uniform_(-scale, scale)
        parametrized = parametrize.is_parametrized(first)
        weight = first.parametrizations.weight.original1 if parametrized else first.weight
        weight.normal_(0.0, 0.5)


def unit_directions(n: int, generator: torch.Generator) -> torch.Tensor:
    return torch.nn.functional.normalize(torch.randn(n, 3, generator=generator, dtype=torch.float64), dim=-1)


def zero_crossing_radii(field: SDFField, directions: torch.Tensor, r_max: float) -> torch.Tensor:
    """Radius of the first sign change of the sdf along rays from the origin: scan, then bisect."""
    radii = torch.linspace(0.0, r_max, 65, dtype=directions.dtype)
    with torch.no_grad():
        samples = field.sdf((directions[:, None, :] * radii[None, :, None]).reshape(-1, 3))
        samples = samples.reshape(len(directions), -1)
        crossing = (samples[:, :-1] < 0) & (samples[:, 1:] >= 0)
        assert torch.all(crossing.any(dim=1)), "every ray must leave the initial sphere"
        first = crossing.float().argmax(dim=1)
        low, high = radii[first], radii[first + 1]
        for _ in range(40):
            middle = 0.5 * (low + high)
            inside = field.sdf(directions * middle[:, None]) < 0
            low = torch.where(inside, middle, low)
            high = torch.where(inside, high, middle)
    return 0.5 * (low + high)


# ----------------------------------------------------------------------------------------------- SDF


def test_finite_difference_gradient_matches_autograd():
    torch.manual_seed(0)
    field = SDFField(radius=1.5, **SMALL_GRID).double()
    randomise_grid(field)
    points = (torch.rand(200, 3, dtype=torch.float64) * 2 - 1) * 1.4  # interior: offsets stay unclamped
    sdf_fd, gradient_fd, feature_fd = field.sdf_gradient_feature(points, fd_eps=1e-6)
    field.gradient_mode = "autograd"
    sdf_ad, gradient_ad, feature_ad = field.sdf_gradient_feature(points)
    torch.testing.assert_close(sdf_fd, sdf_ad)
    torch.testing.assert_close(feature_fd, feature_ad)
    relative = (gradient_fd - gradient_ad).norm(dim=-1) / gradient_ad.norm(dim=-1)
    assert relative.max() < 1e-3
    # The grid really contributes: without it the gradient changes.
    with torch.no_grad():
        field.encoding.table.zero_()
    _, gradient_plain, _ = field.sdf_gradient_feature(points)
    assert (gradient_plain - gradient_ad).norm(dim=-1).mean() > 1e-2


def test_finite_difference_on_the_cube_face_is_one_sided():
    torch.manual_seed(1)
    field = SDFField(radius=1.0, **SMALL_GRID).double()
    randomise_grid(field)
    points = torch.rand(20, 3, dtype=torch.float64) * 1.6 - 0.8
    points[:, 0] = 1.0  # on the +x face: the +x offset is clamped back onto the face
    _, gradient_fd, _ = field.sdf_gradient_feature(points, fd_eps=1e-7)
    field.gradient_mode = "autograd"
    _, gradient_ad, _ = field.sdf_gradient_feature(points)
    # One-sided difference over the actual spacing eps, not a halved central difference.
    torch.testing.assert_close(gradient_fd[:, 0], gradient_ad[:, 0], rtol=1e-3, atol=1e-4)


def test_fd_eps_buffer_is_used_and_saved():
    field = SDFField(**SMALL_GRID)
    assert field.fd_eps == pytest.approx(field.progressive_fd_eps())
    field.fd_eps = 0.05
    restored = SDFField(**SMALL_GRID)
    restored.load_state_dict(field.state_dict())
    assert restored.fd_eps == pytest.approx(0.05)
    points = torch.rand(8, 3) - 0.5
    torch.testing.assert_close(
        field.sdf_gradient_feature(points)[1], field.sdf_gradient_feature(points, fd_eps=0.05)[1]
    )
    with pytest.raises(ConfigError):
        field.fd_eps = 0.0
    field.set_active_levels(2)
    assert field.progressive_fd_eps() == pytest.approx(2 * 1.0 / (4 * field.encoding.per_level_scale))
    levels, eps = field.set_progressive_step(250, update_steps=100)
    assert (levels, field.encoding.n_active_levels) == (3, 3)
    assert eps == field.fd_eps == pytest.approx(2 * 1.0 / (4 * field.encoding.per_level_scale**2))


@pytest.mark.parametrize("gradient_mode", ["finite_difference", "autograd"])
def test_eikonal_loss_reaches_the_parameters(gradient_mode):
    torch.manual_seed(2)
    field = SDFField(gradient_mode=gradient_mode, **SMALL_GRID)
    randomise_grid(field, 0.1)
    field.train()
    _, gradient, _ = field.sdf_gradient_feature(torch.rand(64, 3) * 2 - 1, fd_eps=1e-2)
    eikonal = ((gradient.norm(dim=-1) - 1.0) ** 2).mean()
    eikonal.backward()
    assert field.encoding.table.grad is not None and field.encoding.table.grad.abs().sum() > 0
    first_layer = field.mlp.layers[0]
    assert first_layer.parametrizations.weight.original1.grad.abs().sum() > 0


def test_autograd_mode_in_eval_returns_detached_results():
    field = SDFField(gradient_mode="autograd", **SMALL_GRID).eval()
    with torch.no_grad():
        sdf, gradient, feature = field.sdf_gradient_feature(torch.rand(16, 3) - 0.5)
    assert not (sdf.requires_grad or gradient.requires_grad or feature.requires_grad)
    assert torch.all(gradient.norm(dim=-1) > 0)


def test_forward_shapes_and_feature_layout():
    field = SDFField(radius=2.0, **SMALL_GRID)
    points = torch.rand(10, 3) * 4 - 2
    sdf, feature = field(points)
    assert sdf.shape == (10,) and feature.shape == (10, 16)
    # Feature = [13 raw MLP outputs (channel 0 = sdf / R), xyz normalised to [-1, 1]].
    torch.testing.assert_close(feature[:, 0] * 2.0, sdf)
    torch.testing.assert_close(feature[:, 13:], points / 2.0)
    assert field.mlp.in_dim == 3 + 8
    torch.testing.assert_close(field.sdf(points), sdf)


@pytest.mark.parametrize("n_full", [0, 7, 30])
def test_mlp_leading_rows_are_the_full_forward_and_the_rest_its_first_channel(n_full):
    torch.manual_seed(4)
    mlp = MLP(11, 5, hidden_dim=16, n_hidden_layers=2, activation="softplus", weight_norm=True,
              sphere_init=0.5).double()  # fmt: skip
    x = torch.randn(30, 11, dtype=torch.float64, requires_grad=True)
    full, channel_0 = mlp.forward_leading_rows(x, n_full)
    reference = mlp(x)
    assert full.shape == (n_full, 5) and channel_0.shape == (30 - n_full,)
    torch.testing.assert_close(full, reference[:n_full])
    torch.testing.assert_close(channel_0, reference[n_full:, 0])
    # The gradients agree too: the split is the same function of the weights and inputs.
    weights = torch.randn(n_full, 5, dtype=torch.float64)
    split_grad = torch.autograd.grad((full * weights).sum() + channel_0.sum(), x)[0]
    reference_loss = (reference[:n_full] * weights).sum() + reference[n_full:, 0].sum()
    reference_grad = torch.autograd.grad(reference_loss, x)[0]
    torch.testing.assert_close(split_grad, reference_grad)


def test_sphere_init_wide_relu_limit_is_the_sphere_sdf():
    """With many ReLU units the geometric init converges to |x| - 0.5R (hidden-unit noise ~ 1.5/sqrt(h))."""
    torch.manual_seed(3)
    radius = 2.0
    field = SDFField(
        radius=radius,
        hidden_dim=4096,
        activation="relu",
        weight_norm=False,
        sphere_init_mode="random",
        **SMALL_GRID,
    )
    generator = torch.Generator().manual_seed(3)
    points = (torch.rand(2000, 3, generator=generator) * 2 - 1) * radius
    with torch.no_grad():
        error = field.sdf(points) - (points.norm(dim=-1) - 0.5 * radius)
    assert error.abs().mean() < 0.02 * radius
    radii = zero_crossing_radii(field.double(), unit_directions(300, generator), radius)
    assert abs(radii.mean().item() / (0.5 * radius) - 1.0) < 0.01
    assert torch.all((radii / (0.5 * radius) - 1.0).abs() < 0.1)


def test_random_sphere_init_starts_as_a_rough_sphere():
    """The official random draw at width 64, Softplus(100), weight norm: a star-shaped blob around the
    0.5R sphere. Per direction the radius varies by ~25% (64 random hidden units, noise ~ 1.5/sqrt(h));
    the default "spread" mode removes that (see test_sphere_init_exports_a_sphere_of_half_the_radius).
    """
    radius = 1.0
    generator = torch.Generator().manual_seed(4)
    directions = unit_directions(400, generator)
    mean_radii, mean_slopes = [], []
    for seed in range(6):
        torch.manual_seed(seed)
        field = SDFField(radius=radius, sphere_init_mode="random", **SMALL_GRID).double()
        with torch.no_grad():
            assert field.sdf(torch.zeros(1, 3, dtype=torch.float64)).item() < 0
            corners = torch.tensor([[1.0, 1.0, 1.0], [-1.0, 1.0, -1.0]], dtype=torch.float64)
            assert torch.all(field.sdf(corners) > 0)
            slope = (field.sdf(directions * 0.75) - field.sdf(directions * 0.25)) / 0.5
        mean_slopes.append(slope.mean().item())
        mean_radii.append(zero_crossing_radii(field, directions, math.sqrt(3) * radius).mean().item())
    assert abs(np.mean(mean_radii) / (0.5 * radius) - 1.0) < 0.15
    assert abs(np.mean(mean_slopes) - 1.0) < 0.15


def test_sphere_init_weights_follow_the_recipe():
    torch.manual_seed(5)
    mlp = MLP(
        3 + 64,
        13,
        hidden_dim=64,
        n_hidden_layers=2,
        activation="softplus",
        sphere_init=0.5,
        sphere_init_mode="random",
    )
    first, hidden, last = mlp.layers[0], mlp.layers[2], mlp.layers[4]
    assert isinstance(mlp.layers[1], torch.nn.Softplus) and mlp.layers[1].beta == 100.0
    assert torch.all(first.bias == 0) and torch.all(first.weight[:, 3:] == 0)
    assert first.weight[:, :3].std().item() == pytest.approx(math.sqrt(2 / 64), rel=0.15)
    assert torch.all(hidden.bias == 0)
    assert hidden.weight.std().item() == pytest.approx(math.sqrt(2 / 64), rel=0.1)
    # The output bias is -r, then shifted so that the mean output on the r-sphere is zero.
    sphere = 0.5 * fibonacci_directions(4096)
    inputs = torch.cat([sphere, torch.zeros(4096, 64)], dim=1)
    with torch.no_grad():
        assert mlp(inputs).mean(dim=0).abs().max() < 1e-5
    assert (last.bias + 0.5).abs().max() < 0.1
    spread = MLP(3, 13, hidden_dim=64, sphere_init=0.5)
    norms = spread.layers[0].weight.norm(dim=1)
    assert torch.allclose(norms, torch.full_like(norms, math.sqrt(2 / 64) * math.sqrt(3)), rtol=1e-5)
    assert last.weight.mean().item() == pytest.approx(math.sqrt(math.pi / 64), rel=1e-3)
    assert last.weight.std().item() < 1e-3
    weight_normed = MLP(3, 1, 8, 1, sphere_init=0.5, weight_norm=True)
    assert all(parametrize.is_parametrized(weight_normed.layers[i], "weight") for i in (0, 2))
    with pytest.raises(ConfigError):
        MLP(3, 1, 8, 0)
    with pytest.raises(ConfigError):
        SDFField(include_xyz=False, **SMALL_GRID)


# ------------------------------------------------------------------------------------------ radiance


def test_radiance_shapes_range_and_specular_broadcast():
    torch.manual_seed(6)
    radiance = RadianceField()
    feature = torch.randn(32, 16)
    normals = torch.nn.functional.normalize(torch.randn(32, 3), dim=-1)
    directions = torch.randn(32, 3)
    out = radiance(feature, directions, normals)
    assert out["rgb"].shape == (32, 3) and out["diffuse_logits"].shape == (32, 3)
    assert out["specular_logit"].shape == (32, 1)
    assert torch.all((out["rgb"] > 0) & (out["rgb"] < 1))
    torch.testing.assert_close(out["rgb"], torch.sigmoid(out["diffuse_logits"] + out["specular_logit"]))
    torch.testing.assert_close(radiance.diffuse_rgb(feature), torch.sigmoid(out["diffuse_logits"]))
    # Changing the view direction shifts all three logits by the same amount.
    other = radiance(feature, -directions, normals)
    torch.testing.assert_close(other["diffuse_logits"], out["diffuse_logits"])
    shift = torch.logit(other["rgb"].double()) - torch.logit(out["rgb"].double())
    torch.testing.assert_close(shift, shift[:, :1].expand(-1, 3), atol=1e-4, rtol=1e-4)
    assert shift.abs().max() > 1e-4
    linears = [m for m in radiance.modules() if isinstance(m, torch.nn.Linear)]
    assert len(linears) == 8 and all(torch.all(m.bias == 0) for m in linears)
    assert not any(parametrize.is_parametrized(m) for m in linears)


# ---------------------------------------------------------------------------------------- background


def test_contraction_maps_far_points_into_the_unit_cube_and_is_continuous():
    generator = torch.Generator().manual_seed(7)
    directions = unit_directions(500, generator)
    far = directions * torch.logspace(0, 8, 500, dtype=torch.float64)[:, None] * 3.0
    contracted = contract_unbounded_sphere(far, radius=3.0)
    assert torch.all((contracted >= 0) & (contracted <= 1))
    # Beyond the sphere |y| = 2 - R/|x| (before the /4 + 1/2 map), radially outward.
    radial = ((contracted - 0.5) * 4).norm(dim=-1)
    torch.testing.assert_close(radial, 2.0 - 3.0 / far.norm(dim=-1))
    # Inside: affine. At |x| = R: value and derivative continuous.
    inside = directions * 1.5
    torch.testing.assert_close(contract_unbounded_sphere(inside, 3.0), inside / 12.0 + 0.5)
    step = 1e-6
    below = contract_unbounded_sphere(directions * (3.0 - step), 3.0)
    above = contract_unbounded_sphere(directions * (3.0 + step), 3.0)
    assert (above - below).norm(dim=-1).max() < 1e-5
    torch.testing.assert_close((above - below) / (2 * step), directions / 12.0, atol=1e-5, rtol=1e-4)


def test_background_field_outputs_and_trunc_exp():
    torch.manual_seed(8)
    background = BackgroundField(n_levels=4, log2_hashmap_size=12, finest_resolution=16)
    points = torch.randn(64, 3) * 10
    density, rgb = background(points, torch.randn(64, 3))
    assert density.shape == (64,) and rgb.shape == (64, 3)
    assert torch.all(density > 0) and torch.all((rgb > 0) & (rgb < 1))
    torch.testing.assert_close(background.density(points), density)
    background.set_active_levels(2)
    assert background.encoding.n_active_levels == 2
    x = torch.tensor([0.0, 10.0, 20.0], dtype=torch.float64, requires_grad=True)
    y = trunc_exp(x)
    torch.testing.assert_close(y, torch.exp(x.detach()))
    (grad,) = torch.autograd.grad(y.sum(), x)
    torch.testing.assert_close(grad, torch.exp(torch.tensor([0.0, 10.0, 15.0], dtype=torch.float64)))


# --------------------------------------------------------------------------------------------- SH, misc


def test_spherical_harmonics_are_orthonormal():
    """Gauss-Legendre in cos(theta) x uniform phi integrates these polynomials exactly."""
    nodes, weights = np.polynomial.legendre.leggauss(10)
    n_phi = 20
    phi = np.arange(n_phi) * 2 * np.pi / n_phi
    z, phi = np.meshgrid(nodes, phi, indexing="ij")
    quadrature = (np.repeat(weights[:, None], n_phi, axis=1) * 2 * np.pi / n_phi).reshape(-1)
    sin_theta = np.sqrt(1 - z**2)
    directions = np.stack([sin_theta * np.cos(phi), sin_theta * np.sin(phi), z], axis=-1).reshape(-1, 3)
    basis = spherical_harmonics(torch.from_numpy(directions), degree=4)
    assert basis.shape == (len(directions), 16)
    gram = basis.T @ (basis * torch.from_numpy(quadrature)[:, None])
    torch.testing.assert_close(gram, torch.eye(16, dtype=torch.float64), atol=1e-12, rtol=0)
    # tcnn's sign convention for the first band: sqrt(3 / 4pi) * (-y, z, -x).
    d = torch.tensor([[0.6, 0.0, 0.8]], dtype=torch.float64)
    c1 = math.sqrt(3 / (4 * math.pi))
    expected = torch.tensor([0.0, 0.8 * c1, -0.6 * c1], dtype=torch.float64)
    torch.testing.assert_close(spherical_harmonics(d, 2)[0, 1:], expected)


def test_sh_normalisation_literals_are_their_closed_forms_to_the_bit():
    pi = math.pi
    closed_forms = (
        (0.5 * math.sqrt(1.0 / pi),),
        (math.sqrt(3.0 / (4.0 * pi)),),
        (0.5 * math.sqrt(15.0 / pi), 0.25 * math.sqrt(5.0 / pi), 0.25 * math.sqrt(15.0 / pi)),
        (
            0.25 * math.sqrt(35.0 / (2.0 * pi)),
            0.5 * math.sqrt(105.0 / pi),
            0.25 * math.sqrt(21.0 / (2.0 * pi)),
            0.25 * math.sqrt(7.0 / pi),
            0.25 * math.sqrt(105.0 / pi),
        ),
        (
            0.75 * math.sqrt(35.0 / pi),
            0.75 * math.sqrt(35.0 / (2.0 * pi)),
            0.75 * math.sqrt(5.0 / pi),
            0.75 * math.sqrt(5.0 / (2.0 * pi)),
            (3.0 / 16.0) * math.sqrt(1.0 / pi),
            (3.0 / 8.0) * math.sqrt(5.0 / pi),
            (3.0 / 16.0) * math.sqrt(35.0 / pi),
        ),
    )
    assert [len(band) for band in SH_NORMALISATION] == [len(band) for band in closed_forms]
    for band, (literals, exact) in enumerate(zip(SH_NORMALISATION, closed_forms)):
        for literal, value in zip(literals, exact):
            assert literal.hex() == value.hex(), f"band {band}: {literal!r} is not {value!r}"


def test_fields_run_in_float32_on_cpu_without_hard_cuda_calls():
    torch.manual_seed(9)
    sdf_field = SDFField(**SMALL_GRID)
    radiance = RadianceField()
    background = BackgroundField(n_levels=4, log2_hashmap_size=12, finest_resolution=16)
    points = torch.rand(16, 3) * 2 - 1
    sdf, gradient, feature = sdf_field.sdf_gradient_feature(points)
    out = radiance(feature, torch.randn(16, 3), torch.nn.functional.normalize(gradient, dim=-1))
    density, rgb = background(points * 5, torch.randn(16, 3))
    for tensor in (sdf, gradient, feature, out["rgb"], density, rgb):
        assert tensor.dtype == torch.float32 and tensor.device.type == "cpu"
    package_dir = pathlib.Path(fields_package.__file__).parent
    for source in package_dir.glob("*.py"):
        text = source.read_text()
        assert ".cuda(" not in text, source.name
        for forbidden in ("lightning", "sparsecraft.render", "sparsecraft.data"):
            assert f"import {forbidden}" not in text and f"from {forbidden}" not in text, source.name


@pytest.mark.parametrize("radius", [1.0, 2.0])
def test_sphere_init_exports_a_sphere_of_half_the_radius(radius):
    from sparsecraft.export.mesh import extract_mesh

    torch.manual_seed(3)
    field = SDFField(
        radius=radius, n_levels=8, log2_hashmap_size=14, base_resolution=8, finest_resolution=128
    )
    with torch.no_grad():
        mesh = extract_mesh(field.sdf, radius, resolution=96, coarse_resolution=48)
    distances = np.linalg.norm(mesh.vertices, axis=1)
    assert len(mesh.faces) > 1000
    assert np.abs(distances / (0.5 * radius) - 1.0).max() < 0.01
