"""Fuzzing every file reader: random bytes, truncations, byte flips and inserts of a valid file,
token swaps in text files, and files of the right structure with wrong types, NaN, inf and huge
counts. Each call must return a valid result or raise InputError (one line); any other
exception, or a call that runs past TIME_LIMIT_S, fails the test.

The default set runs FAST_EXAMPLES inputs per reader (deterministic: ``derandomize``, no example
database, so no ``.hypothesis`` folder); the ``slow`` set (``pytest -m slow
tests/test_fuzz_readers.py``) runs SLOW_EXAMPLES per reader, at least 10,000 inputs in all,
counted in :data:`CALLS` and checked by the last test of the file.

Readers owned elsewhere (rig, scenario, thresholds, model, TOML settings) are fuzzed the same way.
"""

from __future__ import annotations

import collections
import contextlib
import io
import json
import math
import re
import signal
import shutil
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from hypothesis.configuration import set_hypothesis_home_dir

# hypothesis keeps caches (constants, unicode tables) even without an example database: keep
# them out of the repository
set_hypothesis_home_dir(Path(tempfile.gettempdir()) / "scape-testbed-hypothesis")

from scape_core.errors import InputError

REPO = Path(__file__).resolve().parents[1]
FAST_EXAMPLES = 30
SLOW_EXAMPLES = 700
TIME_LIMIT_S = 10
SLOW_TOTAL_MIN = 10_000
#: (set, reader) -> calls made
CALLS: collections.Counter = collections.Counter()

COMMON = dict(derandomize=True, database=None, deadline=None, print_blob=False,
              suppress_health_check=list(HealthCheck),
              phases=(Phase.explicit, Phase.generate))  # no shrinking: a failure reports its input as found


class ReaderTimeout(BaseException):
    """A reader ran past TIME_LIMIT_S (a BaseException, so no reader's ``except Exception`` eats it)."""


@contextlib.contextmanager
def time_guard(seconds: float):
    def expire(signum, frame):
        raise ReaderTimeout(f"reader still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


# ============================================================================ generic mutations
WEIRD_TOKENS = ["nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e999", "-1e999", "-1", "0", "1e308", "-0",
                "99999999999999999999", "18446744073709551617", "4294967295", "2147483648", "1.5", "0.0",
                '"x"', '""', "[]", "{}", "[1, 2]", "true", "false", "null", "", " ", "\t", "\x00", "\x7f", "é",
                "\u2028", "abc", ",", ";", "=", "#", "[", "]", "{", "}", '"', "'", "\\", "\n", "\r\n"]


def _flip(seed: bytes, edits: list[tuple[int, int]]) -> bytes:
    b = bytearray(seed)
    for i, v in edits:
        b[i % len(b)] = v
    return bytes(b)


def byte_mutations(seed: bytes) -> st.SearchStrategy[bytes]:
    """Random bytes, truncations, byte flips (biased to the start, where headers are), inserts."""
    n = len(seed)
    head = min(n, 512)
    pos = st.one_of(st.integers(0, head - 1), st.integers(0, n - 1))
    return st.one_of(
        st.binary(max_size=2048),
        st.integers(0, n - 1).map(lambda k: seed[:k]),
        st.lists(st.tuples(pos, st.integers(0, 255)), min_size=1, max_size=8).map(lambda e: _flip(seed, e)),
        st.tuples(st.integers(0, n), st.binary(min_size=1, max_size=64)).map(lambda t: seed[:t[0]] + t[1] + seed[t[0]:]),
        st.tuples(st.integers(0, n), st.integers(1, 256)).map(lambda t: seed[:t[0]] + seed[t[0] + t[1]:]),
    )


_TOKEN = re.compile(r"[^\s,=\[\]{}:;\"']+")


def token_mutations(seed: bytes) -> st.SearchStrategy[bytes]:
    """A text file with 1-4 of its tokens (numbers, names, keywords) swapped for weird ones."""
    text = seed.decode("utf-8")
    spans = [m.span() for m in _TOKEN.finditer(text)]

    def apply(edits):
        out = text
        for (i, tok) in sorted(edits, key=lambda e: -spans[e[0] % len(spans)][0]):
            a, b = spans[i % len(spans)]
            out = out[:a] + tok + out[b:]
        return out.encode("utf-8", "surrogatepass")

    tok = st.one_of(st.sampled_from(WEIRD_TOKENS), st.text(max_size=6))
    return st.lists(st.tuples(st.integers(0, len(spans) - 1), tok), min_size=1, max_size=4).map(apply)


#: values of the wrong type, non-finite, huge or empty, for structure-aware mutations
WEIRD_VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(-2**70, 2**70),
    st.sampled_from([0, -1, 1, 3, 2**31, 2**32 + 1, 2**63, 10**30, 10**400]),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -0.0]),
    st.text(max_size=12), st.sampled_from(["", " ", "nan", "scape-scan/1", "scape-markers/1", "mean", "camera"]),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=5),
    st.lists(st.integers(-5, 2**40), max_size=5),
    st.sampled_from([[], {}, [[]], [[1, 2], [3]], [[1, 2, 3]] * 4, [[2**31, 2**31]], [[10**9, 10**9]]]),
    st.dictionaries(st.text(max_size=6), st.one_of(st.integers(), st.floats(), st.text(max_size=4)), max_size=3),
)


