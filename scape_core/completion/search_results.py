"""The hypotheses and the result of the articulated search (:mod:`scape_core.completion.pose_search`).

Shapes: rotations (L, 3, 3); translations (3,) m; headings in degrees.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass(frozen=True)
class Placement:
    """A hypothesis between the stages: score (lower is better: the trunk's after the trunk
    placement, the whole body's after the quick sweep); heading: its start yaw (degrees; a twin's:
    that + 180; a given start's: NaN); R (L, 3, 3) part rotations; t (3,) m translation of the
    root pivot."""

    score: float
    heading: float
    R: np.ndarray
    t: np.ndarray


@dataclass(frozen=True)
class FullSearch:
    """A hypothesis searched in full: score (the whole body's, lower is better); first: that
    score after the first full sweep; R (L, 3, 3); t (3,) m; scale: the body size found
    (relative to the template); scale_scores: body size -> score with the pose held; heading
    (as in :class:`Placement`)."""

    score: float
    first: float
    R: np.ndarray
    t: np.ndarray
    scale: float
    scale_scores: dict
    heading: float


@dataclass(frozen=True)
class PoseSearchResult:
    """part_rotations (L, 3, 3); translation (3,) of the root pivot; vertices (n, 3) of the posed
    articulated template; score (lower is better); scale: the body's size relative to the
    template; info: per-heading scores and timings. ``alternative(k)`` (0 <= k <
    ``n_alternatives``; :meth:`PoseSearch.alternative` of the search that found this): the k-th
    runner-up hypothesis, a dict of part_rotations, translation, scale, score, heading_deg and
    center (the posed vertices' mean, m): the other trunk placements, searched in full on request
    (about 4 s each), for a caller that can tell a wrong pose from the fit (``complete``'s retry)."""

    part_rotations: np.ndarray
    translation: np.ndarray
    vertices: np.ndarray
    score: float
    scale: float
    info: dict
    alternative: Callable[[int], dict] | None = None
    n_alternatives: int = 0


def heading_or_none(heading: float) -> float | None:
    """A placement's start yaw for the result's info: degrees, or None for a given start."""
    return None if not np.isfinite(heading) else float(heading)
