"""Named and explicit view selections (indices are 0-based positions in the full, sorted view list).

A spec is one of:
- a named split (a key of ``NAMED_SPLITS``), e.g. ``"dtu_recon_set0"`` -> [23, 24, 33];
- a list / tuple of ints, or a string of comma-separated ints (``"23,24,33"``; ``"5"`` is the view [5]);
- an int N: N views spread evenly over the available ones (``round(linspace(0, n - 1, N))``);
- ``"coverage:N"``: N views chosen from the camera positions for coverage that stereo can still match
  (``coverage_views``): for photos in any order, e.g. a ``prepare``d capture;
- ``None`` or ``"all"``: every view.

Few-shot DTU protocols: reconstruction sets follow SparseNeuS (set0 = 23, 24, 33; set1 = 42, 43, 44);
novel view synthesis follows RegNeRF / pixelNeRF (training views are the first 3, 6 or 9 of 25, 22, 28,
40, 44, 48, 0, 8, 13; views 3-7, 16-21 and 36-39 are never tested).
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


def _as_index(view: object) -> int:
    if isinstance(view, bool):
        raise TypeError("a bool is not a view index")
    return operator.index(view)


def evenly_spread(count: int, num_views: int) -> list[int]:
    """``count`` distinct indices spread evenly over range(num_views), first and last included."""
    if count <= 0 or count > num_views:
        raise ViewSelectionError(f"view selection {count}: cannot pick {count} views out of [0, {num_views})")
    return [int(i) for i in np.round(np.linspace(0, num_views - 1, count)).astype(np.int64)]


COVERAGE_PREFIX = "coverage:"
COVERAGE_MAX_ANGLE_DEG = 25.0


def coverage_views(
    directions: np.ndarray, count: int, max_angle_deg: float = COVERAGE_MAX_ANGLE_DEG
) -> list[int]:
    """``count`` views that spread over the object while each stays within ``max_angle_deg`` of a chosen
    one (so that stereo can match it). directions: (N, 3) camera centres seen from the object's centre.

    Starts from the most central camera (least total angle to the others), then adds the camera farthest
    (in angle) from the chosen ones among those within ``max_angle_deg`` of one of them; when none is,
    the nearest one. Returns positions, the central camera first."""
    directions = np.asarray(directions, dtype=np.float64)
    if count <= 0 or count > len(directions):
        raise ViewSelectionError(
            f"view selection {COVERAGE_PREFIX}{count}: cannot pick {count} views out of {len(directions)}"
        )
    unit = directions / np.linalg.norm(directions, axis=1, keepdims=True).clip(1e-12)
    angles = np.degrees(np.arccos(np.clip(unit @ unit.T, -1.0, 1.0)))
    chosen = [int(np.argmin(angles.sum(axis=1)))]
    while len(chosen) < count:
        nearest = angles[:, chosen].min(axis=1)
        nearest[chosen] = np.nan
        eligible = nearest <= max_angle_deg
        if eligible.any():
            chosen.append(int(np.nanargmax(np.where(eligible, nearest, np.nan))))
        else:
            chosen.append(int(np.nanargmin(nearest)))
    return chosen


def resolve_views(
    spec: ViewSpec, num_views_available: int, camera_directions: np.ndarray | None = None
) -> list[int]:
    """Turn a view spec (see the module docstring) into validated indices, in the spec's order.
    camera_directions: (N, 3) camera centres from the object's centre, needed by ``coverage:N``."""
    if num_views_available <= 0:
        raise ViewSelectionError(f"view selection {spec!r}: the scene has no views")
    if isinstance(spec, str) and spec.strip().startswith(COVERAGE_PREFIX):
        count_text = spec.strip()[len(COVERAGE_PREFIX) :]
        if not count_text.isdigit():
            raise ViewSelectionError(
                f"view selection {spec!r}: expected {COVERAGE_PREFIX}N with N an integer"
            )
        if camera_directions is None:
            raise ViewSelectionError(f"view selection {spec!r}: needs the scene's cameras")
        return coverage_views(camera_directions, int(count_text))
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


def test_views(
    spec: ViewSpec, num_views_available: int, camera_directions: np.ndarray | None = None
) -> list[int]:
    """Held-out views for a training spec, ascending.

    For the DTU novel-view-synthesis splits (``dtu_nvs_*``): every view except the nine protocol training
    views and the excluded views 3-7, 16-21, 36-39 (25 views of DTU's 49), whichever of 3/6/9 is trained.
    For any other spec: every view not selected for training (possibly empty).
    """
    train = resolve_views(spec, num_views_available, camera_directions)
    if isinstance(spec, str) and spec.strip().startswith("dtu_nvs_"):
        held_out = set(DTU_NVS_TRAIN_ORDER) | set(DTU_NVS_EXCLUDED)
    else:
        held_out = set(train)
    return [view for view in range(num_views_available) if view not in held_out]
