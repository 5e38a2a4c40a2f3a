"""The CLI's one-line errors, scenario validation and the resumable runner."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from scape_core.errors import InputError
from scape_sim.config import ConfigError
from scape_sim.scenario import load_scenario

REPO = Path(__file__).resolve().parents[1]


def scape(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "scape_sim", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=600)


@pytest.mark.parametrize(
    "args, expected",
    [
        (["subjects", "--out", "{tmp}/s", "--poses", "0"], "--poses: expected an integer from 1 to 1000, got 0"),
        (["subjects", "--out", "{tmp}/s", "--bodies", "-1"], "--bodies: expected an integer from 0 to 1000, got -1"),
        (["subjects", "--out", "{tmp}/s", "--tissue", "-2"], "--tissue: expected a finite number >= 0 and <= 5, got -2.0"),
        (["run", "{tmp}/missing.toml", "--out", "{tmp}/r"], "missing.toml: file not found"),
    ],
)
def test_bad_cli_input_is_one_line_not_a_traceback(tmp_path, args, expected):
    res = scape(*[a.format(tmp=tmp_path) for a in args])
    assert res.returncode == 2
    err = res.stderr.strip().splitlines()
    assert err[-1].startswith("error: ") and expected in err[-1], res.stderr
    assert "Traceback" not in res.stderr


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "text, message",
    [
        ("nmae = 'x'\n", r"s.toml: nmae: unknown key; allowed: name, description, seed"),
        ("[subjects]\nposes = 0\n", r"subjects.poses: 0 is out of range; must be >= 1"),
        ("[subjects]\nposes = 'many'\n", r"subjects.poses: expected an integer, got str 'many'"),
        ("[subjects]\ntissue = true\n", r"subjects.tissue: expected a number"),
        ("[subjects]\nlegs = 3\n", r"subjects.legs: unknown key; allowed: poses, bodies, tissue, stance_jitter"),
        ("name = ''\n", r"name: must not be empty"),
        ("name = 'a/b'\n", r"name: must not contain path separators"),
        ("seed = = 1\n", r"not valid TOML"),
        ("[register]\nrefine_passes = -1\n", r"register.refine_passes: -1 is out of range; must be >= 0"),
        ("[register]\nfail_distortion = 0.0\n", r"register.fail_distortion: 0.0 is out of range; must be > 0.0"),
    ],
)
def test_bad_scenarios_fail_before_any_work_naming_file_and_key(tmp_path, text, message):
    with pytest.raises(ConfigError, match=message):
        load_scenario(_write(tmp_path, text))


def test_unknown_scenario_key_via_cli_is_one_line(tmp_path):
    res = scape("run", str(_write(tmp_path, "[subjects]\nposes = 2\nfoo = 1\n")), "--out", str(tmp_path / "r"))
    assert res.returncode == 2 and "subjects.foo: unknown key" in res.stderr
    assert not (tmp_path / "r" / "stages").exists()  # nothing ran


def test_shipped_scenarios_validate():
    for path in sorted((REPO / "scenarios").glob("*.toml")):
        load_scenario(path)


def test_runner_caches_resumes_and_writes_metrics_and_report(tmp_path):
    from scape_sim.runner import run_scenario

    scn_path = _write(tmp_path, "name = 't'\nseed = 5\n[subjects]\nposes = 2\nbodies = 1\n"
                                "[report]\nrenders = 1\nimage_width = 64\nimage_height = 96\nspp = 2\n")
    out = tmp_path / "run"
    states: list[tuple[str, str]] = []
    m1 = run_scenario(load_scenario(scn_path), out, on_stage=lambda n, s: states.append((n, s)))
    assert states == [("subjects", "running"), ("subjects", "done")]
    assert m1["stages"]["subjects"]["metrics"]["n_poses"] == 2
    assert json.loads((out / "metrics.json").read_text())["seed"] == 5
    assert "numpy" in m1["versions"]
    html = (out / "report.html").read_text()
    assert "subjects_pose.png" in html and (out / "report" / "subjects_pose.png").stat().st_size > 1000
    mesh = out / "stages" / "subjects" / "pose" / "pose_000.ply"
    stamp = mesh.stat().st_mtime_ns
    images = sorted((out / "report").glob("*.png"))
    assert [p.name for p in images] == ["subjects_body.png", "subjects_parts.png", "subjects_pose.png"]
    image_stamps = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in images}
    # a second run reuses the finished stage, and the report's images: nothing is rendered
    states.clear()
    run_scenario(load_scenario(scn_path), out, on_stage=lambda n, s: states.append((n, s)))
    assert states == [("subjects", "cached")] and mesh.stat().st_mtime_ns == stamp
    assert {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in images} == image_stamps
    assert _last_report_line(out) == "report: 0 images made, 3 reused"
    assert (out / "report.html").read_text() == html
    # a changed render setting re-renders exactly the images it decides (the stage stays cached): two
    # meshes a data set renders the second pose, the body data set has one and the part render none
    scn_path.write_text(scn_path.read_text().replace("renders = 1", "renders = 2"))
    states.clear()
    run_scenario(load_scenario(scn_path), out, on_stage=lambda n, s: states.append((n, s)))
    assert states == [("subjects", "cached")]
    assert _last_report_line(out) == "report: 1 images made, 2 reused"
    changed = {p.name for p in images if (p.stat().st_ino, p.stat().st_mtime_ns) != image_stamps[p.name]}
    assert changed == {"subjects_pose.png"} and "the first 2 meshes" in (out / "report.html").read_text()
    # an interrupted stage (no stage.json) is redone from scratch
    (out / "stages" / "subjects" / "stage.json").unlink()
    (out / "stages" / "subjects" / "half-written.part").write_text("x")
    states.clear()
    run_scenario(load_scenario(scn_path), out, on_stage=lambda n, s: states.append((n, s)))
    assert states[-1] == ("subjects", "done")
    assert not (out / "stages" / "subjects" / "half-written.part").exists()
    # a changed configuration reruns the stage
    scn_path.write_text(scn_path.read_text().replace("bodies = 1", "bodies = 2"))
    m2 = run_scenario(load_scenario(scn_path), out)
    assert m2["stages"]["subjects"]["metrics"]["n_bodies"] == 2


def _last_report_line(run_dir: Path) -> str:
    """The image counts of the last report written into ``run_dir`` (from its run.log)."""
    lines = [ln for ln in (run_dir / "run.log").read_text().splitlines() if "scape_sim.report: report: " in ln]
    return lines[-1].split("scape_sim.report: ", 1)[1]


def test_report_escapes_names_from_data(tmp_path):
    from scape_sim.report import esc, table

    assert esc("<script>alert(1)</script>") == "&lt;script&gt;alert(1)&lt;/script&gt;"
    assert "<b>" not in table([{"name": "<b>x</b>"}])


def test_input_error_is_a_value_error():
    assert issubclass(ConfigError, InputError) and issubclass(InputError, ValueError)


_RPM = ("[subjects]\nposes = 12\nbodies = 0\n[scan]\ndatasets = ['pose']\n"
        "[register]\ndatasets = ['pose']\nmax_scans = {max_scans}\n[pose_model]\nmeshes = {meshes}\nheldout = 4\n")


@pytest.mark.parametrize(
    "text, message",
    [
        (_RPM.format(max_scans=4, meshes="'registered'"),
         (r"pose_model.meshes: registered learns from the registrations of all 12 pose scans .* "
          r"register.max_scans = 4 registers only 4 of them")),
        (_RPM.format(max_scans=11, meshes="['ground_truth', 'registered']"), r"registers only 11 of them"),
        ("[subjects]\nposes = 12\n[pose_model]\nmeshes = 'registered'\n",
         r"pose_model.meshes: registered needs the \[register\] stage"),
        ("[pose_model]\nmeshes = ['registered', 'registered']\n", r"pose_model.meshes: names a source twice"),
        ("[pose_model]\nmeshes = []\n", r"pose_model.meshes: needs ground_truth, registered or both"),
        ("[pose_model]\nmeshes = 'scans'\n", r"pose_model.meshes"),
    ],
)
def test_pose_model_from_registrations_needs_every_pose_scan_registered(tmp_path, text, message):
    with pytest.raises(ConfigError, match=message):
        load_scenario(_write(tmp_path, text))


def test_pose_model_from_registrations_config_accepts_all_scans():
    for max_scans in (0, 12, 40):
        scn = load_scenario(_write_tmp(_RPM.format(max_scans=max_scans, meshes="['ground_truth', 'registered']")))
        assert scn.pose_model.sources == ("ground_truth", "registered")
    assert load_scenario(REPO / "scenarios" / "quickstart.toml").pose_model.sources == ("ground_truth",)


def _write_tmp(text: str) -> Path:
    import tempfile

    p = Path(tempfile.mkdtemp()) / "s.toml"
    p.write_text(text)
    return p
