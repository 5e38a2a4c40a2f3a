"""Benchmark: skeleton recovery and the SCAPE pose model on the simulated pose data set.

    python -m benchmarks.bench_pose_model [--data DIR] [--heldout 10] [--seed 0] [--parts 16]

Without ``--data`` it uses the default generated data set that ``benchmarks.bench_completion``
also learns from (70 poses, 37 bodies, seed 0, tissue 1, stance jitter 5 deg; only the poses are
used), from the keyed cache (:mod:`benchmarks.cache`, under ``$SCAPE_BENCH_CACHE``, default
/tmp/scape_bench_cache: ``data-DIGEST``, keyed on those settings and the package and anny
versions), generated there when missing; ``--no-cache`` generates it in a temporary folder. Prints:

1. skeleton agreement with the GT 16 parts (overall and per part, Hungarian-matched);
2. held-out per-vertex errors of SCAPE vs rigid parts (Q = I) vs LBS (weights fitted to the
   training poses, driven by the part rotations and the recovered joints), with the oracle LBS
   that also gets every part's Procrustes translation on the target, as ratios to SCAPE;
3. timings: learning from the training poses and from all poses, the factorization, and the
   synthesis per mesh after factorization with each available sparse backend (ratios to splu).

Targets (issue 5): SCAPE beats both baselines; SCAPE mean held-out error < 5 mm; agreement > 90 %;
synthesis < 20 ms per mesh; learning from 70 poses < 2 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from benchmarks import cache


def _dataset(arg: str | None, fresh: bool = False) -> Path:
    """``--data``, else the default generated data set (:func:`benchmarks.bench_completion._dataset`)."""
    if arg:
        return Path(arg)
    from benchmarks.bench_completion import _dataset as generated

    return generated(None, fresh=fresh)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None, help="A `scape subjects` folder (default: see the module docstring).")
    ap.add_argument("--heldout", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--parts", type=int, default=16)
    ap.add_argument("--synth-reps", type=int, default=50)
    cache.add_cache_arg(ap)
    args = ap.parse_args(argv)

    from scape_core.geometry.sparse import HAVE_CHOLMOD
    from scape_core.model.deformation import DeformationSolver, edges_from_transforms
    from scape_core.model.scape_model import PoseLearningSettings, learn_pose_model
    from scape_core.model.registered_meshes import load_registered_meshes
    from scape_core.model.skeleton import part_motions
    from scape_sim.evaluate.pose_model import evaluate_pose_model, format_report

    data = _dataset(args.data, args.no_cache)
    settings = PoseLearningSettings(n_parts=args.parts)
    rep = evaluate_pose_model(data, args.heldout, args.seed, settings)
    model = rep.pop("model")
    print(format_report(rep))

    print("\nheld-out error, ratio to SCAPE (lower is better; > 1 means SCAPE wins)")
    base = rep["heldout_error"]["scape"]
    print(f"  {'method':<14} {'mean mm':>8} {'p95 mm':>8} {'mean/scape':>11} {'p95/scape':>10}")
    for k, v in rep["heldout_error"].items():
        print(f"  {k:<14} {v['mean_mm']:>8.2f} {v['p95_mm']:>8.2f} {v['mean_mm'] / base['mean_mm']:>11.2f} "
              f"{v['p95_mm'] / base['p95_mm']:>10.2f}")
    print("  (lbs_oracle_t is given each part's Procrustes translation on the target: more than a pose)")
    print("\nper-part held-out mean error (mm): part, scape, rigid, lbs")
    for p, v in base["per_part_mean_mm"].items():
        print(f"  {p:<12} {v:>7.2f} {rep['heldout_error']['rigid']['per_part_mean_mm'][p]:>7.2f} "
              f"{rep['heldout_error']['lbs']['per_part_mean_mm'][p]:>7.2f}")

    # learning from every pose (the 70-pose target), timed alone
    X, F, Ys, _ = load_registered_meshes(data / "pose", data / "pose" / "pose_000.ply")
    t0 = time.perf_counter()
    full = learn_pose_model(X, F, Ys, settings)
    t_full = time.perf_counter() - t0
    s = full.settings["seconds"]

    # synthesis after factorization, per backend (same poses, same machine)
    R_all, _ = part_motions(X, Ys, F, model.face_parts, model.n_parts)
    rows = []
    backends = ["splu"] + (["cholmod"] if HAVE_CHOLMOD else [])
    for be in backends:
        t0 = time.perf_counter()
        solver = DeformationSolver.build(X, F, backend=be)
        t_fac = time.perf_counter() - t0
        object.__setattr__(model, "solver", solver)  # swap the cached solver (frozen dataclass)
        model.synthesize(R_all[1])
        t0 = time.perf_counter()
        for r in range(args.synth_reps):
            model.synthesize(R_all[1 + r % (len(Ys) - 1)])
        t_syn = (time.perf_counter() - t0) / args.synth_reps
        E = edges_from_transforms(R_all[1][model.face_parts], solver.edges_hat)
        t0 = time.perf_counter()
        for r in range(args.synth_reps):
            solver.solve(E)
        t_solve = (time.perf_counter() - t0) / args.synth_reps
        rows.append((be, t_fac, t_syn, t_solve))
    # linear blend skinning of the same poses, as the baseline measured in the same run
    from scape_sim.evaluate.pose_model import chain_translations, fit_lbs_weights, lbs_candidates, lbs_vertices

    Rtr, ttr = part_motions(X, Ys, F, model.face_parts, model.n_parts)
    cand = lbs_candidates(model)
    W = fit_lbs_weights(X, Ys, Rtr, chain_translations(model, Rtr, ttr[:, model.root]), cand)
    tch = chain_translations(model, Rtr, ttr[:, model.root])
    lbs_vertices(X, Rtr[1], tch[1], cand, W)
    t0 = time.perf_counter()
    for r in range(args.synth_reps):
        i = 1 + r % (len(Ys) - 1)
        lbs_vertices(X, Rtr[i], tch[i], cand, W)
    t_lbs = (time.perf_counter() - t0) / args.synth_reps
    rows.append(("lbs", 0.0, t_lbs, float("nan")))
    print(f"\ntimings ({len(X)} vertices, {len(F)} triangles)")
    print(f"  learn from {len(Ys)} poses: {t_full:.1f} s (skeleton {s['skeleton']:.1f}, Q {s['deformations']:.1f}, "
          f"regression {s['regression']:.1f})   target < 120 s on 2 cores")
    print(f"  {'backend':<9} {'factor s':>9} {'synth ms':>9} {'solve ms':>9} {'synth/splu':>11}")
    for be, tf, ts, tv in rows:
        print(f"  {be:<9} {tf:>9.3f} {ts * 1e3:>9.2f} {tv * 1e3:>9.2f} {ts / rows[0][2]:>11.2f}")
    print("  synth = predict Q + edges + solve; solve = sparse product + back-substitution (3 right-hand sides);")
    print("  lbs = linear blend skinning of the template with fitted weights (the baseline, same poses)")
    print("  target: synthesis < 20 ms per mesh after factorization")
    rep["seconds"]["learn_all"] = t_full
    rep["synthesis_ms"] = {be: ts * 1e3 for be, _, ts, _ in rows}  # includes "lbs"
    return rep


if __name__ == "__main__":
    main()
