"""Geometry over arrays (numpy/scipy, trimesh at the edge): rotations, rigid alignment, meshes,
point clouds, normals, closest points and sparse SPD solvers. The lowest layer: imports nothing
else of scape_core but :mod:`scape_core.errors`.
"""

import lazy_loader

# the public names, each imported from its module on first use (importing one module of the
# package does not import the rest)
__getattr__, __dir__, __all__ = lazy_loader.attach(__name__, submod_attrs={
    "rotations": ["nearest_rotation", "rotation_from_twist", "twist", "skew", "rotation_angle"],
    "rigid": ["procrustes", "similarity_transform", "rigid_icp"],
    "mesh": [
        "vertex_normals",
        "vertex_areas",
        "triangle_areas",
        "template_edges",
        "face_adjacency",
        "check_template",
    ],
    "pointcloud": [
        "farthest_point_sampling",
        "voxel_downsample",
        "voxel_subsample",
        "remove_outliers",
        "estimate_normals",
    ],
    "normals": ["estimate_oriented_normals"],
    "proximity": ["closest_surface_points"],
    "sparse": ["HAVE_CHOLMOD", "SparseSPD", "factorize"],
})
