"""Progress (scape_sim.progress): plain lines off a terminal at a bounded rate, a rich bar on one,
nothing with ``scape --quiet``."""

from __future__ import annotations

import io

import pytest
from typer.testing import CliRunner

from scape_sim.progress import SETTINGS, Progress, duration, progress_task


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_plain_lines_come_at_most_every_few_seconds_and_once_at_the_end():
    """A fake 10-scan loop of 3 s a scan: a line when 5 s have passed since the last, the time
    left from the pace so far, a closing line; a transient sub-task leaves none."""
    clock, out = Clock(), io.StringIO()
    with Progress("lines", stream=out, every=5.0, clock=clock) as p:
        scans = p.task("register", total=10, unit="scans")
        for i in range(10):
            scans.update(i, what=f"scan_{i}.ply")
            with p.task(f"  scan_{i}", unit="steps", transient=True) as steps:
                for k in range(3):
                    clock.t += 1.0
                    steps(k + 1, 3, f"pass {k + 2}")     # the scape_core callback form
            scans.update(i + 1)
    lines = out.getvalue().splitlines()
    assert lines[0] == "register: 2/10 scans, 6 s elapsed, ~24 s left"
    assert lines[1] == "register: 4/10 scans, 12 s elapsed, ~18 s left"
    assert lines[-1] == "register: 10/10 scans, done in 30 s"
    assert len(lines) == 5 and not any("scan_" in line for line in lines)


def test_a_long_step_shows_what_runs_and_a_failed_task_leaves_no_closing_line():
    clock, out = Clock(), io.StringIO()
    with pytest.raises(RuntimeError):
        with progress_task("complete", unit="steps", mode="lines", stream=out, every=5.0, clock=clock) as t:
            t(0, 4, "initialisation")
            clock.t = 12.0
            t(1, 4, "fit")
            raise RuntimeError("stopped")
    assert out.getvalue() == "complete: 1/4 steps (fit), 12 s elapsed, ~36 s left\n"


def test_quiet_and_bar_modes():
    out = io.StringIO()
    SETTINGS_quiet = SETTINGS.quiet
    try:
        SETTINGS.quiet = True
        with progress_task("sweep", 3, "cases", stream=out, every=0.0) as t:
            assert t.display.mode == "off"
            for i in range(3):
                t.update(i + 1)
    finally:
        SETTINGS.quiet = SETTINGS_quiet
    assert out.getvalue() == ""
    with Progress("bar", stream=io.StringIO()) as p:
        t = p.task("animate", 5, "frames")
        t(2, 5, "frame 3 of 5")
        (task,) = p.bar.tasks
        assert (task.completed, task.total, task.description) == (2, 5, "animate: frame 3 of 5")
        sub = p.task("  sub", transient=True)
        sub.close()
        assert len(p.bar.tasks) == 1                    # a transient task's bar goes when it ends
    assert duration(41.4) == "41 s" and duration(137) == "2 min 17 s" and duration(3900) == "1 h 05 min"


def test_cli_prints_progress_lines_off_a_terminal_and_none_with_quiet(tmp_path, monkeypatch):
    import trimesh

    from scape_sim.cli import app

    monkeypatch.setattr(SETTINGS, "quiet", False)       # restored after the test
    mesh = tmp_path / "ball.ply"
    trimesh.creation.icosphere(2, radius=0.3).export(mesh)
    args = ["template", str(mesh), "--oracle", str(mesh), "--vertices", "200"]
    r = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "a.ply")])
    assert r.exit_code == 0, r.output
    assert "template: 1/1 steps, done in 0 s" in r.stderr.splitlines(), r.stderr
    assert "template: " in r.stdout                      # the result line
    q = CliRunner().invoke(app, ["--quiet", *args, "--out", str(tmp_path / "b.ply")])
    assert q.exit_code == 0, q.output
    assert "steps" not in q.stderr and "template: " in q.stdout
