"""The accuracy gate (``scape check``, scape_sim/regression.py) never passes vacuously and never
shows a traceback: bad thresholds or malformed metrics are one-line errors (exit 2), a figure
that is missing, not a number or out of bounds is a FAIL row (exit 1)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from scape_core.errors import InputError
from scape_sim.cli import app
from scape_sim.commands.check import writes_onto
from scape_sim.regression import check, load_thresholds, suggest

GOOD_TH = '["a.err_mm"]\nmax = 5.0\n\n["a.share"]\nmin = 0.9\nmax = 1.0\n\n["c.markers.mean_mm"]\nmax = 20\n'


def _metrics(err_mm=4.0, share=0.95, mean_mm=12.0) -> dict:
    return {"stages": {"a": {"metrics": {"err_mm": err_mm, "share": share}, "seconds": 1.0},
                       "c": {"metrics": {"markers.mean_mm": mean_mm}, "seconds": 2.0}}}


def _write(path: Path, content: str | bytes) -> Path:
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content, encoding="utf-8")
    return path


def _files(tmp_path: Path, metrics: str | bytes | dict | list | None = None, th: str | bytes = GOOD_TH) -> tuple[Path, Path]:
    """metrics.json (a dict is dumped as JSON; a str or bytes written as is) and t.toml."""
    m = _metrics() if metrics is None else metrics
    m = json.dumps(m) if isinstance(m, (dict, list)) else m
    return _write(tmp_path / "metrics.json", m), _write(tmp_path / "t.toml", th)


def _cli(*args) -> object:
    return CliRunner().invoke(app, ["check", *map(str, args)])


def _assert_error(r, *needles: str) -> None:
    """Exit 2, exactly one line of output, an ``error:`` line holding every needle, no traceback."""
    lines = r.output.strip().splitlines()
    assert r.exit_code == 2 and isinstance(r.exception, SystemExit), r.output
    assert len(lines) == 1 and lines[0].startswith("error: "), r.output
    assert all(n in lines[0] for n in needles), (needles, r.output)
    assert "Traceback" not in r.output


def _assert_fail(r, *needles: str) -> None:
    """Exit 1, FAIL rows holding every needle, no error line, no traceback."""
    assert r.exit_code == 1 and isinstance(r.exception, SystemExit), r.output
    fails = [ln for ln in r.output.splitlines() if ln.startswith("FAIL  ")]
    assert fails and all(any(n in f for f in fails) for n in needles), (needles, r.output)
    assert "error:" not in r.output and "Traceback" not in r.output


@pytest.mark.parametrize("text", ["", "# only a comment\n\n"])
def test_thresholds_with_no_figures_are_an_error(tmp_path, text):
    m, th = _files(tmp_path, th=text)
    with pytest.raises(InputError, match=r"t\.toml: no thresholds"):
        load_thresholds(th)
    with pytest.raises(InputError, match=r"no thresholds"):
        check(_metrics(), {})
    _assert_error(_cli(m, "--thresholds", th), "t.toml: no thresholds", "would pass anything")
    _assert_error(_cli(m, "--thresholds", th, "--suggest"), "t.toml: no thresholds")


@pytest.mark.parametrize("bound", ["min = nan", "max = inf", "max = -inf", "min = +nan"])
def test_non_finite_bound_is_an_error_naming_file_and_key(tmp_path, bound):
    key = bound.split()[0]
    m, th = _files(tmp_path, th=f'["a.err_mm"]\n{bound}\n')
    msg = f"t.toml: a.err_mm.{key}: expected a finite number"
    with pytest.raises(InputError, match=re.escape(msg)):
        load_thresholds(th)
    with pytest.raises(InputError, match=r"a\.err_mm\.min: expected a finite number"):
        check(_metrics(), {"a.err_mm": {"min": float("nan")}})
    _assert_error(_cli(m, "--thresholds", th), msg)


@pytest.mark.parametrize("text, needle", [
    ('["a.err_mm"]\nmin = 3\nmax = 2\n', "a.err_mm: min 3 is greater than max 2; expected min <= max"),
    ('[a.err_mm]\nmax = 2\n', 'a: expected a table named "STAGE.FIGURE" (quoted'),
    ('["a."]\nmax = 2\n', 'a.: expected a table named "STAGE.FIGURE"'),
    ('x = 1\n', 'x: expected a table named "STAGE.FIGURE"'),
    ('["a.err_mm"]\nmax = "5"\n', "a.err_mm.max: expected a finite number, got '5'"),
    ('["a.err_mm"]\nmax = true\n', "a.err_mm.max: expected a finite number, got True"),
    ('["a.err_mm"]\n', "a.err_mm: unknown key(s) (none given); allowed: min, max"),
])
def test_malformed_threshold_tables_are_an_error(tmp_path, text, needle):
    m, th = _files(tmp_path, th=text)
    with pytest.raises(InputError) as exc:
        load_thresholds(th)
    assert str(exc.value).startswith(f"{th}: ") and needle in str(exc.value)
    _assert_error(_cli(m, "--thresholds", th), "t.toml: " + needle)


def test_missing_figure_is_a_fail_row(tmp_path):
    m, th = _files(tmp_path, th=GOOD_TH + '\n["a.gone"]\nmax = 1\n\n["nostage.x"]\nmin = 0\n')
    rows = check(json.loads(m.read_text()), load_thresholds(th))
    assert [r.ok for r in rows] == [True, True, True, False, False]
    assert rows[3].message == "a.gone: missing from the metrics"
    _assert_fail(_cli(m, "--thresholds", th), "a.gone: missing from the metrics", "nostage.x: missing")


@pytest.mark.parametrize("raw, kind", [
    ('"4.0"', "str '4.0'"), ("true", "bool true"), ('{"v": 4}', "dict"), ("[4]", "list"),
    ("null", "null"), ("NaN", "NaN"), ("Infinity", "inf"), ("-Infinity", "-inf"),
    ("1" + "0" * 400, "an integer too large for a float"),
])
def test_non_number_figure_is_a_fail_row_naming_its_type(tmp_path, raw, kind):
    text = json.dumps(_metrics()).replace('"err_mm": 4.0', f'"err_mm": {raw}')
    m, th = _files(tmp_path, metrics=text)
    row = check(json.loads(text), load_thresholds(th), where=m)[0]
    assert not row.ok and row.value is None
    assert row.message.startswith(f"a.err_mm: expected a finite number, got {kind}"), row.message
    _assert_fail(_cli(m, "--thresholds", th), f"a.err_mm: expected a finite number, got {kind}")


@pytest.mark.parametrize("metrics, needle", [
    ([1, 2], "expected an object ({...}) at the top level, got list"),
    ({"stages": [{"metrics": {}}]}, "stages: expected an object of stage tables, got list"),
    ({"stages": "a"}, "stages: expected an object of stage tables, got str"),
    ({"stages": None}, "stages: expected an object of stage tables, got null"),
    ({"figures": {}}, "stages: missing; expected an object of stage tables"),
    ({"stages": {"a": [1]}}, "stages.a: expected an object (a stage table), got list"),
    ({"stages": {"a": {"metrics": [4.0]}}}, "stages.a.metrics: expected an object of figures, got list"),
    ({"stages": {"a": {"metrics": None}}}, "stages.a.metrics: expected an object of figures, got null"),
])
def test_malformed_metrics_are_an_error_naming_file_and_field(tmp_path, metrics, needle):
    m, th = _files(tmp_path, metrics=metrics)
    for fn in (check, suggest):
        with pytest.raises(InputError) as exc:
            fn(metrics, load_thresholds(th), where=m)
        assert str(exc.value) == f"{m}: {needle}" or str(exc.value).startswith(f"{m}: {needle}"), exc.value
    _assert_error(_cli(m, "--thresholds", th), f"{m}: {needle}")
    _assert_error(_cli(m, "--thresholds", th, "--suggest"), f"{m}: {needle}")


@pytest.mark.parametrize("which, content, needle", [
    ("metrics", b"\x89PNG\r\n\x1a\n\x00\x00", "metrics.json: binary data (NUL bytes), expected a JSON file"),
    ("metrics", b"{\"stages\": \xff}", "metrics.json: not UTF-8 text at byte 11"),
    ("metrics", "{stages: 1}", "metrics.json: not valid JSON"),
    ("thresholds", b"\x00\x01\x02", "t.toml: binary data (NUL bytes), expected a thresholds TOML file"),
    ("thresholds", b'["a.err_mm"]\nmax = 5 # \xe9\n', "t.toml: not UTF-8 text at byte"),
    ("thresholds", '["a.err_mm"\nmax = 5\n', "t.toml: not valid TOML"),
])
def test_unreadable_files_are_an_error(tmp_path, which, content, needle):
    m, th = _files(tmp_path, **{"metrics" if which == "metrics" else "th": content})
    if which == "thresholds":
        with pytest.raises(InputError, match=re.escape(needle)):
            load_thresholds(th)
    for extra in ([], ["--suggest"]):
        _assert_error(_cli(m, "--thresholds", th, *extra), needle)


def test_folders_and_missing_files_are_an_error(tmp_path):
    m, th = _files(tmp_path)
    run = tmp_path / "run"
    run.mkdir()
    _assert_error(_cli(run, "--thresholds", th), "run/metrics.json: file not found",
                  "is a folder without a metrics.json")
    (run / "metrics.json").mkdir()  # a folder where the file should be
    _assert_error(_cli(run, "--thresholds", th), "metrics.json: is a folder, expected a JSON file")
    _assert_error(_cli(tmp_path / "nope.json", "--thresholds", th), "nope.json: file not found")
    _assert_error(_cli(m, "--thresholds", run), "run: is a folder, expected a thresholds TOML file")
    _assert_error(_cli(m, "--thresholds", tmp_path / "no.toml"), "no.toml: file not found")


@pytest.mark.parametrize("raw, kind", [
    ('"4.0"', "got str '4.0'"), ("NaN", "got NaN"), ("Infinity", "got inf"), ('{"v": 1}', "got dict"),
    ("false", "got bool false"),
])
def test_suggest_on_a_non_number_is_an_error_naming_the_figure(tmp_path, raw, kind):
    text = json.dumps(_metrics()).replace('"err_mm": 4.0', f'"err_mm": {raw}')
    m, th = _files(tmp_path, metrics=text)
    needle = f"{m}: stages.a.metrics.err_mm: expected a finite number, {kind}; cannot suggest a bound for a.err_mm"
    with pytest.raises(InputError) as exc:
        suggest(json.loads(text), load_thresholds(th), where=m)
    assert str(exc.value) == needle
    _assert_error(_cli(m, "--thresholds", th, "--suggest"), needle)


def test_suggest_on_a_missing_figure_is_an_error_not_a_dropped_table(tmp_path):
    m, th = _files(tmp_path, th=GOOD_TH + '\n["a.gone"]\nmax = 1\n')
    with pytest.raises(InputError, match=r"stages\.a\.metrics\.gone: missing; cannot suggest a bound for a\.gone"):
        suggest(_metrics(), load_thresholds(th), where=m)
    _assert_error(_cli(m, "--thresholds", th, "--suggest"), f"{m}: stages.a.metrics.gone: missing; cannot suggest")


def test_suggest_onto_its_own_thresholds_file_is_detected(tmp_path):
    th = _write(tmp_path / "t.toml", GOOD_TH)
    with open(th, "a") as same, open(tmp_path / "other.toml", "w") as other:
        assert writes_onto(th, same) and not writes_onto(th, other)
    assert not writes_onto(tmp_path / "absent.toml")


def test_degraded_metrics_fail_and_good_metrics_pass(tmp_path):
    m, th = _files(tmp_path)
    r = _cli(m, "--thresholds", th)
    assert r.exit_code == 0 and "all 3 figures within their thresholds" in r.output, r.output
    assert "c.markers.mean_mm = 12 ok" in r.output
    for bad, needle in [(_metrics(err_mm=5.5), "a.err_mm = 5.5 rose above its maximum 5"),
                        (_metrics(share=0.8), "a.share = 0.8 fell below its minimum 0.9"),
                        (_metrics(mean_mm=21.0), "c.markers.mean_mm = 21 rose above its maximum 20")]:
        _write(m, json.dumps(bad))
        r = _cli(tmp_path, "--thresholds", th)  # the run directory works as well as the file
        _assert_fail(r, needle)
        assert "1 of 3 figures regressed" in r.output
        assert [row.ok for row in check(bad, load_thresholds(th))].count(False) == 1


def test_suggest_round_trips_and_keeps_the_current_values_inside(tmp_path):
    good = _metrics(err_mm=-2.0, share=0.95, mean_mm=0.0)  # a negative figure: max must still lie above it
    m, th = _files(tmp_path, metrics=good)
    r = _cli(m, "--thresholds", th, "--suggest")
    assert r.exit_code == 0, r.output
    new = _write(tmp_path / "new.toml", r.output)
    back = load_thresholds(new)
    assert set(back) == set(load_thresholds(th)) and back["a.err_mm"]["max"] == pytest.approx(-1.5)
    assert back["a.share"]["min"] == pytest.approx(0.7125) and back["a.share"]["max"] == pytest.approx(1.188, 1e-3)
    assert all(row.ok for row in check(good, back))
    assert _cli(m, "--thresholds", new).exit_code == 0
