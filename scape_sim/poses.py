"""Pose parameterisation, joint limits, the named pose library and seeded sampling.

A pose is a mapping ``joint name -> (flex, abduct, rotate)`` in degrees. Each posed
joint is an ``anny`` bone; its rotation is applied about the bone's rest-pose head, in
world-aligned axes of the rest pose (metres, z up, the subject facing -y, its left on
+x), and composed down the kinematic chain. The three angles map to world axes with a
per-joint sign so that positive values mean the anatomical motion named below:

=============  =======================================  =============================
joint          flex (about x)                           abduct (about y) / rotate (z)
=============  =======================================  =============================
spine_lower    bend forward                             bend to the left / twist left
spine_upper    bend forward                             bend to the left / twist left
neck           nod forward                              tilt left / turn left
shoulder_l/r   raise the arm forward                    raise sideways / swing forward
elbow_l/r      bend the elbow                           (fixed) / (fixed)
wrist_l/r      bend the wrist (palm side)               side bend / (fixed)
hip_l/r        raise the thigh forward                  spread outward / turn outward
knee_l/r       bend the knee                            (fixed) / (fixed)
ankle_l/r      toes up (dorsiflexion)                   (fixed) / (fixed)
=============  =======================================  =============================

The rotation of a joint is ``R = Rz(s_z*rotate) @ Ry(s_y*abduct) @ Rx(s_x*flex)``.
All angles are zero in the anny rest pose (an A-pose with the elbows bent about 30 degrees,
so the elbow's range starts at -30, a straight arm); the template pose is the scanning
stance ``POSE_LIBRARY["scan_stance"]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from scape_core.errors import InputError


@dataclass(frozen=True)
class Joint:
    """One posed joint: the anny bone it drives, axis signs and limits (degrees)."""

    name: str
    bone: str
    signs: tuple[float, float, float]
    lower: tuple[float, float, float]
    upper: tuple[float, float, float]


def _lr(name: str, bone: str, signs_l, lower, upper) -> list[Joint]:
    sx, sy, sz = signs_l
    return [
        Joint(f"{name}_l", f"{bone}.L", (sx, sy, sz), lower, upper),
        Joint(f"{name}_r", f"{bone}.R", (sx, -sy, -sz), lower, upper),
    ]


#: The joint limits of the pose data set (degrees), frozen: :func:`sample_poses`,
#: :func:`perturb_pose` and :func:`clip_to_limits` clip to these, so the data sets stay the same
#: arrays whatever the anatomical limits below are widened to.
_DATASET_JOINTS: tuple[Joint, ...] = tuple(
    [
        Joint("spine_lower", "spine04", (1.0, 1.0, 1.0), (-25.0, -25.0, -30.0), (50.0, 25.0, 30.0)),
        Joint("spine_upper", "spine02", (1.0, 1.0, 1.0), (-20.0, -20.0, -30.0), (40.0, 20.0, 30.0)),
        Joint("neck", "neck01", (1.0, 1.0, 1.0), (-40.0, -35.0, -70.0), (50.0, 35.0, 70.0)),
        *_lr("shoulder", "upperarm01", (-1.0, -1.0, -1.0), (-50.0, -20.0, -40.0), (170.0, 135.0, 110.0)),
        *_lr("elbow", "lowerarm01", (-1.0, 1.0, 1.0), (-30.0, 0.0, 0.0), (120.0, 0.0, 0.0)),
        *_lr("wrist", "wrist", (-1.0, -1.0, 1.0), (-60.0, -25.0, 0.0), (70.0, 25.0, 0.0)),
        *_lr("hip", "upperleg01", (-1.0, -1.0, 1.0), (-25.0, -20.0, -40.0), (120.0, 50.0, 45.0)),
        *_lr("knee", "lowerleg01", (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), (140.0, 0.0, 0.0)),
        *_lr("ankle", "foot", (-1.0, 1.0, 1.0), (-45.0, 0.0, 0.0), (25.0, 0.0, 0.0)),
    ]
)

#: Where the anatomical limits reach beyond the data-set limits (joint kind -> lower, upper):
#: the ranges real people reach at the ends of their motion (high kicks, deep squats and
#: lunges, arms behind the back or fully bent), which the hard poses use.
_WIDER: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "spine_upper": ((-20.0, -20.0, -35.0), (40.0, 20.0, 35.0)),
    "shoulder": ((-60.0, -30.0, -60.0), (170.0, 135.0, 130.0)),
    "hip": ((-25.0, -20.0, -40.0), (120.0, 60.0, 45.0)),
    "ankle": ((-45.0, 0.0, 0.0), (35.0, 0.0, 0.0)),
}


def _widened(j: Joint) -> Joint:
    lim = _WIDER.get(j.name) or _WIDER.get(j.name.rsplit("_", 1)[0])
    return j if lim is None else Joint(j.name, j.bone, j.signs, lim[0], lim[1])


#: The posed joints, in kinematic order (parents before children), with their anatomical limits
#: (what :func:`validate_pose` accepts; wider than the data-set limits where ``_WIDER`` says).
JOINTS: tuple[Joint, ...] = tuple(_widened(j) for j in _DATASET_JOINTS)
JOINT_NAMES: tuple[str, ...] = tuple(j.name for j in JOINTS)
JOINTS_BY_NAME: dict[str, Joint] = {j.name: j for j in JOINTS}
DOF_NAMES = ("flex", "abduct", "rotate")

Pose = dict[str, tuple[float, float, float]]


def _sym(name: str, l, r=None) -> Pose:
    """Both sides of a bilateral joint (r defaults to l)."""
    return {f"{name}_l": tuple(l), f"{name}_r": tuple(l if r is None else r)}


_STANCE: Pose = {**_sym("shoulder", (0, 8, 0)), **_sym("elbow", (-20, 0, 0)), **_sym("hip", (0, 4, 0))}


def _with_stance(**parts: tuple) -> Pose:
    pose = dict(_STANCE)
    for k, v in parts.items():
        pose[k] = tuple(float(x) for x in v)
    return pose


#: Named poses of wide variety (degrees). ``scan_stance`` is the template pose: feet apart,
#: arms away from the body, as a whole-body scanner operator asks.
POSE_LIBRARY: dict[str, Pose] = {
    "scan_stance": dict(_STANCE),
    "arms_raised": {**_STANCE, **_sym("shoulder", (0, 120, 0)), **_sym("elbow", (10, 0, 0))},
    "arms_up_straight": {**_STANCE, **_sym("shoulder", (160, 20, 0))},
    "arms_forward": {**_STANCE, **_sym("shoulder", (80, 0, 40))},
    "arms_crossed": {**_STANCE, **_sym("shoulder", (60, -10, 70)), **_sym("elbow", (95, 0, 0))},
    "akimbo": {**_STANCE, **_sym("shoulder", (-10, 35, -10)), **_sym("elbow", (100, 0, 0)), **_sym("wrist", (-30, 0, 0))},
    "t_pose": {**_STANCE, **_sym("shoulder", (0, 45, 0))},
    "elbows_bent": {**_STANCE, **_sym("shoulder", (10, 20, 0)), **_sym("elbow", (110, 0, 0))},
    "flexing": {**_STANCE, **_sym("shoulder", (0, 50, 20)), **_sym("elbow", (115, 0, 0)), **_sym("wrist", (40, 0, 0))},
    "boxer": {**_STANCE, "shoulder_l": (50, 10, 30), "shoulder_r": (20, 10, 20), **_sym("elbow", (105, 0, 0)),
              "spine_upper": (10, 0, -15)},
    "knees_bent": {**_STANCE, **_sym("hip", (45, 6, 0)), **_sym("knee", (80, 0, 0)), **_sym("ankle", (20, 0, 0))},
    "squat": {**_STANCE, **_sym("hip", (100, 20, 15)), **_sym("knee", (130, 0, 0)), **_sym("ankle", (25, 0, 0)),
              **_sym("shoulder", (80, 0, 0)), "spine_lower": (25, 0, 0)},
    "lunge_left": {**_STANCE, "hip_l": (80, 4, 0), "knee_l": (90, 0, 0), "ankle_l": (10, 0, 0),
                   "hip_r": (-20, 4, 0), "knee_r": (30, 0, 0), "ankle_r": (-20, 0, 0)},
    "lunge_right": {**_STANCE, "hip_r": (80, 4, 0), "knee_r": (90, 0, 0), "ankle_r": (10, 0, 0),
                    "hip_l": (-20, 4, 0), "knee_l": (30, 0, 0), "ankle_l": (-20, 0, 0)},
    "leg_lifted_left": {**_STANCE, "hip_l": (90, 5, 0), "knee_l": (95, 0, 0), "shoulder_l": (0, 40, 0),
                        "shoulder_r": (0, 40, 0)},
    "leg_lifted_right": {**_STANCE, "hip_r": (90, 5, 0), "knee_r": (95, 0, 0), "shoulder_l": (0, 40, 0),
                         "shoulder_r": (0, 40, 0)},
    "leg_side": {**_STANCE, "hip_l": (0, 45, 0), "shoulder_l": (0, 60, 0), "shoulder_r": (0, 60, 0)},
    "bend_forward": {**_STANCE, "spine_lower": (45, 0, 0), "spine_upper": (35, 0, 0), **_sym("shoulder", (60, 5, 0))},
    "bend_back": {**_STANCE, "spine_lower": (-20, 0, 0), "spine_upper": (-15, 0, 0), "neck": (-20, 0, 0)},
    "bend_side_left": {**_STANCE, "spine_lower": (0, 20, 0), "spine_upper": (0, 18, 0), "shoulder_r": (0, 110, 0)},
    "bend_side_right": {**_STANCE, "spine_lower": (0, -20, 0), "spine_upper": (0, -18, 0), "shoulder_l": (0, 110, 0)},
    "twist_left": {**_STANCE, "spine_lower": (0, 0, 25), "spine_upper": (0, 0, 25), **_sym("elbow", (60, 0, 0))},
    "twist_right": {**_STANCE, "spine_lower": (0, 0, -25), "spine_upper": (0, 0, -25), **_sym("elbow", (60, 0, 0))},
    "head_turn_left": {**_STANCE, "neck": (0, 0, 60)},
    "head_turn_right": {**_STANCE, "neck": (0, 0, -60)},
    "head_tilt": {**_STANCE, "neck": (10, 30, 0)},
    "head_down": {**_STANCE, "neck": (45, 0, 0)},
    "reach_up_left": {**_STANCE, "shoulder_l": (150, 30, 0), "spine_upper": (0, -10, 0), "neck": (-15, 0, 10)},
    "throw": {**_STANCE, "shoulder_r": (40, 100, -30), "elbow_r": (90, 0, 0), "shoulder_l": (70, 10, 0),
              "spine_upper": (0, 0, -20), "hip_l": (20, 4, 0), "knee_l": (20, 0, 0)},
    "walk_stride": {**_STANCE, "hip_l": (30, 4, 0), "knee_l": (15, 0, 0), "hip_r": (-15, 4, 0), "knee_r": (30, 0, 0),
                    "shoulder_l": (-20, 10, 0), "shoulder_r": (25, 10, 0), **_sym("elbow", (30, 0, 0))},
}


def _mirror(pose: Pose) -> Pose:
    """The left-right mirror image of a pose (sides swapped, side bends and twists negated)."""
    out: Pose = {}
    for name, (fx, ab, rz) in pose.items():
        if name.endswith("_l") or name.endswith("_r"):
            out[name[:-1] + ("r" if name.endswith("_l") else "l")] = (fx, ab, rz)
        else:
            out[name] = (fx, -ab, -rz)
    return out


_KICK_FRONT_LEFT = _with_stance(hip_l=(115, 4, 0), knee_l=(8, 0, 0), ankle_l=(-30, 0, 0), knee_r=(8, 0, 0),
                                spine_lower=(-12, 0, 0), shoulder_l=(-20, 55, 0), shoulder_r=(30, 60, 0))
_ONE_LEG_STAND = _with_stance(hip_r=(100, 5, 0), knee_r=(125, 0, 0), ankle_r=(-30, 0, 0),
                              **_sym("shoulder", (0, 45, 0)), **_sym("elbow", (0, 0, 0)))
_LUNGE_LEFT = _with_stance(hip_l=(90, 4, 0), knee_l=(95, 0, 0), ankle_l=(10, 0, 0), hip_r=(-15, 4, 0),
                           knee_r=(80, 0, 0), ankle_r=(-45, 0, 0), **_sym("shoulder", (150, 15, 0)))
_TWIST_LEFT = _with_stance(spine_lower=(0, 0, 30), spine_upper=(0, 0, 35), neck=(0, 0, 50),
                           shoulder_l=(-30, 30, -40), shoulder_r=(70, 0, 70), elbow_l=(70, 0, 0), elbow_r=(30, 0, 0))
_SIDE_BEND_LEFT = _with_stance(spine_lower=(0, 25, 0), spine_upper=(0, 20, 0), neck=(0, 20, 0),
                               shoulder_r=(0, 135, 0), elbow_r=(20, 0, 0), shoulder_l=(0, -10, 0))

#: Hard poses for occlusion-robustness check sets: poses beyond the comfort zone of
#: :data:`POSE_LIBRARY`, at the joint limits real people reach (kicks and one-leg stands, deep
#: squats and lunges, torso twists and side bends, arms crossed, overhead, behind the back,
#: hands on the hips or behind the head). Not part of any data set; within the anatomical
#: limits of :data:`JOINTS` (some beyond the data-set limits).
HARD_POSE_LIBRARY: dict[str, Pose] = {
    "kick_front_left": _KICK_FRONT_LEFT,
    "kick_front_right": _mirror(_KICK_FRONT_LEFT),
    "one_leg_stand": _ONE_LEG_STAND,
    "kick_side_left": _with_stance(hip_l=(10, 60, 0), knee_l=(5, 0, 0), ankle_l=(-30, 0, 0), spine_lower=(0, -20, 0),
                                   spine_upper=(0, -10, 0), shoulder_l=(0, 30, 0), shoulder_r=(0, 70, 0)),
    "deep_squat": _with_stance(**_sym("hip", (120, 25, 20)), **_sym("knee", (140, 0, 0)), **_sym("ankle", (35, 0, 0)),
                               spine_lower=(35, 0, 0), **_sym("shoulder", (85, 0, 40)), **_sym("elbow", (0, 0, 0))),
    "deep_lunge_left": _LUNGE_LEFT,
    "deep_lunge_right": _mirror(_LUNGE_LEFT),
    "crouch_pick_up": _with_stance(**_sym("hip", (110, 15, 10)), **_sym("knee", (120, 0, 0)), **_sym("ankle", (30, 0, 0)),
                                   spine_lower=(45, 0, 0), spine_upper=(30, 0, 0), neck=(-20, 0, 0),
                                   shoulder_r=(70, 10, 0), elbow_r=(0, 0, 0)),
    "twist_deep_left": _TWIST_LEFT,
    "twist_deep_right": _mirror(_TWIST_LEFT),
    "side_bend_deep_left": _SIDE_BEND_LEFT,
    "side_bend_deep_right": _mirror(_SIDE_BEND_LEFT),
    "arms_crossed_tight": _with_stance(shoulder_l=(0, -12, 130), elbow_l=(78, 0, 0), shoulder_r=(10, -10, 120),
                                       elbow_r=(90, 0, 0)),
    "arms_overhead_reach": _with_stance(**_sym("shoulder", (5, 135, 0)), **_sym("elbow", (15, 0, 0))),
    "arms_behind_back": _with_stance(**_sym("shoulder", (-55, -30, -60)), **_sym("elbow", (-25, 0, 0))),
    "hands_behind_head": _with_stance(**_sym("shoulder", (-30, 130, 20)), **_sym("elbow", (120, 0, 0)), neck=(10, 0, 0)),
    "arm_across_chest": _with_stance(shoulder_r=(164, 135, -28), elbow_r=(13, 0, 0), shoulder_l=(60, 0, 40),
                                     elbow_l=(100, 0, 0)),
    "reach_back_right": _with_stance(shoulder_r=(-60, 20, -20), elbow_r=(0, 0, 0), spine_lower=(0, 0, -30),
                                     spine_upper=(0, 0, -30), neck=(0, 0, -60), shoulder_l=(40, 20, 40)),
}


def validate_pose(pose: dict, where: str = "pose") -> Pose:
    """Check joint names, DOF count and limits; return the pose as float tuples.

    Raises InputError naming the joint and the allowed names/range.
    """
    out: Pose = {}
    for name, angles in pose.items():
        joint = JOINTS_BY_NAME.get(name)
        if joint is None:
            raise InputError(f"{where}: unknown joint {name!r}; allowed: {', '.join(JOINT_NAMES)}")
        a = tuple(float(x) for x in angles)
        if len(a) != 3 or not all(np.isfinite(a)):
            raise InputError(f"{where}: joint {name!r} needs 3 finite angles (flex, abduct, rotate) in degrees")
        for k in range(3):
            if not (joint.lower[k] - 1e-9 <= a[k] <= joint.upper[k] + 1e-9):
                raise InputError(
                    f"{where}: joint {name!r} {DOF_NAMES[k]}={a[k]:g} deg is outside its limits "
                    f"[{joint.lower[k]:g}, {joint.upper[k]:g}]"
                )
        out[name] = a
    return out


def named_pose(name: str) -> Pose:
    """A pose from :data:`POSE_LIBRARY` or :data:`HARD_POSE_LIBRARY`; InputError lists the
    names on a miss."""
    if name in POSE_LIBRARY:
        return dict(POSE_LIBRARY[name])
    if name in HARD_POSE_LIBRARY:
        return dict(HARD_POSE_LIBRARY[name])
    raise InputError(f"unknown pose {name!r}; allowed: {', '.join(sorted(POSE_LIBRARY) + sorted(HARD_POSE_LIBRARY))}")


def pose_to_array(pose: Pose) -> np.ndarray:
    """(len(JOINTS), 3) degrees, zeros for joints the pose leaves out."""
    arr = np.zeros((len(JOINTS), 3))
    for i, j in enumerate(JOINTS):
        if j.name in pose:
            arr[i] = pose[j.name]
    return arr


def array_to_pose(arr: np.ndarray) -> Pose:
    """Inverse of :func:`pose_to_array` (all joints present)."""
    return {j.name: tuple(float(x) for x in arr[i]) for i, j in enumerate(JOINTS)}


def joint_rotation(joint: Joint, angles_deg) -> np.ndarray:
    """(3, 3) rotation of one joint in rest-pose world axes."""
    fx, ab, rz = (float(a) for a in angles_deg)
    sx, sy, sz = joint.signs
    return Rotation.from_euler("ZYX", [sz * rz, sy * ab, sx * fx], degrees=True).as_matrix()


def joint_limits(extended: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper), each (len(JOINTS), 3) degrees: the data-set limits, or with ``extended``
    the anatomical limits of :data:`JOINTS` (what :func:`validate_pose` accepts)."""
    joints = JOINTS if extended else _DATASET_JOINTS
    return np.array([j.lower for j in joints]), np.array([j.upper for j in joints])


