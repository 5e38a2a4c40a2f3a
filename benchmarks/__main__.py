"""Run every benchmark module and print its table: ``python -m benchmarks [NAME ...]``.

Each ``benchmarks/bench_*.py`` is run in its own process (so one backend's crash or memory
does not affect the next); NAME selects modules by substring.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path


def main() -> int:
    names = sorted(p.stem for p in Path(__file__).parent.glob("bench_*.py"))
    wanted = sys.argv[1:]
    if wanted:
        names = [n for n in names if any(w in n for w in wanted)]
    failed = []
    for name in names:
        print(f"\n=== {name} ===", flush=True)
        t0 = time.time()
        rc = subprocess.call([sys.executable, "-m", f"benchmarks.{name}"])
        print(f"--- {name}: exit {rc}, {time.time() - t0:.1f} s", flush=True)
        if rc:
            failed.append(name)
    if failed:
        print(f"\nfailed: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
