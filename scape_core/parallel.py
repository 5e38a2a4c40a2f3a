"""Independent jobs in forked worker processes (the completion's restarts, the pose search's stages).

Two kinds of worker: :func:`fork_map`'s pool workers run their job alone (a worker cannot fork
again, so whatever its job would run in parallel runs in turn there); with ``share=True`` each
job gets its own forked process that may fork in turn, onto the CPUs its siblings have left: a
job that finishes early hands its CPU to the ones still running (a completion restart still
retrying, say). Either way the results are those of running the jobs one after the other.

Shapes: none; never imports scape_sim.
"""

from __future__ import annotations

import os
from typing import Any, Callable

#: what the forked workers run (set just before the fork; copy-on-write, nothing pickled in)
_FORK_JOB: dict[str, Any] = {}


#: in a worker of ``fork_map(share=True)``: the count of its siblings' jobs still running, itself
#: included (a shared ``multiprocessing.Value``); None elsewhere
_SIBLINGS: Any = None


def _fork_job(i: int) -> Any:
    return _FORK_JOB["fn"](*_FORK_JOB["args"][i])


def _cpus() -> int:
    return os.cpu_count() or 1


def fork_slots(workers: int, jobs: int) -> int:
    """How many of ``jobs`` jobs :func:`fork_map` would run at once with ``workers`` (0: as many
    as CPUs): 1 where it cannot fork (the platform does not, or this is a pool worker); in a
    worker of ``fork_map(share=True)``, at most the CPUs its siblings still running leave."""
    import multiprocessing as mp

    n = min(jobs, workers if workers > 0 else _cpus())
    if n <= 1 or "fork" not in mp.get_all_start_methods() or mp.current_process().daemon:
        return 1
    if _SIBLINGS is not None:
        n = min(n, _cpus() - (_SIBLINGS.value - 1))
    return max(1, n)


def _shared_job(i: int, conn: Any, running: Any) -> None:
    """Body of one ``fork_map(share=True)`` worker: job i, its result (or exception) sent back."""
    global _SIBLINGS
    _SIBLINGS = running
    try:
        out = (True, _FORK_JOB["fn"](*_FORK_JOB["args"][i]))
    except BaseException as e:          # noqa: BLE001 - re-raised in the parent
        out = (False, e)
    with running.get_lock():            # this CPU is free for the siblings from now on
        running.value -= 1
    try:
        conn.send(out)
    except Exception as e:              # an unpicklable result or exception
        conn.send((False, RuntimeError(f"fork_map worker {i}: its result could not be sent back: {e!r}")))
    conn.close()


def fork_map(fn: Callable, args: list, workers: int, share: bool = False) -> list:
    """[fn(*a) for a in args], in up to ``workers`` forked processes (0: as many as CPUs) where
    that is possible: the platform forks, there are several jobs and CPUs, and this is not a pool
    worker itself (daemonic processes cannot have children). ``fn`` may be a closure: the children
    inherit it by the fork; only the results are pickled back. share: when every job gets a
    CPU, each runs in its own process that may fork again (:func:`fork_slots` there counts the
    CPUs its finished siblings have freed); else as without it."""
    import multiprocessing as mp

    n = fork_slots(workers, len(args))
    if n <= 1:
        return [fn(*a) for a in args]
    _FORK_JOB.update(fn=fn, args=args)
    try:
        if share and n >= len(args):
            return _shared_map(mp.get_context("fork"), len(args))
        with mp.get_context("fork").Pool(n) as pool:
            return pool.map(_fork_job, range(len(args)), chunksize=1)
    finally:
        _FORK_JOB.clear()


def _shared_map(ctx: Any, n: int) -> list:
    """The ``share=True`` path of :func:`fork_map`: n jobs (set in ``_FORK_JOB``), one process each."""
    running = ctx.Value("i", n)
    procs = []
    try:
        for i in range(n):
            r, w = ctx.Pipe(duplex=False)
            p = ctx.Process(target=_shared_job, args=(i, w, running), daemon=False)
            p.start()
            w.close()
            procs.append((p, r))
        out = []
        for i, (p, r) in enumerate(procs):
            try:
                ok, val = r.recv()
            except EOFError:
                p.join()
                raise RuntimeError(f"fork_map worker {i} ended without a result (exit code {p.exitcode})") from None
            p.join()
            if not ok:
                raise val
            out.append(val)
        return out
    finally:
        for p, r in procs:
            if p.is_alive():
                p.terminate()
                p.join()
            r.close()
