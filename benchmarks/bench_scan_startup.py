"""Benchmark: ``scape scan`` of one body in a fresh process (start-up included), issue 44.

    python -m benchmarks.bench_scan_startup [--mesh PATH] [--repeats N] [--baseline SRC]

Each row is the median wall time of ``--repeats`` fresh subprocesses (the venv's ``scape``
console script; ``scape scan MESH --rig cyberware_wbx --out OUT --no-coverage``), with the
scan's own ``settings.timings_s`` (``build_scene``: the backend's probe, Mitsuba's variant
initialisation and the scene; ``total_scan``) read back from its JSON sidecar:

* floors measured in the same run: the bare interpreter, ``import scape_sim.cli``, and
  ``import mitsuba; mi.set_variant("llvm_ad_rgb")`` (what a Mitsuba scan cannot avoid);
* the scan with the Mitsuba probe cache cold (a fresh, empty ``XDG_CACHE_HOME`` every run:
  the probe subprocess runs) and warm (after a first run);
* with ``--baseline SRC``: the same warm-cache scan with another source tree first on
  ``PYTHONPATH``, e.g. the code before a change: ``git archive HEAD | tar -x -C /tmp/head``,
  then ``--baseline /tmp/head``.

The mesh defaults to ``scape_sim.subjects.template_body()`` (26.7k triangles), written once.
Target (issue 44): under 1.5 s wall after a first run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _scape() -> str:
    exe = Path(sys.executable).parent / "scape"
    return str(exe) if exe.exists() else "scape"


def _time(cmd: list[str], env: dict, repeats: int, sidecar: Path | None = None, cwd: Path | None = None,
          fresh_cache: Path | None = None) -> dict:
    walls, build, total = [], [], []
    for i in range(repeats):
        e = dict(env)
        if fresh_cache is not None:
            e["XDG_CACHE_HOME"] = str(fresh_cache / f"cold{i}")
        t0 = time.perf_counter()
        res = subprocess.run(cmd, env=e, capture_output=True, text=True, check=False,
                             cwd=cwd or tempfile.gettempdir())  # not the repo: "-c" puts the cwd on sys.path
        walls.append(time.perf_counter() - t0)
        if res.returncode:
            raise SystemExit(f"{' '.join(cmd)} failed:\n{res.stdout}\n{res.stderr}")
        if sidecar is not None:
            t = json.loads(sidecar.read_text())["settings"]["timings_s"]
            build.append(t["build_scene"])
            total.append(t["total_scan"])
    med = statistics.median
    return {"wall": med(walls), "min": min(walls), "build": med(build) if build else None,
            "total": med(total) if total else None}


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", default=None, help="a mesh file (default: the template body)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--baseline", default=None, help="a source tree to time first on PYTHONPATH")
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        mesh = Path(args.mesh) if args.mesh else tmp / "body.ply"
        if not args.mesh:
            from scape_core.io.mesh import save_ply
            from scape_sim.subjects import template_body

            save_ply(mesh, *template_body())
        out = tmp / "out"
        sidecar = out / f"{mesh.stem}.json"
        scan = [_scape(), "scan", str(mesh), "--rig", "cyberware_wbx", "--out", str(out), "--no-coverage"]
        env = {k: v for k, v in os.environ.items() if k not in ("SCAPE_NO_PROBE_CACHE", "PYTHONPATH")}
        env["XDG_CACHE_HOME"] = str(tmp / "warm")
        if not env.get("DRJIT_LIBLLVM_PATH"):  # the libLLVM the scanner points Dr.Jit at
            from scape_sim.scanner import variants

            before = os.environ.get("DRJIT_LIBLLVM_PATH")
            variants.set_llvm_path()
            if os.environ.get("DRJIT_LIBLLVM_PATH") != before:
                env["DRJIT_LIBLLVM_PATH"] = os.environ["DRJIT_LIBLLVM_PATH"]
        py = sys.executable
        rows = [
            ("python -c pass", _time([py, "-c", "pass"], env, args.repeats)),
            ("import scape_sim.cli", _time([py, "-c", "import scape_sim.cli"], env, args.repeats)),
            ("import mitsuba + set_variant(llvm_ad_rgb)",
             _time([py, "-c", "import mitsuba as mi; mi.set_variant('llvm_ad_rgb')"], env, args.repeats)),
            ("scape scan, probe cache cold", _time(scan, env, args.repeats, sidecar, fresh_cache=tmp)),
        ]
        _time(scan, env, 1, sidecar)  # the first run fills the warm cache (and Dr.Jit's kernel cache)
        if args.baseline:
            benv = dict(env, PYTHONPATH=str(Path(args.baseline).resolve()))
            rows.append((f"scape scan, baseline ({args.baseline})", _time(scan, benv, args.repeats, sidecar)))
        rows.append(("scape scan, probe cache warm", _time(scan, env, args.repeats, sidecar)))
        backend = json.loads(sidecar.read_text())["settings"]

    print(f"mesh: {args.mesh or 'template_body()'}; backend {backend['backend']} ({backend['backend_variant']}); "
          f"median of {args.repeats} fresh processes (min in brackets)")
    print(f"{'what':48s} {'wall s':>14s} {'build_scene s':>14s} {'total_scan s':>13s}")
    for name, r in rows:
        b = f"{r['build']:.2f}" if r["build"] is not None else "-"
        t = f"{r['total']:.2f}" if r["total"] is not None else "-"
        print(f"{name:48s} {r['wall']:7.2f} ({r['min']:.2f}) {b:>14s} {t:>13s}")
    print("target (issue 44): scape scan < 1.5 s wall after a first run")
    return [{"what": n, **r} for n, r in rows]


if __name__ == "__main__":
    main()
