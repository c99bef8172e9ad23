"""Built-in synthetic scenes with exact ground truth, the package's demo and the basis of end-to-end tests:
an analytic SDF scene (``model``, ``scenes``) seen by 49 DTU-like cameras (``layout``), rendered by sphere
tracing (``tracer``, ``grid``), with a marching-cubes ground-truth mesh (``mesh``) and an on-disk cache
(``cache``). This module assembles them into a Scene; the entry point is :func:`make_synthetic_scene`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from sparsecraft.scene.scene import GroundTruth, Scene
from sparsecraft.scene.synthetic.cache import CODE_VERSION, _digest, _load_cache_npz, _save_npz
from sparsecraft.scene.synthetic.grid import DistanceGrid, grid_nodes
from sparsecraft.scene.synthetic.layout import (
    CAMERA_DISTANCE,
    FOCAL_OVER_WIDTH,
    LAYOUT_ROW_AZIMUTH_HALF_SPAN_DEG,
    LAYOUT_ROW_COUNTS,
    LAYOUT_ROW_ELEVATIONS_DEG,
    NUM_LAYOUT_VIEWS,
    WORLD_ROTATION,
    WORLD_SCALE,
    WORLD_TRANSLATION,
    WORLD_UP,
    CameraLayout,
    camera_layout,
    layout_camera_centres,
    scene_to_world_transform,
    spread_view_ids,
    world_extrinsics,
)
from sparsecraft.scene.synthetic.mesh import exact_sdf_mesh, ground_truth_mesh
from sparsecraft.scene.synthetic.model import DISTANCE_GRID_SPACING, Lighting, Part, SyntheticModel, Texture
from sparsecraft.scene.synthetic.scenes import (
    GROUND_TOP,
    KNOT_TUBE_RADIUS,
    scene_bounding_radius,
    synthetic_model,
    synthetic_scene_names,
)
from sparsecraft.scene.synthetic.tracer import (
    _render_views,
    background,
    ray_box,
    render_view,
    render_views,
    sdf_normals,
    shade,
    sphere_trace,
)

# Every public name of the former single module, so that imports from sparsecraft.scene.synthetic keep
# working.
__all__ = [
    "CAMERA_DISTANCE",
    "CODE_VERSION",
    "DISTANCE_GRID_SPACING",
    "FOCAL_OVER_WIDTH",
    "GROUND_TOP",
    "KNOT_TUBE_RADIUS",
    "LAYOUT_ROW_AZIMUTH_HALF_SPAN_DEG",
    "LAYOUT_ROW_COUNTS",
    "LAYOUT_ROW_ELEVATIONS_DEG",
    "NUM_LAYOUT_VIEWS",
    "WORLD_ROTATION",
    "WORLD_SCALE",
    "WORLD_TRANSLATION",
    "WORLD_UP",
    "CameraLayout",
    "DistanceGrid",
    "Lighting",
    "Part",
    "SyntheticModel",
    "Texture",
    "background",
    "camera_layout",
    "exact_sdf_mesh",
    "grid_nodes",
    "ground_truth_mesh",
    "layout_camera_centres",
    "make_synthetic_scene",
    "ray_box",
    "render_view",
    "render_views",
    "scene_bounding_radius",
    "scene_to_world_transform",
    "sdf_normals",
    "shade",
    "sphere_trace",
    "spread_view_ids",
    "synthetic_model",
    "synthetic_scene_names",
    "world_extrinsics",
]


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
