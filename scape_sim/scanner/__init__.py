"""The virtual whole-body range scanner (see docs/scanner.md).

    from scape_sim.scanner import load_rig, scan_mesh
    scan, truth = scan_mesh(V, F, load_rig("cyberware_wbx"), seed=0)
"""

from scape_sim.scanner.backends import available_backends, default_backend_name, make_backend
from scape_sim.scanner.placement import place_mesh, placement_transform
from scape_sim.scanner.rig import Occluder, Rig, RigError, list_rigs, load_rig, rig_from_dict
from scape_sim.scanner.scanner import build_scene, scan_mesh
from scape_sim.scanner.truth import ScanTruth, surface_coverage, truth_path

__all__ = ["available_backends", "default_backend_name", "make_backend", "place_mesh", "placement_transform",
           "Occluder", "Rig", "RigError", "list_rigs", "load_rig", "rig_from_dict", "build_scene", "scan_mesh",
           "ScanTruth", "surface_coverage", "truth_path"]
