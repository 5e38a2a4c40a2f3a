"""The retries of a marker-free completion that left part of the scan unexplained
(:class:`Retries`): the fit again from the pose search's runners-up, then from the search run
again from the fit, in rounds; the refits go through the function it is given (the completion
fit's own entry point)."""

from __future__ import annotations

import time
from dataclasses import replace
from functools import partial
from typing import Callable

from scape_core.completion.objective import is_misfit
from scape_core.completion.settings import CompletionSettings
from scape_core.completion.state import Completion, CompletionState
from scape_core.parallel import fork_map, fork_slots


class Retries:
    """A marker-free completion ``first`` that left part of the scan unexplained, fitted again
    from other starts in turn: the starts given to :meth:`run` ((label, () -> CompletionState),
    the search's runners-up), then, given ``search_from`` (CompletionState -> CompletionState: the
    articulated search started from a fit's trunk placement and shape), the search from the first
    fit, repeated from each round's own fit (up to ``s.retry.search_rounds`` rounds) while the
    round explains the scan better than the fit it started from. The first fit that leaves no
    unexplained tail and has a lower truncated scan -> mesh distance than the first completion
    replaces it. Every try is recorded in ``diagnostics["retries"]``; without a better one the
    first completion stands.

    ``refit(state, settings) -> Completion``: the marker-free fit of the scan from ``state``;
    ``t_start``: the :func:`time.perf_counter` the result's ``seconds`` count from."""

    def __init__(self, first: Completion, refit: Callable[[CompletionState, CompletionSettings], Completion],
                 s: CompletionSettings, t_start: float, search_from: Callable | None = None):
        self.first, self.refit, self.s, self.t_start, self.search_from = first, refit, s, t_start, search_from
        self.s_retry = s.merged({"retry": {"runners_up": 0, "search_from_fit": False}, "continuation": {"gauss_newton_iterations": 0}})
        self.two_sided = not first.diagnostics["scan_unexplained"]     # retried for the body test alone
        self.first_d = self.distance(first.diagnostics)
        self.search_rounds = s.retry.search_rounds if search_from is not None else 0
        self.tries: list[dict] = []

    def distance(self, d: dict) -> float:
        """What a retry must lower: the truncated scan -> mesh distance (mm), plus the mesh ->
        scan one when the first fit explained the scan and only its body lay in a void."""
        return d["scan_to_model_truncated_mm"] + ((d.get("model_to_scan_truncated_mm") or 0.0)
                                                  if self.two_sided else 0.0)

    def attempt(self, label: str, make_state: Callable[[], CompletionState]) -> tuple[Completion, bool, dict]:
        """One try from ``make_state()``: (its fit, whether it is taken, its record)."""
        t0 = time.perf_counter()
        c = self.refit(make_state(), self.s_retry)
        d = c.diagnostics
        ok = not is_misfit(d) and self.distance(d) < self.first_d
        return c, ok, {"start": label, "scan_to_model_truncated_mm": d["scan_to_model_truncated_mm"],
                       "model_void_area_fraction": d.get("model_void_area_fraction"),
                       "model_free_space_area_fraction": d.get("model_free_space_area_fraction"),
                       "scan_to_model_tail_ratio": d["scan_to_model_tail_ratio"],
                       "scan_to_model_p95_mm": d["scan_to_model_p95_mm"], "accepted": bool(ok),
                       "seconds": time.perf_counter() - t0}

    def run(self, starts: list) -> Completion:
        """Try ``starts``, then the search from the fit; the completion taken, with the record."""
        best, searched = self.independent(starts)
        if best is self.first and searched is not None:
            best = self.searched_again(searched)
        return self.merged(best)

    def independent(self, starts: list) -> tuple[Completion, Completion | None]:
        """The independent tries (the runners-up, then the first search from the fit) in batches
        on the free CPUs (forked; in a restart's worker once its siblings have finished, else in
        turn); they are taken in order, so the outcome and the record are those of trying them one
        after the other, and a batch's tries after the first accepted one are dropped unrecorded.
        Returns (the fit taken, or ``first``; the first search from the fit's fit, where tried
        without being taken)."""
        s, first = self.s, self.first
        jobs = list(starts) + ([("search from the fit", partial(self.search_from, first.state))]
                               if self.search_rounds else [])
        best, searched = first, None
        i = 0
        while i < len(jobs):
            # as many as there are CPUs free now (a restart's sibling may have finished meanwhile)
            batch = jobs[i:i + fork_slots(s.restarts.workers, len(jobs) - i)]
            outs = fork_map(self.attempt, batch, s.restarts.workers)       # a batch of one runs here
            for k, (c, ok, record) in enumerate(outs):
                self.tries.append(record)
                if ok:
                    best = c
                    break
                if i + k == len(starts):
                    searched = c
            if best is not first:
                break
            i += len(batch)
        return best, searched

    def searched_again(self, searched: Completion) -> Completion:
        """The search from the fit repeated from each round's own fit (from ``searched``, the
        first round's), while a round explains the scan better than the fit it started from;
        returns the round taken, or ``first``."""
        base, c = self.first, searched
        for rnd in range(1, self.search_rounds + 1):
            if self.distance(c.diagnostics) >= self.distance(base.diagnostics):
                break                           # the round did not move the fit closer: stop
            base = c
            if rnd == self.search_rounds:
                break
            c, ok, record = self.attempt(f"search from the fit, round {rnd + 1}",
                                         partial(self.search_from, base.state))
            self.tries.append(record)
            if ok:
                return c
        return self.first

    def merged(self, best: Completion) -> Completion:
        """``best`` with the first fit's initialisation, the tries and, where none was taken, the
        first fit's warnings and one saying so (low confidence)."""
        first, tries = self.first, self.tries
        fd = first.diagnostics
        diag = dict(best.diagnostics)
        diag.update({"init": fd["init"], "init_info": fd["init_info"], "seconds_init": fd["seconds_init"],
                     "retries": tries, "retried_from": None if best is first else {
                         k: fd[k] for k in ("scan_to_model_truncated_mm", "scan_to_model_tail_ratio",
                                            "scan_to_model_p95_mm", "energy")},
                     "seconds": time.perf_counter() - self.t_start})
        if best is first:
            diag["warnings"] = list(fd["warnings"]) + [
                f"no other start explained the scan better ({len(tries)} tried: "
                f"{', '.join(t['start'] for t in tries)})"]
            diag["low_confidence"] = True
        return replace(best, diagnostics=diag)

