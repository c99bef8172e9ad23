"""SparseNeuS's cleaning of a DTU mesh (method.md §8.2, with §0.10's fixes): a mesh in the normalised frame
is culled by the training views' object masks, by which faces are actually seen, by component size, then
mapped to DTU millimetres (:func:`clean_dtu_mesh`); :mod:`sparsecraft.eval.dtu` scores the result.

The ray-hit cull uses trimesh's embree intersector (``mesh.ray.intersects_first``) when embree is
installed, and otherwise our own face-index rasteriser (:func:`sparsecraft.eval.chamfer.rasterize_first_hit`),
which answers the same question for one ray per pixel centre. trimesh's pure-numpy intersector is not
an option without rtree, which is not a dependency.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import scipy.ndimage
import scipy.sparse
import scipy.sparse.csgraph
import torch
import trimesh

from sparsecraft.errors import CameraError, EvaluationError
from sparsecraft.eval.chamfer import (
    CameraViews,
    _mesh_arrays,
    _points_array,
    project_to_pixels,
    rasterize_first_hit,
    visible_faces,
)
from sparsecraft.scene.cameras import decompose_projection, image_rays

if TYPE_CHECKING:
    from numpy.typing import ArrayLike


# SparseNeuS cleaning defaults.
MASK_DILATION = 11
MIN_VIEWS = 2  # "more than minimal_vis = 1" views
MIN_COMPONENT_FACES = 500

# --- mesh cleaning ------------------------------------------------------------------------------------


def ellipse_kernel(size: int) -> np.ndarray:
    """OpenCV's ``getStructuringElement(MORPH_ELLIPSE, (size, size))`` as a bool (size, size) array.

    Row i spans columns c - dx .. c + dx with c = size // 2 and dx = round(c * sqrt(1 - (i - c)^2 / c^2)),
    OpenCV's rule (with r = c for a square kernel); the first and last rows keep only the centre.
    """
    if size < 1:
        raise EvaluationError(f"mask dilation size must be >= 1, got {size}")
    centre = size // 2
    kernel = np.zeros((size, size), dtype=bool)
    if centre == 0:
        kernel[:] = True
        return kernel
    for row in range(size):
        dy = row - centre
        if abs(dy) > centre:
            continue
        dx = int(np.floor(centre * np.sqrt((centre * centre - dy * dy) / (centre * centre)) + 0.5))
        kernel[row, max(centre - dx, 0) : min(centre + dx + 1, size)] = True
    return kernel


def binarise_mask(mask: torch.Tensor | ArrayLike) -> np.ndarray:
    """A mask image as bool (H, W): uint8-like values > 128 (the official threshold), floats > 128/255.

    mask: (H, W) or (H, W, C) (channel 0 is used, as the official script reads mask images).
    """
    mask = mask.detach().cpu().numpy() if isinstance(mask, torch.Tensor) else np.asarray(mask)
    if mask.ndim == 3:
        mask = mask[..., 0]
    if mask.ndim != 2:
        raise EvaluationError(f"mask: expected (H, W) or (H, W, C), got shape {mask.shape}")
    if mask.dtype == bool:
        return mask
    if np.issubdtype(mask.dtype, np.integer):
        return mask > 128
    return mask > 128.0 / 255.0


def dilate_masks(masks: Iterable[torch.Tensor | ArrayLike], size: int = MASK_DILATION) -> list[np.ndarray]:
    """Binarised masks dilated with the ``size`` x ``size`` ellipse. masks: (N, H, W[, C]) or a list."""
    kernel = ellipse_kernel(size)
    return [scipy.ndimage.binary_dilation(binarise_mask(mask), structure=kernel) for mask in masks]


def dtu_projections(cameras: Mapping, view_ids: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """P_i = world_mat_i @ scale_mat_i for the views, and scale_mat of the first view.

    cameras: an IDR/NeuS ``cameras.npz`` mapping (e.g. ``np.load(path)``). Returns (N, 3, 4), (4, 4).
    """
    projections = []
    for view in view_ids:
        for key in (f"world_mat_{view}", f"scale_mat_{view}"):
            if key not in cameras:
                raise EvaluationError(f"cameras: key {key} is missing")
        world = np.asarray(cameras[f"world_mat_{view}"], dtype=np.float64)
        scale = np.asarray(cameras[f"scale_mat_{view}"], dtype=np.float64)
        projections.append((world @ scale)[:3, :4])
    if not projections:
        raise EvaluationError("dtu_projections: no view given")
    return np.stack(projections), np.asarray(cameras[f"scale_mat_{view_ids[0]}"], dtype=np.float64)


def _cameras_from_projections(projections: ArrayLike) -> list[tuple[np.ndarray, np.ndarray]]:
    cameras = []
    for index, projection in enumerate(np.asarray(projections, dtype=np.float64)):
        try:
            cameras.append(decompose_projection(projection, name=f"projection {index}"))
        except CameraError as error:
            raise EvaluationError(str(error)) from error
    return cameras


@dataclass(frozen=True)
class MaskedViews:
    """The views that clean a mesh: each one's (dilated) mask and camera, each view of its own size.

    masks: N bool (H_i, W_i); cameras: N (K (3, 3), world_to_camera (4, 4)) from the mesh's frame.
    """

    masks: Sequence[np.ndarray]
    cameras: Sequence[tuple[np.ndarray, np.ndarray]]

    def each(self) -> Iterator[tuple[np.ndarray, CameraViews]]:
        """Every view's mask (H_i, W_i) and its camera, as one :class:`CameraViews` of the mask's size."""
        for mask, (intrinsics, world_to_camera) in zip(self.masks, self.cameras):
            height, width = mask.shape
            yield mask, CameraViews(intrinsics, world_to_camera, height, width)


def vertex_mask_counts(vertices: torch.Tensor | ArrayLike, views: MaskedViews) -> np.ndarray:
    """In how many of ``views`` each vertex (V, 3) projects inside the mask. Returns (V,) int64.

    A vertex counts in a view when it lies in front of the camera and its pixel (floor of the projection,
    pixel centres at +0.5) is inside the image and the mask.
    """
    vertices = _points_array(vertices, "vertices")
    counts = np.zeros(len(vertices), dtype=np.int64)
    for mask, view in views.each():
        height, width = view.height, view.width
        pixels, depth = project_to_pixels(vertices, view.intrinsics, view.scene_to_camera)
        col, row = np.floor(pixels[:, 0]), np.floor(pixels[:, 1])
        in_image = (depth > 0) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
        row_i = row.clip(0, height - 1).astype(np.int64)
        col_i = col.clip(0, width - 1).astype(np.int64)
        counts += in_image & mask[row_i, col_i]
    return counts


def ray_backend(backend: str = "auto") -> str:
    """The ray backend to use: embree when asked for or (auto) installed, else our rasteriser.

    Raises EvaluationError when embree is asked for but absent."""
    if backend not in ("auto", "embree", "raster"):
        raise EvaluationError(f"unknown ray backend {backend!r}; expected auto, embree or raster")
    has_embree = bool(getattr(trimesh.ray, "has_embree", False))
    if backend == "embree" and not has_embree:
        raise EvaluationError("ray backend 'embree' requested but embreex is not installed")
    if backend == "auto":
        return "embree" if has_embree else "raster"
    return backend


def faces_hit_in_masks(
    vertices: torch.Tensor | ArrayLike,
    faces: torch.Tensor | ArrayLike,
    views: MaskedViews,
    backend: str = "auto",
) -> np.ndarray:
    """Faces hit first by at least one ray through a mask pixel centre of any of ``views``.

    vertices: (V, 3); faces: (F, 3). Returns (F,) bool. Rays that hit nothing (-1) are ignored
    explicitly, not by position.
    """
    vertices, faces = _mesh_arrays(vertices, faces)
    hit = np.zeros(len(faces), dtype=bool)
    if len(faces) == 0:
        return hit
    backend = ray_backend(backend)
    mesh = trimesh.Trimesh(vertices, faces, process=False) if backend == "embree" else None
    for mask, view in views.each():
        if backend == "raster":
            face_buffer, _ = rasterize_first_hit(vertices, faces, view)
            first = face_buffer[mask]
        else:
            origins, directions = image_rays(
                torch.as_tensor(view.intrinsics, dtype=torch.float64),
                torch.as_tensor(view.scene_to_camera, dtype=torch.float64),
                view.height,
                view.width,
            )
            first = mesh.ray.intersects_first(origins.numpy()[mask], directions.numpy()[mask])
        first = np.asarray(first, dtype=np.int64)
        hit[first[first >= 0]] = True
    return hit


def faces_seen_in_masks(
    vertices: torch.Tensor | ArrayLike, faces: torch.Tensor | ArrayLike, views: MaskedViews
) -> np.ndarray:
    """Faces seen (centroid unoccluded, :func:`sparsecraft.eval.chamfer.visible_faces`) inside the
    mask of at least one of ``views``. vertices: (V, 3); faces: (F, 3). Returns (F,) bool."""
    vertices, faces = _mesh_arrays(vertices, faces)
    seen = np.zeros(len(faces), dtype=bool)
    for mask, view in views.each():
        seen |= visible_faces(vertices, faces, view, masks=[mask])
    return seen


def face_components(faces: np.ndarray) -> np.ndarray:
    """Connected-component label of every face, faces being connected through shared edges. (F,) int."""
    faces = np.asarray(faces, dtype=np.int64)
    n_faces = len(faces)
    if n_faces == 0:
        return np.zeros(0, dtype=np.int64)
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    edge_face = np.repeat(np.arange(n_faces), 3)
    _, edge_id = np.unique(edges, axis=0, return_inverse=True)
    edge_id = edge_id.reshape(-1)
    order = np.argsort(edge_id, kind="stable")
    sorted_ids, sorted_faces = edge_id[order], edge_face[order]
    # Consecutive faces on the same edge are linked; a chain suffices for connectivity.
    same = sorted_ids[1:] == sorted_ids[:-1]
    a, b = sorted_faces[:-1][same], sorted_faces[1:][same]
    graph = scipy.sparse.coo_matrix((np.ones(len(a)), (a, b)), shape=(n_faces, n_faces))
    _, labels = scipy.sparse.csgraph.connected_components(graph, directed=False)
    return labels


def large_component_faces(faces: np.ndarray, min_faces: int = MIN_COMPONENT_FACES) -> np.ndarray:
    """(F,) bool: faces in edge-connected components with at least ``min_faces`` faces."""
    labels = face_components(faces)
    if len(labels) == 0:
        return np.zeros(0, dtype=bool)
    return np.bincount(labels)[labels] >= min_faces


def largest_piece_outside_hull(
    vertices: torch.Tensor | ArrayLike,
    faces: torch.Tensor | ArrayLike,
    masks: Sequence[np.ndarray],
    cameras: Sequence[tuple[np.ndarray, np.ndarray]],
    dilation: int = MASK_DILATION,
) -> float:
    """Share of the mesh's faces in its largest edge-connected piece outside the views' visual hull
    (:func:`sparsecraft.scene.visual_hull.in_visual_hull` of the face centroids, masks dilated with the
    ``dilation`` ellipse). vertices: (V, 3); faces: (F, 3); masks: N (H, W); cameras: N (K,
    world_to_camera). Returns a fraction in [0, 1] (0 for an empty mesh)."""
    from sparsecraft.scene.visual_hull import in_visual_hull

    vertices, faces = _mesh_arrays(vertices, faces)
    if len(faces) == 0:
        return 0.0
    centroids = torch.from_numpy(vertices[faces].mean(axis=1))
    inside = in_visual_hull(
        centroids,
        torch.from_numpy(np.stack(dilate_masks(masks, dilation))),
        torch.as_tensor(np.stack([k for k, _ in cameras])),
        torch.as_tensor(np.stack([w2c for _, w2c in cameras])),
    ).numpy()
    outside = faces[~inside]
    if len(outside) == 0:
        return 0.0
    return float(np.bincount(face_components(outside)).max() / len(faces))


def compact_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop unreferenced vertices and renumber faces. Returns (V', 3), (F, 3)."""
    used, inverse = np.unique(faces.reshape(-1), return_inverse=True)
    return vertices[used], inverse.reshape(-1, 3).astype(np.int64)


