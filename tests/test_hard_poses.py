"""The hard pose library: limits, names, seeded sampling, held-out hard poses, floor placement;
and the pose data set unchanged by the wider anatomical limits."""

import hashlib

import numpy as np
import pytest

from scape_core.errors import InputError
from scape_sim import poses as P
from scape_sim.cases import held_out_pose


def _digest(arrays) -> str:
    m = hashlib.sha256()
    for a in arrays:
        m.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return m.hexdigest()[:16]


def test_every_hard_pose_validates_and_resolves_by_name():
    assert 16 <= len(P.HARD_POSE_LIBRARY) <= 20
    assert not set(P.HARD_POSE_LIBRARY) & set(P.POSE_LIBRARY)
    for name, pose in P.HARD_POSE_LIBRARY.items():
        P.validate_pose(pose, where=name)
        assert P.named_pose(name) == pose
    for name, pose in P.POSE_LIBRARY.items():
        P.validate_pose(pose, where=name)
    with pytest.raises(InputError, match=r"unknown pose 'nope'; allowed: .*scan_stance.*deep_squat"):
        P.named_pose("nope")


def test_anatomical_limits_contain_the_data_set_limits_and_errors_name_the_range():
    lo, hi = P.joint_limits(extended=True)
    dlo, dhi = P.joint_limits()
    assert np.all(lo <= dlo) and np.all(hi >= dhi) and np.any(hi > dhi)
    assert np.array_equal(lo, [j.lower for j in P.JOINTS]) and np.array_equal(hi, [j.upper for j in P.JOINTS])
    with pytest.raises(InputError, match=r"'hip_l' abduct=70 deg is outside its limits \[-20, 60\]"):
        P.validate_pose({"hip_l": (0, 70, 0)})


# These hashes pin the pose data set: sample_poses / perturb_pose / clip_to_limits (and so
# generate_datasets) must give exactly these arrays; they were recorded before the hard pose
# library widened the anatomical limits. Do not update them unless the data set is meant to change.
PINNED = {
    0: "8d95f47d35031bd0",
    1: "a88639bff689abdc",
    7: "06d7674526e42574",
    42: "2ed791b385acd4f1",
}
PINNED_PERTURB_STANCE = "9a96bfd1cefb2e55"    # 37 x perturb_pose(scan_stance, rng(5), 5 deg)
PINNED_PERTURB_LIBRARY = "5cdb209c11afe77e"   # perturb_pose(each library pose, rng(9), 30 deg)
PINNED_CLIP = "7f6d6aeb3fc6228e"              # clip_to_limits(rng(2).uniform(-200, 200))


def test_the_pose_data_set_is_unchanged():
    for seed, want in PINNED.items():
        poses = P.sample_poses(100, np.random.default_rng(seed))
        assert _digest(P.pose_to_array(p) for _, p in poses) == want, seed
    r = np.random.default_rng(5)
    stance = P.named_pose("scan_stance")
    assert _digest(P.pose_to_array(P.perturb_pose(stance, r, 5.0)) for _ in range(37)) == PINNED_PERTURB_STANCE
    r = np.random.default_rng(9)
    assert _digest(P.pose_to_array(P.perturb_pose(p, r, 30.0)) for p in P.POSE_LIBRARY.values()) \
        == PINNED_PERTURB_LIBRARY
    r = np.random.default_rng(2)
    assert _digest([P.clip_to_limits(r.uniform(-200, 200, (len(P.JOINTS), 3)))]) == PINNED_CLIP


def test_sample_hard_poses_is_seeded_shuffled_jittered_and_within_limits():
    n_lib = len(P.HARD_POSE_LIBRARY)
    a = P.sample_hard_poses(2 * n_lib + 3, np.random.default_rng(4))
    b = P.sample_hard_poses(2 * n_lib + 3, np.random.default_rng(4))
    c = P.sample_hard_poses(2 * n_lib + 3, np.random.default_rng(5))
    assert [n for n, _ in a] == [n for n, _ in b]
    assert all(np.array_equal(P.pose_to_array(p), P.pose_to_array(q)) for (_, p), (_, q) in zip(a, b))
    assert [n for n, _ in a] != [n for n, _ in c]
    names = [n for n, _ in a]
    assert all(n.endswith("~") and n[:-1] in P.HARD_POSE_LIBRARY for n in names)
    assert sorted(names[:n_lib]) == sorted(f"{k}~" for k in P.HARD_POSE_LIBRARY)  # each once a pass
    assert names[:n_lib] != [f"{k}~" for k in P.HARD_POSE_LIBRARY]  # shuffled
    lo, hi = P.joint_limits(extended=True)
    for name, pose in a:
        P.validate_pose(pose, where=name)
        arr = P.pose_to_array(pose)
        base = P.pose_to_array(P.HARD_POSE_LIBRARY[name[:-1]])
        assert np.all(np.abs(arr - base) <= 5.0 + 1e-9) and not np.array_equal(arr, base)
    repeated = [P.pose_to_array(p) for n, p in a if n == names[0]]
    assert len(repeated) >= 2 and not np.array_equal(repeated[0], repeated[1])
    with pytest.raises(InputError, match="number of poses"):
        P.sample_hard_poses(0, np.random.default_rng(0))


def test_held_out_hard_pose_is_deterministic_and_its_own_stream():
    p = held_out_pose("hard_3", 17)
    assert P.pose_to_array(p).tolist() == P.pose_to_array(held_out_pose("hard_3", 17)).tolist()
    assert not np.array_equal(P.pose_to_array(p), P.pose_to_array(held_out_pose("heldout_3", 17)))
    assert not np.array_equal(P.pose_to_array(p), P.pose_to_array(held_out_pose("hard_3", 18)))
    want = P.sample_hard_poses(4, np.random.default_rng([17, 11, 4242]))[3][1]
    assert np.array_equal(P.pose_to_array(p), P.pose_to_array(want))
    assert held_out_pose("deep_squat", 17) == P.HARD_POSE_LIBRARY["deep_squat"]


def test_a_kick_stands_on_one_foot_on_the_floor():
    from scape_sim.subjects import POSE_SUBJECT, Phenotype, body_model

    m = body_model()
    rest = m.rest_shape(Phenotype(**POSE_SUBJECT))
    V = m.pose(rest, P.named_pose("kick_front_left"), 1.0).vertices
    assert V[:, 2].min() == pytest.approx(0.0, abs=1e-9)
    on_floor = V[:, 2] < 0.02
    assert on_floor.sum() > 50 and np.all(V[on_floor, 0] < 0)  # only the right (standing) foot
    left_foot = rest.vertices[:, 0] > 0.05
    low = rest.vertices[:, 2] < 0.1
    assert V[left_foot & low, 2].min() > 0.6  # the kicking foot is high in the air
