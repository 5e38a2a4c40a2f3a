"""The readers at the edge of the method: every bad input is one InputError naming the file (and
field); every good file reads back what was written.

PLY (ascii, binary little/big endian; point clouds and meshes), OBJ/OFF/STL, scans (PLY + JSON
sidecar), marker files, marker maps, mocap sequences (NPZ, CSV), scan files for registration.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import trimesh

from scape_core.completion.marker_map import read_marker_map
from scape_core.errors import InputError
from scape_core.io.files import save_npz, write_json
from scape_core.io.markers import read_markers, write_markers
from scape_core.io.mesh import load_mesh, read_ply, read_ply_vertex_attributes, save_ply
from scape_core.io.scan import Scan, sidecar_path
from scape_core.io.scan_file import load_scan_file
from scape_sim.mocap import load_mocap, save_mocap


def fails(fn, path, *args, match: str | None = None, names: str | None = None, **kw) -> str:
    """Call ``fn(path, ...)``: it must raise one InputError, one line, naming ``path``'s file (or
    the file ``names``, e.g. a scan's sidecar)."""
    with pytest.raises(InputError) as ei:
        fn(path, *args, **kw)
    msg = str(ei.value)
    assert "\n" not in msg, msg
    assert (names or Path(path).name) in msg, msg
    if match is not None:
        assert re.search(match, msg), msg
    return msg


def small_scan(n: int = 12, seed: int = 0) -> Scan:
    """A two-head scan with a few points on distinct grid cells (what the scanner returns)."""
    rng = np.random.default_rng(seed)
    shapes = [(4, 5), (3, 6)]
    pts, nrm, hid, conf, gi, grids = [], [], [], [], [], []
    for h, (R, C) in enumerate(shapes):
        k = n // 2
        cells = rng.choice(R * C, size=k, replace=False)
        r, c = np.divmod(cells, C)
        g = np.full((R, C), np.nan, np.float32)
        g[r, c] = rng.uniform(1.0, 2.0, k).astype(np.float32)
        grids.append(g)
        pts.append(rng.normal(size=(k, 3)))
        v = rng.normal(size=(k, 3))
        nrm.append(v / np.linalg.norm(v, axis=1, keepdims=True))
        hid.append(np.full(k, h, np.uint8))
        conf.append(rng.uniform(0, 1, k).astype(np.float32))
        gi.append(np.column_stack([r, c]).astype(np.int32))
    rig = {"name": "test_rig", "heads": [{"name": "front", "kind": "camera", "position": [0.0, -2.0, 1.0]},
                                         {"name": "back", "kind": "laser"}]}
    return Scan(points=np.concatenate(pts), normals=np.concatenate(nrm), head_id=np.concatenate(hid),
                confidence=np.concatenate(conf), grid_index=np.concatenate(gi), range_grids=tuple(grids),
                head_names=("front", "back"), rig_name="test_rig", settings={"rig": rig, "seed": 3},
                transform=np.diag([1.0, 1.0, 1.0, 1.0]) + np.eye(4, k=3) * 0.25)


def assert_same_scan(a: Scan, b: Scan) -> None:
    assert np.array_equal(a.points, b.points) and np.array_equal(a.normals, b.normals)
    assert np.array_equal(a.head_id, b.head_id) and np.array_equal(a.confidence, b.confidence)
    assert np.array_equal(a.grid_index, b.grid_index)
    assert a.head_names == b.head_names and a.rig_name == b.rig_name and a.settings == b.settings
    assert np.array_equal(a.transform, b.transform)
    for g0, g1 in zip(a.range_grids, b.range_grids):
        assert g0.shape == g1.shape and np.array_equal(g0, g1, equal_nan=True)


def ply_header(fmt: str, n: int, props: list[str], faces: int | None = None,
               face_prop: str = "property list uchar int vertex_indices") -> bytes:
    lines = ["ply", f"format {fmt} 1.0", f"element vertex {n}"] + [f"property {p}" for p in props]
    if faces is not None:
        lines += [f"element face {faces}", face_prop]
    return ("\n".join(lines + ["end_header"]) + "\n").encode()


# ============================================================================ PLY: round trips
def test_ascii_ply_point_cloud_with_normals_reads_back_exactly(tmp_path):
    rng = np.random.default_rng(0)
    P = rng.normal(size=(50, 3))
    N = rng.normal(size=(50, 3))
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    body = "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in np.hstack([P, N]))
    path = tmp_path / "cloud.ply"
    path.write_bytes(ply_header("ascii", 50, [f"double {k}" for k in ("x", "y", "z", "nx", "ny", "nz")])
                     + body.encode())
    a = read_ply_vertex_attributes(path)
    assert list(a) == ["x", "y", "z", "nx", "ny", "nz"]
    assert np.array_equal(np.column_stack([a["x"], a["y"], a["z"]]), P)
    assert np.array_equal(np.column_stack([a["nx"], a["ny"], a["nz"]]), N)
    V, F = load_mesh(path, require_faces=False)
    assert np.array_equal(V, P) and F.shape == (0, 3)
    fails(load_mesh, path, match="no faces")          # a point cloud is not a mesh
    P2, N2 = load_scan_file(path)
    assert np.array_equal(P2, P) and np.array_equal(N2, N)


