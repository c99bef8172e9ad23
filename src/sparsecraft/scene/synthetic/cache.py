"""The on-disk cache of the synthetic scenes: the code version and the key digest that name its files, and
npz files written atomically and read back as None when missing, incomplete or damaged, so callers rebuild."""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from pathlib import Path

import numpy as np

from sparsecraft.scene.io import atomic_write_bytes

# Bump whenever geometry, textures, shading or the camera layout change: it keys the on-disk caches.
CODE_VERSION = "synthetic-v1"


def _digest(key: dict) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write an npz atomically (:func:`sparsecraft.scene.io.atomic_write_bytes`)."""
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write_bytes(path, buffer.getvalue())


def _load_cache_npz(path: Path, required: set[str]) -> dict[str, np.ndarray] | None:
    """The arrays of a cache file, or None when it is missing or unreadable (it is then rebuilt)."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            if not required.issubset(data.files):
                return None
            return {key: data[key] for key in data.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError):
        return None
