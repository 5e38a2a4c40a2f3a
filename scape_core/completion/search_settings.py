"""Settings of the marker-free articulated pose search, in groups: sampling, trunk placement, per-part search, scoring, selection, parallel stages.

:class:`PoseSearchSettings` holds one frozen group of each; :meth:`PoseSearchSettings.from_knobs`
and :meth:`PoseSearchSettings.for_view` take the knobs by their field names (each name belongs to
one group). Every group checks its values on construction and raises :class:`InputError` naming
the field. Lengths in m, angles in degrees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from types import MappingProxyType
from typing import Any

import numpy as np

from scape_core.errors import InputError
from scape_core.settings_groups import GroupedSettings, check_bool, check_int, check_number


def _check_numbers(obj: Any, group: str, name: str, positive: bool, nonempty: bool = False) -> None:
    """The field ``name`` of obj: a tuple (or list, stored as a tuple) of finite numbers (positive:
    each > 0; nonempty: at least one)."""
    v = getattr(obj, name)
    ok = isinstance(v, (tuple, list)) and (len(v) > 0 or not nonempty) and all(
        isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))
        and math.isfinite(x) and (x > 0 or not positive) for x in v)
    if not ok:
        what = "positive numbers" if positive else "numbers"
        raise InputError(f"pose search settings: {group}.{name} must be a {'non-empty ' if nonempty else ''}"
                         f"list of {what}, got {v!r}")
    object.__setattr__(obj, name, tuple(v))


#: Fixed choices of the search (no scenario, test or benchmark turns them):
#: template vertices scored per part (a random subsample of a larger part)
MAX_PART_VERTICES = 150
#: rigid ICP steps per trunk start (``POLISH_ITERATIONS`` times as many for each kept placement)
TRUNK_ITERATIONS = 8
#: trunk vertices (a random subsample) that the trunk's rigid ICP aligns
TRUNK_POINTS = 1000
#: the coarse rotation grid about a joint: the identity and a rotation by each angle (degrees)
#: about each of ``GRID_AXES`` Fibonacci axes
GRID_AXES, GRID_ANGLES_DEG = 20, (35.0, 70.0, 110.0, 150.0)
#: the fine grid around each of the three best coarse hypotheses (axes, degrees)
REFINE_AXES, REFINE_ANGLES_DEG = 12, (15.0,)
#: rotation-about-the-joint ICP steps per refined hypothesis
ICP_ITERATIONS = 5
#: look-ahead placements of a part with one child, each completed by the child's best coarse
#: configuration, at least ``BEAM_SEPARATION_DEG`` degrees apart
BEAM, BEAM_SEPARATION_DEG = 4, 30.0
#: without a learned prior, the angle (degrees) from every candidate pose's relative rotation at
#: which a part pays the full prior
PRIOR_ANGLE_DEG = 40.0
#: with the learned prior, a part costs min(PRIOR_CAP, m^2 / PRIOR_SD^2), m its Mahalanobis
#: distance from the learned mean (in SDs)
PRIOR_SD, PRIOR_CAP = 3.0, 100.0
#: the prior also counts in the whole-body score that ranks hypotheses and drives the root refinement
PRIOR_IN_TOTAL = True
#: the free-space term's margin (m; wider than the map's own 3 cm: the template's body is not the person's)
FREE_SPACE_MARGIN = 0.06


@dataclass(frozen=True)
class SamplingSettings:
    """What the score looks at: subsamples of the scan and of the template, the distance field.

    scan_points: scan samples (count, a random subsample) in the scan -> model term of the score;
    voxel: spacing (m) of the scan's truncated distance field (the model -> scan term);
    seed: seed of those random subsamples (and of the trunk's ICP vertices)."""

    scan_points: int = 2000
    voxel: float = 0.01
    seed: int = 0

    def __post_init__(self) -> None:
        check_int("pose search settings: sampling.scan_points", self.scan_points, 1)
        check_int("pose search settings: sampling.seed", self.seed, 0)
        check_number("pose search settings: sampling.voxel", self.voxel, 0.0, low_open=True)


@dataclass(frozen=True)
class TrunkSettings:
    """How the trunk is placed before any limb moves.

    headings: start yaw angles about the world up axis z, evenly spaced over 360 degrees (count);
    start_yaws_deg: explicit start yaw angles (degrees) instead (a learned heading estimate's
    likely headings; () = the evenly spaced ``headings``);
    tilt_deg: each heading is also tried tilted forward, back and sideways (about x and y, both
    signs) by each of these angles (degrees; () = upright only); rigid: the parts aligned as one
    rigid body, "chain" (the root and the parts down to the first branching part) or "root" (the
    root part alone); root_polish: every kept placement also goes on with its root part re-aligned alone (rigid ICP
    of the root's vertices, the body turning with it), since a chain aligned as one rigid body
    sits between the tilts of its parts on a strong lean or bend."""

    headings: int = 8
    start_yaws_deg: tuple[float, ...] = ()
    tilt_deg: tuple[float, ...] = (30.0, 60.0)
    rigid: str = "chain"
    root_polish: bool = True

    def __post_init__(self) -> None:
        check_int("pose search settings: trunk.headings", self.headings, 1)
        _check_numbers(self, "trunk", "tilt_deg", positive=False)
        _check_numbers(self, "trunk", "start_yaws_deg", positive=False)
        if self.rigid not in ("chain", "root"):
            raise InputError(f"pose search settings: trunk.rigid must be 'chain' or 'root', got {self.rigid!r}")
        check_bool("pose search settings: trunk.root_polish", self.root_polish)


@dataclass(frozen=True)
class PartSettings:
    """The search of each part about its joint, with its subtree (the grids, the ICP steps and the
    look-ahead are fixed: ``GRID_AXES`` ... ``BEAM_SEPARATION_DEG``).

    trim: the fraction (0, 1] of closest pairs every ICP keeps (the parts' and the trunk's)."""

    trim: float = 0.8

    def __post_init__(self) -> None:
        check_number("pose search settings: parts.trim", self.trim, 0.0, low_open=True, high=1.0)


@dataclass(frozen=True)
class ScoreSettings:
    """The placement score (module docstring of :mod:`scape_core.completion.pose_search`).

    truncation: tau (m), the distance at which every scan / model distance of the score is cut;
    prior_weight: weight of the pose prior (a part's relative rotation costs up to prior_weight x
    tau x its area, m^3; 0: no prior; its shape: ``PRIOR_ANGLE_DEG``, ``PRIOR_SD``, ``PRIOR_CAP``);
    learned_prior: the model's learned prior (when given) replaces the candidate one;
    free_space_weight: with the scan's free space given, every scored vertex also costs this x
    its area (m^2) x how far (m, beyond ``FREE_SPACE_MARGIN``, capped) it lies in the space the
    camera saw empty (0: off)."""

    truncation: float = 0.08
    prior_weight: float = 0.5
    learned_prior: bool = True
    free_space_weight: float = 0.0

    def __post_init__(self) -> None:
        check_number("pose search settings: scoring.truncation", self.truncation, 0.0, low_open=True)
        for name in ("prior_weight", "free_space_weight"):
            check_number(f"pose search settings: scoring.{name}", getattr(self, name), 0.0, low_open=False)
        check_bool("pose search settings: scoring.learned_prior", self.learned_prior)


@dataclass(frozen=True)
class SelectionSettings:
    """Which hypotheses go on, and how far each is searched.

    keep_headings: distinct trunk placements (more than 30 degrees apart; count) that get a quick
    limb search (look-ahead beam 2, no refinement); flip_twins: the best this many trunk
    placements each add their twin turned 180 degrees about the trunk's up axis (count);
    full_searches: the best quick hypotheses searched in full up front (count; the rest on
    request, ``PoseSearchResult.alternative``); root_before_full: re-place the root with the
    quick limbs before the full search; sweeps: passes over the part tree (count; the later
    ones refine every part with the rest held); scales: body sizes relative to the template
    (ratios), tried before each refining sweep with the pose found so far held (the best is
    kept; one value: the template's size)."""

    keep_headings: int = 3
    flip_twins: int = 1
    full_searches: int = 2
    root_before_full: bool = True
    sweeps: int = 2
    scales: tuple[float, ...] = (0.88, 0.92, 0.96, 1.0, 1.04, 1.08, 1.12, 1.16)

    def __post_init__(self) -> None:
        for name in ("keep_headings", "full_searches", "sweeps"):
            check_int(f"pose search settings: selection.{name}", getattr(self, name), 1)
        check_int("pose search settings: selection.flip_twins", self.flip_twins, 0)
        check_bool("pose search settings: selection.root_before_full", self.root_before_full)
        _check_numbers(self, "selection", "scales", positive=True, nonempty=True)


@dataclass(frozen=True)
class ParallelSettings:
    """workers: processes (count) the independent stages run in at once (the trunk starts, the
    quick sweeps, the full searches); forked, so only where the platform forks and not inside a
    worker process already (e.g. a completion restart); 0: as many as CPUs; 1: one after the
    other; the result is the same either way."""

    workers: int = 0

    def __post_init__(self) -> None:
        check_int("pose search settings: parallel.workers", self.workers, 0)


#: the groups of :class:`PoseSearchSettings`: attribute name -> settings class
GROUPS = MappingProxyType({"sampling": SamplingSettings, "trunk": TrunkSettings, "parts": PartSettings,
                           "scoring": ScoreSettings, "selection": SelectionSettings, "parallel": ParallelSettings})


#: what :meth:`PoseSearchSettings.for_view` changes for a single view. It takes no trunk twin, no
#: second full search and no root re-placement: the view already tells front from back; it keeps
#: the trunk starts at +-30 degrees of tilt and takes no ``root_polish`` (the chest alone is too
#: flat from the front to fix its tilt). All-around scans keep them: there they find deep bends
#: and strong leans.
SINGLE_VIEW_KNOBS = MappingProxyType({"flip_twins": 0, "full_searches": 1, "root_before_full": False,
                                      "root_polish": False, "tilt_deg": (30.0,)})


@dataclass(frozen=True)
class PoseSearchSettings(GroupedSettings):
    """Knobs of :func:`~scape_core.completion.pose_search.articulated_search`, one group each:
    ``sampling`` (:class:`SamplingSettings`), ``trunk`` (:class:`TrunkSettings`), ``parts``
    (:class:`PartSettings`), ``scoring`` (:class:`ScoreSettings`), ``selection``
    (:class:`SelectionSettings`), ``parallel`` (:class:`ParallelSettings`). The defaults are those
    of an all-around scan; :meth:`for_view` gives them per kind of scan, :meth:`from_knobs` the
    defaults with some knobs changed by name (every field name belongs to one group);
    ``from_dict`` / ``merged`` / ``to_dict`` take nested data
    (:class:`scape_core.settings_groups.GroupedSettings`)."""

    sampling: SamplingSettings = field(default_factory=SamplingSettings)
    trunk: TrunkSettings = field(default_factory=TrunkSettings)
    parts: PartSettings = field(default_factory=PartSettings)
    scoring: ScoreSettings = field(default_factory=ScoreSettings)
    selection: SelectionSettings = field(default_factory=SelectionSettings)
    parallel: ParallelSettings = field(default_factory=ParallelSettings)

    LABEL = "pose search settings"

    def with_knobs(self, **knobs: Any) -> "PoseSearchSettings":
        """These settings with the given knobs changed: each keyword is a field of one group
        (``headings=4``, ``workers=1``) or a group's name with a whole group
        (``parts=PartSettings(...)``); whole groups go in first, then the fields. An unknown
        name raises :class:`InputError`."""
        owner = {f.name: g for g, cls in GROUPS.items() for f in fields(cls)}
        groups = {g: getattr(self, g) for g in GROUPS}
        changed: dict[str, dict[str, Any]] = {}
        for name, v in knobs.items():
            if name in GROUPS:
                groups[name] = v
            elif name in owner:
                changed.setdefault(owner[name], {})[name] = v
            else:
                raise InputError(f"pose search settings: no knob named {name!r} "
                                 f"(groups: {', '.join(GROUPS)}; fields: {', '.join(owner)})")
        out = PoseSearchSettings(**groups)             # checks the whole groups given
        for g, kw in changed.items():
            groups[g] = replace(getattr(out, g), **kw)
        return PoseSearchSettings(**groups)

    @classmethod
    def from_knobs(cls, **knobs: Any) -> "PoseSearchSettings":
        """The all-around defaults with the given knobs changed (:meth:`with_knobs`)."""
        return cls().with_knobs(**knobs)

    @classmethod
    def for_view(cls, single_view: bool, **knobs: Any) -> "PoseSearchSettings":
        """Defaults for an all-around scan, or for a single view (:data:`SINGLE_VIEW_KNOBS`),
        with the given knobs (:meth:`with_knobs`) changed on top. Both align the trunk *chain*
        (chest, abdomen, pelvis) and use the learned prior (measured in docs/completion.md)."""
        base = cls().with_knobs(**SINGLE_VIEW_KNOBS) if single_view else cls()
        return base.with_knobs(**knobs)
