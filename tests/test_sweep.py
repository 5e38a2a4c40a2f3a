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


# ------------------------------------------------------------------ a cluster of separate processes
#: a custom rig only this test has: a small depth camera behind the subject (160 x 120 pixels)
BACK_CAMERA = """\
name = "test_back_camera"
description = "a small depth camera 2.4 m behind the subject (test rig)"

[volume]
radius = 1.0
z_max = 2.2

[noise]
model = "nguyen2012"

[[head]]
kind = "camera"
name = "back"
position = [0.0, 2.4, 0.95]
look_at = [0.0, 0.0, 0.95]
width = 160
height = 120
fx = 145.0
fy = 145.0
cx = 80.0
cy = 60.0
"""


def _start(procs: list, args: list[str], cwd, log_name: str):
    """Start the venv's ``dask`` CLI with ``args`` in ``cwd`` (its output to a log there), in a
    session of its own (so a worker's nanny and worker process can be ended together)."""
    import subprocess
    import sys
    from pathlib import Path

    dask_cli = Path(sys.executable).parent / "dask"
    log = cwd / log_name
    with open(log, "wb") as out:            # the child keeps its own copy of the descriptor
        proc = subprocess.Popen([str(dask_cli), *args], cwd=cwd, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)
    procs.append((proc, log))
    return proc


def _logs(procs: list) -> str:
    return "\n".join(f"--- {' '.join(proc.args[1:3])} (exit {proc.poll()}):\n"
                     + log.read_text(errors="replace")[-2000:] for proc, log in procs)


@pytest.fixture(scope="module")
def dask_processes(tmp_path_factory):
    """A dask cluster as a user starts one: ``dask scheduler`` and two ``dask worker`` processes,
    each in a folder of its own (cwd and --local-directory), none of them the test's run folder.
    Yields the scheduler's address; the processes are ended whatever happens."""
    import json
    import time

    from dask.distributed import Client

    base = tmp_path_factory.mktemp("dask_cluster")
    procs: list = []
    try:
        sdir = base / "scheduler"
        sdir.mkdir()
        sfile = sdir / "scheduler.json"
        # the timeouts end them by themselves should this test process be killed outright
        sched = _start(procs, ["scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(sfile), "--idle-timeout", "600s"], sdir, "scheduler.log")
        deadline = time.monotonic() + 60
        address = None
        while address is None:
            if sched.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"dask scheduler did not start:\n{_logs(procs)}")
            try:
                address = json.loads(sfile.read_text())["address"]
            except (FileNotFoundError, ValueError, KeyError):
                time.sleep(0.1)
        for i in range(2):
            wdir = base / f"worker{i}"
            (wdir / "scratch").mkdir(parents=True)
            _start(procs, ["worker", address, "--host", "127.0.0.1", "--nworkers", "1", "--nthreads", "1",
                           "--no-dashboard", "--local-directory", str(wdir / "scratch"), "--name", f"w{i}",
                           "--death-timeout", "60s"],
                   wdir, "worker.log")
        with Client(address, timeout=60) as client:
            try:
                client.wait_for_workers(2, timeout=90)
            except TimeoutError:
                pytest.fail(f"the dask workers did not join:\n{_logs(procs)}")
        yield address
    finally:
        _stop([p for p in procs[1:]])          # the workers first, then the scheduler
        _stop(procs[:1])


def _stop(procs: list, grace: float = 2.0) -> None:
    """End processes this test started: SIGTERM, then SIGKILL to the process group each leads
    (start_new_session: a worker's nanny and its worker process) when it has not exited within
    ``grace`` seconds (a worker that has closed can take seconds more to unload torch)."""
    import os
    import signal
    import subprocess

    for proc, _ in procs:
        if proc.poll() is None:
            proc.terminate()
    for proc, _ in procs:
        try:
            proc.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=grace)


def _paths_in(value, base) -> list[str]:
    """Every string in ``value`` (nested dicts and lists) that names something under ``base``."""
    if isinstance(value, dict):
        return [p for v in value.values() for p in _paths_in(v, base)]
    if isinstance(value, (list, tuple)):
        return [p for v in value for p in _paths_in(v, base)]
    return [value] if isinstance(value, str) and value.startswith(str(base)) else []


