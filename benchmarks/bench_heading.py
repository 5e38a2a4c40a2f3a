"""Benchmark: the learned heading estimate and the marker-free start it gives, against today's search.

    python -m benchmarks.bench_heading [--kind hard] [--dev-cases 6] [--cases 12] [--no-check]
        [--weights FILE] [--no-search]

On the varied world's dev set and sealed check set (:mod:`scape_sim.checkset`, cached as
``bench_checkset`` makes them), every case is scanned by the Kinect placed per case. Per set it
prints:

- the heading estimate's error (degrees, the best bin against the trunk's true facing), its
  median, the cases within 45 degrees and the front-back flips (over 135 degrees), and its time;
- with the search (default): the marker-free start (:func:`scape_core.completion.init.init_from_scan`,
  what ``complete`` starts its fit from) with the learned headings and with today's evenly spaced
  headings, side by side on the same cases: the start's yaw error (the rotation that best maps
  the start onto the truth, about z), the cases more than 45 degrees off, and seconds per start.

Whole completions with and without the estimate: ``python -m benchmarks.bench_checkset --kind hard
--rigs kinect --settings '{"init": {"heading_net": "off"}}'`` against the default.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def yaw_error_deg(Y: np.ndarray, G: np.ndarray) -> float:
    """|yaw| (degrees) of the rotation that best maps vertices Y onto G (same topology, (n, 3))."""
    from scape_core.geometry.rigid import procrustes

    R, _ = procrustes(Y, G)
    return float(abs((np.degrees(np.arctan2(R[1, 0], R[0, 0])) + 180.0) % 360.0 - 180.0))


def run_set(model, folder, weights, with_search: bool) -> list[dict]:
    from scipy.spatial import cKDTree

    from scape_core.completion.free_space import FreeSpaceMap
    from scape_core.completion.heading_net import estimate_heading
    from scape_core.completion.init import init_from_scan
    from scape_core.completion.settings import INIT_POINTS
    from scape_core.completion.view_image import relative_heading, toward_sensor
    from scape_sim.checkset import load_check_set, placed_rig
    from scape_sim.heading_training import trunk_facing
    from scape_sim.scanner import load_rig, scan_mesh

    manifest, cases = load_check_set(folder)
    truth = np.load(folder / "truth.npz")
    rows = []
    for ci, case in enumerate(cases):
        rig = placed_rig(load_rig("kinect_v1_front"), case)
        scan, _ = scan_mesh(case.vertices, case.faces, rig, seed=ci, compute_coverage=False)
        sensor = np.asarray(scan.camera_position(), np.float64)
        t = time.perf_counter()
        est = estimate_heading(scan.points, scan.normals, sensor, weights)
        t_net = time.perf_counter() - t
        toward = toward_sensor(scan.points, scan.normals, sensor)
        true_rel = np.degrees(relative_heading(trunk_facing(truth["part_rotations"][ci]), toward)) % 360.0
        err = abs((est.relative_deg() - true_rel + 180.0) % 360.0 - 180.0)
        row = {"set": manifest["split"], "case": case.name, "pose": case.pose_name, "true_deg": true_rel,
               "estimate_deg": est.relative_deg(), "confidence": float(est.probabilities.max()),
               "net_error_deg": err, "estimate_s": t_net}
        if with_search:
            rng = np.random.default_rng(0)
            P, N = scan.points, scan.normals
            if len(P) > INIT_POINTS:
                k = np.sort(rng.choice(len(P), INIT_POINTS, replace=False))
                P, N = P[k], N[k]
            fs = FreeSpaceMap(scan.points, sensor)
            for label, he in (("net", est), ("search", None)):
                t = time.perf_counter()
                _, Y, info = init_from_scan(model, P, N, cKDTree(P), 8, 0, model.pose_candidates, None, False,
                                            "articulated", size_shape=True, learned_prior=True, free_space=fs,
                                            heading_estimate=he)
                row[f"{label}_s"] = time.perf_counter() - t
                row[f"{label}_yaw_error_deg"] = yaw_error_deg(Y, case.vertices)
        rows.append(row)
        extra = "" if not with_search else (f"; start yaw error: net {row['net_yaw_error_deg']:5.1f} ({row['net_s']:.1f} s)"
                                             f", search {row['search_yaw_error_deg']:5.1f} ({row['search_s']:.1f} s)")
        print(f"{manifest['split']:>5} {case.name} {case.pose_name:>22} true {true_rel:5.0f} estimate "
              f"{est.relative_deg():5.0f} (p {row['confidence']:.2f}) error {err:5.1f} deg{extra}", flush=True)
    return rows


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kind", default="hard", choices=("hard", "population"))
    ap.add_argument("--cases", type=int, default=12)
    ap.add_argument("--dev-cases", type=int, default=6)
    ap.add_argument("--no-check", action="store_true")
    ap.add_argument("--no-search", action="store_true", help="the heading estimate alone")
    ap.add_argument("--weights", default=None, help="weights file (default: the shipped one)")
    args = ap.parse_args(argv)

    from benchmarks import cache
    from benchmarks.bench_checkset import check_set
    from benchmarks.bench_completion import DEFAULT_BODIES, DEFAULT_COMPONENTS, DEFAULT_POSES, trained_model

    model = None
    if not args.no_search:
        model, _ = trained_model(cache.dataset(DEFAULT_POSES, DEFAULT_BODIES), DEFAULT_COMPONENTS)
    rows = []
    sets = ([("dev", args.dev_cases)] if args.dev_cases else []) + ([] if args.no_check else [("check", args.cases)])
    for split, n in sets:
        rows += run_set(model, check_set(args.kind, split, n), args.weights, not args.no_search)
    print(f"\n{args.kind} sets, Kinect placed per case (dev = tuning, check = sealed, report it)")
    hdr = f"{'set':>5} {'cases':>5} {'net median':>10} {'<=45':>5} {'flips':>5} {'net ms':>6}"
    if not args.no_search:
        hdr += f" | {'start >45 deg off: net':>22} {'search':>6} | {'s/start: net':>12} {'search':>6}"
    print(hdr)
    for split in dict.fromkeys(r["set"] for r in rows):
        rr = [r for r in rows if r["set"] == split]
        e = np.array([r["net_error_deg"] for r in rr])
        line = (f"{split:>5} {len(rr):>5} {np.median(e):10.1f} {int((e <= 45).sum()):>5} {int((e > 135).sum()):>5} "
                f"{1e3 * np.mean([r['estimate_s'] for r in rr]):6.1f}")
        if not args.no_search:
            ne = np.array([r["net_yaw_error_deg"] for r in rr])
            se = np.array([r["search_yaw_error_deg"] for r in rr])
            line += (f" | {int((ne > 45).sum()):>16} of {len(rr):<3} {int((se > 45).sum()):>6} | "
                     f"{np.mean([r['net_s'] for r in rr]):12.1f} {np.mean([r['search_s'] for r in rr]):6.1f}")
        print(line)
    return rows


if __name__ == "__main__":
    main()
