"""Named and explicit view selections (indices are 0-based positions in the full, sorted view list).

A spec is one of:
- a named split (a key of ``NAMED_SPLITS``), e.g. ``"dtu_recon_set0"`` -> [23, 24, 33];
- a list / tuple of ints, or a string of comma-separated ints (``"23,24,33"``; ``"5"`` is the view [5]);
- an int N: N views spread evenly over the available ones (``round(linspace(0, n - 1, N))``);
- ``None`` or ``"all"``: every view.

Few-shot DTU protocols (see /work/shared/data/README.md): reconstruction sets follow SparseNeuS
(set0 = 23, 24, 33; set1 = 42, 43, 44); novel view synthesis follows RegNeRF / pixelNeRF (training views
are the first 3, 6 or 9 of 25, 22, 28, 40, 44, 48, 0, 8, 13; views 3-7, 16-21 and 36-39 are never tested).
"""

from __future__ import annotations

import operator
from collections.abc import Sequence

import numpy as np

from sparsecraft.errors import ViewSelectionError

DTU_NVS_TRAIN_ORDER = (25, 22, 28, 40, 44, 48, 0, 8, 13)
DTU_NVS_EXCLUDED = tuple(range(3, 8)) + tuple(range(16, 22)) + tuple(range(36, 40))

NAMED_SPLITS: dict[str, list[int]] = {
    "dtu_recon_set0": [23, 24, 33],
    "dtu_recon_set1": [42, 43, 44],
    "dtu_nvs_3": list(DTU_NVS_TRAIN_ORDER[:3]),
    "dtu_nvs_6": list(DTU_NVS_TRAIN_ORDER[:6]),
    "dtu_nvs_9": list(DTU_NVS_TRAIN_ORDER[:9]),
    # The 25 views RegNeRF's protocol tests on (of DTU's 49): neither training nor excluded views.
    "dtu_nvs_test": [v for v in range(49) if v not in DTU_NVS_TRAIN_ORDER and v not in DTU_NVS_EXCLUDED],
}

ViewSpec = str | int | Sequence[int] | None


def _check_range(views: list[int], num_views: int, key: str) -> list[int]:
    for view in views:
        if view < 0 or view >= num_views:
            raise ViewSelectionError(f"view selection {key!r}: view {view} out of range [0, {num_views})")
    if len(set(views)) != len(views):
        raise ViewSelectionError(f"view selection {key!r}: repeated view indices {views}")
    if not views:
        raise ViewSelectionError(f"view selection {key!r}: no views selected")
    return views


def _parse_int_list(text: str) -> list[int]:
    parts = [part.strip() for part in text.split(",")]
    try:
        return [int(part) for part in parts]
    except ValueError as error:
        known = ", ".join(sorted(NAMED_SPLITS))
        raise ViewSelectionError(
            f"unknown view split {text!r}: not a named split ({known}) nor comma-separated integers"
        ) from error


def _as_index(view) -> int:
    if isinstance(view, bool):
        raise TypeError("a bool is not a view index")
    return operator.index(view)


def evenly_spread(count: int, num_views: int) -> list[int]:
    """``count`` distinct indices spread evenly over range(num_views), first and last included."""
    if count <= 0 or count > num_views:
        raise ViewSelectionError(f"view selection {count}: cannot pick {count} views out of [0, {num_views})")
    return [int(i) for i in np.round(np.linspace(0, num_views - 1, count)).astype(np.int64)]


def resolve_views(spec: ViewSpec, num_views_available: int) -> list[int]:
    """Turn a view spec (see the module docstring) into validated indices, in the spec's order."""
    if num_views_available <= 0:
        raise ViewSelectionError(f"view selection {spec!r}: the scene has no views")
    if spec is None or (isinstance(spec, str) and spec.strip().lower() == "all"):
        return list(range(num_views_available))
    if isinstance(spec, bool):
        raise ViewSelectionError(f"view selection {spec!r}: expected a name, an int or a list of ints")
    if isinstance(spec, int | np.integer):
        return evenly_spread(int(spec), num_views_available)
    if isinstance(spec, str):
        key = spec.strip()
        views = list(NAMED_SPLITS[key]) if key in NAMED_SPLITS else _parse_int_list(key)
        return _check_range(views, num_views_available, key)
    try:
        # operator.index rejects floats and bools, so 1.5 is an error rather than view 1.
        views = [int(view) if isinstance(view, str) else _as_index(view) for view in spec]
    except (TypeError, ValueError) as error:
        raise ViewSelectionError(
            f"view selection {spec!r}: expected a name, an int or a list of ints"
        ) from error
    return _check_range(views, num_views_available, str(list(spec)))


def test_views(spec: ViewSpec, num_views_available: int) -> list[int]:
    """Held-out views for a training spec, ascending.

    For the DTU novel-view-synthesis splits (``dtu_nvs_*``): every view except the nine protocol training
    views and the excluded views 3-7, 16-21, 36-39 (25 views of DTU's 49), whichever of 3/6/9 is trained.
    For any other spec: every view not selected for training (possibly empty).
    """
    train = resolve_views(spec, num_views_available)
    if isinstance(spec, str) and spec.strip().startswith("dtu_nvs_"):
        held_out = set(DTU_NVS_TRAIN_ORDER) | set(DTU_NVS_EXCLUDED)
    else:
        held_out = set(train)
    return [view for view in range(num_views_available) if view not in held_out]