@pytest.mark.parametrize("fmt,endian", [("binary_little_endian", "<"), ("binary_big_endian", ">")])
def test_binary_ply_little_and_big_endian(tmp_path, fmt, endian):
    rng = np.random.default_rng(1)
    V = rng.normal(size=(10, 3))
    F = np.array([[0, 1, 2], [3, 4, 5], [7, 8, 9]])
    vd = np.empty(10, [("x", endian + "f8"), ("y", endian + "f8"), ("z", endian + "f8"),
                       ("confidence", endian + "f4"), ("head_id", "u1"), ("row", endian + "i4")])
    vd["x"], vd["y"], vd["z"] = V.T
    vd["confidence"] = np.linspace(0, 1, 10)
    vd["head_id"] = np.arange(10)
    vd["row"] = -np.arange(10)
    fd = np.empty(3, [("n", "u1"), ("i", endian + "u4", (3,)), ("red", "u1")])
    fd["n"], fd["i"], fd["red"] = 3, F, 200
    path = tmp_path / "m.ply"
    path.write_bytes(ply_header(fmt, 10, ["double x", "double y", "double z", "float confidence", "uchar head_id",
                                          "int row"], 3, "property list uchar uint vertex_indices\nproperty uchar red")
                     + vd.tobytes() + fd.tobytes())
    ply = read_ply(path)
    assert ply.format == fmt
    assert np.array_equal(ply.points(), V) and np.array_equal(ply.faces, F)
    assert ply.vertex["confidence"].dtype == np.float32 and ply.vertex["confidence"].dtype.isnative
    assert np.array_equal(ply.vertex["confidence"], np.linspace(0, 1, 10).astype(np.float32))
    assert np.array_equal(ply.vertex["head_id"], np.arange(10)) and np.array_equal(ply.vertex["row"], -np.arange(10))
    V2, F2 = load_mesh(path)
    assert np.array_equal(V2, V) and np.array_equal(F2, F) and F2.dtype == np.int64


@pytest.mark.parametrize("encoding", ["ascii", "binary"])
def test_trimesh_exported_mesh_ply_reads_back(tmp_path, encoding):
    m = trimesh.creation.icosphere(subdivisions=2)
    path = tmp_path / f"sphere_{encoding}.ply"
    m.export(path, encoding=encoding)
    V, F = load_mesh(path)
    # trimesh writes float32 coordinates (8 decimals in ASCII)
    assert np.array_equal(V, m.vertices.astype(np.float32).astype(np.float64))
    assert np.array_equal(F, m.faces)


def test_save_ply_round_trip_with_attributes_and_colours(tmp_path):
    rng = np.random.default_rng(2)
    V = rng.normal(size=(20, 3))
    F = rng.integers(0, 20, size=(7, 3))
    err = rng.uniform(size=20).astype(np.float32)
    col = rng.integers(0, 256, size=(20, 3)).astype(np.uint8)
    path = tmp_path / "a.ply"
    save_ply(path, V, F, vertex_attributes={"error": err}, vertex_colors=col)
    a = read_ply_vertex_attributes(path)
    assert np.array_equal(a["error"], err) and np.array_equal(a["green"], col[:, 1])
    V2, F2 = load_mesh(path)
    assert np.array_equal(V2, V) and np.array_equal(F2, F)


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
def test_polygon_faces_are_fan_triangulated_in_file_order(tmp_path, fmt):
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 2, 2.0]])
    faces = [[0, 1, 2, 3], [0, 1, 4], [4, 3, 2, 1, 0]]
    head = ply_header(fmt, 5, ["float x", "float y", "float z"], 3)
    if fmt == "ascii":
        body = "".join(" ".join(map(str, r)) + "\n" for r in V) + "".join(f"{len(f)} " + " ".join(map(str, f)) + "\n"
                                                                         for f in faces)
        data = head + body.encode()
    else:
        data = head + V.astype("<f4").tobytes() + b"".join(
            np.array([len(f)], "u1").tobytes() + np.array(f, "<i4").tobytes() for f in faces)
    path = tmp_path / "poly.ply"
    path.write_bytes(data)
    _, F = load_mesh(path)
    assert F.tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 4], [4, 3, 2], [4, 2, 1], [4, 1, 0]]


def test_empty_point_cloud_ply_reads_as_no_vertices(tmp_path):
    path = tmp_path / "empty.ply"
    save_ply(path, np.zeros((0, 3)), None, vertex_attributes={"nx": np.zeros(0)})
    assert read_ply(path).n_vertices == 0
    fails(load_mesh, path, require_faces=False, match="no vertices")


# ============================================================================ PLY: failures
def _good_binary(tmp_path) -> tuple[Path, bytes]:
    path = tmp_path / "good.ply"
    save_ply(path, np.random.default_rng(3).normal(size=(6, 3)), np.array([[0, 1, 2], [3, 4, 5]]))
    return path, path.read_bytes()