def _paths(obj: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:6]):
            out += _paths(v, prefix + (i,))
    return out


def _set(obj: Any, path: tuple, value: Any, delete: bool) -> Any:
    if not path:
        return value
    obj = json.loads(json.dumps(obj))  # a copy
    cur = obj
    for k in path[:-1]:
        cur = cur[k]
    if delete:
        del cur[path[-1]]
    else:
        cur[path[-1]] = value
    return obj


def structure_mutations(seed_obj: Any, dump: Callable[[Any], bytes]) -> st.SearchStrategy[bytes]:
    """The parsed seed with 1-3 values (anywhere in the tree) replaced by weird ones or deleted."""
    paths = _paths(seed_obj)

    def apply(edits):
        obj = seed_obj
        for i, value, delete in edits:
            cands = _paths(obj)
            p = cands[i % len(cands)] if cands else ()
            try:
                obj = _set(obj, p, value, delete and bool(p))
            except (KeyError, IndexError, TypeError):
                pass
        return dump(obj)

    return st.lists(st.tuples(st.integers(0, max(len(paths) - 1, 0)), WEIRD_VALUES, st.booleans()),
                    min_size=1, max_size=3).map(apply)


def dump_json(obj: Any) -> bytes:
    return json.dumps(obj, allow_nan=True).encode("utf-8", "surrogatepass")


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v if x is not None) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {_toml_value(x)}" for k, x in v.items() if x is not None) + "}"
    return '"?"'


def dump_toml(obj: Any) -> bytes:
    """TOML of a tree of dicts, lists and scalars: every top-level key as ``key = value`` with
    inline tables (None values dropped; a non-table top level as one key)."""
    if not isinstance(obj, dict):
        obj = {"value": obj}
    lines = [f"{json.dumps(str(k))} = {_toml_value(v)}" for k, v in obj.items() if v is not None]
    return ("\n".join(lines) + "\n").encode("utf-8", "surrogatepass")


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, arr, allow_pickle=False)
    return buf.getvalue()


