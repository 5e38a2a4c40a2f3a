"""C3D files (the mocap industry's binary format) through ezc3d, made safe for any input.

ezc3d trusts the sizes a C3D file declares: a damaged file can crash or hang it (and one valid
kind, analog channels without ``ANALOG:SCALE``, crashes it). :func:`read_c3d` therefore walks the
header and the whole parameter section in Python first, reading the fields ezc3d reads in its
order, checks every read stays inside the file and the declared data (points, analog channels,
rotations) fits in it, and only then hands the file to ezc3d. Units and gaps are the caller's
(:mod:`scape_core.io.mocap`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scape_core.errors import InputError
from scape_core.io.files import atomic_path
from scape_core.validate import check_memory, read_bytes


_BLOCK = 512
#: parameter type code -> bytes per element (-1 text, 1 byte, 2 int16, 4 float)
_C3D_TYPES = {-1: 1, 1: 1, 2: 2, 4: 4}
_C3D_PROCESSORS = {84: "Intel", 85: "DEC", 86: "MIPS"}
#: bytes ezc3d holds per point and per analog sample of a frame (its objects), for the memory check
_EZC3D_POINT_BYTES = 400
_EZC3D_ANALOG_BYTES = 80
_EZC3D_SUBFRAME_BYTES = 48


@dataclass(frozen=True)
class _Param:
    """One C3D parameter: its type code, dimensions and raw value bytes."""

    kind: int
    dims: tuple[int, ...]
    raw: bytes

    def numbers(self, dec: bool) -> np.ndarray:
        """The values as float64 (flattened); empty for a text parameter."""
        if self.kind == 1:
            return np.frombuffer(self.raw, np.int8).astype(np.float64)
        if self.kind == 2:
            return np.frombuffer(self.raw, "<i2").astype(np.float64)
        if self.kind == 4:
            return _c3d_floats(self.raw, dec)
        return np.zeros(0)


def _c3d_floats(raw: bytes, dec: bool) -> np.ndarray:
    """32-bit floats of a C3D file: Intel (IEEE little-endian) or DEC (converted as ezc3d does)."""
    b = np.frombuffer(raw, np.uint8).reshape(-1, 4)
    if dec:
        b = b[:, [2, 3, 0, 1]].copy()
        b[:, 3] = np.where(b[:, 3] != 0, b[:, 3] - 1, 0)
    return np.ascontiguousarray(b).view("<f4").reshape(-1).astype(np.float64)


@dataclass(frozen=True)
class _C3dLayout:
    """What a checked C3D file declares: processor, header words and the parameters by group."""

    dec: bool
    header: dict[str, float]
    groups: dict[str, dict[str, _Param]]


def _int8(b: int) -> int:
    return b - 256 if b > 127 else b


class _Cursor:
    """Bounded reads of a C3D file's bytes, each refusal naming the file and the byte offset."""

    def __init__(self, path: Path, data: bytes, pos: int):
        self.path, self.data, self.pos = path, data, pos

    def take(self, n: int, what: str) -> bytes:
        if n < 0 or self.pos + n > len(self.data):
            raise InputError(f"{self.path}: C3D parameter section: {what} at byte {self.pos} runs past the end of the "
                             f"file ({len(self.data)} bytes)")
        out = self.data[self.pos: self.pos + n]
        self.pos += n
        return out

    def byte(self, what: str) -> int:
        return _int8(self.take(1, what)[0])


