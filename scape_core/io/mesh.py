"""Mesh reading and writing at the edge of the method (PLY parsed here with numpy; OBJ, OFF and STL by trimesh).

The currency between stages is plain arrays: ``V`` float64 (n, 3) in metres and
``F`` int64 (m, 3). Readers validate what they return and raise
:class:`~scape_core.io.InputError` naming the file and the problem.
"""

from __future__ import annotations

import logging
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scape_core.errors import InputError
from scape_core.io.files import atomic_path
from scape_core.validate import check_memory, read_bytes

MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl")


def load_mesh(path: str | os.PathLike, require_faces: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh (PLY, OBJ, OFF, STL) without merging or reordering vertices.

    Returns ``(V, F)``: V float64 (n, 3), F int64 (m, 3); F is (0, 3) for a point cloud
    when ``require_faces`` is False. Raises InputError for a missing, empty or non-mesh
    file, NaN/inf vertices, out-of-range face indices or (when required) no faces.
    PLY files (ASCII and binary) are read by :func:`read_ply`; OBJ, OFF and STL by trimesh.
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
    if path.suffix.lower() == ".ply":
        ply = read_ply(path)
        if ply.vertex is None:
            raise InputError(f"{path}: no vertex element, expected a mesh")
        V = ply.points()
        F = ply.faces
    else:
        V, F = _load_trimesh(path)
    if V.ndim != 2 or V.shape[1] != 3 or V.shape[0] == 0:
        raise InputError(f"{path}: no vertices")
    if not np.isfinite(V).all():
        bad = int((~np.isfinite(V).all(axis=1)).sum())
        raise InputError(f"{path}: {bad} vertices have NaN or infinite coordinates")
    if require_faces and F.shape[0] == 0:
        raise InputError(f"{path}: no faces (a point cloud), expected a triangle mesh")
    if F.size and (F.min() < 0 or F.max() >= V.shape[0]):
        raise InputError(f"{path}: face indices out of range [0, {V.shape[0]})")
    return V, F


def _load_trimesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(V, F) of an OBJ/OFF/STL file read by trimesh's public loader; InputError naming the file."""
    import trimesh  # here, not at module level: it costs ~0.7 s of start-up that PLY readers never need

    check_memory(str(path), 8.0 * path.stat().st_size, f"reading a {path.stat().st_size}-byte mesh file")
    log = logging.getLogger("trimesh")
    level = log.level
    try:
        # trimesh logs the tracebacks of the parsers it tries; the one error here says what failed
        log.setLevel(logging.CRITICAL)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            geom = trimesh.load(path, process=False, maintain_order=True, force=None)
        if isinstance(geom, trimesh.Scene):
            geoms = [g for g in geom.geometry.values() if hasattr(g, "vertices")]
            if not geoms:
                raise InputError(f"{path}: contains no geometry")
            meshes = [g for g in geoms if isinstance(g, trimesh.Trimesh)]
            geom = (meshes[0] if len(meshes) == 1 else trimesh.util.concatenate(meshes)) if meshes else geoms[0]
        V = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))), dtype=np.float64)
        F = np.asarray(getattr(geom, "faces", np.zeros((0, 3))), dtype=np.int64)
        if F.size == 0:
            F = np.zeros((0, 3), np.int64)
    except InputError:
        raise
    except Exception as exc:  # trimesh raises many types on a malformed file
        msg = " ".join(str(exc).split())[:200]
        raise InputError(f"{path}: not a readable mesh ({type(exc).__name__}: {msg})") from None
    finally:
        log.setLevel(level)
    if V.ndim != 2 or (V.size and V.shape[1] != 3):
        raise InputError(f"{path}: vertices of shape {V.shape}, expected (n, 3)")
    if F.ndim != 2 or F.shape[1] != 3:
        raise InputError(f"{path}: faces of shape {F.shape}, expected (m, 3) triangles")
    return V.reshape(-1, 3), F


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
    chunks = [body_v]
    if F is not None and len(F):
        F = np.asarray(F, dtype=np.int64)
        header.append(f"element face {F.shape[0]}")
        header.append("property list uchar int vertex_indices")
        fdt = np.dtype([("n", "u1"), ("i", "<i4", (3,))])
        body_f = np.empty(F.shape[0], dtype=fdt)
        body_f["n"] = 3
        body_f["i"] = F
        chunks.append(body_f)
    header.append("end_header")
    with atomic_path(path, suffix=".ply") as tmp, open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        for c in chunks:                        # the records' bytes as they are, no copy
            f.write(memoryview(c).cast("B"))


