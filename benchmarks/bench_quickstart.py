"""Benchmark: the quickstart scenario end to end, per-stage wall time and peak memory, then
the cached rerun.

    python -m benchmarks.bench_quickstart [--scenario scenarios/quickstart.toml] [--rerun-only DIR]

Runs the scenario from scratch in a temporary folder and prints each stage's seconds, its
share of the run, and the process's peak resident memory when the stage finished. Then it
times reruns of the finished folder, each ``scape run`` in a fresh process as a user runs
it: every stage cached and every report image reused (``report: 0 images made``), and one
with the report's images deleted (each re-rendered: what every cached rerun cost before the
images were cached), measured in the same run as the baseline. ``--rerun-only DIR`` skips
the first run and times the reruns of the finished run folder DIR (made by this code).
Targets: the quickstart end to end in under 5 minutes on 2 cores (issue 8); a rerun with
every stage cached in under 5 s (issue 44).
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _rerun(scenario: str, run_dir: Path) -> tuple[float, str]:
    """Wall seconds of ``scape run SCENARIO --out RUN_DIR`` in a fresh process, and its report line."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "scape_sim", "run", scenario, "--out", str(run_dir)], check=True,
                   capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    lines = re.findall(r"report: \d+ images made, \d+ reused", (run_dir / "run.log").read_text())
    return seconds, lines[-1] if lines else "?"


def _reruns(scenario: str, run_dir: Path) -> None:
    _rerun(scenario, run_dir)  # settles the folder (and warms the file cache) before timing
    cached, line = _rerun(scenario, run_dir)
    for png in (run_dir / "report").glob("*.png"):
        png.unlink()
    redraw, line2 = _rerun(scenario, run_dir)
    again, line3 = _rerun(scenario, run_dir)
    print(f"\n{'rerun, every stage cached (fresh process)':<46} {'seconds':>8}  report")
    print(f"{'  report images re-rendered (no image cache)':<46} {redraw:>8.1f}  {line2}")
    print(f"{'  report images reused':<46} {cached:>8.1f}  {line}")
    print(f"{'  reused again after the re-render':<46} {again:>8.1f}  {line3}")
    print(f"speed-up of the cached rerun: {redraw / cached:.1f}x; target: under 5 s")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(Path(__file__).resolve().parents[1] / "scenarios" / "quickstart.toml"))
    ap.add_argument("--rerun-only", type=Path, default=None, metavar="DIR",
                    help="time only the cached reruns of this finished run folder")
    args = ap.parse_args(argv)
    if args.rerun_only is not None:
        _reruns(args.scenario, args.rerun_only)
        return
    from scape_sim.runner import run_scenario
    from scape_sim.scenario import load_scenario

    scn = load_scenario(args.scenario)
    tmp = tempfile.mkdtemp(prefix="bench_quickstart-")
    try:
        run_dir = Path(tmp) / "run"
        t0 = time.perf_counter()
        metrics = run_scenario(scn, run_dir)
        total = time.perf_counter() - t0
        stages = metrics["stages"]
        print(f"{'stage':<14} {'seconds':>9} {'share':>7} {'peak MiB':>9}")
        for name, st in stages.items():
            print(f"{name:<14} {st['seconds']:>9.1f} {st['seconds'] / total:>7.1%} {st.get('peak_rss_mb') or 0:>9.0f}")
        print(f"{'total (with report)':<14} {total:>9.1f} {1:>7.0%}")
        print("target: under 300 s on 2 cores")
        _reruns(args.scenario, run_dir)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
