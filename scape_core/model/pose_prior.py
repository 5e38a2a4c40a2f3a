"""A learned prior over the joints' relative rotations (used by shape completion).

Sparse data (50-odd noisy markers, a single depth view) leave some joint rotations weakly
determined: a hand whose markers lie nearly on a line through the wrist can spin about that line,
and 1 cm of marker noise over a 10 cm marker spread tilts a part by several degrees. The pose data
set says which relative rotations people actually take, so the completion pays for improbable
ones (MAP instead of maximum likelihood).

For every non-root part l with parent p, the relative rotation ``rel_l = R_p^T R_l`` of each
training pose is summarised by its Karcher mean ``M_l`` and the covariance ``C_l`` of
``xi = log(M_l^T rel_l)`` (rad, in the child's frame), floored at ``min_sd_deg`` per direction
so no direction is locked. The prior energy is ``1/2 sum_l xi_l^T C_l^-1 xi_l``.

:func:`prior_rotation_step` is the completion's per-part rotation update with this prior: one
Gauss-Newton step from the Procrustes optimum, exact for the quadratic model of the Procrustes
energy, with the relative rotation's log linearised (J ~ I, exact at the mean).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np

from scape_core.errors import InputError
from scape_core.geometry.rotations import (
    nearest_rotation,
    right_jacobian_inv,
    rotation_from_twist,
    twist,
)


@dataclass(frozen=True, eq=False)
class PosePrior:
    """mean_twist (L, 3) rad: the log of each part's Karcher-mean rotation relative to its parent
    (zero for the root); precision (L, 3, 3) rad^-2 the inverse covariance of log(mean^T rel)
    (zero for the root); n_poses: training poses; min_sd_deg: the floor on each direction's SD.
    ``mean`` (L, 3, 3) is the rotation of ``mean_twist``, so a prior read back from a file is
    the one that was written."""

    mean_twist: np.ndarray
    precision: np.ndarray
    n_poses: int
    min_sd_deg: float

    @functools.cached_property
    def mean(self) -> np.ndarray:
        return rotation_from_twist(self.mean_twist)

    def to_dict(self) -> dict:
        return {"mean_twist": np.asarray(self.mean_twist).tolist(), "precision": self.precision.tolist(),
                "n_poses": int(self.n_poses), "min_sd_deg": float(self.min_sd_deg)}

    @classmethod
    def from_dict(cls, d: Any, n_parts: int, where: str = "model field pose_prior") -> "PosePrior":
        try:
            mt = np.asarray(d["mean_twist"], np.float64)
            P = np.asarray(d["precision"], np.float64)
            n, sd = int(d["n_poses"]), float(d["min_sd_deg"])
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"{where}: expected mean_twist (L, 3), precision (L, 3, 3), n_poses, min_sd_deg ({e})") from None
        if mt.shape != (n_parts, 3) or P.shape != (n_parts, 3, 3) or not (np.isfinite(mt).all() and np.isfinite(P).all()):
            raise InputError(f"{where}: mean_twist must be ({n_parts}, 3) and precision ({n_parts}, 3, 3), finite; "
                             f"got {mt.shape} and {P.shape}")
        return cls(mt, P, n, sd)

    def energy(self, R: np.ndarray, part_parent: np.ndarray) -> float:
        """1/2 sum_l xi_l^T P_l xi_l for part rotations R (L, 3, 3)."""
        return 0.5 * float(self.squared_distances(R, part_parent).sum())

    def squared_distances(self, R: np.ndarray, part_parent: np.ndarray) -> np.ndarray:
        """(L,) squared Mahalanobis distances xi_l^T P_l xi_l of each part's relative rotation
        from the learned mean (zero for the root)."""
        xi = self.deviations(R, part_parent)
        return np.einsum("li,lij,lj->l", xi, self.precision, xi)

    def part_squared_distances(self, rel: np.ndarray, part: int | np.ndarray) -> np.ndarray:
        """Squared Mahalanobis distances of relative rotations ``rel`` (``R_parent^T R_part``)
        from the learned mean: one part (int) and rel (..., 3, 3), e.g. many hypotheses, -> (...,);
        or parts (p,) and rel (..., p, 3, 3) -> (..., p)."""
        xi = twist(np.einsum("...ba,...bc->...ac", self.mean[part], np.asarray(rel, np.float64)))
        return np.einsum("...i,...ij,...j->...", xi, self.precision[part], xi)

    def deviations(self, R: np.ndarray, part_parent: np.ndarray) -> np.ndarray:
        """xi (L, 3) rad: log(mean_l^T R_p^T R_l) per part (zero for the root)."""
        rel = relative_rotations(R, part_parent)
        return twist(np.einsum("lba,lbc->lac", self.mean, rel))


def relative_rotations(R: np.ndarray, part_parent: np.ndarray) -> np.ndarray:
    """R (..., L, 3, 3) absolute part rotations -> (..., L, 3, 3) R_parent^T R_l (identity for the root)."""
    R = np.asarray(R, np.float64)
    par = np.asarray(part_parent)
    Rp = R[..., np.where(par < 0, np.arange(len(par)), par), :, :]
    rel = np.einsum("...lba,...lbc->...lac", Rp, R)
    rel[..., par < 0, :, :] = np.eye(3)
    return rel


def learn_pose_prior(R: np.ndarray, part_parent: np.ndarray, min_sd_deg: float = 3.0) -> PosePrior:
    """R (N, L, 3, 3) part rotations of N training poses -> PosePrior.

    Karcher mean per part (five fixed-point steps from the chordal mean), covariance
    of the log deviations about it plus (min_sd_deg in rad)^2 I, inverted."""
    R = np.asarray(R, np.float64)
    if R.ndim != 4 or R.shape[2:] != (3, 3) or len(R) < 2:
        raise InputError(f"pose prior: expected part rotations (N >= 2, L, 3, 3), got {R.shape}")
    rel = relative_rotations(R, part_parent)                       # (N, L, 3, 3)
    N, L = rel.shape[:2]
    M = nearest_rotation(rel.mean(axis=0))                          # chordal mean as the start
    for _ in range(5):
        xi = twist(np.einsum("lba,nlbc->nlac", M, rel))             # (N, L, 3)
        M = M @ rotation_from_twist(xi.mean(axis=0))
    xi = twist(np.einsum("lba,nlbc->nlac", M, rel))
    floor = np.radians(min_sd_deg) ** 2
    C = np.einsum("nli,nlj->lij", xi, xi) / N + floor * np.eye(3)
    P = np.linalg.inv(C)
    root = np.asarray(part_parent) < 0
    P[root] = 0.0
    M[root] = np.eye(3)
    return PosePrior(twist(M), P, int(N), float(min_sd_deg))


def prior_rotation_step(H: np.ndarray, R_parent: np.ndarray, mean: np.ndarray, precision: np.ndarray,
                        weight: float, iterations: int = 6) -> np.ndarray:
    """argmin_R  -2 tr(R^T H) + weight * xi^T P xi,  xi = log(mean^T R_parent^T R), per part.

    H (..., 3, 3) the Procrustes cross-covariances (sum b a^T); R_parent, mean (..., 3, 3);
    precision P (..., 3, 3) rad^-2; weight in the units of H (m^2); batched over the leading
    axes (independent parts). Gauss-Newton on R = R_c exp([w]) from the better of the Procrustes
    optimum and the prior mean: with S = R_c^T H the data term is ~ 2 g.w + w^T (tr(S) I - S) w
    (g the axial vector of S^T - S; the curvature clamped to PSD, exact at the Procrustes
    optimum), the prior's log linearised with the right Jacobian."""
    H = np.asarray(H, np.float64)
    R0 = nearest_rotation(H)
    if weight <= 0:
        return R0
    wP = weight * np.asarray(precision, np.float64)
    T = np.swapaxes(R_parent @ mean, -1, -2)                  # xi = log(T R)

    def xi_of(R):
        return twist(T @ R)

    def energy(R):
        xi = xi_of(R)
        return -2.0 * np.einsum("...ij,...ij->...", R, H) + np.einsum("...i,...ij,...j->...", xi, wP, xi)

    Rm = np.swapaxes(T, -1, -2)
    R = np.where((energy(R0) <= energy(Rm))[..., None, None], R0, Rm)   # H may be rank-deficient
    eye = np.eye(3)
    for _ in range(iterations):
        S = np.swapaxes(R, -1, -2) @ H
        g = np.stack([S[..., 1, 2] - S[..., 2, 1], S[..., 2, 0] - S[..., 0, 2], S[..., 0, 1] - S[..., 1, 0]], axis=-1)
        Ss = 0.5 * (S + np.swapaxes(S, -1, -2))
        ev, U = np.linalg.eigh(np.trace(Ss, axis1=-2, axis2=-1)[..., None, None] * eye - Ss)
        K = (U * np.maximum(ev, 0.0)[..., None, :]) @ np.swapaxes(U, -1, -2)   # PSD
        xi = xi_of(R)
        J = right_jacobian_inv(xi)
        Jt = np.swapaxes(J, -1, -2)
        A = K + Jt @ wP @ J
        A = A + 1e-12 * np.trace(A, axis1=-2, axis2=-1)[..., None, None] * eye
        b = g + np.einsum("...ij,...j->...i", Jt @ wP, xi)
        w = -np.linalg.solve(A, b[..., None])[..., 0]
        R = R @ rotation_from_twist(w)
        if np.abs(w).max() < 1e-6:
            break
    return R