def _c3d_layout(path: Path, data: bytes) -> _C3dLayout:
    """Check the header and walk the parameter section as ezc3d will, every read inside the file."""
    if len(data) < _BLOCK:
        raise InputError(f"{path}: not a C3D file: {len(data)} bytes, shorter than the 512-byte header")
    if data[1] != 0x50:
        raise InputError(f"{path}: not a C3D file: byte 2 is 0x{data[1]:02x}, expected the C3D key 0x50")
    if data[0] < 2:
        raise InputError(f"{path}: C3D header: byte 1 (the parameter block) is {data[0]}, expected 2 or more")
    start = (data[0] - 1) * _BLOCK
    if start + 4 > len(data):
        raise InputError(f"{path}: C3D header: the parameter section (block {data[0]}) starts past the end of the "
                         f"file ({len(data)} bytes)")
    proc = data[start + 3]
    kind = _C3D_PROCESSORS.get(proc)
    if kind is None:
        raise InputError(f"{path}: C3D parameter section: processor type {proc}, expected 84 (Intel), 85 (DEC) "
                         f"or 86 (MIPS)")
    if kind == "MIPS":
        raise InputError(f"{path}: C3D processor type MIPS (big-endian) is not supported; expected an Intel or DEC "
                         f"file (most tools can convert it)")
    dec = kind == "DEC"
    words = np.frombuffer(data[:24], "<u2")
    floats = _c3d_floats(data[12:16] + data[20:24], dec)
    header = {"points": int(words[1]), "first": int(words[3]), "last": int(words[4]), "scale": floats[0],
              "data_start": int(words[8]), "analog_per_frame": int(words[9]), "rate": floats[1]}
    return _C3dLayout(dec, header, _c3d_groups(_Cursor(path, data, start + 4)))


def _c3d_groups(cur: _Cursor) -> dict[str, dict[str, _Param]]:
    """The groups of the parameter section: name -> parameter name -> value; as in ezc3d, a
    group's name is looked up at its lowest id, and a parameter given twice keeps the last."""
    names: dict[int, str] = {}
    params: dict[int, dict[str, _Param]] = {}
    while True:
        at = cur.pos
        n_name = cur.byte("a record's name length")
        if n_name == 0:
            break
        gid = cur.byte("a record's group id")
        if gid == 0:
            raise InputError(f"{cur.path}: C3D parameter section: the record at byte {at} has group id 0, expected "
                             f"a negative id (a group) or a positive one (a parameter of that group)")
        name = cur.take(abs(n_name), "a record's name").split(b"\0")[0].decode("latin-1")
        off_at = cur.pos
        offset = int(np.frombuffer(cur.take(2, f"the offset of {name!r}"), "<u2")[0])
        if gid < 0:
            _c3d_description(cur, name)
            names[-gid] = name
        else:
            params.setdefault(gid, {})[name] = _c3d_param(cur, name, at)
        if offset == 0:
            break
        if off_at + offset != cur.pos:
            raise InputError(f"{cur.path}: C3D parameter section: the record {name!r} at byte {at} points to the "
                             f"next one at byte {off_at + offset}, expected byte {cur.pos} (where it ends)")
    out: dict[str, dict[str, _Param]] = {}
    for gid in sorted(names):
        out.setdefault(names[gid], params.get(gid, {}))
    return out


def _c3d_description(cur: _Cursor, name: str) -> None:
    n = cur.byte(f"the description length of {name!r}")
    if n < 0:
        raise InputError(f"{cur.path}: C3D parameter section: {name!r} has a description length of {n}, expected "
                         f"0 to 127")
    cur.take(n, f"the description of {name!r}")


def _c3d_param(cur: _Cursor, name: str, at: int) -> _Param:
    kind = cur.byte(f"the type of {name!r}")
    ndim = cur.byte(f"the dimension count of {name!r}")
    if kind not in _C3D_TYPES:
        raise InputError(f"{cur.path}: C3D parameter {name!r} (byte {at}): type {kind}, expected -1 (text), "
                         f"1 (byte), 2 (integer) or 4 (float)")
    if not (0 <= ndim <= 7) or (kind == -1 and ndim == 0):
        raise InputError(f"{cur.path}: C3D parameter {name!r} (byte {at}): {ndim} dimensions, expected "
                         f"{'1' if kind == -1 else '0'} to 7")
    dims = tuple(cur.take(ndim, f"the dimensions of {name!r}"))
    count = math.prod(dims) if ndim else 1
    raw = cur.take(count * _C3D_TYPES[kind], f"the {count} values of {name!r}")
    _c3d_description(cur, name)
    return _Param(kind, dims, raw)


