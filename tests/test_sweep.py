"""Sweeps: a grid of cases gives identical results serially and on a dask LocalCluster."""

from __future__ import annotations

import pytest

from scape_core.errors import InputError
from scape_sim.cases import tissue_case
from scape_sim.sweep import grid, run_cases


def test_grid_is_the_cartesian_product_in_order():
    assert grid(a=[1, 2], b="xy") == [{"a": 1, "b": "x"}, {"a": 1, "b": "y"}, {"a": 2, "b": "x"}, {"a": 2, "b": "y"}]


CASES = grid(pose=["elbows_bent", "squat"], tissue=[0.0, 1.0])


@pytest.fixture(scope="module")
def serial():
    return run_cases(tissue_case, CASES, scheduler="serial")


def test_local_cluster_results_are_identical_to_the_serial_run(serial):
    cases = CASES
    parallel = run_cases(tissue_case, cases, scheduler="local", workers=2)
    assert parallel == serial
    by = {(r["pose"], r["tissue"]): r for r in serial}
    assert by[("squat", 0.0)]["max_offset_mm"] == 0.0
    assert by[("squat", 1.0)]["max_offset_mm"] > 3.0


def test_unknown_scheduler_is_refused():
    with pytest.raises(InputError, match="allowed: serial, local, cluster"):
        run_cases(tissue_case, grid(pose=["squat", "t_pose"], tissue=[0.0]), scheduler="yarn")
    with pytest.raises(InputError, match="allowed: serial, local, cluster"):
        run_cases(tissue_case, grid(pose=["squat", "t_pose"], tissue=[0.0]), scheduler="tcp://127.0.0.1:1")


def test_cluster_scheduler_takes_its_address_from_the_caller_or_dask_config(serial):
    """scheduler="cluster" runs on an existing cluster at the address the caller or dask's
    configuration gives, with the same results as a serial run; two sweeps on one cluster keep
    their own results (their task keys differ)."""
    import dask
    from dask.distributed import LocalCluster

    from scape_sim.sweep import cluster_address

    with dask.config.set({"scheduler-address": None}):
        with pytest.raises(InputError, match="needs the cluster's address"):
            cluster_address()
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        assert run_cases(tissue_case, CASES, scheduler="cluster", address=cluster.scheduler_address) == serial
        with dask.config.set({"scheduler-address": cluster.scheduler_address}):
            # a second sweep on the same cluster, other cases in another order: its own results
            assert run_cases(tissue_case, CASES[::-1][:2], scheduler="cluster") == serial[::-1][:2]


def test_a_scenario_cannot_make_the_tool_open_a_network_connection(tmp_path):
    """A scenario naming a scheduler address is refused before any work, and a scenario asking for
    "cluster" without an address from the command line or dask's configuration is refused too:
    a listening socket on this machine sees no connection either way."""
    import socket

    import dask
    from typer.testing import CliRunner

    from scape_sim.cli import app

    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)
    srv.settimeout(0.5)
    port = srv.getsockname()[1]
    try:
        for sched, message in ((f"tcp://127.0.0.1:{port}", "may not name a network address"),
                               (f"127.0.0.1:{port}", "may not name a network address"),
                               ("cluster", "needs the cluster's address")):
            scn = tmp_path / "s.toml"
            scn.write_text(f'name = "x"\n[sweep]\nscheduler = "{sched}"\ncomplete = false\n')
            with dask.config.set({"scheduler-address": None}):
                res = CliRunner().invoke(app, ["run", str(scn), "--out", str(tmp_path / "r")])
            assert res.exit_code == 2, res.output
            assert message in res.output and "Traceback" not in res.output
            with pytest.raises(socket.timeout):
                srv.accept()
        assert not (tmp_path / "r" / "stages").exists()
    finally:
        srv.close()
