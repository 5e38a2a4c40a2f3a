"""Independent jobs in forked worker processes (the completion's restarts, the pose search's stages).

Two kinds of worker: :func:`fork_map`'s pool workers run their job alone (a worker cannot fork
again, so whatever its job would run in parallel runs in turn there); with ``share=True`` each
job gets its own forked process that may fork in turn, onto the CPUs its siblings have left: a
job that finishes early hands its CPU to the ones still running (a completion restart still
retrying, say). Either way the results are those of running the jobs one after the other.

Shapes: none; never imports scape_sim.
"""

from __future__ import annotations

import functools
import multiprocessing as mp
import os
from typing import Any, Callable

#: the one piece of process context: in a worker of ``fork_map(share=True)``, the count of its
#: siblings' jobs still running, itself included (a shared ``multiprocessing.Value``, set in the
#: child right after the fork); None in every other process
_SIBLINGS: Any = None


def one_blas_thread(fn: Callable) -> Callable:
    """Decorator: run ``fn`` with the BLAS libraries' thread pools limited to one thread
    (threadpoolctl), for code whose BLAS calls are small (thin least squares, matrix-vector
    products) while its other cores are busy with its own work (a worker thread, forked
    processes): after each call OpenBLAS's idle threads spin for a while and take that CPU."""
    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1, user_api="blas"):
            return fn(*args, **kwargs)
    return wrapper


def _cpus() -> int:
    return os.cpu_count() or 1


def fork_slots(workers: int, jobs: int) -> int:
    """How many of ``jobs`` jobs :func:`fork_map` would run at once with ``workers`` (0: as many
    as CPUs): 1 where it cannot fork (the platform does not, or this is a pool worker); in a
    worker of ``fork_map(share=True)``, at most the CPUs its siblings still running leave."""
    n = min(jobs, workers if workers > 0 else _cpus())
    if n <= 1 or "fork" not in mp.get_all_start_methods() or mp.current_process().daemon:
        return 1
    if _SIBLINGS is not None:
        n = min(n, _cpus() - (_SIBLINGS.value - 1))
    return max(1, n)


def _run_job(fn: Callable, args: list, i: int) -> tuple[bool, Any]:
    try:
        return True, fn(*args[i])
    except BaseException as e:          # noqa: BLE001 - re-raised in the parent
        return False, e


def _send(conn: Any, i: int, out: tuple[bool, Any]) -> None:
    try:
        conn.send((i, *out))
    except Exception as e:              # an unpicklable result or exception
        conn.send((i, False, RuntimeError(f"fork_map worker {i}: its result could not be sent back: {e!r}")))


def _pool_worker(fn: Callable, args: list, next_job: Any, conn: Any) -> None:
    """A daemonic worker: takes the next job index from the shared counter until none is left."""
    while True:
        with next_job.get_lock():
            i = next_job.value
            next_job.value += 1
        if i >= len(args):
            break
        _send(conn, i, _run_job(fn, args, i))
    conn.close()


def _shared_worker(fn: Callable, args: list, i: int, conn: Any, running: Any) -> None:
    """A ``share=True`` worker: job i alone; its CPU goes back to the siblings when it is done."""
    global _SIBLINGS
    _SIBLINGS = running
    out = _run_job(fn, args, i)
    with running.get_lock():
        running.value -= 1
    _send(conn, i, out)
    conn.close()


def fork_map(fn: Callable, args: list, workers: int, share: bool = False) -> list:
    """[fn(*a) for a in args], in up to ``workers`` forked processes (0: as many as CPUs) where
    that is possible: the platform forks, there are several jobs and CPUs, and this is not a pool
    worker itself (daemonic processes cannot have children). ``fn`` may be a closure: the children
    inherit it and ``args`` by the fork; only the results are pickled back. share: when every job
    gets a CPU, each runs in its own process that may fork again (:func:`fork_slots` there counts
    the CPUs its finished siblings have freed); else as without it. The first failed job's
    exception (in job order) is raised."""
    n = fork_slots(workers, len(args))
    if n <= 1:
        return [fn(*a) for a in args]
    ctx = mp.get_context("fork")
    if share and n >= len(args):
        running = ctx.Value("i", len(args))
        targets = [(_shared_worker, (fn, args, i), (running,), False) for i in range(len(args))]
    else:
        next_job = ctx.Value("i", 0)
        targets = [(_pool_worker, (fn, args, next_job), (), True) for _ in range(n)]
    return _gather(ctx, targets, len(args))


def _gather(ctx: Any, targets: list, n_jobs: int) -> list:
    """Start one process per target (function, leading args, trailing args, daemonic), each
    sending (job index, ok, value) down its own pipe; the results in job order."""
    procs = []
    results: dict[int, tuple[bool, Any]] = {}
    try:
        for target, lead, trail, daemon in targets:
            r, w = ctx.Pipe(duplex=False)
            p = ctx.Process(target=target, args=(*lead, w, *trail), daemon=daemon)
            p.start()
            w.close()
            procs.append((p, r))
        for k, (p, r) in enumerate(procs):
            while True:
                try:
                    i, ok, val = r.recv()
                except EOFError:
                    break
                results[i] = (ok, val)
            p.join()
        missing = [i for i in range(n_jobs) if i not in results]
        if missing:
            raise RuntimeError(f"fork_map worker for job {missing[0]} ended without a result "
                               f"(exit codes {[p.exitcode for p, _ in procs]})")
        for i in range(n_jobs):
            if not results[i][0]:
                raise results[i][1]
        return [results[i][1] for i in range(n_jobs)]
    finally:
        for p, r in procs:
            if p.is_alive():
                p.terminate()
                p.join()
            r.close()


def _beside_worker(fn: Callable, args: tuple, conn: Any) -> None:
    _send(conn, 0, _run_job(fn, [args], 0))
    conn.close()


class Beside:
    """``fn(*args)`` run in a forked process beside the caller, who goes on meanwhile; ``result()``
    waits for it (and raises its exception). Where no second CPU or no fork is at hand (see
    :func:`fork_slots`), ``fn`` runs in the caller at the first ``result()``. ``fn`` must not use
    a thread pool the parent started (torch's, Dr.Jit's): the fork does not carry it."""

    def __init__(self, fn: Callable, *args: Any):
        self._fn, self._args, self._out = fn, args, None
        self._proc = self._conn = None
        if fork_slots(0, 2) > 1:
            ctx = mp.get_context("fork")
            r, w = ctx.Pipe(duplex=False)
            self._proc = ctx.Process(target=_beside_worker, args=(fn, args, w), daemon=True)
            self._proc.start()
            w.close()
            self._conn = r

    def done(self) -> bool:
        """Whether the result is in (or waits in the pipe); in the caller's own turn: once asked."""
        if self._out is not None:
            return True
        return self._proc is not None and self._conn.poll()

    def result(self) -> Any:
        if self._out is None:
            if self._proc is None:
                self._out = _run_job(self._fn, [self._args], 0)
            else:
                try:
                    _, ok, val = self._conn.recv()
                    self._out = (ok, val)
                except EOFError:
                    self._out = (False, RuntimeError(f"the process beside ended without a result "
                                                     f"(exit code {self._proc.exitcode})"))
                finally:
                    self._proc.join()
                    self._conn.close()
        ok, val = self._out
        if not ok:
            raise val
        return val