def _npy_huge(shape: tuple, descr: str = "<f8") -> bytes:
    """A .npy member whose header claims ``shape`` with almost no data behind it."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": shape})
    return buf.getvalue() + b"\0" * 64


def make_npz(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for name, data in members.items():
            zf.writestr(zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)), data)
    return buf.getvalue()


_POOL = [0.0, 1.0, -1.0, 2.0, 0.5, 3.0, math.nan, math.inf, -math.inf, 1e308, -1e308, 2.0**31, 2.0**63, 1e-320]


@st.composite
def weird_arrays(draw) -> np.ndarray:
    dtype = draw(st.sampled_from(["<f8", "<f4", ">f8", "<i8", "<i4", ">i4", "|u1", "|b1", "<U5", "|S3", "<c16",
                                  "<f2", "<M8[s]", "<u8"]))
    shape = tuple(draw(st.lists(st.sampled_from([0, 1, 2, 3, 4, 7, 9, 16]), max_size=4)))
    size = int(np.prod(shape)) if shape else 1
    if size > 4096:
        shape, size = (size % 97,), size % 97
    vals = np.array(draw(st.lists(st.sampled_from(_POOL), min_size=size, max_size=size)), np.float64).reshape(shape)
    if dtype.startswith("<M8"):
        return np.zeros(shape, dtype)
    with np.errstate(all="ignore"):
        if dtype[1] in "US":
            return vals.astype(str).astype(dtype)
        return vals.astype(dtype)


def npz_mutations(seed: dict[str, np.ndarray]) -> st.SearchStrategy[bytes]:
    """The seed's arrays with 1-3 of them replaced by weird arrays, deleted, or given a header
    that claims a huge shape; plus an unexpected member."""
    names = sorted(seed)

    def apply(edits):
        members = {k: _npy(v) for k, v in seed.items()}
        for i, op, arr, huge in edits:
            name = names[i % len(names)]
            if op == "replace":
                members[name] = _npy(arr)
            elif op == "delete":
                members.pop(name, None)
            elif op == "huge":
                members[name] = _npy_huge(huge, str(seed[name].dtype.str) if seed[name].dtype.kind != "O" else "<f8")
            else:
                members["extra"] = _npy(arr)
        return make_npz(members)

    huge_shapes = st.sampled_from([(10**12,), (2**31, 2**31), (10**6, 10**6, 3), (0, 10**18), (3, 10**9)])
    return st.lists(st.tuples(st.integers(0, len(names) - 1), st.sampled_from(["replace", "delete", "huge", "add"]),
                              weird_arrays(), huge_shapes), min_size=1, max_size=3).map(apply)


def all_mutations(seed: bytes, *more: st.SearchStrategy[bytes]) -> st.SearchStrategy[bytes]:
    return st.one_of(byte_mutations(seed), *more)


# ============================================================================ PLY generator
_PLY_TYPE_NAMES = ["char", "uchar", "short", "ushort", "int", "uint", "float", "double", "int8", "uint8", "int16",
                   "uint16", "int32", "uint32", "float32", "float64"]
_PLY_CODES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _encode(value: float, code: str, endian: str) -> bytes:
    with np.errstate(all="ignore"):
        if code[0] in "iu":
            info = np.iinfo(np.dtype(code))
            v = 0 if not math.isfinite(value) else int(max(info.min, min(info.max, value)))
            return np.array([v], endian + code).tobytes()
        return np.array([value], endian + code).tobytes()


def _text(value: float, code: str) -> str:
    if code[0] in "iu":
        return str(int(value)) if math.isfinite(value) and abs(value) < 1e20 else repr(value)
    return repr(value)


@st.composite
def ply_files(draw, scan_props: bool = False) -> bytes:
    """A PLY of the right structure: random format, types, counts (sometimes huge or wrong),
    values (NaN, inf, out of range), face lists (any length, any index), optionally cut or padded."""
    fmt = draw(st.sampled_from(["ascii", "binary_little_endian", "binary_big_endian"]))
    endian = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(fmt, "")
    names = ["x", "y", "z"] + (["nx", "ny", "nz", "head_id", "confidence", "row", "col", "range"] if scan_props else
                               draw(st.lists(st.sampled_from(["nx", "ny", "nz", "red", "quality", "x"]), max_size=3)))
    if draw(st.booleans()):
        names = draw(st.permutations(names))[:draw(st.integers(1, len(names)))]
    types = [draw(st.sampled_from(_PLY_TYPE_NAMES)) for _ in names]
    n_real = draw(st.integers(0, 6))
    n_decl = draw(st.one_of(st.just(n_real), st.integers(0, 8), st.sampled_from([2**31, 2**32 + 1, 10**12, 10**18])))
    value = st.one_of(st.floats(-10, 10), st.sampled_from([0.0, 1.0, 2.0, 5.0, -1.0, 300.0, math.nan, math.inf,
                                                           -math.inf, 1e39, 2.0**31]))
    rows = [[draw(value) for _ in names] for _ in range(n_real)]
    faces = draw(st.lists(st.lists(st.integers(-2, n_real + 2), min_size=0, max_size=5), max_size=4))
    m_decl = draw(st.one_of(st.just(len(faces)), st.integers(0, 6), st.sampled_from([2**32, 10**15])))
    with_faces = draw(st.booleans())
    ctype = draw(st.sampled_from(["uchar", "uchar", "int", "uint", "ushort", "char"]))
    itype = draw(st.sampled_from(["int", "int", "uint", "short", "uchar", "float"]))
    lname = draw(st.sampled_from(["vertex_indices", "vertex_indices", "vertex_index", "corners"]))
    head = ["ply", f"format {fmt} 1.0", f"element vertex {n_decl}"] + [f"property {t} {n}" for t, n in zip(types, names)]
    if with_faces:
        head += [f"element face {m_decl}", f"property list {ctype} {itype} {lname}"]
    head.append("end_header")
    out = ("\n".join(head) + "\n").encode()
    if fmt == "ascii":
        body = "".join(" ".join(_text(v, _PLY_CODES[t]) for v, t in zip(r, types)) + "\n" for r in rows)
        if with_faces:
            body += "".join(" ".join([str(len(f))] + [str(i) for i in f]) + "\n" for f in faces)
        out += body.encode()
    else:
        out += b"".join(_encode(v, _PLY_CODES[t], endian) for r in rows for v, t in zip(r, types))
        if with_faces:
            for f in faces:
                out += _encode(len(f), _PLY_CODES[ctype], endian)
                out += b"".join(_encode(i, _PLY_CODES[itype], endian) for i in f)
    tail = draw(st.sampled_from(["", "", "cut", "pad"]))
    if tail == "cut" and len(out) > 1:
        out = out[:draw(st.integers(0, len(out) - 1))]
    elif tail == "pad":
        out += draw(st.binary(min_size=1, max_size=16))
    return out


# ============================================================================ seeds
def _tetra():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return V, F


def _scan():
    from scape_core.io.scan import Scan

    rng = np.random.default_rng(0)
    shapes = [(3, 4), (2, 3)]
    parts = []
    for h, (R, C) in enumerate(shapes):
        cells = rng.choice(R * C, size=3, replace=False)
        r, c = np.divmod(cells, C)
        parts.append((h, r, c))
    grids = []
    for h, (R, C) in enumerate(shapes):
        g = np.full((R, C), np.nan, np.float32)
        _, r, c = parts[h]
        g[r, c] = [1.5, 1.75, 2.0]
        grids.append(g)
    n = 6
    v = rng.normal(size=(n, 3))
    return Scan(points=rng.normal(size=(n, 3)), normals=v / np.linalg.norm(v, axis=1, keepdims=True),
                head_id=np.repeat([0, 1], 3).astype(np.uint8), confidence=np.linspace(0, 1, n).astype(np.float32),
                grid_index=np.concatenate([np.column_stack([r, c]) for _, r, c in parts]).astype(np.int32),
                range_grids=tuple(grids), head_names=("front", "back"), rig_name="fuzz",
                settings={"rig": {"name": "fuzz", "heads": [{"name": "front", "kind": "camera",
                                                             "position": [0.0, -2.0, 1.0]}]}, "seed": 1})


def _model():
    from scape_core.model.scape_model import ScapeModel

    V, F = _tetra()
    return ScapeModel(template_vertices=V, faces=F, face_parts=np.array([0, 0, 1, 1]), root=0,
                      part_parent=np.array([-1, 0]), joint_parent=np.array([0]), joint_child=np.array([1]),
                      joint_centres=np.zeros((1, 3)), triangle_joints=np.zeros((4, 2), np.int64),
                      regression=np.zeros((4, 9, 7)), marker_map={"a": 1, "Left toe": 2})


@dataclass
class Seeds:
    """Valid files of every reader, made once per module."""

    ply_binary: bytes
    ply_ascii: bytes
    ply_big: bytes
    obj: bytes
    off: bytes
    stl: bytes
    stl_ascii: bytes
    scan_ply: bytes
    scan_json: bytes
    markers_plain: bytes
    markers_wrapped: bytes
    mocap_npz: dict
    mocap_csv: bytes
    mocap_c3d: bytes
    mocap_trc: bytes
    marker_map: bytes
    json_doc: bytes
    npz: dict
    rig: bytes
    scenario: bytes
    thresholds: bytes
    model: dict
    reg_toml: bytes


def _bytes(x: str | bytes) -> bytes:
    return x.encode() if isinstance(x, str) else x


@pytest.fixture(scope="module")
def seeds(tmp_path_factory) -> Seeds:
    return make_seeds(tmp_path_factory.mktemp("seeds"))


def make_seeds(d: Path) -> Seeds:
    import trimesh

    from scape_core.io.files import load_npz
    from scape_core.io.markers import write_markers
    from scape_core.io.mesh import save_ply
    from scape_core.registration.config import RegistrationConfig
    from scape_sim.config import to_dict
    from scape_sim.mocap import save_mocap
    from scape_sim.regression import QUICKSTART_THRESHOLDS
    from scape_sim.scanner.rig import RIGS_DIR

    V, F = _tetra()
    save_ply(d / "m.ply", V, F, vertex_attributes={"quality": np.arange(4, dtype=np.float32)})
    mesh = trimesh.Trimesh(V, F, process=False)
    ascii_ply = mesh.export(file_type="ply", encoding="ascii")
    big = (b"ply\nformat binary_big_endian 1.0\nelement vertex 4\nproperty double x\nproperty double y\n"
           b"property double z\nproperty float nx\nproperty float ny\nproperty float nz\nend_header\n")
    vd = np.empty(4, [(k, ">f8") for k in "xyz"] + [(k, ">f4") for k in ("nx", "ny", "nz")])
    for i, k in enumerate("xyz"):
        vd[k] = V[:, i]
    vd["nx"], vd["ny"], vd["nz"] = 0, 0, 1
    scan = _scan()
    scan.save(d / "s.ply")
    mk = {"Left toe": [0.1, 0.2, 0.0], "navel": [0.0, -0.1, 1.0], "Small of the Back": [0, 0.1, 1.1]}
    write_markers(d / "mk.json", mk, comment="fuzz")
    m = np.random.default_rng(2).normal(size=(4, 2, 3))
    m[1, 0] = np.nan
    save_mocap(d / "seq.npz", m, ("LFHD", "Left toe"), 30.0)
    save_mocap(d / "seq.csv", m, ("LFHD", "Left toe"), 30.0)
    save_mocap(d / "seq.c3d", m, ("LFHD", "Left toe"), 30.0)
    save_mocap(d / "seq.trc", m, ("LFHD", "Left toe"), 30.0)
    _model().save(d / "model.npz")
    return Seeds(
        ply_binary=(d / "m.ply").read_bytes(), ply_ascii=ascii_ply, ply_big=big + vd.tobytes(),
        obj=_bytes(mesh.export(file_type="obj")), off=_bytes(mesh.export(file_type="off")),
        stl=_bytes(mesh.export(file_type="stl")), stl_ascii=_bytes(mesh.export(file_type="stl_ascii")),
        scan_ply=(d / "s.ply").read_bytes(), scan_json=(d / "s.json").read_bytes(),
        markers_plain=json.dumps(mk).encode(), markers_wrapped=(d / "mk.json").read_bytes(),
        mocap_npz=load_npz(d / "seq.npz"), mocap_csv=(d / "seq.csv").read_bytes(),
        mocap_c3d=(d / "seq.c3d").read_bytes(), mocap_trc=(d / "seq.trc").read_bytes(),
        marker_map=json.dumps({"LFHD": 0, "Left toe": 3, "navel": 2}).encode(),
        json_doc=json.dumps({"stages": {"scan": {"metrics": {"coverage": 0.9}}}, "list": [1, 2.5, None, "x"],
                             "nested": [[{"a": True}]]}).encode(),
        npz={"a": np.arange(6.0).reshape(2, 3), "names": np.array(["x", "y"]), "k": np.array(3)},
        rig=(RIGS_DIR / "kinect_v1_front.toml").read_bytes(),
        scenario=(REPO / "scenarios" / "quickstart.toml").read_bytes(),
        thresholds=QUICKSTART_THRESHOLDS.read_bytes(),
        model=load_npz(d / "model.npz"),
        reg_toml=dump_toml(to_dict(RegistrationConfig())),
    )


# ============================================================================ validators
def valid_mesh(out) -> None:
    V, F = out
    assert V.dtype == np.float64 and V.ndim == 2 and V.shape[1] == 3 and len(V) > 0 and np.isfinite(V).all()
    assert F.dtype == np.int64 and F.ndim == 2 and F.shape[1] == 3
    assert F.size == 0 or (F.min() >= 0 and F.max() < len(V))


def valid_scan(scan) -> None:
    from scape_core.io.scan import Scan

    assert isinstance(scan, Scan)
    assert np.isfinite(scan.points).all() and np.isfinite(scan.normals).all()
    assert len(scan.range_grids) == len(scan.head_names)
    scan.ranges()
    scan.camera_position()
    for h in range(len(scan.head_names)):
        scan.head_points(h)


def valid_markers(out) -> None:
    assert isinstance(out, dict) and out
    for k, v in out.items():
        assert isinstance(k, str) and v.shape == (3,) and np.isfinite(v).all()


def valid_mocap(out) -> None:
    m, names, fps = out
    assert m.dtype == np.float64 and m.ndim == 3 and m.shape[2] == 3 and m.shape[1] == len(names)
    assert math.isfinite(fps) and fps > 0 and not np.isinf(m).any() and not np.isnan(m).all()
    assert all(isinstance(n, str) and n for n in names) and len(set(names)) == len(names)


def valid_marker_map(out) -> None:
    assert isinstance(out, dict) and out
    assert all(isinstance(k, str) and type(v) is int and v >= 0 for k, v in out.items())


def valid_npz(out) -> None:
    assert isinstance(out, dict) and all(isinstance(v, np.ndarray) for v in out.values())


def valid_points(out) -> None:
    P, N = out
    assert P.ndim == 2 and P.shape[1] == 3 and len(P) and np.isfinite(P).all()
    assert N is None or (N.shape == P.shape and np.isfinite(N).all())


def valid_any(out) -> None:
    pass


# ============================================================================ targets
@dataclass
class Target:
    """One reader: ``files(seeds)`` the strategy of {file name: bytes} one input writes,
    ``call(folder)`` reads the main file, ``check`` validates what it returned."""

    name: str
    main: str
    files: Callable[[Seeds], st.SearchStrategy[dict]]
    call: Callable[[Path], Any]
    check: Callable[[Any], None]


def one(name: str, strat: st.SearchStrategy[bytes]) -> st.SearchStrategy[dict]:
    return strat.map(lambda b: {name: b})


def _load_mesh(p):
    from scape_core.io.mesh import load_mesh
    return load_mesh(p, require_faces=False)


def _scan_load(p):
    from scape_core.io.scan import Scan
    return Scan.load(p)


def _read_markers(p):
    from scape_core.io.markers import read_markers
    return read_markers(p)


def _load_mocap(p):
    from scape_sim.mocap import load_mocap
    return load_mocap(p)


def _read_marker_map(p):
    from scape_core.completion.marker_map import read_marker_map
    return read_marker_map(p, n_vertices=4)


def _read_json(p):
    from scape_core.io.files import read_json
    return read_json(p)


def _load_npz(p):
    from scape_core.io.files import load_npz
    return load_npz(p, required=("a",))


def _load_scan_file(p):
    from scape_core.io.scan_file import load_scan_file
    return load_scan_file(p)


def _ply_targets(s: Seeds) -> st.SearchStrategy[bytes]:
    return st.one_of(byte_mutations(s.ply_binary), byte_mutations(s.ply_ascii), byte_mutations(s.ply_big),
                     token_mutations(s.ply_ascii), ply_files())


def _scan_ply(s: Seeds) -> st.SearchStrategy[dict]:
    return st.one_of(byte_mutations(s.scan_ply), ply_files(scan_props=True)).map(
        lambda b: {"s.ply": b, "s.json": s.scan_json})


def _scan_json(s: Seeds) -> st.SearchStrategy[dict]:
    obj = json.loads(s.scan_json)
    return st.one_of(byte_mutations(s.scan_json), token_mutations(s.scan_json),
                     structure_mutations(obj, dump_json)).map(lambda b: {"s.ply": s.scan_ply, "s.json": b})


def _csv_structured() -> st.SearchStrategy[bytes]:
    cell = st.one_of(st.sampled_from(["", "0", "1.5", "-2", "nan", "inf", "x", " ", "1e999", "0.1"]), st.text(max_size=4))

    @st.composite
    def gen(draw):
        fps = draw(st.sampled_from(["30", "0", "-1", "abc", "nan", "inf", "", "1e-300", "30,40"]))
        names = draw(st.lists(st.sampled_from(["A", "B", "A", "", "Left toe", "a,b", "x\ty", " C"]), max_size=3))
        header = ["frame"] + [f"{n}.{a}" for n in names for a in draw(st.sampled_from(["xyz", "xyz", "xy", "xyw"]))]
        rows = [[draw(st.sampled_from(["0", "1", "2", "x", "1.5", ""]))] + [draw(cell) for _ in header[1:]]
                for _ in range(draw(st.integers(0, 4)))]
        if rows and draw(st.booleans()):
            rows[-1] = rows[-1][:draw(st.integers(0, len(rows[-1])))]
        lines = [f"# fps={fps}", ",".join(header)] + [",".join(r) for r in rows]
        return ("\n".join(lines) + "\n").encode("utf-8", "surrogatepass")

    return gen()


def _c3d_words(seed: bytes) -> st.SearchStrategy[bytes]:
    """A C3D file with 1-4 of the 16-bit words of its header and parameter section (counts,
    dimensions, offsets, block numbers) set to edge values: ezc3d trusts them, so the reader
    checks every one before ezc3d sees the file."""
    word = st.one_of(st.sampled_from([0, 1, 2, 0x7F, 0x80, 0xFF, 0x7FFF, 0x8000, 0xFFFF]), st.integers(0, 0xFFFF))
    at = st.integers(0, min(len(seed), 2048) - 2)

    def apply(edits):
        b = bytearray(seed)
        for i, v in edits:
            b[i:i + 2] = v.to_bytes(2, "little")
        return bytes(b)

    return st.lists(st.tuples(at, word), min_size=1, max_size=4).map(apply)


MINE = [
    Target("load_mesh.ply", "m.ply", lambda s: one("m.ply", _ply_targets(s)), _load_mesh, valid_mesh),
    Target("load_mesh.obj", "m.obj", lambda s: one("m.obj", st.one_of(byte_mutations(s.obj), token_mutations(s.obj))),
           _load_mesh, valid_mesh),
    Target("load_mesh.off", "m.off", lambda s: one("m.off", st.one_of(
        byte_mutations(s.off), token_mutations(s.off),
        st.sampled_from([b"OFF\n999999999999 1 0\n0 0 0\n", b"OFF\n3 999999999 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n",
                         b"OFF\n-3 1 0\n", b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 99\n"]))),
           _load_mesh, valid_mesh),
    Target("load_mesh.stl", "m.stl", lambda s: one("m.stl", st.one_of(
        byte_mutations(s.stl), byte_mutations(s.stl_ascii), token_mutations(s.stl_ascii),
        st.integers(0, 2**32 - 1).map(lambda k: b"\0" * 80 + np.array([k], "<u4").tobytes() + b"\0" * 100))),
           _load_mesh, valid_mesh),
    Target("Scan.load.ply", "s.ply", _scan_ply, _scan_load, valid_scan),
    Target("Scan.load.sidecar", "s.ply", _scan_json, _scan_load, valid_scan),
    Target("read_markers.plain", "mk.json", lambda s: one("mk.json", all_mutations(
        s.markers_plain, token_mutations(s.markers_plain), structure_mutations(json.loads(s.markers_plain), dump_json))),
        _read_markers, valid_markers),
    Target("read_markers.wrapped", "mk.json", lambda s: one("mk.json", all_mutations(
        s.markers_wrapped, token_mutations(s.markers_wrapped),
        structure_mutations(json.loads(s.markers_wrapped), dump_json))), _read_markers, valid_markers),
    Target("load_mocap.npz", "seq.npz", lambda s: one("seq.npz", st.one_of(
        byte_mutations(make_npz({k: _npy(v) for k, v in s.mocap_npz.items()})), npz_mutations(s.mocap_npz))),
        _load_mocap, valid_mocap),
    Target("load_mocap.csv", "seq.csv", lambda s: one("seq.csv", all_mutations(
        s.mocap_csv, token_mutations(s.mocap_csv), _csv_structured())), _load_mocap, valid_mocap),
    Target("load_mocap.c3d", "seq.c3d", lambda s: one("seq.c3d", all_mutations(
        s.mocap_c3d, _c3d_words(s.mocap_c3d))), _load_mocap, valid_mocap),
    Target("load_mocap.trc", "seq.trc", lambda s: one("seq.trc", all_mutations(
        s.mocap_trc, token_mutations(s.mocap_trc))), _load_mocap, valid_mocap),
    Target("read_marker_map", "map.json", lambda s: one("map.json", all_mutations(
        s.marker_map, token_mutations(s.marker_map), structure_mutations(json.loads(s.marker_map), dump_json))),
        _read_marker_map, valid_marker_map),
    Target("read_json", "doc.json", lambda s: one("doc.json", all_mutations(
        s.json_doc, token_mutations(s.json_doc), structure_mutations(json.loads(s.json_doc), dump_json),
        st.integers(1, 200_000).map(lambda k: b"[" * k + b"]" * (k % 3)))), _read_json, valid_any),
    Target("load_npz", "a.npz", lambda s: one("a.npz", st.one_of(
        byte_mutations(make_npz({k: _npy(v) for k, v in s.npz.items()})), npz_mutations(s.npz))),
        _load_npz, valid_npz),
    Target("load_scan_file.scan", "s.ply", lambda s: st.one_of(_scan_ply(s), _scan_json(s)), _load_scan_file,
           valid_points),
    Target("load_scan_file.ply", "m.ply", lambda s: one("m.ply", _ply_targets(s)), _load_scan_file, valid_points),
    Target("load_scan_file.obj", "m.obj", lambda s: one("m.obj", st.one_of(byte_mutations(s.obj),
                                                                         token_mutations(s.obj))),
           _load_scan_file, valid_points),
]


def _load_rig(p):
    from scape_sim.scanner import load_rig
    return load_rig(p)


def _load_scenario(p):
    from scape_sim.scenario import load_scenario
    return load_scenario(p)


def _load_thresholds(p):
    from scape_sim.regression import load_thresholds
    return load_thresholds(p)


def _model_load(p):
    from scape_core.model.scape_model import ScapeModel
    m = ScapeModel.load(p)
    m.validate(str(p))
    return m


def _load_toml(p):
    from scape_core.registration.config import RegistrationConfig
    from scape_sim.config import load_toml
    return load_toml(p, RegistrationConfig)


def _toml_target(seed: bytes) -> st.SearchStrategy[bytes]:
    import tomllib

    return all_mutations(seed, token_mutations(seed), structure_mutations(tomllib.loads(seed.decode()), dump_toml))


OTHERS = [
    Target("load_rig", "rig.toml", lambda s: one("rig.toml", _toml_target(s.rig)), _load_rig, valid_any),
    Target("load_scenario", "scn.toml", lambda s: one("scn.toml", _toml_target(s.scenario)), _load_scenario,
           valid_any),
    Target("load_thresholds", "thr.toml", lambda s: one("thr.toml", _toml_target(s.thresholds)), _load_thresholds,
           valid_any),
    Target("ScapeModel.load", "model.npz", lambda s: one("model.npz", st.one_of(
        byte_mutations(make_npz({k: _npy(v) for k, v in s.model.items()})), npz_mutations(s.model))),
        _model_load, valid_any),
    Target("load_toml", "reg.toml", lambda s: one("reg.toml", _toml_target(s.reg_toml)), _load_toml, valid_any),
]

#: readers whose slow fuzz is expected to fail (none: the failures it found are fixed, each pinned
#: by an input in test_inputs_the_fuzz_found below)
OTHERS_FAILING_SLOW: set[str] = set()


# ============================================================================ the runner
@pytest.fixture(scope="module")
def fuzz_env():
    """A low memory limit while fuzzing, so a reader that honours it refuses huge counts quickly."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SCAPE_MAX_MEMORY_GB", "1")
        yield


