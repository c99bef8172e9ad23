import numpy as np
import torch

from sparsecraft.scene.cameras import (
    camera_centres,
    decompose_projection,
    image_rays,
    intrinsics_matrix,
    invert_rigid,
    look_at,
    project,
)


def test_look_at_keeps_up_up_and_right_right():
    eye = torch.tensor([[4.0, 0.0, 1.0]])
    w2c = look_at(eye, torch.zeros(3), torch.tensor([0.0, 0.0, 1.0]))
    K = intrinsics_matrix(50.0, 50.0, 32.0, 24.0)[None]
    # Facing -x with z up, the camera's right is +y.
    points = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.3], [0.0, 0.3, 0.0]], dtype=torch.float64)
    pixels, depth = project(points, K, w2c)
    centre, above, right = pixels[0]
    assert above[1] < centre[1]  # higher in the world = smaller row
    assert right[0] > centre[0]
    assert (depth > 0).all()
    assert torch.allclose(camera_centres(w2c), eye.double())
    rotation = w2c[0, :3, :3]
    assert torch.allclose(rotation @ rotation.T, torch.eye(3, dtype=torch.float64), atol=1e-12)
    assert torch.det(rotation) > 0


def test_decompose_projection_round_trip_and_rays_hit_projected_points():
    w2c = look_at(
        torch.tensor([[1.0, -2.5, 1.2]]), torch.tensor([0.1, 0.0, 0.0]), torch.tensor([0.0, 0.0, 1.0])
    )[0]
    K = intrinsics_matrix(310.0, 305.0, 201.0, 148.0)
    P = (K @ w2c[:3]).numpy() * 3.7  # projections are defined up to scale
    K2, w2c2 = decompose_projection(P)
    assert np.allclose(K2, K.numpy(), atol=1e-8)
    assert np.allclose(w2c2, w2c.numpy(), atol=1e-10)
    origins, directions = image_rays(K, w2c, 30, 40)
    point = origins[12, 17] + 2.0 * directions[12, 17]
    pixels, _ = project(point[None].double(), K[None], w2c[None])
    assert torch.allclose(pixels[0, 0], torch.tensor([17.5, 12.5], dtype=torch.float64), atol=1e-3)
    assert torch.allclose(invert_rigid(w2c) @ w2c, torch.eye(4, dtype=torch.float64), atol=1e-12)
