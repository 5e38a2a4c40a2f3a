"""The part hop: turn the largest parts of a single-view fit out of their basin, refit each turned candidate and keep the one the completion objective prefers; the refits' settings (:func:`hop_settings`)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from scape_core.completion.alternation import vertex_part_labels
from scape_core.completion.objective import completion_objective, is_misfit
from scape_core.completion.settings import CompletionSettings
from scape_core.completion.state import Completion, CompletionState
from scape_core.geometry.rotations import rotation_from_twist
from scape_core.parallel import fork_map


def part_hop(c: Completion, model: Any, P: np.ndarray, N: np.ndarray, n_parts: int, s: CompletionSettings,
               refit: Any) -> tuple[Completion, dict]:
    """Try the ``n_parts`` parts with the most vertices turned out of the fit's basin.

    A part whose data decide its rotation only weakly (a head seen from the front: a round shape
    whose face is a few mm of relief in the sensor's noise) can sit 10-25 degrees off in a shallow
    basin of the fit, which neither the alternation nor the Gauss-Newton stage leaves. Each part
    alone (its children keep their rotations) is turned by +-each of ``s.hop.angles_deg`` about
    the world x, y and z axes (its rotation premultiplied; the synthesis keeps the mesh joined at
    its joints), and every candidate is refitted (``refit``: a function of a
    :class:`CompletionState`, a short Gauss-Newton stage and one round from it), in forked worker
    processes (``s.restarts.workers``; one after the other inside a worker already). A candidate
    turned alone, before its refit, ranks poorly even where its refit wins: the neck and the
    shape settle around the new head, so every candidate is refitted. The refit
    with the lowest :func:`completion_objective` on the whole scan among those that leave no scan
    tail or void the fit did not replaces the fit when it scores lower than the fit. Returns (the
    completion, a record: parts, candidates tried, per candidate its part / axis / angle,
    objective change against the fit, misfit and whether it was taken (best first), accepted,
    seconds)."""

    t0 = time.perf_counter()
    counts = np.bincount(vertex_part_labels(model), minlength=model.n_parts)
    parts = [int(p) for p in np.argsort(-counts, kind="stable")[:n_parts]]
    R0 = np.asarray(c.part_rotations, np.float64)
    cands = []
    for part in parts:
        for ax in range(3):
            for a in s.hop.angles_deg:
                for sgn in (1.0, -1.0):
                    R = R0.copy()
                    R[part] = rotation_from_twist(np.radians(sgn * a) * np.eye(3)[ax]) @ R0[part]
                    cands.append(({"part": part, "axis": "xyz"[ax], "angle_deg": sgn * a}, R))

    def one(i: int) -> tuple[Completion, float]:
        nxt = refit(CompletionState(cands[i][1], c.shape, c.translation))
        return nxt, float(completion_objective(model, nxt, P, N, settings=s)["total"])

    results = fork_map(one, [(i,) for i in range(len(cands))], s.restarts.workers)
    o_c = float(completion_objective(model, c, P, N, settings=s)["total"])
    was_misfit = is_misfit(c.diagnostics)
    rows = []
    for (info, _), (nxt, o_n) in zip(cands, results):
        rows.append({**info, "objective_change": o_n - o_c,
                     "misfit": bool(is_misfit(nxt.diagnostics) and not was_misfit), "accepted": False})
    order = sorted(range(len(rows)), key=lambda i: rows[i]["objective_change"])
    record = {"parts": parts, "candidates": len(cands), "accepted": False, "refits": [rows[i] for i in order]}
    best = next((i for i in order if not rows[i]["misfit"]), None)
    if best is not None and rows[best]["objective_change"] < 0:
        rows[best]["accepted"] = record["accepted"] = True
        c = results[best][0]
    record["seconds"] = time.perf_counter() - t0
    return c, record


def hop_settings(s: CompletionSettings, c: Completion) -> CompletionSettings:
    """The part hop's refit: ``hop_gauss_newton_iterations`` Gauss-Newton iterations and one
    round from the candidate, gated as the converged fit ``c`` was."""
    return s.merged({"alternation": {"correspondence_rounds": 1, "tolerance": min(s.alternation.tolerance, s.continuation.tolerance), "shape_first_step_only": True, "converged_rounds": max(s.alternation.converged_rounds, 3)}, "continuation": {"rounds": 0, "gauss_newton_iterations": s.hop.gauss_newton_iterations}, "retry": {"runners_up": 0, "search_from_fit": False}, "correspondences": {"max_distance": max(c.diagnostics["final_max_distance_m"], s.correspondences.min_distance)}})
