"""Benchmark: time to generate the ground-truth data sets (default sizes 70 + 37 meshes).

    python -m benchmarks.bench_subjects [--poses 70] [--bodies 37]

Prints one table: the anny model build (its cache already built), the generation of the
pose and body data sets (posing with DQS + soft tissue, PLY writing, truth), and the same
generation with the soft tissue off, as the baseline measured in the same run.
"""

from __future__ import annotations

import argparse
import tempfile
import time


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=70)
    ap.add_argument("--bodies", type=int, default=37)
    args = ap.parse_args(argv)

    from scape_sim.subjects import body_model, generate_datasets

    rows = []
    t0 = time.perf_counter()
    body_model()
    rows.append({"step": "anny body model (cached)", "seconds": time.perf_counter() - t0, "meshes": 0})
    for tissue in (1.0, 0.0):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            generate_datasets(tmp, n_poses=args.poses, n_bodies=args.bodies, seed=0, tissue=tissue)
            dt = time.perf_counter() - t0
        rows.append({"step": f"generate {args.poses}+{args.bodies} meshes, tissue={tissue:g}", "seconds": dt,
                     "meshes": args.poses + args.bodies})
    base = rows[-1]["seconds"]
    print(f"{'step':<44} {'seconds':>9} {'ms/mesh':>9} {'vs tissue=0':>12}")
    for r in rows:
        per = 1000 * r["seconds"] / r["meshes"] if r["meshes"] else float("nan")
        ratio = r["seconds"] / base if r["meshes"] else float("nan")
        print(f"{r['step']:<44} {r['seconds']:>9.2f} {per:>9.1f} {ratio:>12.2f}")
    print("target: default data sets (70 + 37) in under 30 s on 2 cores after anny's first-use cache")
    return rows


if __name__ == "__main__":
    main()
