"""Benchmark: normals estimated for a bare point cloud against the scanner's own.

    python -m benchmarks.bench_normals [--cases 12] [--seed 1234] [--rigs kinect_v1_front,cyberware_wbx,...]

Scans held-out people (``make_heldout_cases``) with each rig, drops the scanner's normals and
estimates them from the points alone (:func:`scape_core.geometry.normals.estimate_oriented_normals`, as
completion does for a scan file without normals). Prints per case and per rig: the share of scan
points whose normal is on the wrong side of the GT surface's (``flipped``), the median angle to the
GT normal, whether the scan was taken for a single view, and the estimation time; the scanner's
own grid normals side by side. GT normals are read here, in the evaluation, never by the method.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

RIGS = ("kinect_v1_front", "wbx_single_head", "front_back", "cyberware_wbx")


def normal_errors(N: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    """(share with N . gt < 0, median angle in degrees) for unit normals N, gt (k, 3)."""
    c = np.einsum("ij,ij->i", N, gt)
    return float(np.mean(c < 0)), float(np.degrees(np.median(np.arccos(np.clip(c, -1.0, 1.0)))))


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=12)
    ap.add_argument("--seed", type=int, default=1234)
    ap.add_argument("--rigs", default=",".join(RIGS))
    args = ap.parse_args(argv)

    from scape_core.geometry.normals import estimate_oriented_normals, view_direction
    from scape_sim.evaluate.completion import make_heldout_cases
    from scape_sim.scanner import load_rig, scan_mesh
    from scape_sim.subjects import body_model

    F = body_model().faces
    cases = make_heldout_cases(args.cases, seed=args.seed)
    rigs = [r for r in args.rigs.split(",") if r]
    out: dict = {}
    print(f"{'rig':>16} {'case':>11} {'points':>7} {'view':>7} {'flipped %':>9} {'scanner %':>9} "
          f"{'angle':>6} {'scanner':>7} {'time s':>6}")
    for rig in rigs:
        rows = []
        for ci, case in enumerate(cases):
            V = case["vertices"]
            scan, truth = scan_mesh(V, F, load_rig(rig), seed=ci, compute_coverage=False)
            P = scan.points
            ok = truth.face_id >= 0
            T = V[F[truth.face_id[ok]]]
            gn = np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])
            gn /= np.linalg.norm(gn, axis=1, keepdims=True)
            t = time.perf_counter()
            N = estimate_oriented_normals(P)
            dt = time.perf_counter() - t
            single = view_direction(P) is not None
            fe, ae = normal_errors(N[ok], gn)
            fs, as_ = normal_errors(scan.normals[ok], gn)
            rows.append((fe, fs, ae, as_, dt))
            print(f"{rig:>16} {case['name']:>11} {len(P):7d} {'single' if single else 'around':>7} {100 * fe:9.2f} "
                  f"{100 * fs:9.2f} {ae:6.1f} {as_:7.1f} {dt:6.2f}", flush=True)
        a = np.array(rows)
        out[rig] = {"flipped_pct": [100 * a[:, 0].min(), 100 * a[:, 0].max()],
                    "scanner_flipped_pct": [100 * a[:, 1].min(), 100 * a[:, 1].max()],
                    "median_angle_deg": float(np.mean(a[:, 2])), "scanner_median_angle_deg": float(np.mean(a[:, 3])),
                    "seconds": float(np.mean(a[:, 4]))}
    print("\nper rig over the cases: flipped % (min-max), mean of the median angles (degrees), mean time")
    for rig, r in out.items():
        print(f"{rig:>16}: estimated {r['flipped_pct'][0]:.2f}-{r['flipped_pct'][1]:.2f} %, {r['median_angle_deg']:.1f} deg, "
              f"{r['seconds']:.2f} s; scanner {r['scanner_flipped_pct'][0]:.2f}-{r['scanner_flipped_pct'][1]:.2f} %, "
              f"{r['scanner_median_angle_deg']:.1f} deg")
    return out


if __name__ == "__main__":
    main()
