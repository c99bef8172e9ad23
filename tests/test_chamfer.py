"""Chamfer distances, surface sampling, the first-hit rasteriser and visible-surface sampling."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from sparsecraft.errors import EvaluationError
from sparsecraft.eval.chamfer import (
    CameraViews,
    chamfer,
    nearest_distances,
    rasterize_first_hit,
    sample_mesh_surface,
    visible_surface_points,
)
from sparsecraft.scene.cameras import camera_centres, image_rays, intrinsics_matrix, look_at


def test_identical_point_sets_score_zero():
    points = np.random.default_rng(0).random((500, 3))
    scores = chamfer(points, points.copy(), thresholds=(0.01,))
    assert scores["accuracy"] == 0 and scores["completeness"] == 0 and scores["overall"] == 0
    assert scores["precision_0.01"] == 1 and scores["recall_0.01"] == 1


def test_nearest_distances_equal_brute_force():
    rng = np.random.default_rng(1)
    a, b = rng.random((200, 3)), rng.random((150, 3))
    brute = np.linalg.norm(a[:, None] - b[None], axis=-1).min(axis=1)
    assert np.allclose(nearest_distances(a, b), brute)
    assert np.allclose(nearest_distances(torch.from_numpy(a), torch.from_numpy(b)), brute)
    with pytest.raises(EvaluationError, match="empty"):
        nearest_distances(a, np.zeros((0, 3)))


def test_sphere_against_a_larger_sphere_scores_the_radius_gap():
    inner = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    gap = 0.1
    outer = trimesh.creation.icosphere(subdivisions=4, radius=1.0 + gap)
    pred = sample_mesh_surface(outer.vertices, outer.faces, n=20_000, seed=1)
    gt = sample_mesh_surface(inner.vertices, inner.faces, n=20_000, seed=2)
    scores = chamfer(pred, gt, thresholds=(gap / 2, 2 * gap))
    # Nearest-sample distances exceed the radial gap by about E[r^2] / (2 gap) ~ 1% at this density.
    for key in ("accuracy", "completeness", "overall"):
        assert scores[key] == pytest.approx(gap, rel=0.02)
    assert scores["precision_0.05"] == 0 and scores["recall_0.2"] == 1
    truncated = chamfer(pred, gt, max_dist=gap / 2)
    assert np.isnan(truncated["accuracy"])  # every distance is cut away: NaN, not a number


def test_surface_samples_are_uniform_by_area():
    # Two triangles, one with three times the area of the other.
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [3, 0, 5], [6, 0, 5], [3, 1, 5]], dtype=float)
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    points, face_index = sample_mesh_surface(vertices, faces, n=40_000, seed=3, return_face_index=True)
    assert np.mean(face_index == 1) == pytest.approx(0.75, abs=0.01)
    first = points[face_index == 0]
    assert np.all(first[:, 0] + first[:, 1] <= 1 + 1e-12) and np.allclose(first[:, 2], 0)
    assert np.mean(first[:, 0]) == pytest.approx(1 / 3, abs=0.01)  # centroid of the triangle
    with pytest.raises(EvaluationError):
        sample_mesh_surface(vertices, faces, n=10, density=1.0)


def brute_force_first_hit(vertices, faces, origins, directions):
    """Moller-Trumbore against every triangle; (R,) face index or -1."""
    tri = vertices[faces]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    result = np.full(len(origins), -1)
    for r, (origin, direction) in enumerate(zip(origins, directions)):
        p = np.cross(direction, e2)
        det = np.einsum("fk,fk->f", e1, p)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            s = origin - tri[:, 0]
            u = np.einsum("fk,fk->f", s, p) * inv
            q = np.cross(s, e1)
            v = (q @ direction) * inv
            t = np.einsum("fk,fk->f", e2, q) * inv
        ok = (np.abs(det) > 1e-14) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        if ok.any():
            result[r] = np.nonzero(ok)[0][np.argmin(t[ok])]
    return result


def occluding_scene():
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    box = trimesh.creation.box(extents=(0.3, 0.3, 0.3))
    box.apply_translation([0.2, 0.1, 0.6])
    mesh = trimesh.util.concatenate([sphere, box])
    world_to_camera = look_at(torch.tensor([[0.3, 0.2, 2.5]]), torch.zeros(3), torch.tensor([0.0, 1.0, 0.0]))[
        0
    ]
    return mesh, intrinsics_matrix(60.0, 60.0, 20.0, 16.0), world_to_camera


def test_rasterised_first_hit_equals_brute_force_ray_casting():
    mesh, intrinsics, world_to_camera = occluding_scene()
    height, width = 32, 40
    view = CameraViews(intrinsics, world_to_camera, height, width)
    face_buffer, depth_buffer = rasterize_first_hit(mesh.vertices, mesh.faces, view)
    origins, directions = image_rays(intrinsics, world_to_camera, height, width)
    origins = origins.reshape(-1, 3).double().numpy()
    directions = directions.reshape(-1, 3).double().numpy()
    expected = brute_force_first_hit(mesh.vertices, mesh.faces, origins, directions)
    assert (expected >= 0).sum() > 300 and (expected < 0).sum() > 300  # both hits and misses exercised
    assert np.mean(face_buffer.reshape(-1) == expected) > 0.995  # ties on shared edges may differ
    assert np.all(np.isinf(depth_buffer[face_buffer < 0]))
    # Chunking the candidate pixels does not change the answer.
    small_chunks, _ = rasterize_first_hit(mesh.vertices, mesh.faces, view, chunk=50)
    assert np.array_equal(small_chunks, face_buffer)


def test_depth_buffer_is_the_distance_along_the_optical_axis():
    # A fronto-parallel square at depth 2 in front of a camera at the origin looking down +z.
    vertices = np.array([[-1, -1, 2], [1, -1, 2], [1, 1, 2], [-1, 1, 2]], dtype=float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    intrinsics = intrinsics_matrix(10.0, 10.0, 8.0, 8.0)
    face_buffer, depth_buffer = rasterize_first_hit(
        vertices, faces, CameraViews(intrinsics, torch.eye(4), 16, 16)
    )
    covered = face_buffer >= 0
    # The square spans +-5 pixels around the centre: 10 x 10 pixel centres.
    assert covered.sum() == 100 and np.allclose(depth_buffer[covered], 2.0)


def segment_hits_box(starts, end, low, high):
    """Slab test: does the segment from each start (P, 3) to ``end`` (3,) cross the box [low, high]?"""
    direction = end - starts
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (low - starts) / direction, (high - starts) / direction
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    return (t_near <= t_far) & (t_far >= 0) & (t_near <= 1)


def test_visible_surface_points_are_front_facing_unoccluded_and_cover_the_visible_cap():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    box = trimesh.creation.box(extents=(0.2, 0.2, 0.2))
    box.apply_translation([0.15, 0.0, 1.3])  # between the camera and the sphere
    mesh = trimesh.util.concatenate([sphere, box])
    world_to_camera = look_at(torch.tensor([[0.0, 0.0, 3.0]]), torch.zeros(3), torch.tensor([0.0, 1.0, 0.0]))
    intrinsics = intrinsics_matrix(400.0, 400.0, 128.0, 128.0)
    n_points = 20_000
    views = CameraViews(intrinsics, world_to_camera, 256, 256)
    points, faces = visible_surface_points(
        mesh.vertices,
        mesh.faces,
        views,
        n_points=n_points,
        seed=4,
        return_face_index=True,
    )
    all_points, all_faces = sample_mesh_surface(
        mesh.vertices, mesh.faces, n=n_points, seed=4, return_face_index=True
    )
    centre = camera_centres(world_to_camera)[0].numpy()

    def cosine(p, f):
        to_camera = centre - p
        return np.einsum("pk,pk->p", mesh.face_normals[f], to_camera) / np.linalg.norm(to_camera, axis=1)

    # Nothing from the far side of the sphere (the cap seen from distance 3 is z > r^2 / 3 = 0.083):
    # back faces only next to the silhouette or a visible edge, within the depth tolerance ...
    on_sphere = faces < len(sphere.faces)
    assert points[on_sphere, 2].min() > 0.05 and np.mean(cosine(points, faces) < 0) < 0.03
    culled, culled_faces = visible_surface_points(
        mesh.vertices,
        mesh.faces,
        views,
        n_points=n_points,
        seed=4,
        cull_back_faces=True,
        return_face_index=True,
    )
    assert np.all(cosine(culled, culled_faces) > 0) and len(culled) > 0.98 * len(points)
    # ... nothing behind the box, except within a pixel (0.004 at the box's depth) of its outline ...
    low, high = box.bounds
    occluded = segment_hits_box(points[on_sphere], centre, low + 0.01, high - 0.01)
    assert occluded.sum() == 0
    # ... and every clearly visible sample is kept: front-facing, not grazing, not behind the box.
    clear = (cosine(all_points, all_faces) > 0.3) & ~segment_hits_box(
        all_points, centre, low - 0.01, high + 0.01
    )
    clear &= ~np.isin(all_faces, np.arange(len(sphere.faces), len(mesh.faces)))  # the box's own faces aside
    kept = {tuple(p) for p in points}
    assert clear.sum() > 3000 and all(tuple(p) in kept for p in all_points[clear])
