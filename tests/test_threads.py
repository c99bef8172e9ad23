"""The thread count a run takes: torch's setting capped to the cores idle when it starts."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest
import torch

from sparsecraft import threads


def test_busy_cores_sees_a_spinning_process():
    """A process spinning through the whole window keeps (about) one core busy, whatever else runs."""
    if threads.busy_cores(0.05) is None:
        pytest.skip("no /proc/stat here")
    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.2)  # the interpreter's start-up is not in the window
        busy = threads.busy_cores(0.3)
    finally:
        spinner.kill()
        spinner.wait()
    assert 0.6 <= busy <= os.cpu_count(), busy


def test_idle_thread_count_is_capped_by_the_busy_cores(monkeypatch):
    cores = os.cpu_count() or 1
    monkeypatch.setattr(threads, "busy_cores", lambda window_s=0.3: cores - 1.0)
    assert threads.idle_thread_count(8) == 1
    monkeypatch.setattr(threads, "busy_cores", lambda window_s=0.3: float(cores))
    assert threads.idle_thread_count(8) == 1  # never fewer than one
    monkeypatch.setattr(threads, "busy_cores", lambda window_s=0.3: 0.0)
    assert threads.idle_thread_count(cores + 4) == cores
    assert threads.idle_thread_count(1) == 1


def test_cpu_threads_sets_the_count_for_the_block_and_restores_it():
    before = torch.get_num_threads()
    with threads.cpu_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    with pytest.raises(RuntimeError), threads.cpu_threads(1):
        raise RuntimeError("a stage fails")
    assert torch.get_num_threads() == before