def clip_to_limits(arr: np.ndarray, extended: bool = False) -> np.ndarray:
    """Clip a (len(JOINTS), 3) angle array (degrees) to the data-set joint limits (the pose data
    set's sampling range), or with ``extended`` to the anatomical limits of :data:`JOINTS`."""
    lo, hi = joint_limits(extended)
    return np.clip(arr, lo, hi)


def sample_poses(n: int, rng: np.random.Generator, library: bool = True) -> list[tuple[str, Pose]]:
    """``n`` varied poses: the template pose first, then the named library, then seeded samples.

    Samples mix two random library poses and add a uniform perturbation of up to a third of
    each joint's range, clipped to the limits, so they stay plausible and within limits.
    Returns ``(name, pose)`` pairs; sampled ones are named ``random_###``.
    """
    if n < 1:
        raise InputError(f"number of poses must be >= 1, got {n}")
    names = ["scan_stance"] + [k for k in POSE_LIBRARY if k != "scan_stance"] if library else ["scan_stance"]
    out: list[tuple[str, Pose]] = [(k, named_pose(k)) for k in names[:n]]
    lo, hi = joint_limits()  # the frozen data-set limits
    lib = [pose_to_array(POSE_LIBRARY[k]) for k in POSE_LIBRARY]
    i = 0
    while len(out) < n:
        a, b = rng.choice(len(lib), size=2, replace=False)
        # upper body from one pose, lower body from another, then jitter
        mix = lib[a].copy()
        lower_rows = [k for k, j in enumerate(JOINTS) if j.name.split("_")[0] in ("hip", "knee", "ankle")]
        mix[lower_rows] = lib[b][lower_rows]
        jitter = rng.uniform(-1.0, 1.0, size=mix.shape) * (hi - lo) / 6.0
        arr = clip_to_limits(mix + jitter)
        out.append((f"random_{i:03d}", array_to_pose(arr)))
        i += 1
    return out


