"""Mocap marker sequences: read and write NPZ, CSV, C3D and TRC.

A sequence is ``Z`` float64 (F, M, 3) in metres, NaN where a marker is missing (a gap), the
marker ``names`` (M,) and ``fps`` (frames per second). :func:`read_mocap` and :func:`write_mocap`
pick the format from the file's suffix:

- ``.npz``: ``markers`` float64 (F, M, 3) m, ``names`` (M,) strings, ``fps`` (one number).
- ``.csv``: a first line ``# fps=N``, a header ``frame,NAME.x,NAME.y,NAME.z,...`` and one row a
  frame, metres, empty cells for missing values (a name holding a comma is quoted).
- ``.c3d`` (read and written with ezc3d): names from ``POINT:LABELS`` (then ``LABELS2``, ... past
  255 markers), units from ``POINT:UNITS`` (mm, cm or m), fps from ``POINT:RATE``; a point with a
  negative residual, or with all three coordinates exactly 0, is a gap. Written as float C3D in
  mm, a gap as (0, 0, 0) with residual -1.
- ``.trc`` (the tab-separated text of Vicon, Motion Analysis and OpenSim): a line
  ``PathFileType 4 (X/Y/Z) NAME``, a line of header names (``DataRate CameraRate NumFrames
  NumMarkers Units ...``) and one of their values, ``Frame# Time NAME1 _ _ NAME2 ...``,
  ``_ _ X1 Y1 Z1 X2 ...``, optionally a blank line, then ``frame time x y z ...`` rows with empty
  cells for gaps. fps from ``DataRate``, units from ``Units`` (mm, cm or m). Written in mm.

In C3D and TRC a point with any coordinate missing is missing as a whole. Marker names follow
:func:`scape_core.io.markers.marker_name_problem` (printable text: ``"Left toe"``,
``"Subject:LASI"``, ``"*12"``), once per file, in every format.

Every malformed file gives one :class:`~scape_core.errors.InputError` line naming the file, the
field or line and what was expected. ezc3d trusts the sizes a C3D file declares (a wrong one can
crash it), so the header and the whole parameter section are walked and checked here first, and
the data the file declares must lie inside it, before ezc3d reads a byte.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scape_core.errors import InputError
from scape_core.io.files import atomic_path, atomic_write_text, load_npz, save_npz
from scape_core.validate import check_memory, read_bytes, read_text

#: the suffixes :func:`read_mocap` and :func:`write_mocap` know
MOCAP_SUFFIXES = (".npz", ".csv", ".c3d", ".trc")
#: length units of C3D and TRC files -> metres per unit
LENGTH_UNITS = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}


def read_mocap(path: str | Path) -> tuple[np.ndarray, tuple[str, ...], float]:
    """Read a marker sequence: (Z (F, M, 3) float64 m with NaN for missing, names (M,), fps).

    InputError naming the file and the field for: a missing file, a folder, a file that is not a
    readable file of its suffix's format, a missing field or column, ``fps`` that is not a
    finite number > 0, units other than mm, cm or m, names that are empty, repeated or have
    control characters, ragged rows, a value that is not a number, infinite coordinates, no
    frames, or no marker seen in any frame (a file whose every value is NaN). Gaps are allowed."""
    path = Path(path)
    readers = {".npz": _read_npz, ".csv": _read_csv, ".c3d": _read_c3d, ".trc": _read_trc}
    reader = readers.get(path.suffix.lower())
    if reader is None:
        raise InputError(f"{path}: unsupported marker file type {path.suffix!r}; allowed: {', '.join(MOCAP_SUFFIXES)}")
    markers, names, fps = reader(path)
    _check_sequence(path, markers, names, fps)
    return markers, names, fps


def write_mocap(path: str | Path, Z: np.ndarray, names: tuple[str, ...] | list[str], fps: float) -> None:
    """Write a marker sequence ``Z`` (F, M, 3) m (NaN = missing) with its ``names`` (M,) and
    ``fps``, atomically, in the format of the suffix (:data:`MOCAP_SUFFIXES`).

    InputError for a suffix not in :data:`MOCAP_SUFFIXES`, ``Z`` not (F, M, 3), names that
    :func:`read_mocap` would refuse, or infinite coordinates; for C3D and TRC also for ``fps``
    that is not a finite number > 0 and (C3D) more than 65535 frames or 32767 markers."""
    path = Path(path)
    names = tuple(names)
    Z = np.asarray(Z, dtype=np.float64)
    if Z.ndim != 3 or Z.shape[1:] != (len(names), 3):
        raise InputError(f"{path}: markers must be (frames, {len(names)}, 3), got {Z.shape}")
    writers = {".npz": _write_npz, ".csv": _write_csv, ".c3d": _write_c3d, ".trc": _write_trc}
    writer = writers.get(path.suffix.lower())
    if writer is None:
        raise InputError(f"{path}: unsupported marker file type {path.suffix!r}; allowed: {', '.join(MOCAP_SUFFIXES)}")
    _check_mocap_names(path, names)
    if np.isinf(Z).any():
        raise InputError(f"{path}: marker coordinates must be finite or NaN (missing)")
    writer(path, Z, names, fps)


# ============================================================================ checks of every format
def _check_sequence(path: Path, markers: np.ndarray, names: tuple[str, ...], fps: float) -> None:
    if not (np.isfinite(fps) and fps > 0):
        raise InputError(f"{path}: fps must be a finite number > 0, got {fps}")
    if markers.ndim != 3 or markers.shape[2] != 3:
        raise InputError(f"{path}: markers must be (frames, markers, 3), got {markers.shape}")
    if markers.shape[1] != len(names):
        raise InputError(f"{path}: markers has {markers.shape[1]} markers, names has {len(names)}")
    if markers.shape[0] == 0 or markers.shape[1] == 0:
        raise InputError(f"{path}: markers: {markers.shape[0]} frames of {markers.shape[1]} markers, expected "
                         f"at least one of each")
    _check_mocap_names(path, names)
    if np.isinf(markers).any():
        raise InputError(f"{path}: marker coordinates must be finite or NaN (missing)")
    if np.isnan(markers).all():
        raise InputError(f"{path}: markers: every value is NaN (no marker seen in any frame)")


def _check_mocap_names(path: Path, names: tuple[str, ...]) -> None:
    from scape_core.io.markers import marker_name_problem

    for n in names:
        why = marker_name_problem(n)
        if why is not None:
            raise InputError(f"{path}: marker name {str(n)[:60]!r}: {why}")
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise InputError(f"{path}: marker name(s) {', '.join(repr(n[:60]) for n in dup[:5])} given more than once")


def _check_rate(path: Path, fps: float) -> float:
    try:
        fps = float(fps)
    except (TypeError, ValueError):
        fps = math.nan
    if not (math.isfinite(fps) and fps > 0):
        raise InputError(f"{path}: fps must be a finite number > 0, got {fps}")
    return fps


def _is_number(v: str) -> bool:
    try:
        float(v)
    except ValueError:
        return False
    return True


def _unit_scale(path: Path, field: str, raw: str) -> float:
    """Metres per unit for a units field ``raw`` (mm, cm, m; case and padding ignored)."""
    scale = LENGTH_UNITS.get(raw.strip().lower())
    if scale is None:
        raise InputError(f"{path}: {field}: units {raw.strip()[:20]!r}, expected mm, cm or m")
    return scale


# ============================================================================ NPZ
def _read_npz(path: Path) -> tuple[np.ndarray, tuple[str, ...], float]:
    d = load_npz(path, required=("markers", "names", "fps"))
    m, n, f = d["markers"], d["names"], d["fps"]
    if m.dtype.kind not in "fiu":
        raise InputError(f"{path}: field markers has type {m.dtype}, expected float (frames, markers, 3)")
    if n.ndim != 1 or n.dtype.kind != "U":
        raise InputError(f"{path}: field names: expected a 1-D array of strings, got {n.dtype} {n.shape}")
    if f.size != 1 or f.dtype.kind not in "fiu":
        raise InputError(f"{path}: field fps: expected one number, got {f.dtype} {f.shape}")
    check_memory(f"{path}: field markers", 8.0 * m.size, f"{m.size} marker coordinates")
    return m.astype(np.float64), tuple(str(x) for x in n), float(f.reshape(()))


def _write_npz(path: Path, Z: np.ndarray, names: tuple[str, ...], fps: float) -> None:
    save_npz(path, markers=Z, names=np.array(list(names)), fps=np.array(float(fps)))


# ============================================================================ CSV
def _read_csv(path: Path) -> tuple[np.ndarray, tuple[str, ...], float]:
    text = read_text(path, "mocap CSV file")
    check_memory(str(path), 40.0 * len(text), f"reading a {len(text)}-byte CSV file")
    try:
        rows = [r for r in csv.reader(io.StringIO(text, newline=""))]
    except csv.Error as exc:
        raise InputError(f"{path}: not a readable CSV file ({exc})") from None
    if len(rows) < 3 or not rows[0] or not rows[0][0].startswith("# fps="):
        raise InputError(f"{path}: expected a first line '# fps=N', a header 'frame,NAME.x,...' and data rows")
    raw = rows[0][0].split("=", 1)[1].strip()
    try:
        fps = float(raw)
    except ValueError:
        raise InputError(f"{path}: line 1: fps {raw[:40]!r} is not a number, expected '# fps=N' with N > 0") from None
    if len(rows[0]) != 1 or not (np.isfinite(fps) and fps > 0):
        raise InputError(f"{path}: line 1: fps must be a finite number > 0, expected '# fps=N', got "
                         f"{','.join(rows[0])[:40]!r}")
    if not rows[1] or rows[1][0] != "frame":
        raise InputError(f"{path}: line 2: header must start with 'frame', then NAME.x, NAME.y, NAME.z per marker")
    header = rows[1][1:]
    bad = len(header) % 3 or any(not h.endswith("." + "xyz"[i % 3]) or h[:-2] != header[i - i % 3][:-2]
                                 for i, h in enumerate(header))
    if bad or not header:
        raise InputError(f"{path}: line 2: header must be frame followed by NAME.x, NAME.y, NAME.z per marker")
    names = tuple(h[:-2] for h in header[::3])
    width = 1 + len(header)
    data = np.empty((len(rows) - 2, len(header)), np.float64)
    for i, r in enumerate(rows[2:]):
        line = i + 3
        if len(r) != width:
            raise InputError(f"{path}: line {line}: {len(r)} values, the header names {width} columns")
        try:
            frame = float(r[0])
            data[i] = [float(v) if v.strip() != "" else np.nan for v in r[1:]]
        except ValueError:
            cell = next((v for v in r if v.strip() != "" and not _is_number(v)), "")
            raise InputError(f"{path}: line {line}: value {cell[:40]!r} is not a number (empty cells are "
                             f"missing values)") from None
        if not (np.isfinite(frame) and frame == int(frame)):
            raise InputError(f"{path}: line {line}: frame {r[0][:40]!r}, expected an integer frame number")
    return data.reshape(len(data), len(names), 3), names, fps


def _write_csv(path: Path, Z: np.ndarray, names: tuple[str, ...], fps: float) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([f"# fps={fps:g}"])
    w.writerow(["frame"] + [f"{n}.{a}" for n in names for a in "xyz"])
    for f, row in enumerate(Z.reshape(len(Z), -1)):
        w.writerow([f] + ["" if np.isnan(v) else f"{v:.6f}" for v in row])
    atomic_write_text(path, buf.getvalue())


# ============================================================================ TRC
#: the header fields a TRC file must have (line 2 names them, line 3 gives their values)
_TRC_FIELDS = ("DataRate", "NumFrames", "NumMarkers", "Units")
_TRC_HEADER = ("DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units", "OrigDataRate", "OrigDataStartFrame",
               "OrigNumFrames")


def _read_trc(path: Path) -> tuple[np.ndarray, tuple[str, ...], float]:
    text = read_text(path, "TRC file")
    check_memory(str(path), 40.0 * len(text), f"reading a {len(text)}-byte TRC file")
    lines = [ln.removesuffix("\r") for ln in text.split("\n")]
    while lines and not lines[-1].strip():
        lines.pop()
    if len(lines) < 5 or not lines[0].startswith("PathFileType"):
        raise InputError(f"{path}: expected a TRC file: a first line 'PathFileType<TAB>4<TAB>(X/Y/Z)<TAB>NAME', "
                         f"two header lines, the marker names and the X1 Y1 Z1 ... line")
    fields = _trc_header(path, lines[1], lines[2])
    fps = _trc_number(path, "DataRate", fields["DataRate"])
    if not (math.isfinite(fps) and fps > 0):
        raise InputError(f"{path}: line 3: DataRate {fields['DataRate'][:20]!r}, expected a finite number > 0")
    n_frames = _trc_count(path, "NumFrames", fields["NumFrames"], 0)
    n_markers = _trc_count(path, "NumMarkers", fields["NumMarkers"], 1)
    scale = _unit_scale(path, "line 3: Units", fields["Units"])
    names = _trc_names(path, lines[3], n_markers)
    _trc_axes(path, lines[4], n_markers)
    body = lines[5:]
    if body and not body[0].strip():
        body = body[1:]
    first = len(lines) - len(body) + 1     # the line number of the first data row
    if len(body) != n_frames:
        raise InputError(f"{path}: NumFrames is {n_frames}, the file has {len(body)} data rows (from line {first})")
    check_memory(f"{path}: NumFrames x NumMarkers", 8.0 * 3 * n_frames * n_markers,
                 f"{n_frames} frames of {n_markers} markers")
    Z = np.empty((n_frames, n_markers * 3), np.float64)
    for i, line in enumerate(body):
        Z[i] = _trc_row(path, first + i, line, n_markers)
    Z = Z.reshape(n_frames, n_markers, 3) * scale
    Z[np.isnan(Z).any(axis=-1)] = np.nan
    return Z, names, fps


def _trc_header(path: Path, keys_line: str, values_line: str) -> dict[str, str]:
    keys = [k.strip() for k in keys_line.split("\t")]
    values = [v.strip() for v in values_line.split("\t")]
    missing = [k for k in _TRC_FIELDS if k not in keys]
    if missing:
        raise InputError(f"{path}: line 2: header names lack {', '.join(missing)}; expected "
                         f"{' '.join(_TRC_HEADER)}")
    out = {}
    for k in _TRC_FIELDS:
        j = keys.index(k)
        if j >= len(values):
            raise InputError(f"{path}: line 3: no value for {k} (column {j + 1}); the line has {len(values)} values")
        out[k] = values[j]
    return out


def _trc_number(path: Path, field: str, raw: str) -> float:
    try:
        return float(raw)
    except ValueError:
        raise InputError(f"{path}: line 3: {field} {raw[:20]!r} is not a number") from None


def _trc_count(path: Path, field: str, raw: str, low: int) -> int:
    v = _trc_number(path, field, raw)
    if not (math.isfinite(v) and v == int(v) and v >= low):
        raise InputError(f"{path}: line 3: {field} {raw[:20]!r}, expected an integer >= {low}")
    return int(v)


def _trc_names(path: Path, line: str, n_markers: int) -> tuple[str, ...]:
    cells = line.split("\t")
    if len(cells) < 2 or cells[0].strip() != "Frame#" or cells[1].strip() != "Time":
        raise InputError(f"{path}: line 4: expected 'Frame#<TAB>Time' then each marker name followed by two "
                         f"empty cells")
    rest = cells[2:]
    while len(rest) > 3 * n_markers and rest[-1].strip() == "":
        rest.pop()                                   # trailing tabs
    names = []
    for j, c in enumerate(rest):
        if c.strip() == "":
            continue
        if j % 3:
            raise InputError(f"{path}: line 4: marker name {c.strip()[:40]!r} in column {j + 3}; each name is "
                             f"followed by two empty cells (the Y and Z columns)")
        names.append(c.strip())
    if len(names) != n_markers or len(rest) > 3 * n_markers:
        raise InputError(f"{path}: line 4: {len(names)} marker names in {len(rest)} columns, NumMarkers is "
                         f"{n_markers} (expected {3 * n_markers} columns)")
    return tuple(names)


def _trc_axes(path: Path, line: str, n_markers: int) -> None:
    cells = line.split("\t")
    labels = [c.strip() for c in cells[2:]]
    while labels and labels[-1] == "":
        labels.pop()
    if len(cells) < 2 or cells[0].strip() or cells[1].strip() or len(labels) != 3 * n_markers \
            or any(not lab for lab in labels):
        raise InputError(f"{path}: line 5: expected two empty cells then X1 Y1 Z1 ... for {n_markers} markers "
                         f"({3 * n_markers} labels), got {len(labels)}")


def _trc_row(path: Path, line_no: int, line: str, n_markers: int) -> list[float]:
    cells = line.split("\t")
    width = 2 + 3 * n_markers
    if len(cells) > width and not any(c.strip() for c in cells[width:]):
        cells = cells[:width]                        # trailing tabs
    if len(cells) != width:
        raise InputError(f"{path}: line {line_no}: {len(cells)} columns, expected {width} (Frame#, Time and X, Y, "
                         f"Z of {n_markers} markers)")
    try:
        frame, time = float(cells[0]), float(cells[1])
        values = [float(v) if v.strip() != "" else math.nan for v in cells[2:]]
    except ValueError:
        cell = next((v for v in cells if v.strip() != "" and not _is_number(v)), cells[0])
        raise InputError(f"{path}: line {line_no}: value {cell[:40]!r} is not a number (empty cells are "
                         f"missing values)") from None
    if not (math.isfinite(frame) and frame == int(frame)):
        raise InputError(f"{path}: line {line_no}: Frame# {cells[0][:40]!r}, expected an integer frame number")
    if not math.isfinite(time):
        raise InputError(f"{path}: line {line_no}: Time {cells[1][:40]!r}, expected a finite number")
    return values


def _write_trc(path: Path, Z: np.ndarray, names: tuple[str, ...], fps: float) -> None:
    fps = _check_rate(path, fps)
    F, M = Z.shape[:2]
    rate = repr(fps)
    label = path.name if path.name.isprintable() and "\t" not in path.name else "markers.trc"
    lines = [f"PathFileType\t4\t(X/Y/Z)\t{label}", "\t".join(_TRC_HEADER),
             "\t".join([rate, rate, str(F), str(M), "mm", rate, "1", str(F)]),
             "\t".join(["Frame#", "Time"] + [c for n in names for c in (n, "", "")]),
             "\t".join(["", ""] + [f"{a}{i + 1}" for i in range(M) for a in "XYZ"]), ""]
    mm = Z * 1000.0
    mm[np.isnan(mm).any(axis=-1)] = np.nan
    for f, row in enumerate(mm.reshape(F, -1)):
        lines.append("\t".join([str(f + 1), f"{f / fps:.10g}"] + ["" if np.isnan(v) else f"{v:.6f}" for v in row]))
    atomic_write_text(path, "\n".join(lines) + "\n")


# ============================================================================ C3D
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


def _read_c3d(path: Path) -> tuple[np.ndarray, tuple[str, ...], float]:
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
    scale = _unit_scale(path, "C3D parameter POINT:UNITS", units[0])
    if xyz.ndim != 3 or xyz.shape[:2] != (4, points) or residuals.shape != (1,) + xyz.shape[1:]:
        raise InputError(f"{path}: not a readable C3D file (ezc3d gave points {xyz.shape} for {points} markers)")
    Z = xyz[:3].transpose(2, 1, 0) * scale
    gap = (residuals[0].T < 0) | (xyz[:3] == 0).all(axis=0).T | np.isnan(Z).any(axis=-1)
    Z[gap] = np.nan
    return Z, labels[:points], fps


def _ezc3d_open(path: Path):
    """ezc3d's reader of a C3D file whose layout :func:`_c3d_check_layout` accepted."""
    from ezc3d import ezc3d as ez

    try:
        return ez.c3d(str(path), ez.Options())
    except Exception as exc:  # noqa: BLE001 - ezc3d raises RuntimeError, OSError, ValueError, ...
        raise InputError(f"{path}: not a readable C3D file ({_one_line(exc)})") from None


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())[:200] or type(exc).__name__


def _write_c3d(path: Path, Z: np.ndarray, names: tuple[str, ...], fps: float) -> None:
    import ezc3d

    fps = _check_rate(path, fps)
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

