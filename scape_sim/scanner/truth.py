"""``ScanTruth``: what only the simulation knows about a scan (evaluation only).

For every point of a :class:`scape_core.io.scan.Scan`, in the same order: the GT face it
came from (-1 for an occluder object), barycentric coordinates on that face, the
noise-free GT surface point, the true incidence angle and flags (outlier, mixed pixel,
occluder, seen by one camera only). Plus the area-weighted GT surface coverage of the
scan (definition in :func:`surface_coverage` and docs/scanner.md). Only
``scape_sim.evaluate`` (and tests) read it; scape_core never sees it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from scape_core.errors import InputError
from scape_core.io.files import load_npz, save_npz

FLAG_OUTLIER = 1
FLAG_MIXED = 2
FLAG_OCCLUDER = 4
FLAG_ONE_WITNESS = 8

COVERAGE_DEFINITION = (
    "area-weighted share of the GT surface within coverage_radius of a returned sample's "
    "noise-free GT point (outliers excluded), estimated with coverage_samples area-uniform "
    "surface points drawn with a fixed seed; face_coverage is the same per GT triangle"
)


@dataclass(frozen=True, eq=False)
class ScanTruth:
    """Per-sample ground truth of a scan (n samples, m GT faces).

    face_id       (n,) int64, GT triangle index, -1 for occluder hits
    bary          (n, 3) float64 barycentric coordinates on that triangle
    gt_points     (n, 3) float64 noise-free surface point (world metres)
    incidence_deg (n,) float32 true incidence angle of the scanning ray
    flags         (n,) uint8, bit mask of FLAG_*
    coverage      float in [0, 1] (NaN when not computed)
    coverage_radius float m
    face_coverage (m,) float32 per-face covered share (empty when not computed)
    """

    face_id: np.ndarray
    bary: np.ndarray
    gt_points: np.ndarray
    incidence_deg: np.ndarray
    flags: np.ndarray
    coverage: float = float("nan")
    coverage_radius: float = float("nan")
    face_coverage: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))

    def save(self, path: str | os.PathLike) -> Path:
        path = Path(path)
        save_npz(path, face_id=self.face_id, bary=self.bary, gt_points=self.gt_points,
                 incidence_deg=self.incidence_deg, flags=self.flags,
                 coverage=np.float64(self.coverage), coverage_radius=np.float64(self.coverage_radius),
                 face_coverage=self.face_coverage)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "ScanTruth":
        d = load_npz(path, required=("face_id", "bary", "gt_points", "incidence_deg", "flags"))
        return cls(face_id=d["face_id"], bary=d["bary"], gt_points=d["gt_points"],
                   incidence_deg=d["incidence_deg"], flags=d["flags"],
                   coverage=float(d.get("coverage", np.nan)), coverage_radius=float(d.get("coverage_radius", np.nan)),
                   face_coverage=d.get("face_coverage", np.zeros(0, np.float32)))


def truth_path(scan_path: str | os.PathLike) -> Path:
    """``OUT/NAME.ply`` -> ``OUT/NAME.truth.npz``."""
    p = Path(scan_path)
    return p.with_name(p.stem + ".truth.npz")


def surface_coverage(V: np.ndarray, F: np.ndarray, sample_points: np.ndarray, radius: float,
                     n_samples: int = 200_000, seed: int = 12345) -> tuple[float, np.ndarray]:
    """Area-weighted share of the surface (V, F) within ``radius`` (m) of ``sample_points``.

    V (n, 3), F (m, 3), sample_points (k, 3) noise-free GT points of the returned samples.
    Draws ``n_samples`` area-uniform surface points (fixed ``seed``, so the figure is
    comparable between scans), and counts those with a sample within ``radius``.
    Returns (coverage in [0, 1], per-face covered share (m,) float32; faces that drew
    no surface point are judged by their centroid).
    """
    from scipy.spatial import cKDTree

    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    if len(sample_points) == 0:
        return 0.0, np.zeros(len(F), np.float32)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = area.sum()
    if total <= 0:
        raise InputError("surface coverage: the mesh has zero area")
    rng = np.random.default_rng(seed)
    fi = rng.choice(len(F), size=n_samples, p=area / total)
    r1 = np.sqrt(rng.random(n_samples))
    r2 = rng.random(n_samples)
    q = ((1 - r1)[:, None] * a[fi] + (r1 * (1 - r2))[:, None] * b[fi] + (r1 * r2)[:, None] * c[fi])
    tree = cKDTree(np.asarray(sample_points, np.float64))
    d, _ = tree.query(q, k=1, distance_upper_bound=radius, workers=-1)
    cov = np.isfinite(d)
    cnt = np.bincount(fi, minlength=len(F)).astype(np.float64)
    hit = np.bincount(fi, weights=cov.astype(np.float64), minlength=len(F))
    face_cov = np.where(cnt > 0, hit / np.maximum(cnt, 1), np.nan)
    empty = cnt == 0
    if empty.any():  # tiny faces that drew no point: test their centroid
        cen = (a[empty] + b[empty] + c[empty]) / 3.0
        dc, _ = tree.query(cen, k=1, distance_upper_bound=radius, workers=-1)
        face_cov[empty] = np.isfinite(dc).astype(np.float64)
    return float(cov.mean()), face_cov.astype(np.float32)
