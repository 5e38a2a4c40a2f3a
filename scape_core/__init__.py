"""scape_core: the SCAPE method (Anguelov et al. 2005).

Works on any meshes and scans, real or simulated. This package never imports
``scape_sim`` and never receives ground truth (a test enforces the import rule).

The layers, lowest first (docs/architecture.md): ``geometry`` -> ``io`` -> ``registration``
and ``model`` -> ``completion`` -> ``animation``. The names a user needs are here::

    import scape_core as sc

    scan = sc.Scan.load("scan.ply")
    template = sc.template_from_scan(scan)
    result, _ = sc.register_scan(template.vertices, template.faces, scan, None,
                                 template_markers, scan_markers)
    model = sc.ScapeModel.load("model.npz")
    body = sc.complete(model, markers, open3d_point_cloud)
    Z, names, fps = sc.read_mocap("walk.c3d")
    frames = sc.animate(model, Z, names, fps)

Meshes and point clouds go in as numpy arrays, ``trimesh`` or ``open3d`` objects, ``Scan`` s or
files (:mod:`scape_core.io.adapters`). docs/python.md walks through every step.
"""

import lazy_loader

__version__ = "0.1.0"

# the public names, each imported from its module on first use (importing one module of the
# package does not import the rest)
__getattr__, __dir__, __all__ = lazy_loader.attach(__name__, submod_attrs={
    "animation": ["Animation", "AnimationSettings", "animate"],
    "completion": ["Completion", "CompletionSettings", "CompletionState", "complete", "completion_objective"],
    "errors": ["InputError"],
    "io": ["Scan", "load_mesh", "load_scan_file", "mesh_arrays", "point_arrays", "read_json", "read_markers",
           "read_mocap", "save_ply", "write_json", "write_markers", "write_mocap"],
    "model": [
        "PoseLearningSettings",
        "ScapeModel",
        "ShapeLearningSettings",
        "fit_pose",
        "learn_pose_model",
        "learn_shape_model",
        "load_registered_meshes",
    ],
    "registration": [
        "RegistrationConfig",
        "RegistrationResult",
        "register_one_scan",
        "register_scan",
        "template_from_mesh",
        "template_from_scan",
    ],
})
