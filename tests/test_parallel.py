"""Forked workers (scape_core.parallel): the same results as one after the other; with
``share=True`` a worker forks again onto the CPUs its finished siblings have left."""

from __future__ import annotations

import multiprocessing as mp
import os
import time

import pytest

from scape_core import parallel
from scape_core.parallel import fork_map, fork_slots

forks = pytest.mark.skipif("fork" not in mp.get_all_start_methods() or (os.cpu_count() or 1) < 2,
                           reason="needs fork and two CPUs")


@forks
@pytest.mark.parametrize("share", [False, True])
def test_fork_map_gives_the_results_in_order_of_a_plain_loop(share):
    base = 7                                              # a closure: inherited by the fork
    args = [(i, i * i) for i in range(2)]
    out = fork_map(lambda a, b: (a + base, b, os.getpid()), args, 0, share=share)
    assert [o[:2] for o in out] == [(a + base, b) for a, b in args]
    assert all(o[2] != os.getpid() for o in out)          # really in other processes
    assert fork_map(lambda a, b: a - b, args, 1, share=share) == [a - b for a, b in args]


@forks
def test_a_shared_worker_forks_onto_the_cpu_its_sibling_has_freed():
    """While both jobs run each sees one slot; once its sibling has finished, the other sees the
    CPUs again and its own fork_map really forks (other processes)."""
    ctx = mp.get_context("fork")
    started, first_done = ctx.Event(), ctx.Event()

    def job(k):
        if k == 0:
            assert started.wait(30)
            slots = fork_slots(0, 2)                      # the sibling waits for us: still running
            first_done.set()
            return slots, None
        started.set()
        assert first_done.wait(30)
        t0 = time.monotonic()
        while parallel._SIBLINGS.value > 1 and time.monotonic() - t0 < 30:
            time.sleep(0.01)
        pids = fork_map(lambda x: os.getpid(), [(1,), (2,)], 0)
        return fork_slots(0, 2), (os.getpid(), pids)

    (slots0, _), (slots1, (pid, pids)) = fork_map(job, [(0,), (1,)], 0, share=True)
    assert slots0 == 1
    assert slots1 == 2
    assert all(p != pid for p in pids)


@forks
def test_pool_workers_run_nested_jobs_in_turn_and_errors_reach_the_caller():
    assert fork_map(lambda: fork_slots(0, 2), [(), ()], 0) == [1, 1]

    def boom(k):
        if k == 1:
            raise ValueError("job 1 failed")
        return k

    for share in (False, True):
        with pytest.raises(ValueError, match="job 1 failed"):
            fork_map(boom, [(0,), (1,)], 0, share=share)
    assert parallel._SIBLINGS is None


@forks
def test_beside_runs_in_another_process_while_the_caller_goes_on():
    from scape_core.parallel import Beside

    ctx = mp.get_context("fork")
    go = ctx.Event()

    def job(a):
        assert go.wait(30)                 # runs only once the caller, still going, says so
        return a + 1, os.getpid()

    b = Beside(job, 41)
    assert not b.done()
    go.set()
    val, pid = b.result()
    assert b.done()
    assert val == 42 and pid != os.getpid()
    assert b.result() == (42, pid)                         # asked again: the same answer

    def fails():
        raise ValueError("no such thing")

    with pytest.raises(ValueError, match="no such thing"):
        Beside(fails).result()


def test_beside_without_a_second_cpu_runs_when_asked(monkeypatch):
    from scape_core.parallel import Beside

    monkeypatch.setattr(parallel, "_cpus", lambda: 1)
    calls = []
    b = Beside(lambda: calls.append(os.getpid()) or "done")
    assert calls == [] and not b.done()                    # nothing has run yet
    assert b.result() == "done" and calls == [os.getpid()] and b.done()
