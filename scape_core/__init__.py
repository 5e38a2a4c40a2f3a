"""scape_core: the SCAPE method (Anguelov et al. 2005).

Works on any meshes and scans, real or simulated. This package never imports
``scape_sim`` and never receives ground truth (a test enforces the import rule).

The layers, lowest first (docs/architecture.md): ``geometry`` -> ``io`` -> ``registration``
and ``model`` -> ``completion`` -> ``animation``. The names a user needs are here::

    import scape_core as sc

    scan = sc.Scan.load("scan.ply")
    template = sc.template_from_scan(scan)
    result, _ = sc.register_scan(template.vertices, template.faces, scan.points, scan.normals,
                                 template_markers, scan_markers)
    model = sc.ScapeModel.load("model.npz")
    body = sc.complete(model, None, scan.points, scan.normals)
"""

from scape_core.animation import Animation, AnimationSettings, animate
from scape_core.completion import Completion, CompletionSettings, CompletionState, complete, completion_objective
from scape_core.errors import InputError
from scape_core.io import Scan, load_mesh, read_json, read_markers, save_ply, write_json, write_markers
from scape_core.model import (
    PoseLearningSettings,
    ScapeModel,
    ShapeLearningSettings,
    fit_pose,
    learn_pose_model,
    learn_shape_model,
    load_registered_meshes,
)
from scape_core.registration import (
    RegistrationConfig,
    RegistrationResult,
    register_one_scan,
    register_scan,
    template_from_mesh,
    template_from_scan,
)

__version__ = "0.1.0"

__all__ = [
    "Animation", "AnimationSettings", "animate",
    "Completion", "CompletionSettings", "CompletionState", "complete", "completion_objective",
    "InputError",
    "Scan", "load_mesh", "read_json", "read_markers", "save_ply", "write_json", "write_markers",
    "PoseLearningSettings", "ScapeModel", "ShapeLearningSettings", "fit_pose", "learn_pose_model",
    "learn_shape_model", "load_registered_meshes",
    "RegistrationConfig", "RegistrationResult", "register_one_scan", "register_scan",
    "template_from_mesh", "template_from_scan",
]
