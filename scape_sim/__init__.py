"""scape_sim: the simulation testbed around the SCAPE method.

Ground-truth people (``subjects``, ``poses``, ``tissue``), the virtual scanner, simulated
markers and mocap, evaluation against truth, scenarios, sweeps, reports and the ``scape`` CLI.
The names a user needs are here (docs/python.md)::

    import scape_sim as ss

    ss.generate_datasets("data", n_poses=8, n_bodies=5, seed=0)     # people, with their truth
    scan, truth = ss.scan_mesh(V, F, ss.load_rig("cyberware_wbx"), seed=0)
    markers = ss.markers_for_scan(scan.points, ss.DatasetTruth.load("data/truth/pose.npz"), V,
                                  transform=scan.transform)             # simulated clicks
    ss.capture_motion("walk", "mocap", seed=0)                        # simulated mocap
    metrics, err = ss.evaluate_completion(V_gt, F, face_parts, completed_vertices)

Only the evaluation functions read the truth objects; nothing here is imported by ``scape_core``.
"""

import lazy_loader

__version__ = "0.1.0"

# the public names, each imported from its module on first use (the CLI imports none of them)
__getattr__, __dir__, __all__ = lazy_loader.attach(__name__, submod_attrs={
    "subjects": ["BodyModel", "DatasetTruth", "Phenotype", "body_model", "generate_datasets", "template_body"],
    "poses": ["named_pose"],
    "scanner": ["Occluder", "Rig", "ScanTruth", "list_rigs", "load_rig", "place_mesh", "scan_mesh"],
    "markers": ["click_markers", "markers_for_scan", "markers_for_template", "true_landmarks"],
    "mocap": ["MARKER_NAMES", "CaptureTruth", "MocapSettings", "capture_motion", "marker_vertices", "simulate_mocap"],
    "motions": ["MOTIONS", "make_motion"],
    "evaluate.registration": ["dense_correspondence", "evaluate_registration"],
    "evaluate.completion": ["evaluate_completion", "surface_metrics"],
    "evaluate.animation": ["evaluate_animation"],
    "evaluate.pose_model": ["evaluate_pose_model"],
    "scenario": ["Scenario", "load_scenario"],
    "runner": ["run_scenario"],
    "sweep": ["grid", "run_cases"],
    "render": ["render_mesh"],
})