#: the levels of the test sweep: a named rig, and a custom rig file without and with an occluder
LEVELS = {
    "wbx_narrow": 'rig = "cyberware_wbx"\nfov = 0.2\nheads = ["left_front"]\n',
    "custom": 'rig = "rigs/back_camera.toml"\n',
    "custom_pole": 'rig = "rigs/back_camera.toml"\n'
                   'occluders = [{ kind = "pole", center = [0.1, 0.4, 1.0], radius = 0.05 }]\n',
}


def _cluster_sweep(tmp_path, monkeypatch, address, levels=tuple(LEVELS), model: bytes | None = None):
    """Run the sweep stage (scape_sim.stages.stage_sweep) of a small scenario (``levels`` of
    :data:`LEVELS`, one person in one pose) on the cluster at ``address``. Just before the cases
    go to the cluster the custom rig file and the model file are deleted, and the same cases run
    serially here: returns (the stage's results, the serial results, the stage's metrics)."""
    from concurrent.futures import ThreadPoolExecutor

    import dask

    import scape_sim.sweep as sweep_mod
    from scape_sim.scenario import load_scenario
    from scape_sim.stage import StageContext
    from scape_sim.stages import stage_sweep

    run = tmp_path / "run"
    (run / "rigs").mkdir(parents=True)
    rig_file = run / "rigs" / "back_camera.toml"
    rig_file.write_text(BACK_CAMERA)
    scn_file = run / "sweep.toml"
    scn_file.write_text(
        'name = "cluster_sweep"\nseed = 5\n'
        + ("[pose_model]\n[completion]\n" if model is not None else "")
        + '[sweep]\nsubjects = 1\nposes = ["squat"]\nscheduler = "cluster"\n'
        + f"complete = {'true' if model is not None else 'false'}\n"
        + "".join(f'[[sweep.levels]]\nname = "{name}"\n{LEVELS[name]}' for name in levels))
    scn = load_scenario(scn_file)
    model_file = run / "stages" / "completion" / "model.npz"
    if model is not None:
        model_file.parent.mkdir(parents=True)
        model_file.write_bytes(model)
    stage_dir = run / "stages" / "sweep"
    stage_dir.mkdir(parents=True)
    seen: dict = {}
    real_run_cases = sweep_mod.run_cases

    def submit_without_the_files(fn, cases, **kw):
        rig_file.unlink()                      # what the cases need must travel with them
        if model is not None:
            model_file.unlink()
        assert not rig_file.exists() and not model_file.exists()
        # no path of this machine in the cases, but the custom rig's name for messages (never opened)
        assert {c["rig"]["source"] for c in cases if isinstance(c["rig"], dict)} == {str(rig_file)}
        assert _paths_in([{k: v for k, v in c.items() if k != "rig"} for c in cases], tmp_path) == []
        assert (kw.get("shared") or {}).get("model") == model
        assert kw["scheduler"] == "cluster"
        # the cluster's run in a thread; meanwhile the same cases run serially here
        with ThreadPoolExecutor(1) as pool:
            on_cluster = pool.submit(real_run_cases, fn, cases, **kw)
            seen["serial"] = real_run_cases(fn, cases, scheduler="serial", shared=kw.get("shared"))
            return on_cluster.result()

    monkeypatch.setattr(sweep_mod, "run_cases", submit_without_the_files)
    ctx = StageContext(scenario=scn, run_dir=run, stage_dir=stage_dir, inputs={}, seed=11)
    with dask.config.set({"scheduler-address": address}):
        metrics = stage_sweep(ctx)
    import json

    results = json.loads((stage_dir / "results.json").read_text())["cases"]
    return results, seen["serial"], metrics


