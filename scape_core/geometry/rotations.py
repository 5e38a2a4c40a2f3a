"""Batched rotation algebra: twists (axis-angle), Rodrigues, nearest rotations, Procrustes.

Every function works on stacks: a leading ``...`` of any shape. Rotations are proper
(det = +1) 3x3 matrices acting on column vectors, ``y = R @ x``.

The *twist* of a rotation M (the seed's "joint angle in twist coordinates") is

    t = theta / (2 sin theta) * [m32 - m23, m13 - m31, m21 - m12],
    theta = arccos((tr M - 1) / 2),

i.e. the rotation axis scaled by the angle in radians (|t| = theta in [0, pi]).
The formula is evaluated with a series near theta = 0 and, near theta = pi where
the skew part vanishes, the axis is taken from the symmetric part of M.
"""

from __future__ import annotations

import numpy as np


def right_jacobian_inv(phi: np.ndarray) -> np.ndarray:
    """J_r^-1(phi) (..., 3, 3) for phi (..., 3): d log(exp(phi) exp(w)) / dw at w = 0."""
    th = np.linalg.norm(phi, axis=-1)
    K = skew(phi)
    small = th < 1e-6
    ts = np.where(small, 1.0, th)
    c = np.where(small, 1.0 / 12.0, 1.0 / ts ** 2 - (1.0 + np.cos(ts)) / (2.0 * ts * np.sin(ts)))
    return np.eye(3) + 0.5 * K + c[..., None, None] * (K @ K)


def fibonacci_axes(k: int) -> np.ndarray:
    """(k, 3) unit vectors spread evenly over the sphere."""
    i = np.arange(k) + 0.5
    z = 1 - 2 * i / k
    r = np.sqrt(np.maximum(0.0, 1 - z * z))
    phi = np.pi * (1 + 5 ** 0.5) * i
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def rotation_grid(axes: int, angles_deg: tuple[float, ...]) -> np.ndarray:
    """(1 + axes * len(angles), 3, 3): the identity and rotations by each angle about each axis."""
    ax = fibonacci_axes(axes)
    tw = [np.zeros((1, 3))] + [ax * np.radians(a) for a in angles_deg]
    return rotation_from_twist(np.concatenate(tw))


#: Below this angle (rad) theta / (2 sin theta) uses its Taylor series.
_SMALL = 1e-4


#: Above pi - this angle (rad) the axis comes from the symmetric part of M.
_NEAR_PI = 1e-3