@dataclass
class CleanedMesh:
    """Result of :func:`clean_dtu_mesh`.

    vertices: (V, 3) in DTU millimetres (scale_mat applied); faces: (F, 3); face_index: (F,) index of every
    kept face in the input mesh; raw_face_index: faces kept before the component filter (the official
    ``final_mesh_raw``); stats: face counts after each stage.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_index: np.ndarray
    raw_face_index: np.ndarray
    stats: dict = field(default_factory=dict)


def clean_dtu_mesh(
    vertices: torch.Tensor | ArrayLike,
    faces: torch.Tensor | ArrayLike,
    masks: Iterable[torch.Tensor | ArrayLike],
    projections: ArrayLike,
    scale_mat: ArrayLike,
    dilation: int = MASK_DILATION,
    min_views: int = MIN_VIEWS,
    min_component_faces: int = MIN_COMPONENT_FACES,
    backend: str = "auto",
    face_test: str = "faces",
) -> CleanedMesh:
    """SparseNeuS' DTU mesh cleaning.

    vertices: (V, 3) in the normalised frame; faces: (F, 3); masks: (N, H, W) or N arrays (each view's
    own size; uint8 > 128, float > 128/255, or bool) of the training views; projections: (N, 3, 4) with
    P_i = world_mat_i @ scale_mat_i; scale_mat: (4, 4) mapping the normalised frame to DTU millimetres.

    1. vertex cull: a vertex survives when it projects inside the dilated mask in >= ``min_views`` views;
       a face when all three vertices survive;
    2. visibility cull: of those faces, keep the ones some view sees inside its dilated mask. With
       ``face_test="faces"`` (default) each face's centroid is tested (:func:`faces_seen_in_masks`);
       ``"pixels"`` is the official cull, the faces hit first by the ray through some dilated-mask pixel
       centre (``backend``: embree or our rasteriser), which at 400x300 drops most faces of a 512^3
       mesh, seen or not, and so the completeness of the cleaned mesh;
    3. component filter: drop edge-connected components of fewer than ``min_component_faces`` faces;
    4. map to millimetres with ``scale_mat``.
    """
    vertices, faces = _mesh_arrays(vertices, faces)
    masks = list(masks)
    projections = np.asarray(projections, dtype=np.float64)
    if (
        projections.ndim != 3
        or projections.shape[1:] not in ((3, 4), (4, 4))
        or len(projections) != len(masks)
    ):
        raise EvaluationError(
            f"clean_dtu_mesh: {len(masks)} masks need as many (3, 4) projections, got {projections.shape}"
        )
    scale_mat = np.asarray(scale_mat, dtype=np.float64)
    if scale_mat.shape != (4, 4):
        raise EvaluationError(f"clean_dtu_mesh: scale_mat must be (4, 4), got {scale_mat.shape}")
    views = MaskedViews(dilate_masks(masks, dilation), _cameras_from_projections(projections))

    vertex_kept = vertex_mask_counts(vertices, views) >= min_views
    after_vertex_cull = np.nonzero(vertex_kept[faces].all(axis=1))[0]
    # The visibility cull sees only the surviving faces, as in the official two-step script.
    if face_test == "faces":
        hit = faces_seen_in_masks(vertices, faces[after_vertex_cull], views)
    elif face_test == "pixels":
        hit = faces_hit_in_masks(vertices, faces[after_vertex_cull], views, backend)
    else:
        raise EvaluationError(f"clean_dtu_mesh: face_test must be 'faces' or 'pixels', got {face_test!r}")
    raw_face_index = after_vertex_cull[hit]
    large = large_component_faces(faces[raw_face_index], min_component_faces)
    face_index = raw_face_index[large]

    if len(face_index):
        kept_vertices, kept_faces = compact_mesh(vertices, faces[face_index])
    else:
        kept_vertices, kept_faces = np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    millimetres = kept_vertices @ scale_mat[:3, :3].T + scale_mat[:3, 3]
    stats = {
        "faces_in": len(faces),
        "faces_after_vertex_cull": len(after_vertex_cull),
        "faces_after_ray_cull": len(raw_face_index),
        "faces_out": len(face_index),
    }
    return CleanedMesh(millimetres, kept_faces, face_index, raw_face_index, stats)