def test_a_sweep_runs_on_dask_processes_that_cannot_read_the_submitters_files(dask_processes, tmp_path,
                                                                             monkeypatch):
    """The sweep stage on a cluster of separate ``dask scheduler`` / ``dask worker`` processes (own
    folders): the custom rig file is deleted before the cases are submitted, and the results are
    the serial run's, in case order; the custom rig was used (its scans differ from the WBX's)."""
    results, serial, metrics = _cluster_sweep(tmp_path, monkeypatch, dask_processes)
    assert results == serial
    assert [r["level"] for r in results] == ["wbx_narrow", "custom", "custom_pole"]
    by = {r["level"]: r for r in results}
    assert by["custom"]["points"] != by["wbx_narrow"]["points"]
    assert 0 < by["custom_pole"]["coverage"] < by["custom"]["coverage"]     # the pole hides some of the back
    assert metrics["n_cases"] == 3 and metrics["completed"] is False


def test_shared_inputs_are_scattered_to_the_workers_not_copied_into_each_task(dask_processes):
    """run_cases(shared=...) hands every case the shared value, which the worker holds as data of
    its own (it was scattered), not as a copy inside each task."""
    import os

    def blob_case(case, blob):
        from distributed import get_worker

        try:
            data = get_worker().data
        except ValueError:          # not on a dask worker (the serial run)
            data = {}
        held = any(v is blob for v in data.values())
        return {"i": case["i"], "n": len(blob), "sum": sum(blob[:64]), "held_by_the_worker": held}

    blob = os.urandom(1 << 20)
    cases = [{"i": i} for i in range(4)]
    got = run_cases(blob_case, cases, scheduler="cluster", address=dask_processes, shared={"blob": blob})
    assert got == [{"i": i, "n": len(blob), "sum": sum(blob[:64]), "held_by_the_worker": True} for i in range(4)]
    assert run_cases(blob_case, cases, scheduler="serial", shared={"blob": blob}) == [
        {**g, "held_by_the_worker": False} for g in got]


def test_a_custom_rig_travels_as_content_and_paths_are_refused(tmp_path):
    """What a case carries for a rig: a name as it is, a .toml file's text (parsed on the worker
    with load_rig's checks); a path in a case is refused, naming the field."""
    from scape_sim.cases import case_rig, rig_for_case, scan_case
    from scape_sim.scanner.rig import RigError

    p = tmp_path / "back.toml"
    p.write_text(BACK_CAMERA)
    assert rig_for_case("cyberware_wbx") == "cyberware_wbx"
    sent = rig_for_case("back.toml", p)
    assert sent == {"toml": BACK_CAMERA, "source": str(p)}
    p.unlink()
    assert case_rig(sent).name == "test_back_camera"
    with pytest.raises(RigError, match=r"back.toml: head\[0\].width: -1 must be a positive integer"):
        case_rig({"toml": BACK_CAMERA.replace("width = 160", "width = -1"), "source": "back.toml"})
    with pytest.raises(RigError, match="back.toml: not valid TOML"):
        case_rig({"toml": "name = ", "source": "back.toml"})
    with pytest.raises(InputError, match="case rig: .* is a file path"):
        case_rig(str(p))
    with pytest.raises(InputError, match="case rig: a custom rig is"):
        case_rig({"text": BACK_CAMERA})
    with pytest.raises(InputError, match="case model: a case does not carry the model"):
        scan_case({"rig": "cyberware_wbx", "model": "/somewhere/model.npz"})
    with pytest.raises(InputError, match="shared: 'case' cannot be a keyword argument"):
        run_cases(scan_case, [{}], scheduler="serial", shared={"case": 1})


