"""The Taylor pair pool and its coupling to the progressive schedule."""

from types import SimpleNamespace

import pytest
import torch

from sparsecraft.callbacks.progressive import ProgressiveSchedule
from sparsecraft.errors import MVSError
from sparsecraft.mvs.cloud import MVSCues
from sparsecraft.mvs.pairs import TaylorPairPool, queries_per_point_for
from sparsecraft.schedules import ProgressiveLevels


def plane_cloud(count=400):
    generator = torch.Generator().manual_seed(0)
    xy = torch.rand(count, 2, generator=generator) - 0.5
    points = torch.cat([xy, torch.zeros(count, 1)], dim=1)
    return points, torch.tensor([[0.0, 0.0, 1.0]]).expand(count, 3), torch.rand(count, 3, generator=generator)


def test_pool_pairs_queries_with_their_nearest_cue_point():
    points, normals, colours = plane_cloud()
    pool = TaylorPairPool(MVSCues(points, normals, colours), queries_per_point=10, seed=1)
    pool.regenerate(sigma=0.01)
    assert len(pool) == 4000
    pairs = pool.sample(5000)
    assert pairs.query.shape == (5000, 3) and not pairs.query.requires_grad
    nearest = torch.cdist(pairs.query, points).argmin(dim=1)
    assert torch.equal(points[nearest], pairs.point)
    assert torch.allclose(pairs.colour, colours[nearest])
    offsets = pairs.query - pairs.point
    assert offsets[:, 2].std() == pytest.approx(0.01, rel=0.1)  # along the normal the std is sigma


def test_pool_errors_and_view_rule():
    points, normals, colours = plane_cloud()
    with pytest.raises(MVSError):
        TaylorPairPool(MVSCues(points[:0], normals[:0], colours[:0]))
    bad = points.clone()
    bad[3, 0] = float("nan")
    with pytest.raises(MVSError):
        TaylorPairPool(MVSCues(bad, normals, colours))
    with pytest.raises(MVSError):
        TaylorPairPool(MVSCues(points, normals, colours)).sample(10)
    assert queries_per_point_for(3) == 10 and queries_per_point_for(6) == 10 and queries_per_point_for(9) == 3


def test_pool_sigma_follows_the_progressive_eps():
    points, normals, colours = plane_cloud()
    pool = TaylorPairPool(MVSCues(points, normals, colours))
    datamodule = SimpleNamespace(taylor_pool=pool, regenerate_taylor_pool=pool.regenerate)
    model = SimpleNamespace(set_progress=lambda *args: None)
    module = SimpleNamespace(model=model, log=lambda *args, **kwargs: None, logs_this_step=True)
    schedule = ProgressiveSchedule(
        ProgressiveLevels(n_levels=32, update_steps=100), base_resolution=4, finest_resolution=2048
    )
    seen, queries = {}, {}
    for step in range(0, 3101, 100):
        trainer = SimpleNamespace(global_step=step, datamodule=datamodule)
        schedule.on_train_batch_start(trainer, module, None, 0)
        seen[step] = pool.sigma
        queries[step] = pool.sample(len(pool), generator=torch.Generator().manual_seed(0)).query
    # Regenerated every 500 steps with std 0.5 eps (method.md s3 table).
    assert seen[0] == pytest.approx(0.25, rel=1e-3)
    assert seen[400] == seen[0]
    assert seen[500] == pytest.approx(0.0915, rel=0.01)
    assert seen[1000] == pytest.approx(0.5 * 0.0668, rel=0.01)
    assert seen[3000] == pytest.approx(0.0006, rel=0.03)
    # A resumed run (a fresh callback) rebuilds at its first step the pool of the last refresh: that
    # step's sigma and the same queries.
    resumed = ProgressiveSchedule(
        ProgressiveLevels(n_levels=32, update_steps=100), base_resolution=4, finest_resolution=2048
    )
    resumed.on_train_batch_start(SimpleNamespace(global_step=1234, datamodule=datamodule), module, None, 0)
    assert pool.sigma == seen[1000]
    rebuilt = pool.sample(len(pool), generator=torch.Generator().manual_seed(0)).query
    assert torch.equal(rebuilt, queries[1000]) and not torch.equal(rebuilt, queries[500])
