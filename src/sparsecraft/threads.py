"""CPU thread counts chosen by the cores that are idle when a heavy stage starts.

Multi-threaded torch stalls when another process shares the cores: on the 2-core machine the demo took
2 min 41 s alone and 9 min 44 s beside one busy process with 2 threads. A stage asks for
``idle_thread_count`` threads instead (measured over a fraction of a second from /proc/stat).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import torch


def busy_cores(window_s: float = 0.3) -> float | None:
    """Cores in use by any process over the next ``window_s`` seconds, from two reads of /proc/stat;
    None where /proc/stat is not available. Unlike the load average this is not a minute late: a job
    that has just finished no longer counts."""

    def read() -> tuple[int, int]:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
        values = [int(v) for v in fields]
        idle = values[3] + (values[4] if len(values) > 4 else 0)  # idle + iowait
        return sum(values[:8]), idle

    try:
        total_before, idle_before = read()
        time.sleep(window_s)
        total_after, idle_after = read()
    except (OSError, ValueError, IndexError):
        return None
    elapsed = total_after - total_before
    if elapsed <= 0:
        return None
    cores = os.cpu_count() or 1
    return cores * (1.0 - (idle_after - idle_before) / elapsed)


def idle_thread_count(wanted: int) -> int:
    """``wanted`` capped to the number of cores idle right now (at least 1): measured over a short
    window from /proc/stat, else estimated from the 1-minute load average."""
    busy = busy_cores()
    if busy is None:
        try:
            busy = os.getloadavg()[0]
        except (AttributeError, OSError):  # not available on every platform
            return wanted
    idle = (os.cpu_count() or 1) - busy
    return max(1, min(wanted, math.floor(idle + 0.25)))


@contextmanager
def cpu_threads(num_threads: int | None) -> Iterator[None]:
    """Run the block with ``num_threads`` torch CPU threads (None: torch's setting capped to the idle
    cores), restoring the previous setting afterwards."""
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(num_threads or idle_thread_count(previous_threads))
    try:
        yield
    finally:
        torch.set_num_threads(previous_threads)