def run_target(target: Target, folder: Path, files: dict[str, bytes], which: str) -> None:
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    for name, data in files.items():
        (folder / name).write_bytes(data)
    CALLS[(which, target.name)] += 1
    path = folder / target.main
    with time_guard(TIME_LIMIT_S):
        try:
            out = target.call(path)
        except InputError as exc:
            msg = str(exc)
            assert msg and "\n" not in msg, f"{target.name}: InputError message {msg!r} is not one line"
            assert any(name in msg for name in files), f"{target.name}: {msg!r} names no file"
            return
        target.check(out)


def _params(targets: list[Target], failing: set[str] = frozenset()):
    return [pytest.param(t, id=t.name, marks=pytest.mark.xfail(strict=False, reason="owner fixing")
                         if t.name in failing else ()) for t in targets]


def _fuzz(target: Target, seeds: Seeds, folder: Path, examples: int, which: str):
    @settings(max_examples=examples, **COMMON)
    @given(files=target.files(seeds))
    def inner(files):
        run_target(target, folder, files, which)

    inner()


@pytest.mark.parametrize("target", _params(MINE))
def test_fuzz_reader(target, seeds, fuzz_env, tmp_path):
    _fuzz(target, seeds, tmp_path / "in", FAST_EXAMPLES, "fast")


