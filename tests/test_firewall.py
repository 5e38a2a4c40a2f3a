"""The ground-truth firewall and the shape of the import graph.

- scape_core never imports scape_sim (the method must run unchanged on real scans);
- no import cycle among the modules of scape_core or of scape_sim;
- no private name (``_x``) is imported from another module;
- each layer of scape_core imports only the layers below it (docs/architecture.md).
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

import scape_core
import scape_sim

CORE = Path(scape_core.__file__).parent
SIM = Path(scape_sim.__file__).parent

#: scape_core's layers, lowest first; a module may import its own layer and those before it.
LAYERS = [
    {"errors", "parallel", "results", "settings_groups", "validate"},
    {"geometry"},
    {"io"},
    {"registration", "model"},
    {"completion"},
    {"animation"},
]


def module_name(path: Path, root: Path) -> str:
    parts = path.relative_to(root.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_edges(root: Path) -> dict[str, list[tuple[str, int, list[str]]]]:
    """module -> [(imported module, line, imported names)], every import statement of the package
    (inside functions too), relative imports resolved."""
    edges: dict[str, list[tuple[str, int, list[str]]]] = {}
    for path in sorted(root.rglob("*.py")):
        mod = module_name(path, root)
        pkg = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        out = edges.setdefault(mod, [])
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                out += [(a.name, node.lineno, []) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                target = node.module or ""
                if node.level:
                    base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                out.append((target, node.lineno, [a.name for a in node.names]))
    return edges


def resolve(target: str, names: list[str], modules: set[str]) -> list[str]:
    """The modules an import statement loads: `from pkg import mod` names a module."""
    found = [f"{target}.{n}" for n in names if f"{target}.{n}" in modules]
    return found or ([target] if target in modules else [])


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def module_graph(root: Path) -> dict[str, set[str]]:
    """Imports between the package's modules. A package's ``__init__`` re-exports its modules for
    users; edges into a package's own ``__init__`` from inside it are left out (Python loads a
    parent package before its modules, and no module imports its parent's re-exports)."""
    edges = import_edges(root)
    modules = set(edges)
    graph: dict[str, set[str]] = {}
    for mod, imps in edges.items():
        for target, _, names in imps:
            for t in resolve(target, names, modules):
                if t != mod and not mod.startswith(t + "."):
                    graph.setdefault(mod, set()).add(t)
    return graph


@pytest.mark.parametrize("root", [CORE, SIM], ids=["scape_core", "scape_sim"])
def test_no_import_cycles(root):
    found = cycles(module_graph(root))
    assert not found, "import cycles: " + "; ".join(" <-> ".join(c) for c in found)


@pytest.mark.parametrize("root", [CORE, SIM], ids=["scape_core", "scape_sim"])
def test_no_private_name_crosses_a_module(root):
    bad = []
    for mod, imps in import_edges(root).items():
        for target, line, names in imps:
            if target.split(".")[0] in ("scape_core", "scape_sim"):
                bad += [f"{mod}:{line} imports {n} from {target}" for n in names
                        if n.startswith("_") and not n.startswith("__")]
    assert not bad, bad


def test_core_layers_depend_one_way():
    rank = {name: i for i, layer in enumerate(LAYERS) for name in layer}
    bad = []
    for mod, targets in module_graph(CORE).items():
        own = rank[mod.split(".")[1]] if mod.count(".") else None
        for t in targets:
            if own is not None and t.count(".") and rank[t.split(".")[1]] > own:
                bad.append(f"{mod} imports {t}")
    assert not bad, bad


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
            offenders += [f"{path.relative_to(CORE)}:{node.lineno} {n}" for n in names
                          if n.split(".")[0] == "scape_sim"]
        if "importlib" in path.read_text() and "scape_sim" in path.read_text():
            offenders.append(f"{path.relative_to(CORE)}: dynamic import mentioning scape_sim")
    assert not offenders, offenders


def test_importing_every_scape_core_module_loads_no_scape_sim():
    mods = sorted(module_name(p, CORE) for p in CORE.rglob("*.py"))
    assert len(mods) > 20 and any(m.count(".") >= 2 for m in mods)      # the walk reaches subpackages
    code = "import sys\n" + "".join(f"import {m}\n" for m in mods) + \
        "bad = [m for m in sys.modules if m.split('.')[0] == 'scape_sim']\nprint(bad)\nassert not bad\n"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr


