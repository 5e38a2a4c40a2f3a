"""Benchmark: the pose model learned from meshes as a registration leaves them (issue 42, item 4c).

    python -m benchmarks.bench_perturbed_learning [--poses 40] [--heldout 8] [--seed 0]

Generates (or reuses from the keyed cache, :mod:`benchmarks.cache`: ``data-DIGEST`` under
``$SCAPE_BENCH_CACHE``, default /tmp/scape_bench_cache) a pose data set of ``--poses`` poses and no
bodies (seed 0, tissue 1, stance jitter 5 deg), holds out ``--heldout`` poses (never pose_000, the
template pose), and learns the pose model from the others (40 poses by default: with 16, 12 for training, even the
exact meshes give about 7.6 mm held out, the torso not yet split into its parts):

- exact: the simulation's meshes as they are (the baseline);
- rigid only: each training mesh given its own scale, heading, x-up axes and origin
  (:data:`scape_sim.perturb.RIGID_ONLY`);
- sliding + retriangulation: each training mesh slid along its surface and re-cut, in its frame;
- registration (defaults): everything :class:`scape_sim.perturb.RegistrationPerturbation` does by default;
- registration, scale 1.5 %: the same with ``scale_sigma`` 0.015 (the issue's setting).

Each training mesh is perturbed independently (the template, pose_000, too), written as PLY and
read back with :func:`scape_core.model.load_registered_meshes` (so re-triangulated meshes take the
template's faces, as with real data). Each set is learned twice: with the per-instance scale
(``instance_scale``, the default) and, as the baseline, with the plain regression. Every model
then fits each held-out pose and the template pose UNPERTURBED (:func:`scape_core.model.fit_pose`):
the per-vertex error against the truth, mean and p95 in mm, with the ratio to the exact meshes'
model of the same regression. Also printed: the spread the perturbation made,
as the 5th / 95th percentile of the edge-length ratio between each training mesh and the template
(median over meshes; the exact row is the pose alone), the share of faces re-cut, and the area's
standard deviation relative to the unperturbed meshes.

Targets (issue 42): learned from perturbed meshes (scale 1.5 %, sliding spread as measured on real
data), held-out error against the unperturbed truth < 5 mm; the template pose reconstructed by its
own model < 2 mm.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks import cache


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=40)
    ap.add_argument("--heldout", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    cache.add_cache_arg(ap)
    args = ap.parse_args(argv)

    from scape_core.io.mesh import save_ply
    from scape_core.model.registered_meshes import load_registered_meshes
    from scape_core.model.scape_model import PoseLearningSettings, fit_pose, learn_pose_model
    from scape_sim.perturb import (
        NONE,
        RIGID_ONLY,
        RegistrationPerturbation,
        edge_ratio_percentiles,
        perturb_registration,
        surface_area,
    )

    data = cache.dataset(args.poses, 0, fresh=args.no_cache)
    X, F, Ys, names = load_registered_meshes(data / "pose", data / "pose" / "pose_000.ply")
    rng = np.random.default_rng(args.seed)
    held = np.sort(1 + rng.permutation(len(Ys) - 1)[: args.heldout])
    train = np.array([i for i in range(len(Ys)) if i not in set(held)])
    configs = [
        ("exact", NONE),
        ("rigid only", RIGID_ONLY),
        ("sliding + retriangulation", replace(NONE, slide_sigma=RegistrationPerturbation().slide_sigma,
                                              retriangulate_fraction=RegistrationPerturbation().retriangulate_fraction)),
        ("registration (defaults)", RegistrationPerturbation()),
        ("registration, scale 1.5 %", RegistrationPerturbation(scale_sigma=0.015)),
    ]
    rows = []
    for ci, (label, s) in enumerate(configs):
        prng = np.random.default_rng([args.seed, ci])
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            spreads, areas, recut = [], [], []
            for i in train:
                Vi, Fi = perturb_registration(Ys[i], F, prng, s)
                save_ply(Path(tmp) / names[i], Vi, Fi)
                areas.append(surface_area(Vi, Fi) / surface_area(Ys[i], F))
                recut.append((Fi != F).any(axis=1).mean())
            t_perturb = time.perf_counter() - t0
            Xp, Fp, Yp, _ = load_registered_meshes(tmp, Path(tmp) / names[0])
        for k in range(1, len(Yp)):
            spreads.append(edge_ratio_percentiles(Yp[0], Yp[k], F))
        sp = np.median(np.array(spreads), axis=0)
        for regression, scaled in (("scaled", True), ("plain", False)):
            t0 = time.perf_counter()
            model = learn_pose_model(Xp, Fp, Yp, PoseLearningSettings(instance_scale=scaled))
            t_learn = time.perf_counter() - t0
            err = np.concatenate([fit_pose(model, Ys[i]).errors for i in held]) * 1e3
            tpl = fit_pose(model, Ys[0]).errors * 1e3
            rows.append({"config": label, "regression": regression,
                         "heldout_mean_mm": float(err.mean()), "heldout_p95_mm": float(np.percentile(err, 95)),
                         "template_mean_mm": float(tpl.mean()), "template_p95_mm": float(np.percentile(tpl, 95)),
                         "scale_sd_pct": model.settings["instance_scale"]["sd_percent"],
                         "edge_p5": float(sp[0]), "edge_p95": float(sp[1]), "recut": float(np.mean(recut[1:] or [0.0])),
                         "area_sd_pct": float(np.std(areas) * 100), "perturb_s": t_perturb, "learn_s": t_learn})
            print(f"  {label}, {regression} regression: perturbed in {t_perturb:.1f} s, learned in {t_learn:.1f} s",
                  flush=True)

    base = {r["regression"]: r for r in rows if r["config"] == "exact"}
    print(f"\npose model learned from {len(train)} meshes ({len(X)} vertices), {len(held)} held-out poses "
          f"{held.tolist()} and the template pose fitted unperturbed; errors per vertex vs the truth")
    print(f"  {'training meshes':<27} {'regression':<10} {'held mean':>9} {'held p95':>9} {'mean/exact':>10} "
          f"{'tpl mean':>9} {'tpl p95':>8} {'tpl/exact':>9} {'scale sd':>8} {'edge p5':>8} {'edge p95':>8} "
          f"{'re-cut':>7} {'area sd':>8}")
    for r in rows:
        b = base[r["regression"]]
        print(f"  {r['config']:<27} {r['regression']:<10} {r['heldout_mean_mm']:>9.2f} {r['heldout_p95_mm']:>9.2f} "
              f"{r['heldout_mean_mm'] / b['heldout_mean_mm']:>10.2f} {r['template_mean_mm']:>9.2f} "
              f"{r['template_p95_mm']:>8.2f} {r['template_mean_mm'] / b['template_mean_mm']:>9.2f} "
              f"{r['scale_sd_pct']:>7.2f}% {r['edge_p5']:>8.3f} {r['edge_p95']:>8.3f} {100 * r['recut']:>6.1f}% "
              f"{r['area_sd_pct']:>7.2f}%")
    print("  regression: scaled = one isotropic scale per training mesh beside the regression (the default),")
    print("  plain = the regression alone (the baseline); scale sd: the spread of the fitted per-mesh scales")
    print("  errors in mm; mean/exact and tpl/exact against the exact meshes' model of the same regression;")
    print("  edge p5 / p95: edge-length ratio of each training mesh to the template (median over meshes;")
    print("  the exact row is the pose alone); re-cut: share of faces differing from the template's;")
    print("  area sd: standard deviation of each mesh's area over its unperturbed area")
    print("  real registered data (one person): edge p5 / p95 about 0.75 / 1.45 between poses, area sd 1.3 %, "
          "25-40 % of faces re-cut")
    print("  targets: registration, scale 1.5 %: held-out mean < 5 mm; template pose by its own model < 2 mm")
    return rows


if __name__ == "__main__":
    main()
