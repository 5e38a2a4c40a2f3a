"""Mesh reading and writing at the edge of the method (trimesh does the parsing).

The currency between stages is plain arrays: ``V`` float64 (n, 3) in metres and
``F`` int64 (m, 3). Readers validate what they return and raise
:class:`~scape_core.io.InputError` naming the file and the problem.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import trimesh

from scape_core.errors import InputError
from scape_core.io.files import atomic_path

MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl")


def load_mesh(path: str | os.PathLike, require_faces: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh (PLY, OBJ, OFF, STL) without merging or reordering vertices.

    Returns ``(V, F)``: V float64 (n, 3), F int64 (m, 3); F is (0, 3) for a point cloud
    when ``require_faces`` is False. Raises InputError for a missing, empty or non-mesh
    file, NaN/inf vertices, out-of-range face indices or (when required) no faces.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: file not found")
    if path.is_dir():
        raise InputError(f"{path}: is a directory, expected a mesh file ({', '.join(MESH_SUFFIXES)})")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: empty file, expected a mesh ({', '.join(MESH_SUFFIXES)})")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"{path}: unsupported extension {path.suffix!r}, expected one of {', '.join(MESH_SUFFIXES)}")
    try:
        geom = trimesh.load(path, process=False, maintain_order=True, force=None)
    except Exception as exc:
        raise InputError(f"{path}: not a readable mesh ({type(exc).__name__}: {exc})") from None
    if isinstance(geom, trimesh.Scene):
        geoms = list(geom.geometry.values())
        if not geoms:
            raise InputError(f"{path}: contains no geometry")
        geom = trimesh.util.concatenate(geoms) if len(geoms) > 1 else geoms[0]
    V = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))), dtype=np.float64)
    F = np.asarray(getattr(geom, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    if V.ndim != 2 or V.shape[0] == 0:
        raise InputError(f"{path}: no vertices")
    if not np.isfinite(V).all():
        bad = int((~np.isfinite(V).all(axis=1)).sum())
        raise InputError(f"{path}: {bad} vertices have NaN or infinite coordinates")
    if require_faces and F.shape[0] == 0:
        raise InputError(f"{path}: no faces (a point cloud), expected a triangle mesh")
    if F.size and (F.min() < 0 or F.max() >= V.shape[0]):
        raise InputError(f"{path}: face indices out of range [0, {V.shape[0]})")
    return V, F


def save_ply(
    path: str | os.PathLike,
    V: np.ndarray,
    F: np.ndarray | None = None,
    vertex_attributes: dict[str, np.ndarray] | None = None,
    vertex_colors: np.ndarray | None = None,
) -> None:
    """Write a binary little-endian PLY atomically.

    V float (n, 3); F int (m, 3) or None for a point cloud; ``vertex_attributes``
    maps extra per-vertex property names to (n,) arrays (written with their dtype);
    ``vertex_colors`` uint8 (n, 3|4). The same inputs give the same bytes.
    """
    V = np.asarray(V, dtype=np.float64)
    n = V.shape[0]
    props: list[tuple[str, np.ndarray]] = [("x", V[:, 0]), ("y", V[:, 1]), ("z", V[:, 2])]
    if vertex_colors is not None:
        c = np.asarray(vertex_colors, dtype=np.uint8)
        for i, name in enumerate(("red", "green", "blue", "alpha")[: c.shape[1]]):
            props.append((name, c[:, i]))
    for name, arr in (vertex_attributes or {}).items():
        arr = np.asarray(arr)
        if arr.shape != (n,):
            raise ValueError(f"vertex attribute {name!r}: shape {arr.shape}, expected ({n},)")
        props.append((name, arr))
    ply_types = {"f8": "double", "f4": "float", "i4": "int", "u1": "uchar", "i1": "char",
                 "u2": "ushort", "i2": "short", "u4": "uint", "i8": "int", "u8": "uint", "b1": "uchar"}
    dtype_fields = []
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    for name, arr in props:
        code = arr.dtype.str[1:]
        if code in ("i8",):
            code = "i4"
        if code in ("u8",):
            code = "u4"
        if code == "b1":
            code = "u1"
        header.append(f"property {ply_types[code]} {name}")
        dtype_fields.append((name, "<" + code))
    body_v = np.empty(n, dtype=dtype_fields)
    for name, arr in props:
        body_v[name] = arr
    chunks = [body_v.tobytes()]
    if F is not None and len(F):
        F = np.asarray(F, dtype=np.int64)
        header.append(f"element face {F.shape[0]}")
        header.append("property list uchar int vertex_indices")
        fdt = np.dtype([("n", "u1"), ("i", "<i4", (3,))])
        body_f = np.empty(F.shape[0], dtype=fdt)
        body_f["n"] = 3
        body_f["i"] = F
        chunks.append(body_f.tobytes())
    header.append("end_header")
    data = ("\n".join(header) + "\n").encode("ascii") + b"".join(chunks)
    with atomic_path(path, suffix=".ply") as tmp:
        tmp.write_bytes(data)


def read_ply_vertex_attributes(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Every per-vertex property of a PLY file (x, y, z and any extra ones) as arrays."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            elements, _, _ = trimesh.exchange.ply._parse_header(fh)
            trimesh.exchange.ply._ply_binary(elements, fh)
    except Exception as exc:
        raise InputError(f"{path}: not a readable PLY ({exc})") from None
    vert = elements.get("vertex")
    if vert is None:
        raise InputError(f"{path}: no vertex element")
    data = vert["data"]
    if isinstance(data, dict):
        return {k: np.asarray(v) for k, v in data.items()}
    return {k: np.asarray(data[k]) for k in data.dtype.names}
