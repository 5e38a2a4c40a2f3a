"""Scanner physics over arrays: incidence, dropout, shadowing, mixed pixels, outliers, volume.

Each function is pure (the random ones take a numpy Generator) and works on the
samples of one scan; shapes are in the docstrings, units are metres and degrees.
"""

from __future__ import annotations

import numpy as np

from scape_sim.scanner.rig import Physics, Volume

SHADOW_EPS = 1e-4
"""m: shadow rays start this far from the surface point toward the witness."""


def dropout_probability(theta_deg: np.ndarray, physics: Physics) -> np.ndarray:
    """(n,) probability that a return is lost at incidence ``theta_deg`` (n,).

    ``base`` up to ``dropout_start_deg``, then rising quadratically to 1 at ``dropout_end_deg``.
    """
    s = np.clip((theta_deg - physics.dropout_start_deg) / (physics.dropout_end_deg - physics.dropout_start_deg), 0.0, 1.0)
    return physics.dropout_base + (1.0 - physics.dropout_base) * s * s


def witness_visible(backend, points: np.ndarray, normals: np.ndarray, origins: np.ndarray,
                    offsets: list[np.ndarray]) -> tuple[np.ndarray, int]:
    """Whether each witness (camera or projector) sees each surface point.

    points (n, 3) hit points, normals (n, 3) GT unit face normals (facing the ray),
    origins (n, 3) the rays' origins and ``offsets`` one (n, 3) array per witness slot:
    witness k of sample i sits at ``origins[i] + offsets[k][i]`` (m). A witness sees a
    point when the point faces it and the segment between them is free. All shadow rays
    (every slot, every sample) go to ``backend.occluded_rays`` in one batch, starting
    ``SHADOW_EPS`` off the surface. Returns (k, n) bool and the number of shadow rays cast.
    """
    n, K = len(points), len(offsets)
    rays = np.empty((K * n, 6), np.float32)
    front = np.empty(K * n, bool)
    for k, off in enumerate(offsets):
        seg = origins - points
        seg += off
        front[k * n:(k + 1) * n] = np.einsum("ij,ij->i", seg, normals) > 0
        f = SHADOW_EPS / np.sqrt(np.einsum("ij,ij->i", seg, seg))
        rays[k * n:(k + 1) * n, :3] = points + seg * f[:, None]
        rays[k * n:(k + 1) * n, 3:] = seg * (1.0 - f)[:, None]
    vis = front & ~backend.occluded_rays(rays)
    return vis.reshape(K, n), K * n


def mixed_pixels(grid: np.ndarray, jump: float, prob: float, key: int, head: int = 0,
                 cell_offset: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Mixed pixels at depth discontinuities of a range grid.

    grid (R, C) float64 ranges, NaN = void. A valid sample whose 4-neighbour is
    further away by more than ``jump`` (m) straddles a silhouette; with probability
    ``prob`` its range becomes ``r + w (r_back - r)``, w ~ U(0, 1), i.e. a point floating
    between foreground and background. Returns the new grid and the (R, C) bool mask of
    mixed samples. The draws are hashed from (key, head, cell_offset + flat cell index),
    see :func:`scape_sim.scanner.noise.cell_uniforms`.
    """
    from scape_sim.scanner.noise import cell_uniforms

    R, C = grid.shape
    back = np.full_like(grid, np.nan)
    for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        nb = np.full_like(grid, np.nan)
        nb[max(0, -dr):R - max(0, dr), max(0, -dc):C - max(0, dc)] = \
            grid[max(0, dr):R + min(0, dr) if dr < 0 else R, max(0, dc):C + min(0, dc) if dc < 0 else C]
        far = nb - grid > jump
        back = np.where(far & ~(back >= nb), nb, back)   # keep the furthest background
    cand = np.flatnonzero(np.isfinite(back).reshape(-1))
    hv = np.full(len(cand), head)
    u0 = cell_uniforms(key, hv, cand + cell_offset, 6)
    u1 = cell_uniforms(key, hv, cand + cell_offset, 7)
    pick = cand[u0 < prob]
    mixed = np.zeros(R * C, bool)
    mixed[pick] = True
    out = grid.reshape(-1).copy()
    b_flat = back.reshape(-1)
    out[pick] = out[pick] + u1[u0 < prob] * (b_flat[pick] - out[pick])
    return out.reshape(R, C), mixed.reshape(R, C)


def inside_volume(points: np.ndarray, volume: Volume) -> np.ndarray:
    """(n,) bool: points (n, 3) inside the scan cylinder (radius, z_min..z_max)."""
    r2 = points[:, 0] ** 2 + points[:, 1] ** 2
    return (r2 <= volume.radius ** 2) & (points[:, 2] >= volume.z_min) & (points[:, 2] <= volume.z_max)
