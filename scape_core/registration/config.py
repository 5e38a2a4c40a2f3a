"""Settings of the non-rigid registration (:class:`RegistrationConfig`) and its result (:class:`RegistrationResult`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scape_core.errors import InputError

REST_SHAPES = ("template", "init", "level")


@dataclass(frozen=True)
class RegistrationConfig:
    """Knobs of :func:`register`. Lengths in metres; one entry per level in the tuples.

    stiffness        ARAP weight per level (coarse -> fine), relative to a data weight of 1
    marker_weight    marker weight per level (multiplies each marker's confidence: 1 for a hand
                     click, ``cc_weight`` x the CC confidence for a Correlated Correspondence
                     marker). Constant 30 by default: the clicks hold through the fine levels (with
                     a schedule fading to 0.1 the fit ended 15 mm from exact elbow clicks on
                     average, up to 39; docs/registration.md, "Twenty-first session")
    cc_weight        :func:`register_scan` only: the CC markers' confidences are scaled by this
    max_distance     data pairs further than this are rejected, per level
    iterations       ICP iterations per level (early exit when the largest vertex move < tol)
    marker_only_iterations  ARAP iterations driven by markers alone before any data is used
    inner            ARAP local/global iterations per ICP iteration (one factorisation)
    normal_angle_deg reject pairs whose normals differ by more than this
    tangential_factor  reject pairs whose tangential offset exceeds this x the scan spacing
                     (the nearest scan point is beside, not under, the vertex: a hole)
    robust_scale     Geman-McClure scale (m) on the normal distance
    point_to_point   blend of point-to-point into the point-to-plane target (0 = pure plane)
    tol              convergence: largest vertex move (m) within a level
    fail_residual    the run fails (converged=False) when the median data residual exceeds this (m)
    fail_coverage    ... or when fewer than this fraction of vertices have data at the end
    fail_distortion  ... or when the fit's distortion (:func:`registration_distortion`: area-weighted
                     mean of (s1 - 1)^2 + (s2 - 1)^2 over the triangles' principal stretches against
                     the template at the fit's size) exceeds this. The surface can fit while a limb
                     is misplaced (a squat registered 85 mm from the truth with a 0.4 mm residual);
                     such fits stretch the template far more than good fits do. 0.07 separates them
                     on the benchmark's 24 noise-free scans since the joints are softened further
                     (twenty-sixth session): registrations within 10 mm of the truth come to
                     0.005-0.064 (twenty-seventh session's passes), the squat (40 mm) and
                     random_013 (19 mm) to 0.103 and 0.105; random_006 (13.3 mm, 0.057) passes.
                     A symptom test tied to this regulariser: real skin stretches too (the anny
                     ground truth beyond 0.07 in some extreme poses, 0.185 with the arms raised
                     straight), and a fit that reproduced such stretch would be flagged
                     (docs/registration.md, "Flagging a misregistration", "Softer joints")
    allow_scale      the initial marker alignment may scale the template
    mls_init         start from a geodesic moving-least-squares rigid deformation by the markers
    rest_shape       the ARAP rest shape: "template" (the scaled template), "init" (the marker-driven
                     start, held through all levels) or "level" (the start of each level: each level
                     regularises only the change it makes)
    coarse_marker_fade  per-level factor on the coarse (CC) markers' weights
    coarse_marker_tau   per-level Geman-McClure scale (m) on the coarse markers' residuals (0 = off)
    mls_smoothing    MLS weights are 1 / (geodesic + this)^3 (m)
    mls_coarse       the MLS start uses the coarse (CC) markers too (else the hand markers only)
    mls_hand_weight  weight of the (fine) hand markers relative to the coarse ones in the MLS start
    voxel            the scan is averaged on this voxel grid first (0 = off): less noise, faster search
    remove_outliers  drop isolated scan points first
    stiff_passes     :func:`register_scan` only: after the first pass, this many stiff passes from
                     the fit, hand markers only (CC markers off): one level at ``stiff_stiffness``
                     (clicks at the first level's ``marker_weight``) with data pairs within
                     ``stiff_max_distance``, ``stiff_iterations`` ICP
                     iterations, Anderson-accelerated (``refine_anderson``). Each starts from the
                     last fit, so its joints are softened afresh (``joint_softening_deg``); what
                     they fix is whole limbs placed or twisted wrong, which the plain stiff ICP
                     moves only slowly (docs/registration.md, "Accelerated stiff passes"). All
                     but the last ``fine_stiff_passes`` run on the template's decimated proxy
                     (``coarse_vertices``): 16 passes, 14 of them on the proxy, for about the
                     cost of 7 on the full template
    coarse_vertices  the stiff passes run on the template decimated to about this many vertices
                     (:mod:`scape_core.proxy`), their stiffness ``stiff_stiffness`` times the
                     proxy's share of the template's vertices (the data term sums over vertices,
                     the ARAP term does not grow with resolution); the fit is carried back to the
                     full template after them. 0, or a template with fewer than twice as many
                     vertices: on the full template (docs/registration.md, "Stiff passes on a
                     proxy")
    fine_stiff_passes  with a proxy, the last this many of the stiff passes run on the full
                     template (the proxy's fit is coarse where the surface curves most)
    refine_passes    :func:`register_scan` only: then run the whole schedule this many more
                     times from the fit, hand markers only, Anderson-accelerated; 1 by default
                     (about 1 s each)
    anderson         Anderson acceleration depth of the ICP iterations of a :func:`register` call
                     (0 = plain iterations; the history restarts at every level)
    refine_anderson  the depth :func:`register_scan` uses in its stiff and refining passes
    joint_softening_deg  in a pass started from a fit (``initial_vertices``: the refining passes),
                     each ARAP edge's weight is divided by 1 + (theta / this)^2, theta the angle
                     between the fit's local rotations (against the template) at the edge's two
                     ends: where the fit bends (the joints) the skin may stretch and shear as the
                     truth's does, the limbs between stay stiff; not when the start's own
                     distortion exceeds ``fail_distortion`` (0 = off; docs/registration.md,
                     "Joint-softened refining passes"). 1.5 deg with the floor 0.02 since the
                     twenty-sixth session (3 deg and 0.1 before): the truth stretches its skin
                     up to 3.7x at the shoulders (95th percentile, arms raised), and a fit that
                     may do the same holds 4.1 mm from the truth against 5.2 ("Softer joints")
    joint_softening_floor  ... but never below this fraction of the edge's weight
    rotation_smoothing  the ARAP local step fits each vertex's rotation to its edge covariance
                     averaged over this many random-walk steps on the mesh (about sqrt(steps)
                     rings): limb-sized rigidity, and rotations that travel further per
                     iteration (0 = the classic one-ring ARAP)
    """

    stiffness: tuple[float, ...] = (10.0, 3.0, 1.0, 0.3, 0.1)
    marker_weight: tuple[float, ...] = (30.0, 30.0, 30.0, 30.0, 30.0)
    cc_weight: float = 0.3
    max_distance: tuple[float, ...] = (0.08, 0.04, 0.02, 0.015, 0.01)
    iterations: int = 4
    marker_only_iterations: int = 8
    inner: int = 1
    normal_angle_deg: float = 60.0
    tangential_factor: float = 3.0
    robust_scale: float = 0.01
    point_to_point: float = 0.1
    tol: float = 2e-4
    fail_residual: float = 0.005
    fail_coverage: float = 0.3
    fail_distortion: float = 0.07
    allow_scale: bool = True
    remove_outliers: bool = True
    mls_init: bool = True
    rest_shape: str = "template"
    coarse_marker_fade: tuple[float, ...] = (1.0, 0.5, 0.2, 0.05, 0.0)
    coarse_marker_tau: tuple[float, ...] = (0.0, 0.03, 0.02, 0.015, 0.01)
    mls_smoothing: float = 0.02
    mls_coarse: bool = True
    mls_hand_weight: float = 1.0
    voxel: float = 0.003
    refine_passes: int = 1
    rotation_smoothing: int = 8
    joint_softening_deg: float = 1.5
    joint_softening_floor: float = 0.02
    anderson: int = 0
    stiff_passes: int = 16
    coarse_vertices: int = 3000
    fine_stiff_passes: int = 2
    stiff_stiffness: float = 10.0
    stiff_max_distance: float = 0.04
    stiff_iterations: int = 12
    refine_anderson: int = 5

    def __post_init__(self):
        L = len(self.stiffness)
        if L == 0 or len(self.marker_weight) != L or len(self.max_distance) != L:
            raise InputError("registration config: stiffness, marker_weight and max_distance need one entry per level")
        if min(self.stiffness) <= 0 or min(self.max_distance) <= 0 or min(self.marker_weight) < 0:
            raise InputError("registration config: stiffness and max_distance must be > 0, marker_weight >= 0")
        if not self.cc_weight >= 0:
            raise InputError(f"registration config: cc_weight {self.cc_weight}, expected >= 0")
        if not self.fail_distortion > 0:
            raise InputError(f"registration config: fail_distortion {self.fail_distortion}, expected > 0 "
                             "(a large value switches the test off)")
        if self.refine_passes < 0:
            raise InputError(f"registration config: refine_passes {self.refine_passes}, expected >= 0")
        if self.stiff_passes < 0 or self.fine_stiff_passes < 0:
            raise InputError(f"registration config: stiff_passes {self.stiff_passes} / fine_stiff_passes "
                             f"{self.fine_stiff_passes}, expected >= 0")
        if self.coarse_vertices != 0 and self.coarse_vertices < 100:
            raise InputError(f"registration config: coarse_vertices {self.coarse_vertices}, expected 0 (off) or >= 100")
        if not (self.stiff_stiffness > 0 and self.stiff_max_distance > 0):
            raise InputError(f"registration config: stiff_stiffness {self.stiff_stiffness} and stiff_max_distance "
                             f"{self.stiff_max_distance}, expected > 0")
        if self.stiff_iterations < 1:
            raise InputError(f"registration config: stiff_iterations {self.stiff_iterations}, expected >= 1")
        if self.anderson < 0 or self.refine_anderson < 0:
            raise InputError(f"registration config: anderson {self.anderson} / refine_anderson {self.refine_anderson}, "
                             "expected >= 0 (0 = off)")
        if not self.joint_softening_deg >= 0:
            raise InputError(f"registration config: joint_softening_deg {self.joint_softening_deg}, expected >= 0 (0 = off)")
        if not 0 < self.joint_softening_floor <= 1:
            raise InputError(f"registration config: joint_softening_floor {self.joint_softening_floor}, expected in (0, 1]")
        if self.rotation_smoothing < 0:
            raise InputError(f"registration config: rotation_smoothing {self.rotation_smoothing}, expected >= 0")
        if self.iterations < 1 or self.inner < 1:
            raise InputError("registration config: iterations and inner must be >= 1")
        if self.rest_shape not in REST_SHAPES:
            raise InputError(f"registration config: rest_shape {self.rest_shape!r}, expected one of {', '.join(REST_SHAPES)}")


@dataclass(frozen=True)
class RegistrationResult:
    """Output of :func:`register`.

    vertices (n, 3) the deformed template (the template's topology); converged; message;
    residual_median / residual_p95 (m): |normal distance| of the accepted data pairs at the end;
    coverage: fraction of vertices with an accepted data pair at the end; marker_rms (m);
    distortion: :func:`registration_distortion` of the result (unitless; nan when not measured);
    stretched_area: the share of the template's area stretched beyond 1.5x;
    levels: per-level diagnostics; times (s); iterations (total ICP iterations).
    """

    vertices: np.ndarray
    converged: bool
    message: str
    iterations: int
    residual_median: float
    residual_p95: float
    coverage: float
    marker_rms: float
    levels: tuple[dict, ...] = ()
    times: dict = field(default_factory=dict)
    solver: str = ""
    distortion: float = float("nan")
    stretched_area: float = float("nan")

    def diagnostics(self) -> dict:
        """JSON-able summary (no arrays)."""
        return {
            "converged": self.converged, "message": self.message, "iterations": self.iterations,
            "residual_median_m": self.residual_median, "residual_p95_m": self.residual_p95,
            "coverage": self.coverage, "marker_rms_m": self.marker_rms, "distortion": self.distortion,
            "stretched_area": self.stretched_area, "levels": list(self.levels),
            "times_s": dict(self.times), "solver": self.solver, "n_vertices": int(len(self.vertices)),
        }