def test_package_exports_load_on_first_use_and_all_resolve():
    """A package re-exports its public names lazily: importing one module (the CLI imports
    scape_core.errors) loads none of the others, and every exported name resolves."""
    code = (
        "import sys, importlib\n"
        "import scape_core.errors\n"
        "heavy = [m for m in sys.modules if m.startswith(('scape_core.completion', 'scape_core.registration'))]\n"
        "assert not heavy, heavy\n"
        "for pkg in ['scape_core'] + ['scape_core.' + p for p in ('geometry', 'io', 'registration', 'model',\n"
        "                                                         'completion', 'animation')]:\n"
        "    mod = importlib.import_module(pkg)\n"
        "    missing = [n for n in mod.__all__ if getattr(mod, n, None) is None]\n"
        "    assert not missing, (pkg, missing)\n"
        "import scape_sim\n"
        "assert 'scape_sim.subjects' not in sys.modules\n"
        "missing = [n for n in scape_sim.__all__ if getattr(scape_sim, n, None) is None]\n"
        "assert not missing and len(scape_sim.__all__) > 20, missing\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr


def library_misuses(root: Path) -> list[str]:
    """Lines of the package that change the caller's matplotlib state (``matplotlib.use``, pyplot)
    or use a private name of trimesh or open3d (``trimesh.exchange.ply._parse_header``)."""
    bad = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            where = f"{path.relative_to(root.parent)}:{getattr(node, 'lineno', 0)}"
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "use" \
                    and isinstance(node.func.value, ast.Name) and node.func.value.id == "matplotlib":
                bad.append(f"{where} matplotlib.use")
            elif isinstance(node, (ast.Import, ast.ImportFrom)):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                    [node.module or ""] + [f"{node.module}.{a.name}" for a in node.names]
                bad += [f"{where} imports {n}" for n in names if n == "matplotlib.pyplot"]
                if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] in ("trimesh", "open3d"):
                    bad += [f"{where} imports {a.name} from {node.module}" for a in node.names
                            if a.name.startswith("_")]
            elif isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
                base = node.value
                while isinstance(base, ast.Attribute):
                    base = base.value
                if isinstance(base, ast.Name) and base.id in ("trimesh", "open3d", "o3d"):
                    bad.append(f"{where} uses {node.attr} of {base.id}")
    return bad


@pytest.mark.parametrize("root", [CORE, SIM], ids=["scape_core", "scape_sim"])
def test_library_code_leaves_matplotlib_alone_and_uses_public_apis_only(root):
    """Figures are drawn on their own ``Figure`` and canvas (a notebook's backend stays), and
    trimesh/open3d are used through their public APIs only."""
    bad = library_misuses(root)
    assert not bad, bad


def test_the_matplotlib_renderer_keeps_the_callers_backend():
    code = ("import sys, numpy as np, trimesh, matplotlib\n"
            "matplotlib.use('svg')\n"
            "from scape_sim import render\n"
            "m = trimesh.creation.icosphere(1)\n"
            "img = render.render_mesh(m.vertices, m.faces, view='front', size=(60, 80))\n"
            "assert img.shape == (80, 60, 3) and img.std() > 0, img.shape\n"
            "assert matplotlib.get_backend() == 'svg', matplotlib.get_backend()\n"
            "assert 'matplotlib.pyplot' not in sys.modules\n")
    env = {**os.environ, "SCAPE_NO_MITSUBA": "1"}     # the matplotlib renderer
    env.pop("MPLBACKEND", None)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0, res.stdout + res.stderr


def test_the_checks_themselves_can_fail(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from pkg.sub.b import thing\n")
    (pkg / "sub" / "b.py").write_text("def thing():\n    from pkg.a import _helper\n    from scape_sim.subjects import DatasetTruth\n")
    assert cycles(module_graph(pkg)) == [["pkg.a", "pkg.sub.b"]]
    private = [n for _, imps in import_edges(pkg).items() for _, _, names in imps for n in names if n.startswith("_")]
    assert private == ["_helper"]
    (pkg / "c.py").write_text("import matplotlib\nimport trimesh\nmatplotlib.use('Agg')\n"
                              "import matplotlib.pyplot as plt\nh = trimesh.exchange.ply._parse_header\n")
    assert len(library_misuses(pkg)) == 3, library_misuses(pkg)
    tree = ast.parse((pkg / "sub" / "b.py").read_text())
    assert [n for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module.startswith("scape_sim")]
