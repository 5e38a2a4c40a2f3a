"""Simulated hand-placed markers: a person clicking named landmarks on a scan or the template.

A click lands on the *data* the person sees: the scan point nearest to the true landmark,
after the true landmark is displaced in the surface's tangent plane by the click noise
(RMS ``click_noise`` metres, default 1 cm; the offset is Gaussian in the tangent plane of the
nearest point, so the RMS 3D click error is ``click_noise`` before snapping). Where the true
landmark lies in a hole of the scan (no point within ``max_gap``), the person does not click
it. Truth enters the method only through these noisy clicks (the ground-truth firewall).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from scape_core.errors import InputError

DEFAULT_MARKERS = ("top_of_head", "navel", "elbow_l", "elbow_r", "wrist_l", "wrist_r",
                   "knee_l", "knee_r", "ankle_l", "ankle_r")


def true_landmarks(truth, vertices: np.ndarray, names=DEFAULT_MARKERS) -> dict[str, np.ndarray]:
    """Named GT landmark positions of one instance (truth: scape_sim.subjects.DatasetTruth)."""
    all_lm = truth.landmarks(np.asarray(vertices, float))
    unknown = [n for n in names if n not in all_lm]
    if unknown:
        raise InputError(f"markers: unknown landmark(s) {', '.join(unknown)}; known: {', '.join(all_lm)}")
    return {n: np.asarray(all_lm[n], float) for n in names}


def click_markers(points: np.ndarray, landmarks: dict[str, np.ndarray], click_noise: float = 0.01,
                  seed: int = 0, max_gap: float = 0.02, min_markers: int = 4) -> dict[str, np.ndarray]:
    """Simulated clicks on a point set (scan points or template vertices).

    points (p, 3); landmarks name -> true (3,) position; returns name -> clicked (3,) position
    (a point of ``points``). Landmarks with no point within ``max_gap`` are skipped; fewer
    than ``min_markers`` clicks raise InputError.
    """
    if click_noise < 0:
        raise InputError(f"markers: click noise must be >= 0, got {click_noise}")
    P = np.asarray(points, float)
    tree = cKDTree(P)
    rng = np.random.default_rng(seed)
    out: dict[str, np.ndarray] = {}
    for name in landmarks:                      # fixed order -> deterministic draws
        x = np.asarray(landmarks[name], float)
        d, i = tree.query(x)
        noise = rng.normal(size=3)
        if d > max_gap:
            continue
        # tangent plane from the local neighbourhood of the nearest point
        _, nb = tree.query(P[i], k=min(16, len(P)))
        Q = P[nb] - P[nb].mean(0)
        n = np.linalg.svd(Q, full_matrices=False)[2][-1]
        t = noise - (noise @ n) * n
        t *= click_noise / np.sqrt(2.0)          # 2 tangent dims -> RMS click_noise
        _, j = tree.query(x + t)
        out[name] = P[j].copy()
    if len(out) < min_markers:
        raise InputError(f"markers: only {len(out)} landmarks could be clicked (need {min_markers}); "
                         f"the others lie in holes of the scan")
    return out


def marker_map_on_template(template_V: np.ndarray, positions: dict[str, np.ndarray], click_noise: float = 0.01, seed: int = 0) -> dict[str, int]:
    """Mocap marker name -> template vertex, as a person marks each marker's place on the template
    once: a click (:func:`click_markers`, RMS ``click_noise`` m) near the marker's true position on
    the template person (``positions``: name -> (3,) m, in the template's frame), snapped to the
    nearest template vertex. Markers with no template vertex within 5 cm are left out."""
    V = np.asarray(template_V, float)
    clicked = click_markers(V, positions, click_noise, seed, max_gap=0.05, min_markers=1)
    _, idx = cKDTree(V).query(np.array(list(clicked.values())))
    return {n: int(i) for n, i in zip(clicked, idx)}


def apply_transform(V: np.ndarray, transform: np.ndarray | None) -> np.ndarray:
    """(n, 3) points mapped by a 4x4 transform (None = identity), e.g. ``Scan.transform``."""
    if transform is None:
        return np.asarray(V, float)
    T = np.asarray(transform, float)
    return np.asarray(V, float) @ T[:3, :3].T + T[:3, 3]


def markers_for_scan(points: np.ndarray, truth, gt_vertices: np.ndarray, names=DEFAULT_MARKERS,
                     click_noise: float = 0.01, seed: int = 0, transform: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The scenario stage: clicked markers on one scan of the instance with GT vertices ``gt_vertices``.

    ``transform``: the scan's placement (``Scan.transform``, GT frame -> scan frame) when the
    scanner moved the mesh (``scape scan`` places it on the floor by default)."""
    return click_markers(points, true_landmarks(truth, apply_transform(gt_vertices, transform), names),
                         click_noise, seed)


def markers_for_template(template_V: np.ndarray, template_F: np.ndarray, truth, gt_template_vertices: np.ndarray,
                         names=DEFAULT_MARKERS, click_noise: float = 0.01, seed: int = 0,
                         n_samples: int = 200_000, transform: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Clicked markers on the template mesh: clicks land on the surface (a dense seeded sample of it).
    ``transform``: GT frame -> template frame (the template scan's ``Scan.transform``)."""
    gt_template_vertices = apply_transform(gt_template_vertices, transform)
    import trimesh

    pts, _ = trimesh.sample.sample_surface(trimesh.Trimesh(template_V, template_F, process=False), n_samples,
                                           seed=seed)
    return click_markers(np.asarray(pts), true_landmarks(truth, gt_template_vertices, names), click_noise, seed,
                         max_gap=0.05)
