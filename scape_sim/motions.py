"""Ground-truth motion sequences: keyframed poses, interpolated, at 30 frames per second or more.

A motion is a list of keyframes ``(time s, pose, heading deg, (x, y) m)``; frames are
sampled at ``fps`` with a periodic or clamped Catmull-Rom spline through the keyframe
joint angles (clipped to the joint limits), the heading and the floor position.

The library (:data:`MOTIONS`): ``walk`` (two gait cycles, 1.1 s each, 1.25 m/s along -y),
``arm_swings`` (both arms swung forward/back and raised sideways), ``squat`` (down and up),
``turn`` (a 120 degree turn in place with stepping). Each starts from the scanning stance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scape_core.errors import InputError
from scape_sim import poses as P


@dataclass(frozen=True)
class Keyframe:
    time: float
    pose: P.Pose
    heading_deg: float = 0.0
    offset: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class Motion:
    """A sampled motion: per frame joint angles (F, Jp, 3) deg, heading (F,) deg, offset (F, 2) m."""

    name: str
    fps: float
    angles: np.ndarray
    heading_deg: np.ndarray
    offset: np.ndarray

    @property
    def n_frames(self) -> int:
        return len(self.angles)

    def pose(self, i: int) -> P.Pose:
        return P.array_to_pose(self.angles[i])


def _stance(**kw) -> P.Pose:
    pose = P.named_pose("scan_stance")
    pose.update({k: tuple(float(x) for x in v) for k, v in kw.items()})
    return pose


def _walk_keys() -> tuple[list[Keyframe], bool]:
    cycle, speed = 1.1, 1.25
    def phase(ph: float) -> P.Pose:
        # sagittal gait angles (deg) as smooth functions of the gait phase (0..1, left heel strike at 0)
        s = 2 * np.pi * ph
        hip_l = 10 + 22 * np.cos(s)
        hip_r = 10 + 22 * np.cos(s + np.pi)
        knee_l = 5 + 30 * max(0.0, np.sin(s - 1.2 * np.pi / 2)) ** 2 + 5 * (1 + np.cos(s)) / 2
        knee_r = 5 + 30 * max(0.0, np.sin(s + np.pi - 1.2 * np.pi / 2)) ** 2 + 5 * (1 + np.cos(s + np.pi)) / 2
        ank_l = 5 * np.sin(s)
        ank_r = 5 * np.sin(s + np.pi)
        sh_l = -18 * np.cos(s)
        sh_r = -18 * np.cos(s + np.pi)
        return _stance(hip_l=(hip_l, 3, 0), hip_r=(hip_r, 3, 0), knee_l=(knee_l, 0, 0), knee_r=(knee_r, 0, 0),
                       ankle_l=(ank_l, 0, 0), ankle_r=(ank_r, 0, 0), shoulder_l=(sh_l, 6, 0), shoulder_r=(sh_r, 6, 0),
                       elbow_l=(10 + 8 * (1 - np.cos(s)) / 2, 0, 0), elbow_r=(10 + 8 * (1 + np.cos(s)) / 2, 0, 0),
                       spine_upper=(3, 0, 6 * np.cos(s)), spine_lower=(2, 0, -4 * np.cos(s)))
    keys = []
    n = 8
    for c in range(2):
        for k in range(n):
            t = (c + k / n) * cycle
            keys.append(Keyframe(t, phase(k / n), 0.0, (0.0, -speed * t)))
    keys.append(Keyframe(2 * cycle, phase(0.0), 0.0, (0.0, -speed * 2 * cycle)))
    return keys, False


def _arm_swing_keys() -> tuple[list[Keyframe], bool]:
    keys = [Keyframe(0.0, _stance())]
    t = 0.0
    for k in range(3):
        t += 0.5
        keys.append(Keyframe(t, _stance(shoulder_l=(60, 5, 0), shoulder_r=(-30, 5, 0), elbow_l=(20, 0, 0))))
        t += 0.5
        keys.append(Keyframe(t, _stance(shoulder_l=(-30, 5, 0), shoulder_r=(60, 5, 0), elbow_r=(20, 0, 0))))
    t += 0.6
    keys.append(Keyframe(t, _stance(shoulder_l=(0, 110, 0), shoulder_r=(0, 110, 0))))
    t += 0.6
    keys.append(Keyframe(t, _stance(shoulder_l=(0, 20, 0), shoulder_r=(0, 20, 0))))
    t += 0.6
    keys.append(Keyframe(t, _stance(shoulder_l=(0, 120, 0), shoulder_r=(0, 120, 0), elbow_l=(40, 0, 0),
                                    elbow_r=(40, 0, 0))))
    t += 0.6
    keys.append(Keyframe(t, _stance()))
    return keys, False


def _squat_keys() -> tuple[list[Keyframe], bool]:
    down = _stance(hip_l=(95, 18, 12), hip_r=(95, 18, 12), knee_l=(120, 0, 0), knee_r=(120, 0, 0),
                   ankle_l=(25, 0, 0), ankle_r=(25, 0, 0), shoulder_l=(80, 0, 0), shoulder_r=(80, 0, 0),
                   spine_lower=(25, 0, 0))
    half = _stance(hip_l=(45, 10, 6), hip_r=(45, 10, 6), knee_l=(60, 0, 0), knee_r=(60, 0, 0),
                   ankle_l=(12, 0, 0), ankle_r=(12, 0, 0), shoulder_l=(45, 0, 0), shoulder_r=(45, 0, 0),
                   spine_lower=(12, 0, 0))
    return [Keyframe(0.0, _stance()), Keyframe(0.8, half), Keyframe(1.6, down), Keyframe(2.2, down),
            Keyframe(3.0, half), Keyframe(3.6, _stance())], False


def _turn_keys() -> tuple[list[Keyframe], bool]:
    keys = [Keyframe(0.0, _stance(), 0.0)]
    step_l = _stance(hip_l=(30, 8, 0), knee_l=(45, 0, 0), spine_upper=(0, 0, 10), neck=(0, 0, 15))
    step_r = _stance(hip_r=(30, 8, 0), knee_r=(45, 0, 0), spine_upper=(0, 0, 10), neck=(0, 0, 15))
    for k in range(4):
        keys.append(Keyframe(0.4 + 0.7 * k, step_l if k % 2 == 0 else step_r, 30.0 * k + 15.0))
        keys.append(Keyframe(0.75 + 0.7 * k, _stance(neck=(0, 0, 10)), 30.0 * (k + 1)))
    keys.append(Keyframe(3.4, _stance(), 120.0))
    return keys, False


MOTIONS = {"walk": _walk_keys, "arm_swings": _arm_swing_keys, "squat": _squat_keys, "turn": _turn_keys}


def _catmull_rom(times: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Clamped Catmull-Rom interpolation of values (K, ...) at keyframe times (K,) for t (F,)."""
    K = len(times)
    idx = np.clip(np.searchsorted(times, t, side="right") - 1, 0, K - 2)
    t0, t1 = times[idx], times[idx + 1]
    u = ((t - t0) / np.maximum(t1 - t0, 1e-12)).reshape((-1,) + (1,) * (values.ndim - 1))
    p0 = values[np.maximum(idx - 1, 0)]
    p1, p2 = values[idx], values[idx + 1]
    p3 = values[np.minimum(idx + 2, K - 1)]
    return 0.5 * ((2 * p1) + (-p0 + p2) * u + (2 * p0 - 5 * p1 + 4 * p2 - p3) * u**2 + (-p0 + 3 * p1 - 3 * p2 + p3) * u**3)


