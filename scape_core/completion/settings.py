"""Completion settings: nested groups of related knobs, and the defaults that depend on the kind of scan.

Weights are dimensionless relative to an edge row of weight 1, distances in metres, priors in
m^2 (compare to the squared edge residuals). Build them in Python with the groups'
constructors, or from nested data (TOML tables, JSON) with :meth:`CompletionSettings.from_dict`;
:meth:`CompletionSettings.merged` gives a copy with some knobs changed::

    s = CompletionSettings(alternation=Alternation(correspondence_rounds=4))
    s = CompletionSettings.from_dict({"alternation": {"correspondence_rounds": 4}})
    s = s.merged({"continuation": {"rounds": 0}})

Every value is validated on construction; a bad one raises
:class:`~scape_core.errors.InputError` naming the group and the field.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scape_core.errors import InputError
from scape_core.geometry.pointcloud import is_single_view
from scape_core.settings_groups import GroupedSettings, check_bool, check_int, check_number

#: Marker weight of the markers-only pose phase that starts a fit with markers (stiff: the
#: markers set the pose before the shape is freed).
POSE_MARKER_WEIGHT = 30.0
#: Point-to-plane blend of the scan targets (1: the target is the closest point's tangent plane).
PLANE_BLEND = 1.0
#: Each round's correspondence gate shrinks to this many times the median accepted distance
#: (never below ``Correspondences.min_distance``).
OUTLIER_FACTOR = 3.0
#: The marker-free initialisation searches a random subsample of at most this many scan points.
INIT_POINTS = 30000
#: The articulated search's body size sets the starting shape (shape free only).
INIT_SHAPE_FROM_SIZE = True
#: The marker-free start is flagged (low confidence) when its two-sided score exceeds this (m).
INIT_SCORE_WARN = 0.1
#: A completion that matched fewer than this fraction of the model's vertices is flagged.
MIN_COVERAGE = 0.05
#: A single view's completion is flagged when the learned heading estimate gives the fitted body's
#: heading (its bin and both neighbours) less than this probability.
HEADING_SUPPORT_WARN = 0.05
#: A marker-free completion fitted several times (``restarts``) is flagged when another fit's body
#: ends farther than this (m, mean per vertex) from the chosen one: the scan does not pin it down.
RESTART_SPREAD_WARN = 0.03


@dataclass(frozen=True)
class Weights:
    """The terms of the completion energy.

    marker: w_Z, each marker's weight in a markers-only fit; scan_marker: the markers' w_Z in a
    fit that also has a scan (null: ``marker``); scan: w_C per scan correspondence;
    shape_prior (m^2): lambda, the cost of one unit-variance shape coefficient; pose_prior (m^2):
    the learned prior over the joints' relative rotations (the model's ``pose_prior``) costs
    ``pose_prior * w * xi^T P xi`` per part in a phase whose marker weight is w (0: off, in the
    marker-free search too; ignored when the model has none); template_pose_prior: a pull of
    every joint toward the template's relative pose (animation's tracking)."""

    marker: float = 3.0
    scan_marker: float | None = 1.0
    scan: float = 0.1
    shape_prior: float = 1e-4
    pose_prior: float = 1e-5
    template_pose_prior: float = 0.0

    def __post_init__(self) -> None:
        check_number("completion settings: weights.marker", self.marker, 0.0, low_open=True)
        check_number("completion settings: weights.scan", self.scan, 0.0, low_open=True)
        check_number("completion settings: weights.scan_marker", self.scan_marker, 0.0, low_open=True, none_means="weights.marker")
        for name in ("shape_prior", "pose_prior", "template_pose_prior"):
            check_number(f"completion settings: weights.{name}", getattr(self, name))


@dataclass(frozen=True)
class Alternation:
    """The alternation (a) part rotations, (b) mesh and shape, (c) correspondences.

    pose_iterations: (a)+(b) steps of the markers-only pose phase (0: none); max_iterations: the
    markers-only fit's (a)+(b) steps; tolerance: a loop stops when the relative energy change is
    below it; correspondence_rounds: scan rounds (c); marker_scan_rounds: the first fit's scan
    rounds when markers come with the scan and the continuation's Gauss-Newton follows it
    (``continuation.rounds`` and ``continuation.gauss_newton_iterations`` > 0; null:
    ``correspondence_rounds``); inner_iterations: (a)+(b) steps per round; converged_rounds:
    rounds in a row the convergence test must hold; shape_first_step_only: fit the shape in the
    first step of each round only (the pose in all)."""

    pose_iterations: int = 30
    max_iterations: int = 15
    tolerance: float = 1e-4
    correspondence_rounds: int = 20
    marker_scan_rounds: int | None = 5
    inner_iterations: int = 3
    converged_rounds: int = 1
    shape_first_step_only: bool = False

    def __post_init__(self) -> None:
        check_int("completion settings: alternation.pose_iterations", self.pose_iterations, 0)
        for name in ("max_iterations", "correspondence_rounds", "inner_iterations", "converged_rounds"):
            check_int(f"completion settings: alternation.{name}", getattr(self, name), 1)
        check_int("completion settings: alternation.marker_scan_rounds", self.marker_scan_rounds, 1,
             none_means="alternation.correspondence_rounds")
        check_number("completion settings: alternation.tolerance", self.tolerance)
        check_bool("completion settings: alternation.shape_first_step_only", self.shape_first_step_only)


@dataclass(frozen=True)
class Correspondences:
    """Which model vertices pair with which scan points (c).

    max_distance / min_distance (m): the distance gate at the start and its floor;
    normal_cos: pairs need normals agreeing better than this cosine (null: by the kind of scan,
    :func:`normal_cos_for`); scan_subsample: at most this many scan points pull the model."""

    max_distance: float = 0.10
    min_distance: float = 0.01
    normal_cos: float | None = None
    scan_subsample: int = 20000

    def __post_init__(self) -> None:
        check_number("completion settings: correspondences.max_distance", self.max_distance, 0.0, low_open=True)
        check_number("completion settings: correspondences.min_distance", self.min_distance, 0.0, low_open=True)
        check_int("completion settings: correspondences.scan_subsample", self.scan_subsample, 1)
        c = self.normal_cos
        if c is not None and (isinstance(c, bool) or not isinstance(c, (int, float)) or not -1.0 <= c < 1.0):
            raise InputError(f"completion settings: correspondences.normal_cos must be null (by the kind of scan) "
                             f"or a number in [-1, 1), got {c!r}")


@dataclass(frozen=True)
class Initialisation:
    """The marker-free start.

    method: "articulated" (the hierarchical search over part rotations,
    :mod:`scape_core.completion.pose_search`), "candidates" (whole-body pose candidates at the
    best headings) or "learned" (the learned marker estimate, :mod:`scape_core.completion.marker_net`,
    places the model; the articulated search runs only when the fit from there leaves the scan
    unexplained); marker_net: the learned marker estimate's weights, "auto" (the shipped ones, or
    ``$SCAPE_MARKER_NET``) or a path; headings: coarse heading search; fallback_above (m): the whole-body candidate
    search also runs when the articulated search's two-sided score exceeds this (0: always);
    heading_net: on a single view, the learned heading estimate
    (:mod:`scape_core.completion.heading_net`) chooses the articulated search's trunk headings
    instead of ``headings`` evenly spaced ones: "auto" (the shipped weights, or
    ``$SCAPE_HEADING_NET``), "off", or the path of a weights file."""

    method: str = "articulated"
    headings: int = 8
    fallback_above: float = 0.1
    heading_net: str = "auto"
    marker_net: str = "auto"

    def __post_init__(self) -> None:
        if self.method not in ("articulated", "candidates", "learned"):
            raise InputError(f"completion settings: init.method must be 'articulated', 'candidates' or 'learned', "
                             f"got {self.method!r}")
        if not isinstance(self.marker_net, str) or not self.marker_net:
            raise InputError(f"completion settings: init.marker_net must be 'auto' or the path of a weights file, "
                             f"got {self.marker_net!r}")
        check_int("completion settings: init.headings", self.headings, 1)
        check_number("completion settings: init.fallback_above", self.fallback_above)
        if not isinstance(self.heading_net, str) or not self.heading_net:
            raise InputError(f"completion settings: init.heading_net must be 'auto', 'off' or the path of a "
                             f"weights file, got {self.heading_net!r}")


@dataclass(frozen=True)
class QualityChecks:
    """When a completion is flagged low-confidence (and, without markers, retried).

    min_markers: fewer markers raise InputError; unexplained_ratio / unexplained_distance (m): a
    scan's completion is flagged when the 95th percentile of the scan points' distances to the
    mesh exceeds both this multiple of their median and this distance (a limb left where the scan
    has none); void_distance (m) / void_area: an all-around scan's completion is flagged when
    more than this fraction of the mesh's area inside the scan's box lies farther than
    void_distance from every scan point (0: off); free_space_area: a single view with a known
    sensor position is flagged when more than this fraction of the area lies over 1 cm inside
    the free space the camera saw (0: off)."""

    min_markers: int = 3
    unexplained_ratio: float = 2.5
    unexplained_distance: float = 0.025
    void_distance: float = 0.10
    void_area: float = 0.005
    free_space_area: float = 0.005

    def __post_init__(self) -> None:
        check_int("completion settings: checks.min_markers", self.min_markers, 1)
        for name in ("unexplained_ratio", "unexplained_distance", "void_distance"):
            check_number(f"completion settings: checks.{name}", getattr(self, name), 0.0, low_open=True)
        check_number("completion settings: checks.void_area", self.void_area)
        check_number("completion settings: checks.free_space_area", self.free_space_area)


@dataclass(frozen=True)
class Retries:
    """A marker-free fit flagged by the checks is repeated from other starts.

    runners_up: from up to this many of the search's runner-up hypotheses (0: off);
    search_from_fit: then from the search run again from the fit's trunk placement;
    search_rounds: that search is repeated from its own fit, up to this many rounds, while each
    explains the scan better but is still flagged. The first try that is not flagged and
    explains the scan better replaces the fit."""

    runners_up: int = 3
    search_from_fit: bool = True
    search_rounds: int = 3

    def __post_init__(self) -> None:
        check_int("completion settings: retry.runners_up", self.runners_up, 0)
        check_int("completion settings: retry.search_rounds", self.search_rounds, 1)
        check_bool("completion settings: retry.search_from_fit", self.search_from_fit)


@dataclass(frozen=True)
class Continuation:
    """A self-initialised scan fit is continued once the retries have chosen it.

    gauss_newton_iterations: first up to this many Levenberg-Marquardt iterations on the part
    rotations, shape and translation together (:mod:`scape_core.completion.gauss_newton`; also
    run first by a fit given an ``init``; 0: off); rounds: then up to this many alternation
    rounds with ``tolerance`` (always with Gauss-Newton or without markers, else only when the
    fit reached its rounds unconverged; 0: no continuation); chunk / extrapolation: the rounds
    run in chunks of this many, and after every second chunk the state moves this many times the
    chunk's change further when that body explains the scan at least as well (0: off)."""

    gauss_newton_iterations: int = 20
    rounds: int = 1
    tolerance: float = 1e-5
    chunk: int = 10
    extrapolation: float = 1.0

    def __post_init__(self) -> None:
        for name in ("gauss_newton_iterations", "rounds", "chunk"):
            check_int(f"completion settings: continuation.{name}", getattr(self, name), 0)
        check_number("completion settings: continuation.tolerance", self.tolerance)
        check_number("completion settings: continuation.extrapolation", self.extrapolation)


