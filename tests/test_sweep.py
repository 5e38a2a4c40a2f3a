"""Sweeps: a grid of cases gives identical results serially and on a dask LocalCluster."""

from __future__ import annotations

import pytest

from scape_core.errors import InputError
from scape_sim.cases import tissue_case
from scape_sim.sweep import grid, run_cases


def test_grid_is_the_cartesian_product_in_order():
    assert grid(a=[1, 2], b="xy") == [{"a": 1, "b": "x"}, {"a": 1, "b": "y"}, {"a": 2, "b": "x"}, {"a": 2, "b": "y"}]


def test_local_cluster_results_are_identical_to_the_serial_run():
    cases = grid(pose=["elbows_bent", "squat"], tissue=[0.0, 1.0])
    serial = run_cases(tissue_case, cases, scheduler="serial")
    parallel = run_cases(tissue_case, cases, scheduler="local", workers=2)
    assert parallel == serial
    by = {(r["pose"], r["tissue"]): r for r in serial}
    assert by[("squat", 0.0)]["max_offset_mm"] == 0.0
    assert by[("squat", 1.0)]["max_offset_mm"] > 3.0


def test_unknown_scheduler_is_refused():
    with pytest.raises(InputError, match="allowed: serial, local, tcp://HOST:PORT"):
        run_cases(tissue_case, grid(pose=["squat", "t_pose"], tissue=[0.0]), scheduler="yarn")