def _c3d_value(path: Path, lay: _C3dLayout, group: str, name: str, kinds: tuple[int, ...],
               default: float | None = None) -> float:
    """The first value of the numeric parameter GROUP:NAME (``default`` when it is absent)."""
    p = lay.groups.get(group, {}).get(name)
    if p is None:
        if default is None:
            raise InputError(f"{path}: C3D parameter {group}:{name} is missing")
        return default
    v = p.numbers(lay.dec)
    if p.kind not in kinds or v.size == 0:
        want = " or ".join({1: "a byte", 2: "an integer", 4: "a float"}[k] for k in kinds)
        raise InputError(f"{path}: C3D parameter {group}:{name}: expected {want} value, got "
                         f"{'none' if p.kind in kinds else f'type {p.kind}'}")
    if not math.isfinite(v[0]):
        raise InputError(f"{path}: C3D parameter {group}:{name}: {v[0]}, expected a finite number")
    return float(v[0])


def _c3d_count(path: Path, lay: _C3dLayout, group: str, name: str) -> int:
    """The number of values of GROUP:NAME, GROUP:NAME2, ... (as ezc3d concatenates them)."""
    total, i, key = 0, 1, name
    while key in lay.groups.get(group, {}):
        total += lay.groups[group][key].numbers(lay.dec).size
        i += 1
        key = f"{name}{i}"
    return total


def _c3d_sizes(path: Path, lay: _C3dLayout) -> tuple[int, int, int, int]:
    """(frames, points, analog channels, analog samples per frame) as ezc3d will read them."""
    if "POINT" not in lay.groups:
        raise InputError(f"{path}: C3D parameter section has no POINT group (no markers)")
    points = _c3d_value(path, lay, "POINT", "USED", (2,))
    if points < 1:
        raise InputError(f"{path}: C3D parameter POINT:USED is {points:g}, expected 1 or more markers")
    prate = _c3d_value(path, lay, "POINT", "RATE", (4,), 0.0)
    frames = _c3d_value(path, lay, "POINT", "FRAMES", (2, 4), 0.0)
    frames = frames % 65536 if frames < 0 else frames           # int16 -1 is 65535, as ezc3d reads it
    if frames == 0:
        h = lay.header
        first = h["first"] - 1 if h["first"] else 0
        last = h["last"] - 1 if h["last"] and h["first"] else h["last"]
        frames = last - first + 1
        if frames < 1:
            raise InputError(f"{path}: C3D header: first frame {h['first']}, last frame {h['last']}, expected "
                             f"last >= first (and no POINT:FRAMES given)")
    if frames > 2**31:
        raise InputError(f"{path}: C3D parameter POINT:FRAMES is {frames:g}, expected at most 2^31")
    analogs = sub = 0
    if "ANALOG" in lay.groups:
        analogs = int(_c3d_value(path, lay, "ANALOG", "USED", (2,), 0.0))
        arate = _c3d_value(path, lay, "ANALOG", "RATE", (4,), 0.0)
        if analogs < 0 or arate < 0 or prate < 0:
            raise InputError(f"{path}: C3D parameters ANALOG:USED {analogs}, ANALOG:RATE {arate:g}, POINT:RATE "
                             f"{prate:g}: expected numbers >= 0")
        _c3d_value(path, lay, "ANALOG", "GEN_SCALE", (4,), 1.0)
        sub = max(lay.header["analog_per_frame"], int(arate / prate) if prate >= 1 else 0)
        if sub > 65535:                              # ezc3d makes every frame's subframes, even with no channel
            raise InputError(f"{path}: C3D parameters ANALOG:RATE {arate:g} / POINT:RATE {prate:g}: {sub} analog "
                             f"samples per frame, expected at most 65535")
        for key, kinds in (("SCALE", (4,)), ("OFFSET", (2,))):
            if analogs and _c3d_count(path, lay, "ANALOG", key) < analogs:
                raise InputError(f"{path}: C3D parameter ANALOG:{key} has {_c3d_count(path, lay, 'ANALOG', key)} "
                                 f"values, expected one per channel (ANALOG:USED {analogs})")
            if analogs:
                _c3d_value(path, lay, "ANALOG", key, kinds)
    return int(frames), int(points), analogs, sub


