"""Independent jobs in forked worker processes (the completion's restarts, the pose search's stages).

Shapes: none; never imports scape_sim.
"""

from __future__ import annotations

from typing import Any, Callable

#: what the forked workers run (set just before the fork; copy-on-write, nothing pickled in)
_FORK_JOB: dict[str, Any] = {}


def _fork_job(i: int) -> Any:
    return _FORK_JOB["fn"](*_FORK_JOB["args"][i])


def fork_slots(workers: int, jobs: int) -> int:
    """How many of ``jobs`` jobs :func:`fork_map` would run at once with ``workers`` (0: as many
    as CPUs): 1 where it cannot fork (the platform does not, or this is a worker process)."""
    import multiprocessing as mp
    import os

    n = min(jobs, workers if workers > 0 else (os.cpu_count() or 1))
    if n <= 1 or "fork" not in mp.get_all_start_methods() or mp.current_process().daemon:
        return 1
    return n


def fork_map(fn: Callable, args: list, workers: int) -> list:
    """[fn(*a) for a in args], in up to ``workers`` forked processes (0: as many as CPUs) where
    that is possible: the platform forks, there are several jobs and CPUs, and this is not a worker
    process itself (daemonic processes cannot have children). ``fn`` may be a closure: the
    children inherit it by the fork; only the results are pickled back."""
    import multiprocessing as mp

    n = fork_slots(workers, len(args))
    if n <= 1:
        return [fn(*a) for a in args]
    _FORK_JOB.update(fn=fn, args=args)
    try:
        with mp.get_context("fork").Pool(n) as pool:
            return pool.map(_fork_job, range(len(args)), chunksize=1)
    finally:
        _FORK_JOB.clear()
