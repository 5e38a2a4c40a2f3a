"""A single view of a body as a small, normalised depth image: the input of the learned heading
estimate (:mod:`scape_core.completion.heading_net`).

The view frame: ``toward`` is the horizontal unit direction from the body to the sensor (from the
sensor position when it is known, else the horizontal part of the mean scan normal, which points
toward the sensor); the image's up is the world z (the scanner convention); its right is what a
viewer at the sensor sees on their right. The image covers ``WINDOW_M`` metres square: across, centred
on the points' horizontal centroid; up, from the lowest point. Channel 0 is the nearest point's
depth (along the viewing direction) minus the points' median depth, divided by ``DEPTH_SCALE_M``
and clipped to [-1, 1]; channel 1 is 1 where a point fell, 0 elsewhere. The pixel grid is metric,
so a person's size shows; nothing depends on the sensor's intrinsics or distance.

Headings in this frame: the body's facing direction (horizontal), measured as a signed angle
about z from ``toward`` (0: the body faces the sensor; 180 degrees: it turns its back).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scape_core.errors import InputError

#: image side (pixels)
SIZE = 64
#: metres the image covers, across and up
WINDOW_M = 2.4
#: depth (m) that maps to +-1 in channel 0
DEPTH_SCALE_M = 0.5


@dataclass(frozen=True)
class ViewImage:
    """image (2, SIZE, SIZE) float32 (module docstring); toward (3,) unit horizontal direction from
    the body to the sensor; toward_yaw: its angle about z (rad, from +x); origin (3,) m: the view
    frame's origin (the points' centroid across and in depth, the lowest point up; depth measured
    from the points' median depth). :meth:`to_view` and :meth:`from_view` carry points between the
    world and the view frame (across, up, depth away from the sensor; m)."""

    image: np.ndarray
    toward: np.ndarray
    toward_yaw: float
    origin: np.ndarray

    def axes(self) -> np.ndarray:
        """(3, 3) rows: the view frame's across (the viewer's right), up (world z) and depth
        (away from the sensor) unit axes in world coordinates."""
        look = -self.toward
        return np.stack([np.cross(look, [0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]), look])

    def to_view(self, X: np.ndarray) -> np.ndarray:
        """(..., 3) world points (m) -> (..., 3) view-frame coordinates (m)."""
        return (np.asarray(X, np.float64) - self.origin) @ self.axes().T

    def from_view(self, Y: np.ndarray) -> np.ndarray:
        """(..., 3) view-frame coordinates (m) -> (..., 3) world points (m)."""
        return np.asarray(Y, np.float64) @ self.axes() + self.origin


def toward_sensor(points: np.ndarray, normals: np.ndarray, sensor_position: np.ndarray | None) -> np.ndarray:
    """(3,) unit horizontal direction from the points' centroid to the sensor: from the sensor
    position when given, else from the mean normal. InputError when neither has a horizontal part
    (an all-around scan, or a sensor straight above)."""
    c = points.mean(0)
    d = (np.asarray(sensor_position, np.float64) - c) if sensor_position is not None else normals.mean(0)
    d = np.array([d[0], d[1], 0.0])
    n = np.linalg.norm(d)
    if not np.isfinite(n) or n < 1e-6:
        raise InputError("view image: the scan has no horizontal viewing direction (an all-around scan, "
                         "or a sensor above the body)")
    return d / n


def view_image(points: np.ndarray, normals: np.ndarray, sensor_position: np.ndarray | None = None,
               size: int = SIZE) -> ViewImage:
    """The view image of a single-view scan: points, normals (p, 3) m (normals toward the sensor);
    sensor_position (3,) m or None (module docstring)."""
    P = np.asarray(points, np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or len(P) < 10:
        raise InputError(f"view image: expected at least 10 points of shape (p, 3), got {P.shape}")
    toward = toward_sensor(P, np.asarray(normals, np.float64), sensor_position)
    look = -toward
    right = np.cross(look, [0.0, 0.0, 1.0])
    c = P.mean(0)
    u = (P - c) @ right                                   # across, m
    v = P[:, 2] - P[:, 2].min()                           # up from the lowest point, m
    depth = (P - c) @ look
    pix = WINDOW_M / size
    col = np.floor(u / pix + size / 2).astype(np.int64)
    row = (size - 1 - np.floor(v / pix)).astype(np.int64)
    ok = (col >= 0) & (col < size) & (row >= 0) & (row < size)
    col, row, dz = col[ok], row[ok], depth[ok] - np.median(depth)
    flat = row * size + col
    near = np.full(size * size, np.inf)
    np.minimum.at(near, flat, dz)
    hit = np.isfinite(near)
    img = np.zeros((2, size * size), np.float32)
    img[0, hit] = np.clip(near[hit] / DEPTH_SCALE_M, -1.0, 1.0)
    img[1, hit] = 1.0
    med = float(np.median(depth))
    origin = c + look * med + np.array([0.0, 0.0, P[:, 2].min() - c[2]])
    return ViewImage(img.reshape(2, size, size), toward, float(np.arctan2(toward[1], toward[0])), origin)


def relative_heading(facing: np.ndarray, toward: np.ndarray) -> float:
    """Signed angle (rad, in (-pi, pi]) about z from ``toward`` to the horizontal part of ``facing``
    (both (3,))."""
    a = np.arctan2(facing[1], facing[0]) - np.arctan2(toward[1], toward[0])
    return float((a + np.pi) % (2 * np.pi) - np.pi)