def _c3d_check_layout(path: Path, lay: _C3dLayout, size: int) -> tuple[int, int]:
    """Refuse a C3D file whose declared data does not lie inside it; (frames, markers)."""
    frames, points, analogs, sub = _c3d_sizes(path, lay)
    scale = _c3d_value(path, lay, "POINT", "SCALE", (4,), -1.0)
    h_scale = lay.header["scale"]
    if not (math.isfinite(h_scale) and h_scale != 0 and scale != 0 and (scale < 0) == (h_scale < 0)):
        raise InputError(f"{path}: C3D scale factor: header {h_scale:g}, POINT:SCALE {scale:g}, expected two "
                         f"non-zero numbers of the same sign (negative: float data)")
    float_data = h_scale < 0
    per_frame = points * (16 if float_data else 8) + analogs * sub * (4 if float_data else 2)
    starts = [("the header's data block", lay.header["data_start"])]
    if "DATA_START" in lay.groups["POINT"]:
        starts.append(("POINT:DATA_START", _c3d_value(path, lay, "POINT", "DATA_START", (2,))))
    check_memory(f"{path}: C3D POINT:USED x frames",
                 frames * (points * _EZC3D_POINT_BYTES + sub * (_EZC3D_SUBFRAME_BYTES + analogs * _EZC3D_ANALOG_BYTES)),
                 f"{frames} frames of {points} markers and {analogs} x {sub} analog samples")
    for what, block in starts:
        _c3d_check_span(path, what, int(block), frames * per_frame, size,
                        f"{frames} frames of {points} markers and {analogs} x {sub} analog samples")
    if "ROTATION" in lay.groups:
        _c3d_check_rotations(path, lay, frames, size)
    return frames, points


def _c3d_check_span(path: Path, what: str, block: int, nbytes: int, size: int, of: str) -> None:
    if nbytes == 0:
        return                                       # nothing is read there
    if block < 2:
        raise InputError(f"{path}: C3D {what} is block {block}, expected 2 or more (after the header)")
    end = (block - 1) * _BLOCK + nbytes
    if end > size:
        raise InputError(f"{path}: C3D data: {of} from block {block} ({what}) need {end} bytes, the file has "
                         f"{size} (truncated, or wrong counts)")


def _c3d_check_rotations(path: Path, lay: _C3dLayout, frames: int, size: int) -> None:
    used = _c3d_value(path, lay, "ROTATION", "USED", (2,))
    block = _c3d_value(path, lay, "ROTATION", "DATA_START", (2,))
    if "RATIO" in lay.groups["ROTATION"]:
        ratio = _c3d_value(path, lay, "ROTATION", "RATIO", (2,))
    else:
        rates = (lay.header["rate"], _c3d_value(path, lay, "POINT", "RATE", (4,), 0.0))
        if not all(math.isfinite(r) and r > 0 for r in rates):
            raise InputError(f"{path}: C3D rotations need ROTATION:RATIO, or a point rate > 0 for ROTATION:RATE")
        ratio = max(_c3d_value(path, lay, "ROTATION", "RATE", (4,)) / r for r in rates)
    if not (0 <= used and 0 <= ratio <= 1000):
        raise InputError(f"{path}: C3D ROTATION:USED {used:g}, ratio {ratio:g}: expected USED >= 0 and a ratio of "
                         f"0 to 1000 rotation samples per frame")
    n = frames * math.ceil(max(ratio, 1))
    check_memory(f"{path}: C3D ROTATION:USED x frames", n * (32 + used * 200), f"{n} rotation samples")
    for what, b in (("ROTATION:DATA_START", block), ("the header's data block", lay.header["data_start"])):
        _c3d_check_span(path, what, int(b), n * int(used) * 68, size, f"{n} samples of {used:g} rotations")


