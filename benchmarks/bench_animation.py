"""Benchmark: SCAPE animation from simulated mocap vs linear blend skinning from the same markers.

    python -m benchmarks.bench_animation [--model M.npz] [--motions walk,arm_swings,squat,turn]
        [--fps 30] [--seed 0] [--shape-frames 3] [--out DIR] [--gif]

For each motion a person from neither training set is captured with the 52-marker layout and
the default mocap noise (2 mm noise, 4 mm skin sliding, dropouts 0.05 per marker-second of 3-15
frames), animated with :func:`scape_core.animation.animate`, and compared against the GT mesh
sequence beside the LBS baseline (:func:`scape_sim.evaluate.animation.lbs_baseline`). Prints per
motion: per-frame vertex error mean / p95 (averaged over frames) for SCAPE and LBS with their
ratio, the frame-to-frame jump statistics at dropout frames (max of result jump / GT jump, and
how many dropout frames the result moves more than the GT), and frames per second (in total,
shape estimate included, and for the tracking alone). Writes ``report.json`` and one error plot
per motion under ``--out``.

The model: ``--model`` (a file with a shape model and marker map), else the model
``benchmarks.bench_completion`` learns by default (70 poses, 37 bodies, 10 components), reused
from the keyed cache (:mod:`benchmarks.cache`, under ``$SCAPE_BENCH_CACHE``, default
/tmp/scape_bench_cache) when either benchmark stored it there: ``model-DIGEST/model.npz``, keyed
on the generated data set's key (poses, bodies, seed, tissue, stance jitter, package and anny
versions), the components and the learning settings. Else it is learned here the same way
(several minutes), stored in the cache and written to ``--out``/model.npz. ``--no-cache`` learns
it afresh from a data set generated in a temporary folder and stores nothing in the cache.

Targets (issue 7): mean per-frame error < 12 mm; no jump larger than the motion itself at a
dropout; > 2 frames/s on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from benchmarks import cache


def _model(arg: str | None, out: Path, fresh: bool = False):
    from scape_core.completion.marker_map import marker_map_from_model, with_marker_map
    from scape_core.model.scape_model import ScapeModel
    from scape_sim.mocap import MARKER_NAMES, marker_vertices

    if arg:
        m = ScapeModel.load(arg)
    else:
        from benchmarks.bench_completion import DEFAULT_COMPONENTS, _dataset, trained_model

        m, learned = trained_model(_dataset(None, fresh=fresh), DEFAULT_COMPONENTS, fresh=fresh)
        if learned:
            m.save(out / "model.npz")
    if not marker_map_from_model(m):
        m = with_marker_map(m, {n: int(i) for n, i in zip(MARKER_NAMES, marker_vertices())})
    return m


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None)
    ap.add_argument("--motions", default="walk,arm_swings,squat,turn")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--shape-frames", type=int, default=3)
    ap.add_argument("--out", default="/tmp/scape_animation_bench")
    ap.add_argument("--gif", action="store_true", help="Also render animation.gif per motion (slow).")
    cache.add_cache_arg(ap)
    args = ap.parse_args(argv)

    from scape_core.animation.animate import AnimationSettings, animate
    from scape_core.completion.marker_map import marker_map_from_model
    from scape_sim.evaluate.animation import evaluate_animation, lbs_baseline, plot_errors, summary
    from scape_sim.mocap import CaptureTruth, capture_motion, load_mocap

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    model = _model(args.model, out, fresh=args.no_cache)
    mm = marker_map_from_model(model)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(f"model: {model.n_vertices} vertices, {model.n_parts} parts, "
          f"{0 if not model.has_shape_model else len(model.shape_basis)} shape components; {cores} cores")
    rows, report = [], {}
    for motion in [m for m in args.motions.split(",") if m]:
        d = out / motion
        cap = capture_motion(motion, d, seed=args.seed, fps=args.fps)
        Z, names, fps = load_mocap(d / "markers.npz")
        truth = CaptureTruth.load(d / "truth.npz")
        anim = animate(model, Z, list(names), fps, AnimationSettings(shape_frames=args.shape_frames))
        t0 = time.perf_counter()
        lbs = lbs_baseline(model, Z, list(names), mm)
        t_lbs = time.perf_counter() - t0
        met = evaluate_animation(anim.vertices, truth, lbs, markers=Z)
        plot_errors(met, d / "errors.png", fps=fps, title=f"{motion}: per-frame vertex error")
        if args.gif:
            from scape_sim.commands.animate import render_gif

            render_gif(anim.vertices, truth.vertices, anim.faces, d / "animation.gif", fps)
        s, b = met["scape"], met["lbs"]
        row = {"motion": motion, "frames": anim.n_frames, "missing_pct": 100 * cap["missing_fraction"],
               "scape_mean": s["mean_mm"], "scape_p95": s["p95_mm"], "lbs_mean": b["mean_mm"], "lbs_p95": b["p95_mm"],
               "worst_frame_mean": s["max_frame_mean_mm"],
               "dropouts": s["dropout_frames"], "drop_jump_ratio": s["dropout_max_jump_ratio"],
               "drop_excess_mm": s["dropout_max_jump_excess_mm"], "drop_over_gt": s["dropout_frames_exceeding_gt"],
               "jump_ratio_all": s["max_jump_ratio"], "lbs_drop_jump_ratio": b["dropout_max_jump_ratio"],
               "fps_total": anim.frames_per_second, "fps_tracking": anim.diagnostics["tracking_fps"],
               "shape_s": anim.diagnostics["shape_seconds"], "lbs_s": t_lbs}
        rows.append(row)
        report[motion] = {"row": row, "metrics": summary(met), "shape": anim.shape.tolist() if anim.shape is not None else None}
        print(f"{motion}: {row['frames']} frames, SCAPE {row['scape_mean']:.1f}/{row['scape_p95']:.1f} mm, "
              f"LBS {row['lbs_mean']:.1f}/{row['lbs_p95']:.1f} mm, {row['fps_total']:.2f} frames/s", flush=True)

    hdr = (f"{'motion':<11}{'frames':>7}{'miss%':>6} | {'SCAPE mean':>10}{'p95':>7} | {'LBS mean':>9}{'p95':>7}"
           f"{'LBS/SC':>7} | {'drops':>6}{'jump/GT':>8}{'excess':>7}{'>GT':>5}{'all j/GT':>9} | {'fps':>5}{'track':>6}")
    print("\nper-frame vertex error (mm, mean over frames of per-frame mean / p95); jumps at dropout frames: "
          "max (result jump / GT jump), max excess (mm), frames where result > GT; frames per second")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(f"{r['motion']:<11}{r['frames']:>7d}{r['missing_pct']:>6.1f} | {r['scape_mean']:>10.1f}{r['scape_p95']:>7.1f} | "
              f"{r['lbs_mean']:>9.1f}{r['lbs_p95']:>7.1f}{r['lbs_mean'] / r['scape_mean']:>7.2f} | {r['dropouts']:>6d}"
              f"{r['drop_jump_ratio']:>8.2f}{r['drop_excess_mm']:>7.1f}{r['drop_over_gt']:>5d}{r['jump_ratio_all']:>9.2f} | "
              f"{r['fps_total']:>5.2f}{r['fps_tracking']:>6.2f}")
    if rows:
        print(f"{'all':<11}{sum(r['frames'] for r in rows):>7d}{'':>6} | {np.mean([r['scape_mean'] for r in rows]):>10.1f}"
              f"{np.mean([r['scape_p95'] for r in rows]):>7.1f} | {np.mean([r['lbs_mean'] for r in rows]):>9.1f}"
              f"{np.mean([r['lbs_p95'] for r in rows]):>7.1f}")
    print("targets: SCAPE mean < 12 mm; jump/GT <= 1 at dropouts; > 2 frames/s on 2 cores")
    (out / "report.json").write_text(json.dumps(report, indent=1, default=float))
    return report


if __name__ == "__main__":
    main()
