"""The scan term of the completion: input checks, closest-point correspondences with normal gating, point-to-plane targets."""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from scape_core.errors import InputError
from scape_core.geometry.normals import estimate_oriented_normals, face_towards
from scape_core.io.adapters import point_arrays
from scape_core.parallel import fork_slots


def scan_correspondences(Y: np.ndarray, NY: np.ndarray, pts: np.ndarray, nrm: np.ndarray, tree: cKDTree,
                     sub: np.ndarray, max_d: float, cos_min: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Both directions, normal-compatible, within max_d. Returns (vertex ids, scan point
    positions, scan normals, info); one entry per constrained vertex (scan->model pulls
    averaged per vertex)."""
    n = len(Y)
    # the queries on the CPUs, but not inside a worker process (a restart, a hop refit), whose
    # siblings already fill them; the same neighbours either way
    w = -1 if fork_slots(0, 2) > 1 else 1
    d1, j1 = tree.query(Y, k=1, distance_upper_bound=max_d, workers=w)
    ok1 = np.isfinite(d1)
    j1c = np.where(ok1, j1, 0)
    ok1 &= np.einsum("ij,ij->i", NY, nrm[j1c]) > cos_min
    # scan -> model
    ytree = cKDTree(Y)
    d2, i2 = ytree.query(pts[sub], k=1, distance_upper_bound=max_d, workers=w)
    ok2 = np.isfinite(d2)
    i2c = np.where(ok2, i2, 0)
    ok2 &= np.einsum("ij,ij->i", NY[i2c], nrm[sub]) > cos_min
    cnt = np.bincount(i2c[ok2], minlength=n).astype(float)
    acc_p = np.stack([np.bincount(i2c[ok2], weights=pts[sub][ok2, a], minlength=n) for a in range(3)], 1)
    acc_n = np.stack([np.bincount(i2c[ok2], weights=nrm[sub][ok2, a], minlength=n) for a in range(3)], 1)
    # combine: model->scan target counts once, scan->model targets averaged
    w1 = ok1.astype(float)
    tot = w1 + cnt
    has = tot > 0
    P = np.zeros((n, 3))
    Nn = np.zeros((n, 3))
    P[ok1] = pts[j1c[ok1]]
    Nn[ok1] = nrm[j1c[ok1]]
    P = (P + acc_p) / np.maximum(tot, 1)[:, None]
    Nn = Nn + acc_n
    Nn /= np.maximum(np.linalg.norm(Nn, axis=1, keepdims=True), 1e-12)
    ids = np.flatnonzero(has)
    dist = np.concatenate([d1[ok1], d2[ok2]])
    info = {"model_to_scan": int(ok1.sum()), "scan_to_model": int(ok2.sum()), "vertices": int(len(ids)),
            "median_mm": float(np.median(dist) * 1e3) if len(dist) else float("nan")}
    return ids, P[ids], Nn[ids], info


def plane_targets(Y: np.ndarray, ids: np.ndarray, P: np.ndarray, N: np.ndarray, blend: float = 1.0) -> np.ndarray:
    """Targets between point-to-point (blend 0: the scan point) and point-to-plane (blend 1: the
    vertex projected on the scan point's tangent plane)."""
    y = Y[ids]
    plane = y - np.einsum("ij,ij->i", y - P, N)[:, None] * N
    return blend * plane + (1.0 - blend) * P


def check_scan(points: Any, normals: Any, sensor: Any = None) -> tuple[np.ndarray, np.ndarray] | None:
    """(points, unit normals) checked (``points``: any source :func:`~scape_core.io.adapters.point_arrays`
    takes: an array, a Scan, a trimesh or open3d cloud or mesh, a file); normals estimated (outward, :mod:`scape_core.geometry.normals`) when
    None; with ``sensor`` (3,) m every normal is turned to face it."""
    if points is None:
        if normals is not None:
            raise InputError("scan normals given without scan points")
        if sensor is not None:
            raise InputError("a sensor position given without scan points")
        return None
    P, normals = point_arrays(points, normals, "scan")
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"scan points must be (k, 3), got {P.shape}")
    if not np.isfinite(P).all():
        raise InputError(f"scan has {int((~np.isfinite(P).all(1)).sum())} point(s) with NaN or infinite coordinates")
    if sensor is not None:
        sensor = np.asarray(sensor, np.float64)
        if sensor.shape != (3,) or not np.isfinite(sensor).all():
            raise InputError(f"sensor position must be 3 finite numbers (x, y, z in metres), got {sensor.tolist()}")

    if normals is None:
        return P, estimate_oriented_normals(P, sensor=sensor)
    N = np.asarray(normals, np.float64)
    if N.shape != P.shape:
        raise InputError(f"scan normals must match the points ({P.shape}), got {N.shape}")
    if not np.isfinite(N).all():
        raise InputError("scan normals contain NaN or infinite values")
    N = N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
    return P, (face_towards(N, P, sensor) if sensor is not None else N)
