"""Scan input for registration: validation, outlier removal, normals, and the prepared scan (k-d tree) reused across passes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from scape_core.errors import InputError
from scape_core.geometry.pointcloud import (
    estimate_normals,
    remove_outliers,
    voxel_downsample,
)
from scape_core.io.adapters import point_arrays
from scape_core.registration.config import RegistrationConfig

MIN_SCAN_POINTS = 100

#: points per leaf of a prepared scan's search tree: with 64 (scipy's default is 16) the
#: registration's closest-point queries of a whole template take ~15 % less time, the same
#: (exact) neighbours
SCAN_TREE_LEAF = 64


@dataclass(frozen=True)
class PreparedScan:
    """A scan ready for :func:`register` and :func:`~scape_core.registration.correlated_correspondence`
    (see :func:`prepare_scan`): points (p, 3) m after voxel averaging and the outlier test, normals
    (p, 3) unit (estimated when not given: ``normals_given`` False, then oriented against the
    fit), the closest-point tree, the median point spacing (m) and how many averaged points the
    outlier test dropped."""

    points: np.ndarray
    normals: np.ndarray
    normals_given: bool
    tree: cKDTree
    spacing: float
    n_removed: int
    # the coarser copies built so far; not an init field, so dataclasses.replace starts it afresh
    _coarser: dict = field(default_factory=dict, init=False, compare=False, repr=False)

    def coarser(self, voxel: float) -> "PreparedScan":
        """:func:`coarser_scan` of this scan at ``voxel`` (m), built once per voxel size."""
        hit = self._coarser.get(voxel)
        if hit is None:
            hit = self._coarser[voxel] = coarser_scan(self, voxel)
        return hit


def prepare_scan(points: np.ndarray, normals: np.ndarray | None,
                 config: "RegistrationConfig | None" = None) -> PreparedScan:
    """Validate a scan and apply ``config.scan`` once (``voxel`` averaging, then the
    ``remove_outliers`` test on the averaged points), estimate normals when none are given, build
    its search tree: what every :func:`register` pass over the scan, and Correlated
    Correspondence, need."""
    cfg = config if config is not None else RegistrationConfig()
    P, N = validate_scan(points, normals)
    if cfg.scan.voxel > 0:
        # averaging first: an isolated return is alone in its voxel and stays isolated, and the
        # outlier test then runs on fewer points
        P, N = voxel_downsample(P, N, cfg.scan.voxel)
    n_in = len(P)
    if cfg.scan.remove_outliers:
        keep = remove_outliers(P)
        P = P[keep]
        N = N[keep] if N is not None else None
    n_removed = int(n_in - len(P))
    normals_given = N is not None
    if N is None:
        N = estimate_normals(P)
    return _indexed(P, N, normals_given, n_removed)


def _indexed(P: np.ndarray, N: np.ndarray, normals_given: bool, n_removed: int) -> PreparedScan:
    """The :class:`PreparedScan` of points P (p, 3) and unit normals N (p, 3): its search tree
    and median point spacing (m, from up to 5,000 points' nearest neighbours)."""
    # sliding-midpoint tree without compact nodes: the same (exact) neighbours, ~4x faster to build
    # and ~35 % faster per closest-point query than the default balanced tree on a scan
    tree = cKDTree(P, leafsize=SCAN_TREE_LEAF, balanced_tree=False, compact_nodes=False)
    dnn, _ = tree.query(P[:: max(1, len(P) // 5000)], k=2, workers=-1)
    return PreparedScan(P, N, normals_given, tree, float(np.median(dnn[:, 1])), n_removed)


def coarser_scan(scan: PreparedScan, voxel: float) -> PreparedScan:
    """``scan`` averaged again on a ``voxel`` (m) grid, with its own search tree: what a coarse
    mesh (the template's proxy) is fitted to, since its vertices are centimetres apart and need
    no finer target; ``scan`` itself when it is that coarse already (its spacing at least
    ``voxel``) or ``voxel`` is 0."""
    if voxel <= 0 or scan.spacing >= voxel:
        return scan
    P, N = voxel_downsample(scan.points, scan.normals, voxel)
    if len(P) < MIN_SCAN_POINTS:
        return scan
    return _indexed(P, N, scan.normals_given, scan.n_removed)


def validate_scan(points: np.ndarray, normals: np.ndarray | None, where: str = "scan",
                  min_points: int = MIN_SCAN_POINTS) -> tuple[np.ndarray, np.ndarray | None]:
    """(P, N): the scan's points (p, 3) float64 and unit normals (p, 3) or None, from any point
    source :func:`~scape_core.io.adapters.point_arrays` takes (arrays, a Scan, a trimesh or open3d
    cloud or mesh, a file); InputError naming ``where`` for bad shapes, NaN/inf, too few points,
    zero-length normals."""
    P, normals = point_arrays(points, normals, where)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"{where}: expected (p, 3) points, got shape {P.shape}")
    if not np.isfinite(P).all():
        raise InputError(f"{where}: {int((~np.isfinite(P).all(1)).sum())} points are NaN or infinite")
    if P.shape[0] < min_points:
        raise InputError(f"{where}: only {P.shape[0]} points, need at least {min_points}")
    N = None
    if normals is not None:
        N = np.asarray(normals, dtype=np.float64)
        if N.shape != P.shape:
            raise InputError(f"{where}: normals shape {N.shape} does not match points {P.shape}")
        if not np.isfinite(N).all():
            raise InputError(f"{where}: {int((~np.isfinite(N).all(1)).sum())} normals are NaN or infinite")
        nrm = np.linalg.norm(N, axis=1, keepdims=True)
        if (nrm < 1e-9).any():
            raise InputError(f"{where}: {int((nrm < 1e-9).sum())} zero-length normals")
        N = N / nrm
    return P, N
