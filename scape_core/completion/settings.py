"""Completion settings (weights, distances, iteration caps) and the defaults that depend on the kind of scan."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scape_core.errors import InputError
from scape_core.geometry.pointcloud import is_single_view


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
    relative pose (animation's tracking; see ``part_rotations_from_edges``); max_iterations of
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
    (with restarts: the chosen fit) ends with a part hop (:func:`part_hop`): the hop_parts parts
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

    return RESTARTS_SINGLE_VIEW if is_single_view(normals) else RESTARTS_ALL_AROUND


def hop_parts_for(settings: "CompletionSettings", normals: np.ndarray) -> int:
    """Parts the marker-free continuation's part hop tries (:func:`part_hop`) for a scan with unit
    normals (p, 3): the setting when given, else by the kind of scan: 1 (the part with the most
    vertices) for a single view, 0 for an all-around scan, whose data decide every part's rotation
    (12 held-out WBX cases: no hop taken with 1 part, 4.66 -> 4.62 mm with 4 parts at 2-3 times
    the continuation's time)."""
    if settings.hop_parts is not None:
        return int(settings.hop_parts)

    return 1 if is_single_view(normals) else 0
