"""Geometry over arrays (numpy/scipy, trimesh at the edge): rotations, rigid alignment, meshes,
point clouds, normals, closest points and sparse SPD solvers. The lowest layer: imports nothing
else of scape_core but :mod:`scape_core.errors`.
"""

from scape_core.geometry.rotations import nearest_rotation, rotation_from_twist, twist, skew, rotation_angle
from scape_core.geometry.rigid import procrustes, similarity_transform, rigid_icp
from scape_core.geometry.mesh import vertex_normals, vertex_areas, triangle_areas, template_edges, face_adjacency, check_template
from scape_core.geometry.pointcloud import farthest_point_sampling, voxel_downsample, voxel_subsample, remove_outliers, estimate_normals
from scape_core.geometry.normals import estimate_oriented_normals
from scape_core.geometry.proximity import closest_surface_points
from scape_core.geometry.sparse import HAVE_CHOLMOD, SparseSPD, factorize

__all__ = [
    "nearest_rotation",
    "rotation_from_twist",
    "twist",
    "skew",
    "rotation_angle",
    "procrustes",
    "similarity_transform",
    "rigid_icp",
    "vertex_normals",
    "vertex_areas",
    "triangle_areas",
    "template_edges",
    "face_adjacency",
    "check_template",
    "farthest_point_sampling",
    "voxel_downsample",
    "voxel_subsample",
    "remove_outliers",
    "estimate_normals",
    "estimate_oriented_normals",
    "closest_surface_points",
    "HAVE_CHOLMOD",
    "SparseSPD",
    "factorize",
]
