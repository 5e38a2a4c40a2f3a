"""The learned prior over relative part rotations (scape_core.pose_prior)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from scape_core.errors import InputError
from scape_core.model.pose_prior import PosePrior, learn_pose_prior, prior_rotation_step, relative_rotations
from scape_core.geometry.rotations import nearest_rotation, rotation_from_twist, twist

PARENT = np.array([-1, 0, 1])   # a chain of three parts


def _angle_deg(A, B):
    return float(np.degrees(np.linalg.norm(twist(A.T @ B))))


def test_learned_prior_recovers_the_mean_and_spread_of_relative_rotations():
    rng = np.random.default_rng(0)
    N = 4000
    M1, M2 = rotation_from_twist(np.array([0.3, -0.2, 0.5])), rotation_from_twist(np.array([0.0, 1.1, 0.0]))
    sd1, sd2 = np.radians([20.0, 5.0, 10.0]), np.radians([2.0, 30.0, 8.0])
    R = np.empty((N, 3, 3, 3))
    R[:, 0] = rotation_from_twist(rng.normal(scale=1.0, size=(N, 3)))          # root: anything
    R[:, 1] = R[:, 0] @ M1 @ rotation_from_twist(rng.normal(size=(N, 3)) * sd1)
    R[:, 2] = R[:, 1] @ M2 @ rotation_from_twist(rng.normal(size=(N, 3)) * sd2)
    pp = learn_pose_prior(R, PARENT, min_sd_deg=3.0)
    assert _angle_deg(pp.mean[1], M1) < 1.0 and _angle_deg(pp.mean[2], M2) < 1.0
    assert np.allclose(pp.mean[0], np.eye(3)) and np.allclose(pp.precision[0], 0.0)
    for l, sd in ((1, sd1), (2, sd2)):
        got = np.sqrt(np.diag(np.linalg.inv(pp.precision[l])))
        want = np.sqrt(sd ** 2 + np.radians(3.0) ** 2)          # the floor adds (3 deg)^2
        assert np.allclose(got, want, rtol=0.08), (np.degrees(got), np.degrees(want))
    # the energy of the training poses is about 3/2 per part (chi-square, 3 dof), far more off-prior
    e = np.mean([pp.energy(R[i], PARENT) for i in range(200)])
    assert 2.0 < e < 4.0, e
    bad = R[0].copy()
    bad[2] = bad[1] @ M2 @ rotation_from_twist(np.radians([40.0, 0.0, 0.0]))   # 20 SD off in x
    assert pp.energy(bad, PARENT) > 50


def test_prior_round_trips_through_a_dict_and_bad_fields_are_named():
    rng = np.random.default_rng(1)
    R = rotation_from_twist(rng.normal(scale=0.4, size=(30, 3, 3)))
    pp = learn_pose_prior(R, PARENT)
    back = PosePrior.from_dict(pp.to_dict(), 3)
    assert np.allclose(back.mean, pp.mean, atol=1e-12) and np.allclose(back.precision, pp.precision)
    with pytest.raises(InputError, match="pose_prior.*precision"):
        PosePrior.from_dict({**pp.to_dict(), "precision": [[0.0]]}, 3)
    with pytest.raises(InputError, match="pose_prior"):
        PosePrior.from_dict({"mean_twist": [[0, 0, 0]] * 3}, 3)
    with pytest.raises(InputError, match="part rotations"):
        learn_pose_prior(R[0], PARENT)
    assert np.allclose(relative_rotations(R, PARENT)[:, 0], np.eye(3))


def test_prior_rotation_step_is_the_map_rotation_and_fills_in_what_the_data_leave_free():
    rng = np.random.default_rng(2)
    Rp = rotation_from_twist(rng.normal(size=3))
    M = rotation_from_twist(np.array([0.2, 0.4, -0.1]))
    Q = rotation_from_twist(rng.normal(size=3))
    P = Q @ np.diag(1.0 / np.radians([5.0, 15.0, 40.0]) ** 2) @ Q.T
    for trial in range(4):
        A = rng.normal(size=(40, 3))
        B = A @ rotation_from_twist(rng.normal(size=3)).T + 0.3 * rng.normal(size=(40, 3))
        H = B.T @ A
        w = 10.0 ** rng.uniform(-3, -1)

        def f(v):
            R = rotation_from_twist(v)
            xi = twist(M.T @ Rp.T @ R)
            return -2.0 * np.trace(R.T @ H) + w * xi @ P @ xi

        R1 = prior_rotation_step(H, Rp, M, P, w)
        starts = [twist(nearest_rotation(H)), twist(R1), twist(Rp @ M)]
        best = min((minimize(f, x0, method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-12, "maxiter": 20000})
                    for x0 in starts), key=lambda r: r.fun)
        assert f(twist(R1)) <= best.fun + 1e-6 * abs(best.fun)
        assert _angle_deg(R1, rotation_from_twist(best.x)) < 0.1
    # weight 0: plain Procrustes
    assert np.allclose(prior_rotation_step(H, Rp, M, P, 0.0), nearest_rotation(H))
    # two points (rank-1 H): the data fix two directions, the prior the twist about their line
    Rt = Rp @ M @ rotation_from_twist(np.array([0.0, 0.0, 0.3]))
    a = np.array([[0.0, 0.0, -0.05], [0.0, 0.0, 0.05]])
    H2 = (a @ Rt.T).T @ a
    R2 = prior_rotation_step(H2, Rp, M, np.eye(3) / np.radians(10.0) ** 2, 1e-6)
    assert np.allclose(R2 @ a[1], Rt @ a[1], atol=1e-3)              # the data direction kept
    assert _angle_deg(R2, Rp @ M) < _angle_deg(Rt, Rp @ M)          # the free twist from the prior
