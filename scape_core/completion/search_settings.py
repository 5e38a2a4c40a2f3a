"""Settings of the marker-free articulated pose search (sampling, trunk placement, per-part rotation grids, scoring)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class PoseSearchSettings:
    """Knobs of :func:`articulated_search` (lengths in m, angles in degrees).

    headings x tilt_deg: trunk start orientations (yaw angles about z, each also tilted by
    +-each of tilt_deg about x and y; () = upright only); trunk_iterations: rigid ICP steps per start
    (three times as many for the kept ones); trunk_points: trunk vertices used by that ICP;
    trunk: "chain" (the root and the parts down to the first branching part, aligned as one) or
    "root" (the root part alone); keep_headings: distinct trunk placements (> 30 degrees apart)
    that get a quick limb search (beam 2, no refinement), the best then being searched in full;
    scales: body sizes relative to the template, tried before each refining sweep with the pose
    found so far held (the best is kept; one value = fixed size);
    truncation: tau of the score; grid_axes / grid_angles_deg: the coarse rotation grid per part;
    refine_axes / refine_angles_deg: the fine grid around the three best coarse hypotheses;
    icp_iterations: rotation-about-the-joint ICP steps per refined hypothesis; sweeps: passes
    over the tree (the later ones refine every part with the rest held); max_part_vertices: scored
    vertices per part (random subsample); scan_points: scan subsample (scan -> model term); voxel:
    grid spacing of the scan's distance field (model -> scan term); trim: ICP keeps this fraction
    of the closest pairs; beam / beam_separation_deg: look-ahead placements (at least this far
    apart) of a part with one child, each completed by the child's best coarse configuration;
    prior_weight / prior_angle_deg: the pose prior (see ``prior`` in :func:`articulated_search`: a
    part's relative rotation costs up to prior_weight x tau x its area when it is prior_angle_deg or
    more from every candidate's; with a learned prior, ``prior_sd`` / ``prior_cap`` instead: see the
    module docstring); learned_prior: the model's learned prior (when given) replaces the
    candidate one; prior_in_total: the prior also counts in the whole-body score that ranks
    trunk hypotheses and drives the root refinement; flip_twins: the best this many trunk
    placements each add their 180-degree twin; full_searches: hypotheses searched in full; root_before_full: re-place the
    root with the quick limbs before the full search; root_polish: every kept trunk placement
    also goes on with its root part re-aligned alone (rigid ICP of the root's vertices, the body
    turning with it) as one more placement, since a chain aligned as one rigid body sits between
    the tilts of its parts on a strong lean or bend (all-around scans); free_space_weight /
    free_space_margin (m): with the scan's free space given (:func:`articulated_search`), every
    scored vertex also costs free_space_weight x its area x how far (beyond the margin, capped)
    it lies in the space the camera saw empty (the margin is wider than the map's own 3 cm: the
    template's body is not the person's); workers: processes the independent stages run in at
    once (the trunk starts, the quick sweeps, the full searches; forked, so where the platform forks
    and not inside a worker process already, e.g. a completion restart; 0: as many as CPUs; 1: one
    after the other; the result is the same either way); seed: subsampling.

    :meth:`for_view` gives the defaults per kind of scan."""

    headings: int = 8
    keep_headings: int = 3
    truncation: float = 0.08
    grid_axes: int = 20
    grid_angles_deg: tuple[float, ...] = (35.0, 70.0, 110.0, 150.0)
    refine_axes: int = 12
    refine_angles_deg: tuple[float, ...] = (15.0,)
    icp_iterations: int = 5
    sweeps: int = 2
    max_part_vertices: int = 150
    scan_points: int = 2000
    voxel: float = 0.01
    trim: float = 0.8
    tilt_deg: tuple[float, ...] = (30.0, 60.0)
    scales: tuple[float, ...] = (0.88, 0.92, 0.96, 1.0, 1.04, 1.08, 1.12, 1.16)
    trunk_iterations: int = 8
    trunk_points: int = 1000
    trunk: str = "chain"
    beam: int = 4
    prior_weight: float = 0.5
    prior_angle_deg: float = 40.0
    beam_separation_deg: float = 30.0
    prior_in_total: bool = True
    flip_twins: int = 1
    full_searches: int = 2
    root_before_full: bool = True
    learned_prior: bool = True
    prior_sd: float = 3.0
    prior_cap: float = 100.0
    root_polish: bool = True
    free_space_weight: float = 0.0
    free_space_margin: float = 0.06
    workers: int = 0
    seed: int = 0

    @classmethod
    def for_view(cls, single_view: bool, **kw: Any) -> "PoseSearchSettings":
        """Defaults for an all-around scan, or for a single view. A single view turns the
        trunk's twin, the second full search and the root re-placement off: the view already
        tells front from back (on all-around scans they halved the error); it also keeps the
        trunk starts at +-30 degrees of tilt (the 60-degree ones changed none of 24 held-out
        Kinect completions) and takes no ``root_polish`` (the chest alone is too flat from the
        front to fix its tilt). On all-around scans the two found a deep bend and a strong lean
        the search had missed (docs/completion.md). Both align the trunk
        *chain* (chest, abdomen, pelvis) and use the learned prior (measured in
        docs/completion.md)."""
        if single_view:
            kw = {"flip_twins": 0, "full_searches": 1, "root_before_full": False, "root_polish": False,
                  "tilt_deg": (30.0,), **kw}
        return cls(**kw)