@pytest.mark.parametrize("target", _params(OTHERS))
def test_fuzz_other_owners_reader(target, seeds, fuzz_env, tmp_path):
    _fuzz(target, seeds, tmp_path / "in", FAST_EXAMPLES, "fast")


@pytest.mark.slow
@pytest.mark.parametrize("target", _params(MINE + OTHERS, OTHERS_FAILING_SLOW))
def test_fuzz_reader_slow(target, seeds, fuzz_env, tmp_path):
    _fuzz(target, seeds, tmp_path / "in", SLOW_EXAMPLES, "slow")


def _model_with(tmp: Path, **fields) -> Path:
    from scape_core.io.files import load_npz, save_npz

    _model().save(tmp / "good.npz")
    d = load_npz(tmp / "good.npz")
    d.update(fields)
    save_npz(tmp / "model.npz", **d)
    return tmp / "model.npz"


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _scenario_with_empty_rig(tmp: Path) -> Path:
    text = (REPO / "scenarios" / "quickstart.toml").read_text()
    (tmp / "scn.toml").write_text(re.sub(r'(?m)^rig = "[^"]*"', 'rig = ""', text, count=1))
    return tmp / "scn.toml"


def _call(name: str):
    return {"ScapeModel.load": _model_load, "load_thresholds": _load_thresholds, "load_scenario": _load_scenario,
            "load_toml": _load_toml}[name]


