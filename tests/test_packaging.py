"""The wheel works outside the checkout.

The wheel is built from a copy of the tracked (and untracked, not ignored) files, so the
checkout gets no build/ folder, and installed into a fresh venv outside the checkout. That
venv sees the current environment's installed dependencies through a ``.pth`` file listing
its site-packages (a path line in a .pth does not run that folder's own .pth files, so the
editable install of scape-testbed is not picked up: checked below). From a working directory
outside the checkout the installed ``scape`` then scans a generated body-sized mesh with a
named rig, and lists and loads every shipped rig and the default thresholds of ``scape check``:
all run-time data (rigs, thresholds) must come from the installed package.
No network: ``pip install --no-deps --no-index``.
"""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TIMEOUT_S = 300


def _run(cmd: list, cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    r = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)
    assert r.returncode == 0, f"{' '.join(map(str, cmd))} exited {r.returncode}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r


def _source_files() -> list[str]:
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout: the wheel is built from `git ls-files`")
    out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=REPO, capture_output=True,
                         check=True, timeout=60).stdout.decode()
    # tracked files deleted (or moved) in the working tree are listed too: copy what exists
    return [f for f in out.split("\0") if f and (REPO / f).is_file()]


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> dict:
    """Build the wheel from a copy of the tree and install it into a fresh venv outside it."""
    tmp = tmp_path_factory.mktemp("packaging")
    src = tmp / "src"
    for f in _source_files():
        (src / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / f, src / f)
    dist = tmp / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-w", dist, "."], cwd=src)
    (wheel,) = dist.glob("scape_testbed-*.whl")

    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], cwd=tmp)
    py = venv / "bin" / "python"
    # pip of this environment installs into the new one; the wheel alone, from the file
    _run([sys.executable, "-m", "pip", "--python", py, "install", "--no-deps", "--no-index", wheel], cwd=tmp)
    purelib = Path(_run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=tmp)
                   .stdout.strip())
    # after the install, so pip does not see the editable scape-testbed of this environment
    ours = dict.fromkeys([*site.getsitepackages(), sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]])
    (purelib / "_scape_test_deps.pth").write_text("".join(f"{p}\n" for p in ours if Path(p).is_dir()))

    work = tmp / "work"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    return {"wheel": wheel, "venv": venv, "py": py, "work": work, "env": env}


def test_wheel_holds_the_package_data(installed):
    names = set(zipfile.ZipFile(installed["wheel"]).namelist())
    rigs = sorted(p.name for p in (REPO / "scape_sim" / "rigs").glob("*.toml"))
    assert {"cyberware_wbx.toml", "kinect_v1_front.toml"} <= set(rigs)
    missing = [f"scape_sim/rigs/{r}" for r in rigs if f"scape_sim/rigs/{r}" not in names]
    assert not missing, f"rigs missing from the wheel: {missing}"
    assert "scape_sim/thresholds/quickstart.toml" in names
    assert "scape_core/data/heading_net.npz" in names
    assert not [n for n in names if n.startswith(("tests/", "scenarios/", "benchmarks/", "scanner_rigs/"))]


def test_installed_wheel_scans_outside_the_checkout(installed):
    venv, work, env = installed["venv"], installed["work"], installed["env"]
    probe = (
        "import json, scape_core, scape_sim, trimesh\n"
        "from scape_sim.commands.check import DEFAULT\n"
        "from scape_sim.regression import load_thresholds\n"
        "from scape_sim.scanner import list_rigs, load_rig\n"
        "from scape_sim.scanner.rig import RIGS_DIR\n"
        "trimesh.creation.capsule(height=1.4, radius=0.18).export('body.ply')\n"  # 1.76 m tall
        "print(json.dumps({'files': [scape_core.__file__, scape_sim.__file__, str(RIGS_DIR), str(DEFAULT)],\n"
        "                  'rigs': {n: len(load_rig(n).heads) for n in list_rigs()},\n"
        "                  'thresholds': len(load_thresholds(DEFAULT))}))\n"
    )
    out = json.loads(_run([installed["py"], "-c", probe], cwd=work, env=env).stdout.strip().splitlines()[-1])
    for f in out["files"]:
        assert Path(f).resolve().is_relative_to(venv.resolve()), f"{f} is not from the installed wheel"
        assert not Path(f).resolve().is_relative_to(REPO), f"{f} is in the checkout"
    shipped = sorted(p.stem for p in (REPO / "scape_sim" / "rigs").glob("*.toml"))
    assert sorted(out["rigs"]) == shipped and all(n >= 1 for n in out["rigs"].values())
    assert out["thresholds"] >= 1

    scape = venv / "bin" / "scape"
    # the rig by name from the installed package (one of its four heads: the same code path, 2-3 s less)
    r = _run([scape, "scan", "body.ply", "--rig", "cyberware_wbx", "--heads", "left_front", "--out", "wbx"],
             cwd=work, env=env)
    for name in ("body.ply", "body.json", "body.truth.npz"):
        f = work / "wbx" / name
        assert f.is_file() and f.stat().st_size > 0, f"{f} missing or empty\n{r.stdout}\n{r.stderr}"
    assert json.loads((work / "wbx" / "body.json").read_text())  # a readable sidecar
    assert "wrote 1 scan(s)" in r.stdout