def test_a_model_loads_from_its_bytes(tmp_path):
    """ScapeModel.load takes a model file's content as well as its path; errors name the source."""
    import numpy as np

    from scape_core.io.files import load_npz, save_npz
    from scape_core.model.scape_model import ScapeModel

    save_npz(tmp_path / "a.npz", x=np.arange(3))
    data = (tmp_path / "a.npz").read_bytes()
    assert load_npz(data, required=("x",))["x"].tolist() == [0, 1, 2]
    with pytest.raises(InputError, match="<NPZ bytes>: missing field"):
        load_npz(data, required=("y",))
    with pytest.raises(InputError, match="the sweep's model: not a readable NPZ file"):
        ScapeModel.load(b"not a zip", name="the sweep's model")
    with pytest.raises(InputError, match="<model bytes>: missing field"):
        ScapeModel.load(data)


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory) -> bytes:
    """A SCAPE model file's bytes as the completion stage makes one (pose model, shape space,
    marker map), from a small data set (8 poses, 3 people; about 25 s)."""
    from scape_core.completion.marker_map import with_marker_map
    from scape_core.model.scape_model import learn_pose_model
    from scape_core.model.registered_meshes import load_registered_meshes
    from scape_core.model.shape_model import learn_shape_model
    from scape_sim.mocap import MARKER_NAMES, marker_vertices
    from scape_sim.subjects import generate_datasets

    out = tmp_path_factory.mktemp("tiny_model")
    generate_datasets(out, n_poses=8, n_bodies=3, seed=5)
    X, F, Ys, _ = load_registered_meshes(out / "pose")
    _, _, B, _ = load_registered_meshes(out / "body", template=out / "pose" / "pose_000.ply")
    model, _ = learn_shape_model(learn_pose_model(X, F, Ys), X, F, B, 2)
    model = with_marker_map(model, {n: int(i) for n, i in zip(MARKER_NAMES, marker_vertices())})
    model.save(out / "model.npz")
    return (out / "model.npz").read_bytes()


@pytest.mark.slow
def test_a_sweep_completes_on_dask_processes_with_the_model_sent_as_bytes(dask_processes, tiny_model, tmp_path,
                                                                         monkeypatch):
    """With the run's model, the sweep stage sends the model file's bytes (scattered once) and a
    custom rig's text: the model file and the rig file are deleted before the cases are
    submitted, and the completion figures are the serial run's (about 90 s)."""
    results, serial, metrics = _cluster_sweep(tmp_path, monkeypatch, dask_processes, levels=("wbx_narrow", "custom"),
                                              model=tiny_model)

    def untimed(rows):
        return [{k: v for k, v in r.items() if not k.endswith("_seconds")} for r in rows]

    assert untimed(results) == untimed(serial)
    assert [r["level"] for r in results] == ["wbx_narrow", "custom"]
    assert all(r["mean_error_mm"] > 0 and "unseen_mean_mm" in r for r in results)
    assert metrics["completed"] is True and "custom.completion_mean_mm" in metrics


# ------------------------------------------------------------------ the person's heading relative to the rig
def _sweep_scenario(tmp_path, sweep: str):
    from scape_sim.scenario import load_scenario

    p = tmp_path / "s.toml"
    p.write_text('name = "h"\nseed = 3\n[sweep]\ncomplete = false\nsubjects = 2\nposes = ["squat"]\n' + sweep
                 + '[[sweep.levels]]\nname = "a"\n[[sweep.levels]]\nname = "b"\nfov = 0.5\n')
    return load_scenario(p)


@pytest.mark.parametrize("value, message", [
    ("[400.0]", r"sweep.headings: 400.0 is out of range; must be <= 360"),
    ("[-361]", r"sweep.headings: -361.0 is out of range"),
    ('"half_circle"', r"sweep.headings: 'half_circle' is not allowed; allowed: a list of numbers"),
    ("[]", r"sweep.headings: needs at least one heading"),
    ("[0, 90, 360]", r"sweep.headings: .* names a heading twice"),
    ('["north"]', r"sweep.headings: expected list of number or string"),
    ("true", r"sweep.headings: expected list of number or string"),
])
def test_sweep_headings_are_validated(tmp_path, value, message):
    from scape_sim.config import ConfigError

    with pytest.raises(ConfigError, match=message):
        _sweep_scenario(tmp_path, f"headings = {value}\n")


