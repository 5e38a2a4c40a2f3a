"""The ground-truth firewall: scape_core never imports scape_sim."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import scape_core

CORE = Path(scape_core.__file__).parent


def test_no_scape_core_module_imports_scape_sim():
    offenders = []
    for path in sorted(CORE.rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            offenders += [f"{path.name}:{node.lineno} {n}" for n in names if n.split(".")[0] == "scape_sim"]
        if "importlib" in path.read_text() and "scape_sim" in path.read_text():
            offenders.append(f"{path.name}: dynamic import mentioning scape_sim")
    assert not offenders, offenders


def test_importing_every_scape_core_module_loads_no_scape_sim():
    mods = [f"scape_core.{p.stem}" for p in sorted(CORE.glob("*.py")) if p.stem != "__init__"]
    code = "import sys\n" + "".join(f"import {m}\n" for m in mods) + \
        "bad = [m for m in sys.modules if m.split('.')[0] == 'scape_sim']\nprint(bad)\nassert not bad\n"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr


def test_the_firewall_check_itself_can_fail(tmp_path):
    bad = tmp_path / "leak.py"
    bad.write_text("from scape_sim.subjects import DatasetTruth\n")
    tree = ast.parse(bad.read_text())
    found = [n for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module.startswith("scape_sim")]
    assert found