@dataclass(frozen=True)
class PartHop:
    """A marker-free continuation ends with a part hop (:func:`scape_core.completion.hops.part_hop`).

    parts: the parts with the most vertices to turn (null: 1 for a single view, 0 for an
    all-around scan, :func:`hop_parts_for`; 0: off); angles_deg: each is turned by +- each angle
    about the world axes; gauss_newton_iterations: each turned candidate's refit runs this many
    Gauss-Newton iterations and one round; the refit with the lowest completion objective is
    taken when it beats the fit (needs ``continuation.gauss_newton_iterations`` > 0)."""

    parts: int | None = None
    angles_deg: tuple[float, ...] = (10.0, 20.0)
    gauss_newton_iterations: int = 4

    def __post_init__(self) -> None:
        check_int("completion settings: hop.parts", self.parts, 0, none_means="by the kind of scan")
        check_int("completion settings: hop.gauss_newton_iterations", self.gauss_newton_iterations, 0)
        a = self.angles_deg
        if isinstance(a, (list, tuple)) and a and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                      and 0 < x < 180 for x in a):
            object.__setattr__(self, "angles_deg", tuple(float(x) for x in a))
        else:
            raise InputError(f"completion settings: hop.angles_deg must be a non-empty list of angles in (0, 180) "
                             f"degrees, got {a!r}")


