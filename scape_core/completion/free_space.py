"""Free space seen by a single depth camera: where a body cannot be.

A depth image says more than where the surface is: along every pixel's ray the space between
the sensor and the measured surface is empty, and a ray that returned nothing (the background,
segmented away) passed through empty space. A completed body with a limb in front of the
measured surface, or outside the person's silhouette, contradicts the scan even where its
vertices are near some scan point. The point -> surface distances of the pose search and the
fit cannot see this; :class:`FreeSpaceMap` measures it.

The map needs only the scan points and the sensor's position (a depth image in camera
coordinates: the origin). It bins the points' viewing directions on a grid in the image plane of
a virtual pinhole camera at the sensor, looking along the points' mean direction (cell:
``cell`` in tangent units, 3.5 mm per metre of range, about two Kinect v1 pixels), keeps the
nearest range per cell, closes small holes (dropouts, projector shadows) and grows the occupied
cells by one. A point X then violates free space by::

    v(X) = max(0, max(r_near - |X - s|, d_sil) - margin)   (capped at ``cap``)

``r_near``: the smallest measured range in the 3 x 3 cells around X's cell (the near side of a
depth edge, so that a point just behind a depth jump is never flagged); ``d_sil``: the distance
(m, at the scan's median range) from X's cell to the silhouette when the cell is empty. Points
that project outside the scan's image box grown by ``border`` m see nothing either way (a body cut
by the image border is missing there, not absent) and get 0.

A correct body leaves almost none of its area more than 1 cm beyond the margin (feet in the
projector's shadow near the floor, the top of the head at grazing incidence can); a misplaced limb
puts a percent or more there.

Shapes: points (p, 3) m; sensor (3,) m. Never imports scape_sim.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage


@dataclass(frozen=True)
class FreeSpaceSettings:
    """cell: grid spacing in the image plane (tangent of the angle; 0.0035 = 3.5 mm at 1 m);
    close: iterations of the binary closing that fills dropouts; margin (m): violations below it
    are ignored (noise, a template a little wider than the person); cap (m): the most one point
    can violate by; border (m): the image box beyond the scan's points within which empty cells
    count as seen (beyond it nothing is known: the camera's field of view is not given, and a raised
    hand above it is missing, not absent); silhouette_incidence_deg: see :meth:`FreeSpaceMap.violation`."""

    cell: float = 0.0035
    close: int = 2
    margin: float = 0.03
    cap: float = 0.15
    border: float = 0.0
    silhouette_incidence_deg: float = 60.0


class FreeSpaceMap:
    """The free space of one single-view scan (module docstring).

    points (p, 3) m: the scan; sensor (3,) m: the position of the camera's centre. Raises
    ValueError for fewer than 10 points, a non-finite sensor, or a sensor inside the point
    cloud's directions (a point at the sensor)."""

    def __init__(self, points: np.ndarray, sensor: np.ndarray, settings: FreeSpaceSettings = FreeSpaceSettings()):
        P = np.asarray(points, np.float64)
        s = np.asarray(sensor, np.float64).reshape(-1)
        if P.ndim != 2 or P.shape[1] != 3 or len(P) < 10:
            raise ValueError(f"free space: points must be (p >= 10, 3), got {P.shape}")
        if s.shape != (3,) or not np.isfinite(s).all():
            raise ValueError(f"free space: sensor must be 3 finite numbers, got {s.tolist()}")
        self.settings = settings
        self.sensor = s
        d = P - s
        r = np.linalg.norm(d, axis=1)
        if r.min() <= 1e-6:
            raise ValueError("free space: a scan point lies at the sensor position")
        f = (d / r[:, None]).mean(0)
        f /= np.linalg.norm(f)
        up = np.array([0.0, 0.0, 1.0]) if abs(f[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        x = np.cross(f, up)
        x /= np.linalg.norm(x)
        self.basis = np.stack([x, np.cross(f, x), f])              # rows: image x, image y, optical axis
        uv, _ = self._project(P)
        if not np.isfinite(uv).all():
            raise ValueError("free space: a scan point lies beside or behind the sensor")
        c = settings.cell
        r_med = float(np.median(r))
        pad = settings.border / r_med + 2 * c
        self.lo = uv.min(0) - pad
        ij = np.floor((uv - self.lo) / c).astype(np.int64)
        self.shape = tuple(int(v) for v in np.floor((uv.max(0) + pad - self.lo) / c).astype(np.int64) + 1)
        near = np.full(self.shape, np.inf)
        np.minimum.at(near, (ij[:, 0], ij[:, 1]), r)
        occ = np.isfinite(near)
        occ = occ | ndimage.binary_closing(occ, iterations=settings.close, border_value=0)
        grown = ndimage.binary_dilation(occ, iterations=1)
        self.near = ndimage.minimum_filter(near, size=3, mode="constant", cval=np.inf)   # (rows, cols) m
        self.silhouette = ndimage.distance_transform_edt(~grown) * c * r_med           # (rows, cols) m
        self.occupied_fraction = float(occ.mean())

    def _project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(k, 2) image-plane coordinates (tangent units; inf behind the sensor) and (k,) ranges m."""
        d = (np.asarray(X, np.float64) - self.sensor) @ self.basis.T
        z = d[:, 2:3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.where(z > 1e-6, d[:, :2] / np.where(z > 1e-6, z, 1.0), np.inf)
        return uv, np.linalg.norm(d, axis=1)

    def violation(self, X: np.ndarray, normals: np.ndarray | None = None,
                  margin: float | None = None) -> np.ndarray:
        """(k,) m: how far each point of X (k, 3) m lies in free space, beyond ``margin`` (None:
        the settings'), capped at ``cap`` - margin.
        With ``normals`` (k, 3) (outward, unit), the silhouette test counts only points whose
        surface faces the sensor at under ``silhouette_incidence_deg`` (a depth camera drops
        the samples it sees at grazing incidence: the top of a foot, seen from hip height)."""
        s = self.settings
        uv, r = self._project(X)
        out = np.zeros(len(uv))
        fin = np.isfinite(uv).all(1)
        ij = np.zeros((len(uv), 2), np.int64)
        ij[fin] = np.floor((uv[fin] - self.lo) / s.cell).astype(np.int64)
        inside = fin & (ij >= 0).all(1) & (ij[:, 0] < self.shape[0]) & (ij[:, 1] < self.shape[1])
        i, j = ij[inside, 0], ij[inside, 1]
        front = self.near[i, j] - r[inside]                       # -inf where no range is known
        sil = self.silhouette[i, j]
        if normals is not None:
            ray = (np.asarray(X, np.float64)[inside] - self.sensor) / np.maximum(r[inside], 1e-12)[:, None]
            cos = -np.einsum("ij,ij->i", np.asarray(normals, np.float64)[inside], ray)
            sil = np.where(cos > np.cos(np.radians(s.silhouette_incidence_deg)), sil, 0.0)
        v = np.maximum(np.where(np.isfinite(front), front, 0.0), sil)
        mg = s.margin if margin is None else float(margin)
        out[inside] = np.clip(v - mg, 0.0, max(s.cap - mg, 0.0))
        return out

    def area_fraction(self, X: np.ndarray, areas: np.ndarray, above: float = 0.01,
                      normals: np.ndarray | None = None) -> float:
        """Share of the area (weights ``areas`` (k,)) at points X (k, 3) more than ``above`` m
        beyond the margin in free space (``normals``: see :meth:`violation`)."""
        a = np.asarray(areas, np.float64)
        return float(a[self.violation(X, normals) > above].sum() / max(a.sum(), 1e-30))
