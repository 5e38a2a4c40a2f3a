"""Files in open formats: meshes and scans (PLY with per-vertex head id and confidence), markers
(JSON), models and arrays (NPZ), metrics (JSON); every write atomic.
"""

from scape_core.io.files import atomic_path, read_json, write_json, save_npz, load_npz
from scape_core.io.mesh import load_mesh, save_ply, MESH_SUFFIXES
from scape_core.io.markers import read_markers, write_markers
from scape_core.io.scan import Scan

__all__ = [
    "atomic_path",
    "read_json",
    "write_json",
    "save_npz",
    "load_npz",
    "load_mesh",
    "save_ply",
    "MESH_SUFFIXES",
    "read_markers",
    "write_markers",
    "Scan",
]
