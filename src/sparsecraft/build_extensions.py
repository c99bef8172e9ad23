"""``python -m sparsecraft.build_extensions``: build the C++ extensions (:mod:`sparsecraft.cpp_extensions`)
ahead of their first use, as ``make install`` does, and say where each stands (exit 1 if one is missing)."""

from __future__ import annotations


def main() -> int:
    """Build (or load the cached) extensions ahead of their first use and say where each stands."""
    from sparsecraft.fields import fused_cpu
    from sparsecraft.mvs import dense

    built = 0
    for what, fallback, (module, reason) in (
        ("fused CPU hash grid", "the torch encoder", fused_cpu.fused_load()),
        ("C++ slanted-window ZNCC", "the torch function", dense.ncc_load()),
    ):
        if module is None:
            print(f"{what}: not available ({reason}); {fallback} is used")
        else:
            built += 1
            print(f"{what}: ready ({module.__file__})")
    return 0 if built == 2 else 1


if __name__ == "__main__":
    raise SystemExit(main())
