"""Outward unit normals for a bare point cloud (a scan file without normals).

A scan given without normals (a point cloud exported from a depth camera, a PLY without
``nx ny nz``) still needs normals that point *out of the body*: completion reads a single view
from their mean direction and tests a model vertex against a scan point by the agreement of
their normals. Local PCA gives the tangent plane but not the side; this module chooses it.

:func:`estimate_oriented_normals`:

1. PCA normals (open3d), over the ``max_nn`` nearest points within ``radius`` (3 cm, 30
   points: at depth-camera noise 16 neighbours leave normals about 30 degrees off, 30 about 20).
2. With a ``sensor`` position (a depth image in camera coordinates has its sensor at the
   origin), every normal is turned towards it, and that is all.
3. A cloud that forms one layer along some axis is a single view (:func:`view_direction`):
   every visible surface faces the sensor, so each normal is turned to the side of that axis
   the shape votes for, and a normal seen at a grazing angle takes the side of its firmer
   neighbours. The shape's vote: a body is mostly convex, so with outward normals a point's
   neighbours lie behind its tangent plane (:func:`convexity_vote`,
   ``sum_i n_i . (mean of i's neighbours - p_i) < 0``).
4. A cloud seen from around has one orientation propagated over a minimum spanning tree
   (Hoppe et al. 1992, open3d ``orient_normals_consistent_tangent_plane``) on a voxel subsample
   of at most ``max_orient_points`` points; then each connected piece of it (points closer than
   ``link`` are one piece) takes the side its own shape votes for, and all points take the
   sides of their nearest subsample point.

How often a normal lands on the wrong side, per rig, and what that does to completion:
``python -m benchmarks.bench_normals`` and ``python -m benchmarks.bench_completion --no-normals``.

Shapes: points (p, 3) float64 metres; normals (p, 3) unit. Never imports scape_sim.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from scape_core.geometry.pointcloud import voxel_subsample
from scape_core.geometry.rotations import fibonacci_axes


def face_towards(normals: np.ndarray, points: np.ndarray, position: np.ndarray) -> np.ndarray:
    """``normals`` (p, 3), each turned (sign flipped where needed) to face ``position`` (3,) m
    from its point in ``points`` (p, 3) m."""
    N = np.asarray(normals, np.float64)
    to = np.asarray(position, np.float64).reshape(3) - np.asarray(points, np.float64)
    return N * np.where(np.einsum("ij,ij->i", N, to) < 0, -1.0, 1.0)[:, None]


def convexity_vote(points: np.ndarray, normals: np.ndarray, k: int = 64) -> float:
    """How strongly ``normals`` (p, 3) point out of a convex shape sampled by ``points`` (p, 3):
    minus the sum over points of n_i . (mean of its k nearest neighbours - p_i), in metres.
    Positive when the normals point outward of a (mostly) convex surface, negative when inward."""
    P = np.asarray(points, np.float64)
    if len(P) < 3:
        return 0.0
    k = int(min(k, len(P) - 1))
    _, j = cKDTree(P).query(P, k=k + 1)
    q = P[j[:, 1:]].mean(1) - P
    return -float(np.einsum("ij,ij->", np.asarray(normals, np.float64), q))


def view_direction(points: np.ndarray, cell: float = 0.03, gap: float = 0.10, n_directions: int = 400,
                   max_layered: float = 0.3, max_points: int = 40000,
                   normals: np.ndarray | None = None) -> np.ndarray | None:
    """The axis (3,) (unit, sign undetermined) along which ``points`` (p, 3) m form one layer, as a
    single depth image does, or None for a scan seen from around. For each of ``n_directions``
    directions the points are binned in ``cell``-sized squares across it; the share of squares whose
    points spread more than ``gap`` along it (a near and a far surface) is the direction's layered
    fraction. The direction with the least is returned when that is under ``max_layered``
    (a single view: a few per cent, at occlusion edges; all-around: most squares). A depth image
    is one layer along a whole cone of directions round its view axis, though: with ``normals``
    (p, 3), unit, either sign, the direction returned is, among those within one percentage point
    of the least, the one the surface faces most squarely (largest mean |n . d|), as a camera sees
    it. A cloud of more than ``max_points`` is tested on a voxel subsample of that size."""

    P = np.asarray(points, np.float64)
    keep = voxel_subsample(P, int(max_points))
    P = P[keep]
    D = fibonacci_axes(n_directions)
    D = D[D[:, 2] >= 0]                                  # +-d bin alike: one hemisphere
    fracs = np.empty(len(D))
    for i, d in enumerate(D):
        u = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(d, u)
        a = np.floor(P @ u / cell).astype(np.int64)
        b = np.floor(P @ v / cell).astype(np.int64)
        key = (a - a.min()) * (b.max() - b.min() + 1) + (b - b.min())
        z = P @ d
        order = np.lexsort((z, key))
        k = key[order]
        starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
        ends = np.r_[starts[1:], len(k)] - 1
        spread = z[order][ends] - z[order][starts]
        fracs[i] = np.mean(spread > gap)
    best = float(fracs.min())
    if not best < max_layered:
        return None
    near = np.flatnonzero(fracs <= best + 0.01)
    if normals is None:
        return D[near[np.argmin(fracs[near])]]
    Nn = np.asarray(normals, np.float64)[keep]
    return D[near[np.argmax(np.abs(Nn @ D[near].T).mean(axis=0))]]


def estimate_oriented_normals(points: np.ndarray, *, sensor: np.ndarray | None = None, radius: float = 0.03,
                              max_nn: int = 30, link: float = 0.02, vote_k: int = 64,
                              max_orient_points: int = 40000, grazing_cos: float = 0.25) -> np.ndarray:
    """Unit normals (p, 3) for ``points`` (p, 3) m, pointing out of the body (see the module
    docstring). ``sensor`` (3,) m: turn them towards this position instead of choosing the side
    from the shape. ``radius`` m / ``max_nn``: the PCA neighbourhood (the radius is widened to the
    median distance of a point's ``max_nn``-th neighbour where the cloud is sparser); ``link`` m: points closer
    than this are one piece; ``vote_k``: neighbours in the convexity vote;
    ``max_orient_points``: size of the subsample the orientation is propagated on;
    ``grazing_cos``: in a single view, a normal within this cosine of perpendicular to the view
    takes its side from its 16 nearest firmer neighbours."""
    import open3d as o3d

    P = np.asarray(points, np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"points must be (p, 3), got {P.shape}")
    if len(P) >= 4:       # a sparse cloud: widen the neighbourhood to hold about max_nn points
        probe = P[np.random.default_rng(0).choice(len(P), min(len(P), 5000), replace=False)]
        reach, _ = cKDTree(P).query(probe, k=int(min(max_nn, len(P) - 1)) + 1)
        radius = max(float(radius), float(np.median(reach[:, -1])))
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius), max_nn=int(max_nn)))
    N = np.asarray(pc.normals).copy()
    if sensor is not None:
        return face_towards(N, P, sensor)
    if len(P) < 20:       # too few to propagate over: one patch, one side for all
        e = np.linalg.eigh(N.T @ N)[1][:, -1]
        N *= np.where(N @ e < 0, -1.0, 1.0)[:, None]
        return N if convexity_vote(P, N, vote_k) >= 0 else -N

    sub = voxel_subsample(P, int(max_orient_points))
    Ps = P[sub]
    d = view_direction(Ps, max_points=len(Ps), normals=N[sub])
    if d is not None:
        # a single view: every visible surface faces it; the shape says from which side
        N *= np.where(N @ d < 0, -1.0, 1.0)[:, None]
        if convexity_vote(Ps, N[sub], vote_k) < 0:
            N = -N
        # a surface seen at a grazing angle may face either way along d: such a normal takes
        # the side of its neighbours' that the view fixes
        grazing = np.abs(N @ d) < grazing_cos
        if grazing.any() and (~grazing).sum() >= 3:
            firm = np.flatnonzero(~grazing)
            _, j = cKDTree(P[firm]).query(P[grazing], k=min(16, len(firm)))
            j = j.reshape(int(grazing.sum()), -1)
            side = np.einsum("ij,ij->i", N[grazing], N[firm[j]].sum(1))
            N[grazing] *= np.where(side < 0, -1.0, 1.0)[:, None]
        return N

    # seen from around: propagate one orientation over the cloud, then one side per connected
    # piece by the convexity vote (tiny pieces follow the whole cloud)
    ps = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(Ps))
    ps.normals = o3d.utility.Vector3dVector(N[sub])
    ps.orient_normals_consistent_tangent_plane(16)
    Ns = np.asarray(ps.normals).copy()
    tree = cKDTree(Ps)
    pairs = tree.query_pairs(float(link), output_type="ndarray")
    G = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(Ps), len(Ps)))
    _, lab = connected_components(G, directed=False)
    whole = 1.0 if convexity_vote(Ps, Ns, vote_k) >= 0 else -1.0
    order = np.argsort(lab, kind="stable")
    for m in np.split(order, np.flatnonzero(np.diff(lab[order])) + 1):
        if len(m) >= 20:
            if convexity_vote(Ps[m], Ns[m], vote_k) < 0:
                Ns[m] *= -1.0
        else:
            Ns[m] *= whole
    # carry the sides to every point from its nearest subsample point
    _, near = tree.query(P, k=1)
    return N * np.where(np.einsum("ij,ij->i", N, Ns[near]) < 0, -1.0, 1.0)[:, None]