def test_the_sweep_grid_has_a_heading_axis(tmp_path):
    """levels x subjects x poses x headings, every case with its heading_deg; the default is one
    heading, 0 (facing the sensor); "full_circle" spaces n_headings over 360 deg from a seeded
    offset that is off the 90-degree lattice."""
    import itertools

    from scape_sim.cases import sweep_cases

    cases, _ = sweep_cases(_sweep_scenario(tmp_path, ""), seed=7)
    assert len(cases) == 2 * 2 * 1 and {c["heading_deg"] for c in cases} == {0.0}
    cases, _ = sweep_cases(_sweep_scenario(tmp_path, "headings = [0, 90.5, -45]\n"), seed=7)
    assert len(cases) == 2 * 2 * 1 * 3
    assert [c["heading_deg"] for c in cases[:3]] == [0.0, 90.5, -45.0]
    assert [(c["level"], c["subject"]) for c in cases[:4]] == [("a", 0)] * 3 + [("a", 1)]
    scn = _sweep_scenario(tmp_path, 'headings = "full_circle"\nn_headings = 6\n')
    cases, _ = sweep_cases(scn, seed=7)
    hs = [c["heading_deg"] for c in cases[:6]]
    assert len(cases) == 2 * 2 * 6 and hs == scn.sweep.heading_list(7)
    assert 0.0 < hs[0] < 60.0 and hs[0] % 90 != 0
    assert [round(b - a, 6) for a, b in itertools.pairwise(hs)] == [60.0] * 5
    assert scn.sweep.heading_list(8) != hs and scn.sweep.heading_list(7) == hs      # seeded


def test_a_turned_person_gives_another_scan_and_the_result_says_its_heading():
    """scan_case with heading_deg 90 scans the same person turned a quarter: another scan, the
    heading in the result; without the key, the person faces the sensor (heading 0)."""
    from scape_sim.cases import scan_case

    case = {"level": "front", "rig": "kinect_v1_front", "subject": 0, "pose": "squat", "seed": 4, "tissue": 0.0}
    r0 = scan_case(case)
    r90 = scan_case({**case, "heading_deg": 90.0})
    assert r0["heading_deg"] == 0.0 and r90["heading_deg"] == 90.0
    assert r90["points"] != r0["points"] and r90["coverage"] != r0["coverage"]
    assert {k: v for k, v in r90.items() if k != "heading_deg"}.keys() == {k for k in r0 if k != "heading_deg"}


# ------------------------------------------------------------------ marker-free sweeps, pose difficulty (issue 43, item 5)
def _sweep_with(tmp_path, sweep: str):
    """:func:`_sweep_scenario` with the [sweep] keys ``sweep`` in place of its poses."""
    from scape_sim.scenario import load_scenario

    p = tmp_path / "s.toml"
    p.write_text('name = "h"\nseed = 3\n[sweep]\ncomplete = false\nsubjects = 2\n' + sweep
                 + '[[sweep.levels]]\nname = "a"\n[[sweep.levels]]\nname = "b"\nfov = 0.5\n')
    return load_scenario(p)


def test_sweep_cases_carry_markers_and_the_pose_difficulty(tmp_path):
    """[sweep] markers goes into every case (default true); each case carries its pose's
    difficulty label: heldout_K -> "library mix", hard_K -> "hard", a library name -> "library"."""
    from scape_sim.cases import sweep_cases
    from scape_sim.scenario import SweepConfig

    cases, _ = sweep_cases(_sweep_scenario(tmp_path, ""), seed=7)
    assert {c["markers"] for c in cases} == {True} and {c["difficulty"] for c in cases} == {"library"}
    scn = _sweep_with(tmp_path, 'markers = false\nposes = ["heldout_0", "hard_1", "squat"]\n')
    assert scn.sweep.markers is False
    cases, _ = sweep_cases(scn, seed=7)
    assert len(cases) == 2 * 2 * 3 and {c["markers"] for c in cases} == {False}
    assert [(c["pose"], c["difficulty"]) for c in cases[:3]] == [
        ("heldout_0", "library mix"), ("hard_1", "hard"), ("squat", "library")]
    assert SweepConfig.pose_difficulty("hard_x") == "library"      # not hard_K: a (bad) library name


