"""Benchmark: the drawn population's stature and BMI against the survey's percentiles.

    python -m benchmarks.bench_population [--people 200] [--seed 0] [--bodies 37]

Draws ``--people`` adults of :mod:`scape_sim.population` (the body data set's "survey"
population), measures each solved anny phenotype (rest-pose stature, volume BMI at 1,000 kg/m^3)
and prints, per sex, the generated percentiles beside the survey's (NHANES 2015-2018); then the
same for the people of a body data set of ``--bodies`` (the paper's 37 by default) as
``generate_datasets(seed=--seed)`` draws them. Also prints how far each solved person is from
its drawn target (the solver's error) and the time per person. The uniform population
(anny's axes uniform, the former default) is measured beside it as the baseline.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _table(title: str, heights: np.ndarray, bmis: np.ndarray, sexes: list[str]) -> list[dict]:
    from scape_sim.population import percentile_table

    rows = percentile_table(heights, bmis, sexes)
    print(f"\n{title}")
    print(f"{'quantity':<11} {'sex':<7} {'n':>4} " + " ".join(f"{'p' + str(p):>11}" for p in sorted({r['percentile'] for r in rows})))
    for qty in ("stature_cm", "bmi"):
        for sex in ("male", "female"):
            rr = [r for r in rows if r["quantity"] == qty and r["sex"] == sex]
            print(f"{qty:<11} {sex:<7} {rr[0]['n']:>4} " + " ".join(f"{r['generated']:5.1f}/{r['survey']:5.1f}" for r in rr))
    print("(each cell: generated / survey)")
    return rows


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--people", type=int, default=200)
    ap.add_argument("--bodies", type=int, default=37)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.people < 2 or args.bodies < 0:
        raise SystemExit("error: --people must be >= 2 and --bodies >= 0")

    from scape_sim.population import SURVEY, measure_people, sample_population
    from scape_sim.subjects import body_model, sample_body_phenotypes

    body_model()
    t0 = time.perf_counter()
    people = sample_population(args.people, np.random.default_rng(args.seed), body_model())
    per = (time.perf_counter() - t0) / args.people
    H = np.array([p.height_m for p in people])
    B = np.array([p.bmi for p in people])
    sexes = [p.sex for p in people]
    print(f"survey: {SURVEY.name}")
    print(f"{args.people} people solved in {per:.2f} s each; solver error: stature max "
          f"{1000 * max(abs(p.height_m - p.target_height_m) for p in people):.2f} mm, BMI max "
          f"{max(abs(p.bmi - p.target_bmi) for p in people):.3f}")
    out = {"survey": _table(f"{args.people} drawn adults (seed {args.seed})", H, B, sexes)}

    rng = np.random.default_rng(args.seed)
    uni = sample_body_phenotypes(args.people, rng, body_model().local_change_labels)
    Hu, Bu = measure_people(body_model(), uni)
    out["uniform"] = _table(f"baseline: {args.people} adults of the uniform population", Hu, Bu,
                            ["female" if i % 2 else "male" for i in range(args.people)])

    if args.bodies:
        # the body data set's own people, drawn as generate_datasets draws them
        seeds = np.random.default_rng(args.seed).integers(0, 2**63, size=3)
        body = sample_population(args.bodies, np.random.default_rng(seeds[1]), body_model())
        out["body"] = _table(f"body data set of {args.bodies} (generate_datasets seed {args.seed})",
                             np.array([p.height_m for p in body]), np.array([p.bmi for p in body]),
                             [p.sex for p in body])
        bmis = np.array([p.bmi for p in body])
        print(f"body data set BMI {bmis.min():.1f}-{bmis.max():.1f}, median {np.median(bmis):.1f}; stature "
              f"{min(p.height_m for p in body):.2f}-{max(p.height_m for p in body):.2f} m")
    return out


if __name__ == "__main__":
    main()
