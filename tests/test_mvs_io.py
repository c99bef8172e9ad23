"""MVS cue I/O and the dispatcher: PLY files, world/scene frames, the cache, the typed errors, the file and
COLMAP backends. Scenes are analytic (a textured sphere rendered in closed form), so they are fast and
their geometry is exact."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from tests.shared_data import DTU_SCAN24

from analytic_scenes import arc_eyes, render_analytic_scene
from sparsecraft.errors import ConfigError, MVSError
from sparsecraft.mvs import (
    ColmapDenseConfig,
    ColmapSparseConfig,
    FileConfig,
    MVSCues,
    PlaneSweepConfig,
    extract_cues,
    make_config,
    read_ply,
    write_ply,
)
from sparsecraft.scene.cameras import similarity_matrix

SPHERE_RADIUS = 0.6


def sphere_albedo(points: torch.Tensor, frequency: float = 14.0, contrast: float = 1.5) -> torch.Tensor:
    """A blobby, colourful texture (P, 3) in [0.05, 0.95] of points (P, 3); high frequencies and contrast
    make it rich in SIFT features."""
    g = torch.Generator().manual_seed(3)
    freqs = torch.randn(3, 12, 3, generator=g, dtype=torch.float64) * frequency
    phases = torch.rand(3, 12, generator=g, dtype=torch.float64) * 6.283
    waves = torch.sin(torch.einsum("pj,ckj->cpk", points.to(torch.float64), freqs) + phases[:, None]).sum(-1)
    return (0.5 + 0.45 * torch.tanh(contrast * waves / math.sqrt(12))).T


def rotation_z(degrees: float) -> torch.Tensor:
    a = math.radians(degrees)
    return torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])


def sphere_scene(size=(96, 72), azimuths=(-10.0, 0.0, 10.0), eyes=None, name="sphere", texture=(14.0, 1.5)):
    """Cameras at distance 2.5 around a textured sphere of radius 0.6 (unshaded: image = albedo, background
    black). The world frame is a similarity of the scene frame (scale 50, rotated, shifted)."""

    def shade(origin, directions):
        along = directions @ origin
        disc = along**2 - origin @ origin + SPHERE_RADIUS**2
        t = -along - disc.clamp_min(0).sqrt()
        points = origin + t[:, None] * directions
        return torch.where((disc > 0)[:, None], sphere_albedo(points, *texture), 0.0)

    eyes = arc_eyes(azimuths, height=-0.4) if eyes is None else eyes
    scene_to_world = similarity_matrix(50.0, rotation=rotation_z(30.0), translation=[10.0, -5.0, 200.0])
    return render_analytic_scene(eyes, size, 1.2, shade, scene_to_world, name)


def radial_error_deg(points: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    return torch.rad2deg(torch.arccos((F.normalize(points, dim=-1) * normals).sum(-1).clamp(-1, 1)))


# ------------------------------------------------------------------------------------------------ PLY
def test_ply_round_trip(tmp_path):
    g = torch.Generator().manual_seed(0)
    points = torch.randn(500, 3, generator=g) * 100
    normals = F.normalize(torch.randn(500, 3, generator=g), dim=-1)
    colours = torch.rand(500, 3, generator=g)
    path = write_ply(tmp_path / "sub" / "cloud.ply", points, normals, colours)
    header = path.read_bytes()[:400].decode("ascii", errors="replace")
    assert "format binary_little_endian 1.0" in header and "property uchar red" in header
    cloud = read_ply(path)
    assert np.allclose(cloud.points, points.numpy(), rtol=1e-6)
    assert np.allclose(cloud.normals, normals.numpy(), atol=1e-6)
    assert np.abs(cloud.colours - colours.numpy()).max() <= 0.5 / 255 + 1e-9
    assert not list(path.parent.glob("*.tmp"))  # the atomic write left no temporary file


def test_read_ascii_ply_with_doubles_and_a_face_element(tmp_path):
    path = tmp_path / "ascii.ply"
    path.write_text(
        "ply\nformat ascii 1.0\ncomment test\nelement vertex 2\nproperty double x\nproperty double y\n"
        "property double z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
        "1.5 -2 3 255 0 51\n0 0 1e-3 0 255 0\n3 0 1 1\n"
    )
    cloud = read_ply(path)
    assert np.allclose(cloud.points, [[1.5, -2.0, 3.0], [0.0, 0.0, 1e-3]])
    assert cloud.normals is None
    assert np.allclose(cloud.colours, [[1.0, 0.0, 0.2], [0.0, 1.0, 0.0]])


def test_ply_reader_names_the_bad_file(tmp_path):
    with pytest.raises(MVSError, match="missing.ply"):
        read_ply(tmp_path / "missing.ply")
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"not a ply at all")
    with pytest.raises(MVSError, match="bad.ply"):
        read_ply(bad)


def test_cues_world_frame_round_trip(tmp_path):
    scene = sphere_scene()
    g = torch.Generator().manual_seed(1)
    normals = F.normalize(torch.randn(200, 3, generator=g), dim=-1)
    cues = MVSCues(points=normals * SPHERE_RADIUS, normals=normals, colours=torch.rand(200, 3, generator=g))
    world = cues.to_world(scene)
    assert world.frame == "world"
    assert torch.allclose(world.points.double(), scene.to_world(cues.points.double()), atol=1e-3)
    rotation = rotation_z(30.0)
    assert torch.allclose(world.normals, normals @ rotation.T, atol=1e-5)
    # World-frame distances are the scene's times the similarity's scale.
    world_spread = (world.points - world.points[0]).norm(dim=-1)
    assert torch.allclose(world_spread, 50.0 * (cues.points - cues.points[0]).norm(dim=-1), atol=1e-3)
    path = cues.save_ply(tmp_path / "cues.ply", scene)
    cloud = read_ply(path)
    back = MVSCues(
        points=torch.from_numpy(cloud.points).float(), normals=torch.from_numpy(cloud.normals).float(),
        colours=torch.from_numpy(cloud.colours).float(), frame="world",
    ).to_scene(scene)  # fmt: skip
    assert torch.allclose(back.points, cues.points, atol=1e-4)
    assert torch.allclose(back.normals, cues.normals, atol=1e-5)


# --------------------------------------------------------------------------------------------- config
def test_make_config_from_mappings_and_names():
    cfg = make_config({"_target_": "ignored", "backend": "planesweep", "window": 9})
    assert isinstance(cfg, PlaneSweepConfig) and cfg.window == 9
    assert isinstance(make_config("colmap_sparse"), ColmapSparseConfig)
    assert make_config(None).backend == "patchmatch"  # the default where COLMAP has no CUDA
    with pytest.raises(ConfigError, match="windw"):
        make_config({"backend": "planesweep", "windw": 9})
    with pytest.raises(ConfigError, match="nosuch"):
        make_config("nosuch")


# ------------------------------------------------------------------------------------ errors and cache
def test_fewer_than_two_views_raise():
    scene = sphere_scene()
    with pytest.raises(MVSError, match="at least 2 training views.*mvs=none"):
        extract_cues(scene, [1], PlaneSweepConfig())


def test_degenerate_baseline_raises():
    centre = torch.tensor([0.0, -0.4, -2.5], dtype=torch.float64)
    scene = sphere_scene(eyes=centre.expand(3, 3).clone())
    # Same centre, different viewing directions: rotate two of the cameras about their centre.
    for view, angle in ((1, 5.0), (2, -5.0)):
        spin = torch.eye(4, dtype=torch.float64)
        spin[:3, :3] = rotation_z(angle).double()
        scene.world_to_camera[view] = spin @ scene.world_to_camera[view]
        assert torch.allclose(scene.camera_centres_scene[view], centre, atol=1e-6)
    with pytest.raises(MVSError, match="degenerate baseline"):
        extract_cues(scene, None, PlaneSweepConfig())


def test_cache_hits_on_the_second_call(tmp_path):
    scene = sphere_scene()
    cfg = PlaneSweepConfig(cache_dir=str(tmp_path), min_points=50, num_threads=1)
    first = extract_cues(scene, [0, 1, 2], cfg)
    assert not first.from_cache and len(first) >= 50
    entries = list(tmp_path.glob("planesweep-sphere-3v-*.npz"))
    assert len(entries) == 1
    second = extract_cues(scene, [0, 1, 2], cfg)
    assert second.from_cache
    assert torch.equal(first.points, second.points) and torch.equal(first.normals, second.normals)
    assert torch.equal(first.colours, second.colours) and second.view_ids == [0, 1, 2]
    # Another parameter, another view set or other pixels make another entry.
    assert not extract_cues(scene, [0, 1, 2], PlaneSweepConfig(**{**cfg.__dict__, "min_ncc": 0.6})).from_cache
    assert not extract_cues(scene, [0, 1], cfg).from_cache
    # min_points is checked on cache hits too, and it names the count and the backend.
    with pytest.raises(MVSError, match=rf"planesweep: only {len(first)} points"):
        extract_cues(scene, [0, 1, 2], PlaneSweepConfig(**{**cfg.__dict__, "min_points": 10**7}))
    # A damaged entry is ignored and rewritten.
    entries[0].write_bytes(b"garbage")
    third = extract_cues(scene, [0, 1, 2], cfg)
    assert not third.from_cache and torch.equal(third.points, first.points)
    assert extract_cues(scene, [0, 1, 2], cfg).from_cache


def test_planesweep_on_the_sphere_is_accurate():
    scene = sphere_scene(size=(160, 120))
    cues = extract_cues(scene, None, PlaneSweepConfig(min_points=1000, num_threads=1))
    distance = (cues.points.norm(dim=-1) - SPHERE_RADIUS).abs()
    assert distance.median() < 0.004
    assert radial_error_deg(cues.points, cues.normals).median() < 10.0
    assert (cues.colours - sphere_albedo(cues.points.double()).float()).abs().mean() < 0.05


# ----------------------------------------------------------------------------------------- file backend
def write_sphere_ply(path, scene, count=4000, normals=True, colours=True, nan_rows=0):
    g = torch.Generator().manual_seed(2)
    directions = F.normalize(torch.randn(count, 3, generator=g, dtype=torch.float64), dim=-1)
    # Only the hemisphere facing the cameras (at negative z), as a real MVS cloud would be.
    directions[:, 2] = -directions[:, 2].abs()
    points = directions * SPHERE_RADIUS
    world_points = scene.to_world(points)
    world_normals = directions @ rotation_z(30.0).double().T
    if nan_rows:
        world_points[:nan_rows] = float("nan")
    albedo = sphere_albedo(points)
    if normals and colours:
        write_ply(path, world_points, world_normals, albedo)
        return points
    # Write a PLY with only some of the properties.
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    columns = [world_points]
    if normals:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
        columns.append(world_normals)
    if colours:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        columns.append((albedo * 255).round())
    data = np.empty(count, dtype=np.dtype(fields))
    values = torch.cat(columns, dim=1).numpy()
    for i, (key, _) in enumerate(fields):
        data[key] = values[:, i]
    types = {"<f4": "float", "u1": "uchar"}
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {count}\n"
    header += "".join(f"property {types[t]} {k}\n" for k, t in fields) + "end_header\n"
    path.write_bytes(header.encode() + data.tobytes())
    return points


def test_file_backend_maps_a_world_cloud_into_the_scene(tmp_path):
    scene = sphere_scene()
    points = write_sphere_ply(tmp_path / "full.ply", scene)
    cues = extract_cues(scene, None, FileConfig(path=str(tmp_path / "full.ply")))
    assert torch.allclose(cues.points.double(), points, atol=1e-4)
    assert radial_error_deg(cues.points, cues.normals).max() < 0.1  # float32 arccos resolution
    assert torch.allclose(cues.colours.double(), sphere_albedo(points), atol=0.5 / 255 + 1e-6)


def test_file_backend_estimates_missing_normals_and_colours(tmp_path):
    scene = sphere_scene()
    points = write_sphere_ply(tmp_path / "bare.ply", scene, normals=False, colours=False)
    cues = extract_cues(scene, None, FileConfig(path=str(tmp_path / "bare.ply")))
    assert cues.info["normals_estimated"] == len(points) and cues.info["colours_sampled"]
    # PCA normals of a sphere are radial, and the cameras (outside) orient them outward.
    assert radial_error_deg(cues.points, cues.normals).median() < 5.0
    # Colours sampled from the unshaded images match the albedo (away from the silhouettes).
    facing = F.normalize(cues.points, dim=-1)[:, 2] < -0.5
    error = (cues.colours - sphere_albedo(cues.points.double()).float()).abs().mean(-1)
    assert error[facing].median() < 0.03


def test_file_backend_errors_name_the_file(tmp_path):
    scene = sphere_scene()
    empty = tmp_path / "empty.ply"
    write_ply(empty, torch.zeros(0, 3), torch.zeros(0, 3), torch.zeros(0, 3))
    with pytest.raises(MVSError, match="empty.ply.*no points"):
        extract_cues(scene, None, FileConfig(path=str(empty)))
    all_nan = tmp_path / "nan.ply"
    write_sphere_ply(all_nan, scene, count=50, nan_rows=50)
    with pytest.raises(MVSError, match="nan.ply.*all 50 points are NaN"):
        extract_cues(scene, None, FileConfig(path=str(all_nan)))
    some_nan = tmp_path / "some_nan.ply"
    write_sphere_ply(some_nan, scene, count=500, nan_rows=7)
    cues = extract_cues(scene, None, FileConfig(path=str(some_nan)))
    assert len(cues) == 493 and cues.info["dropped_nan_in_file"] == 7
    with pytest.raises(ConfigError, match="mvs.path"):
        extract_cues(scene, None, FileConfig())


def test_points_outside_the_unit_sphere_are_dropped(tmp_path):
    scene = sphere_scene()
    far = torch.tensor([[0.0, 0.0, 1.5], [2.0, 0.0, 0.0]], dtype=torch.float64)
    inside = torch.tensor([[0.0, 0.0, -0.6]], dtype=torch.float64)
    both = torch.cat([far, inside])
    write_ply(tmp_path / "mix.ply", scene.to_world(both), torch.tensor([[0.0, 0.0, -1.0]]).expand(3, 3),
              torch.full((3, 3), 0.5))  # fmt: skip
    cues = extract_cues(scene, None, FileConfig(path=str(tmp_path / "mix.ply"), min_points=1))
    assert len(cues) == 1 and cues.info["dropped_outside_sphere"] == 2


# ---------------------------------------------------------------------------------------------- COLMAP
def test_colmap_dense_without_cuda_suggests_patchmatch():
    import pycolmap

    if pycolmap.has_cuda:
        pytest.skip("this pycolmap has CUDA: colmap_dense can run here")
    with pytest.raises(MVSError, match="patchmatch"):
        extract_cues(sphere_scene(), None, ColmapDenseConfig())


def test_colmap_sparse_triangulates_the_sphere():
    texture = (50.0, 3.0)  # fine, contrasted blobs: SIFT finds hundreds of features per view
    scene = sphere_scene(size=(400, 300), azimuths=(-12.0, 0.0, 12.0), texture=texture)
    cues = extract_cues(scene, None, ColmapSparseConfig(min_points=50, num_threads=2))
    distance = (cues.points.norm(dim=-1) - SPHERE_RADIUS).abs()
    normal_error = radial_error_deg(cues.points, cues.normals)
    colour_error = (cues.colours - sphere_albedo(cues.points.double(), *texture).float()).abs().mean()
    print(
        f"\ncolmap_sparse sphere 3 views 400x300: {len(cues)} points, distance median "
        f"{distance.median():.5f} p90 {distance.quantile(0.9):.5f}, normal error median "
        f"{normal_error.median():.1f} deg, colour L1 {colour_error:.4f}, {cues.info}"
    )
    assert len(cues) >= 100
    assert distance.median() < 0.005 and distance.quantile(0.9) < 0.02
    assert normal_error.median() < 20.0
    assert colour_error < 0.08


@pytest.fixture(scope="module")
def primitives_scene(tmp_path_factory):
    from sparsecraft.scene.synthetic import make_synthetic_scene

    # The same cache folder as test_mvs_planesweep.py: one render per pytest session.
    cache = tmp_path_factory.getbasetemp() / "synthetic-cache"
    return make_synthetic_scene("primitives", views=[23, 24, 33], width=400, height=300, cache_dir=cache)


def test_colmap_sparse_on_the_synthetic_scene(primitives_scene):
    cues = extract_cues(primitives_scene, None, ColmapSparseConfig(min_points=50, num_threads=2))
    distance = primitives_scene.ground_truth.sdf(cues.points.double()).abs()
    print(
        f"\ncolmap_sparse primitives 3 views 400x300: {len(cues)} points, |sdf| median "
        f"{distance.median():.5f} p90 {distance.quantile(0.9):.5f}, {cues.info}"
    )
    assert distance.median() <= 0.015 and distance.quantile(0.9) <= 0.05


# ------------------------------------------------------------------------------------ command lines
@pytest.mark.skipif(
    not DTU_SCAN24.is_dir(), reason="DTU scan24 not present (../shared/data beside the repository)"
)
def test_mvs_command_writes_a_world_frame_ply(tmp_path):
    from sparsecraft.mvs.__main__ import main
    from sparsecraft.scene.dtu import load_dtu

    scene = load_dtu(DTU_SCAN24)
    g = torch.Generator().manual_seed(4)
    points = F.normalize(torch.randn(300, 3, generator=g, dtype=torch.float64), dim=-1) * 0.5
    source = write_ply(tmp_path / "in.ply", scene.to_world(points), torch.zeros(300, 3), torch.rand(300, 3))
    status = main([f"data=dtu:{DTU_SCAN24}", "views=dtu_recon_set0", "mvs=file",
                   f"mvs.path={source}", "mvs.min_points=10", f"out={tmp_path / 'out'}"])  # fmt: skip
    assert status == 0
    written = read_ply(tmp_path / "out" / "file_3v.ply")
    assert np.allclose(written.points, scene.to_world(points).numpy(), atol=1e-2)  # world units (mm)
    summary = json.loads((tmp_path / "out" / "file_3v.json").read_text())
    assert summary["view_ids"] == [23, 24, 33] and summary["num_points"] == 300
    assert main([f"data=dtu:{DTU_SCAN24}", "colour=1"]) == 2


@pytest.mark.slow
def test_prepare_recovers_the_poses_of_rendered_views_up_to_a_similarity(tmp_path):
    """Ten neighbouring views of the built-in scene, as photos without cameras: SfM registers all of
    them, and after the similarity that best maps the centres, centres, rotations and focal agree."""
    from PIL import Image

    from sparsecraft.prepare import main
    from sparsecraft.scene.cameras import camera_centres
    from sparsecraft.scene.colmap import load_colmap
    from sparsecraft.scene.synthetic import make_synthetic_scene

    truth = make_synthetic_scene(
        width=320, height=240, views=list(range(22, 32)), cache_dir=tmp_path / "cache"
    )
    photos = tmp_path / "photos"
    photos.mkdir()
    for name, image in zip(truth.names, truth.images):
        Image.fromarray((image.numpy() * 255).round().astype(np.uint8)).save(photos / name)
    assert main([f"images={photos}", f"out={tmp_path / 'scene'}"]) == 0
    assert (tmp_path / "scene" / "sparse" / "0").is_dir()
    assert len(list((tmp_path / "scene" / "images").iterdir())) == 10
    recovered = load_colmap(tmp_path / "scene")
    assert recovered.names == truth.names
    # SfM fixes no gauge: compare after the least-squares similarity of the camera centres.
    estimated = camera_centres(recovered.world_to_camera)
    expected = camera_centres(truth.world_to_camera)
    aligned, rotation = align_similarity(estimated, expected)
    spread = (expected - expected.mean(0)).norm(dim=-1).mean()
    assert (aligned - expected).norm(dim=-1).max() < 0.02 * spread
    in_truth_frame = recovered.world_to_camera[:, :3, :3] @ rotation.T
    relative = truth.world_to_camera[:, :3, :3] @ in_truth_frame.transpose(1, 2)
    cosines = ((relative.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)
    assert torch.rad2deg(torch.arccos(cosines)).max() < 1.5
    focal_ratio = recovered.intrinsics[:, 0, 0] / truth.intrinsics[:, 0, 0]
    assert (focal_ratio - 1).abs().max() < 0.03
    assert main([f"images={tmp_path / 'nothing'}", f"out={tmp_path / 'x'}"]) == 2


def align_similarity(source: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """source (N, 3) mapped by the least-squares similarity onto target (N, 3) (Umeyama's closed form),
    and the similarity's rotation (3, 3)."""
    mu_s, mu_t = source.mean(0), target.mean(0)
    a, b = source - mu_s, target - mu_t
    u, sigma, vt = torch.linalg.svd(b.T @ a / len(a))
    sign = torch.ones(3, dtype=source.dtype)
    sign[2] = torch.sign(torch.linalg.det(u @ vt))
    rotation = u @ torch.diag(sign) @ vt
    scale = (sigma * sign).sum() / a.pow(2).sum(-1).mean()
    return (scale * a @ rotation.T) + mu_t, rotation


# ---------------------------------------------------------------------------------------------- file modes
@pytest.mark.parametrize("umask", [0o022, 0o027, 0o077])
def test_written_files_follow_the_umask(tmp_path, umask):
    """The atomic writer's temporary file is owner-only (mkstemp); what it leaves must have the mode a
    plain open() gives, 0666 less the umask, so results on a shared disk stay readable to the group."""
    import os

    from sparsecraft.mvs.cues import MVSCues, save_cached
    from sparsecraft.scene.io import atomic_write_text

    points = torch.rand(4, 3)
    normals = F.normalize(torch.rand(4, 3), dim=-1)
    previous = os.umask(umask)
    try:
        paths = [
            atomic_write_text(tmp_path / "metrics.json", "{}"),
            write_ply(tmp_path / "cues.ply", points, normals, torch.rand(4, 3)),
        ]
        save_cached(tmp_path / "cache" / "entry.npz", {"k": 1}, MVSCues(points, normals, torch.rand(4, 3)))
        paths.append(tmp_path / "cache" / "entry.npz")
    finally:
        os.umask(previous)
    for path in paths:
        assert os.stat(path).st_mode & 0o777 == 0o666 & ~umask, path


def test_the_commands_end_bad_input_with_one_line_naming_themselves(capsys):
    # Every command's error line says which command it is, as the run's "sparsecraft: error:" does.
    from sparsecraft.mvs.__main__ import main as mvs_main
    from sparsecraft.prepare import main as prepare_main

    assert prepare_main(["images=photos"]) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("sparsecraft.prepare: error: missing out=DIR"), line
    assert mvs_main(["colour=1"]) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("sparsecraft.mvs: error: "), line