def test_a_marker_free_case_reaches_complete_and_evaluate_without_markers(monkeypatch):
    """scan_case with markers false hands complete_and_evaluate markers=False, and that completes
    with no markers and no marker map (the model's map is never read); the result says so."""
    import hashlib
    from types import SimpleNamespace

    import scape_sim.evaluate.completion as ce
    from scape_sim.cases import scan_case

    calls = []

    def fake_run_case(model, V_gt, F, parts, **kw):
        calls.append(kw)
        return {"_completion": SimpleNamespace(low_confidence=True),
                "scape": {"metrics": {"mean_mm": 12.0, "p95_mm": 30.0, "seen": {"mean_mm": 5.0},
                                      "unseen": {"mean_mm": 20.0}}, "seconds": 0.5}}

    def no_map(model):
        raise AssertionError("a marker-free completion read the model's marker map")

    import numpy as np

    import scape_sim.cases as cases_mod

    # the person and the scan are stand-ins (the plumbing is under test, not the scanner: fast)
    monkeypatch.setattr(cases_mod, "held_out_person", lambda *a, **kw: (np.zeros((3, 3)), np.zeros((1, 3), int), None))
    monkeypatch.setattr("scape_sim.scanner.scan_mesh", lambda V, F, rig, seed: (
        SimpleNamespace(n_points=100), SimpleNamespace(coverage=0.4)))
    monkeypatch.setattr("scape_sim.subjects.body_model", lambda: SimpleNamespace(face_parts=np.zeros(1, int)))
    data = b"not really a model"
    monkeypatch.setitem(ce._MODEL_CACHE, "sha256:" + hashlib.sha256(data).hexdigest(), object())
    monkeypatch.setattr(ce, "run_case", fake_run_case)
    monkeypatch.setattr("scape_core.completion.marker_map.marker_map_from_model", no_map)
    case = {"level": "front", "rig": "kinect_v1_front", "subject": 0, "pose": "squat", "seed": 4, "tissue": 0.0,
            "markers": False}
    r = scan_case(case, model=data)
    assert len(calls) == 1 and calls[0]["markers"] is None and calls[0]["marker_map"] is None
    assert calls[0]["scan"] is not None and calls[0]["baselines"] is False
    assert r["markers"] is False and r["difficulty"] == "library" and r["missing"] == pytest.approx(0.6)
    assert r["mean_error_mm"] == 12.0 and r["unseen_mean_mm"] == 20.0 and r["low_confidence"] is True
    with pytest.raises(InputError, match="case markers: expected true or false"):
        scan_case({**case, "markers": "no"}, model=data)


def test_the_robustness_sweep_scenario_loads_and_is_marker_free():
    """scenarios/robustness_sweep.toml: single Kinect, two views, the WBX with heads off; a mix of
    held-out and hard poses over the full circle, marker-free, on a local dask cluster of 2."""
    from pathlib import Path

    from scape_sim.scenario import load_scenario

    scn = load_scenario(Path(__file__).parent.parent / "scenarios" / "robustness_sweep.toml")
    sw = scn.sweep
    assert sw.markers is False and sw.complete and scn.completion is not None
    assert sw.headings == "full_circle" and sw.scheduler == "local" and sw.workers == 2
    rigs = {lv.rig for lv in sw.levels}
    assert {"kinect_v1_front", "front_back", "cyberware_wbx"} <= rigs
    assert any(lv.rig == "cyberware_wbx" and lv.heads and len(lv.heads) == 2 for lv in sw.levels)
    assert any(lv.rig == "cyberware_wbx" and lv.heads and len(lv.heads) == 1 for lv in sw.levels)
    assert {sw.pose_difficulty(p) for p in sw.poses} == {"library mix", "hard"}


@pytest.mark.parametrize("value, message", [
    ('markers = "no"\n', r"sweep.markers: expected true/false, got 'no'"),
    ('poses = ["hard_x"]\n', r"sweep.poses: unknown pose\(s\) hard_x; allowed: heldout_K, hard_K"),
    ('poses = ["heldout_two"]\n', r"sweep.poses: unknown pose\(s\) heldout_two"),
    ("poses = []\n", r"sweep.poses: needs at least one pose"),
    ('poses = ["hard_0", "hard_0"]\n', r"sweep.poses: .* names a pose twice"),
])
def test_bad_markers_and_poses_name_the_field(tmp_path, value, message):
    from scape_sim.config import ConfigError

    with pytest.raises(ConfigError, match=message):
        _sweep_with(tmp_path, value)


