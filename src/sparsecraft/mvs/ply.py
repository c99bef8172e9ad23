"""Point-cloud PLY files: a binary little-endian writer for ``x y z nx ny nz red green blue`` and a reader for
the vertex element of ASCII / binary PLY files (the layout COLMAP's ``fused.ply`` and most tools write)."""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sparsecraft.errors import MVSError
from sparsecraft.scene.io import atomic_write_bytes

if TYPE_CHECKING:
    import torch
    from numpy.typing import ArrayLike

# PLY scalar type names (both spellings) -> numpy type codes without byte order.
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


@dataclass
class PlyCloud:
    """The vertex data of a PLY file, as numpy arrays.

    points: (M, 3) float64; normals: (M, 3) float64 or None; colours: (M, 3) float64 in [0, 1] or None.
    """

    points: np.ndarray
    normals: np.ndarray | None
    colours: np.ndarray | None


def write_ply(
    path: str | os.PathLike,
    points: torch.Tensor | ArrayLike,
    normals: torch.Tensor | ArrayLike,
    colours: torch.Tensor | ArrayLike,
) -> Path:
    """Write a binary little-endian PLY with float xyz, float normals and uchar colours, atomically.

    points, normals: (M, 3) arrays or tensors; colours: (M, 3) in [0, 1] (rounded to 0..255).
    """
    path = Path(path)
    points = _as_numpy(points).reshape(-1, 3)
    normals = _as_numpy(normals).reshape(-1, 3)
    colours = _as_numpy(colours).reshape(-1, 3)
    if not (len(points) == len(normals) == len(colours)):
        raise MVSError(f"{path}: {len(points)} points, {len(normals)} normals, {len(colours)} colours")
    record = np.dtype(
        [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
         ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    )  # fmt: skip
    data = np.empty(len(points), dtype=record)
    for i, key in enumerate("xyz"):
        data[key] = points[:, i]
    for i, key in enumerate(("nx", "ny", "nz")):
        data[key] = normals[:, i]
    rgb = np.clip(np.round(colours * 255.0), 0, 255).astype(np.uint8)
    for i, key in enumerate(("red", "green", "blue")):
        data[key] = rgb[:, i]
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by sparsecraft\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property float nx\nproperty float ny\nproperty float nz\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    return atomic_write_bytes(path, header.encode("ascii") + data.tobytes())


def read_ply(path: str | os.PathLike) -> PlyCloud:
    """Read the vertex element of a PLY file (ascii, binary_little_endian or binary_big_endian).

    Colours stored as integers are divided by 255; float colours are taken as given. Raises MVSError naming
    the file when it is missing, malformed or has no x/y/z properties.
    """
    path = Path(path)
    if not path.is_file():
        raise MVSError(f"{path}: PLY file not found")
    raw = path.read_bytes()
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise MVSError(f"{path}: not a PLY file (missing 'ply' magic or 'end_header')")
    body_start = raw.index(b"\n", end) + 1
    header = raw[:end].decode("ascii", errors="replace").splitlines()
    fmt, elements = _parse_header(header, path)
    vertex = _read_elements(raw[body_start:], fmt, elements, path)
    names = vertex.dtype.names or ()
    if not {"x", "y", "z"} <= set(names):
        raise MVSError(f"{path}: vertex element has no x, y, z properties (found {list(names)})")

    def stack(keys: Iterable[str]) -> np.ndarray:
        return np.stack([vertex[k].astype(np.float64) for k in keys], axis=-1)

    points = stack("xyz")
    normals = stack(("nx", "ny", "nz")) if {"nx", "ny", "nz"} <= set(names) else None
    colours = None
    for keys in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")):
        if set(keys) <= set(names):
            colours = stack(keys)
            if np.issubdtype(vertex[keys[0]].dtype, np.integer):
                colours = colours / 255.0
            break
    return PlyCloud(points=points, normals=normals, colours=colours)


def _parse_header(lines: list[str], path: Path) -> tuple[str, list[tuple[str, int, list]]]:
    """Returns the format string and a list of (element name, count, properties); a property is
    (name, numpy code) or (name, (count code, item code)) for lists."""
    fmt = None
    elements: list[tuple[str, int, list]] = []
    for line in lines[1:]:
        tokens = line.split()
        if not tokens or tokens[0] in ("comment", "obj_info"):
            continue
        if tokens[0] == "format":
            fmt = tokens[1]
        elif tokens[0] == "element":
            elements.append((tokens[1], int(tokens[2]), []))
        elif tokens[0] == "property":
            if not elements:
                raise MVSError(f"{path}: property before any element in the PLY header")
            try:
                if tokens[1] == "list":
                    elements[-1][2].append((tokens[4], (_PLY_TYPES[tokens[2]], _PLY_TYPES[tokens[3]])))
                else:
                    elements[-1][2].append((tokens[2], _PLY_TYPES[tokens[1]]))
            except (KeyError, IndexError) as err:
                raise MVSError(f"{path}: unsupported PLY property line {line!r}") from err
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise MVSError(f"{path}: unsupported PLY format {fmt!r}")
    if not any(name == "vertex" for name, _, _ in elements):
        raise MVSError(f"{path}: PLY file has no vertex element")
    return fmt, elements


def _read_elements(body: bytes, fmt: str, elements: list[tuple[str, int, list]], path: Path) -> np.ndarray:
    """The vertex records as a numpy structured array (elements before 'vertex' are skipped)."""
    if fmt == "ascii":
        lines = body.decode("ascii", errors="replace").splitlines()
        cursor = 0
        for name, count, props in elements:
            if name == "vertex":
                if any(isinstance(code, tuple) for _, code in props):
                    raise MVSError(f"{path}: list properties in the vertex element are not supported")
                rows = lines[cursor : cursor + count]
                if len(rows) < count:
                    raise MVSError(f"{path}: expected {count} vertices, found {len(rows)}")
                dtype = np.dtype([(p, code) for p, code in props])
                try:  # (count, properties) also for count 0, where -1 could not be inferred
                    values = np.array([r.split()[: len(props)] for r in rows], dtype=np.float64).reshape(
                        count, len(props)
                    )
                except ValueError as error:  # a word that is no number, a row too short
                    raise MVSError(f"{path}: malformed vertex rows in the ASCII PLY ({error})") from error
                out = np.empty(count, dtype=dtype)
                for i, (p, _) in enumerate(props):
                    out[p] = values[:, i]
                return out
            cursor += count
        raise MVSError(f"{path}: no vertex element")
    order = "<" if fmt == "binary_little_endian" else ">"
    offset = 0
    for name, count, props in elements:
        if any(isinstance(code, tuple) for _, code in props):
            if name == "vertex":
                raise MVSError(f"{path}: list properties in the vertex element are not supported")
            raise MVSError(f"{path}: element {name!r} with list properties precedes the vertices")
        dtype = np.dtype([(p, order + code) for p, code in props])
        if name == "vertex":
            needed = dtype.itemsize * count
            if len(body) - offset < needed:
                raise MVSError(f"{path}: truncated PLY ({len(body) - offset} bytes for {count} vertices)")
            return np.frombuffer(body, dtype=dtype, count=count, offset=offset)
        offset += dtype.itemsize * count
    raise MVSError(f"{path}: no vertex element")


def _as_numpy(array: torch.Tensor | ArrayLike) -> np.ndarray:
    if hasattr(array, "detach"):
        array = array.detach().cpu().numpy()
    return np.asarray(array, dtype=np.float64)
