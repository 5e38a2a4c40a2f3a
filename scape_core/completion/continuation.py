"""The continuation of a self-initialised scan fit (:class:`Continuation`): more correspondence
rounds in chunks from its pose, shape and distance gate, every second chunk from the state
extrapolated from the two before (:func:`extrapolate_state`), then on a single view the part hop.
The refits go through the function it is given (the completion fit's own entry point)."""

from __future__ import annotations

import time
from dataclasses import replace
from functools import partial
from typing import Any, Callable

import numpy as np

from scape_core.completion.hops import hop_settings, part_hop
from scape_core.completion.objective import is_misfit, standing_warnings
from scape_core.completion.settings import CompletionSettings, hop_parts_for
from scape_core.completion.state import Completion, CompletionState
from scape_core.geometry.rotations import rotation_from_twist, twist


class Continuation:
    """A scan fit continued from its pose, shape and last distance gate for up to
    ``s.continuation.rounds`` more rounds (limbs slide home only part of the way per round), with the
    tighter ``refine_tolerance`` held for 3 rounds in a row and the shape refitted once per round.

    The rounds go in chunks of ``s.continuation.chunk``; the pose drifts the same way chunk after chunk,
    so every second chunk starts from the state extrapolated from the two before (each part
    rotation, the shape and the translation moved ``s.continuation.extrapolation`` times the last chunk's
    change further); a chunk that ends explaining the scan worse (truncated scan -> mesh distance)
    than the fit it jumped from is run again from that fit. A chunk that leaves part of the scan
    unexplained (the tail test) after a fit that did not ends the continuation, and is not taken
    (``diagnostics["stopped_at_a_tail"]``). Without markers, on a scan that asks for it
    (:func:`hop_parts_for`), the part hop follows. Diagnostics and warnings are the last chunk's,
    with the first fit's initialisation and retry records; the log holds every fit.

    ``refit(state, settings) -> Completion``: the fit of the scan (points P (k, 3) m, unit
    normals N (k, 3)) from ``state``; ``markers_given``: the fits have markers (no part hop);
    ``t_start``: the :func:`time.perf_counter` the result's ``seconds`` count from; ``on_step``:
    optional, told the name of each step as it begins (:func:`continuation_steps`)."""

    def __init__(self, refit: Callable[[CompletionState, CompletionSettings], Completion], model: Any,
                 markers_given: bool, P: np.ndarray, N: np.ndarray, s: CompletionSettings, t_start: float,
                 on_step: Callable[[str], None] | None = None):
        self.refit, self.model, self.markers_given = refit, model, markers_given
        self.P, self.N, self.s, self.t_start = P, N, s, t_start
        self.on_step = on_step
        self.step_names = continuation_steps(s, markers_given, N)
        self.logs: list[dict] = []              # the continued fits' log records, renumbered
        self.extrapolated = self.rejected = 0   # jumps kept and undone
        self.gn_record = None                   # the last Gauss-Newton stage's record

    def run(self, first: Completion) -> Completion:
        """Continue ``first``; the completion with the merged diagnostics and log."""
        c, stopped = self.chunks(first)
        c, hop = self.hop(first, c, stopped)
        return self.merged(first, c, hop, stopped)

    def chunk_settings(self, c: Completion, done: int) -> CompletionSettings:
        """The settings of the chunk after ``done`` continued rounds, gated as ``c`` ended: no
        continuation or retry of its own, the Gauss-Newton stage in the first chunk only."""
        s = self.s
        chunk = s.continuation.chunk if s.continuation.chunk > 0 else s.continuation.rounds
        return s.merged({"alternation": {"correspondence_rounds": min(chunk, s.continuation.rounds - done), "tolerance": min(s.alternation.tolerance, s.continuation.tolerance), "shape_first_step_only": True, "converged_rounds": max(s.alternation.converged_rounds, 3)}, "continuation": {"rounds": 0, "gauss_newton_iterations": s.continuation.gauss_newton_iterations if done == 0 else 0}, "retry": {"runners_up": 0, "search_from_fit": False}, "correspondences": {"max_distance": max(c.diagnostics["final_max_distance_m"], s.correspondences.min_distance)}})

    def next_chunk(self, c: Completion, prev: Completion | None,
                   s_more: CompletionSettings) -> tuple[Completion, Completion | None]:
        """The chunk after ``c`` (from the state extrapolated from ``prev`` and ``c`` where there is
        a ``prev``, undone if it explains the scan worse); returns (it, the ``prev`` of the next)."""
        s = self.s
        jump = None
        if prev is not None and s.continuation.extrapolation > 0:
            jump = extrapolate_state(prev.state, c.state, s.continuation.extrapolation)
        nxt = self.refit(jump if jump is not None else c.state, s_more)
        if jump is not None:
            if nxt.diagnostics["scan_to_model_truncated_mm"] > c.diagnostics["scan_to_model_truncated_mm"]:
                nxt = self.refit(c.state, s_more)  # the jump made the fit worse: this chunk again from where it was
                self.rejected += 1
            else:
                self.extrapolated += 1
            return nxt, None
        # a chunk that began with the Gauss-Newton stage moved far in one go: no drift to extrapolate
        return nxt, (None if s_more.continuation.gauss_newton_iterations else c)

    def add_log(self, first: Completion, fit: Completion, prefix: str) -> None:
        """``fit``'s log records, numbered on from ``first``'s and those kept so far, their stage
        prefixed."""
        n0 = len(first.log) + len(self.logs)
        self.logs.extend({**r, "iteration": r["iteration"] + n0, "stage": prefix + r["stage"]} for r in fit.log)

    def chunks(self, first: Completion) -> tuple[Completion, bool]:
        """The chunks from ``first`` until ``refine_rounds`` rounds are done, a chunk converges or
        one ends flagged after an unflagged fit; returns (the last fit taken, whether it stopped
        at such a chunk)."""
        s = self.s
        c, prev = first, None
        done = 0
        k = 0
        while done < s.continuation.rounds:
            if self.on_step:
                self.on_step(self.step_names[k])
            k += 1
            s_more = self.chunk_settings(c, done)
            nxt, prev = self.next_chunk(c, prev, s_more)
            if is_misfit(nxt.diagnostics) and not is_misfit(c.diagnostics):
                return c, True          # refining must not misplace a limb (the scan or body tests): keep c
            if "gauss_newton" in nxt.diagnostics:
                self.gn_record = nxt.diagnostics["gauss_newton"]
            self.add_log(first, nxt, "continued: ")
            done += s_more.alternation.correspondence_rounds
            c = nxt
            if c.diagnostics["converged"]:
                break
        return c, False

    def hop(self, first: Completion, c: Completion, stopped: bool) -> tuple[Completion, dict | None]:
        """The part hop (:func:`part_hop`) of the continued fit ``c`` where the scan asks for one,
        the fit has no markers and did not stop at a tail; returns (the fit, its record or None)."""
        s = self.s
        n_hop = hop_parts_for(s, self.N)
        if not (n_hop > 0 and s.continuation.gauss_newton_iterations > 0 and not self.markers_given and not stopped):
            return c, None
        if self.on_step:
            self.on_step(HOP_STEP)
        s_hop = hop_settings(s, c)
        c, hop = part_hop(c, self.model, self.P, self.N, n_hop, s, partial(self.refit, settings=s_hop))
        if hop["accepted"]:
            self.add_log(first, c, "part hop: ")
            self.gn_record = c.diagnostics.get("gauss_newton", self.gn_record)
        return c, hop

    def merged(self, first: Completion, c: Completion, hop: dict | None, stopped: bool) -> Completion:
        """The continued fit ``c`` with the first fit's initialisation and retry records, the
        continuation's own record, every fit's log and the warnings that still stand."""
        fd = first.diagnostics
        diag = dict(c.diagnostics)
        for k in ("init", "init_info", "seconds_init", "retries", "retried_from"):
            if k in fd:
                diag[k] = fd[k]
        diag.update({"iterations": len(first.log) + len(self.logs), "rounds_continued": len(self.logs),
                     "part_hop": hop, "extrapolations": {"kept": self.extrapolated, "undone": self.rejected},
                     "stopped_at_a_tail": stopped, "gauss_newton": self.gn_record,
                     "seconds": time.perf_counter() - self.t_start,
                     "before_continuing": {k: fd[k] for k in ("scan_to_model_truncated_mm", "scan_to_model_tail_ratio",
                                                              "scan_to_model_p95_mm", "energy")}})
        # the initialisation's and the retry's verdicts still stand
        kept = standing_warnings(fd)
        diag["warnings"] = list(c.diagnostics["warnings"]) + kept
        diag["low_confidence"] = bool(c.diagnostics["low_confidence"] or kept)
        return replace(c, diagnostics=diag, log=first.log + tuple(self.logs))