def test_ply_truncated_binary_and_ascii(tmp_path):
    path, data = _good_binary(tmp_path)
    path.write_bytes(data[:-5])
    fails(load_mesh, path, match="truncated: element face")
    path.write_bytes(data[:data.index(b"end_header") + 11 + 20])
    fails(load_mesh, path, match="truncated: element vertex")
    path.write_bytes(ply_header("ascii", 3, ["float x", "float y", "float z"]) + b"0 0 0\n1 1 1\n")
    fails(read_ply, path, match="truncated: element vertex declares 3 rows, the file has 2")


@pytest.mark.parametrize("header,needle", [
    (b"plx\nformat ascii 1.0\nend_header\n", "not a PLY file"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n", "no 'end_header'"),
    (b"ply\nformat binary_middle_endian 1.0\nend_header\n", "line 2.*format"),
    (b"ply\nelement vertex 1\nproperty float x\nend_header\n", "no 'format' line"),
    (b"ply\nformat ascii 1.0\nelement vertex -3\nend_header\n", "line 3.*element NAME COUNT"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quaternion x\nend_header\n", "line 4.*property TYPE NAME"),
    (b"ply\nformat ascii 1.0\nproperty float x\nend_header\n", "property before any element"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float x\nend_header\n", "declared twice"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty list float int x\nend_header\n", "line 4"),
    (b"ply\nformat ascii 1.0\nbogus line\nend_header\n", "unknown header line"),
    (b"ply\nformat ascii 1.0\ncomment \xff\xfe\nend_header\n", "non-ASCII"),
])
def test_ply_bad_headers(tmp_path, header, needle):
    path = tmp_path / "bad.ply"
    path.write_bytes(header)
    fails(read_ply, path, match=needle)


def test_ply_missing_xyz_and_missing_face_list(tmp_path):
    path = tmp_path / "noxyz.ply"
    path.write_bytes(ply_header("ascii", 1, ["float x", "float y"]) + b"1 2\n")
    fails(load_mesh, path, match="element vertex: missing property z")
    path.write_bytes(ply_header("ascii", 3, ["float x", "float y", "float z"], 1, "property list uchar int corners")
                     + b"0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    fails(load_mesh, path, match="element face has no list property vertex_indices")


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_face_indices_out_of_range(tmp_path, fmt):
    V = np.eye(3)
    head = ply_header(fmt, 3, ["float x", "float y", "float z"], 1)
    if fmt == "ascii":
        data = head + b"1 0 0\n0 1 0\n0 0 1\n3 0 1 3\n"
    else:
        e = "<" if "little" in fmt else ">"
        data = head + V.astype(e + "f4").tobytes() + b"\x03" + np.array([0, -1, 2], e + "i4").tobytes()
    path = tmp_path / "oob.ply"
    path.write_bytes(data)
    fails(load_mesh, path, match=r"vertex_indices: vertex ids from -?\d+ to \d+, expected ids in \[0, 3\)")


@pytest.mark.parametrize("fmt,bad", [("ascii", "nan"), ("ascii", "inf"), ("ascii", "1e999"),
                                     ("binary_little_endian", "nan"), ("binary_little_endian", "-inf")])
def test_ply_nan_and_inf_coordinates(tmp_path, fmt, bad):
    path = tmp_path / "nan.ply"
    if fmt == "ascii":
        path.write_bytes(ply_header(fmt, 2, ["float x", "float y", "float z"]) + f"0 0 0\n1 {bad} 0\n".encode())
    else:
        path.write_bytes(ply_header(fmt, 2, ["float x", "float y", "float z"])
                         + np.array([0, 0, 0, 1, float(bad), 0], "<f4").tobytes())
    fails(load_mesh, path, require_faces=False, match="property y: 1 of 2 values are NaN or infinite")


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
def test_ply_absurd_element_counts_are_refused_before_allocating(tmp_path, fmt):
    path = tmp_path / "huge.ply"
    path.write_bytes(ply_header(fmt, 10**15, ["float x", "float y", "float z"]) + b"\0" * 24)
    fails(read_ply, path, match="PLY element counts: .*would need .* GiB of memory, over the limit")
    path.write_bytes(ply_header(fmt, 10**6, ["float x", "float y", "float z"]) + b"0 0 0\n")
    fails(read_ply, path, match="truncated")
    # a list length that points past the end of the file
    path.write_bytes(ply_header("binary_little_endian", 3, ["float x", "float y", "float z"], 1,
                                "property list uint int vertex_indices")
                     + np.zeros(9, "<f4").tobytes() + np.array([4_000_000_000], "<u4").tobytes())
    fails(read_ply, path, match="truncated: element face")


def test_ply_ascii_ragged_rows_bad_numbers_and_extra_data(tmp_path):
    path = tmp_path / "rag.ply"
    head = ply_header("ascii", 2, ["float x", "float y", "float z"])
    path.write_bytes(head + b"0 0 0\n1 1\n")
    fails(read_ply, path, match="element vertex, row 1: 2 values, the header names 3")
    path.write_bytes(head + b"0 0 0\n1 one 1\n")
    fails(read_ply, path, match="element vertex, values: could not convert")
    path.write_bytes(head + b"0 0 0\n1 1 1\n2 2 2\n")
    fails(read_ply, path, match="1 lines after the last element")
    path.write_bytes(ply_header("ascii", 1, ["float x", "float y", "float z", "uchar head_id"]) + b"0 0 0 300\n")
    fails(read_ply, path, match="property head_id: value 300 in row 0 is not an integer of type uint8")
    path.write_bytes(ply_header("ascii", 3, ["float x", "float y", "float z"], 1) + b"0 0 0\n1 0 0\n0 1 0\n5 0 1\n")
    fails(read_ply, path, match="element face, row 0, property vertex_indices: list length '5'")


def test_ply_binary_extra_bytes_and_face_with_two_vertices(tmp_path):
    path, data = _good_binary(tmp_path)
    path.write_bytes(data + b"\x01\x02\x03")
    fails(read_ply, path, match="3 bytes after the last element")
    path.write_bytes(data + b"\n")                      # a trailing newline is harmless
    assert read_ply(path).faces.shape == (2, 3)
    path.write_bytes(ply_header("binary_little_endian", 3, ["float x", "float y", "float z"], 1)
                     + np.eye(3, dtype="<f4").tobytes() + b"\x02" + np.array([0, 1], "<i4").tobytes())
    fails(load_mesh, path, match="a face with 2 vertices, expected 3 or more")


def test_mesh_files_missing_folder_empty_and_wrong_extension(tmp_path):
    fails(load_mesh, tmp_path / "nope.ply", match="file not found")
    d = tmp_path / "dir.ply"
    d.mkdir()
    fails(load_mesh, d, match="is a directory")
    fails(read_ply, d, match="is a folder")
    (tmp_path / "e.obj").write_bytes(b"")
    fails(load_mesh, tmp_path / "e.obj", match="empty file")
    (tmp_path / "m.fbx").write_text("x")
    fails(load_mesh, tmp_path / "m.fbx", match="unsupported extension")


@pytest.mark.parametrize("suffix,data", [
    (".stl", b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0\nendloop\n"),
    (".stl", b"\x00" * 80 + np.array([1000], "<u4").tobytes() + b"\x00" * 50),
    (".off", b"OFF\n3 1 0\n0 0 0\n1 0 0\n"),
    (".off", b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n"),
    (".obj", b"v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n"),
    (".obj", b"\xff\xfe\x00junk\x00\x01"),
])
def test_obj_off_stl_errors_name_the_file(tmp_path, suffix, data):
    path = tmp_path / f"bad{suffix}"
    path.write_bytes(data)
    fails(load_mesh, path)


def test_a_bad_stl_logs_no_traceback(tmp_path, capfd, caplog):
    path = tmp_path / "bad.stl"
    path.write_bytes(b"\0" * 80 + np.array([10**9], "<u4").tobytes() + b"solid\nfacet x\n")
    fails(load_mesh, path)
    assert "Traceback" not in capfd.readouterr().err and not caplog.records


@pytest.mark.parametrize("suffix", [".obj", ".off", ".stl"])
def test_obj_off_stl_still_read(tmp_path, suffix):
    m = trimesh.creation.box()
    path = tmp_path / f"box{suffix}"
    m.export(path)
    V, F = load_mesh(path)
    assert V.shape[1] == 3 and F.shape[1] == 3 and len(F) == 12
    assert np.allclose(trimesh.Trimesh(V, F, process=False).area, m.area)


# ============================================================================ scans
def test_scan_save_load_round_trip_unchanged(tmp_path):
    scan = small_scan()
    ply, side = scan.save(tmp_path / "s.ply")
    back = Scan.load(ply)
    assert_same_scan(scan, back)
    assert back.camera_position() is None               # two heads saw the points
    back.save(tmp_path / "t.ply")
    assert (tmp_path / "t.ply").read_bytes() == ply.read_bytes()
    assert (tmp_path / "t.json").read_bytes() == side.read_bytes()
    P, N = load_scan_file(ply)
    assert np.array_equal(P, scan.points) and np.array_equal(N, scan.normals)


def test_empty_scan_round_trip(tmp_path):
    s = small_scan()
    empty = Scan(points=np.zeros((0, 3)), normals=np.zeros((0, 3)), head_id=np.zeros(0, np.uint8),
                 confidence=np.zeros(0, np.float32), grid_index=np.zeros((0, 2), np.int32),
                 range_grids=tuple(np.full(g.shape, np.nan, np.float32) for g in s.range_grids),
                 head_names=s.head_names, rig_name=s.rig_name)
    empty.save(tmp_path / "e.ply")
    back = Scan.load(tmp_path / "e.ply")
    assert back.n_points == 0 and [g.shape for g in back.range_grids] == [(4, 5), (3, 6)]
    fails(load_scan_file, tmp_path / "e.ply", match="no points")


def _edit_sidecar(tmp_path, edit) -> Path:
    ply, side = small_scan().save(tmp_path / "s.ply")
    meta = json.loads(side.read_text())
    out = edit(meta)
    if isinstance(out, bytes):
        side.write_bytes(out)
    else:
        side.write_text(json.dumps(meta if out is None else out))
    return ply


@pytest.mark.parametrize("edit,needle", [
    (lambda m: b"\x00\x01binary\xff", "s.json: binary data"),
    (lambda m: b'{"format": "scape-scan/1", \xff}', "s.json: not UTF-8"),
    (lambda m: [1, 2, 3], r"s.json: expected an object .* got list"),
    (lambda m: m.pop("grid_shapes") and None, "s.json: field grid_shapes: expected .*, missing"),
    (lambda m: m.pop("head_names") and None, "s.json: field head_names: expected .*, missing"),
    (lambda m: m.pop("rig_name") and None, "s.json: field rig_name: expected a string, missing"),
    (lambda m: m.pop("format") and None, "s.json: field format: expected 'scape-scan/1', missing"),
    (lambda m: m.update(format="other/2"), "s.json: not a scan sidecar"),
    (lambda m: m.update(head_names="front,back"), "s.json: field head_names: expected a list"),
    (lambda m: m.update(head_names=["front", "front"]), "s.json: field head_names: expected distinct"),
    (lambda m: m.update(grid_shapes=[[4, 5]]), "s.json: field grid_shapes: expected a list of 2"),
    (lambda m: m.update(grid_shapes=[[4, 5], [3, "6"]]), "s.json: field grid_shapes"),
    (lambda m: m.update(grid_shapes=[[4, 5], [3, -6]]), "s.json: field grid_shapes"),
    (lambda m: m.update(grid_shapes=[[4, 5], [3, 6.5]]), "s.json: field grid_shapes"),
    (lambda m: m.update(grid_shapes=[[4, 5], [2**30, 2**30]]), "s.json: field grid_shapes: .*memory"),
    (lambda m: m.update(n_points="12"), "s.json: field n_points: expected an integer"),
    (lambda m: m.update(n_points=13), "s.json: n_points is 13, the PLY s.ply has 12"),
    (lambda m: m.update(settings=[1]), r"s.json: field settings: expected an object"),
    (lambda m: m.update(settings={"rig": "cyberware"}), r"s.json: field settings.rig"),
    (lambda m: m.update(transform=[[1, 0], [0, 1]]), r"s.json: field transform: expected a 4 x 4"),
    (lambda m: m.update(transform=[[float("nan")] * 4] * 4), r"s.json: field transform"),
    (lambda m: m.update(grid_shapes=[[2, 2], [3, 6]]), "s.ply: vertex properties row/col of head 0"),
])
def test_bad_scan_sidecars_name_the_sidecar_and_field(tmp_path, edit, needle):
    ply = _edit_sidecar(tmp_path, edit)
    at = needle.split(":")[0]                       # s.json (the sidecar) or s.ply
    fails(Scan.load, ply, match=needle, names=at)
    # a damaged scan sidecar (still tagged scape-scan/1) is an error for the registration reader
    # too, not silently ignored; an untagged one is some other file beside the PLY
    if b'"format": "scape-scan/1"' in sidecar_path(ply).read_bytes():
        fails(load_scan_file, ply, names=at)
    else:
        assert load_scan_file(ply)[0].shape == (12, 3)


def test_scan_missing_sidecar_bad_ply_and_bad_vertex_values(tmp_path):
    scan = small_scan()
    ply, side = scan.save(tmp_path / "s.ply")
    side.unlink()
    fails(Scan.load, ply, match="s.json: scan sidecar not found", names="s.json")
    fails(Scan.load, tmp_path / "none.ply", match="file not found")
    scan.save(ply)
    ply.write_bytes(ply.read_bytes()[:-7])
    fails(Scan.load, ply, match="s.ply: truncated")
    # a point cloud that lacks the scan properties
    save_ply(ply, scan.points, None, vertex_attributes={"nx": scan.normals[:, 0]})
    fails(Scan.load, ply, match="s.ply: missing vertex properties ny, nz, head_id")
    # head ids beyond the sidecar's heads, NaN normals, confidence outside [0, 1]
    for attr, value, needle in (("head_id", 5, "head_id: values from 0 to 5, the sidecar s.json names 2 heads"),
                                ("nx", np.nan, "vertex property nx: 1 of 12 values are NaN"),
                                ("confidence", 1.5, r"confidence: values from .* expected values in \[0, 1\]")):
        a = {"nx": scan.normals[:, 0].copy(), "ny": scan.normals[:, 1], "nz": scan.normals[:, 2],
             "head_id": scan.head_id.copy(), "confidence": scan.confidence.copy(),
             "row": scan.grid_index[:, 0], "col": scan.grid_index[:, 1], "range": scan.ranges()}
        a[attr][3] = value
        save_ply(ply, scan.points, None, vertex_attributes=a)
        fails(Scan.load, ply, match=needle)


# ============================================================================ markers
def test_marker_names_with_spaces_are_accepted_and_round_trip(tmp_path):
    mk = {"Left toe": [0.1, -0.2, 0.05], "Small of the Back": [0.0, 0.12, 1.05], "wrist_l": [0.4, 0, 0.9],
          "Rt. Radial Styloid": [0.3, 0.0, 0.8], "Genou (gauche), côté": [0.1, 0.0, 0.5]}
    path = tmp_path / "m.json"
    write_markers(path, mk, comment="survey")
    back = read_markers(path)
    assert list(back) == sorted(mk) or set(back) == set(mk)
    for k, v in mk.items():
        assert np.array_equal(back[k], np.asarray(v, float))
    plain = tmp_path / "plain.json"
    plain.write_text(json.dumps(mk))
    assert set(read_markers(plain)) == set(mk)


@pytest.mark.parametrize("content,needle", [
    (b"\xff\xfe{}", "not UTF-8"),
    (b"\x00\x01\x02junk", "binary data"),
    (b'{"a": [1, 2', "not valid JSON"),
    (b"[[1, 2, 3]]", "expected a JSON object .* got list"),
    (b"{}", "no markers"),
    (b'{"a": [NaN, NaN, NaN]}', "marker 'a' has NaN or infinite"),
    (b'{"a": [1, 2, Infinity]}', "marker 'a' has NaN or infinite"),
    (b'{"a": [1, 2]}', r"marker 'a' must be \[x, y, z\] numbers"),
    (b'{"a": [[1, 2, 3]]}', r"marker 'a' must be \[x, y, z\] numbers"),
    (b'{"a": {"x": 1}}', r"marker 'a' must be \[x, y, z\] numbers"),
    (b'{"a": [1, true, 3]}', r"must be \[x, y, z\] numbers"),
    (b'{"a": [1e400, 0, 0]}', "NaN or infinite"),
    (b'{"a": [100000000000000000000000000000000000000000000000000000000000000000000000000000000000000000'
     b'0000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000'
     b'0000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000'
     b'0000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000, 0, 0]}',
     "NaN or infinite"),
    (b'{"": [1, 2, 3]}', "bad marker name '': empty"),
    (b'{"   ": [1, 2, 3]}', "bad marker name '   ': empty"),
    (b'{" toe": [1, 2, 3]}', "starts or ends with a space"),
    (b'{"toe\\n": [1, 2, 3]}', "control characters"),
    (b'{"to\\te": [1, 2, 3]}', "control characters"),
    (b'{"bad\\u0007name": [1, 2, 3]}', "has control characters"),
    (b'{"' + b"x" * 129 + b'": [1, 2, 3]}', "129 characters, at most 128"),
    (b'{"a": [1, 2, 3], "a": [4, 5, 6]}', "'a' given twice"),
    (b'{"format": "scape-markers/1", "markers": [1, 2, 3]}', "field markers: expected an object"),
    (b'{"format": "scape-markers/2", "markers": {"a": [1, 2, 3]}}', "unknown format"),
    (b'{"units": "mm", "markers": {"a": [1, 2, 3]}}', "units must be 'm'"),
    (b'{"a": [1000, 2, 3]}', "over 100 m"),
])
def test_bad_marker_files(tmp_path, content, needle):
    path = tmp_path / "mk.json"
    path.write_bytes(content)
    fails(read_markers, path, match=needle)


def test_marker_file_missing_or_a_folder(tmp_path):
    fails(read_markers, tmp_path / "none.json", match="not found")
    (tmp_path / "d.json").mkdir()
    fails(read_markers, tmp_path / "d.json", match="is a folder")


# ============================================================================ marker maps
def test_read_marker_map_plain_and_wrapped(tmp_path):
    path = tmp_path / "map.json"
    write_json(path, {"LFHD": 10, "Left toe": 3})
    assert read_marker_map(path) == {"LFHD": 10, "Left toe": 3}
    assert read_marker_map(path, n_vertices=11) == {"LFHD": 10, "Left toe": 3}
    fails(read_marker_map, path, n_vertices=10, match=r"marker 'LFHD' -> 10 is not a vertex id in \[0, 10\)")
    write_json(path, {"markers": {"a": 0}, "comment": "x"})
    assert read_marker_map(path) == {"a": 0}


@pytest.mark.parametrize("content,needle", [
    (b"[1, 2, 3]", r"expected an object .* got list"),
    (b"\x00\x01\x02\xff", "binary data"),
    (b"\xff\xfe\xfd", "not UTF-8"),
    (b"{", "not valid JSON"),
    (b"{}", "expected a non-empty JSON object"),
    (b'{"markers": {}}', "expected a non-empty JSON object"),
    (b'{"a": 1.5}', r"marker 'a' -> 1.5 is not a vertex id in \[0, 2147483648\)"),
    (b'{"a": -1}', r"marker 'a' -> -1 is not a vertex id"),
    (b'{"a": 2147483648}', r"marker 'a' -> 2147483648 is not a vertex id"),
    (b'{"a": 1' + b"0" * 400 + b'}', r"marker 'a' -> 1000.* is not a vertex id"),
    (b'{"a": true}', r"marker 'a' -> True is not a vertex id"),
    (b'{"a": "3"}', r"marker 'a' -> '3' is not a vertex id"),
    (b'{"a": [3]}', r"marker 'a' -> \[3\] is not a vertex id"),
    (b'{"a": null}', r"marker 'a' -> None is not a vertex id"),
    (b'{"": 3}', "bad marker name '': empty"),
    (b'{"a\\u0007": 3}', "control characters"),
])
def test_bad_marker_maps(tmp_path, content, needle):
    path = tmp_path / "map.json"
    path.write_bytes(content)
    fails(read_marker_map, path, match=needle)


def test_marker_map_missing_or_a_folder(tmp_path):
    fails(read_marker_map, tmp_path / "none.json", match="not found")
    (tmp_path / "d.json").mkdir()
    fails(read_marker_map, tmp_path / "d.json", match="is a folder")


def test_read_marker_map_is_exported_lazily():
    import scape_core.completion as C

    assert "read_marker_map" in C.__all__ and C.read_marker_map is read_marker_map


# ============================================================================ mocap
@pytest.mark.parametrize("suffix", [".npz", ".csv"])
def test_mocap_round_trip_with_gaps(tmp_path, suffix):
    m = np.random.default_rng(4).normal(size=(6, 3, 3))
    m[1, 0] = np.nan
    m[:, 2] = np.nan                 # a marker never seen is allowed (not every value is NaN)
    path = tmp_path / f"seq{suffix}"
    save_mocap(path, m, ("LFHD", "Left toe", "a,b"), 120.0)
    back, names, fps = load_mocap(path)
    assert names == ("LFHD", "Left toe", "a,b") and fps == 120.0
    np.testing.assert_allclose(back, m, atol=1e-6)
    assert np.array_equal(np.isnan(back), np.isnan(m))


CSV_HEAD = "frame,A.x,A.y,A.z,B.x,B.y,B.z\n"


@pytest.mark.parametrize("text,needle", [
    ("# fps=abc\n" + CSV_HEAD + "0,1,2,3,4,5,6\n", "line 1: fps 'abc' is not a number"),
    ("# fps=0\n" + CSV_HEAD + "0,1,2,3,4,5,6\n", "fps must be a finite number > 0"),
    ("# fps=-30\n" + CSV_HEAD + "0,1,2,3,4,5,6\n", "fps must be a finite number > 0"),
    ("# fps=nan\n" + CSV_HEAD + "0,1,2,3,4,5,6\n", "fps must be a finite number > 0"),
    ("# fps=inf\n" + CSV_HEAD + "0,1,2,3,4,5,6\n", "fps must be a finite number > 0"),
    ("frame,A.x,A.y\n0,1,2\n", "expected a first line '# fps=N'"),
    ("# fps=30\nframe,A.x,A.y,B.x\n0,1,2,3\n", "header must be frame followed by NAME.x, NAME.y, NAME.z"),
    ("# fps=30\nframe,A.x,A.y,A.w\n0,1,2,3\n", "header must be frame followed by NAME.x"),
    ("# fps=30\nframe\n0\n", "header must be frame followed by NAME.x"),
    ("# fps=30\nf,A.x,A.y,A.z\n0,1,2,3\n", "line 2: header must start with 'frame'"),
    ("# fps=30\nframe,.x,.y,.z\n0,1,2,3\n", "marker name '': empty"),
    ("# fps=30\nframe,A.x,A.y,A.z,A.x,A.y,A.z\n0,1,2,3,4,5,6\n", "'A' given more than once"),
    ("# fps=30\n" + CSV_HEAD + "0,1,2,3,4,5,6\n1,1,2,3\n", "line 4: 4 values, the header names 7 columns"),
    ("# fps=30\n" + CSV_HEAD + "0,1,2,3,4,5,6,7\n", "line 3: 8 values"),
    ("# fps=30\n" + CSV_HEAD + "0,1,two,3,4,5,6\n", "line 3: value 'two' is not a number"),
    ("# fps=30\n" + CSV_HEAD + "zero,1,2,3,4,5,6\n", "line 3: value 'zero' is not a number"),
    ("# fps=30\n" + CSV_HEAD + "0.5,1,2,3,4,5,6\n", "line 3: frame '0.5', expected an integer"),
    ("# fps=30\n" + CSV_HEAD + "0,1,2,inf,4,5,6\n", "finite or NaN"),
    ("# fps=30\n" + CSV_HEAD + "0,,,,,,\n1,,,,,,\n", "every value is NaN"),
    ("# fps=30\n" + CSV_HEAD + "0,nan,nan,nan,nan,nan,nan\n", "every value is NaN"),
    ("# fps=30\n" + CSV_HEAD, "expected a first line '# fps=N', a header .* and data rows"),
])
def test_bad_mocap_csv(tmp_path, text, needle):
    path = tmp_path / "seq.csv"
    path.write_text(text)
    fails(load_mocap, path, match=needle)


def test_mocap_csv_gaps_are_nan(tmp_path):
    path = tmp_path / "seq.csv"
    path.write_text("# fps=30\n" + CSV_HEAD + "0,1,2,3,,,\n1,,,,4,5,6\n")
    m, names, fps = load_mocap(path)
    assert names == ("A", "B") and fps == 30.0 and m.shape == (2, 2, 3)
    assert np.isnan(m[0, 1]).all() and np.isnan(m[1, 0]).all() and m[1, 1].tolist() == [4, 5, 6]


@pytest.mark.parametrize("content,needle", [(b"\xff\xfe# fps=30\n", "not UTF-8"), (b"\x00\x01\x02", "binary data")])
def test_mocap_csv_binary_and_non_utf8(tmp_path, content, needle):
    path = tmp_path / "seq.csv"
    path.write_bytes(content)
    fails(load_mocap, path, match=needle)


def test_mocap_missing_folder_and_suffix(tmp_path):
    for s in (".csv", ".npz"):
        fails(load_mocap, tmp_path / f"none{s}", match="not found")
        (tmp_path / f"d{s}").mkdir()
        fails(load_mocap, tmp_path / f"d{s}")
    (tmp_path / "m.xyz").write_bytes(b"x")
    fails(load_mocap, tmp_path / "m.xyz", match="unsupported marker file type")


@pytest.mark.parametrize("fields,needle", [
    ({"markers": np.full((3, 2, 3), np.nan), "names": np.array(["A", "B"]), "fps": np.array(30.0)},
     "every value is NaN"),
    ({"markers": np.zeros((3, 2, 3)), "names": np.array(["A", "B"]), "fps": np.array(np.nan)}, "fps must be"),
    ({"markers": np.zeros((3, 2, 3)), "names": np.array(["A", "B"]), "fps": np.array(0.0)}, "fps must be"),
    ({"markers": np.zeros((3, 2, 3)), "names": np.array(["A", "B"]), "fps": np.array([30.0, 60.0])}, "field fps"),
    ({"markers": np.zeros((3, 2, 3)), "names": np.array(["A", "B"]), "fps": np.array("30")}, "field fps"),
    ({"markers": np.zeros((3, 2, 3)), "names": np.array(["A", "B", "C"]), "fps": np.array(30.0)},
     "markers has 2 markers, names has 3"),
    ({"markers": np.zeros((3, 2, 3)), "names": np.array([1, 2]), "fps": np.array(30.0)}, "field names"),
    ({"markers": np.zeros((3, 2, 3)), "names": np.array(["A", "A"]), "fps": np.array(30.0)}, "more than once"),
    ({"markers": np.zeros((3, 2)), "names": np.array(["A", "B"]), "fps": np.array(30.0)}, r"\(frames, markers, 3\)"),
    ({"markers": np.zeros((0, 2, 3)), "names": np.array(["A", "B"]), "fps": np.array(30.0)}, "0 frames"),
    ({"markers": np.array([["a"]]), "names": np.array(["A"]), "fps": np.array(30.0)}, "field markers has type"),
    ({"markers": np.full((1, 1, 3), np.inf), "names": np.array(["A"]), "fps": np.array(30.0)}, "finite or NaN"),
    ({"names": np.array(["A"]), "fps": np.array(30.0)}, "missing field"),
])
def test_bad_mocap_npz(tmp_path, fields, needle):
    path = tmp_path / "seq.npz"
    save_npz(path, **fields)
    fails(load_mocap, path, match=needle)
    path.write_bytes(b"PK\x03\x04 not really a zip")
    fails(load_mocap, path, match="not a readable NPZ")


# ============================================================================ scan files for registration
def test_load_scan_file_kinds(tmp_path):
    m = trimesh.creation.icosphere(subdivisions=1)
    path = tmp_path / "sphere.obj"
    m.export(path)
    P, N = load_scan_file(path)
    assert P.shape == m.vertices.shape and N is not None and np.isfinite(N).all()
    # a mesh PLY with a sidecar that is not a scan's (a registration's diagnostics): the sidecar is ignored
    save_ply(tmp_path / "reg.ply", m.vertices, m.faces)
    write_json(tmp_path / "reg.json", {"converged": True, "scan": "x.ply"})
    P, N = load_scan_file(tmp_path / "reg.ply")
    assert np.array_equal(P, m.vertices) and N.shape == P.shape
    # a point cloud without normals: they are estimated later
    save_ply(tmp_path / "cloud.ply", m.vertices)
    P, N = load_scan_file(tmp_path / "cloud.ply")
    assert N is None


def test_load_scan_file_errors(tmp_path):
    fails(load_scan_file, tmp_path / "none.ply", match="file not found")
    (tmp_path / "d.ply").mkdir()
    fails(load_scan_file, tmp_path / "d.ply", match="is a folder")
    P = np.random.default_rng(5).normal(size=(10, 3))
    N = np.tile([0.0, 0.0, 1.0], (10, 1))
    N[2] = np.nan
    save_ply(tmp_path / "c.ply", P, None, vertex_attributes={"nx": N[:, 0], "ny": N[:, 1], "nz": N[:, 2]})
    fails(load_scan_file, tmp_path / "c.ply", match=r"normals \(nx, ny, nz\) of 1 of 10 points are NaN")
    N[2] = 0.0
    save_ply(tmp_path / "c.ply", P, None, vertex_attributes={"nx": N[:, 0], "ny": N[:, 1], "nz": N[:, 2]})
    fails(load_scan_file, tmp_path / "c.ply", match="zero length")
    (tmp_path / "x.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\n1\n")
    fails(load_scan_file, tmp_path / "x.ply", match="truncated")
    (tmp_path / "y.stl").write_bytes(b"\x00" * 10)
    fails(load_scan_file, tmp_path / "y.stl")
