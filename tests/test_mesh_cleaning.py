"""The per-face visibility test and the cleaned mesh the exporter writes next to the raw one."""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from sparsecraft.callbacks.mesh_export import clean_mesh
from sparsecraft.eval.chamfer import CameraViews, visible_faces
from sparsecraft.eval.dtu_clean import MaskedViews, faces_hit_in_masks
from sparsecraft.export.mesh import Mesh
from sparsecraft.scene.cameras import camera_centres, intrinsics_matrix, look_at
from sparsecraft.scene.synthetic import make_synthetic_scene


def test_every_seen_face_of_a_dense_mesh_is_kept_where_one_ray_per_pixel_keeps_few():
    # 81,920 faces on a sphere that covers ~40x40 pixels: ~25 faces per pixel of the visible cap.
    sphere = trimesh.creation.icosphere(subdivisions=6, radius=0.5)
    world_to_camera = look_at(torch.tensor([[0.0, 0.0, 3.0]]), torch.zeros(3), torch.tensor([0.0, 1.0, 0.0]))
    intrinsics = intrinsics_matrix(120.0, 120.0, 32.0, 32.0)
    seen = visible_faces(sphere.vertices, sphere.faces, CameraViews(intrinsics, world_to_camera, 64, 64))

    centre = camera_centres(world_to_camera)[0].numpy()
    to_camera = centre - sphere.triangles_center
    cosine = np.einsum("fk,fk->f", sphere.face_normals, to_camera) / np.linalg.norm(to_camera, axis=1)
    assert seen[cosine > 0.2].mean() > 0.99  # the visible cap, whole
    assert not seen[cosine < -0.05].any()  # nothing from the far side
    one_ray_per_pixel = faces_hit_in_masks(
        sphere.vertices,
        sphere.faces,
        MaskedViews([np.ones((64, 64), dtype=bool)], [(intrinsics.numpy(), world_to_camera[0].numpy())]),
        backend="raster",
    )
    assert one_ray_per_pixel[cosine > 0.2].mean() < 0.2


def test_clean_mesh_removes_a_planted_floater_and_keeps_the_seen_object():
    scene = make_synthetic_scene("primitives", views=[23, 24, 33], width=160, height=120)
    gt = scene.ground_truth
    object_mesh = trimesh.Trimesh(gt.mesh_vertices.numpy(), gt.mesh_faces.numpy(), process=False)
    # A floater inside the bounding cube, in the images of all three views but outside their masks.
    floater = trimesh.creation.icosphere(subdivisions=3, radius=0.08)
    floater.apply_translation([0.6, 0.4, 0.4])
    masks = scene.masks.numpy()
    projections = (scene.intrinsics @ scene.scene_to_camera[:, :3, :]).double().numpy()
    for mask, projection in zip(masks, projections):
        pixel = floater.vertices @ projection[:, :3].T + projection[:, 3]
        col, row = (pixel[:, :2] / pixel[:, 2:]).T.astype(int)
        inside = (col >= 0) & (col < scene.width) & (row >= 0) & (row < scene.height)
        assert inside.all() and not mask[row, col].any()  # precondition: seen, outside every mask
    mesh = trimesh.util.concatenate([object_mesh, floater])
    part = np.r_[np.zeros(len(object_mesh.faces), int), np.ones(len(floater.faces), int)]

    cleaned, face_index, stats = clean_mesh(Mesh(mesh.vertices.astype(np.float32), mesh.faces), scene, 100)

    kept = np.zeros(len(mesh.faces), dtype=bool)
    kept[face_index] = True
    assert not kept[part == 1].any()
    seen = visible_faces(
        object_mesh.vertices,
        object_mesh.faces,
        CameraViews(scene.intrinsics, scene.scene_to_camera, scene.height, scene.width),
        masks=list(masks),
    )
    assert kept[: len(object_mesh.faces)][seen].mean() > 0.95
    assert stats["faces_out"] == len(cleaned.faces) < 0.8 * len(object_mesh.faces)  # the unseen part goes


def test_the_largest_piece_outside_the_visual_hull_is_the_planted_floater():
    from sparsecraft.eval.dtu_clean import largest_piece_outside_hull

    scene = make_synthetic_scene("primitives", views=[23, 24, 33], width=160, height=120)
    gt = scene.ground_truth
    object_mesh = trimesh.Trimesh(gt.mesh_vertices.numpy(), gt.mesh_faces.numpy(), process=False)
    cameras = [(k.numpy(), w2c.numpy()) for k, w2c in zip(scene.intrinsics, scene.scene_to_camera)]
    masks = list(scene.masks.numpy())
    alone = largest_piece_outside_hull(object_mesh.vertices, object_mesh.faces, masks, cameras)
    floater = trimesh.creation.icosphere(subdivisions=6, radius=0.08)  # 81,920 faces
    floater.apply_translation([0.6, 0.4, 0.4])
    both = trimesh.util.concatenate([object_mesh, floater])
    with_floater = largest_piece_outside_hull(both.vertices, both.faces, masks, cameras)
    share = len(floater.faces) / len(both.faces)
    assert abs(with_floater - share) < 0.002 and alone < share / 2