@dataclass(frozen=True)
class FreeSpace:
    """A single view whose sensor position is given also tells where the body is not
    (:mod:`scape_core.completion.free_space`).

    enabled: build the free-space map (checks and the search term need it); weight: the
    marker-free search pays this times the area it places in the free space, weighted by depth
    (0: off; the check ``checks.free_space_area`` still runs)."""

    enabled: bool = True
    weight: float = 0.0

    def __post_init__(self) -> None:
        check_bool("completion settings: free_space.enabled", self.enabled)
        check_number("completion settings: free_space.weight", self.weight)


@dataclass(frozen=True)
class Restarts:
    """Whole marker-free fits per scan, the one the completion objective scores lowest kept.

    count: fits with seeds seed, seed + 1, ... (null: 2 for a single view, 1 for an all-around
    scan, :func:`restarts_for`); workers: processes the restarts, the hop's refits and a retry's
    independent tries run in at once (0: as many as jobs and CPUs; 1: in turn; the results are
    the same either way)."""

    count: int | None = None
    workers: int = 0

    def __post_init__(self) -> None:
        check_int("completion settings: restarts.count", self.count, 1, none_means="by the kind of scan")
        check_int("completion settings: restarts.workers", self.workers, 0)


@dataclass(frozen=True)
class CompletionSettings(GroupedSettings):
    """Everything :func:`scape_core.completion.complete` can be told, in groups (see each
    group's docstring); seed: the random subsamples of the search and the fit. ``from_dict``,
    ``merged`` and ``to_dict``: :class:`scape_core.settings_groups.GroupedSettings`."""

    weights: Weights = field(default_factory=Weights)
    alternation: Alternation = field(default_factory=Alternation)
    correspondences: Correspondences = field(default_factory=Correspondences)
    init: Initialisation = field(default_factory=Initialisation)
    checks: QualityChecks = field(default_factory=QualityChecks)
    retry: Retries = field(default_factory=Retries)
    continuation: Continuation = field(default_factory=Continuation)
    hop: PartHop = field(default_factory=PartHop)
    free_space: FreeSpace = field(default_factory=FreeSpace)
    restarts: Restarts = field(default_factory=Restarts)
    seed: int = 0

    LABEL = "completion settings"

    def __post_init__(self) -> None:
        self.check_groups()
        check_int("completion settings: seed", self.seed, 0)