#: the highest capture rate (frames per second); optical mocap systems record at 60-480
MAX_FPS = 1000.0


def make_motion(name: str, fps: float = 30.0) -> Motion:
    """Sample a library motion at ``fps`` (1 to :data:`MAX_FPS`). Angles stay within the joint limits."""
    if name not in MOTIONS:
        raise InputError(f"unknown motion {name!r}; allowed: {', '.join(MOTIONS)}")
    if isinstance(fps, bool) or not isinstance(fps, (int, float, np.integer, np.floating)) \
            or not (np.isfinite(fps) and 1 <= fps <= MAX_FPS):
        raise InputError(f"fps: expected a number from 1 to {MAX_FPS:g} frames per second, got {fps!r}")
    keys, _ = MOTIONS[name]()
    times = np.array([k.time for k in keys])
    angles = np.stack([P.pose_to_array(P.validate_pose(k.pose, where=f"motion {name}")) for k in keys])
    heading = np.array([k.heading_deg for k in keys])
    offset = np.array([k.offset for k in keys], dtype=np.float64)
    t = np.arange(0.0, times[-1] + 1e-9, 1.0 / fps)
    a = P.clip_to_limits(_catmull_rom(times, angles, t))
    return Motion(name, float(fps), a, _catmull_rom(times, heading, t), _catmull_rom(times, offset, t))