def perturb_pose(pose: Pose, rng: np.random.Generator, degrees: float = 5.0) -> Pose:
    """A similar but not identical pose: each angle of every joint moved by up to ``degrees``.

    Used for the body data set (every person in a similar stance); clipped to the limits.
    """
    arr = pose_to_array(pose)
    lo, hi = joint_limits()  # the frozen data-set limits
    movable = (hi - lo) > 0
    arr = arr + rng.uniform(-degrees, degrees, size=arr.shape) * movable
    return array_to_pose(clip_to_limits(arr))


def sample_hard_poses(n: int, rng: np.random.Generator, jitter_deg: float = 5.0) -> list[tuple[str, Pose]]:
    """``n`` hard poses: :data:`HARD_POSE_LIBRARY` in a seeded shuffled order (reshuffled after
    each pass), each angle of every movable joint moved by up to ``jitter_deg`` and clipped to
    the anatomical limits, so repeated names differ. Returns ``(name~, pose)`` pairs."""
    if n < 1:
        raise InputError(f"number of poses must be >= 1, got {n}")
    if not (np.isfinite(jitter_deg) and 0 <= jitter_deg <= 30):
        raise InputError(f"jitter_deg must be in [0, 30], got {jitter_deg!r}")
    lo, hi = joint_limits(extended=True)
    movable = (hi - lo) > 0
    names = list(HARD_POSE_LIBRARY)
    out: list[tuple[str, Pose]] = []
    order: list[int] = []
    while len(out) < n:
        if not order:
            order = [int(k) for k in rng.permutation(len(names))]
        name = names[order.pop(0)]
        arr = pose_to_array(HARD_POSE_LIBRARY[name])
        arr = arr + rng.uniform(-jitter_deg, jitter_deg, size=arr.shape) * movable
        out.append((f"{name}~", array_to_pose(clip_to_limits(arr, extended=True))))
    return out
