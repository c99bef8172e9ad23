"""The C++ extension loader: a build that was killed must not leave every later run waiting."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

LOAD_PROBE = textwrap.dedent(
    """
    import logging, sys
    from pathlib import Path
    logging.basicConfig(level=logging.WARNING)
    from sparsecraft.cpp_extensions import load_cpp_extension
    module, reason = load_cpp_extension("sparsecraft_lock_probe", Path(sys.argv[1]))
    print("twice:", module.twice(21) if module else reason)
    """
)

SOURCE = """
#include <torch/extension.h>
int64_t twice(int64_t x) { return 2 * x; }
PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) { m.def("twice", &twice); }
"""


@pytest.mark.slow
def test_a_lock_left_by_a_killed_build_is_removed_and_the_extension_loads(tmp_path, monkeypatch):
    from sparsecraft.cpp_extensions import build_directory
    from sparsecraft.fields.fused_cpu import fused_load

    if fused_load()[0] is None:
        pytest.skip(f"no C++ extension builds here: {fused_load()[1]}")
    source = tmp_path / "probe.cpp"
    source.write_text(SOURCE)
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path / "extensions"))
    folder = build_directory("sparsecraft_lock_probe", source)
    folder.mkdir(parents=True)
    # torch's build lock as a killed build leaves it (it records no owner, so torch alone waits forever).
    (folder / "lock").touch()
    done = subprocess.run(
        [sys.executable, "-c", LOAD_PROBE, str(source)], capture_output=True, text=True, timeout=240
    )
    assert done.returncode == 0, done.stderr
    assert "twice: 42" in done.stdout, done.stdout + done.stderr
    assert f"removing {folder / 'lock'}" in done.stderr
    assert not (folder / "lock").exists()


def test_each_checkout_builds_in_its_own_folder(tmp_path, monkeypatch):
    """Two clones of the project must not share a build folder: torch's ninja file names the sources by
    path, so each would rebuild the other's extension whenever the other had loaded last."""
    from sparsecraft.cpp_extensions import build_directory

    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path / "extensions"))
    first, second = tmp_path / "clone_a" / "grid.cpp", tmp_path / "clone_b" / "grid.cpp"
    assert build_directory("grid", first) != build_directory("grid", second)
    assert build_directory("grid", first) == build_directory("grid", tmp_path / "clone_a" / "." / "grid.cpp")
    assert build_directory("grid", first).parent.parent == tmp_path / "extensions"
