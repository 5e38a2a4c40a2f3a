"""Benchmark of the virtual scanner: backends' rays/s and the WBX scan time vs the bare cast.

Run ``python -m benchmarks.bench_scanner [--mesh PATH] [--repeats N]``. The mesh defaults
to ``scape_sim.subjects.template_body()``, made in every run (nothing is cached).
Prints, per backend: BVH build time; rays/s of the accelerated first-hit cast of the WBX's
culled laser rays (packed float32, as the scanner casts them), of the public ``cast()``
(float64 in and out, refinement included) and of the shadow (occlusion) rays; the bare
cast time (first-hit primary + occlusion shadow batches of one WBX scan) next to the
scanner's total time for the same full four-head WBX scan (noise and physics on, no
coverage computation); the overhead ratio (total - bare) / bare. Then the coverage of the
scan, the agreement of the backends, and the noise check (measured / rig sigma).
Timings are the best of ``--repeats`` interleaved runs on this machine; compare ratios, not seconds.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace

import numpy as np


def _load_mesh(path: str | None):
    from scape_core.io.mesh import load_mesh

    if path:
        return load_mesh(path), path
    from scape_sim.subjects import template_body

    return template_body(), "scape_sim.subjects.template_body()"


def _wbx_batches(V, F, rig, be):
    """The packed primary and shadow ray batches (k, 6) float32 of one WBX scan, made as
    the scanner makes them (bounding-box culled laser rays; two cameras per hit)."""
    from scape_sim.scanner.physics import SHADOW_EPS
    from scape_sim.scanner.scanner import candidate_rays, head_rays, rays_at

    rays = [head_rays(h, rig) for h in rig.enabled_heads]
    lo, hi = be.V.min(axis=0), be.V.max(axis=0)
    c = [candidate_rays(r, lo, hi) for r in rays]
    prim = np.concatenate([x[1] for x in c])
    shadow = []
    for r, (local, packed) in zip(rays, c):
        f = be.first_faces(packed)
        hit = np.flatnonzero(f >= 0)
        o, d = rays_at(r, local[hit])
        t, _ = refine_hits_(be, o, d, f[hit])
        P = o + t[:, None] * d
        for off in r.witness_offsets:
            seg = o + off - P
            step = SHADOW_EPS * seg / np.linalg.norm(seg, axis=1, keepdims=True)
            s = np.empty((len(P), 6), np.float32)
            s[:, :3] = P + step
            s[:, 3:] = seg - step
            shadow.append(s)
    return prim, np.concatenate(shadow)


def refine_hits_(be, o, d, f):
    from scape_sim.scanner.backends import refine_hits

    return refine_hits(be.V, be.F, o, d, f)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", default=None)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)

    from scape_sim.scanner import available_backends, build_scene, load_rig, make_backend, scan_mesh
    from scape_sim.scanner import noise as noise_mod

    (V, F), src = _load_mesh(args.mesh)
    rig = load_rig("cyberware_wbx")
    n_grid = sum(rig.sweep.n_profiles * h.samples for h in rig.enabled_heads)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"mesh: {src} ({len(V)} vertices, {len(F)} triangles); rig {rig.name}: {len(rig.enabled_heads)} heads, "
          f"{n_grid} grid rays; cores: {os.cpu_count()} (load average {load:.1f}); best of {args.repeats}")
    SV, SF = build_scene(V, F, ())
    rows = []
    built = {}
    for name in available_backends():
        t0 = time.perf_counter()
        be = make_backend(name, SV, SF)
        t_build = time.perf_counter() - t0
        prim, shadow = _wbx_batches(V, F, rig, be)
        be.first_faces(prim[:1000])  # warm-up (JIT kernels)
        be.occluded_rays(shadow[:1000])
        scan_mesh(V, F, rig, seed=0, backend=be, compute_coverage=False)
        built[name] = (be, t_build, prim, shadow)
    # interleave the backends in every repeat and keep each one's best time: the machine
    # may be shared, and the minimum is the least disturbed measurement
    best: dict[tuple[str, str], float] = {}

    def timed(key, fn):
        t0 = time.perf_counter()
        fn()
        dt = time.perf_counter() - t0
        best[key] = min(best.get(key, np.inf), dt)

    for _ in range(args.repeats):
        for name, (be, _, prim, shadow) in built.items():
            O = prim[:, :3].astype(np.float64)
            D = prim[:, 3:].astype(np.float64)
            timed((name, "prim"), lambda: be.first_faces(prim))
            timed((name, "shadow"), lambda: be.occluded_rays(shadow))
            timed((name, "cast"), lambda: be.cast(O, D, unit=True))
            timed((name, "scan"), lambda: scan_mesh(V, F, rig, seed=0, backend=be, compute_coverage=False))
    for name, (be, t_build, prim, shadow) in built.items():
        t_prim, t_shad, t_cast, t_scan = (best[(name, k)] for k in ("prim", "shadow", "cast", "scan"))
        bare = t_prim + t_shad
        rows.append((name, getattr(be, "variant", "") or "", t_build, len(prim) / t_prim / 1e6, len(prim) / t_cast / 1e6,
                     len(shadow) / t_shad / 1e6, bare, t_scan, (t_scan - bare) / bare, len(prim), len(shadow)))
    hdr = ("backend", "variant", "build s", "first-hit Mray/s", "cast()+f64 Mray/s", "shadow Mray/s", "bare cast s",
           "WBX scan s", "overhead")
    print()
    print(" | ".join(f"{h:>17}" for h in hdr))
    print("-" * (20 * len(hdr)))
    for r in rows:
        print(" | ".join([f"{r[0]:>17}", f"{r[1]:>17}", f"{r[2]:17.3f}", f"{r[3]:17.1f}", f"{r[4]:17.1f}",
                          f"{r[5]:17.1f}", f"{r[6]:17.3f}", f"{r[7]:17.3f}", f"{r[8]:16.0%} "]))
    print(f"(primary batch {rows[0][9]} rays after bounding-box culling of {n_grid}; shadow batch {rows[0][10]} rays; "
          "overhead = (scan - bare) / bare)")
    fastest = min(rows, key=lambda r: r[7])[0]
    print(f"fastest full scan: {fastest}; default here: {available_backends()[0]}")

    # backend agreement (noise off)
    nf = rig.noise_free()
    ref = None
    for name in available_backends():
        s, _ = scan_mesh(V, F, nf, seed=0, backend=name, compute_coverage=False)
        if ref is None:
            ref, ref_name = s, name
            continue
        nd = sum(int((np.isfinite(a) != np.isfinite(b)).sum()) for a, b in zip(ref.range_grids, s.range_grids))
        dm = max(float(np.nanmax(np.abs(a.astype(float) - b))) for a, b in zip(ref.range_grids, s.range_grids))
        print(f"noise-free {name} vs {ref_name}: {nd} of {ref.n_points} samples differ in void/hit, "
              f"max range difference {dm:.2e} m")

    # coverage of the default-settings scan
    t0 = time.perf_counter()
    scan, truth = scan_mesh(V, F, rig, seed=0)
    print(f"WBX scan (default backend {scan.settings['backend']}): {scan.n_points} points, GT surface coverage "
          f"{truth.coverage:.4f} (radius {truth.coverage_radius * 1000:.2f} mm; with coverage: {time.perf_counter() - t0:.2f} s)")

    # noise statistics: a plate 1 m in front of one head, only range noise on
    import trimesh

    plate = trimesh.creation.box(extents=[1.3, 0.01, 0.5]).apply_translation([0, -0.1, 1.0])
    fb = load_rig("front_back").with_heads(["front"])
    base = fb.noise_free(keep_shadowing=False)
    q = replace(base, noise=replace(base.noise, range_noise=True), volume=replace(base.volume, radius=1.0))
    s, t = scan_mesh(plate.vertices, plate.faces, q, seed=3, compute_coverage=False)
    zl = q.sweep.z_top - s.grid_index[:, 0] * q.sweep.z_step
    o = np.column_stack([np.zeros(s.n_points), np.full(s.n_points, -1.1), zl])
    rt = np.linalg.norm(t.gt_points - o, axis=1)
    rm = np.linalg.norm(s.points - o, axis=1)
    sig = noise_mod.laser_sigma(rt, np.cos(np.radians(t.incidence_deg.astype(float))), q.noise)
    print(f"laser noise check: {s.n_points} samples, std(measured - true) / rig sigma = {np.std((rm - rt) / sig):.4f}, "
          f"rig sigma {np.mean(sig) * 1000:.3f} mm")


if __name__ == "__main__":
    main()
