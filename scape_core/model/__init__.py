"""The SCAPE model learned from registered meshes: rigid parts and skeleton, the pose deformation
model Q (regression on joint twists), the body-shape model S (PCA), and the one prefactored
sparse solver that turns per-triangle deformations into vertices.
"""

from scape_core.model.deformation import DeformationSolver
from scape_core.model.skeleton import Skeleton, recover_skeleton
from scape_core.model.pose_prior import PosePrior, learn_pose_prior
from scape_core.model.shape_model import ShapeLearningSettings, learn_shape_model, project_shape
from scape_core.model.scape_model import ScapeModel, PoseLearningSettings, learn_pose_model, PoseFit, fit_pose, load_registered_meshes

__all__ = [
    "DeformationSolver",
    "Skeleton",
    "recover_skeleton",
    "PosePrior",
    "learn_pose_prior",
    "ShapeLearningSettings",
    "learn_shape_model",
    "project_shape",
    "ScapeModel",
    "PoseLearningSettings",
    "learn_pose_model",
    "PoseFit",
    "fit_pose",
    "load_registered_meshes",
]
