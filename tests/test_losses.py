"""Closed-form checks of every loss term, on exact linear SDFs."""

import math

import pytest
import torch

from sparsecraft import losses

torch.manual_seed(0)
NORMAL = torch.nn.functional.normalize(torch.tensor([0.3, -0.5, 0.8]), dim=0)
OFFSET = 0.2  # plane n . x = OFFSET


def plane_sdf(points):
    return points @ NORMAL - OFFSET


def plane_points(count):
    """Random points on the plane."""
    raw = torch.randn(count, 3)
    return raw - (plane_sdf(raw))[:, None] * NORMAL


def tangent(count):
    raw = torch.randn(count, 3)
    return torch.nn.functional.normalize(raw - (raw @ NORMAL)[:, None] * NORMAL, dim=-1)


def test_scalar_taylor_losses_vanish_on_a_plane_for_any_nearby_query():
    p = plane_points(500)
    q = p + 0.05 * torch.randn(500, 3)
    grad = NORMAL.expand(500, 3)
    normals = NORMAL.expand(500, 3)
    assert losses.taylor_q_scalar(plane_sdf(q), grad, q, p) < 1e-6
    assert losses.taylor_p_scalar(plane_sdf(q), grad, normals, q, p) < 1e-6


def test_projection_taylor_losses_vanish_on_the_normal_line_and_grow_with_tangential_offset():
    p = plane_points(400)
    normals = NORMAL.expand(400, 3)
    along_normal = p + torch.randn(400, 1) * 0.05 * NORMAL
    grad = NORMAL.expand(400, 3)
    assert losses.taylor_q_projection(plane_sdf(along_normal), grad, along_normal, p) < 1e-6
    assert losses.taylor_p_projection(plane_sdf(along_normal), normals, along_normal, p) < 1e-6
    direction = tangent(400)
    values_q, values_p = [], []
    for shift in (0.01, 0.02, 0.04):
        q = along_normal + shift * direction
        values_q.append(float(losses.taylor_q_projection(plane_sdf(q), grad, q, p)))
        values_p.append(float(losses.taylor_p_projection(plane_sdf(q), normals, q, p)))
    for values in (values_q, values_p):
        assert values[0] > 0 and values[0] < values[1] < values[2]
        assert values[2] == pytest.approx(0.04, rel=1e-4)  # the tangential offset is the residual


@pytest.mark.parametrize("form", ["scalar", "projection"])
def test_taylor_losses_are_positive_when_points_leave_the_plane(form):
    p = plane_points(300) + 0.03 * NORMAL  # MVS points 3 cm above the true surface
    q = p + 0.01 * torch.randn(300, 3)
    grad = NORMAL.expand(300, 3)
    normals = NORMAL.expand(300, 3)
    if form == "scalar":
        q_loss = losses.taylor_q_scalar(plane_sdf(q), grad, q, p)
        p_loss = losses.taylor_p_scalar(plane_sdf(q), grad, normals, q, p)
    else:
        q_loss = losses.taylor_q_projection(plane_sdf(q), grad, q, p)
        p_loss = losses.taylor_p_projection(plane_sdf(q), normals, q, p)
    if form == "scalar":
        # The residual is exactly the points' height above the plane.
        assert q_loss == pytest.approx(0.03, rel=1e-3)
        assert p_loss == pytest.approx(0.03, rel=1e-3)
    else:
        # The distance to the projected query is at least that height (plus the tangential offset).
        assert q_loss > 0.0299 and p_loss > 0.0299


def test_taylor_gradients_reach_sdf_parameters_and_not_the_cues():
    sdf = torch.nn.Linear(3, 1)
    p = plane_points(64)
    q = p + 0.02 * torch.randn(64, 3)
    normals = NORMAL.expand(64, 3).clone()
    q_input = q.clone().requires_grad_(True)
    value = sdf(q_input)[:, 0]
    (grad_q,) = torch.autograd.grad(value.sum(), q_input, create_graph=True)
    total = losses.taylor_q_projection(value, grad_q, q, p) + losses.taylor_p_projection(value, normals, q, p)
    total = (
        total
        + losses.taylor_q_scalar(value, grad_q, q, p)
        + losses.taylor_p_scalar(value, grad_q, normals, q, p)
    )
    total.backward()
    assert sdf.weight.grad is not None and sdf.weight.grad.abs().sum() > 0
    assert not p.requires_grad and not normals.requires_grad and p.grad is None


def test_projection_loss_has_no_division_blow_up_at_zero_gradient():
    q = torch.randn(10, 3)
    value = losses.taylor_q_projection(torch.zeros(10), torch.zeros(10, 3), q, q)
    assert torch.isfinite(value) and value == 0


def test_eikonal_specular_colour_and_direct_terms():
    unit = torch.nn.functional.normalize(torch.randn(100, 3), dim=-1)
    assert losses.eikonal(unit) < 1e-12
    assert losses.eikonal(2 * unit) == pytest.approx(1.0)
    assert losses.eikonal(torch.zeros(0, 3)) == 0
    assert losses.specular_regulariser(torch.full((7, 1), -0.5)) == pytest.approx(0.5)
    colours = torch.rand(20, 3)
    assert losses.mvs_colour_l1(colours, colours) == 0
    assert losses.mvs_colour_l1(colours, colours + 0.1) == pytest.approx(0.1, rel=1e-5)
    assert losses.sdf_zero_at_points(torch.tensor([0.1, -0.3])) == pytest.approx(0.2)
    assert losses.normal_alignment(3 * unit, unit) < 1e-6
    assert losses.normal_alignment(-unit, unit) == pytest.approx(2.0)
    assert losses.rgb_l1(colours, colours.flip(0)) > 0
    assert math.isclose(float(losses.rgb_l1(colours, colours)), 0.0)


def test_mask_bce_is_the_binary_cross_entropy_and_penalises_opacity_outside_the_mask():
    mask = torch.tensor([1.0, 1.0, 0.0, 0.0])
    exact = losses.mask_bce(mask.clone(), mask)
    assert float(exact) == pytest.approx(-math.log(1 - 1e-3), abs=1e-6)  # the clamp's floor
    opacity = torch.tensor([0.9, 0.6, 0.3, 0.05])
    expected = -(math.log(0.9) + math.log(0.6) + math.log(0.7) + math.log(0.95)) / 4
    assert float(losses.mask_bce(opacity, mask)) == pytest.approx(expected, rel=1e-6)
    # A surface outside the mask (opacity 1 there) costs far more than empty space.
    skirt = torch.tensor([1.0, 1.0, 1.0, 0.0])
    assert float(losses.mask_bce(skirt, mask)) > 1.0 > float(exact) + 0.5
