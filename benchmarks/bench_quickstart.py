"""Benchmark: the quickstart scenario end to end, per-stage wall time and peak memory.

    python -m benchmarks.bench_quickstart [--scenario scenarios/quickstart.toml]

Runs the scenario from scratch in a temporary folder and prints each stage's seconds, its
share of the run, and the process's peak resident memory when the stage finished.
Target (issue 8): the quickstart end to end in under 5 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(Path(__file__).resolve().parents[1] / "scenarios" / "quickstart.toml"))
    args = ap.parse_args(argv)
    from scape_sim.runner import run_scenario
    from scape_sim.scenario import load_scenario

    scn = load_scenario(args.scenario)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        metrics = run_scenario(scn, Path(tmp) / "run")
        total = time.perf_counter() - t0
    stages = metrics["stages"]
    print(f"{'stage':<14} {'seconds':>9} {'share':>7} {'peak MiB':>9}")
    for name, st in stages.items():
        print(f"{name:<14} {st['seconds']:>9.1f} {st['seconds'] / total:>7.1%} {st.get('peak_rss_mb') or 0:>9.0f}")
    print(f"{'total (with report)':<14} {total:>9.1f} {1:>7.0%}")
    print("target: under 300 s on 2 cores")


if __name__ == "__main__":
    main()
