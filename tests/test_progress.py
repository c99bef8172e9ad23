"""The run's progress lines: per-stage and whole-run ETAs from a controlled clock."""

from __future__ import annotations

from sparsecraft import progress
from sparsecraft.progress import RunProgress, format_duration, remaining_seconds


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def tracker(stages=progress.STAGES, interval=0.0):
    clock, lines = Clock(), []
    return RunProgress(stages, min_interval_s=interval, clock=clock, emit=lines.append), clock, lines


def test_durations_read_as_hours_minutes_seconds():
    assert [format_duration(s) for s in (None, 0.4, 12, 245, 3720)] == ["?", "0s", "12s", "4m05s", "1h02m"]
    assert remaining_seconds(0, 10, 5.0) is None
    assert remaining_seconds(5, 20, 10.0) == 30.0


def test_stage_and_run_eta_add_the_forecast_of_the_stages_still_to_come():
    run, clock, lines = tracker(("cues", "training", "mesh", "test views"))
    run.begin("cues")
    clock.now = 1.0
    run.update("cues", 1, 4, "view passes")
    assert "stage ETA 3s" in lines[-1]  # the first unit took 1 s
    clock.now = 4.0
    run.finish("cues", "9000 points")
    assert lines[-1] == "[1/4 cues] 4/4 view passes (100%) · 9000 points · done in 4s · run ETA ?"
    clock.now = 10.0
    run.begin("training")
    clock.now = 20.0
    run.update("training", 10, 100, "steps")  # 10 steps in 10 s: 90 s left
    assert "stage ETA 1m30s" in lines[-1]
    # Test views unknown: no run ETA yet; the mesh is not waited for (its time depends on the surface).
    assert "run ETA ?" in lines[-1]
    run.forecast("test views", 30.0)
    run.update("training", 10, 100, "steps")
    assert "run ETA 2m00s" in lines[-1]
    # The mesh begins: training is over, and the run's ETA now waits for the mesh's rate.
    clock.now = 100.0
    run.begin("mesh")
    assert run._state["training"].finished == 100.0
    run.update("mesh", 0, 10, "blocks")
    assert "run ETA ?" in lines[-1]


def test_lines_are_throttled_but_first_and_last_always_show():
    run, clock, lines = tracker(("training",), interval=15.0)
    run.begin("training")
    for step in range(1, 101):
        clock.now = float(step)
        run.update("training", step, 100, "steps")
    run.finish("training")
    # The first, one every 15 s after it, and the last.
    assert len(lines) == 1 + 6 + 1
    assert lines[-1] == "[1/1 training] 100/100 steps (100%) · done in 1m40s · run ETA 0s"


def test_a_resumed_stage_measures_its_rate_from_where_it_started():
    run, clock, lines = tracker(("training",))
    run.begin("training", 500)
    clock.now = 10.0
    run.update("training", 510, 1000, "steps")  # 1 step/s since the resume: 490 s left
    assert "stage ETA 8m10s" in lines[-1]


def test_a_later_stage_closes_the_earlier_ones_and_report_needs_an_active_run():
    progress.report("training", 1, 2)  # no active run: nothing happens
    run, clock, lines = tracker(("cues", "training"))
    with run:
        progress.report("training", 1, 2, "steps")
        progress.finish("training")
    assert run._state["cues"].finished is not None
    assert lines[-1].startswith("[2/2 training] 2/2 steps (100%)") and "run ETA 0s" in lines[-1]
    progress.report("training", 1, 2)
    assert len(lines) == 2


def test_stages_the_run_does_not_have_are_ignored():
    run, clock, lines = tracker(("training",))
    run.forecast("test views", 10.0)
    run.update("test views", 1, 2)
    run.finish("mesh")
    run.update("training", 1, 2, "steps")
    assert len(lines) == 1 and lines[0].startswith("[1/1 training]")
