"""SCAPE shape completion from markers and/or a partial scan (the seed's "Shape Completion").

Given sparse information about a person -- named markers Z (3D points on known template
vertices) and/or a scan (points with normals, possibly a single occluded view) -- find the full
mesh Y, its part rotations R and shape coefficients beta minimising

    E_H[Y] + w_Z sum_l ||y_l - z_l||^2 + w_C sum_c ||n_c . (y_c - p_c)||^2 + lambda ||beta||^2,

    E_H[Y] = sum_k sum_{j=2,3} ||R_l[k] S_k(beta) Q_k(R) v_hat_kj - (y_kj - y_k1)||^2,

(S_k(beta) = mu_k + sum_c beta_c U_ck, beta ~ N(0, I) in the model's units; lambda = the
``shape_prior`` in m^2) by alternating:

(a) **R given Y**: for each part the rotation that best maps the model's unrotated edges
    S_k Q_k v_hat_kj onto Y's edges (orthogonal Procrustes on edge vectors, the exact minimiser
    of E_H over R_l for fixed S and Q; Q is then re-predicted from the new twists);
(b) **Y and beta given R**: one *joint* linear least-squares solve. Edges are affine in beta,
    ``e(beta) = e_0 + sum_c beta_c e_c``, so ``Y(beta) = Y_0 + sum_c beta_c Y_c`` where
    ``Y_c = A^{-1}(G^T e_c)`` with the prefactored normal matrix A of the
    :class:`~scape_core.deformation.DeformationSolver` (d + 1 back-substitutions, three
    right-hand sides each); the remaining energy is a d x d dense quadratic in beta (Schur
    complement), solved exactly. No alternation between Y and beta is needed;
(c) **correspondences** (scans): every model vertex takes its closest scan point if it lies
    within ``max_distance`` (shrunk to ``outlier_factor`` x the median accepted distance each
    round, never below ``min_distance``) and the normals agree (cos > ``normal_cos``: by default
    0.7 for a single view, 0.3 for an all-around scan, :func:`normal_cos_for`); every
    scan point (subsampled) also pulls its closest model vertex (normal test likewise). The
    targets are point-to-plane: ``z = y - ((y - p) . n_p) n_p`` re-projected every inner
    iteration, so the solver's factorization (which depends only on which vertices are
    constrained and their weights) is built once per correspondence set and reused.
    Markers stay in the point set with their own weight.

Initialisation: with markers, a rigid Procrustes of the template's marker vertices onto Z, then
per part Procrustes where a part carries >= 3 well-spread markers (others inherit the parent's
rotation); with markers *and* a scan, the whole markers-only completion (stiff pose phase, then
pose + shape) runs before the scan rounds, so the correspondences start from the markers' pose.
Without markers (a single depth image usually has none): the hierarchical articulated
search of :mod:`scape_core.pose_search` (up axis = world z, the scanner's convention; trunk
placement over headings and tilts, then every part about its joint, seeded by the model's stored
pose candidates, ``settings["pose_candidates"]``), and the alternation refines pose and shape from
there. A fit that leaves part of the scan unexplained (a limb placed where the scan has none), or
on an all-around scan puts part of the body where the scan has no data (``void_area``), is
repeated from other starts (the search's runner-up hypotheses, then the search run again from the
fit, in rounds while each explains the scan better), and the first that explains the scan without
such a tail replaces it (``retry_runners_up``, ``retry_search_from_fit``, ``retry_search_rounds``;
the independent tries run in batches on the CPUs, taken in order, with the result of trying them
in turn);
every self-initialised scan fit is then continued: Levenberg-Marquardt on the model's part
rotations, shape and translation at once (:mod:`scape_core.pose_gn`, ``gauss_newton_iterations``),
which takes home the limbs the alternation lets slide only a little per round, then
``refine_rounds`` (default 1) alternation rounds with a tighter convergence test. That whole
marker-free fit hangs on near-ties (a handful of changed normals can pick another basin), so a
single view runs it twice by default, with other subsamples, in parallel, and keeps the one
:func:`completion_objective` scores lowest (``restarts``); on a single view a part hop then turns
the part with the most vertices (the head) out of its basin, refits every turned candidate and
keeps the refit that the completion objective prefers, if it beats the fit (``hop_parts``). With the sensor's position given, a
single view's free space (:mod:`scape_core.free_space`) is measured on the result: a body placed
where the camera saw empty space is warned of. Occluded limbs and bodies far from the template's
size can still go wrong (measured: docs/completion.md); a poor final fit says so (low confidence).

All lengths in metres. The caller's ``init`` (a :class:`CompletionState`) skips the
initialisation (animation: the previous frame); ``fixed_shape`` (d,) holds beta fixed.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from typing import Any, Mapping

import numpy as np
from scipy.spatial import cKDTree

from scape_core.deformation import DeformationSolver, edges_from_transforms, template_edges
from scape_core.io import InputError
from scape_core.parallel import fork_map, fork_slots
from scape_core.pose_prior import PosePrior, prior_rotation_step
from scape_core.rotations import nearest_rotation, procrustes, rotation_from_twist, twist

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------------------------
# Containers
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CompletionSettings:
    """Weights (dimensionless relative to an edge row of weight 1), distances (m), iteration caps.

    marker_weight w_Z; scan_weight w_C (per correspondence); shape_prior lambda (m^2: the cost of
    one unit-variance coefficient, compare to the squared edge residuals); pose_prior (m^2): the
    learned prior over the joints' relative rotations (the model's ``settings["pose_prior"]``,
    :mod:`scape_core.pose_prior`) costs ``pose_prior * w * xi^T P xi`` per part in a phase whose
    marker weight is w (the pose phase's ``pose_marker_weight``, else ``marker_weight``); ignored
    when the model has none; 0 turns it off, in the marker-free search too;
    template_pose_prior: a pull of every joint toward the template's
    relative pose (animation's tracking; see ``_part_rotations_from_edges``); max_iterations of
    (a)+(b) in total; tolerance: stop when the relative energy change is below it;
    correspondence_rounds / inner_iterations: scan loop (c) rounds and (a)(b) steps per round;
    max_distance / min_distance / outlier_factor / normal_cos: correspondence gating (normal_cos
    None: :func:`normal_cos_for`, 0.7 for a single view and 0.3 for an all-around scan);
    scan_subsample: at most this many scan points pull the model (scan -> model direction);
    headings: coarse heading search without markers; init_method: "articulated" (hierarchical
    search over part rotations, :mod:`scape_core.pose_search`) or "candidates" (whole-body pose
    candidates at the best headings; ``limb_search`` adds per-limb candidate swaps);
    init_shape_from_size: the articulated search's body size sets the starting shape
    (:func:`shape_for_size`; shape free only); init_fallback_above (m): the whole-body candidate
    search also runs when the articulated search's two-sided score exceeds this (0: always;
    :func:`init_from_scan`); init_points:
    the marker-free initialisation uses a random subsample of at most this many scan points; min_markers: fewer raise InputError;
    min_coverage: fraction of model vertices matched below which the result is flagged;
    unexplained_ratio / unexplained_distance (m): a scan's completion is flagged when the 95th
    percentile of the scan points' distances to the completed mesh's vertices exceeds both this
    multiple of their median and this distance (a limb left where the scan has none leaves a
    far tail; on 48 held-out marker-free completions good fits measured 1.85-2.47 and 16-27 mm,
    misses 2.6-32 and 28-372 mm); void_distance (m) / void_area: an *all-around* scan's completion
    is also flagged when more than this fraction of the mesh's area, inside the scan's bounding
    box, lies farther than void_distance from every scan point (a limb built where the scan has
    no data, the scan's own points being explained by other parts; on 24 held-out WBX GT meshes
    at most 0.34 % of the area lies over 8 cm and none over 12 cm, a forearm built the wrong way
    round put 1.3 % over 12 cm; void_area 0: off);
    init_score_warn (m): the marker-free initialisation is flagged when its two-sided score
    exceeds this; retry_runners_up: when a marker-free scan completion leaves part of the scan
    unexplained (the test above, or a median distance over 2 cm) or its body in a void (the
    all-around test), the fit is repeated from up to
    this many of the search's runner-up hypotheses (other trunk placements) and then, with
    ``retry_search_from_fit``, from the search run again from the first fit's trunk placement;
    the first fit that is flagged by neither test and explains the scan better (lower truncated
    scan -> mesh distance; plus the mesh -> scan one when only the void test fired) replaces it
    (0 / False: off); retry_search_rounds: the search from the fit is
    repeated from its own fit, up to this many rounds in all, while each round explains the scan
    better (lower truncated distance) than the fit it started from but is still flagged;
    refine_rounds: a self-initialised scan completion is continued (from its pose, shape and final
    distance gate) for up to this many more rounds once the retry has chosen it -- always when
    ``gauss_newton_iterations`` > 0 or without markers, else only when the fit reached
    ``correspondence_rounds`` unconverged; the retry's tests run on the fits before this
    continuation (0: off); gauss_newton_iterations: the continuation begins with up to this many
    Levenberg-Marquardt iterations on the model's part rotations, shape and translation together
    (:mod:`scape_core.pose_gn`; also run first by a fit given an ``init``; 0: off), which take the
    limbs home that the alternation lets slide only a little per round. With it the default
    continuation is one round: over 12 held-out cases per rig, from the same first fits, 20
    iterations + 1 round measured WBX 4.7 mm and Kinect 11.8 mm against 7.2 / 15.9 for the 80
    alternation rounds it replaces (before it: refine_rounds 80, gauss_newton_iterations 0), at
    3-7 s instead of 12-32 s, and more rounds after it only made it worse (10: 5.7 / 12.5 mm);
    scan_marker_weight: the markers' w_Z (and so the pose prior's weight) in a fit that also has
    a scan (None: ``marker_weight``); with the Gauss-Newton stage 1 cm marker noise cost more than
    the markers gave at 3: 12 held-out cases, Kinect + markers 7.6 -> 6.7 mm and WBX + markers
    5.3 -> 4.2 at 1 (markers alone keep ``marker_weight``: 1 there gave 12.4 against 11.95);
    marker_scan_rounds: the correspondence rounds of the first fit of a scan *with* markers, when
    the Gauss-Newton continuation follows it (``gauss_newton_iterations`` and ``refine_rounds``
    > 0; None: ``correspondence_rounds``): the markers-only
    fit before it has set the pose, and the continuation moves the limbs home faster than more
    rounds do (20 -> 5 rounds over the benchmark's 12 held-out cases: WBX + markers 4.24 ->
    4.31 mm at 7.4 -> 6.0 s per scan, Kinect + markers 6.68 -> 6.67 mm at 7.0 -> 6.1 s; on
    12 other held-out scans 4.50 -> 4.32 and 6.88 -> 6.73 mm);
    hop_parts / hop_angles_deg / hop_gauss_newton_iterations: a marker-free scan fit's continuation
    (with restarts: the chosen fit) ends with a part hop (:func:`_hop_parts`): the hop_parts parts
    with the most vertices (None: 1 for a single view, the head on the anny template, 0 for an
    all-around scan, :func:`hop_parts_for`) are each turned by +-each angle (degrees) about the
    world axes, every such candidate is refitted (hop_gauss_newton_iterations Gauss-Newton
    iterations + 1 round, in worker processes on the CPUs), and the refit with the lowest
    completion objective is taken when it scores below the fit (needs ``gauss_newton_iterations``
    > 0). A head seen from the front sits in a shallow basin 10-25 degrees off, which the fit does
    not leave (docs/completion.md, "Twentieth session"); ranking the turned heads before their
    refit missed most of the refits that win (12 Kinect dev cases 10.2 -> 9.2 mm with every
    candidate refitted, "Twenty-fifth session"); 0: off;
    refine_tolerance: the continuation's convergence tolerance (it also
    needs ``converged_rounds`` >= 3 rounds in a row, and refits the shape in the first step of each
    round only, ``shape_first_step_only``); refine_chunk / refine_extrapolation: the continuation
    runs in chunks of this many rounds, and after every second chunk moves the state this many
    times the chunk's change further (the pose keeps drifting the same way) when that body explains
    the scan at least as well (0: no extrapolation); converged_rounds: rounds in a row the scan loop's
    convergence test must hold; shape_first_step_only: the scan rounds fit the shape in their
    first (a)+(b) step only (the pose in all; about a third cheaper per round);
    free_space: a single view whose sensor position is given (``complete``'s ``sensor_position``)
    also tells where the body is not (:mod:`scape_core.free_space`): the marker-free search pays
    ``free_space_weight`` x the area it places in that free space, weighted by how deep (beyond
    the search's 6 cm margin), and a fit with more than ``free_space_area`` of its area over 1 cm
    into it (beyond the map's 3 cm margin) is warned of, low confidence (0: no warning);
    restarts: a marker-free scan completion runs this many whole fits (search, fit, retry,
    continuation), with seeds seed, seed + 1, ... (the subsamples of the search and the fit), and
    keeps the one :func:`completion_objective` scores lowest (every scan point on one footing);
    None: :func:`restarts_for`, 2 for a single view and 1 for an all-around scan;
    restart_workers: processes they, the part hop's refits and a retry's independent tries run
    in at once (0: as many as there are jobs and CPUs; 1: one after the other; the results are
    the same either way); a restart that finishes first leaves its CPU to the others' searches
    and retries (:func:`scape_core.parallel.fork_map`'s ``share``)."""

    marker_weight: float = 3.0
    pose_marker_weight: float = 30.0
    pose_iterations: int = 30
    scan_weight: float = 0.1
    plane_blend: float = 1.0
    shape_prior: float = 1e-4
    pose_prior: float = 1e-5
    template_pose_prior: float = 0.0
    max_iterations: int = 15
    tolerance: float = 1e-4
    correspondence_rounds: int = 20
    inner_iterations: int = 3
    max_distance: float = 0.10
    min_distance: float = 0.01
    outlier_factor: float = 3.0
    normal_cos: float | None = None
    scan_subsample: int = 20000
    headings: int = 8
    init_method: str = "articulated"
    init_points: int = 30000
    limb_search: bool = False
    init_shape_from_size: bool = True
    init_fallback_above: float = 0.1
    init_score_warn: float = 0.1
    unexplained_ratio: float = 2.5
    unexplained_distance: float = 0.025
    void_distance: float = 0.10
    void_area: float = 0.005
    retry_runners_up: int = 3
    retry_search_from_fit: bool = True
    retry_search_rounds: int = 3
    refine_rounds: int = 1
    refine_tolerance: float = 1e-5
    refine_chunk: int = 10
    refine_extrapolation: float = 1.0
    shape_first_step_only: bool = False
    converged_rounds: int = 1
    min_markers: int = 3
    min_coverage: float = 0.05
    free_space: bool = True
    free_space_weight: float = 0.0
    free_space_area: float = 0.005
    restarts: int | None = None
    restart_workers: int = 0
    gauss_newton_iterations: int = 20
    scan_marker_weight: float | None = 1.0
    marker_scan_rounds: int | None = 5
    hop_parts: int | None = None
    hop_angles_deg: tuple[float, ...] = (10.0, 20.0)
    hop_gauss_newton_iterations: int = 4
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("max_iterations", "correspondence_rounds", "inner_iterations", "headings", "min_markers",
                     "retry_search_rounds", "converged_rounds"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise InputError(f"completion settings: {name} must be an integer >= 1, got {v!r}")
        for name in ("retry_runners_up", "refine_rounds", "refine_chunk", "restart_workers",
                     "gauss_newton_iterations", "hop_gauss_newton_iterations"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 0:
                raise InputError(f"completion settings: {name} must be an integer >= 0, got {v!r}")
        for name in ("retry_search_from_fit", "shape_first_step_only", "free_space"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise InputError(f"completion settings: {name} must be true or false, got {getattr(self, name)!r}")
        if not isinstance(self.pose_iterations, (int, np.integer)) or self.pose_iterations < 0:
            raise InputError(f"completion settings: pose_iterations must be an integer >= 0, got {self.pose_iterations!r}")
        for name in ("marker_weight", "pose_marker_weight", "scan_weight", "max_distance", "min_distance",
                     "init_score_warn", "unexplained_ratio", "unexplained_distance", "void_distance"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise InputError(f"completion settings: {name} must be a positive number, got {v!r}")
        w = self.scan_marker_weight
        if w is not None and (isinstance(w, bool) or not isinstance(w, (int, float)) or not np.isfinite(w) or w <= 0):
            raise InputError(f"completion settings: scan_marker_weight must be null (marker_weight) or a positive "
                             f"number, got {w!r}")
        r = self.marker_scan_rounds
        if r is not None and (isinstance(r, bool) or not isinstance(r, (int, np.integer)) or r < 1):
            raise InputError(f"completion settings: marker_scan_rounds must be null (correspondence_rounds) or an "
                             f"integer >= 1, got {r!r}")
        h = self.hop_parts
        if h is not None and (not isinstance(h, (int, np.integer)) or isinstance(h, bool) or h < 0):
            raise InputError(f"completion settings: hop_parts must be null (by the kind of scan) or an integer >= 0, "
                             f"got {h!r}")
        r = self.restarts
        if r is not None and (not isinstance(r, (int, np.integer)) or isinstance(r, bool) or r < 1):
            raise InputError(f"completion settings: restarts must be null (by the kind of scan) or an integer >= 1, "
                             f"got {r!r}")
        a = self.hop_angles_deg
        if isinstance(a, (list, tuple)) and a and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                      and 0 < x < 180 for x in a):
            object.__setattr__(self, "hop_angles_deg", tuple(float(x) for x in a))
        else:
            raise InputError(f"completion settings: hop_angles_deg must be a non-empty list of angles in (0, 180) "
                             f"degrees, got {a!r}")
        c = self.normal_cos
        if c is not None and (isinstance(c, bool) or not isinstance(c, (int, float)) or not -1.0 <= c < 1.0):
            raise InputError(f"completion settings: normal_cos must be null (by the kind of scan) or a number in "
                             f"[-1, 1), got {self.normal_cos!r}")
        for name in ("shape_prior", "pose_prior", "template_pose_prior", "init_fallback_above", "refine_tolerance",
                     "refine_extrapolation", "void_area", "free_space_weight", "free_space_area"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise InputError(f"completion settings: {name} must be a number >= 0, got {v!r}")


@dataclass(frozen=True, eq=False)
class CompletionState:
    """Pose and shape of a completion (the optional ``init`` of the next one).

    part_rotations (L, 3, 3); shape (d,) PCA coefficients or None (template shape); translation
    (3,) m: the vertex mean of the mesh."""

    part_rotations: np.ndarray
    shape: np.ndarray | None
    translation: np.ndarray


@dataclass(frozen=True, eq=False)
class Completion:
    """The result of :func:`complete`.

    vertices (n, 3) m the completed mesh (the model template's topology); part_rotations
    (L, 3, 3); joint_twists (J, 3) rad; shape (d,) or None; translation (3,) m (vertex mean);
    diagnostics: dict (energies, residuals in mm, coverage, timings, warnings, low_confidence);
    log: one dict per iteration (iteration, stage, energy, marker/scan residual mm, seconds)."""

    vertices: np.ndarray
    part_rotations: np.ndarray
    joint_twists: np.ndarray
    shape: np.ndarray | None
    translation: np.ndarray
    diagnostics: dict
    log: tuple = field(default_factory=tuple)

    @property
    def state(self) -> CompletionState:
        return CompletionState(self.part_rotations, self.shape, self.translation)

    @property
    def low_confidence(self) -> bool:
        return bool(self.diagnostics.get("low_confidence", False))

    @property
    def warnings(self) -> list[str]:
        return list(self.diagnostics.get("warnings", []))


# ---------------------------------------------------------------------------------------------
# Marker maps
# ---------------------------------------------------------------------------------------------


def pose_prior_from_model(model: Any) -> PosePrior | None:
    """The learned relative-rotation prior stored in ``model.settings["pose_prior"]`` (None if absent)."""
    d = model.settings.get("pose_prior")
    return None if d is None else PosePrior.from_dict(d, model.n_parts)


def marker_map_from_model(model: Any) -> dict[str, int]:
    """The model's stored marker map (name -> template vertex id), ``{}`` if none."""
    mm = model.settings.get("marker_map") if isinstance(model.settings, dict) else None
    return {str(k): int(v) for k, v in (mm or {}).items()}


def with_marker_map(model: Any, marker_map: Mapping[str, int]) -> Any:
    """A copy of ``model`` storing ``marker_map`` (name -> template vertex id) in its settings."""
    mm = validate_marker_map(marker_map, model.n_vertices)
    return replace(model, settings={**model.settings, "marker_map": mm})


def validate_marker_map(marker_map: Any, n_vertices: int, where: str = "marker map") -> dict[str, int]:
    """Check name -> vertex id (ints in [0, n)); InputError naming ``where``."""
    if not isinstance(marker_map, Mapping) or not marker_map:
        raise InputError(f"{where}: expected a non-empty JSON object mapping marker names to template vertex ids")
    out = {}
    for k, v in marker_map.items():
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not (0 <= int(v) < n_vertices):
            raise InputError(f"{where}: marker {k!r} -> {v!r} is not a vertex id in [0, {n_vertices})")
        out[str(k)] = int(v)
    return out


def check_marker_names(names, marker_map: Mapping[str, int] | None) -> None:
    """InputError unless there is a marker map and every name in ``names`` is in it."""
    if not marker_map:
        raise InputError("markers given but no marker map (name -> template vertex): store one in the model "
                         "(scape learn-shape --marker-map) or pass --marker-map")
    unknown = [k for k in names if k not in marker_map]
    if unknown:
        raise InputError(f"unknown marker name(s) {', '.join(sorted(unknown)[:8])}: not in the marker map "
                         f"({len(marker_map)} names, e.g. {', '.join(sorted(marker_map)[:5])})")


def _marker_arrays(markers: Mapping[str, Any] | None, marker_map: Mapping[str, int], n: int
                   ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    if not markers:
        return np.zeros(0, np.int64), np.zeros((0, 3)), []
    check_marker_names(markers, marker_map)
    names = list(markers)
    Z = np.asarray([np.asarray(markers[k], np.float64).reshape(3) for k in names])
    bad = [names[i] for i in np.flatnonzero(~np.isfinite(Z).all(axis=1))]
    if bad:
        raise InputError(f"marker(s) {', '.join(bad[:8])} have NaN or infinite coordinates")
    ids = np.array([marker_map[k] for k in names], np.int64)
    if ids.max() >= n:
        raise InputError(f"marker map refers to vertex {ids.max()}, the template has {n}")
    return ids, Z, names


# ---------------------------------------------------------------------------------------------
# Model pieces
# ---------------------------------------------------------------------------------------------


class _Model:
    """Per-completion cache of the model arrays used in every iteration."""

    def __init__(self, model: Any, fixed_shape: np.ndarray | None):
        self.m = model
        self.F = model.faces
        self.parts = model.face_parts
        self.L = model.n_parts
        self.vh = model.solver.edges_hat                                   # (m, 2, 3)
        if model.has_shape_model:
            self.mu = model.shape_mean.reshape(-1, 3, 3)
            self.B = model.shape_basis.reshape(len(model.shape_basis), -1, 3, 3)
        else:
            self.mu = None
            self.B = np.zeros((0, model.n_faces, 3, 3))
        self.fixed = fixed_shape
        self.d = len(self.B)
        # the mean and the d basis matrices of each triangle side by side, (m, 3, 3 (d + 1)):
        # Bt[k, b, 3 c + a] = B'[c, k, a, b], B' = [mu, B_1 .. B_d]
        if self.mu is not None:
            Bp = np.concatenate([self.mu[None], self.B], axis=0)
            self.Bt = np.ascontiguousarray(Bp.transpose(1, 3, 0, 2).reshape(len(self.vh), 3, 3 * (self.d + 1)))

    def S(self, beta: np.ndarray | None) -> np.ndarray | None:
        if self.mu is None:
            return None
        if beta is None or len(beta) == 0:
            return self.mu
        return self.mu + (np.asarray(beta, np.float64) @ self.B.reshape(self.d, -1)).reshape(self.mu.shape)

    def unrotated(self, R: np.ndarray) -> np.ndarray:
        """u = Q(R) v_hat (m, 2, 3)."""
        Q = self.m.pose_deformations(R)
        return edges_from_transforms(Q, self.vh)

    def edges_fixed(self, R: np.ndarray, u: np.ndarray, beta: np.ndarray | None = None) -> np.ndarray:
        """Edges R S(beta) u (m, 2, 3) for a fixed shape (``beta`` None: the completion's fixed
        shape, or the mean)."""
        Rk = R[self.parts]
        if self.mu is None:
            return edges_from_transforms(Rk, u)
        S = self.S(self.fixed if beta is None else beta)
        return edges_from_transforms(Rk @ S, u)

    def edge_columns(self, R: np.ndarray, u: np.ndarray) -> np.ndarray:
        """(2m, 3 (d + 1)): the edges R_k S(beta) u_k = e0 + sum_c beta_c e_c as column blocks,
        block 0 = e0 = R mu u, block c = R B_c u, each block laid out as the solver's edge rows
        (row 2k + j - 2 = edge j of triangle k). Two matmuls batched over the m triangles:
        u_k [B'_0k^T .. B'_dk^T], then the rows regrouped by (j, c) times R_k^T (a batch of
        d m tiny products is several times slower)."""
        m, d1 = len(u), self.d + 1
        W = np.matmul(u, self.Bt)                                           # (m, 2, 3 d1) [k, j, (c, a')]
        Rt = np.swapaxes(R, 1, 2)[self.parts]
        return np.matmul(W.reshape(m, 2 * d1, 3), Rt).reshape(2 * m, 3 * d1)


def _part_rotations_from_edges(Y: np.ndarray, a: np.ndarray, F: np.ndarray, parts: np.ndarray, L: int,
                               order: list[int] | None = None, parent: np.ndarray | None = None,
                               prior: PosePrior | None = None, weight: float = 0.0,
                               template_prior: float = 0.0) -> np.ndarray:
    """(a): per part the nearest rotation of H_l = sum_kj b_kj a_kj^T (b = Y's edges, a (m, 2, 3)
    the unrotated model edges), i.e. argmin_R sum ||R a - b||^2. Parts go in tree ``order``, so
    each sees its parent's new rotation, when a prior is on:

    - a learned ``prior`` with ``weight`` > 0 (m^2): each part also pays ``weight * xi^T P xi``
      for its relative rotation's deviation xi from the training mean
      (:func:`scape_core.pose_prior.prior_rotation_step`);
    - ``template_prior`` > 0: each part pays ``template_prior * |part| ||R_l - R_parent||_F^2``
      (|part| = its sum of ||a||^2), a pull toward the template's relative pose (animation's
      tracking uses it to keep frames from drifting)."""
    b = template_edges(Y, F)
    H = np.matmul(np.swapaxes(b, 1, 2), a).reshape(-1, 9)
    Hs = np.stack([np.bincount(parts, weights=H[:, i], minlength=L) for i in range(9)], axis=1).reshape(L, 3, 3)
    learned = prior is not None and weight > 0
    if order is None or not (learned or template_prior > 0):
        return nearest_rotation(Hs)
    if template_prior > 0:
        size = np.bincount(parts, weights=np.einsum("kja,kja->k", a, a), minlength=L)
    R = np.empty((L, 3, 3))
    for level in _tree_levels(parent, order):     # root first; a level's parts are independent
        p = parent[level]
        roots = (p < 0) | (p == level)
        if roots.any():
            R[level[roots]] = nearest_rotation(Hs[level[roots]])
        lv, p = level[~roots], p[~roots]
        if not len(lv):
            continue
        Hl = Hs[lv] + template_prior * size[lv, None, None] * R[p] if template_prior > 0 else Hs[lv]
        R[lv] = prior_rotation_step(Hl, R[p], prior.mean[lv], prior.precision[lv], weight) if learned \
            else nearest_rotation(Hl)
    return R


def _tree_levels(parent: np.ndarray, order: list[int]) -> list[np.ndarray]:
    """Part ids grouped by depth in the kinematic tree (root level first)."""
    depth: dict[int, int] = {}
    for l in order:
        p = int(parent[l])
        depth[l] = 0 if p < 0 or p == l else depth[p] + 1
    return [np.array([l for l in order if depth[l] == d]) for d in range(max(depth.values()) + 1)]


def _vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    N = np.zeros_like(V)
    for a in range(3):
        N[:, a] = np.bincount(F.ravel(), weights=np.repeat(fn[:, a], 3), minlength=len(V))
    return N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-20)


# ---------------------------------------------------------------------------------------------
# The alternation for a fixed constraint set
# ---------------------------------------------------------------------------------------------


class _Problem:
    def __init__(self, mdl: _Model, shape_prior: float, free_shape: bool):
        self.mdl = mdl
        self.lam = shape_prior
        self.free = free_shape and mdl.d > 0 and mdl.mu is not None

    def solve_b(self, solver: DeformationSolver, R: np.ndarray, ids: np.ndarray, w: np.ndarray, Z: np.ndarray,
                u: np.ndarray, beta_prev: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None, float]:
        """(b): joint Y, beta for fixed R. Returns (Y, beta, energy).

        With a free shape: one back-substitution for e0 and the d basis blocks together
        (:meth:`DeformationSolver.solve_columns`, linear in the edges), then the d x d normal
        equations of beta from the Gram matrix of the stacked residuals [G Y_c - e_c; sqrt(w) Y_c]."""
        mdl = self.mdl
        if not self.free:
            e = mdl.edges_fixed(R, u, beta_prev)
            Y0 = solver.solve(e, points=Z)
            r0 = (solver.edges_of(Y0) - e).reshape(-1)
            p0 = Y0[ids] - Z
            E = float(r0 @ r0 + (w[:, None] * p0 * p0).sum())
            return Y0, beta_prev, E
        d1 = mdl.d + 1
        EC = mdl.edge_columns(R, u)                                        # (2m, 3 d1)
        Pz = np.zeros((len(ids), 3 * d1))
        Pz[:, :3] = Z
        Yall = solver.solve_columns(EC, Pz)                                 # (n, 3 d1), unplaced
        res = solver.edge_rows(Yall)
        res -= EC                                                           # edge residuals per block
        sw = np.sqrt(w)[:, None]
        pres = Yall[ids] * sw
        pres[:, :3] -= sw * Z                                               # point residuals per block
        C = (res.T @ res + pres.T @ pres).reshape(d1, 3, d1, 3)
        C = np.einsum("iaja->ij", C)                                        # (d1, d1): sum over x, y, z
        M = C[1:, 1:] + self.lam * np.eye(d1 - 1)
        g = C[1:, 0]
        beta = -np.linalg.solve(M, g)
        Y = Yall[:, :3] + Yall[:, 3:].reshape(-1, d1 - 1, 3).transpose(0, 2, 1) @ beta
        solver.place(Y)
        E = float(C[0, 0] + 2 * beta @ g + beta @ (M @ beta))
        return Y, beta, E


# ---------------------------------------------------------------------------------------------
# Initialisation
# ---------------------------------------------------------------------------------------------


def _tree_order(model: Any) -> list[int]:
    children: dict[int, list[int]] = {}
    for l, p in enumerate(model.part_parent):
        children.setdefault(int(p), []).append(l)
    order, stack = [], [int(model.root)]
    while stack:
        l = stack.pop(0)
        order.append(l)
        stack.extend(c for c in children.get(l, []) if c != l)
    return order


def _vertex_parts(model: Any) -> np.ndarray:
    n, L = model.n_vertices, model.n_parts
    counts = np.zeros((n, L))
    np.add.at(counts, (model.faces.ravel(), np.repeat(model.face_parts, 3)), 1.0)
    return counts.argmax(axis=1)


def init_from_markers(model: Any, ids: np.ndarray, Z: np.ndarray, min_spread: float = 0.03,
                      prior: PosePrior | None = None) -> np.ndarray:
    """Part rotations (L, 3, 3) from markers (template vertex ``ids`` (k,), positions Z (k, 3) m).

    The root: Procrustes on its own markers if it has >= 3 spread over > ``min_spread`` m, else
    on all markers; every other part with such markers gets its own Procrustes. The rest take
    their parent's rotation, times the learned mean relative rotation when a pose ``prior`` is
    given."""
    X = model.template_vertices[ids]
    Rg, _ = procrustes(X, Z)
    L = model.n_parts
    R = np.tile(Rg, (L, 1, 1))
    vp = _vertex_parts(model)[ids]

    def spread(sel):
        if sel.sum() < 3:
            return False
        Xl = X[sel] - X[sel].mean(0)
        return np.linalg.svd(Xl, compute_uv=False)[1] / np.sqrt(sel.sum()) > min_spread / 3

    own = np.array([spread(vp == l) for l in range(L)])
    for l in np.flatnonzero(own):
        R[l], _ = procrustes(X[vp == l], Z[vp == l])
    for l in _tree_order(model):
        p = int(model.part_parent[l])
        if not own[l] and p >= 0 and p != l:
            R[l] = R[p] if prior is None else R[p] @ prior.mean[l]
    return R


def _yaw_procrustes(X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid fit y ~ R x + t with R a rotation about the z axis only (the scanner's up axis)."""
    cx, cy = X.mean(0), Y.mean(0)
    A, B = X - cx, Y - cy
    num = np.sum(A[:, 0] * B[:, 1] - A[:, 1] * B[:, 0])
    den = np.sum(A[:, 0] * B[:, 0] + A[:, 1] * B[:, 1])
    R = rotation_from_twist(np.array([0.0, 0.0, np.arctan2(num, den)]))
    return R, cy - R @ cx


def _rigid_icp(P: np.ndarray, tree: cKDTree, Q: np.ndarray, iters: int = 10,
               yaw_only: bool = True) -> tuple[np.ndarray, np.ndarray, float]:
    """Trimmed rigid ICP of model points P (k, 3) to the scan (tree over Q): (R, t, trimmed mean
    distance m). ``yaw_only``: rotations about z only (the body stands upright in the scanner frame)."""
    R, t = np.eye(3), np.zeros(3)
    fit = _yaw_procrustes if yaw_only else procrustes
    for _ in range(iters):
        X = P @ R.T + t
        dist, j = tree.query(X, k=1)
        keep = dist <= np.percentile(dist, 80)
        dR, dt = fit(X[keep], Q[j[keep]])
        R, t = dR @ R, dR @ t + dt
    X = P @ R.T + t
    dist, _ = tree.query(X, k=1)
    return R, t, float(np.sort(dist)[: max(1, int(0.8 * len(dist)))].mean())


def _two_sided_score(Y: np.ndarray, NY: np.ndarray, view: np.ndarray, tree: cKDTree, pts_sub: np.ndarray,
                     rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """Rigidly ICP a posed model Y (n, 3) onto the scan; return (aligned Y, score m): the mean
    distance (truncated at 0.15 m) model (sensor-facing vertices) -> scan plus scan (subsample) ->
    model. Truncation rather than trimming, so that a misplaced limb still costs."""
    facing = np.flatnonzero(NY @ view > 0.2)
    if len(facing) > 3000:
        facing = rng.choice(facing, 3000, replace=False)
    P = Y[facing]
    t0 = pts_sub.mean(0) - P.mean(0)
    R1, t1, _ = _rigid_icp(P + t0, tree, tree.data, iters=8)
    Ya = (Y + t0) @ R1.T + t1
    d1, _ = tree.query(Ya[facing], k=1)
    d2, _ = cKDTree(Ya).query(pts_sub, k=1)
    tm = lambda d: float(np.minimum(d, 0.15).mean())  # noqa: E731  truncated, not trimmed: keep limb evidence
    return Ya, tm(d1) + tm(d2)


def init_from_scan(model: Any, points: np.ndarray, normals: np.ndarray, tree: cKDTree, headings: int = 8,
                   seed: int = 0, pose_candidates: np.ndarray | None = None,
                   beta: np.ndarray | None = None, limb_search: bool = False,
                   method: str = "articulated", size_shape: bool = False,
                   learned_prior: bool = True,
                   fallback_above_mm: float = 100.0, free_space: Any = None,
                   free_space_weight: float = 0.0) -> tuple[np.ndarray, np.ndarray, dict]:
    """Global alignment and coarse pose of the model for a scan without markers.

    ``method="articulated"`` (default): the hierarchical articulated search of
    :mod:`scape_core.pose_search` (trunk placement, then every part about its joint, seeded by
    the pose candidates); the model is synthesized in the pose found and placed on the searched
    articulated template. When that hypothesis's two-sided truncated distance (model facing
    vertices -> scan + scan -> model, 0.15 m cap) exceeds ``fallback_above_mm`` (0: always), the
    whole-body candidate search below runs too and the lower distance wins (that search scored
    100-145 mm on 24 held-out scans where the articulated one scored 29-82 mm and never won,
    so by default it runs only when the articulated search failed badly; it costs about 12 s).
    ``method="candidates"``: whole-body hypotheses only, as follows. The up axis is the world z (the scanner convention); the heading is searched over
    ``headings`` angles about it with the template pose, then every pose of ``pose_candidates``
    (K, J, 3) joint twists (rad; e.g. the pose data set's, stored in the model) is tried at the
    best two headings. Each hypothesis is rigidly ICP-aligned (sensor-facing vertices, the sensor
    direction being the mean scan normal) and scored by the two-sided trimmed distance; the best
    wins. ``size_shape`` (articulated search, model with a shape space): the body size the search
    found becomes the starting shape (:func:`shape_for_size`), in ``info["init_shape"]``.
    ``learned_prior``: give the search the model's learned pose prior (both kinds of scan;
    :meth:`PoseSearchSettings.for_view <scape_core.pose_search.PoseSearchSettings.for_view>` sets
    the rest per view); ``complete`` passes ``CompletionSettings.pose_prior > 0``.
    Returns (part rotations (L, 3, 3), vertices (n, 3) of the aligned hypothesis, info);
    for the articulated search, ``info["_runner_up"](k)`` gives the k-th runner-up hypothesis as a
    :class:`CompletionState` (``info["runners_up"]`` of them; searched in full on request) and
    ``info["_search_from"](state)`` the search run again from a state's trunk placement;
    ``complete`` pops both before it stores ``info``. ``free_space`` / ``free_space_weight``: the
    scan's :class:`~scape_core.free_space.FreeSpaceMap` for the articulated search (its
    ``free_space_weight``); None: none."""
    rng = np.random.default_rng(seed)
    view = normals.mean(0)
    view = view / max(np.linalg.norm(view), 1e-12)
    sub = rng.choice(len(points), min(3000, len(points)), replace=False)
    pts_sub = points[sub]
    F = model.faces
    L = model.n_parts
    if method == "articulated":
        from scape_core.pose_search import PoseSearchSettings, articulated_search, is_single_view

        Rc = None if pose_candidates is None or not len(pose_candidates) else \
            np.stack([model.part_rotations(np.asarray(tw, np.float64)) for tw in pose_candidates])
        single = is_single_view(normals)
        ps = PoseSearchSettings.for_view(single, headings=max(1, headings), seed=seed,
                                         free_space_weight=free_space_weight if free_space is not None else 0.0)
        r = articulated_search(model, points, normals, Rc, ps,
                               pose_prior=pose_prior_from_model(model) if learned_prior else None,
                               free_space=free_space)
        b_size = shape_for_size(model, r.scale) if size_shape and model.has_shape_model else None
        Y = model.synthesize(r.part_rotations, beta if b_size is None else b_size)
        Y = Y + (r.vertices.mean(0) - Y.mean(0))

        def two_sided(Y):
            NY = _vertex_normals(Y, F)
            facing = NY @ view > 0.2 if single else np.ones(len(Y), bool)
            d1, _ = tree.query(Y[facing], k=1)
            d2, _ = cKDTree(Y).query(pts_sub, k=1)
            return float(np.minimum(d1, 0.15).mean() + np.minimum(d2, 0.15).mean())

        score = two_sided(Y)

        def runner_up(k: int) -> CompletionState:
            a = r.alternative(k)
            b = shape_for_size(model, a["scale"]) if size_shape and model.has_shape_model else beta
            return CompletionState(a["part_rotations"], b, a["center"])

        def search_from(state: CompletionState) -> CompletionState:
            """The articulated search again, started from a fitted state's trunk placement (every
            part re-searched about its joint from there), keeping the state's shape."""
            from scape_core.pose_search import ArticulatedTemplate

            R0 = np.asarray(state.part_rotations, np.float64)
            t0 = np.asarray(state.translation, np.float64) - ArticulatedTemplate(model).pose(R0, np.zeros(3))[0].mean(0)
            r2 = articulated_search(model, points, normals, Rc, ps, start=(R0, t0),
                                    pose_prior=pose_prior_from_model(model) if learned_prior else None,
                                    free_space=free_space)
            return CompletionState(r2.part_rotations, state.shape, r2.vertices.mean(0))

        info = {**r.info, "rigid_score_mm": score * 1e3, "hypotheses": r.info["part_searches"],
                "init_shape": None if b_size is None else b_size.tolist(),
                "runners_up": r.n_alternatives, "_runner_up": runner_up, "_search_from": search_from}
        info["candidates_score_mm"] = None
        if score * 1e3 <= fallback_above_mm:
            return r.part_rotations, Y, info
        # the whole-body candidate search as a fallback: keep whichever explains the scan better
        Rc_, Yc_, ic_ = init_from_scan(model, points, normals, tree, headings, seed, pose_candidates, beta,
                                       limb_search, "candidates")
        sc_c = two_sided(Yc_)
        info["candidates_score_mm"] = sc_c * 1e3
        if sc_c < score:
            info.update({"method": "candidates (beat the articulated search)", "rigid_score_mm": sc_c * 1e3,
                         "init_shape": None, "runners_up": 0, "_runner_up": None, "_search_from": None})
            return Rc_, Yc_, info
        return r.part_rotations, Y, info
    if method != "candidates":
        raise InputError(f"completion settings: init_method must be 'articulated' or 'candidates', got {method!r}")

    def hypothesis(twists: np.ndarray | None, a: float):
        Rz = rotation_from_twist(np.array([0.0, 0.0, a]))
        R = np.tile(Rz, (L, 1, 1)) if twists is None else model.part_rotations(twists, Rz)
        Y = model.synthesize(R, beta)
        Ya, score = _two_sided_score(Y, _vertex_normals(Y, F), view, tree, pts_sub, rng)
        # the rigid ICP rotation: recover it from the aligned vs unaligned vertices
        Rg, _ = procrustes(Y, Ya)
        return score, np.einsum("ab,lbc->lac", Rg, R), Ya

    n_h = max(1, headings)
    angles = [2 * np.pi * h / n_h for h in range(n_h)]
    hs = [hypothesis(None, a) for a in angles]
    scores = [h[0] for h in hs]
    best = min(hs, key=lambda h: h[0])
    tried = 1
    if pose_candidates is not None and len(pose_candidates):
        top = np.argsort(scores)[: min(2, n_h)]
        for a in (angles[i] for i in top):
            for tw in pose_candidates:
                h = hypothesis(np.asarray(tw, np.float64), a)
                tried += 1
                if h[0] < best[0]:
                    best = h
    if pose_candidates is not None and len(pose_candidates) and limb_search:
        best, n_more = _limb_search(model, best, pose_candidates, beta, view, tree, pts_sub, rng)
        tried += n_more
    score, R, Ya = best
    return R, Ya, {"heading_scores_mm": [x * 1e3 for x in scores], "heading_deg": float(np.degrees(angles[int(np.argmin(scores))])),
                   "rigid_score_mm": score * 1e3, "hypotheses": tried}


def shape_for_size(model: Any, scale: float, max_sd: float = 3.0) -> np.ndarray:
    """(d,) shape coefficients whose deformations best make the mean body ``scale`` times its
    size: least squares ``min_b ||mu + B b - scale mu||^2`` over every triangle's 9 entries (a
    uniform scale is not exactly in the PCA space; its projection also carries the proportions
    that come with size in the training people), clipped to +-max_sd standard deviations."""
    Bf = np.asarray(model.shape_basis, np.float64).reshape(len(model.shape_basis), -1)
    mu = np.asarray(model.shape_mean, np.float64).ravel()
    b = np.linalg.lstsq(Bf.T, (float(scale) - 1.0) * mu, rcond=None)[0]
    return np.clip(b, -max_sd, max_sd)


def _joint_groups(model: Any) -> list[np.ndarray]:
    """Joint index groups for the coarse pose search: the joints of the subtree below every part
    that hangs off the root or off a branching part (trunk-and-legs, each leg, each arm, head),
    larger groups first."""
    L = model.n_parts
    parent = np.asarray(model.part_parent)
    children = {l: [c for c in range(L) if parent[c] == l and c != l] for l in range(L)}

    def subtree(l):
        out, stack = [], [l]
        while stack:
            x = stack.pop()
            out.append(x)
            stack.extend(children[x])
        return out

    heads = [c for l in range(L) for c in children[l] if l == model.root or len(children[l]) >= 2]
    jc = np.asarray(model.joint_child)
    groups = [np.flatnonzero(np.isin(jc, subtree(h))) for h in heads]
    groups = [g for g in groups if len(g)]
    groups.sort(key=len, reverse=True)
    return groups


def _limb_search(model, best, pose_candidates, beta, view, tree, pts_sub, rng):
    """Coordinate descent over limb groups (:func:`_joint_groups`): each group's joint twists
    are taken from every candidate pose in turn, kept when the two-sided score improves."""
    F = model.faces
    best_tw = model.skeleton.joint_twists(best[1])
    tried = 0
    for g in _joint_groups(model):
        for tw in pose_candidates:
            trial = best_tw.copy()
            trial[g] = np.asarray(tw, np.float64)[g]
            R = model.part_rotations(trial, best[1][model.root])
            Y = model.synthesize(R, beta)
            Ya, score = _two_sided_score(Y, _vertex_normals(Y, F), view, tree, pts_sub, rng)
            tried += 1
            if score < best[0]:
                Rg, _ = procrustes(Y, Ya)
                best = (score, np.einsum("ab,lbc->lac", Rg, R), Ya)
                best_tw = trial
    return best, tried


def pose_candidates_from_model(model: Any) -> np.ndarray | None:
    """(K, J, 3) joint twists stored in the model (``settings["pose_candidates"]``), or None."""
    pc = model.settings.get("pose_candidates") if isinstance(model.settings, dict) else None
    if not pc:
        return None
    arr = np.asarray(pc, np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (model.n_joints, 3):
        return None
    return arr


def select_pose_candidates(model: Any, twists: np.ndarray, k: int = 24) -> np.ndarray:
    """Up to ``k`` diverse poses (farthest-point sampling in joint-twist space) of twists (N, J, 3)."""
    T = np.asarray(twists, np.float64).reshape(len(twists), -1)
    chosen = [0]
    d = np.linalg.norm(T - T[0], axis=1)
    while len(chosen) < min(k, len(T)):
        i = int(np.argmax(d))
        if d[i] <= 1e-9:
            break
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(T - T[i], axis=1))
    return np.asarray(twists)[chosen]


# ---------------------------------------------------------------------------------------------
# Correspondences
# ---------------------------------------------------------------------------------------------


def _correspondences(Y: np.ndarray, NY: np.ndarray, pts: np.ndarray, nrm: np.ndarray, tree: cKDTree,
                     sub: np.ndarray, max_d: float, cos_min: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Both directions, normal-compatible, within max_d. Returns (vertex ids, scan point
    positions, scan normals, info); one entry per constrained vertex (scan->model pulls
    averaged per vertex)."""
    n = len(Y)
    # the queries on the CPUs, but not inside a worker process (a restart, a hop refit), whose
    # siblings already fill them; the same neighbours either way
    w = -1 if fork_slots(0, 2) > 1 else 1
    d1, j1 = tree.query(Y, k=1, distance_upper_bound=max_d, workers=w)
    ok1 = np.isfinite(d1)
    j1c = np.where(ok1, j1, 0)
    ok1 &= np.einsum("ij,ij->i", NY, nrm[j1c]) > cos_min
    # scan -> model
    ytree = cKDTree(Y)
    d2, i2 = ytree.query(pts[sub], k=1, distance_upper_bound=max_d, workers=w)
    ok2 = np.isfinite(d2)
    i2c = np.where(ok2, i2, 0)
    ok2 &= np.einsum("ij,ij->i", NY[i2c], nrm[sub]) > cos_min
    cnt = np.bincount(i2c[ok2], minlength=n).astype(float)
    acc_p = np.stack([np.bincount(i2c[ok2], weights=pts[sub][ok2, a], minlength=n) for a in range(3)], 1)
    acc_n = np.stack([np.bincount(i2c[ok2], weights=nrm[sub][ok2, a], minlength=n) for a in range(3)], 1)
    # combine: model->scan target counts once, scan->model targets averaged
    w1 = ok1.astype(float)
    tot = w1 + cnt
    has = tot > 0
    P = np.zeros((n, 3))
    Nn = np.zeros((n, 3))
    P[ok1] = pts[j1c[ok1]]
    Nn[ok1] = nrm[j1c[ok1]]
    P = (P + acc_p) / np.maximum(tot, 1)[:, None]
    Nn = Nn + acc_n
    Nn /= np.maximum(np.linalg.norm(Nn, axis=1, keepdims=True), 1e-12)
    ids = np.flatnonzero(has)
    dist = np.concatenate([d1[ok1], d2[ok2]])
    info = {"model_to_scan": int(ok1.sum()), "scan_to_model": int(ok2.sum()), "vertices": int(len(ids)),
            "median_mm": float(np.median(dist) * 1e3) if len(dist) else float("nan")}
    return ids, P[ids], Nn[ids], info


def _plane_targets(Y: np.ndarray, ids: np.ndarray, P: np.ndarray, N: np.ndarray, blend: float = 1.0) -> np.ndarray:
    """Targets between point-to-point (blend 0: the scan point) and point-to-plane (blend 1: the
    vertex projected on the scan point's tangent plane)."""
    y = Y[ids]
    plane = y - np.einsum("ij,ij->i", y - P, N)[:, None] * N
    return blend * plane + (1.0 - blend) * P


# ---------------------------------------------------------------------------------------------
# The entry point
# ---------------------------------------------------------------------------------------------


#: The correspondences' normal test by kind of scan (``CompletionSettings.normal_cos`` None). A
#: single depth image's per-pixel normals are noisy (Kinect v1 at 2.4 m: median 38 degrees from the
#: true normal), yet the stricter test gated out more wrong matches than right ones: 24 held-out
#: Kinect completions 32.0 -> 21.5 mm mean at 0.7 against 0.3 (docs/completion.md); on all-around
#: scans 0.7 turned two of 24 WBX fits into misses (11 -> 114 and 7.5 -> 81 mm), so they keep 0.3.
NORMAL_COS_SINGLE_VIEW = 0.7
NORMAL_COS_ALL_AROUND = 0.3


def normal_cos_for(settings: "CompletionSettings", normals: np.ndarray) -> float:
    """The normal test (cos) a fit uses on a scan with unit normals (p, 3): the setting when given,
    else by the kind of scan (:func:`scape_core.pose_search.is_single_view`)."""
    if settings.normal_cos is not None:
        return float(settings.normal_cos)
    from scape_core.pose_search import is_single_view

    return NORMAL_COS_SINGLE_VIEW if is_single_view(normals) else NORMAL_COS_ALL_AROUND


#: whole marker-free fits per scan by default (``CompletionSettings.restarts`` None): a single view's
#: fit hangs on near-ties of its search (2 of 29 448 normals turned toward the camera moved one
#: held-out Kinect case from 11.1 to 37.3 mm), so two seeds, the objective choosing, on the two
#: CPUs (24 held-out Kinect cases: 30.8 -> 23.8 mm); an all-around scan's fits are steadier (12
#: WBX cases: 7.2 mm either way) and keep one
RESTARTS_SINGLE_VIEW = 2
RESTARTS_ALL_AROUND = 1


def restarts_for(settings: "CompletionSettings", normals: np.ndarray) -> int:
    """Whole marker-free fits a scan with unit normals (p, 3) gets: the setting when given, else by
    the kind of scan (:func:`scape_core.pose_search.is_single_view`)."""
    if settings.restarts is not None:
        return int(settings.restarts)
    from scape_core.pose_search import is_single_view

    return RESTARTS_SINGLE_VIEW if is_single_view(normals) else RESTARTS_ALL_AROUND


def hop_parts_for(settings: "CompletionSettings", normals: np.ndarray) -> int:
    """Parts the marker-free continuation's part hop tries (:func:`_hop_parts`) for a scan with unit
    normals (p, 3): the setting when given, else by the kind of scan: 1 (the part with the most
    vertices) for a single view, 0 for an all-around scan, whose data decide every part's rotation
    (12 held-out WBX cases: no hop taken with 1 part, 4.66 -> 4.62 mm with 4 parts at 2-3 times
    the continuation's time)."""
    if settings.hop_parts is not None:
        return int(settings.hop_parts)
    from scape_core.pose_search import is_single_view

    return 1 if is_single_view(normals) else 0


def _check_scan(points: Any, normals: Any, sensor: Any = None) -> tuple[np.ndarray, np.ndarray] | None:
    """(points, unit normals) checked; normals estimated (outward, :mod:`scape_core.normals`) when
    None; with ``sensor`` (3,) m every normal is turned to face it."""
    if points is None:
        if normals is not None:
            raise InputError("scan normals given without scan points")
        if sensor is not None:
            raise InputError("a sensor position given without scan points")
        return None
    P = np.asarray(points, np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"scan points must be (k, 3), got {P.shape}")
    if not np.isfinite(P).all():
        raise InputError(f"scan has {int((~np.isfinite(P).all(1)).sum())} point(s) with NaN or infinite coordinates")
    if sensor is not None:
        sensor = np.asarray(sensor, np.float64)
        if sensor.shape != (3,) or not np.isfinite(sensor).all():
            raise InputError(f"sensor position must be 3 finite numbers (x, y, z in metres), got {sensor.tolist()}")
    from scape_core.normals import estimate_oriented_normals, face_towards

    if normals is None:
        return P, estimate_oriented_normals(P, sensor=sensor)
    N = np.asarray(normals, np.float64)
    if N.shape != P.shape:
        raise InputError(f"scan normals must match the points ({P.shape}), got {N.shape}")
    if not np.isfinite(N).all():
        raise InputError("scan normals contain NaN or infinite values")
    N = N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
    return P, (face_towards(N, P, sensor) if sensor is not None else N)


def complete(
    model: Any,
    markers: Mapping[str, Any] | None = None,
    scan_points: np.ndarray | None = None,
    scan_normals: np.ndarray | None = None,
    *,
    marker_map: Mapping[str, int] | None = None,
    init: CompletionState | None = None,
    fixed_shape: np.ndarray | None = None,
    pose_candidates: np.ndarray | None = None,
    sensor_position: np.ndarray | None = None,
    settings: CompletionSettings = CompletionSettings(),
) -> Completion:
    """Complete a full mesh from ``markers`` (name -> (3,) m) and/or a scan (``scan_points``
    (k, 3) m, ``scan_normals`` (k, 3) unit, pointing out of the body, towards the sensor).

    Without ``scan_normals`` they are estimated from the points and oriented outward
    (:func:`scape_core.normals.estimate_oriented_normals`); ``sensor_position`` (3,) m, where
    known (a depth image in camera coordinates: the origin), turns every normal, given or
    estimated, to face it. ``diagnostics["scan_normals"]`` says which.

    ``model``: a ScapeModel (with or without a shape model: without one, or with
    ``fixed_shape``, the shape is not fitted). ``marker_map`` name -> template vertex id
    (default: the model's stored map). ``init``: start from this state (skips the
    initialisation). ``fixed_shape`` (d,): hold beta fixed (e.g. zeros = the mean shape; an
    animation's subject). Raises InputError on unknown marker names, NaNs, too few markers or a
    scan too small to use; weak data gives a completed mesh with ``low_confidence`` set and
    ``warnings`` saying why (see the module docstring for the method); the final result's
    warnings are logged once (not those of the retried or continued fits inside it).
    """
    source = None
    if scan_points is not None:
        source = "given" if scan_normals is not None else "estimated"
        if sensor_position is not None:
            source += ", facing the sensor"
    scan = _check_scan(scan_points, scan_normals, sensor_position)   # estimated once, for every fit below
    free_space = None
    if scan is not None and sensor_position is not None and settings.free_space:
        from scape_core.pose_search import is_single_view

        if is_single_view(scan[1]):
            from scape_core.free_space import FreeSpaceMap

            try:
                free_space = FreeSpaceMap(scan[0], np.asarray(sensor_position, np.float64))
            except ValueError as exc:
                raise InputError(f"sensor position {np.asarray(sensor_position).tolist()}: {exc}") from None
    if scan is not None and init is None and not markers and restarts_for(settings, scan[1]) > 1:
        result = _best_of_restarts(model, scan, marker_map, fixed_shape, pose_candidates, settings, free_space)
    else:
        result = _fit(model, markers, *(scan if scan is not None else (None, None)), marker_map=marker_map,
                      init=init, fixed_shape=fixed_shape, pose_candidates=pose_candidates, settings=settings,
                      free_space=free_space)
    if source is not None:
        result.diagnostics["scan_normals"] = source
    for w_ in result.warnings:
        log.warning("completion: %s", w_)
    return result


def _best_of_restarts(model: Any, scan: tuple[np.ndarray, np.ndarray], marker_map, fixed_shape, pose_candidates,
                      s: CompletionSettings, free_space: Any) -> Completion:
    """``s.restarts`` marker-free fits of one scan with seeds s.seed, s.seed + 1, ...; the one with
    the lowest :func:`completion_objective` wins. The fits run in forked worker processes
    (``restart_workers``) where the platform forks, else one after the other; a fit that finishes
    first leaves its CPU to the others (``fork_map(share=True)``). The part hop
    (:func:`_hop_parts`) runs once, on the winner, its refits on the CPUs the fits used. The
    winner's diagnostics gain ``restarts`` (per fit: seed, objective, truncated scan -> mesh
    distance, warnings, seconds, chosen) and ``seconds`` becomes the wall time of them all."""
    t0 = time.perf_counter()
    seeds = [s.seed + k for k in range(restarts_for(s, scan[1]))]
    P, N = scan
    s_fit = replace(s, hop_parts=0)                        # the hop comes after the choice

    def fit(seed: int) -> Completion:
        return _fit(model, None, P, N, marker_map=marker_map, init=None, fixed_shape=fixed_shape,
                    pose_candidates=pose_candidates, settings=replace(s_fit, seed=seed), free_space=free_space)

    # share: a fit that finishes first leaves its CPU to the others (their retries, their searches)
    fits = fork_map(fit, [(k,) for k in seeds], s.restart_workers, share=True)
    objs = [completion_objective(model, c, P, N, settings=s)["total"] for c in fits]
    k = int(np.argmin(objs))
    best = fits[k]
    diag = dict(best.diagnostics)
    log = best.log
    n_hop = hop_parts_for(s, N)
    if n_hop > 0 and s.gauss_newton_iterations > 0 and s.refine_rounds > 0 and not diag.get("stopped_at_a_tail"):
        tree = cKDTree(P)
        s_hop = _hop_settings(s, best)
        hopped, hop = _hop_parts(best, model, P, N, n_hop, s, lambda st: _fit(
            model, None, P, N, marker_map=marker_map, init=st, fixed_shape=fixed_shape, pose_candidates=pose_candidates,
            settings=s_hop, scan_tree=tree, free_space=free_space))
        if hop["accepted"]:
            hd = hopped.diagnostics
            kept = _standing_warnings(diag)
            diag.update({key: hd[key] for key in hd if key not in (
                "init", "init_info", "seconds_init", "retries", "retried_from", "rounds_continued", "extrapolations",
                "stopped_at_a_tail", "before_continuing", "scan_normals")})
            diag["warnings"] = list(hd["warnings"]) + kept
            diag["low_confidence"] = bool(hd["low_confidence"] or kept)
            n0 = len(best.log)
            log = best.log + tuple({**r, "iteration": r["iteration"] + n0, "stage": "part hop: " + r["stage"]}
                                   for r in hopped.log)
            diag["iterations"] = len(log)
            best = hopped
        diag["part_hop"] = hop
    diag["restarts"] = [{"seed": sd, "objective": o, "scan_to_model_truncated_mm": c.diagnostics["scan_to_model_truncated_mm"],
                         "low_confidence": c.low_confidence, "seconds": c.diagnostics["seconds"], "chosen": i == k}
                        for i, (sd, o, c) in enumerate(zip(seeds, objs, fits))]
    diag["seconds"] = time.perf_counter() - t0
    return replace(best, diagnostics=diag, log=log)


def completion_objective(model: Any, completion: Completion, scan_points: Any = None, scan_normals: Any = None,
                         markers: Mapping[str, Any] | None = None, marker_map: Mapping[str, int] | None = None,
                         settings: CompletionSettings | None = None, gate: float = 0.02) -> dict[str, float]:
    """The completion objective of one result on a fixed footing, to compare completions of the
    same data (e.g. fits from different starts).

    The energy a fit logs (``diagnostics["energy"]``) counts only the correspondences that fit
    accepted, so a fit that leaves more of the scan unmatched can log less. Here every scan point
    counts: its point-to-plane distance to the nearest vertex (that vertex's normal; a point whose
    normal disagrees, cos <= :func:`normal_cos_for`, counts as ``gate``), truncated at ``gate`` (m), squared,
    times ``scan_weight`` and ``scan_subsample`` / (number of points) (so its scale matches the
    fit's own data term). With the deformation E_H of the mesh given its part rotations and shape,
    the shape prior lambda ||beta||^2, the pose prior as the rotation step weighs it (``pose_prior``
    x ``marker_weight``) and the markers' ``marker_weight`` ||y_l - z_l||^2. Returns the terms
    (m^2) and their ``total``; lower is better. scan_points / scan_normals (p, 3) m."""
    s = settings or CompletionSettings()
    if not (isinstance(gate, (int, float)) and np.isfinite(gate) and gate > 0):
        raise InputError(f"completion objective: gate must be a positive number of metres, got {gate!r}")
    mdl = _Model(model, None)
    R = np.asarray(completion.part_rotations, np.float64)
    Y = np.asarray(completion.vertices, np.float64)
    beta = None if completion.shape is None or mdl.mu is None else np.asarray(completion.shape, np.float64)
    e = mdl.edges_fixed(R, mdl.unrotated(R), beta)
    prior = pose_prior_from_model(model) if s.pose_prior > 0 else None
    ids, Z = np.zeros(0, np.int64), np.zeros((0, 3))
    if markers:
        mm = dict(marker_map) if marker_map is not None else marker_map_from_model(model)
        ids, Z, _ = _marker_arrays(markers, mm, model.n_vertices)
    return _objective_terms(model, R, Y, beta, e, _check_scan(scan_points, scan_normals), ids, Z, prior, s, gate)


def _objective_terms(model: Any, R: np.ndarray, Y: np.ndarray, beta: np.ndarray | None, e: np.ndarray,
                     scan: tuple[np.ndarray, np.ndarray] | None, ids: np.ndarray, Z: np.ndarray,
                     prior: PosePrior | None, s: CompletionSettings, gate: float) -> dict[str, float]:
    """The terms of :func:`completion_objective` for mesh Y (n, 3) at part rotations R, shape beta,
    the model's edges at them e (m, 2, 3) (R S(beta) Q(R) v_hat), a checked scan (P, N) or None,
    markers Z (k, 3) on vertices ids, the pose prior (or None)."""
    r = model.solver.edges_of(Y) - e
    out = {"deformation": float((r * r).sum()),
           "shape_prior": 0.0 if beta is None else float(s.shape_prior * beta @ beta),
           "pose_prior": 0.0, "scan": 0.0, "markers": 0.0}
    if prior is not None:
        out["pose_prior"] = float(s.pose_prior * s.marker_weight * prior.squared_distances(R, model.part_parent).sum())
    if scan is not None:
        P, N = scan
        NY = _vertex_normals(Y, model.faces)
        _, i = cKDTree(Y).query(P, k=1)
        d = np.abs(np.einsum("ij,ij->i", P - Y[i], NY[i]))
        d = np.where(np.einsum("ij,ij->i", NY[i], N) > normal_cos_for(s, N), np.minimum(d, gate), gate)
        out["scan"] = float(s.scan_weight * (d @ d) * min(1.0, s.scan_subsample / len(P)))
    if len(ids):
        out["markers"] = float(s.marker_weight * ((Y[ids] - Z) ** 2).sum())
    out["total"] = float(sum(out.values()))
    return out


def _fit(model: Any, markers: Mapping[str, Any] | None, scan_points: np.ndarray | None,
         scan_normals: np.ndarray | None, *, marker_map: Mapping[str, int] | None, init: CompletionState | None,
         fixed_shape: np.ndarray | None, pose_candidates: np.ndarray | None, settings: CompletionSettings,
         scan_tree: cKDTree | None = None, free_space: Any = None) -> Completion:
    """:func:`complete` without logging its warnings (the retry and the continuation call it);
    ``free_space``: the scan's :class:`~scape_core.free_space.FreeSpaceMap` (a single view with a
    known sensor position), or None.
    ``scan_tree``: a k-d tree of ``scan_points`` already built (the retry and the continuation
    refit the same scan many times; an all-around scan's tree takes about 0.15 s to build)."""
    t_start = time.perf_counter()
    s = settings
    n = model.n_vertices
    warnings: list[str] = []
    mm = dict(marker_map) if marker_map is not None else marker_map_from_model(model)
    if marker_map is not None:
        mm = validate_marker_map(mm, n)
    m_ids, Zm, m_names = _marker_arrays(markers, mm, n)
    scan = _check_scan(scan_points, scan_normals)
    if scan is not None and len(m_ids) and s.scan_marker_weight is not None:
        s = replace(s, marker_weight=s.scan_marker_weight)      # markers beside a scan weigh less
    if scan is None and len(m_ids) == 0:
        raise InputError("nothing to complete from: give markers and/or a scan")
    if scan is None and len(m_ids) < s.min_markers:
        raise InputError(f"{len(m_ids)} marker(s): markers-only completion needs at least {s.min_markers}")
    if scan is not None and len(scan[0]) < 100:
        raise InputError(f"the scan has {len(scan[0])} points: too few to complete a body from (at least 100)")
    if fixed_shape is not None:
        fixed_shape = np.asarray(fixed_shape, np.float64).reshape(-1)
        if not model.has_shape_model:
            raise InputError("fixed_shape given but the model has no shape model")
        if len(fixed_shape) != len(model.shape_basis) or not np.isfinite(fixed_shape).all():
            raise InputError(f"fixed_shape must be {len(model.shape_basis)} finite coefficients")
    if not model.has_shape_model:
        warnings.append("the model has no shape space (learned from one person): the template's body shape is used")
    mdl = _Model(model, fixed_shape)
    free_shape = model.has_shape_model and fixed_shape is None
    prob = _Problem(mdl, s.shape_prior, free_shape)
    prob_fixed = _Problem(mdl, s.shape_prior, False)
    beta = None if not model.has_shape_model else (fixed_shape.copy() if fixed_shape is not None
                                                   else np.zeros(mdl.d))
    diag: dict[str, Any] = {"n_markers": int(len(m_ids)), "n_scan_points": 0 if scan is None else int(len(scan[0])),
                            "shape_fitted": bool(prob.free)}
    it_log: list[dict] = []
    base_solver = model.solver

    pose_prior = pose_prior_from_model(model) if s.pose_prior > 0 else None
    diag["pose_prior"] = pose_prior is not None

    # ---- initialisation --------------------------------------------------------------
    t0 = time.perf_counter()
    tree = None
    runner_up = search_from = None
    if scan is not None:
        P, N = scan
        tree = scan_tree if scan_tree is not None else cKDTree(P)
        cos_min = normal_cos_for(s, N)
        diag["normal_cos"] = cos_min
        rng = np.random.default_rng(s.seed)
        sub = np.arange(len(P)) if len(P) <= s.scan_subsample else np.sort(rng.choice(len(P), s.scan_subsample, replace=False))
    if init is not None:
        R = np.asarray(init.part_rotations, np.float64)
        if R.shape != (model.n_parts, 3, 3):
            raise InputError(f"init part rotations must be ({model.n_parts}, 3, 3), got {R.shape}")
        if init.shape is not None and beta is not None and fixed_shape is None:
            beta = np.asarray(init.shape, np.float64).copy()
        Y = model.synthesize(R, beta if model.has_shape_model else None,
                             translation=np.asarray(init.translation, np.float64))
        diag["init"] = "given"
    elif len(m_ids):
        R = init_from_markers(model, m_ids, Zm, prior=pose_prior)
        Y = None
        diag["init"] = "markers"
    else:
        pc = pose_candidates if pose_candidates is not None else pose_candidates_from_model(model)
        if len(P) > s.init_points:                 # the coarse search needs far fewer points than the fit
            keep = np.sort(rng.choice(len(P), s.init_points, replace=False))
            Pi, Ni, tree_i = P[keep], N[keep], cKDTree(P[keep])
        else:
            Pi, Ni, tree_i = P, N, tree
        R, Y, info = init_from_scan(model, Pi, Ni, tree_i, s.headings, s.seed, pc, beta, s.limb_search, s.init_method,
                                    size_shape=s.init_shape_from_size and prob.free,
                                    learned_prior=pose_prior is not None,
                                    fallback_above_mm=s.init_fallback_above * 1e3,
                                    free_space=free_space, free_space_weight=s.free_space_weight)
        runner_up = info.pop("_runner_up", None)
        search_from = info.pop("_search_from", None)
        if info.get("init_shape") is not None:
            beta = np.asarray(info["init_shape"], np.float64)
        if info["rigid_score_mm"] > s.init_score_warn * 1e3:
            warnings.append(f"the automatic initialisation found no pose that explains the scan well (score "
                            f"{info['rigid_score_mm']:.0f} mm): the pose is likely wrong; give a few markers")
        diag["init"] = "scan"
        diag["init_info"] = info
    diag["seconds_init"] = time.perf_counter() - t0

    tree_order = _tree_order(model)

    def step(solver, ids, w, Z, R, beta_prev, it, stage, free=True, marker_w=s.marker_weight):
        u = mdl.unrotated(R)
        if free:
            Y, b, E = prob.solve_b(solver, R, ids, w, Z, u, beta_prev)
        else:
            Y, _, E = prob_fixed.solve_b(solver, R, ids, w, Z, u, beta_prev)
            b = beta_prev
        S = mdl.S(b)
        a = u if S is None else edges_from_transforms(S, u)
        R = _part_rotations_from_edges(Y, a, mdl.F, mdl.parts, mdl.L, tree_order, model.part_parent,
                                       pose_prior, s.pose_prior * marker_w, s.template_pose_prior)
        res = np.linalg.norm(Y[ids] - Z, axis=1) if len(ids) else np.zeros(0)
        it_log.append({"iteration": it, "stage": stage, "energy": E,
                       "constraint_rms_mm": float(np.sqrt((res ** 2).mean()) * 1e3) if len(res) else 0.0,
                       "seconds": time.perf_counter() - t_start})
        return Y, b, R, E

    def fit_markers(R, beta, it):
        """Markers alone: a pose phase (shape held, stiff markers, one solve per step), then the
        joint pose + shape phase with the marker weight w_Z; one factorization per phase."""
        E_prev = np.inf
        w = np.full(len(m_ids), s.pose_marker_weight)
        solver = base_solver.with_points(m_ids, w)
        for _ in range(s.pose_iterations):
            Y, _, R, E = step(solver, m_ids, w, Zm, R, beta, it, "markers: pose", free=False,
                              marker_w=s.pose_marker_weight)
            it += 1
            if abs(E_prev - E) <= s.tolerance * max(abs(E), 1e-30):
                break
            E_prev = E
        w = np.full(len(m_ids), s.marker_weight)
        solver = base_solver.with_points(m_ids, w) if s.marker_weight != s.pose_marker_weight else solver
        E_prev = np.inf
        converged = False
        for _ in range(s.max_iterations):
            Y, b, R, E = step(solver, m_ids, w, Zm, R, beta, it, "markers: pose + shape")
            it += 1
            if b is not None:
                beta = b
            if abs(E_prev - E) <= s.tolerance * max(abs(E), 1e-30):
                converged = True
                break
            E_prev = E
        return Y, R, beta, it, converged

    it = 0
    E_prev = np.inf
    converged = False
    if scan is None:
        Y, R, beta, it, converged = fit_markers(R, beta, it)
    else:
        if Y is None:  # markers + scan: first fit the markers alone (the pose above all)
            Y, R, beta, it, _ = fit_markers(R, beta, it)
        max_d = s.max_distance
        info = {}
        if s.gauss_newton_iterations > 0 and init is not None:
            Y, R, beta, max_d = _gauss_newton_stage(mdl, prob, R, beta, Y, P, N, tree, sub, max_d, cos_min,
                                                    m_ids, Zm, pose_prior, s, diag)
        calm = 0                    # rounds in a row that met the convergence test
        rounds = s.correspondence_rounds
        if len(m_ids) and init is None and s.marker_scan_rounds is not None and s.gauss_newton_iterations > 0 \
                and s.refine_rounds > 0:
            rounds = s.marker_scan_rounds   # the markers set the pose; the continuation's Gauss-Newton does the rest
        for rnd in range(rounds):
            NY = _vertex_normals(Y, mdl.F)
            c_ids, cP, cN, info = _correspondences(Y, NY, P, N, tree, sub, max_d, cos_min)
            if len(c_ids) < 30:
                raise InputError(f"the scan matches only {len(c_ids)} model vertices: it covers almost nothing "
                                 "of the body (or is far from where the model can reach)")
            ids = np.concatenate([c_ids, m_ids])
            w = np.concatenate([np.full(len(c_ids), s.scan_weight), np.full(len(m_ids), s.marker_weight)])
            solver = base_solver.with_points(ids, w)
            for inner in range(s.inner_iterations):
                Z = np.concatenate([_plane_targets(Y, c_ids, cP, cN, s.plane_blend), Zm]) if len(m_ids) \
                    else _plane_targets(Y, c_ids, cP, cN, s.plane_blend)
                Y, b, R, E = step(solver, ids, w, Z, R, beta, it, f"scan round {rnd}",
                                  free=inner == 0 or not s.shape_first_step_only)
                beta = b if b is not None else beta
                it += 1
            it_log[-1]["correspondences"] = info
            calm = calm + 1 if rnd and abs(E_prev - E) <= s.tolerance * max(abs(E), 1e-30) * 10 else 0
            if calm >= s.converged_rounds:
                converged = True
                break
            E_prev = E
            if np.isfinite(info["median_mm"]):
                max_d = max(s.min_distance, min(max_d, s.outlier_factor * info["median_mm"] * 1e-3))
        # final coverage and residual
        NY = _vertex_normals(Y, mdl.F)
        c_ids, _, _, info = _correspondences(Y, NY, P, N, tree, sub, max_d, cos_min)
        cov = len(c_ids) / n
        dist, _ = cKDTree(Y).query(P, k=1, workers=-1 if len(P) > 50000 else 1)   # exact either way
        med, p95 = float(np.median(dist)), float(np.percentile(dist, 95))
        tail = p95 / max(med, 1e-12)
        unexplained = med > 0.02 or (tail > s.unexplained_ratio and p95 > s.unexplained_distance)
        void = _model_void(Y, mdl.F, P, N, tree, s.void_distance)
        in_void = bool(s.void_area > 0 and void is not None and void["area_fraction"] > s.void_area)
        fs_area = None
        if free_space is not None:
            from scape_core.pose_search import _vertex_areas

            fs_area = free_space.area_fraction(Y, _vertex_areas(Y, mdl.F), above=0.01, normals=NY)
        in_free = bool(s.free_space_area > 0 and fs_area is not None and fs_area > s.free_space_area)
        diag.update({"coverage": cov, "scan_to_model_median_mm": med * 1e3, "scan_to_model_p95_mm": p95 * 1e3,
                     "scan_to_model_tail_ratio": tail, "scan_unexplained": bool(unexplained),
                     "scan_to_model_truncated_mm": float(np.minimum(dist, TRUNCATE_M).mean() * 1e3),
                     "model_in_void": bool(in_void), "model_in_free_space": in_free,
                     "model_free_space_area_fraction": fs_area,
                     "model_void_area_fraction": None if void is None else void["area_fraction"],
                     "model_to_scan_truncated_mm": None if void is None else void["truncated_mm"],
                     "final_max_distance_m": max_d, "correspondences": info})
        if cov < s.min_coverage:
            warnings.append(f"the scan constrains only {100 * cov:.1f} % of the model's vertices: most of the body "
                            "is the model's guess")
        if med > 0.02:
            warnings.append(f"the scan is poorly explained (median distance {med * 1e3:.0f} mm): "
                            "pose or alignment may be wrong")
        elif tail > s.unexplained_ratio and p95 > s.unexplained_distance:
            # a correct fit leaves a unimodal distance distribution (noise and vertex spacing);
            # a limb placed where the scan has none leaves that part of the scan far away
            warnings.append(f"part of the scan is far from the completed body (95th percentile distance "
                            f"{p95 * 1e3:.0f} mm, {tail:.1f} x the median): a limb is likely misplaced, "
                            "or the scan holds points that are not the body")
        if in_free:
            warnings.append(f"part of the completed body lies where the depth camera saw empty space "
                            f"({100 * fs_area:.2f} % of its area over 1 cm in front of the measured surface or "
                            "outside the silhouette): a limb is likely misplaced")
        if in_void:
            warnings.append(f"part of the completed body lies where the all-around scan has no data "
                            f"({100 * void['area_fraction']:.1f} % of its area over {s.void_distance * 1e3:.0f} mm "
                            "from the scan inside the scanned volume): a limb is likely misplaced")
    # final synthesis is Y itself; residuals
    if len(m_ids):
        r = np.linalg.norm(Y[m_ids] - Zm, axis=1)
        diag["marker_residual_mm"] = {"mean": float(r.mean() * 1e3), "max": float(r.max() * 1e3)}
        if r.mean() > 0.03:
            warnings.append(f"markers are poorly explained (mean residual {r.mean() * 1e3:.0f} mm)")
        vp = _vertex_parts(model)
        seen = np.bincount(vp[m_ids], minlength=model.n_parts)
        if scan is None and (seen == 0).any():
            diag["parts_without_markers"] = [int(x) for x in np.flatnonzero(seen == 0)]
    if scan is None and len(m_ids) < 10:
        warnings.append(f"only {len(m_ids)} markers: the pose and shape are weakly determined")
    if beta is not None and prob.free and np.abs(beta).max() > 4.0:
        warnings.append(f"shape coefficients up to {np.abs(beta).max():.1f} standard deviations: unusual body or bad data")
    diag.update({"iterations": len(it_log), "converged": converged, "energy": float(it_log[-1]["energy"]),
                 "seconds": time.perf_counter() - t_start, "warnings": warnings,
                 "low_confidence": bool(warnings and any(not w_.startswith("the model has no shape") for w_ in warnings))})
    result = Completion(Y, R, model.skeleton.joint_twists(R), None if beta is None else np.asarray(beta),
                        Y.mean(axis=0), diag, tuple(it_log))
    if scan is not None and not len(m_ids) and init is None and runner_up is not None \
            and _misfit(diag) and (s.retry_runners_up > 0 or s.retry_search_from_fit):
        starts = [(f"runner-up {k}", (lambda k=k: runner_up(k)))
                  for k in range(min(s.retry_runners_up, diag["init_info"]["runners_up"]))]
        search_again = search_from if s.retry_search_from_fit else None
        if starts or search_again is not None:
            result = _retry_from_other_starts(result, starts, model, scan, marker_map, fixed_shape,
                                              pose_candidates, s, t_start, search_from=search_again,
                                              scan_tree=tree, free_space=free_space)
    # a marker-free fit is continued even when it met the convergence test: point-to-plane
    # correspondences let limbs slide home only a little per round, so the energy flattens long
    # before the pose stops moving; with the Gauss-Newton stage every self-initialised scan fit is
    # continued (it begins the continuation), without it a fit with markers only if it hit the cap
    if scan is not None and init is None and s.refine_rounds > 0 \
            and (not result.diagnostics["converged"] or not len(m_ids) or s.gauss_newton_iterations > 0):
        result = _continue_fit(result, model, markers, scan, marker_map, fixed_shape, pose_candidates, s, t_start,
                               scan_tree=tree, free_space=free_space)
    return result


def _gauss_newton_stage(mdl, prob, R, beta, Y, P, N, tree, sub, max_d, cos_min, m_ids, Zm, pose_prior,
                        s: "CompletionSettings", diag: dict):
    """Levenberg-Marquardt on the model's part rotations, shape and translation together
    (:mod:`scape_core.pose_gn`) before the alternation's rounds, with the rounds' correspondences
    and distance gate (shrunk to ``outlier_factor`` x the median each iteration). Returns the model
    mesh, R, beta and the gate; records ``diagnostics["gauss_newton"]``."""
    from scape_core.pose_gn import gauss_newton_fit

    t0 = time.perf_counter()
    gate = [max_d]

    def pairs(Yx):
        ids, cP, cN, info = _correspondences(Yx, _vertex_normals(Yx, mdl.F), P, N, tree, sub, gate[0], cos_min)
        if np.isfinite(info["median_mm"]):
            gate[0] = max(s.min_distance, min(gate[0], s.outlier_factor * info["median_mm"] * 1e-3))
        return ids, cP, cN

    res = gauss_newton_fit(mdl, R, beta, Y.mean(axis=0), pairs, scan_weight=s.scan_weight,
                           shape_prior=s.shape_prior, free_shape=prob.free, marker_ids=m_ids, markers=Zm,
                           marker_weight=s.marker_weight, prior=pose_prior,
                           prior_weight=s.pose_prior * s.marker_weight, iterations=s.gauss_newton_iterations)
    diag["gauss_newton"] = {"iterations": len(res.log), "seconds": time.perf_counter() - t0,
                            "energy": [r["energy"] for r in res.log],
                            "accepted": sum(r["accepted"] for r in res.log)}
    if not any(r["accepted"] for r in res.log):
        return Y, R, beta, max_d
    return res.Y, res.R, (res.beta if res.beta is not None else beta), gate[0]


def _continue_fit(first: Completion, model: Any, markers, scan, marker_map, fixed_shape, pose_candidates,
                  s: CompletionSettings, t_start: float, scan_tree: cKDTree | None = None,
                  free_space: Any = None) -> Completion:
    """A scan fit continued from its pose, shape and last distance gate for up to
    ``s.refine_rounds`` more rounds (limbs slide home only part of the way per round), with the
    tighter ``refine_tolerance`` held for 3 rounds in a row and the shape refitted once per round.

    The rounds go in chunks of ``s.refine_chunk``; the pose drifts the same way chunk after chunk,
    so every second chunk starts from the state extrapolated from the two before (each part
    rotation, the shape and the translation moved ``s.refine_extrapolation`` times the last chunk's
    change further); a chunk that ends explaining the scan worse (truncated scan -> mesh distance)
    than the fit it jumped from is run again from that fit. A chunk that leaves part of the scan
    unexplained (the tail test) after a fit that did not ends the continuation, and is not taken
    (``diagnostics["stopped_at_a_tail"]``). Diagnostics and warnings are the last chunk's, with the
    first fit's initialisation and retry records; the log holds every fit."""
    P, N = scan
    fd = first.diagnostics
    chunk = s.refine_chunk if s.refine_chunk > 0 else s.refine_rounds
    logs: list[dict] = []
    c, prev = first, None
    done = extrapolated = rejected = 0
    stopped = False
    gn_record = None

    def run(state: CompletionState, settings: CompletionSettings) -> Completion:
        return _fit(model, markers, P, N, marker_map=marker_map, init=state, fixed_shape=fixed_shape,
                    pose_candidates=pose_candidates, settings=settings, scan_tree=scan_tree, free_space=free_space)

    while done < s.refine_rounds:
        s_more = replace(s, correspondence_rounds=min(chunk, s.refine_rounds - done), refine_rounds=0,
                         retry_runners_up=0, retry_search_from_fit=False,
                         gauss_newton_iterations=s.gauss_newton_iterations if done == 0 else 0,
                         max_distance=max(c.diagnostics["final_max_distance_m"], s.min_distance),
                         tolerance=min(s.tolerance, s.refine_tolerance), shape_first_step_only=True,
                         converged_rounds=max(s.converged_rounds, 3))
        jump = None
        if prev is not None and s.refine_extrapolation > 0:
            jump = _extrapolate_state(prev.state, c.state, s.refine_extrapolation)
        nxt = run(jump if jump is not None else c.state, s_more)
        if jump is not None:
            if nxt.diagnostics["scan_to_model_truncated_mm"] > c.diagnostics["scan_to_model_truncated_mm"]:
                nxt = run(c.state, s_more)  # the jump made the fit worse: this chunk again from where it was
                rejected += 1
            else:
                extrapolated += 1
            prev = None
        else:
            # a chunk that began with the Gauss-Newton stage moved far in one go: no drift to extrapolate
            prev = None if s_more.gauss_newton_iterations else c
        if _misfit(nxt.diagnostics) and not _misfit(c.diagnostics):
            stopped = True              # refining must not misplace a limb (the scan or body tests): keep c
            break
        if "gauss_newton" in nxt.diagnostics:
            gn_record = nxt.diagnostics["gauss_newton"]
        n0 = len(first.log) + len(logs)
        logs.extend({**r, "iteration": r["iteration"] + n0, "stage": "continued: " + r["stage"]} for r in nxt.log)
        done += s_more.correspondence_rounds
        c = nxt
        if c.diagnostics["converged"]:
            break
    hop = None
    n_hop = hop_parts_for(s, N)
    if n_hop > 0 and s.gauss_newton_iterations > 0 and not markers and not stopped:
        s_hop = _hop_settings(s, c)
        c, hop = _hop_parts(c, model, P, N, n_hop, s, lambda st: run(st, s_hop))
        if hop["accepted"]:
            n0 = len(first.log) + len(logs)
            logs.extend({**r, "iteration": r["iteration"] + n0, "stage": "part hop: " + r["stage"]} for r in c.log)
            gn_record = c.diagnostics.get("gauss_newton", gn_record)
    diag = dict(c.diagnostics)
    for k in ("init", "init_info", "seconds_init", "retries", "retried_from"):
        if k in fd:
            diag[k] = fd[k]
    diag.update({"iterations": len(first.log) + len(logs), "rounds_continued": len(logs), "part_hop": hop,
                 "extrapolations": {"kept": extrapolated, "undone": rejected}, "stopped_at_a_tail": stopped,
                 "gauss_newton": gn_record,
                 "seconds": time.perf_counter() - t_start,
                 "before_continuing": {k: fd[k] for k in ("scan_to_model_truncated_mm", "scan_to_model_tail_ratio",
                                                          "scan_to_model_p95_mm", "energy")}})
    # the initialisation's and the retry's verdicts still stand
    kept = _standing_warnings(fd)
    diag["warnings"] = list(c.diagnostics["warnings"]) + kept
    diag["low_confidence"] = bool(c.diagnostics["low_confidence"] or kept)
    return replace(c, diagnostics=diag, log=first.log + tuple(logs))


def _hop_parts(c: Completion, model: Any, P: np.ndarray, N: np.ndarray, n_parts: int, s: CompletionSettings,
               refit: Any) -> tuple[Completion, dict]:
    """Try the ``n_parts`` parts with the most vertices turned out of the fit's basin.

    A part whose data decide its rotation only weakly (a head seen from the front: a round shape
    whose face is a few mm of relief in the sensor's noise) can sit 10-25 degrees off in a shallow
    basin of the fit, which neither the alternation nor the Gauss-Newton stage leaves. Each part
    alone (its children keep their rotations) is turned by +-each of ``s.hop_angles_deg`` about
    the world x, y and z axes (its rotation premultiplied; the synthesis keeps the mesh joined at
    its joints), and every candidate is refitted (``refit``: a function of a
    :class:`CompletionState`, a short Gauss-Newton stage and one round from it), in forked worker
    processes (``s.restart_workers``; one after the other inside a worker already). A candidate
    turned alone, before its refit, ranks poorly even where its refit wins: the neck and the
    shape settle around the new head (docs/completion.md, "Twenty-fifth session"). The refit
    with the lowest :func:`completion_objective` on the whole scan among those that leave no scan
    tail or void the fit did not replaces the fit when it scores lower than the fit. Returns (the
    completion, a record: parts, candidates tried, per candidate its part / axis / angle,
    objective change against the fit, misfit and whether it was taken (best first), accepted,
    seconds)."""

    t0 = time.perf_counter()
    counts = np.bincount(_vertex_parts(model), minlength=model.n_parts)
    parts = [int(p) for p in np.argsort(-counts, kind="stable")[:n_parts]]
    R0 = np.asarray(c.part_rotations, np.float64)
    cands = []
    for part in parts:
        for ax in range(3):
            for a in s.hop_angles_deg:
                for sgn in (1.0, -1.0):
                    R = R0.copy()
                    R[part] = rotation_from_twist(np.radians(sgn * a) * np.eye(3)[ax]) @ R0[part]
                    cands.append(({"part": part, "axis": "xyz"[ax], "angle_deg": sgn * a}, R))

    def one(i: int) -> tuple[Completion, float]:
        nxt = refit(CompletionState(cands[i][1], c.shape, c.translation))
        return nxt, float(completion_objective(model, nxt, P, N, settings=s)["total"])

    results = fork_map(one, [(i,) for i in range(len(cands))], s.restart_workers)
    o_c = float(completion_objective(model, c, P, N, settings=s)["total"])
    was_misfit = _misfit(c.diagnostics)
    rows = []
    for (info, _), (nxt, o_n) in zip(cands, results):
        rows.append({**info, "objective_change": o_n - o_c,
                     "misfit": bool(_misfit(nxt.diagnostics) and not was_misfit), "accepted": False})
    order = sorted(range(len(rows)), key=lambda i: rows[i]["objective_change"])
    record = {"parts": parts, "candidates": len(cands), "accepted": False, "refits": [rows[i] for i in order]}
    best = next((i for i in order if not rows[i]["misfit"]), None)
    if best is not None and rows[best]["objective_change"] < 0:
        rows[best]["accepted"] = record["accepted"] = True
        c = results[best][0]
    record["seconds"] = time.perf_counter() - t0
    return c, record


def _standing_warnings(d: dict) -> list[str]:
    """The warnings of a fit's initialisation and retry (no start explained the scan, the search
    found no good pose): they still stand after the fit is refined from its state."""
    return [w for w in d["warnings"] if w.startswith(("no other start", "the automatic initialisation"))]


def _hop_settings(s: CompletionSettings, c: Completion) -> CompletionSettings:
    """The part hop's refit: ``hop_gauss_newton_iterations`` Gauss-Newton iterations and one
    round from the candidate, gated as the converged fit ``c`` was."""
    return replace(s, correspondence_rounds=1, refine_rounds=0, retry_runners_up=0, retry_search_from_fit=False,
                   max_distance=max(c.diagnostics["final_max_distance_m"], s.min_distance),
                   tolerance=min(s.tolerance, s.refine_tolerance), shape_first_step_only=True,
                   converged_rounds=max(s.converged_rounds, 3), gauss_newton_iterations=s.hop_gauss_newton_iterations)


def _extrapolate_state(a: CompletionState, b: CompletionState, factor: float) -> CompletionState:
    """State b moved ``factor`` times its change from a further: each part rotation R_b becomes
    exp(factor log(R_b R_a^T)) R_b; the shape and the translation move linearly."""
    D = np.einsum("lab,lcb->lac", b.part_rotations, a.part_rotations)            # R_b R_a^T
    R = rotation_from_twist(factor * twist(D)) @ b.part_rotations
    shape = None if b.shape is None else b.shape + factor * (b.shape - a.shape)
    return CompletionState(R, shape, b.translation + factor * (b.translation - a.translation))


#: cap (m) of the scan -> mesh distance averaged to compare fits of one scan from different starts
TRUNCATE_M = 0.08


def _model_void(Y: np.ndarray, F: np.ndarray, P: np.ndarray, N: np.ndarray, tree: cKDTree,
                void_distance: float = 0.10, margin: float = 0.02) -> dict | None:
    """How much of a completed mesh lies where an *all-around* scan has no data; None for a
    single view (its far side is unseen by design).

    Y (n, 3) m, F (m, 3) the completed mesh; P, N (p, 3) the scan and its normals; tree: a k-d
    tree of P. Only vertices inside the scan's bounding box shrunk by ``margin`` m count (a
    raised hand above the scanner's range is missing, not misplaced). Returns area_fraction:
    the share of the mesh's area at those vertices farther than ``void_distance`` m from every
    scan point, and truncated_mm: their mean distance truncated at TRUNCATE_M (mm), over all
    vertices (outside the box: 0). On 24 held-out WBX GT meshes at most 0.34 % of the area lies
    over 8 cm and none over 12 cm; a forearm and hand built the wrong way round put 1.3 % over
    12 cm."""
    from scape_core.pose_search import _vertex_areas, is_single_view

    if is_single_view(N):
        return None
    d, _ = tree.query(Y, k=1)
    lo, hi = P.min(0) + margin, P.max(0) - margin
    d = np.where(np.all((Y > lo) & (Y < hi), axis=1), d, 0.0)
    a = _vertex_areas(Y, F)
    return {"area_fraction": float(a[d > void_distance].sum() / max(a.sum(), 1e-30)),
            "truncated_mm": float(np.minimum(d, TRUNCATE_M).mean() * 1e3)}


def _misfit(d: dict) -> bool:
    """A fit's diagnostics say a limb is likely misplaced: part of the scan is unexplained, or
    part of the body lies where an all-around scan has no data. (A body in a single view's free
    space is warned of, not retried: as a retry test it turned down the runner-up that fixes
    Kinect dev random_002, 35.2 -> 326.4 mm, and cut continuations short, docs/completion.md.)"""
    return bool(d["scan_unexplained"] or d.get("model_in_void"))


def _retry_from_other_starts(first: Completion, starts: list, model: Any, scan, marker_map,
                             fixed_shape, pose_candidates, s: CompletionSettings, t_start: float,
                             search_from=None, scan_tree: cKDTree | None = None,
                             free_space: Any = None) -> Completion:
    """A marker-free completion that left part of the scan unexplained, fitted again from other
    starts in turn: ``starts`` ((label, () -> CompletionState), the search's runners-up), then,
    given ``search_from`` (CompletionState -> CompletionState: the articulated search started
    from a fit's trunk placement and shape), the search from the first fit, repeated from each
    round's own fit (up to ``s.retry_search_rounds`` rounds) while the round explains the scan
    better than the fit it started from. The first fit that leaves no unexplained tail and has a
    lower truncated scan -> mesh distance than the first completion replaces it. Every try is
    recorded in ``diagnostics["retries"]``; without a better one the first completion stands."""
    P, N = scan
    s_retry = replace(s, retry_runners_up=0, retry_search_from_fit=False, gauss_newton_iterations=0)
    tries = []
    best = first
    two_sided = not first.diagnostics["scan_unexplained"]     # retried for the body test alone

    def distance(d: dict) -> float:
        """What a retry must lower: the truncated scan -> mesh distance (mm), plus the mesh ->
        scan one when the first fit explained the scan and only its body lay in a void."""
        return d["scan_to_model_truncated_mm"] + ((d.get("model_to_scan_truncated_mm") or 0.0) if two_sided else 0.0)

    first_d = distance(first.diagnostics)

    def attempt(label: str, make_state) -> tuple[Completion, bool, dict]:
        t0 = time.perf_counter()
        c = _fit(model, None, P, N, marker_map=marker_map, init=make_state(), fixed_shape=fixed_shape,
                 pose_candidates=pose_candidates, settings=s_retry, scan_tree=scan_tree, free_space=free_space)
        d = c.diagnostics
        ok = not _misfit(d) and distance(d) < first_d
        return c, ok, {"start": label, "scan_to_model_truncated_mm": d["scan_to_model_truncated_mm"],
                       "model_void_area_fraction": d.get("model_void_area_fraction"),
                       "model_free_space_area_fraction": d.get("model_free_space_area_fraction"),
                       "scan_to_model_tail_ratio": d["scan_to_model_tail_ratio"],
                       "scan_to_model_p95_mm": d["scan_to_model_p95_mm"], "accepted": bool(ok),
                       "seconds": time.perf_counter() - t0}

    # the independent tries (the runners-up, then the first search from the fit) run in batches
    # on the free CPUs (forked; in a restart's worker once its siblings have finished, else in
    # turn); they are taken in order, so the outcome and the record are those of trying them one
    # after the other, and a batch's tries after the first accepted one are dropped unrecorded
    search_rounds = s.retry_search_rounds if search_from is not None else 0
    jobs = list(starts) + ([("search from the fit", lambda: search_from(first.state))] if search_rounds else [])
    searched = None                             # the first search from the fit, when it was tried
    i = 0
    while i < len(jobs):
        # as many as there are CPUs free now (a restart's sibling may have finished meanwhile)
        batch = jobs[i:i + fork_slots(s.restart_workers, len(jobs) - i)]
        outs = fork_map(attempt, batch, s.restart_workers)       # a batch of one runs here
        for k, (c, ok, record) in enumerate(outs):
            tries.append(record)
            if ok:
                best = c
                break
            if i + k == len(starts):
                searched = c
        if best is not first:
            break
        i += len(batch)
    if best is first and searched is not None:
        base, c = first, searched
        for rnd in range(1, search_rounds + 1):
            if distance(c.diagnostics) >= distance(base.diagnostics):
                break                           # the round did not move the fit closer: stop
            base = c
            if rnd == search_rounds:
                break
            c, ok, record = attempt(f"search from the fit, round {rnd + 1}", lambda b=base: search_from(b.state))
            tries.append(record)
            if ok:
                best = c
                break
    diag = dict(best.diagnostics)
    fd = first.diagnostics
    diag.update({"init": fd["init"], "init_info": fd["init_info"], "seconds_init": fd["seconds_init"],
                 "retries": tries, "retried_from": None if best is first else {
                     k: fd[k] for k in ("scan_to_model_truncated_mm", "scan_to_model_tail_ratio",
                                        "scan_to_model_p95_mm", "energy")},
                 "seconds": time.perf_counter() - t_start})
    if best is first:
        diag["warnings"] = list(fd["warnings"]) + [
            f"no other start explained the scan better ({len(tries)} tried: {', '.join(t['start'] for t in tries)})"]
        diag["low_confidence"] = True
    return replace(best, diagnostics=diag)
