"""SceneDataModule: loads a scene, splits train / test views, owns the training ray sampler, the MVS
cues and the Taylor pair pool. Training batches are step tokens; rays are drawn on the training device by
the sampler, so no worker processes or host-to-device copies of images happen per step."""

from __future__ import annotations

import dataclasses
import inspect
import logging
from collections.abc import Callable, Iterator
from pathlib import Path

import lightning as L
import torch
from torch.utils.data import DataLoader, Dataset, IterableDataset

from sparsecraft import progress
from sparsecraft.data.rays import TrainRaySampler, on_background
from sparsecraft.errors import ConfigError
from sparsecraft.scene.scene import Scene
from sparsecraft.scene.splits import evenly_spread, resolve_views, test_views

log = logging.getLogger(__name__)


class _StepTokens(IterableDataset):
    """An endless stream of zeros: one token per optimisation step (max_steps ends training)."""

    def __iter__(self) -> Iterator[torch.Tensor]:
        while True:
            yield torch.zeros(1, dtype=torch.long)


class _ViewIndices(Dataset):
    def __init__(self, count: int) -> None:
        self.count = count

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, index: int) -> torch.Tensor:
        return torch.tensor([index])


def resolve_scene_root(root: str | None, dataset_root: str | None, scan: int | None) -> str | None:
    """The scene folder: ``root`` when given, else ``<dataset_root>/scan<scan>`` (the layout of DTU and of
    SparseCraft's released data, so that a sweep over ``data.scan`` needs no per-scan paths)."""
    if root is not None:
        return str(root)
    if dataset_root is None:
        return None  # a scene that needs no folder (synthetic); a scan number alone is only a label
    if scan is None:
        raise ConfigError("data.dataset_root is set but data.scan is not: give data.scan=N (or data.root)")
    return str(Path(dataset_root) / f"scan{int(scan)}")


