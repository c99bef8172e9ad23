"""Where a run is: one line per update across its stages (cues, training, mesh, test views), each with
its own ETA and the whole run's.

Deep loops (the stereo's views, the mesh's blocks) report through ``report(stage, done, total)``, which
does nothing unless a ``RunProgress`` is active (``with RunProgress(...) as progress:``), so that the
math stays free of progress plumbing.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

log = logging.getLogger("sparsecraft")

# In run order: the mesh is exported at the end of training, before the test views are rendered.
STAGES = ("cues", "training", "mesh", "test views")
_active: list[RunProgress] = []


def format_duration(seconds: float | None) -> str:
    """'1h02m', '4m05s', '12s', or '?' for an unknown duration."""
    if seconds is None:
        return "?"
    seconds = max(0, round(seconds))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    if hours:
        return f"{hours}h{minutes:02d}m"
    return f"{minutes}m{secs:02d}s" if minutes else f"{secs}s"


def remaining_seconds(done: float, total: float, elapsed: float) -> float | None:
    """Time left at the rate so far (None before the first unit is done)."""
    if done <= 0 or elapsed <= 0:
        return None
    return max(0.0, (total - done) * elapsed / done)


@dataclass
class Stage:
    name: str
    total: float = 0.0
    done: float = 0.0
    # The count when the stage started (a resumed run's training starts at its checkpoint's step).
    first_done: float = 0.0
    started: float | None = None
    finished: float | None = None
    # Seconds this stage is expected to take before it starts (e.g. test views from a validation render).
    forecast: float | None = None
    unit: str = ""
    extra: str = ""

    def remaining(self, now: float) -> float | None:
        if self.finished is not None:
            return 0.0
        if self.started is None:
            return self.forecast
        done, total = self.done - self.first_done, self.total - self.first_done
        if done < 0.01 * total:  # the first units carry the warm-up: no rate from them alone
            return None
        return remaining_seconds(done, total, now - self.started)


@dataclass
class RunProgress:
    """stages: the names in run order; those never started count as skipped once a later one begins.
    min_interval_s: at most one progress line this often (a stage's first and last lines always show)."""

    stages: Sequence[str] = STAGES
    min_interval_s: float = 15.0
    clock: Callable[[], float] = time.monotonic
    emit: Callable[[str], None] = log.info
    _state: dict[str, Stage] = field(default_factory=dict)
    _last_line: float = -1e18

    def __post_init__(self) -> None:
        self._state = {name: Stage(name) for name in self.stages}

    def __enter__(self) -> RunProgress:
        _active.append(self)
        return self

    def __exit__(self, *exc) -> None:
        _active.remove(self)

    # ----------------------------------------------------------------- updates
    def forecast(self, stage: str, seconds: float) -> None:
        if stage in self._state:
            self._state[stage].forecast = seconds

    def begin(self, stage: str, done: float = 0.0) -> None:
        """``stage`` starts now, ``done`` units in (a resumed training starts at its checkpoint's step);
        the stages before it are over."""
        if stage not in self._state:
            return
        state = self._state[stage]
        state.started, state.finished, state.first_done, state.done = self.clock(), None, done, done
        self._skip_before(stage)
        self._last_line = -1e18

    def update(self, stage: str, done: float, total: float, unit: str = "", extra: str = "") -> None:
        """``done`` of ``total`` units of ``stage`` (a stage this run does not have is ignored). A stage
        ends with ``finish``, or when a later one begins."""
        if stage not in self._state:
            return
        state = self._state[stage]
        if state.started is None or state.finished is not None or done < state.done:
            self.begin(stage)  # not begun explicitly, or run again (a second fit, a resume)
        state.done, state.total, state.unit, state.extra = done, total, unit or state.unit, extra
        now = self.clock()
        if now - self._last_line >= self.min_interval_s:
            self.emit(self.line(stage))
            self._last_line = now

    def finish(self, stage: str, extra: str = "") -> None:
        """Mark ``stage`` done (whatever its count) and emit its last line."""
        if stage not in self._state:
            return
        state = self._state[stage]
        if state.finished is not None:
            return
        if state.started is None:
            self.begin(stage)
        now = self.clock()
        if state.total <= 0:
            state.total = 1
        state.done, state.finished = state.total, now
        state.extra = extra or state.extra
        self.emit(self.line(stage))
        self._last_line = -1e18

    def _skip_before(self, stage: str) -> None:
        for name in self.stages[: list(self.stages).index(stage)]:
            earlier = self._state[name]
            if earlier.finished is None:
                earlier.finished = self.clock()

    # ------------------------------------------------------------------ output
    def run_remaining(self, now: float) -> float | None:
        """Seconds left in the whole run: None while any stage yet to finish has no estimate."""
        total = 0.0
        for state in self._state.values():
            left = state.remaining(now)
            if left is None and state.finished is None:
                if state.started is None and state.forecast is None and state.name == "mesh":
                    continue  # counted once it starts: a mesh's time depends on its surface
                return None
            total += left or 0.0
        return total

    def line(self, stage: str) -> str:
        state = self._state[stage]
        now = self.clock()
        index = list(self.stages).index(stage) + 1
        count = f"{state.done:g}/{state.total:g}{(' ' + state.unit) if state.unit else ''}"
        percent = 100.0 * state.done / state.total if state.total else 100.0
        started = now if state.started is None else state.started
        elapsed = (now if state.finished is None else state.finished) - started
        parts = [f"[{index}/{len(self.stages)} {stage}] {count} ({percent:.0f}%)", state.extra]
        if state.finished is not None:
            parts.append(f"done in {format_duration(elapsed)}")
        else:
            parts.append(f"stage ETA {format_duration(state.remaining(now))}")
        parts.append(f"run ETA {format_duration(self.run_remaining(now))}")
        return " · ".join(part for part in parts if part)


def report(stage: str, done: float, total: float, unit: str = "", extra: str = "") -> None:
    """Report progress to the active RunProgress, if any."""
    if _active:
        _active[-1].update(stage, done, total, unit, extra)


def forecast(stage: str, seconds: float) -> None:
    """Tell the active RunProgress, if any, how long a stage that has not started should take."""
    if _active:
        _active[-1].forecast(stage, seconds)


def begin(stage: str, done: float = 0.0) -> None:
    """Start a stage of the active RunProgress, if any."""
    if _active:
        _active[-1].begin(stage, done)


def finish(stage: str, extra: str = "") -> None:
    """Mark a stage of the active RunProgress, if any, as done."""
    if _active:
        _active[-1].finish(stage, extra)