# ------------------------------------------------------------------------------ PLY reading
#: PLY scalar type names (both spellings) -> numpy type code (byte order added per file)
PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
PLY_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}
#: names of the face element's list of vertex ids
FACE_LIST_NAMES = ("vertex_indices", "vertex_index")
_ASCII_VALUE_BYTES = 64  # estimated peak memory per value of an ASCII body (text, tokens, arrays)


@dataclass(frozen=True)
class PlyProperty:
    """One property of a PLY element: ``code`` the numpy type code of its values; for a list
    property ``count_code`` is the type code of its length prefix (None for a scalar)."""

    name: str
    code: str
    count_code: str | None = None

    @property
    def is_list(self) -> bool:
        return self.count_code is not None


@dataclass(frozen=True)
class PlyElement:
    name: str
    count: int
    properties: tuple[PlyProperty, ...]


@dataclass(frozen=True)
class PlyData:
    """What :func:`read_ply` returns.

    ``format`` ascii / binary_little_endian / binary_big_endian; ``elements`` the header's
    elements in order; ``vertex`` the vertex element's scalar properties (name -> (n,) array of
    the declared type, native byte order; None when the file has no vertex element; the
    coordinates x, y, z are present and finite); ``faces`` (m, 3) int64 triangles from the face
    element's ``vertex_indices``/``vertex_index`` lists (polygons fan-triangulated; (0, 3) when
    there are none), every index in [0, n)."""

    format: str
    elements: tuple[PlyElement, ...]
    vertex: dict[str, np.ndarray] | None
    faces: np.ndarray

    @property
    def n_vertices(self) -> int:
        return 0 if self.vertex is None else len(self.vertex["x"])

    def points(self) -> np.ndarray:
        """(n, 3) float64 vertex positions."""
        if self.vertex is None:
            return np.zeros((0, 3))
        return np.column_stack([self.vertex[k] for k in "xyz"]).astype(np.float64).reshape(-1, 3)


def read_ply(path: str | os.PathLike) -> PlyData:
    """Read a PLY file (ascii, binary_little_endian or binary_big_endian) with numpy only.

    Every element of the header is read (so the body's length is checked end to end); the
    vertex element's scalar properties and the face element's vertex lists are returned
    (:class:`PlyData`). InputError naming the file (and element/property) for: a missing file
    or a folder, a bad or incomplete header, an unknown type or format, element counts whose
    memory would exceed ``SCAPE_MAX_MEMORY_GB`` (refused before anything is allocated), a
    truncated body or data after the last element, a value that is not a number of its type,
    NaN/inf vertex coordinates, face indices out of range.
    """
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a folder, expected a PLY file")
    if path.exists():
        check_memory(str(path), 2.0 * path.stat().st_size, f"reading a {path.stat().st_size}-byte PLY file")
    data = read_bytes(path, "PLY file")
    fmt, elements, body = _ply_header(path, data)
    values = _ply_body_ascii(path, elements, data, body) if fmt == "ascii" else \
        _ply_body_binary(path, elements, data, body, PLY_FORMATS[fmt])
    by_name = {el.name: el for el in elements}
    vertex = None
    if "vertex" in by_name:
        el = by_name["vertex"]
        vertex = {p.name: values["vertex"][p.name] for p in el.properties if not p.is_list}
        missing = [k for k in "xyz" if k not in vertex]
        if missing:
            raise InputError(f"{path}: element vertex: missing propert{'ies' if len(missing) > 1 else 'y'} "
                             f"{', '.join(missing)}, expected x, y, z")
        for k in "xyz":
            if vertex[k].dtype.kind == "f" and not np.isfinite(vertex[k]).all():
                bad = int((~np.isfinite(vertex[k])).sum())
                raise InputError(f"{path}: element vertex, property {k}: {bad} of {len(vertex[k])} values are "
                                 f"NaN or infinite, expected finite coordinates")
    faces = np.zeros((0, 3), np.int64)
    if "face" in by_name and by_name["face"].count:
        el = by_name["face"]
        lists = [p for p in el.properties if p.is_list and p.name in FACE_LIST_NAMES]
        if not lists:
            raise InputError(f"{path}: element face has no list property {' or '.join(FACE_LIST_NAMES)}")
        faces = _triangulate(path, values["face"][lists[0].name], lists[0])
        n = 0 if vertex is None else len(vertex["x"])
        if faces.size and (faces.min() < 0 or faces.max() >= n):
            raise InputError(f"{path}: element face, property {lists[0].name}: vertex ids from {faces.min()} to "
                             f"{faces.max()}, expected ids in [0, {n})")
    return PlyData(fmt, tuple(elements), vertex, faces)