#: the name of the part hop's step (:func:`continuation_steps`)
HOP_STEP = "part hop"


def continuation_steps(s: CompletionSettings, markers_given: bool, N: np.ndarray) -> list[str]:
    """The steps a :class:`Continuation` with settings ``s`` may take, in order: its chunks
    ("continuation 1 of 3", ...; "continuation" for one), then the part hop where it may run (no
    markers, a scan with unit normals N (k, 3) that asks for one, the Gauss-Newton stage on). A
    chunk that converges ends the chunks early."""
    rounds = s.continuation.rounds
    chunk = s.continuation.chunk if s.continuation.chunk > 0 else rounds
    n = -(-rounds // chunk) if rounds > 0 else 0
    names = ["continuation"] if n == 1 else [f"continuation {k + 1} of {n}" for k in range(n)]
    if hop_parts_for(s, N) > 0 and s.continuation.gauss_newton_iterations > 0 and not markers_given:
        names.append(HOP_STEP)
    return names


def extrapolate_state(a: CompletionState, b: CompletionState, factor: float) -> CompletionState:
    """State b moved ``factor`` times its change from a further: each part rotation R_b becomes
    exp(factor log(R_b R_a^T)) R_b; the shape and the translation move linearly."""
    D = np.einsum("lab,lcb->lac", b.part_rotations, a.part_rotations)            # R_b R_a^T
    R = rotation_from_twist(factor * twist(D)) @ b.part_rotations
    shape = None if b.shape is None else b.shape + factor * (b.shape - a.shape)
    return CompletionState(R, shape, b.translation + factor * (b.translation - a.translation))