def read_c3d(path: Path) -> tuple[np.ndarray, tuple[str, ...], str, float]:
    """(Z (F, M, 3) in the file's units with NaN gaps, names (M,), the POINT:UNITS text, fps) of a C3D
    file, after its layout is checked (:func:`_c3d_check_layout`); InputError naming the file."""
    data = read_bytes(path, "C3D file")
    lay = _c3d_layout(path, data)
    _, points = _c3d_check_layout(path, lay, len(data))
    c = _ezc3d_open(path)
    try:
        group = c.parameters().group("POINT")
        labels = tuple(str(s).strip() for s in c.pointNames())
        units = tuple(group.parameter("UNITS").valuesAsString()) if group.isParameter("UNITS") else ()
        fps = float(group.parameter("RATE").valuesAsDouble()[0])
        xyz = np.asarray(c.get_points(), dtype=np.float64)
        residuals = np.asarray(c.get_point_residuals(), dtype=np.float64)
    except Exception as exc:  # noqa: BLE001 - SWIG and C++ errors of every kind, a label not UTF-8
        raise InputError(f"{path}: not a readable C3D file ({_one_line(exc)})") from None
    if len(labels) < points:
        raise InputError(f"{path}: C3D parameter POINT:LABELS names {len(labels)} markers, POINT:USED is {points}")
    if not units:
        raise InputError(f"{path}: C3D parameter POINT:UNITS is missing, expected mm, cm or m")
    if xyz.ndim != 3 or xyz.shape[:2] != (4, points) or residuals.shape != (1,) + xyz.shape[1:]:
        raise InputError(f"{path}: not a readable C3D file (ezc3d gave points {xyz.shape} for {points} markers)")
    Z = xyz[:3].transpose(2, 1, 0).copy()
    gap = (residuals[0].T < 0) | (xyz[:3] == 0).all(axis=0).T | np.isnan(Z).any(axis=-1)
    Z[gap] = np.nan
    return Z, labels[:points], units[0], fps


def _ezc3d_open(path: Path):
    """ezc3d's reader of a C3D file whose layout :func:`_c3d_check_layout` accepted."""
    from ezc3d import ezc3d as ez

    try:
        return ez.c3d(str(path), ez.Options())
    except Exception as exc:  # noqa: BLE001 - ezc3d raises RuntimeError, OSError, ValueError, ...
        raise InputError(f"{path}: not a readable C3D file ({_one_line(exc)})") from None


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())[:200] or type(exc).__name__


def write_c3d(path: Path, Z: np.ndarray, names: tuple[str, ...], fps: float) -> None:
    """Write Z (F, M, 3) m (NaN gaps: residual -1) as a float C3D file in mm, atomically (ezc3d
    writes by path: a temporary file in the same folder, then renamed). ``fps`` checked by the
    caller."""
    import ezc3d

    F, M = Z.shape[:2]
    if not (1 <= F <= 65535 and 1 <= M <= 32767):
        raise InputError(f"{path}: a C3D file holds 1 to 65535 frames of 1 to 32767 markers, got {F} of {M} "
                         f"(write .npz or .csv)")
    long = [n for n in names if len(n.encode("utf-8")) > 255]
    if long:
        raise InputError(f"{path}: marker name {long[0][:60]!r}: over 255 bytes, the longest C3D label")
    missing = np.isnan(Z).any(axis=-1).T                 # (M, F)
    points = np.ones((4, M, F))
    points[:3] = (Z * 1000.0).transpose(2, 1, 0)
    points[:3, missing] = 0.0
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [fps]
    c["parameters"]["POINT"]["LABELS"]["value"] = list(names)
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    c["data"]["points"] = points
    c["data"]["meta_points"] = {"residuals": np.where(missing, -1.0, 0.0)[None],
                                "camera_masks": np.zeros((7, M, F), dtype=bool)}
    with atomic_path(path, suffix=".c3d") as tmp:
        c.write(str(tmp))
        if tmp.stat().st_size < 2 * _BLOCK:
            raise OSError(f"{path}: ezc3d wrote {tmp.stat().st_size} bytes, expected a C3D file")

