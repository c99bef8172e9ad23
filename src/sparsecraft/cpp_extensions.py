"""C++ extensions compiled on first use (``torch.utils.cpp_extension.load``) and cached under
``$TORCH_EXTENSIONS_DIR`` (default ``~/.cache/torch_extensions``), one folder per Python and torch version
and source folder:
the fused hash-grid encoder and the stereo's slanted-window ZNCC. Each has a pure-torch reference that
computes the same function, used wherever the extension cannot be built (no compiler, no headers)."""

from __future__ import annotations

import contextlib
import functools
import hashlib
import logging
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

log = logging.getLogger("sparsecraft")

# -O3 -ffp-contract=off: arithmetic rounds as in the torch references (no fused multiply-adds).
# -fopenmp: at::parallel_for is an OpenMP pragma in the headers and runs serially without it; the
# extension then shares the libgomp.so.1 torch has already loaded.
COMPILE_FLAGS = ("-O3", "-ffp-contract=off", "-fopenmp")
LINK_FLAGS = ("-fopenmp",)


def build_directory(name: str, source: Path) -> Path:
    """Where extension ``name`` compiled from ``source`` is built: a folder per Python and torch version
    and per folder of the source under ``$TORCH_EXTENSIONS_DIR`` (else torch's default root). torch reuses
    a build whose sources and flags are unchanged even when it was compiled against another torch; and
    its ninja file names the sources by path, so two checkouts sharing a folder rebuilt each other's
    extension on every switch (35-70 s each time)."""
    import torch
    from torch.utils import cpp_extension

    root = os.environ.get("TORCH_EXTENSIONS_DIR") or cpp_extension.get_default_build_root()
    python = f"py{sys.version_info.major}{sys.version_info.minor}"
    source_folder = hashlib.sha1(str(Path(source).resolve().parent).encode()).hexdigest()[:10]
    return Path(root) / f"sparsecraft-{python}-torch{torch.__version__}-{source_folder}" / name


@contextlib.contextmanager
def exclusive_build(folder: Path) -> Iterator[None]:
    """Hold an OS lock on ``folder`` while building or loading there; the kernel releases it when the
    holder dies. torch's own ``lock`` file is not released by a killed build, and the next load then waits
    for it forever without a word: found under our OS lock, it can only be such a leftover, so it goes."""
    folder.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # not a POSIX system: torch's lock file alone
        yield
        return
    # Closing the file releases the lock, on every way out of the block.
    with open(folder / "sparsecraft.flock", "a") as guard:
        fcntl.flock(guard, fcntl.LOCK_EX)
        leftover = folder / "lock"
        if leftover.exists():
            log.warning("removing %s, left by a stopped build (the load would wait on it forever)", leftover)
            leftover.unlink(missing_ok=True)
        yield


@functools.cache
def load_cpp_extension(name: str, source: Path) -> tuple[ModuleType | None, str]:
    """(the compiled module, "") or (None, why it cannot be built here)."""
    try:
        from torch.utils import cpp_extension

        folder = build_directory(name, source)
        with exclusive_build(folder):
            module = cpp_extension.load(
                name=name,
                sources=[str(source)],
                extra_cflags=list(COMPILE_FLAGS),
                extra_ldflags=list(LINK_FLAGS),
                build_directory=str(folder),
                verbose=False,
            )
    except Exception as error:  # compiler missing, headers missing, build failure: all mean "not here"
        first_line = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        return None, f"{type(error).__name__}: {first_line}"
    return module, ""
