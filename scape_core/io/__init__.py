"""Files in open formats: meshes and scans (PLY with per-vertex head id and confidence), markers
(JSON), mocap marker sequences (NPZ, CSV, C3D, TRC), models and arrays (NPZ), metrics (JSON);
every write atomic.
"""

import lazy_loader

# the public names, each imported from its module on first use (importing one module of the
# package does not import the rest)
__getattr__, __dir__, __all__ = lazy_loader.attach(__name__, submod_attrs={
    "files": ["atomic_path", "read_json", "write_json", "save_npz", "load_npz"],
    "mesh": ["load_mesh", "save_ply", "MESH_SUFFIXES"],
    "markers": ["read_markers", "write_markers"],
    "mocap": ["read_mocap", "write_mocap"],
    "scan": ["Scan"],
    "scan_file": ["load_scan_file"],
    "adapters": ["mesh_arrays", "point_arrays", "vertex_array"],
})