def test_the_report_marks_difficulty_and_the_stage_splits_by_it(tmp_path, monkeypatch):
    """The stage's metrics add LEVEL.DIFFICULTY.* when the poses mix difficulties (and markers:
    false when marker-free); the report's sweep section draws the plot and lists the difficulty."""
    import json

    import scape_sim.sweep as sweep_mod
    from scape_sim.report import _section_sweep
    from scape_sim.stage import StageContext
    from scape_sim.stages import stage_sweep

    scn = _sweep_with(tmp_path, 'markers = false\nposes = ["heldout_0", "hard_1"]\n')

    def fake_run_cases(fn, cases, **kw):
        return [{"level": c["level"], "subject": c["subject"], "pose": c["pose"], "difficulty": c["difficulty"],
                 "heading_deg": c["heading_deg"], "markers": c["markers"], "coverage": 0.6, "missing": 0.4,
                 "points": 1000, "mean_error_mm": 10.0 + 5 * (c["difficulty"] == "hard"), "p95_error_mm": 30.0,
                 "seen_mean_mm": 5.0, "unseen_mean_mm": 20.0} for c in cases]

    monkeypatch.setattr(sweep_mod, "run_cases", fake_run_cases)
    run = tmp_path / "run"
    (run / "stages" / "sweep").mkdir(parents=True)
    met = stage_sweep(StageContext(scenario=scn, run_dir=run, stage_dir=run / "stages" / "sweep", inputs={}, seed=1))
    assert met["markers"] is False
    assert met["a.library_mix.completion_mean_mm"] == 10.0 and met["a.hard.completion_mean_mm"] == 15.0
    assert json.loads((run / "stages" / "sweep" / "results.json").read_text())["cases"][1]["difficulty"] == "hard"
    (tmp_path / "img").mkdir()
    html = _section_sweep(scn, run, {"stages": {"sweep": {"metrics": met}}}, tmp_path / "img")
    assert (tmp_path / "img" / "sweep.png").stat().st_size > 0
    assert "from the scan alone (no markers)" in html and "library mix" in html and "difficulty" in html


def test_a_sweep_level_places_the_depth_camera_as_a_person_would(tmp_path):
    """camera_distance / camera_height / camera_aim on a level go into its cases and move the
    Kinect (another scan, fewer points from farther away); a stripe-head rig refuses them, naming
    the level."""
    from scape_sim.cases import scan_case, sweep_cases
    from scape_sim.config import ConfigError
    from scape_sim.scenario import load_scenario

    p = tmp_path / "s.toml"
    p.write_text('name = "h"\nseed = 3\n[sweep]\ncomplete = false\nsubjects = 1\nposes = ["squat"]\n'
                 '[[sweep.levels]]\nname = "near"\nrig = "kinect_v1_front"\ncamera_distance = 2.0\ncamera_height = 0.8\n'
                 '[[sweep.levels]]\nname = "far"\nrig = "kinect_v1_front"\ncamera_distance = 3.4\n')
    cases, _ = sweep_cases(load_scenario(p), seed=3)
    assert [(c["camera_distance"], c["camera_height"], c["camera_aim"]) for c in cases] == [(2.0, 0.8, 0.52),
                                                                                           (3.4, 1.2, 0.52)]
    near, far = (scan_case({**c, "tissue": 0.0}) for c in cases)
    assert near["points"] > far["points"] > 0
    p.write_text(p.read_text().replace('rig = "kinect_v1_front"\ncamera_distance = 2.0', 'rig = "cyberware_wbx"\n'
                                                                                         'camera_distance = 2.0'))
    with pytest.raises(ConfigError, match=r"sweep.levels\[0\].rig: .*camera placement needs a camera head"):
        load_scenario(p)