def skew(t: np.ndarray) -> np.ndarray:
    """(..., 3) vectors -> (..., 3, 3) cross-product matrices [t]x."""
    t = np.asarray(t, dtype=np.float64)
    K = np.zeros(t.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -t[..., 2], t[..., 1]
    K[..., 1, 0], K[..., 1, 2] = t[..., 2], -t[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -t[..., 1], t[..., 0]
    return K


def rotation_from_twist(t: np.ndarray) -> np.ndarray:
    """Rodrigues: (..., 3) twists (axis * angle, rad) -> (..., 3, 3) rotations.

    Uses the series of sin(x)/x and (1 - cos x)/x^2 near 0, so t = 0 gives exactly I.
    """
    t = np.asarray(t, dtype=np.float64)
    th2 = np.einsum("...i,...i->...", t, t)
    th = np.sqrt(th2)
    small = th < _SMALL
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ths)) / (ths * ths))
    K = skew(t)
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def twist(M: np.ndarray) -> np.ndarray:
    """The seed's twist of (..., 3, 3) rotations -> (..., 3), |t| = angle in [0, pi] rad.

    Robust near 0 (series of theta / (2 sin theta)) and near pi (axis from the symmetric
    part (M + M^T)/2 - cos(theta) I = (1 - cos theta) n n^T, signed by the skew part).
    Inputs are assumed to be rotations (project with :func:`nearest_rotation` first if not).
    """
    M = np.asarray(M, dtype=np.float64)
    w = np.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], axis=-1)
    c = np.clip((np.trace(M, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    s = 0.5 * np.linalg.norm(w, axis=-1)  # = sin(theta) >= 0
    th = np.arctan2(s, c)  # accurate over the whole range, unlike arccos near 0 and pi
    small = th < _SMALL
    ths = np.where(small, 1.0, th)
    ss = np.where(small, 1.0, s)
    f = np.where(small, 0.5 + th * th / 12.0, ths / (2.0 * np.where(ss == 0, 1.0, ss)))
    t = f[..., None] * w
    near_pi = th > np.pi - _NEAR_PI
    if np.any(near_pi):
        Mp = M[near_pi]
        cp = c[near_pi]
        B = 0.5 * (Mp + np.swapaxes(Mp, -1, -2)) - cp[:, None, None] * np.eye(3)  # (1-c) n n^T
        col = np.argmax(np.einsum("kii->ki", B), axis=1)
        n = B[np.arange(len(B)), :, col]
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        sign = np.sign(np.einsum("ki,ki->k", n, w[near_pi]))
        sign[sign == 0] = 1.0
        t[near_pi] = (sign * th[near_pi])[:, None] * n
    return t


def _svd_nearest_rotation(A: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(A)
    d = np.where(np.linalg.det(U @ Vt) < 0, -1.0, 1.0)
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def _cofactor(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Component-major (9, k) matrices (row-major entries) -> cofactors (9, k), determinants (k,).

    X^-T = cof / det."""
    a0, a1, a2, b0, b1, b2, c0, c1, c2 = x
    C = np.array([b1 * c2 - b2 * c1, b2 * c0 - b0 * c2, b0 * c1 - b1 * c0,
                  c1 * a2 - c2 * a1, c2 * a0 - c0 * a2, c0 * a1 - c1 * a0,
                  a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])
    return C, a0 * C[0] + a1 * C[1] + a2 * C[2]


def nearest_rotation(A: np.ndarray, tol: float = 1e-12, iterations: int = 8) -> np.ndarray:
    """(..., 3, 3) matrices -> the nearest proper rotations in Frobenius norm (polar factor, det +1).

    Large stacks use the scaled Newton iteration for the polar factor, X <- (g X + X^-T / g) / 2
    with g = (|X^-1|_F / |X|_F)^(1/2) (Higham 1986: quadratic convergence, elementwise work
    only), at most ``iterations`` steps. Matrices with det <= 0 (their polar factor is a reflection),
    badly conditioned ones and any whose last step still moved by more than ``tol`` (relative,
    Frobenius) go through the SVD (NaN input raises there, as before). Both paths agree to ~1e-14.
    """
    A = np.asarray(A, dtype=np.float64)
    if A.ndim < 3 or A[..., 0, 0].size < 64:
        return _svd_nearest_rotation(A)
    shape = A.shape
    M = A.reshape(-1, 3, 3)
    x = np.ascontiguousarray(M.reshape(-1, 9).T)                      # (9, k)
    x = x / np.maximum(np.sqrt((x * x).sum(0)), 1e-300)
    C, det = _cofactor(x)
    fallback = ~(det > 1e-6)                       # reflection, (near) singular or NaN
    change = np.zeros(x.shape[1])
    with np.errstate(all="ignore"):
        for _ in range(iterations):
            det = np.where(fallback, 1.0, det)
            xit = C / det                                               # X^-T
            g = np.sqrt(np.sqrt((xit * xit).sum(0) / (x * x).sum(0)))
            xn = 0.5 * (g * x + xit / g)
            change = ((xn - x) ** 2).sum(0)
            x = xn
            C, det = _cofactor(x)
            fallback |= ~(det > 0)
            if not (change[~fallback] > 3.0 * tol ** 2).any():
                break
    fallback |= ~(change <= 3.0 * tol ** 2)
    R = np.ascontiguousarray(x.T).reshape(-1, 3, 3)
    if fallback.any():
        R[fallback] = _svd_nearest_rotation(M[fallback])
    return R.reshape(shape)


def rotation_from_covariance(H: np.ndarray) -> np.ndarray:
    """Kabsch: (..., 3, 3) cross-covariances H = sum_j (y_j - cy)(x_j - cx)^T -> R maximising tr(R^T H).

    The minimiser of sum_j ||R (x_j - cx) - (y_j - cy)||^2 over proper rotations.
    """
    return nearest_rotation(H)


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> angles in radians, [0, pi]."""
    return np.linalg.norm(twist(R), axis=-1)