#: The correspondences' normal test by kind of scan (``correspondences.normal_cos`` null). A
#: single depth image's per-pixel normals are noisy, yet the stricter test gates out more wrong
#: matches than right ones there; all-around scans keep the looser one.
NORMAL_COS_SINGLE_VIEW = 0.7
NORMAL_COS_ALL_AROUND = 0.3


def normal_cos_for(settings: CompletionSettings, normals: np.ndarray) -> float:
    """The normal test (cos) a fit uses on a scan with unit normals (p, 3): the setting when given,
    else by the kind of scan (:func:`scape_core.geometry.pointcloud.is_single_view`)."""
    if settings.correspondences.normal_cos is not None:
        return float(settings.correspondences.normal_cos)
    return NORMAL_COS_SINGLE_VIEW if is_single_view(normals) else NORMAL_COS_ALL_AROUND


#: Whole marker-free fits per scan by kind (``restarts.count`` null): a single view's fit hangs on
#: near-ties of its search, so it gets two seeds with the objective choosing; an all-around scan's
#: fits are steadier and keep one.
RESTARTS_SINGLE_VIEW = 2
RESTARTS_ALL_AROUND = 1


def restarts_for(settings: CompletionSettings, normals: np.ndarray) -> int:
    """Whole marker-free fits a scan with unit normals (p, 3) gets: the setting when given, else by
    the kind of scan."""
    if settings.restarts.count is not None:
        return int(settings.restarts.count)
    return RESTARTS_SINGLE_VIEW if is_single_view(normals) else RESTARTS_ALL_AROUND


def hop_parts_for(settings: CompletionSettings, normals: np.ndarray) -> int:
    """Parts the marker-free continuation's part hop tries for a scan with unit normals (p, 3): the
    setting when given, else by the kind of scan: 1 (the part with the most vertices) for a single
    view, 0 for an all-around scan, whose data decide every part's rotation."""
    if settings.hop.parts is not None:
        return int(settings.hop.parts)
    return 1 if is_single_view(normals) else 0
