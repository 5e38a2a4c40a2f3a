"""Mesh and scan files exchanged with other libraries: PLY written by plyfile (ASCII and both
binary byte orders, per-point properties, triangle and polygon lists) reads back here; the PLY
this tool writes (meshes, scans with head ids and confidences) reads back in plyfile; OBJ, OFF and
STL written by trimesh's public exporters read back here."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from plyfile import PlyData, PlyElement

from scape_core.io.mesh import load_mesh, read_ply, save_ply
from scape_core.io.scan_file import load_scan_file


def _mesh():
    m = trimesh.creation.icosphere(subdivisions=1)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


@pytest.mark.parametrize("text,byte_order", [(True, "="), (False, "<"), (False, ">")],
                         ids=["ascii", "binary_little_endian", "binary_big_endian"])
def test_plyfile_written_mesh_with_point_properties_reads_back(tmp_path, text, byte_order):
    V, F = _mesh()
    rng = np.random.default_rng(0)
    N = V / np.linalg.norm(V, axis=1, keepdims=True)
    vert = np.empty(len(V), dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("nx", "f4"), ("ny", "f4"),
                                   ("nz", "f4"), ("head_id", "u1"), ("confidence", "f4")])
    for k, a in zip("xyz", V.T):
        vert[k] = a
    for k, a in zip(("nx", "ny", "nz"), N.T):
        vert[k] = a
    vert["head_id"] = rng.integers(0, 4, len(V))
    vert["confidence"] = rng.random(len(V))
    face = np.empty(len(F), dtype=[("vertex_indices", "i4", (3,))])
    face["vertex_indices"] = F
    path = tmp_path / "m.ply"
    PlyData([PlyElement.describe(vert, "vertex"), PlyElement.describe(face, "face")], text=text,
            byte_order=byte_order).write(str(path))
    ply = read_ply(path)
    assert ply.format == ("ascii" if text else {"<": "binary_little_endian", ">": "binary_big_endian"}[byte_order])
    np.testing.assert_allclose(ply.points(), V, rtol=0, atol=1e-12 if not text else 1e-6)
    np.testing.assert_array_equal(ply.faces, F)
    np.testing.assert_array_equal(ply.vertex["head_id"], vert["head_id"])
    np.testing.assert_allclose(ply.vertex["confidence"], vert["confidence"], atol=1e-6)
    P, Nr = load_scan_file(path)                    # a point cloud with normals, from its properties
    np.testing.assert_allclose(Nr, N, atol=1e-6)
    V2, F2 = load_mesh(path)
    np.testing.assert_array_equal(F2, F)


def test_plyfile_polygon_lists_are_fan_triangulated(tmp_path):
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 1.5, 0]], float)
    vert = np.array([tuple(v) for v in V], dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    face = np.empty(2, dtype=[("vertex_index", object)])
    face["vertex_index"] = [np.array([0, 1, 2, 3], np.int32), np.array([3, 2, 4], np.int32)]
    path = tmp_path / "quad.ply"
    PlyData([PlyElement.describe(vert, "vertex"), PlyElement.describe(face, "face")], text=True).write(str(path))
    _, F = load_mesh(path)
    np.testing.assert_array_equal(F, [[0, 1, 2], [0, 2, 3], [3, 2, 4]])


def test_the_tools_ply_reads_back_in_plyfile(tmp_path):
    V, F = _mesh()
    hid = np.arange(len(V), dtype=np.uint8) % 4
    conf = np.linspace(0, 1, len(V)).astype(np.float32)
    save_ply(tmp_path / "m.ply", V, F, vertex_attributes={"head_id": hid, "confidence": conf},
             vertex_colors=np.full((len(V), 3), 200, np.uint8))
    d = PlyData.read(str(tmp_path / "m.ply"))
    v = d["vertex"]
    np.testing.assert_array_equal(np.column_stack([v["x"], v["y"], v["z"]]), V)
    np.testing.assert_array_equal(v["head_id"], hid)
    np.testing.assert_array_equal(v["confidence"], conf)
    np.testing.assert_array_equal(v["red"], 200)
    np.testing.assert_array_equal(np.vstack(d["face"]["vertex_indices"]), F)


def test_a_scan_reads_back_in_plyfile_with_its_per_point_properties(tmp_path):
    from scape_core.io.scan import Scan

    rng = np.random.default_rng(1)
    n = 50
    P = rng.normal(size=(n, 3))
    N = P / np.linalg.norm(P, axis=1, keepdims=True)
    scan = Scan(points=P, normals=N, head_id=(np.arange(n) % 2).astype(np.int32),
                confidence=rng.random(n).astype(np.float32), grid_index=np.zeros((n, 2), np.int32),
                range_grids=(np.full((4, 5), np.nan, np.float32),) * 2, head_names=("front", "back"), rig_name="test")
    scan.save(tmp_path / "s.ply")
    v = PlyData.read(str(tmp_path / "s.ply"))["vertex"]
    np.testing.assert_array_equal(np.column_stack([v["x"], v["y"], v["z"]]), P)
    np.testing.assert_allclose(np.column_stack([v["nx"], v["ny"], v["nz"]]), N, atol=1e-6)
    np.testing.assert_array_equal(v["head_id"], scan.head_id)
    np.testing.assert_array_equal(v["confidence"], scan.confidence)


@pytest.mark.parametrize("file_type", ["obj", "off", "stl", "ply"])
def test_trimesh_exported_meshes_read_back(tmp_path, file_type):
    V, F = _mesh()
    path = tmp_path / f"m.{file_type}"
    data = trimesh.Trimesh(V, F, process=False).export(file_type=file_type)
    path.write_bytes(data.encode() if isinstance(data, str) else data)
    V2, F2 = load_mesh(path)
    # STL stores every triangle's corners: compare the triangles' coordinates
    np.testing.assert_allclose(V2[F2], V[F], atol=1e-6)
