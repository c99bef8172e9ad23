import pytest

from sparsecraft.schedules import (
    ConstantThenExponentialLR,
    LinearSchedule,
    ProgressiveLevels,
    WarmupThenExponentialLR,
    per_level_scale,
    progressive_fd_eps,
)


def test_linear_schedule_is_clamped_linear():
    schedule = LinearSchedule(start_step=1500, start_value=0.01, end_value=0.0, end_step=4000)
    assert schedule(0) == 0.01 and schedule(1500) == 0.01
    assert schedule(2750) == pytest.approx(0.005)
    assert schedule(4000) == 0.0 and schedule(9000) == 0.0


def test_constant_then_exponential_reaches_final_factor():
    lr = ConstantThenExponentialLR(constant_steps=2000, max_steps=4000, final_factor=0.1)
    assert lr(0) == 1.0 and lr(1999) == 1.0
    assert lr(3000) == pytest.approx(0.1**0.5)
    assert lr(4000) == pytest.approx(0.1) and lr(5000) == pytest.approx(0.1)


def test_warmup_then_exponential_matches_the_custom_data_schedule():
    # method.md s5, custom data: LinearLR 0.01 -> 1 over 1000 steps, then decay to 0.1 at 30,000.
    lr = WarmupThenExponentialLR(warmup_steps=1000, max_steps=30000, start_factor=0.01, final_factor=0.1)
    assert lr(0) == pytest.approx(0.01) and lr(500) == pytest.approx(0.505)
    assert lr(1000) == 1.0
    assert lr(15500) == pytest.approx(0.1**0.5)
    assert lr(30000) == pytest.approx(0.1) and lr(40000) == pytest.approx(0.1)


# method.md s3: DTU 3 views, 32 levels from 4 to 2048, one more level every 100 steps.
EPS_TABLE = [
    (0, 1, 0.5),
    (500, 6, 0.183),
    (1000, 11, 0.0668),
    (1500, 16, 0.0244),
    (2000, 21, 0.0089),
    (2500, 26, 0.0033),
    (3000, 31, 0.0012),
    (3100, 32, 0.00098),
    (4000, 32, 0.00098),
]


@pytest.mark.parametrize("step,levels,eps", EPS_TABLE)
def test_progressive_schedule_reproduces_method_table(step, levels, eps):
    schedule = ProgressiveLevels(n_levels=32, update_steps=100)
    scale = per_level_scale(4, 2048, 32)
    assert scale == pytest.approx(1.222914, abs=1e-6)
    assert schedule(step) == levels
    assert progressive_fd_eps(schedule(step), 4, scale, 1.0) == pytest.approx(eps, rel=0.03)
