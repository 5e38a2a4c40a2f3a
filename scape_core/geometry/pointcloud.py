"""Point-cloud routines over arrays: sampling (farthest-point, voxel), neighbour graphs, FPFH features, outliers, normals."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree


def farthest_point_sampling(X: np.ndarray, k: int, seed: int = 0) -> np.ndarray:
    """Indices (k,) of ``k`` points of X (n, 3) spread by farthest-point sampling (Euclidean)."""
    rng = np.random.default_rng(seed)
    n = len(X)
    k = min(k, n)
    idx = np.empty(k, np.int64)
    idx[0] = rng.integers(n)
    d = np.linalg.norm(X - X[idx[0]], axis=1)
    for i in range(1, k):
        idx[i] = int(np.argmax(d))
        d = np.minimum(d, np.linalg.norm(X - X[idx[i]], axis=1))
    return idx


def voxel_downsample(P: np.ndarray, N: np.ndarray | None, voxel: float) -> tuple[np.ndarray, np.ndarray | None]:
    """Centroid (and mean normal) per occupied voxel, voxels in lexicographic (x, y, z) order.

    P (p, 3) m, N (p, 3) or None, voxel (m) -> Q (v, 3), M (v, 3) unit or None."""
    key = np.floor(P / voxel).astype(np.int64)
    key -= key.min(0)
    ext = key.max(0) + 1
    flat = (key[:, 0] * ext[1] + key[:, 1]) * ext[2] + key[:, 2]    # lexicographic order kept
    _, inv, counts = np.unique(flat, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    v = len(counts)
    Q = np.column_stack([np.bincount(inv, P[:, c], minlength=v) for c in range(3)]) / counts[:, None]
    if N is None:
        return Q, None
    M = np.column_stack([np.bincount(inv, N[:, c], minlength=v) for c in range(3)])
    M /= np.maximum(np.linalg.norm(M, axis=1, keepdims=True), 1e-12)
    return Q, M


def knn_graph(P: np.ndarray, k: int, max_len: float) -> sp.csr_matrix:
    """Symmetric k-NN graph (edge lengths) with edges longer than ``max_len`` removed."""
    d, j = cKDTree(P).query(P, k=k + 1, workers=-1)
    i = np.repeat(np.arange(len(P)), k)
    d = d[:, 1:].ravel()
    j = j[:, 1:].ravel()
    ok = np.isfinite(d) & (d <= max_len)
    G = sp.coo_matrix((d[ok], (i[ok], j[ok])), shape=(len(P), len(P))).tocsr()
    return G.maximum(G.T).tocsr()


def fpfh(P: np.ndarray, N: np.ndarray, radius: float) -> np.ndarray:
    """(p, 33) FPFH descriptors (open3d), L1-normalised rows."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    pc.normals = o3d.utility.Vector3dVector(N)
    f = o3d.pipelines.registration.compute_fpfh_feature(
        pc, o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=60))
    D = np.asarray(f.data).T.copy()
    return D / np.maximum(D.sum(1, keepdims=True), 1e-12)


def voxel_subsample(P: np.ndarray, max_points: int) -> np.ndarray:
    """Indices of at most ``max_points`` points, one per cell of a cubic grid whose size is grown
    until they fit (the lowest index per cell)."""
    if len(P) <= max_points:
        return np.arange(len(P))
    Q = P - P.min(0)
    h = max(float(np.max(Q.max(0))) / 1000.0, 1e-6)
    while True:
        ijk = np.floor(Q / h).astype(np.int64)
        dims = ijk.max(0) + 1
        key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
        _, first = np.unique(key, return_index=True)
        if len(first) <= max_points:
            return np.sort(first)
        h *= 1.25


def is_single_view(normals: np.ndarray) -> bool:
    """True for a scan seen from one side: its unit normals (p, 3), facing the sensor, share a
    direction (mean normal longer than 0.3); an all-around scan's average out."""
    return bool(np.linalg.norm(np.asarray(normals, np.float64).mean(0)) > 0.3)


def remove_outliers(points: np.ndarray, k: int = 8, ratio: float = 4.0) -> np.ndarray:
    """Boolean (p,) mask of inliers: mean distance to the k nearest neighbours within
    ``ratio`` x the median of that statistic (isolated returns and small floating clusters fail)."""
    # sliding-midpoint tree: builds ~3x faster and answers these exact queries faster on scans
    tree = cKDTree(points, balanced_tree=False)
    d, _ = tree.query(points, k=k + 1, workers=-1)
    md = d[:, 1:].mean(1)
    return md <= ratio * np.median(md)


def estimate_normals(points: np.ndarray, k: int = 16) -> np.ndarray:
    """Unoriented unit normals by local PCA (open3d); orientation is fixed later against the template."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=k))
    return np.asarray(pc.normals).copy()
