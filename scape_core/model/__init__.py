"""The SCAPE model learned from registered meshes: rigid parts and skeleton, the pose deformation
model Q (regression on joint twists), the body-shape model S (PCA), and the one prefactored
sparse solver that turns per-triangle deformations into vertices.
"""

import lazy_loader

# the public names, each imported from its module on first use (importing one module of the
# package does not import the rest)
__getattr__, __dir__, __all__ = lazy_loader.attach(__name__, submod_attrs={
    "deformation": ["DeformationSolver"],
    "skeleton": ["Skeleton", "recover_skeleton"],
    "pose_prior": ["PosePrior", "learn_pose_prior"],
    "shape_model": ["ShapeLearningSettings", "learn_shape_model", "project_shape"],
    "scape_model": [
        "ScapeModel",
        "PoseLearningSettings",
        "learn_pose_model",
        "PoseFit",
        "fit_pose",
    ],
    "registered_meshes": ["load_registered_meshes", "same_topology"],
})