def read_ply_vertex_attributes(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Every per-vertex scalar property of a PLY file (x, y, z and any extra ones) as arrays
    of the declared types (InputError naming the file on a bad file or one without vertices)."""
    ply = read_ply(path)
    if ply.vertex is None:
        raise InputError(f"{Path(path)}: no vertex element")
    return ply.vertex


def _ply_header(path: Path, data: bytes) -> tuple[str, list[PlyElement], int]:
    """(format, elements, offset of the body) of the PLY header at the start of ``data``."""
    if re.match(rb"ply[ \t]*(\r\n|\n|\r)", data) is None:
        raise InputError(f"{path}: not a readable mesh (not a PLY file: expected 'ply' on the first line)")
    m = re.search(rb"^end_header[ \t]*(\r\n|\n|\r)", data, re.M) or re.search(rb"^end_header[ \t]*\Z", data, re.M)
    if m is None:
        raise InputError(f"{path}: PLY header has no 'end_header' line (truncated or not a PLY file)")
    try:
        text = data[:m.start()].decode("ascii")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: PLY header has non-ASCII bytes at byte {exc.start}") from None
    fmt = None
    elements: list[PlyElement] = []
    props: list[PlyProperty] = []
    cur: tuple[str, int] | None = None

    def close() -> None:
        if cur is not None:
            elements.append(PlyElement(cur[0], cur[1], tuple(props)))

    for lineno, line in enumerate(re.split(r"\r\n|\n|\r", text)[1:], start=2):
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        where = f"{path}: PLY header line {lineno}"
        if not line.replace("\t", " ").isprintable():
            raise InputError(f"{where}: control characters in {line.strip()[:60]!r}")
        if tok[0] == "format":
            if fmt is not None:
                raise InputError(f"{where}: a second 'format' line")
            if len(tok) != 3 or tok[1] not in PLY_FORMATS or tok[2] not in ("1.0", "1"):
                raise InputError(f"{where}: {line.strip()!r}, expected 'format ascii|binary_little_endian|"
                                 f"binary_big_endian 1.0'")
            fmt = tok[1]
        elif tok[0] == "element":
            if len(tok) != 3 or not re.fullmatch(r"[0-9]{1,19}", tok[2]):
                raise InputError(f"{where}: {line.strip()!r}, expected 'element NAME COUNT' (COUNT an integer >= 0)")
            if any(e.name == tok[1] for e in elements) or (cur is not None and cur[0] == tok[1]):
                raise InputError(f"{where}: element {tok[1]!r} declared twice")
            close()
            cur, props = (tok[1], int(tok[2])), []
        elif tok[0] == "property":
            if cur is None:
                raise InputError(f"{where}: property before any element")
            if len(tok) == 3 and tok[1] in PLY_TYPES:
                prop = PlyProperty(tok[2], PLY_TYPES[tok[1]])
            elif (len(tok) == 5 and tok[1] == "list" and tok[2] in PLY_TYPES and tok[3] in PLY_TYPES
                  and PLY_TYPES[tok[2]][0] in "iu"):
                prop = PlyProperty(tok[4], PLY_TYPES[tok[3]], PLY_TYPES[tok[2]])
            else:
                raise InputError(f"{where}: {line.strip()!r}, expected 'property TYPE NAME' or 'property list "
                                 f"COUNT_TYPE TYPE NAME' with types among {', '.join(sorted(set(PLY_TYPES)))}")
            if any(p.name == prop.name for p in props):
                raise InputError(f"{where}: element {cur[0]}: property {prop.name!r} declared twice")
            props.append(prop)
        else:
            raise InputError(f"{where}: unknown header line {line.strip()[:60]!r}")
    close()
    if fmt is None:
        raise InputError(f"{path}: PLY header has no 'format' line")
    # the memory the counts ask for, refused before anything is allocated
    total = 0.0
    for el in elements:
        if fmt == "ascii":
            per_row = _ASCII_VALUE_BYTES * sum(4 if p.is_list else 1 for p in el.properties)
        else:
            per_row = sum(int(p.code[1]) + 8 if not p.is_list else int(p.count_code[1]) + 3 * (int(p.code[1]) + 8)
                          for p in el.properties)
        total += float(el.count) * per_row
    desc = ", ".join(f"{el.count} {el.name}" for el in elements) or "no elements"
    check_memory(f"{path}: PLY element counts", total, f"{desc} ({fmt})")
    return fmt, elements, m.end()


def _check_number_type(path: Path, el: PlyElement, prop: PlyProperty, vals: np.ndarray, code: str) -> np.ndarray:
    """ASCII values (float64) as type ``code``: integers must be whole and in range."""
    dt = np.dtype(code)
    if dt.kind in "iu":
        vals = np.asarray(vals, np.float64)
        info = np.iinfo(dt)
        ok = np.isfinite(vals) & (vals == np.round(vals)) & (vals >= info.min) & (vals <= info.max)
        if not ok.all():
            i = int(np.flatnonzero(~ok)[0])
            raise InputError(f"{path}: element {el.name}, property {prop.name}: value {float(vals[i]):g} in row {i} "
                             f"is not an integer of type {dt.name}")
        return vals.astype(dt)
    with np.errstate(all="ignore"):  # a double beyond float32's range becomes inf (checked by the caller)
        return vals.astype(dt)


def _ply_body_ascii(path: Path, elements: list[PlyElement], data: bytes, off: int) -> dict[str, dict]:
    try:
        text = data[off:].decode("ascii")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: ASCII PLY body has a non-ASCII byte at byte {off + exc.start}") from None
    est = max(6.0 * len(text), _ASCII_VALUE_BYTES * sum(el.count * len(el.properties) for el in elements))
    check_memory(str(path), est, f"reading a {len(text)}-byte ASCII PLY body")
    lines = [ln for ln in re.split(r"\r\n|\n|\r", text) if ln.strip()]
    pos = 0
    out: dict[str, dict] = {}
    for el in elements:
        rows = lines[pos:pos + el.count]
        if len(rows) < el.count:
            raise InputError(f"{path}: truncated: element {el.name} declares {el.count} rows, the file has "
                             f"{len(rows)} left")
        pos += el.count
        out[el.name] = _ascii_element(path, el, [r.split() for r in rows])
    if pos < len(lines):
        raise InputError(f"{path}: {len(lines) - pos} lines after the last element (the header's element "
                         f"counts do not match the body)")
    return out


def _to_float(path: Path, el: PlyElement, what: str, tokens) -> np.ndarray:
    try:
        return np.array(tokens, dtype=np.float64)
    except (ValueError, OverflowError) as exc:
        raise InputError(f"{path}: element {el.name}, {what}: {' '.join(str(exc).split())[:120]}") from None


def _ascii_element(path: Path, el: PlyElement, tok: list[list[str]]) -> dict[str, Any]:
    n, props = el.count, el.properties
    out: dict[str, Any] = {}
    if n == 0:
        for p in props:
            out[p.name] = np.zeros((0, 0) if p.is_list else 0, np.dtype(p.code))
        return out
    if not any(p.is_list for p in props):
        width = len(props)
        for i, t in enumerate(tok):
            if len(t) != width:
                raise InputError(f"{path}: element {el.name}, row {i}: {len(t)} values, the header names {width}")
        vals = _to_float(path, el, "values", tok).reshape(n, width)
        for j, p in enumerate(props):
            out[p.name] = _check_number_type(path, el, p, vals[:, j], p.code)
        return out
    # lists: the layout of row 0; every row the same -> one array, else row by row
    layout = _ascii_row_layout(path, el, tok[0], 0)
    width = len(tok[0])
    if all(len(t) == width for t in tok):
        vals = _to_float(path, el, "values", tok).reshape(n, width)
        if all((vals[:, c] == k).all() for c, k in layout if k is not None):
            for (c, k), p in zip(layout, props):
                if p.is_list:
                    _check_number_type(path, el, p, vals[:, c], p.count_code)
                    out[p.name] = _check_number_type(path, el, p, vals[:, c + 1:c + 1 + k].ravel(),
                                                     p.code).reshape(n, k)
                else:
                    out[p.name] = _check_number_type(path, el, p, vals[:, c], p.code)
            return out
    cols: dict[str, list] = {p.name: [] for p in props}
    for i, t in enumerate(tok):
        layout = _ascii_row_layout(path, el, t, i)
        vals = _to_float(path, el, f"row {i}", t)
        for (c, k), p in zip(layout, props):
            if p.is_list:
                cols[p.name].append(_check_number_type(path, el, p, vals[c + 1:c + 1 + k], p.code))
            else:
                cols[p.name].append(vals[c])
    for p in props:
        if not p.is_list:
            out[p.name] = _check_number_type(path, el, p, np.asarray(cols[p.name], np.float64), p.code)
        else:
            out[p.name] = cols[p.name]
    return out


def _ascii_row_layout(path: Path, el: PlyElement, t: list[str], i: int) -> list[tuple[int, int | None]]:
    """(column, list length or None) of each property in ASCII row ``t``; InputError when it does not fit."""
    layout = []
    c = 0
    for p in el.properties:
        if c >= len(t):
            raise InputError(f"{path}: element {el.name}, row {i}: {len(t)} values, too few for its properties")
        if p.is_list:
            k = _to_float(path, el, f"row {i}, property {p.name} (list length)", [t[c]])[0]
            if not (np.isfinite(k) and k == int(k) and 0 <= k <= len(t) - c - 1):
                raise InputError(f"{path}: element {el.name}, row {i}, property {p.name}: list length {t[c]!r}, "
                                 f"expected a count of the values that follow")
            layout.append((c, int(k)))
            c += 1 + int(k)
        else:
            layout.append((c, None))
            c += 1
    if c != len(t):
        raise InputError(f"{path}: element {el.name}, row {i}: {len(t)} values, its properties take {c}")
    return layout


def _ply_body_binary(path: Path, elements: list[PlyElement], data: bytes, off: int, endian: str) -> dict[str, dict]:
    out: dict[str, dict] = {}
    for el in elements:
        out[el.name], off = _binary_element(path, el, data, off, endian)
    rest = data[off:]
    if rest.strip(b" \t\r\n"):
        raise InputError(f"{path}: {len(rest)} bytes after the last element (the header's element counts or "
                         f"types do not match the body)")
    return out


def _truncated(path: Path, el: PlyElement, need: int, have: int) -> InputError:
    return InputError(f"{path}: truncated: element {el.name} ({el.count} rows) needs {need} more bytes, the "
                      f"file has {max(have, 0)}")


def _binary_element(path: Path, el: PlyElement, data: bytes, off: int, endian: str) -> tuple[dict, int]:
    n, props = el.count, el.properties
    native = {p.name: np.dtype(p.code) for p in props}
    if n == 0 or not props:
        return {p.name: np.zeros((0, 0) if p.is_list else 0, native[p.name]) for p in props}, off
    if not any(p.is_list for p in props):
        dt = np.dtype([(p.name, endian + p.code) for p in props])
        if off + n * dt.itemsize > len(data):
            raise _truncated(path, el, n * dt.itemsize, len(data) - off)
        arr = np.frombuffer(data, dt, count=n, offset=off)
        return {p.name: arr[p.name].astype(native[p.name]) for p in props}, off + n * dt.itemsize
    # lists: assume every row is laid out as row 0 (the usual case: all triangles), check, else row by row
    lens = _binary_row_lengths(path, el, data, off, endian, 0)
    fields = []
    for p, k in zip(props, lens):
        if p.is_list:
            fields += [(f"{p.name}\x00n", endian + p.count_code), (p.name, endian + p.code, (k,))]
        else:
            fields.append((p.name, endian + p.code))
    dt = np.dtype(fields)
    if off + n * dt.itemsize <= len(data):
        arr = np.frombuffer(data, dt, count=n, offset=off)
        if all((arr[f"{p.name}\x00n"] == k).all() for p, k in zip(props, lens) if p.is_list):
            res = {p.name: arr[p.name].astype(native[p.name]) for p in props}
            return res, off + n * dt.itemsize
    cols: dict[str, list] = {p.name: [] for p in props}
    for i in range(n):
        lens = _binary_row_lengths(path, el, data, off, endian, i)
        for p, k in zip(props, lens):
            if p.is_list:
                off += int(p.count_code[1])
                cols[p.name].append(np.frombuffer(data, endian + p.code, count=k, offset=off).astype(native[p.name]))
                off += k * int(p.code[1])
            else:
                cols[p.name].append(np.frombuffer(data, endian + p.code, count=1, offset=off)[0])
                off += int(p.code[1])
    res = {p.name: (cols[p.name] if p.is_list else np.asarray(cols[p.name], native[p.name])) for p in props}
    return res, off


def _binary_row_lengths(path: Path, el: PlyElement, data: bytes, off: int, endian: str, i: int) -> list[int]:
    """The list lengths (0 for scalars) of the binary row at ``off``; InputError when it runs past the end."""
    lens = []
    for p in el.properties:
        if p.is_list:
            size = int(p.count_code[1])
            if off + size > len(data):
                raise _truncated(path, el, size, len(data) - off)
            k = int(np.frombuffer(data, endian + p.count_code, count=1, offset=off)[0])
            if k < 0:
                raise InputError(f"{path}: element {el.name}, row {i}, property {p.name}: list length {k}, "
                                 f"expected >= 0")
            off += size
            need = k * int(p.code[1])
            if off + need > len(data):
                raise _truncated(path, el, need, len(data) - off)
            off += need
            lens.append(k)
        else:
            size = int(p.code[1])
            if off + size > len(data):
                raise _truncated(path, el, size, len(data) - off)
            off += size
            lens.append(0)
    return lens


def _triangulate(path: Path, lists: Any, prop: PlyProperty) -> np.ndarray:
    """(m, 3) int64 triangles from face lists (an (n, k) array or a list of (k,) arrays); a polygon
    of k >= 3 vertices becomes the k - 2 triangles of a fan."""
    where = f"{path}: element face, property {prop.name}"
    # faces in file order: one array when all have the same length, else one per face
    groups = [lists] if isinstance(lists, np.ndarray) else [np.asarray(f).reshape(1, -1) for f in lists]
    out = []
    for arr in groups:
        k = arr.shape[1]
        if k < 3:
            raise InputError(f"{where}: a face with {k} vertices, expected 3 or more")
        if arr.dtype.kind == "f":
            if not (np.isfinite(arr).all() and (arr == np.round(arr)).all()):
                raise InputError(f"{where}: vertex ids that are not integers")
        arr = arr.astype(np.int64)
        if k == 3:
            out.append(arr)
        else:
            out.append(np.stack([np.repeat(arr[:, :1], k - 2, axis=1), arr[:, 1:-1], arr[:, 2:]], axis=2).reshape(-1, 3))
    if not out:
        return np.zeros((0, 3), np.int64)
    return np.concatenate(out) if len(out) > 1 else out[0]