#: inputs the fuzz found that these readers once did not turn into a one-line InputError naming
#: the file: (reader, make the file, what happened)
KNOWN_FAILURES = [
    ("ScapeModel.load", lambda t: _model_with(t, root=np.zeros((2, 3), np.int64)),
     "TypeError: only 0-dimensional arrays can be converted to Python scalars (int(d['root']))"),
    ("ScapeModel.load", lambda t: _model_with(t, anchor_vertex=np.array(b"inf")),
     "ValueError: invalid literal for int() with base 10: b'inf'"),
    ("ScapeModel.load", lambda t: _model_with(t, settings=np.array("5")),
     "AttributeError: 'int' object has no attribute 'pop' (settings JSON not an object)"),
    ("ScapeModel.load", lambda t: _model_with(t, part_parent=np.array(0)), "TypeError: len() of unsized object"),
    ("ScapeModel.load", lambda t: _model_with(t, faces=np.array(3)), "TypeError: len() of unsized object"),
    ("load_thresholds", lambda t: _write(t / "thr.toml", '["scan.coverage_mean"]\nmin = 1' + "0" * 400 + "\n"),
     "OverflowError: int too large to convert to float (validate.check_real: math.isfinite)"),
    ("load_scenario", _scenario_with_empty_rig,
     "InputError '.: is a folder, expected a rig file (TOML)': names neither the scenario nor scan.rig"),
    ("load_toml", lambda t: _write(t / "reg.toml", '[levels]\n"marker\\nweight" = 3\n'),
     "ConfigError whose message holds the key's raw newline: two lines"),
]


@pytest.mark.parametrize("reader,make,before", KNOWN_FAILURES,
                         ids=[f"{r}-{i}" for i, (r, _, _) in enumerate(KNOWN_FAILURES)])
def test_inputs_the_fuzz_found(reader, make, before, tmp_path, fuzz_env):
    path = make(tmp_path)
    with pytest.raises(InputError) as ei:
        _call(reader)(path)
    msg = str(ei.value)
    assert "\n" not in msg and path.name in msg, msg


@pytest.mark.slow
def test_fuzz_slow_total():
    """The slow set ran at least SLOW_TOTAL_MIN inputs (when all of it ran in this process)."""
    slow = {name: n for (which, name), n in CALLS.items() if which == "slow"}
    if len(slow) < len(MINE) + len(OTHERS):
        pytest.skip(f"only {len(slow)} of {len(MINE) + len(OTHERS)} slow fuzz targets ran in this process")
    total = sum(slow.values())
    print(f"\nslow fuzz: {total} inputs over {len(slow)} readers: "
          + ", ".join(f"{k} {v}" for k, v in sorted(slow.items())))
    assert total >= SLOW_TOTAL_MIN
