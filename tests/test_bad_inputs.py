"""Bad command-line input, by class of failure: every case is a one-line error (exit 2) before any
work starts, never a traceback, a runaway allocation or a connection; signals leave one line that
says what a rerun does."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from scape_sim.cli import app

REPO = Path(__file__).resolve().parents[1]


def one_line_error(res, expected: str) -> None:
    """Exit 2, one ``error:`` line holding ``expected``, no traceback."""
    out = res.output if hasattr(res, "output") else res.stderr
    assert res.exit_code == 2 if hasattr(res, "exit_code") else res.returncode == 2, out
    errors = [line for line in out.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and expected in errors[0], out
    assert "Traceback" not in out


def invoke(*args: str):
    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture
def a_file(tmp_path) -> Path:
    p = tmp_path / "occupied"
    p.write_text("a file, not a folder\n")
    return p


# -- output paths that are, or lie under, an existing file ---------------------------------------

OUT_FOLDER_COMMANDS = {
    "scan": lambda out: ["scan", "missing.ply", "--out", out],
    "run": lambda out: ["run", REPO / "scenarios" / "quickstart.toml", "--out", out],
    "register": lambda out: ["register", "missing.ply", "--template", "t.ply", "--template-markers", "t.json",
                             "--out", out],
    "subjects": lambda out: ["subjects", "--out", out],
    "mocap": lambda out: ["mocap", "--out", out],
    "animate": lambda out: ["animate", "z.npz", "--model", "m.npz", "--out", out],
}
OUT_FILE_COMMANDS = {
    "complete": lambda out: ["complete", "--markers", "z.json", "--model", "m.npz", "--out", out],
    "marker-map": lambda out: ["marker-map", out],
    "learn-shape": lambda out: ["learn-shape", "meshes", "--model", "m.npz", "--out", out],
}


@pytest.mark.parametrize("name", sorted(OUT_FOLDER_COMMANDS))
def test_an_output_folder_that_is_or_lies_under_a_file_is_refused_first(name, a_file):
    one_line_error(invoke(*OUT_FOLDER_COMMANDS[name](a_file)), "is a file; expected a folder")
    one_line_error(invoke(*OUT_FOLDER_COMMANDS[name](a_file / "sub")), f"lies under the file {a_file}")


@pytest.mark.parametrize("name", sorted(OUT_FILE_COMMANDS))
def test_an_output_file_under_a_file_or_that_is_a_folder_is_refused_first(name, a_file, tmp_path):
    one_line_error(invoke(*OUT_FILE_COMMANDS[name](a_file / "x.json")), f"lies under the file {a_file}")
    one_line_error(invoke(*OUT_FILE_COMMANDS[name](tmp_path)), "is a folder, expected a file name")


# -- sizes: refused before the allocation -------------------------------------------------------

def test_a_capture_rate_beyond_any_mocap_system_is_refused(tmp_path):
    one_line_error(invoke("mocap", "--out", tmp_path / "m", "--fps", "1e9"), "fps: expected a number from 1 to 1000")
    one_line_error(invoke("mocap", "--out", tmp_path / "m", "--fps", "nan"), "fps: expected a number from 1 to 1000")


def test_data_set_sizes_beyond_the_scenario_caps_are_refused(tmp_path):
    one_line_error(invoke("subjects", "--out", tmp_path / "s", "--poses", "1000000000"),
                   "--poses: expected an integer from 1 to 1000, got 1000000000")
    one_line_error(invoke("subjects", "--out", tmp_path / "s", "--bodies", "5000"),
                   "--bodies: expected an integer from 0 to 1000")


def _rig(tmp_path: Path, head: str, sweep: str = "") -> Path:
    p = tmp_path / "big.toml"
    p.write_text(f'name = "big"\n{sweep}[[head]]\n{head}\n')
    return p


def test_a_rig_whose_scan_would_not_fit_in_memory_is_refused_with_the_estimate(tmp_path, monkeypatch):
    from scape_core.errors import InputError
    from scape_sim.scanner import load_rig

    cam = ('kind = "camera"\nname = "c"\nposition = [0.0, -2.5, 1.0]\nlook_at = [0.0, 0.0, 1.0]\n'
           'width = 200000\nheight = 200000\n')
    with pytest.raises(InputError, match=r"big.toml: head: 40000000000 rays a scan would need about 1.12e\+04 GiB"):
        load_rig(_rig(tmp_path, cam))
    stripe = 'kind = "stripe"\nname = "s"\nposition = [0.0, -1.5]\n'
    with pytest.raises(InputError, match=r"big.toml: sweep.z_step: 1e-09 gives more than a million profiles"):
        load_rig(_rig(tmp_path, stripe, sweep="[sweep]\nz_step = 1e-9\n"))
    # the limit is a documented setting
    small = cam.replace("200000", "2000")
    assert load_rig(_rig(tmp_path, small)).n_rays == 4_000_000
    monkeypatch.setenv("SCAPE_MAX_MEMORY_GB", "0.5")
    with pytest.raises(InputError, match="over the limit of 0.5 GiB"):
        load_rig(_rig(tmp_path, small))
    monkeypatch.setenv("SCAPE_MAX_MEMORY_GB", "lots")
    with pytest.raises(InputError, match="SCAPE_MAX_MEMORY_GB='lots': expected a positive number"):
        load_rig(_rig(tmp_path, small))


# -- values and paths of the wrong kind ----------------------------------------------------------

@pytest.mark.parametrize("cmd", [["subjects", "--out", "{tmp}/s"], ["scan", "x.ply", "--out", "{tmp}/s"],
                                 ["mocap", "--out", "{tmp}/s"]])
def test_a_negative_seed_is_refused(cmd, tmp_path):
    args = [a.format(tmp=tmp_path) for a in cmd] + ["--seed", "-1"]
    one_line_error(invoke(*args), "--seed: expected an integer from 0 to 9223372036854775807, got -1")


def test_a_rig_that_is_a_folder_is_refused(tmp_path):
    mesh = tmp_path / "m.ply"
    mesh.write_text("ply\n")
    (tmp_path / "rigs.toml").mkdir()
    one_line_error(invoke("scan", mesh, "--rig", tmp_path, "--out", tmp_path / "o"), "is a folder, expected a rig file")
    one_line_error(invoke("scan", mesh, "--rig", tmp_path / "rigs.toml", "--out", tmp_path / "o"),
                   "is a folder, expected a rig file")


def test_a_bad_scenario_rig_is_refused_at_load_naming_the_scenario_and_key(tmp_path):
    scn = tmp_path / "s.toml"
    scn.write_text('name = "x"\n[scan]\nrig = "no_such_rig"\n')
    res = invoke("run", scn, "--out", tmp_path / "r")
    one_line_error(res, f"{scn}: scan.rig: unknown rig 'no_such_rig'")
    assert not (tmp_path / "r" / "stages").exists()
    bad = tmp_path / "bad_rig.toml"
    bad.write_text('name = "b"\n[[head]]\nkind = "laser"\n')
    scn.write_text('name = "x"\n[sweep]\ncomplete = false\n[[sweep.levels]]\nrig = "bad_rig.toml"\n')
    one_line_error(invoke("run", scn, "--out", tmp_path / "r"), f"{scn}: sweep.levels[0].rig: {bad}: head[0].kind")
    scn.write_text('name = "x"\n[sweep]\ncomplete = false\n[[sweep.levels]]\nheads = ["nope"]\n')
    one_line_error(invoke("run", scn, "--out", tmp_path / "r"), "sweep.levels[0].rig: rig cyberware_wbx: unknown head(s) nope")


def test_register_help_keeps_the_table_names():
    res = invoke("register", "--help")
    text = " ".join(res.output.split())
    assert "[registration.GROUP]" in text.replace("│", " ").replace("  ", " ") or "[registration.GROUP]" in res.output


# -- signals -------------------------------------------------------------------------------------

@pytest.mark.parametrize("sig, code, word", [(signal.SIGTERM, 143, "terminated (SIGTERM)"),
                                             (signal.SIGINT, 130, "interrupted")])
def test_a_signal_stops_a_command_with_one_line_saying_what_a_rerun_does(tmp_path, sig, code, word):
    """``scape subjects`` stopped part-way: exit 128 + signal, one line, no traceback, no
    temporary file left, and the line says a rerun starts again (subjects does not resume)."""
    out = tmp_path / "s"
    proc = subprocess.Popen([sys.executable, "-m", "scape_sim", "subjects", "--out", str(out), "--poses", "40",
                             "--bodies", "0"], stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"},
                            # as from a terminal: a test run started in the background (`cmd &`)
                            # ignores SIGINT, which the child would inherit, and Python then never
                            # installs its Ctrl-C handler
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 300     # a loaded machine can take a while to import torch and load anny
    while time.time() < deadline and not (out / "pose").exists() and proc.poll() is None:
        time.sleep(0.2)              # wait until it is writing meshes
    assert (out / "pose").exists() and proc.poll() is None, "the command never started writing meshes"
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err
    assert f"{word}: no file was left half-written; rerun the command to start again" in err
    assert "Traceback" not in err
    assert not [p for p in out.rglob("*") if ".part" in p.name]
