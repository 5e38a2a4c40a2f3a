"""Placing an input mesh in the scanner's world frame.

World frame: metres, z up, floor z = 0, subject centred at x = y = 0 facing -y (the
subject's left is +x). ``--up`` says which input axis is up:

* ``z``: already z up; nothing is rotated.
* ``y``: the common y-up convention (OBJ, SMPL, anny exports: y up, facing +z, left +x)
  -> rotation ``(x, y, z) -> (x, -z, y)``: facing +z becomes facing -y, y up becomes z up.
* ``x``: x up -> the cyclic rotation ``(x, y, z) -> (y, z, x)``.

Then ``heading_deg`` turns it about the vertical axis (z, counter-clockwise seen from above:
90 turns a person facing -y to face +x), as :meth:`scape_sim.subjects.BodyModel.pose` does;
then (``place=True``) the mesh is translated so that its lowest point is on the floor and
its bounding-box centre is over x = y = 0. The 4x4 transform applied is returned and
written into the scan's sidecar.
"""

from __future__ import annotations

import numpy as np

from scape_core.errors import InputError

_ROT = {
    "z": np.eye(3),
    "y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
    "x": np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]),
}


def heading_rotation(heading_deg: float) -> np.ndarray:
    """3x3 rotation by ``heading_deg`` about z (counter-clockwise seen from above)."""
    a = np.radians(float(heading_deg))
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def placement_transform(V: np.ndarray, up: str = "z", place: bool = True, heading_deg: float = 0.0) -> np.ndarray:
    """4x4 float64 transform taking V (n, 3) (input frame) into the scanner frame: the ``up``
    rotation, then the ``heading_deg`` turn about z, then (``place``) floor and centring."""
    if up not in _ROT:
        raise InputError(f"--up {up!r}: allowed x, y, z")
    if not np.isfinite(heading_deg):
        raise InputError(f"--heading {heading_deg!r}: must be a finite number of degrees")
    R = _ROT[up] if not heading_deg else heading_rotation(heading_deg) @ _ROT[up]
    T = np.eye(4)
    T[:3, :3] = R
    if place:
        W = np.asarray(V, np.float64) @ R.T
        lo, hi = W.min(axis=0), W.max(axis=0)
        T[:3, 3] = [-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]]
    return T


def apply_transform(V: np.ndarray, T: np.ndarray) -> np.ndarray:
    """V (n, 3) -> (n, 3): ``V @ R.T + t``."""
    return np.asarray(V, np.float64) @ T[:3, :3].T + T[:3, 3]


def place_mesh(V: np.ndarray, up: str = "z", place: bool = True,
               heading_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(V in the scanner frame, the 4x4 transform applied)."""
    T = placement_transform(V, up, place, heading_deg)
    return apply_transform(V, T), T
