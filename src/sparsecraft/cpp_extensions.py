"""C++ extensions compiled on first use (``torch.utils.cpp_extension.load``) and cached under
``$TORCH_EXTENSIONS_DIR`` (default ``~/.cache/torch_extensions``): the fused hash-grid encoder and the
stereo's slanted-window ZNCC. Each has a pure-torch reference that computes the same function, used
wherever the extension cannot be built (no compiler, no headers)."""

from __future__ import annotations

import functools
from pathlib import Path
from types import ModuleType

# -O3 -ffp-contract=off: arithmetic rounds as in the torch references (no fused multiply-adds).
# -fopenmp: at::parallel_for is an OpenMP pragma in the headers and runs serially without it; the
# extension then shares the libgomp.so.1 torch has already loaded.
COMPILE_FLAGS = ("-O3", "-ffp-contract=off", "-fopenmp")
LINK_FLAGS = ("-fopenmp",)


@functools.cache
def load_cpp_extension(name: str, source: Path) -> tuple[ModuleType | None, str]:
    """(the compiled module, "") or (None, why it cannot be built here)."""
    try:
        from torch.utils import cpp_extension

        module = cpp_extension.load(
            name=name,
            sources=[str(source)],
            extra_cflags=list(COMPILE_FLAGS),
            extra_ldflags=list(LINK_FLAGS),
            verbose=False,
        )
    except Exception as error:  # compiler missing, headers missing, build failure: all mean "not here"
        first_line = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        return None, f"{type(error).__name__}: {first_line}"
    return module, ""
