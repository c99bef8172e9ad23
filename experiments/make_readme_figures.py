"""Pictures for the README from a finished synthetic run (the demo by default):

- ``docs/images/demo_mesh.png``: the reconstructed mesh beside the ground-truth mesh, both shaded with
  the same light from a held-out camera;
- ``docs/images/demo_novel_view.png``: a held-out rendered view beside its ground truth.

    python experiments/make_readme_figures.py [outputs/demo/default]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import trimesh
from omegaconf import OmegaConf
from PIL import Image

from sparsecraft.eval.chamfer import CameraViews, rasterize_first_hit
from sparsecraft.scene.synthetic import camera_layout, make_synthetic_scene

ROOT = Path(__file__).resolve().parents[1]
LIGHT = np.array([0.4, -0.5, 0.75]) / np.linalg.norm([0.4, -0.5, 0.75])


def shade_mesh(vertices: np.ndarray, faces: np.ndarray, intrinsics, scene_to_camera, height: int, width: int):
    """Grey Lambertian image (H, W, 3) uint8 of a mesh seen from one camera (two-sided lighting)."""
    view = CameraViews(intrinsics, scene_to_camera, height, width)
    face_index, _ = rasterize_first_hit(vertices, faces, view)
    corners = vertices[faces]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True).clip(1e-12)
    intensity = 0.25 + 0.75 * np.abs(normals @ LIGHT)
    image = np.full((height, width), 1.0)
    hit = face_index >= 0
    image[hit] = intensity[face_index[hit]]
    return (np.repeat(image[..., None], 3, axis=2) * 255).astype(np.uint8)


def side_by_side(*images: np.ndarray) -> Image.Image:
    return Image.fromarray(np.concatenate(images, axis=1))


def main(argv: list[str]) -> int:
    run_dir = Path(argv[0]) if argv else ROOT / "outputs" / "demo" / "default"
    config = OmegaConf.to_container(OmegaConf.load(run_dir / "config.yaml"))
    loader = config["data"]["scene_loader"]
    name = loader.get("name", "primitives")
    out_dir = ROOT / "docs" / "images"
    out_dir.mkdir(parents=True, exist_ok=True)

    view = 15  # a held-out camera of the DTU-like arc
    width, height = 320, 240
    layout = camera_layout(views=[view], width=width, height=height)
    predicted = trimesh.load(run_dir / "mesh" / "mesh_scene.ply", process=False)
    scene = make_synthetic_scene(name, width=64, height=48, views=[view], cache_dir=loader.get("cache_dir"))
    gt = scene.ground_truth
    camera = (layout.intrinsics[0], layout.scene_to_camera[0], height, width)
    reconstructed = shade_mesh(np.asarray(predicted.vertices), np.asarray(predicted.faces), *camera)
    truth = shade_mesh(gt.mesh_vertices.numpy(), gt.mesh_faces.numpy(), *camera)
    side_by_side(reconstructed, truth).save(out_dir / "demo_mesh.png")

    renders = sorted((run_dir / "renders").glob("*_pred.png"))
    if not renders:
        print(f"{run_dir / 'renders'}: no test renders", file=sys.stderr)
        return 2
    chosen = renders[len(renders) // 2]
    prediction = np.asarray(Image.open(chosen).convert("RGB"))
    target = np.asarray(Image.open(str(chosen).replace("_pred", "_gt")).convert("RGB"))
    side_by_side(prediction, target).save(out_dir / "demo_novel_view.png")
    print(f"wrote {out_dir / 'demo_mesh.png'} and {out_dir / 'demo_novel_view.png'} (view {chosen.stem})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
