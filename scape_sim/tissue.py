"""Pose-dependent soft-tissue model: muscle bulges and joint-crease compression.

Dual-quaternion skinning alone deforms every limb as a rigid tube. Real bodies do not:
the biceps bulges when the elbow flexes, the skin folds in at a flexed joint's crease.
This module adds such effects as *pose-corrective offsets* applied to the rest-pose
surface before skinning (as SMPL's pose blend shapes are):

    x_v' = x_v + A * sum_e  s_e(theta) * w_e(v) * h_e * n_v

- ``A`` is the single amplitude parameter (``tissue``; 0 gives plain DQS, 1 the default),
- ``n_v`` the rest-pose vertex normal (outward),
- ``h_e`` the effect's peak offset in metres (positive bulges out, negative pulls in),
- ``s_e(theta)`` in [0, 1] the effect's activation, a smoothstep of one joint angle
  (e.g. elbow flexion from 0 to 120 degrees),
- ``w_e(v)`` in [0, 1] a smooth region weight: the vertex's skinning weight on the effect's
  bones, times a Gaussian along the limb segment (shoulder to elbow, elbow to wrist, hip to
  knee, knee to ankle, lumbar to thoracic spine; centre and width as fractions of the
  segment's length), times a smooth selector of the side of the limb the normal faces (front, back,
  up, ...). Weights are computed once per subject from its rest shape, so the effects
  scale with the body.

The effects (each on both sides of the body):

==================  ==================  =====================  ========  ===================
effect              bones               driven by              peak      side
==================  ==================  =====================  ========  ===================
biceps bulge        upperarm01/02       elbow flex 0..120      +12 mm    front of upper arm
triceps flatten     upperarm01/02       elbow flex 0..120      -4 mm     back of upper arm
forearm bulge       lowerarm01          elbow flex 0..120      +5 mm     front, near elbow
elbow crease        upperarm02/lower01  elbow flex 20..120     -10 mm    front, at the elbow
deltoid bulge       upperarm01          shoulder abduct 0..120 +9 mm     top of the shoulder
hamstring bulge     upperleg01/02       knee flex 0..130       +9 mm     back of thigh
quadriceps stretch  upperleg01/02       knee flex 0..130       -5 mm     front of thigh
calf bulge          lowerleg01          knee flex 20..130      +6 mm     back of calf
knee crease         upperleg02/lower01  knee flex 30..140      -12 mm    back, at the knee
buttock stretch     upperleg01/pelvis   hip flex 0..110        -8 mm     back (buttock)
hip crease          upperleg01/pelvis   hip flex 30..120       -12 mm    front, at the groin
belly fold          spine04/05          spine_lower flex 0..50 -10 mm    front of abdomen
==================  ==================  =====================  ========  ===================
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scape_sim.poses import JOINTS_BY_NAME

# World directions in the rest pose (subject faces -y, left is +x, z up).
FRONT = np.array([0.0, -1.0, 0.0])
BACK = -FRONT
UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class TissueEffect:
    """One soft-tissue effect (see the module docstring for the model)."""

    name: str
    bones: tuple[str, ...]          # skinning-weight support (without the side suffix)
    axis_bone: str                  # bone whose segment (head -> segment end) the Gaussian runs along
    centre: float                   # Gaussian centre along the segment, fraction of its length
    width: float                    # Gaussian sigma, fraction of the segment's length
    joint: str                      # driving joint (without _l/_r)
    dof: int                        # 0 flex, 1 abduct, 2 rotate
    start: float                    # activation 0 at this angle (deg)
    end: float                      # activation 1 at this angle (deg)
    height: float                   # peak offset along the normal (m)
    side: tuple[float, float, float]  # direction the normal should face (unit), or (0,0,0) for all
    bilateral: bool = True


EFFECTS: tuple[TissueEffect, ...] = (
    TissueEffect("biceps_bulge", ("upperarm01", "upperarm02"), "upperarm01", 0.55, 0.22,
                 "elbow", 0, 0.0, 120.0, 0.012, tuple(FRONT)),
    TissueEffect("triceps_flatten", ("upperarm01", "upperarm02"), "upperarm01", 0.55, 0.25,
                 "elbow", 0, 0.0, 120.0, -0.004, tuple(BACK)),
    TissueEffect("forearm_bulge", ("lowerarm01",), "lowerarm01", 0.2, 0.18,
                 "elbow", 0, 0.0, 120.0, 0.005, tuple(FRONT)),
    TissueEffect("elbow_crease", ("upperarm02", "lowerarm01"), "lowerarm01", 0.0, 0.09,
                 "elbow", 0, 20.0, 120.0, -0.010, tuple(FRONT)),
    TissueEffect("deltoid_bulge", ("upperarm01", "shoulder01"), "upperarm01", 0.08, 0.18,
                 "shoulder", 1, 0.0, 120.0, 0.009, tuple(UP)),
    TissueEffect("hamstring_bulge", ("upperleg01", "upperleg02"), "upperleg01", 0.55, 0.25,
                 "knee", 0, 0.0, 130.0, 0.009, tuple(BACK)),
    TissueEffect("quadriceps_stretch", ("upperleg01", "upperleg02"), "upperleg01", 0.5, 0.3,
                 "knee", 0, 0.0, 130.0, -0.005, tuple(FRONT)),
    TissueEffect("calf_bulge", ("lowerleg01", "lowerleg02"), "lowerleg01", 0.25, 0.18,
                 "knee", 0, 20.0, 130.0, 0.006, tuple(BACK)),
    TissueEffect("knee_crease", ("upperleg02", "lowerleg01"), "lowerleg01", 0.0, 0.07,
                 "knee", 0, 30.0, 140.0, -0.012, tuple(BACK)),
    TissueEffect("buttock_stretch", ("upperleg01", "pelvis"), "upperleg01", -0.05, 0.18,
                 "hip", 0, 0.0, 110.0, -0.008, tuple(BACK)),
    TissueEffect("hip_crease", ("upperleg01", "pelvis"), "upperleg01", 0.02, 0.1,
                 "hip", 0, 30.0, 120.0, -0.012, tuple(FRONT)),
    TissueEffect("belly_fold", ("spine04", "spine05"), "spine04", 0.5, 0.5,
                 "spine_lower", 0, 0.0, 50.0, -0.010, tuple(FRONT), bilateral=False),
)


def smoothstep(x: np.ndarray, a: float, b: float) -> np.ndarray:
    """0 below a, 1 above b, cubic Hermite in between."""
    t = np.clip((np.asarray(x, dtype=np.float64) - a) / (b - a), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


@dataclass(frozen=True)
class TissueRig:
    """Per-subject precomputed region weights: ``weights`` (n_effects_sided, n_vertices).

    ``drivers[i] = (joint name with side, dof, start, end, height)`` for row i.
    """

    weights: np.ndarray
    drivers: tuple[tuple[str, int, float, float, float], ...]
    names: tuple[str, ...]


def build_tissue_rig(
    rest_vertices: np.ndarray,
    rest_normals: np.ndarray,
    bone_weights_dense: np.ndarray,
    bone_heads: np.ndarray,
    bone_tails: np.ndarray,
    bone_labels: list[str],
) -> TissueRig:
    """Region weights of every effect on one subject's rest shape.

    rest_vertices, rest_normals: (n, 3); bone_weights_dense: (n, J) skinning weights;
    bone_heads, bone_tails: (J, 3) rest-pose bone ends (m); bone_labels: J names.
    """
    index = {b: i for i, b in enumerate(bone_labels)}
    rows, drivers, names = [], [], []
    for eff in EFFECTS:
        for side in (("L", "l"), ("R", "r")) if eff.bilateral else ((None, None),):
            def bone(b: str) -> int:
                if side[0] is None or b.startswith("spine"):
                    return index[b]
                return index[f"{b}.{side[0]}"]

            support = bone_weights_dense[:, [bone(b) for b in eff.bones]].sum(axis=1)
            ab = bone(eff.axis_bone)
            h, t = bone_heads[ab], bone_tails[ab]
            length = float(np.linalg.norm(t - h)) + 1e-12
            axis = (t - h) / length
            along = (rest_vertices - h) @ axis / length
            gauss = np.exp(-0.5 * ((along - eff.centre) / eff.width) ** 2)
            sdir = np.asarray(eff.side, dtype=np.float64)
            if np.any(sdir):
                # remove the component along the bone axis so "front" means front of the limb
                sdir = sdir - (sdir @ axis) * axis
                sdir /= np.linalg.norm(sdir) + 1e-12
                facing = smoothstep(rest_normals @ sdir, 0.0, 0.7)
            else:
                facing = np.ones(len(rest_vertices))
            rows.append(np.clip(support, 0.0, 1.0) * gauss * facing)
            joint = eff.joint if side[1] is None else f"{eff.joint}_{side[1]}"
            assert joint in JOINTS_BY_NAME, joint
            drivers.append((joint, eff.dof, eff.start, eff.end, eff.height))
            names.append(eff.name if side[1] is None else f"{eff.name}_{side[1]}")
    return TissueRig(np.stack(rows), tuple(drivers), tuple(names))


def tissue_offsets(rig: TissueRig, rest_normals: np.ndarray, pose: dict, amplitude: float) -> np.ndarray:
    """(n, 3) rest-space offsets (m) for ``pose`` (joint -> degrees), scaled by ``amplitude``."""
    if amplitude == 0.0:
        return np.zeros_like(rest_normals)
    act = np.empty(len(rig.drivers))
    for i, (joint, dof, a, b, height) in enumerate(rig.drivers):
        angle = pose.get(joint, (0.0, 0.0, 0.0))[dof]
        act[i] = smoothstep(angle, a, b) * height
    magnitude = act @ rig.weights  # (n,)
    return amplitude * magnitude[:, None] * rest_normals