class SceneDataModule(L.LightningDataModule):
    """
    scene_loader: callable returning a Scene; called as ``scene_loader(root)`` when ``root`` is given
        (a dataset folder), else ``scene_loader()`` (built-in synthetic scenes).
    views: training views, explicit indices or a named split (see ``scene.splits``).
    test_view_spec: held-out views; None = all views the split does not exclude.
    max_val_views: how many test views the periodic validation renders.
    max_test_views: at most this many held-out views (evenly spread over them) are tested; None = all.
    downscale: image resampling factor (intrinsics follow).
    cues: an MVS cue configuration (see ``sparsecraft.mvs``) or None for no MVS regularisation.
    """

    def __init__(
        self,
        scene_loader: Callable[..., Scene],
        root: str | None = None,
        views: object = "dtu_recon_set0",
        test_view_spec: object = None,
        max_val_views: int = 1,
        max_test_views: int | None = None,
        downscale: float = 1.0,
        use_masks: bool = False,
        mask_background: float = 0.0,
        cues: object = None,
        queries_per_point: int | None = None,
        radius: float = 1.0,
        cue_output_dir: str | None = None,
        lpips_weights: str | None = None,
        seed: int = 0,
        dataset_root: str | None = None,
        scan: int | None = None,
        test_scene_loader: Callable[..., Scene] | None = None,
    ) -> None:
        super().__init__()
        self.scene_loader = scene_loader
        self.test_scene_loader = test_scene_loader
        self.root = resolve_scene_root(root, dataset_root, scan)
        self.scan = scan
        self.views = views
        self.test_view_spec = test_view_spec
        self.max_val_views = max_val_views
        self.max_test_views = max_test_views
        self.downscale = downscale
        self.use_masks = use_masks
        self.mask_background = mask_background
        self.cues_config = cues
        self.queries_per_point = queries_per_point
        self.radius = radius
        self.cue_output_dir = cue_output_dir
        self.lpips_weights = lpips_weights
        self.seed = seed
        self.full_scene: Scene | None = None
        self.train_scene: Scene | None = None
        self.test_scene: Scene | None = None
        self.ray_sampler: TrainRaySampler | None = None
        self.cues = None
        self.taylor_pool = None
        self.lpips_model = None
        self.lpips_unavailable: str | None = None

    def load_scene(self) -> Scene:
        if self.root is not None:
            return self.scene_loader(str(Path(self.root).expanduser()))
        # Asked of the loader's signature, so that a TypeError raised inside a loader stays what it is.
        root_parameter = inspect.signature(self.scene_loader).parameters.get("root")
        if root_parameter is not None and root_parameter.default is inspect.Parameter.empty:
            raise ConfigError(
                "data.root is not set: give data.root=DIR, or data.dataset_root=DIR with data.scan=N"
            )
        return self.scene_loader()

    def load_test_split(self, train_scene: Scene) -> Scene:
        """Test views from their own files (e.g. Blender's ``transforms_test.json``), put in the training
        scene's frame: cameras are stored in the world frame, so sharing ``scene_to_world`` is enough."""
        loaded = self.test_scene_loader(str(Path(self.root).expanduser()))
        loaded = dataclasses.replace(loaded, scene_to_world=train_scene.scene_to_world.clone())
        chosen = list(range(loaded.num_views))
        if self.max_test_views is not None and len(chosen) > self.max_test_views:
            chosen = evenly_spread(self.max_test_views, len(chosen))
        return loaded.select(chosen).downscale(self.downscale)

    def setup(self, stage: str | None = None) -> None:
        if self.train_scene is not None:
            return
        self.load_splits()
        self.ray_sampler = TrainRaySampler(
            self.train_scene.images,
            self.train_scene.intrinsics,
            self.train_scene.scene_to_camera,
            masks=self.train_scene.masks,
            use_masks=self.use_masks,
            mask_background=self.mask_background,
        )
        if self.cues_config is not None:
            self.setup_cues()
        self.setup_lpips()

    def load_splits(self) -> None:
        """Load the scene and set ``full_scene``, ``train_scene`` and ``test_scene`` (no cues, no rays)."""
        scene = self.load_scene()
        directions = scene.camera_centres_scene.numpy()
        train_ids = resolve_views(self.views, scene.num_views, directions)
        if self.test_view_spec is None:
            held_out = test_views(self.views, scene.num_views, directions)
        else:
            held_out = resolve_views(self.test_view_spec, scene.num_views)
        if self.max_test_views is not None and len(held_out) > self.max_test_views:
            held_out = [held_out[i] for i in evenly_spread(self.max_test_views, len(held_out))]
        self.full_scene = scene
        self.train_scene = scene.select(train_ids).downscale(self.downscale)
        if self.test_scene_loader is not None:
            self.test_scene = self.load_test_split(scene)
        elif held_out:
            self.test_scene = scene.select(held_out).downscale(self.downscale)
        else:
            self.test_scene = self.train_scene
        log.info("train %s", self.train_scene.summary())
        log.info("train views %s", [int(v) for v in self.train_scene.view_ids])
        log.info("test views %s", [int(v) for v in self.test_scene.view_ids])

    def setup_cues(self) -> None:
        from sparsecraft.mvs.cues import extract_cues
        from sparsecraft.mvs.pairs import TaylorPairPool, queries_per_point_for

        progress.begin("cues")
        self.cues = extract_cues(self.train_scene, None, self.cues_config)
        log.info("MVS cues: %d points", self.cues.points.shape[0])
        progress.finish("cues", f"{len(self.cues)} points{' (cached)' if self.cues.from_cache else ''}")
        if self.cue_output_dir is not None:
            self.cues.save_ply(Path(self.cue_output_dir) / "cues_world.ply", self.train_scene)
        per_point = self.queries_per_point or queries_per_point_for(self.train_scene.num_views)
        self.taylor_pool = TaylorPairPool(self.cues, per_point, radius=self.radius, seed=self.seed)

    def setup_lpips(self) -> None:
        from sparsecraft.errors import EvaluationError
        from sparsecraft.eval.lpips_vgg import load_lpips_vgg

        try:
            self.lpips_model = load_lpips_vgg(self.lpips_weights)
        except EvaluationError as error:
            self.lpips_unavailable = str(error)
            log.warning("LPIPS unavailable: %s", error)

    def evaluation_target(self, scene: Scene, index: int) -> torch.Tensor:
        """The image a render of view ``index`` is compared with (H, W, 3): composited on the constant
        training background when training uses masks, so both sides of the comparison agree."""
        image = scene.images[index]
        if self.use_masks and scene.masks is not None:
            image = on_background(image, scene.masks[index], self.mask_background)
        return image

    @property
    def val_scene(self) -> Scene:
        return self.test_scene

    def regenerate_taylor_pool(self, sigma: float, key: int | None = None) -> None:
        if self.taylor_pool is not None:
            self.taylor_pool.regenerate(sigma, key)

    def train_dataloader(self) -> DataLoader:
        return DataLoader(_StepTokens(), batch_size=None, num_workers=0)

    def val_dataloader(self) -> DataLoader:
        return DataLoader(_ViewIndices(min(self.max_val_views, self.test_scene.num_views)), batch_size=None)

    def test_dataloader(self) -> DataLoader:
        return DataLoader(_ViewIndices(self.test_scene.num_views), batch_size=None)
