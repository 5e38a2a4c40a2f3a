"""Accuracy regression: the quickstart's metrics against its thresholds (scape_sim/thresholds/).

The quickstart scenario runs end to end here (as `make demo` runs it); a figure that moved
past its threshold fails the build with its name, value and bound. To update the
thresholds after an intended change, see README.md ("Accuracy regression thresholds").
"""

from __future__ import annotations

from pathlib import Path

import pytest

from scape_core.errors import InputError
from scape_core.io.files import read_json
from scape_sim.regression import QUICKSTART_THRESHOLDS as THRESHOLDS
from scape_sim.regression import check, load_thresholds, suggest

REPO = Path(__file__).resolve().parents[1]


def _metrics(**figs):
    stages: dict = {}
    for k, v in figs.items():
        stage, name = k.split("__")
        stages.setdefault(stage, {"metrics": {}})["metrics"][name] = v
    return {"stages": stages}


def test_check_names_the_figure_that_moved():
    th = {"a.err_mm": {"max": 5.0}, "a.share": {"min": 0.9}, "b.gone": {"max": 1.0}}
    rows = check(_metrics(a__err_mm=6.5, a__share=0.95), th)
    assert [r.ok for r in rows] == [False, True, False]
    assert rows[0].message == "a.err_mm = 6.5 rose above its maximum 5"
    assert rows[2].message == "b.gone: missing from the metrics"
    assert "fell below its minimum 0.9" in check(_metrics(a__share=0.5), {"a.share": {"min": 0.9}})[0].message


def test_suggest_recentres_bounds_and_round_trips(tmp_path):
    """The documented rule: the worst run plus 25 % (or the table's margin), or the runs' spread
    where that is larger; every bound gets a generated comment and the margin is kept."""
    th = {"a.err_mm": {"max": 5.0}, "a.share": {"min": 0.9, "margin": 0.05}}
    text = suggest(_metrics(a__err_mm=4.0, a__share=0.95), th)
    p = tmp_path / "t.toml"
    p.write_text(text)
    back = load_thresholds(p)
    assert back["a.err_mm"]["max"] == pytest.approx(5.0) and back["a.share"]["min"] == pytest.approx(0.9025)
    assert back["a.share"]["margin"] == 0.05
    assert "max = 5    # measured 4; rule: +25 %" in text and "min = 0.9025    # measured 0.95; rule: -5 %" in text
    # two runs: the worst one is the base; a spread wider than the margin widens the bound
    text = suggest(_metrics(a__err_mm=4.0, a__share=0.95), th, others=[(_metrics(a__err_mm=3.0, a__share=0.7), "b")])
    p.write_text(text)
    back = load_thresholds(p)
    assert back["a.err_mm"]["max"] == pytest.approx(5.0)          # 4 + max(1.0, 1.0)
    assert back["a.share"]["min"] == pytest.approx(0.7 - 0.25)     # spread 0.25 > 5 % of 0.7
    assert "rule: spread 0.25 of 2 runs" in text


def test_bad_thresholds_file_is_a_clear_error(tmp_path):
    p = tmp_path / "t.toml"
    p.write_text('["a.b"]\nmaximum = 3\n')
    with pytest.raises(InputError, match=r"a.b: unknown key\(s\) maximum; allowed: min, max"):
        load_thresholds(p)


def test_quickstart_metrics_are_within_the_stored_thresholds(tmp_path):
    """The quickstart end to end, as make demo runs it but for the report's renders (the report
    has its own tests; no figure depends on them)."""
    import dataclasses

    from scape_sim.runner import run_scenario
    from scape_sim.scenario import load_scenario

    scn = load_scenario(REPO / "scenarios" / "quickstart.toml")
    scn = dataclasses.replace(scn, report=dataclasses.replace(scn.report, renders=0))
    metrics = run_scenario(scn, tmp_path / "quickstart")
    rows = check(metrics, load_thresholds(THRESHOLDS))
    bad = [r.message for r in rows if not r.ok]
    assert not bad, "accuracy regression: " + "; ".join(bad)
    # the scans registered two at a time and the baseline case fitted last (its nricp beside the
    # other fits) still list in their own order
    stages = tmp_path / "quickstart" / "stages"
    scans = [r["scan"] for r in read_json(stages / "register" / "registrations.json")["scans"]]
    assert scans == [f"pose/pose_{k:03d}" for k in range(4)]
    comp = read_json(stages / "completion" / "completions.json")["rows"]
    assert [r["case"] for r in comp] == sorted(r["case"] for r in comp)
    assert {"nricp", "poisson"} <= {r["method"] for r in comp if r["case"] == "heldout_00"}


def test_check_command_takes_a_run_directory_or_its_metrics_file(tmp_path):
    import json

    from typer.testing import CliRunner

    from scape_sim.cli import app

    th = tmp_path / "t.toml"
    th.write_text('["a.err_mm"]\nmax = 5.0\n')
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.json").write_text(json.dumps(_metrics(a__err_mm=4.0)))
    for arg in (run, run / "metrics.json"):
        r = CliRunner().invoke(app, ["check", str(arg), "--thresholds", str(th)])
        assert r.exit_code == 0 and "all 1 figures within" in r.output, r.output
    empty = tmp_path / "empty"
    empty.mkdir()
    r = CliRunner().invoke(app, ["check", str(empty), "--thresholds", str(th)])
    assert r.exit_code != 0 and "metrics.json: file not found" in r.output and "Traceback" not in r.output, r.output
