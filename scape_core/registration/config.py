"""Settings of the registration and their validation: :class:`RegistrationConfig` (the non-rigid
registration and the passes of :func:`scape_core.registration.register_scan`), :class:`CCConfig`
(Correlated Correspondence), each a frozen dataclass of frozen groups of related knobs; and the
registration's result (:class:`RegistrationResult`).

A TOML file mirrors the nesting: ``[registration.levels]``, ``[registration.arap]``, ...,
``[cc.sampling]``, ... Every invalid value raises :class:`InputError` naming the group and field.
Lengths are metres, angles degrees.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scape_core.errors import InputError
from scape_core.results import fit_status
from scape_core.settings_groups import GroupedSettings

REST_SHAPES = ("template", "init", "level")


def require(ok: bool, where: str, value: Any, expected: str) -> None:
    """Raise :class:`InputError` "``where`` ``value``, expected ``expected``" unless ``ok``."""
    if not ok:
        shown = repr(value) if isinstance(value, str) else value
        raise InputError(f"{where} {shown}, expected {expected}")


def _all(values: tuple, test) -> bool:
    return all(test(v) for v in values)


@dataclass(frozen=True)
class LevelSchedule:
    """The coarse-to-fine levels of one :func:`register` call and the ICP iterations of each.

    One entry per level, coarse -> fine, in ``stiffness``, ``marker_weight`` and ``max_distance``;
    ``coarse_marker_fade`` and ``coarse_marker_tau`` are read at min(level, their length - 1).

    stiffness              (unitless, > 0) ARAP weight per level, relative to a data weight of 1
    marker_weight          (unitless, >= 0) marker weight per level; it multiplies each marker's
                           confidence (1 for a hand click, ``passes.cc_weight`` x the CC confidence
                           for a Correlated Correspondence marker). Constant by default: the clicks
                           hold through the fine levels (docs/registration.md)
    max_distance           (m, > 0) data pairs further than this are rejected, per level
    coarse_marker_fade     (unitless, >= 0) per-level factor on the coarse (CC) markers' weights
    coarse_marker_tau      (m, >= 0) per-level Geman-McClure scale on the coarse markers'
                           residuals: coarse markers far from the fit lose weight (0 = off)
    iterations             (count, >= 1) ICP iterations per level (early exit when the largest
                           vertex move < ``tol``)
    inner                  (count, >= 1) ARAP local/global iterations per ICP iteration (one
                           factorisation)
    tol                    (m, >= 0) convergence: the largest vertex move within a level
    anderson               (depth, >= 0) Anderson acceleration of the ICP iterations (0 = plain
                           iterations; the history restarts at every level)
    marker_only_iterations (count, >= 0) ARAP iterations driven by the markers alone, before any
                           data is used (not in a pass started from a fit)
    """

    stiffness: tuple[float, ...] = (10.0, 3.0, 1.0, 0.3, 0.1)
    marker_weight: tuple[float, ...] = (30.0, 30.0, 30.0, 30.0, 30.0)
    max_distance: tuple[float, ...] = (0.08, 0.04, 0.02, 0.015, 0.01)
    coarse_marker_fade: tuple[float, ...] = (1.0, 0.5, 0.2, 0.05, 0.0)
    coarse_marker_tau: tuple[float, ...] = (0.0, 0.03, 0.02, 0.015, 0.01)
    iterations: int = 4
    inner: int = 1
    tol: float = 2e-4
    anderson: int = 0
    marker_only_iterations: int = 8

    def __post_init__(self):
        w = "registration config: levels."
        n = len(self.stiffness)
        if n == 0 or len(self.marker_weight) != n or len(self.max_distance) != n:
            raise InputError(f"registration config: levels.stiffness, levels.marker_weight and levels.max_distance "
                             f"need one entry per level (got {n}, {len(self.marker_weight)}, {len(self.max_distance)})")
        require(_all(self.stiffness, lambda v: v > 0), w + "stiffness", self.stiffness, "every entry > 0")
        require(_all(self.max_distance, lambda v: v > 0), w + "max_distance", self.max_distance, "every entry > 0")
        require(_all(self.marker_weight, lambda v: v >= 0), w + "marker_weight", self.marker_weight,
                "every entry >= 0")
        for name in ("coarse_marker_fade", "coarse_marker_tau"):
            v = getattr(self, name)
            require(len(v) > 0 and _all(v, lambda x: x >= 0), w + name, v, "at least one entry, every entry >= 0")
        require(self.iterations >= 1, w + "iterations", self.iterations, ">= 1")
        require(self.inner >= 1, w + "inner", self.inner, ">= 1")
        require(self.tol >= 0, w + "tol", self.tol, ">= 0")
        require(self.anderson >= 0, w + "anderson", self.anderson, ">= 0 (0 = off)")
        require(self.marker_only_iterations >= 0, w + "marker_only_iterations", self.marker_only_iterations, ">= 0")

    @property
    def n_levels(self) -> int:
        return len(self.stiffness)


@dataclass(frozen=True)
class DataTerm:
    """Which closest-point pairs the data term keeps, and how it weighs them.

    normal_angle_deg  (deg, in (0, 180]) reject pairs whose normals differ by more than this
    tangential_factor (unitless, >= 0) reject pairs whose tangential offset exceeds this x the scan
                      spacing (at least 3 mm): the nearest scan point is beside, not under, the
                      vertex (a hole)
    robust_scale      (m, > 0) Geman-McClure scale on the normal distance
    point_to_point    (unitless, in [0, 1]) blend of point-to-point into the point-to-plane target
                      (0 = pure plane)
    """

    normal_angle_deg: float = 60.0
    tangential_factor: float = 3.0
    robust_scale: float = 0.01
    point_to_point: float = 0.1

    def __post_init__(self):
        w = "registration config: data."
        require(0 < self.normal_angle_deg <= 180, w + "normal_angle_deg", self.normal_angle_deg, "in (0, 180]")
        require(self.tangential_factor >= 0, w + "tangential_factor", self.tangential_factor, ">= 0")
        require(self.robust_scale > 0, w + "robust_scale", self.robust_scale, "> 0")
        require(0 <= self.point_to_point <= 1, w + "point_to_point", self.point_to_point, "in [0, 1]")


@dataclass(frozen=True)
class ScanPreparation:
    """What is done to the scan once, before any pass (:func:`prepare_scan`).

    voxel           (m, >= 0) the scan is averaged on this voxel grid first (0 = off): less noise,
                    faster search
    remove_outliers (bool) drop isolated scan points first
    """

    voxel: float = 0.003
    remove_outliers: bool = True

    def __post_init__(self):
        require(self.voxel >= 0, "registration config: scan.voxel", self.voxel, ">= 0 (0 = off)")


@dataclass(frozen=True)
class InitialAlignment:
    """The start of a pass that is not started from a fit: a similarity by the markers, then a
    geodesic moving-least-squares rigid deformation by them.

    allow_scale     (bool) the marker alignment may scale the template (a pass started from a fit
                    scales the rest shape by the fit's surface-area ratio instead)
    mls_init        (bool) start from the geodesic MLS rigid deformation (with >= 4 markers)
    mls_smoothing   (m, > 0) MLS weights are 1 / (geodesic + this)^3
    mls_coarse      (bool) the MLS start uses the coarse (CC) markers too (else the hand markers only)
    mls_hand_weight (unitless, >= 0) weight of the (fine) hand markers relative to the coarse ones
                    in the MLS start
    """

    allow_scale: bool = True
    mls_init: bool = True
    mls_smoothing: float = 0.02
    mls_coarse: bool = True
    mls_hand_weight: float = 1.0

    def __post_init__(self):
        w = "registration config: start."
        require(self.mls_smoothing > 0, w + "mls_smoothing", self.mls_smoothing, "> 0")
        require(self.mls_hand_weight >= 0, w + "mls_hand_weight", self.mls_hand_weight, ">= 0")


@dataclass(frozen=True)
class ArapPrior:
    """The as-rigid-as-possible regulariser.

    rest_shape            "template" (the scaled template), "init" (the marker-driven start, held
                          through all levels) or "level" (the start of each level: each level
                          regularises only the change it makes)
    rotation_smoothing    (steps, >= 0) the local step fits each vertex's rotation to its edge
                          covariance averaged over this many random-walk steps on the mesh (about
                          sqrt(steps) rings): limb-sized rigidity (0 = the classic one-ring ARAP)
    joint_softening_deg   (deg, >= 0) in a pass started from a fit (``initial_vertices``), each edge's
                          weight is divided by 1 + (theta / this)^2, theta the angle between the
                          fit's local rotations (against the template) at the edge's two ends: where
                          the fit bends (the joints) the skin may stretch and shear, the limbs between
                          stay stiff; not when the start's own distortion exceeds
                          ``checks.fail_distortion`` (0 = off; docs/registration.md, "Joint-softened
                          refining passes")
    joint_softening_floor (fraction, in (0, 1]) ... but never below this fraction of the edge's weight
    """

    rest_shape: str = "template"
    rotation_smoothing: int = 8
    joint_softening_deg: float = 1.5
    joint_softening_floor: float = 0.02

    def __post_init__(self):
        w = "registration config: arap."
        require(self.rest_shape in REST_SHAPES, w + "rest_shape", self.rest_shape, "one of " + ", ".join(REST_SHAPES))
        require(self.rotation_smoothing >= 0, w + "rotation_smoothing", self.rotation_smoothing, ">= 0")
        require(self.joint_softening_deg >= 0, w + "joint_softening_deg", self.joint_softening_deg, ">= 0 (0 = off)")
        require(0 < self.joint_softening_floor <= 1, w + "joint_softening_floor", self.joint_softening_floor,
                "in (0, 1]")


@dataclass(frozen=True)
class FitChecks:
    """When a fit is reported unconverged (``converged`` False, the reasons in ``message``).

    fail_residual   (m, > 0) the median data residual exceeds this
    fail_coverage   (fraction, in [0, 1]) ... or fewer than this fraction of vertices have data
    fail_distortion (unitless, > 0) ... or the fit's distortion (:func:`registration_distortion`:
                    area-weighted mean of (s1 - 1)^2 + (s2 - 1)^2 over the triangles' principal
                    stretches against the template at the fit's size) exceeds this: the surface can
                    fit while a limb is misplaced, and such fits stretch the template far more than
                    good fits do. A large value switches the test off (docs/registration.md,
                    "Flagging a misregistration")
    """

    fail_residual: float = 0.005
    fail_coverage: float = 0.3
    fail_distortion: float = 0.07

    def __post_init__(self):
        w = "registration config: checks."
        require(self.fail_residual > 0, w + "fail_residual", self.fail_residual, "> 0")
        require(0 <= self.fail_coverage <= 1, w + "fail_coverage", self.fail_coverage, "in [0, 1]")
        require(self.fail_distortion > 0, w + "fail_distortion", self.fail_distortion,
                "> 0 (a large value switches the test off)")


@dataclass(frozen=True)
class PassSchedule:
    """What :func:`register_scan` runs around the first :func:`register` pass.

    cc_weight          (unitless, >= 0) the CC markers' confidences are scaled by this in the first pass
    stiff_passes       (count, >= 0) after the first pass, this many stiff passes from the fit, hand
                       markers only (CC markers off): one level at ``stiff_stiffness`` (clicks at the
                       first level's ``levels.marker_weight``) with data pairs within
                       ``stiff_max_distance``, ``stiff_iterations`` ICP iterations, Anderson-accelerated
                       (``refine_anderson``). Each starts from the last fit, its joints softened afresh
                       (``arap.joint_softening_deg``); they place and turn whole limbs
                       (docs/registration.md, "Accelerated stiff passes")
    fine_stiff_passes  (count, >= 0) with a proxy, the last this many stiff passes run on the full
                       template (the proxy's fit is coarse where the surface curves most)
    coarse_vertices    (vertices, 0 or >= 100) the other stiff passes run on the template decimated to
                       about this many vertices (:mod:`scape_core.registration.proxy`), their stiffness
                       ``stiff_stiffness`` times the proxy's share of the template's vertices; the fit
                       is carried back to the full template after them. 0, or a template with fewer
                       than twice as many vertices: every pass on the full template
    stiff_stiffness    (unitless, > 0) the stiff passes' ARAP weight
    stiff_max_distance (m, > 0) the stiff passes' data-pair distance limit
    stiff_iterations   (count, >= 1) the stiff passes' ICP iterations
    refine_passes      (count, >= 0) then the whole level schedule this many more times from the fit,
                       hand markers only, Anderson-accelerated
    refine_anderson    (depth, >= 0) the Anderson depth of the stiff and refining passes (0 = off)
    """

    cc_weight: float = 0.3
    stiff_passes: int = 16
    fine_stiff_passes: int = 2
    coarse_vertices: int = 3000
    stiff_stiffness: float = 10.0
    stiff_max_distance: float = 0.04
    stiff_iterations: int = 12
    refine_passes: int = 1
    refine_anderson: int = 5

    def __post_init__(self):
        w = "registration config: passes."
        require(self.cc_weight >= 0, w + "cc_weight", self.cc_weight, ">= 0")
        require(self.stiff_passes >= 0, w + "stiff_passes", self.stiff_passes, ">= 0")
        require(self.fine_stiff_passes >= 0, w + "fine_stiff_passes", self.fine_stiff_passes, ">= 0")
        require(self.coarse_vertices == 0 or self.coarse_vertices >= 100, w + "coarse_vertices",
                self.coarse_vertices, "0 (off) or >= 100")
        require(self.stiff_stiffness > 0, w + "stiff_stiffness", self.stiff_stiffness, "> 0")
        require(self.stiff_max_distance > 0, w + "stiff_max_distance", self.stiff_max_distance, "> 0")
        require(self.stiff_iterations >= 1, w + "stiff_iterations", self.stiff_iterations, ">= 1")
        require(self.refine_passes >= 0, w + "refine_passes", self.refine_passes, ">= 0")
        require(self.refine_anderson >= 0, w + "refine_anderson", self.refine_anderson, ">= 0 (0 = off)")


@dataclass(frozen=True)
class RegistrationConfig(GroupedSettings):
    """Knobs of :func:`register` and :func:`register_scan`, in groups (see each group's doc).

    levels  the coarse-to-fine levels and their ICP iterations (:class:`LevelSchedule`)
    data    which closest-point pairs count and how (:class:`DataTerm`)
    scan    the scan's outlier test and voxel averaging (:class:`ScanPreparation`)
    start   the marker-driven start (:class:`InitialAlignment`)
    arap    the ARAP regulariser (:class:`ArapPrior`)
    checks  when a fit is reported unconverged (:class:`FitChecks`)
    passes  the CC weight, stiff and refining passes of :func:`register_scan` (:class:`PassSchedule`)
    """

    levels: LevelSchedule = field(default_factory=LevelSchedule)
    data: DataTerm = field(default_factory=DataTerm)
    scan: ScanPreparation = field(default_factory=ScanPreparation)
    start: InitialAlignment = field(default_factory=InitialAlignment)
    arap: ArapPrior = field(default_factory=ArapPrior)
    checks: FitChecks = field(default_factory=FitChecks)
    passes: PassSchedule = field(default_factory=PassSchedule)

    LABEL = "registration config"


@dataclass(frozen=True)
class CCSampling:
    """Which template nodes and scan candidates Correlated Correspondence works on.

    n_nodes         (count, >= 2) template vertices whose correspondences are inferred jointly,
                    spread by farthest-point sampling (140-200 in SCAPE)
    n_candidates    (count, >= 1) scan candidates (labels) per node
    voxel           (m, > 0) voxel size of the scan copy that provides candidates and geodesics
    knn             (count, >= 1) scan graph: neighbours per point (edges longer than 3 voxels dropped)
    neighbours      (count, >= 1) pairwise graph: nearest template nodes per node
    seed            (int) farthest-point sampling start
    remove_outliers (bool) drop isolated scan points first (off when the caller already did)
    """

    n_nodes: int = 200
    n_candidates: int = 12
    voxel: float = 0.015
    knn: int = 10
    neighbours: int = 8
    seed: int = 0
    remove_outliers: bool = True

    def __post_init__(self):
        w = "cc config: sampling."
        require(self.n_nodes >= 2, w + "n_nodes", self.n_nodes, ">= 2")
        require(self.n_candidates >= 1, w + "n_candidates", self.n_candidates, ">= 1")
        require(self.voxel > 0, w + "voxel", self.voxel, "> 0")
        require(self.knn >= 1, w + "knn", self.knn, ">= 1")
        require(self.neighbours >= 1, w + "neighbours", self.neighbours, ">= 1")


@dataclass(frozen=True)
class CCUnary:
    """The unary cost of a node taking a scan candidate.

    sigma_signature   (m, > 0) scale of the geodesic-signature residual (the node's geodesic distances
                      to the hand markers against the candidate's)
    signature_range   (m, > 0) hand markers further (template geodesic) than this weigh less
                      (exponential falloff)
    descriptor_weight (unitless, >= 0) weight of the FPFH descriptor term (0 = off)
    descriptor_radius (m, > 0) the FPFH support radius
    prior_weight      (unitless, >= 0) weak pull toward the node's position under the hand-marker MLS
                      deformation (or the caller's prior); half the candidates are drawn near that
                      position (0 = off)
    prior_sigma       (m, > 0) scale of that pull
    """

    sigma_signature: float = 0.03
    signature_range: float = 0.5
    descriptor_weight: float = 0.5
    descriptor_radius: float = 0.06
    prior_weight: float = 0.0
    prior_sigma: float = 0.05

    def __post_init__(self):
        w = "cc config: unary."
        for name in ("sigma_signature", "signature_range", "descriptor_radius", "prior_sigma"):
            require(getattr(self, name) > 0, w + name, getattr(self, name), "> 0")
        for name in ("descriptor_weight", "prior_weight"):
            require(getattr(self, name) >= 0, w + name, getattr(self, name), ">= 0 (0 = off)")


@dataclass(frozen=True)
class CCPairwise:
    """The pairwise cost of two neighbouring nodes' labels (isometry and local rigidity).

    sigma_pair_rel (unitless, >= 0) residual scale = this x the template distance + ``sigma_pair_abs``
    sigma_pair_abs (m, > 0) the scale's constant part
    euclid_weight  (unitless, >= 0) weight of the Euclidean-distance term relative to the geodesic one
    """

    sigma_pair_rel: float = 0.15
    sigma_pair_abs: float = 0.01
    euclid_weight: float = 0.5

    def __post_init__(self):
        w = "cc config: pairwise."
        require(self.sigma_pair_rel >= 0, w + "sigma_pair_rel", self.sigma_pair_rel, ">= 0")
        require(self.sigma_pair_abs > 0, w + "sigma_pair_abs", self.sigma_pair_abs, "> 0")
        require(self.euclid_weight >= 0, w + "euclid_weight", self.euclid_weight, ">= 0")


@dataclass(frozen=True)
class CCInference:
    """Loopy belief propagation and which of its markers are kept.

    iterations        (count, >= 1) loopy BP iterations at most (early exit when messages settle)
    damping           (fraction, in [0, 1)) share of the old message kept at each update
    min_confidence    (probability, in [0, 1]) drop markers whose belief of the chosen label is below
                      this (0 = off)
    max_pair_residual (sigmas, > 0) drop markers whose median pairwise residual exceeds this
    """

    iterations: int = 40
    damping: float = 0.5
    min_confidence: float = 0.0
    max_pair_residual: float = 1.0

    def __post_init__(self):
        w = "cc config: inference."
        require(self.iterations >= 1, w + "iterations", self.iterations, ">= 1")
        require(0 <= self.damping < 1, w + "damping", self.damping, "in [0, 1)")
        require(0 <= self.min_confidence <= 1, w + "min_confidence", self.min_confidence, "in [0, 1]")
        require(self.max_pair_residual > 0, w + "max_pair_residual", self.max_pair_residual, "> 0")


@dataclass(frozen=True)
class CCConfig(GroupedSettings):
    """Knobs of :func:`correlated_correspondence`, in groups (see each group's doc).

    sampling   template nodes and scan candidates (:class:`CCSampling`)
    unary      the node-candidate cost (:class:`CCUnary`)
    pairwise   the neighbour-pair cost (:class:`CCPairwise`)
    inference  loopy BP and marker acceptance (:class:`CCInference`)
    """

    sampling: CCSampling = field(default_factory=CCSampling)
    unary: CCUnary = field(default_factory=CCUnary)
    pairwise: CCPairwise = field(default_factory=CCPairwise)
    inference: CCInference = field(default_factory=CCInference)

    LABEL = "cc config"


@dataclass(frozen=True)
class RegistrationResult:
    """Output of :func:`register`.

    vertices (n, 3) the deformed template (the template's topology); converged, status, message
    and diagnostics as :mod:`scape_core.results` says;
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

    @property
    def status(self) -> str:
        """:mod:`scape_core.results`: "converged", or "low_confidence" when a check flagged the fit
        (the message says which)."""
        return fit_status(self.converged, not self.converged)

    @property
    def diagnostics(self) -> dict:
        """JSON-able summary (no arrays)."""
        return {
            "converged": self.converged, "status": self.status, "message": self.message, "iterations": self.iterations,
            "residual_median_m": self.residual_median, "residual_p95_m": self.residual_p95,
            "coverage": self.coverage, "marker_rms_m": self.marker_rms, "distortion": self.distortion,
            "stretched_area": self.stretched_area, "levels": list(self.levels),
            "times_s": dict(self.times), "solver": self.solver, "n_vertices": int(len(self.vertices)),
        }
