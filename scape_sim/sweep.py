"""Sweeps: a grid of independent cases, run serially or on dask.distributed.

A sweep case is a plain dict of parameters; a case function ``fn(case, **shared) -> dict``
computes its figures from the case and the sweep's shared inputs alone (every random draw
seeded from the case), so a case gives the same result wherever it runs. :func:`run_cases`
runs the cases

- serially (``scheduler="serial"``),
- on a local dask cluster of worker processes (``scheduler="local"``, the default; the
  cluster binds to 127.0.0.1 only; with ``bokeh`` installed its dashboard runs on a free local
  port, linked in the log), or
- on an existing dask.distributed cluster (``scheduler="cluster"``). Its address comes from
  the caller (``address=``, ``scape run --scheduler tcp://HOST:PORT``) or from dask's own
  configuration (``DASK_SCHEDULER_ADDRESS``, or ``scheduler-address`` in dask.config), never
  from a scenario file: a scenario is data someone may hand you, and must not choose where
  the tool connects. Start a cluster with ``dask scheduler`` on one machine and
  ``dask worker tcp://HOST:8786`` on each (``HOST`` the scheduler's address; ``dask scheduler
  --host 127.0.0.1`` for a cluster on this machine only). The workers need this package
  installed and nothing else: they need not share a filesystem with the submitting machine.

Inputs travel with the tasks, never as paths of the submitting machine: a case dict holds only
plain values (names, numbers, the text of a custom rig file), and the large inputs every case
needs (the SCAPE model file's bytes, for :func:`scape_sim.cases.scan_case`) go in ``shared``:
on a cluster each shared value is scattered to the workers once (``broadcast=True``) and handed
to every case as ``fn(case, **shared)``, instead of being copied into every task.

Results come back in case order, identical to the serial run: every case runs with one
BLAS/OpenMP thread and one torch thread wherever it runs (dask workers do so by default),
so floating-point reductions happen in the same order.
"""

from __future__ import annotations

import importlib.util
import itertools
import logging
import os
import uuid
from typing import Any, Callable, Iterable

log = logging.getLogger(__name__)


def grid(**axes: Iterable[Any]) -> list[dict]:
    """The Cartesian product of named axes as a list of case dicts (last axis fastest)."""
    names = list(axes)
    return [dict(zip(names, values)) for values in itertools.product(*(list(axes[n]) for n in names))]


class _SingleThreaded:
    """Picklable wrapper: call ``fn(case, **shared)`` with BLAS, OpenMP and torch limited to one thread."""

    def __init__(self, fn: Callable[[dict], dict]) -> None:
        self.fn = fn

    def __call__(self, case: dict, shared: dict[str, Any] | None = None) -> dict:
        from threadpoolctl import threadpool_limits

        try:
            import torch
        except ImportError:  # pragma: no cover
            torch = None
        old = torch.get_num_threads() if torch is not None else None
        try:
            if torch is not None:
                torch.set_num_threads(1)
            with threadpool_limits(limits=1):
                return self.fn(case, **(shared or {}))
        finally:
            if torch is not None:
                torch.set_num_threads(old)


SCHEDULERS = ("serial", "local", "cluster")


def cluster_address(address: str | None = None) -> str:
    """The address of the dask cluster for ``scheduler="cluster"``: ``address`` when given, else
    dask's ``scheduler-address`` setting (``DASK_SCHEDULER_ADDRESS``); InputError when neither is set."""
    if address is None:
        import dask

        address = dask.config.get("scheduler-address", None)
    if not address:
        from scape_core.errors import InputError

        raise InputError("scheduler = \"cluster\" needs the cluster's address: pass --scheduler tcp://HOST:PORT "
                         "to scape run, or set DASK_SCHEDULER_ADDRESS")
    return str(address)


def run_cases(fn: Callable[..., dict], cases: list[dict], scheduler: str = "local",
              workers: int | None = None, progress: Callable[[int, int], None] | None = None,
              address: str | None = None, shared: dict[str, Any] | None = None) -> list[dict]:
    """Run ``fn(case, **shared)`` on every case; returns the results in case order.

    scheduler: "serial", "local" (a LocalCluster of ``workers`` processes, default the
    number of cores, bound to 127.0.0.1) or "cluster" (an existing cluster at ``address``, or at
    dask's configured ``scheduler-address``; see :func:`cluster_address`).
    shared: inputs every case needs (keyword arguments of ``fn``; picklable, e.g. a model file's
    bytes); on dask each is scattered to every worker once, not sent with every task.
    """
    if scheduler not in SCHEDULERS:
        from scape_core.errors import InputError

        raise InputError(f"scheduler: {scheduler!r} is not allowed; allowed: {', '.join(SCHEDULERS)}")
    shared = dict(shared or {})
    bad = [k for k in shared if not (isinstance(k, str) and k.isidentifier()) or k == "case"]
    if bad:
        from scape_core.errors import InputError

        raise InputError(f"shared: {', '.join(map(repr, bad))} cannot be a keyword argument of the case function")
    if not cases:
        return []
    fn = _SingleThreaded(fn)
    if scheduler == "serial" or len(cases) == 1:
        out = []
        for i, case in enumerate(cases):
            out.append(fn(case, shared))
            if progress:
                progress(i + 1, len(cases))
        return out
    from dask.distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler == "local":
        n = workers or max(1, min(len(cases), os.cpu_count() or 1))
        # dask's dashboard (bokeh installed) on a free local port, its link in the log
        dashboard = "127.0.0.1:0" if importlib.util.find_spec("bokeh") is not None else None
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=dashboard, silence_logs=logging.WARNING)
        client = Client(cluster)
        if dashboard:
            log.info("sweep: dask dashboard at %s", cluster.dashboard_link)
    else:
        client = Client(cluster_address(address))
        log.info("sweep: on the dask cluster at %s (its dashboard: %s)", client.scheduler.address,
                 client.dashboard_link)
    try:
        if shared and not client.scheduler_info().get("workers"):
            # scattering needs a worker to hold the data; tasks alone would wait for one too
            log.info("sweep: waiting for a dask worker to join the cluster")
            client.wait_for_workers(1)
        # keys unique to this call: two sweeps on one long-lived cluster never share a result
        token = uuid.uuid4().hex[:12]
        # each shared input goes to every worker once, under a key of its own, and the tasks name
        # it by its future, which the worker replaces by the value (scattered as a one-item list:
        # dask would unpack a list, tuple or dict value into one future per item, a dict under
        # its own keys)
        scattered = {k: client.scatter([v], broadcast=True, hash=False)[0] for k, v in shared.items()}
        futures = [client.submit(fn, case, scattered, key=f"case-{token}-{i}", pure=False)
                   for i, case in enumerate(cases)]
        index = {f.key: i for i, f in enumerate(futures)}
        results: list[Any] = [None] * len(cases)
        for done, fut in enumerate(as_completed(futures), start=1):
            results[index[fut.key]] = fut.result()
            if progress:
                progress(done, len(cases))
        return results
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
