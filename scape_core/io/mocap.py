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
field or line and what was expected; a C3D file is checked before ezc3d reads a byte of it
(:mod:`scape_core.io.c3d`).
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from scape_core.errors import InputError
from scape_core.io.files import atomic_write_text, load_npz, save_npz
from scape_core.validate import check_memory, read_text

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


# ============================================================================ C3D (scape_core.io.c3d)
def _read_c3d(path: Path) -> tuple[np.ndarray, tuple[str, ...], float]:
    from scape_core.io.c3d import read_c3d

    Z, names, units, fps = read_c3d(path)
    return Z * _unit_scale(path, "C3D parameter POINT:UNITS", units), names, fps


def _write_c3d(path: Path, Z: np.ndarray, names: tuple[str, ...], fps: float) -> None:
    from scape_core.io.c3d import write_c3d

    write_c3d(path, Z, names, _check_rate(path, fps))
