"""Benchmark of the virtual scanner: backends' rays/s and the WBX scan time vs the bare cast.

Run ``python -m benchmarks.bench_scanner [--mesh PATH] [--repeats N] [--cold-jit]``. The mesh
defaults to ``scape_sim.subjects.template_body()``, made in every run (nothing is cached).
Prints, per backend and per-hit path (Mitsuba: the Dr.Jit kernels and the numpy reference;
open3d / embreex: numpy): BVH build time; rays/s of the accelerated first-hit cast of the WBX's
culled laser rays (packed float32, as the scanner casts them), of the public ``cast()``
(float64 in and out, refinement included) and of the shadow (occlusion) rays; the bare
cast time (first-hit primary + occlusion shadow batches of one WBX scan) next to the
scanner's total time for the same full four-head WBX scan (noise and physics on, no
coverage computation); the overhead ratio (total - bare) / bare. The first Dr.Jit-path scan
of the process is reported apart (kernels compiled, or loaded from Dr.Jit's disk cache
``~/.drjit``; ``--cold-jit`` also times one in a fresh process with an empty cache). Then a
scaling table (the WBX at 1/4, 1/2, 1 and 2x its grid rays: scan time of both paths vs the
bare cast), the agreement of the backends and of the two per-hit paths, the coverage of the
scan and the noise check (measured / rig sigma), both per-hit paths.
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


def _scaled_rig(rig, factor: float):
    """The WBX with ``factor`` x its grid rays (1/4: every other profile and half the samples per
    stripe; 1/2: every other profile; 2: profiles twice as dense), same scan volume."""
    sw = rig.sweep
    if factor == 0.25:
        sw2, heads = replace(sw, z_step=2 * sw.z_step), tuple(replace(h, samples=h.samples // 2) for h in rig.heads)
    elif factor == 0.5:
        sw2, heads = replace(sw, z_step=2 * sw.z_step), rig.heads
    elif factor == 2.0:
        sw2, heads = replace(sw, z_step=sw.z_step / 2), rig.heads
    else:
        sw2, heads = sw, rig.heads
    return replace(rig, sweep=sw2, heads=heads)


_COLD_SCRIPT = r"""
import time, sys
t0 = time.perf_counter()
from scape_sim.scanner import load_rig, make_backend, build_scene, scan_mesh
from benchmarks.bench_scanner import _load_mesh
(V, F), _ = _load_mesh(sys.argv[1] if len(sys.argv) > 1 else None)
be = make_backend("mitsuba", *build_scene(V, F, ()))
be.first_faces(__import__("numpy").zeros((1, 6), "float32") + [0, 0, 5, 0, 0, -1])
t1 = time.perf_counter()
scan_mesh(V, F, load_rig("cyberware_wbx"), seed=0, backend=be, compute_coverage=False, per_hit="drjit")
t2 = time.perf_counter()
scan_mesh(V, F, load_rig("cyberware_wbx"), seed=0, backend=be, compute_coverage=False, per_hit="drjit")
print(f"{t2 - t1:.3f} {time.perf_counter() - t2:.3f}")
"""


def _cold_first_scan(mesh: str | None) -> str:
    """The first and second Dr.Jit-path WBX scan of a fresh process whose Dr.Jit kernel cache
    (``$HOME/.drjit``) is empty (HOME a new temporary folder; the Mitsuba probe reruns there)."""
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as home:
        env = dict(os.environ, HOME=home)
        env.pop("XDG_CACHE_HOME", None)
        res = subprocess.run([sys.executable, "-c", _COLD_SCRIPT] + ([mesh] if mesh else []), env=env,
                             capture_output=True, text=True, cwd=os.path.dirname(os.path.dirname(__file__)) or ".")
    if res.returncode != 0:
        return f"failed ({res.stderr.strip().splitlines()[-1:]})"
    first, second = res.stdout.split()[-2:]
    return f"{first} s (then {second} s)"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", default=None)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--cold-jit", action="store_true",
                    help="also time the first Dr.Jit-path scan in a fresh process with an empty kernel cache")
    args = ap.parse_args(argv)

    from scape_sim.scanner import available_backends, build_scene, load_rig, make_backend, scan_mesh
    from scape_sim.scanner import noise as noise_mod
    from scape_sim.scanner.scanner import resolve_per_hit

    (V, F), src = _load_mesh(args.mesh)
    rig = load_rig("cyberware_wbx")
    n_grid = sum(rig.sweep.n_profiles * h.samples for h in rig.enabled_heads)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"mesh: {src} ({len(V)} vertices, {len(F)} triangles); rig {rig.name}: {len(rig.enabled_heads)} heads, "
          f"{n_grid} grid rays; cores: {os.cpu_count()} (load average {load:.1f}); best of {args.repeats}")
    SV, SF = build_scene(V, F, ())
    rows = []
    built = {}
    first_scan = None
    for name in available_backends():
        t0 = time.perf_counter()
        be = make_backend(name, SV, SF)
        t_build = time.perf_counter() - t0
        prim, shadow = _wbx_batches(V, F, rig, be)
        be.first_faces(prim[:1000])  # warm-up (JIT kernels of the bare cast)
        be.occluded_rays(shadow[:1000])
        paths = ["drjit", "numpy"] if resolve_per_hit("auto", be) == "drjit" else ["numpy"]
        for path in paths:
            if path == "drjit" and first_scan is None:
                first_scan = _first_drjit_scan(V, F, rig, be)
            else:
                scan_mesh(V, F, rig, seed=0, backend=be, compute_coverage=False, per_hit=path)
        built[name] = (be, t_build, prim, shadow, paths)
    # interleave the backends in every repeat and keep each one's best time: the machine
    # may be shared, and the minimum is the least disturbed measurement
    best: dict[tuple[str, str], float] = {}

    def timed(key, fn):
        t0 = time.perf_counter()
        fn()
        dt = time.perf_counter() - t0
        best[key] = min(best.get(key, np.inf), dt)

    for _ in range(args.repeats):
        for name, (be, _, prim, shadow, paths) in built.items():
            O = prim[:, :3].astype(np.float64)
            D = prim[:, 3:].astype(np.float64)
            timed((name, "prim"), lambda: be.first_faces(prim))
            timed((name, "shadow"), lambda: be.occluded_rays(shadow))
            timed((name, "cast"), lambda: be.cast(O, D, unit=True))
            for path in paths:
                timed((name, "scan " + path),
                      lambda: scan_mesh(V, F, rig, seed=0, backend=be, compute_coverage=False, per_hit=path))
    for name, (be, t_build, prim, shadow, paths) in built.items():
        t_prim, t_shad, t_cast = (best[(name, k)] for k in ("prim", "shadow", "cast"))
        bare = t_prim + t_shad
        for path in paths:
            t_scan = best[(name, "scan " + path)]
            rows.append((name, getattr(be, "variant", "") or "", path, t_build, len(prim) / t_prim / 1e6,
                         len(prim) / t_cast / 1e6, len(shadow) / t_shad / 1e6, bare, t_scan, (t_scan - bare) / bare,
                         len(prim), len(shadow)))
    hdr = ("backend", "variant", "per-hit", "build s", "first-hit Mray/s", "cast()+f64 Mray/s", "shadow Mray/s",
           "bare cast s", "WBX scan s", "overhead")
    print()
    print(" | ".join(f"{h:>17}" for h in hdr))
    print("-" * (20 * len(hdr)))
    for r in rows:
        print(" | ".join([f"{r[0]:>17}", f"{r[1]:>17}", f"{r[2]:>17}", f"{r[3]:17.3f}", f"{r[4]:17.1f}",
                          f"{r[5]:17.1f}", f"{r[6]:17.1f}", f"{r[7]:17.3f}", f"{r[8]:17.3f}", f"{r[9]:16.0%} "]))
    print(f"(primary batch {rows[0][10]} rays after bounding-box culling of {n_grid}; shadow batch {rows[0][11]} rays; "
          "overhead = (scan - bare) / bare)")
    fastest = min(rows, key=lambda r: r[8])
    print(f"fastest full scan: {fastest[0]} with the {fastest[2]} per-hit path; "
          f"default here: {available_backends()[0]}")
    if first_scan is not None:
        print(f"first drjit-path scan in this process: {first_scan}")
    if args.cold_jit and first_scan is not None:
        print(f"first drjit-path scan in a fresh process, empty Dr.Jit kernel cache: {_cold_first_scan(args.mesh)}")

    # scaling: scan time vs grid rays, default backend
    name0 = available_backends()[0]
    be, _, _, _, paths = built[name0]
    print()
    print(f"scaling ({name0}; best of {args.repeats}): " + " | ".join(
        ["grid rays", "cast rays", "shadow rays", "bare cast s"] + [f"{p} scan s" for p in paths]
        + [f"{p} overhead" for p in paths]))
    for factor in (0.25, 0.5, 1.0, 2.0):
        rg = _scaled_rig(rig, factor)
        pr, sh = _wbx_batches(V, F, rg, be)
        for path in paths:
            scan_mesh(V, F, rg, seed=0, backend=be, compute_coverage=False, per_hit=path)
        tb: dict[str, float] = {}
        for _ in range(args.repeats):
            for key, fn in [("bare", lambda: (be.first_faces(pr), be.occluded_rays(sh)))] + [
                    (p, lambda p=p: scan_mesh(V, F, rg, seed=0, backend=be, compute_coverage=False, per_hit=p))
                    for p in paths]:
                t0 = time.perf_counter()
                fn()
                tb[key] = min(tb.get(key, np.inf), time.perf_counter() - t0)
        print(f"  x{factor:<5g} " + " | ".join([f"{rg.n_rays:>9d}", f"{len(pr):>9d}", f"{len(sh):>9d}",
                                               f"{tb['bare']:11.3f}"] + [f"{tb[p]:11.3f}" for p in paths]
                                              + [f"{(tb[p] - tb['bare']) / tb['bare']:10.0%}" for p in paths]))

    # backend agreement (noise off)
    nf = rig.noise_free()
    ref = None
    for name in available_backends():
        s, _ = scan_mesh(V, F, nf, seed=0, backend=name, compute_coverage=False)
        if ref is None:
            ref, ref_name = s, f"{name} ({s.settings['per_hit']} per-hit)"
            continue
        nd = sum(int((np.isfinite(a) != np.isfinite(b)).sum()) for a, b in zip(ref.range_grids, s.range_grids))
        dm = max(float(np.nanmax(np.abs(a.astype(float) - b))) for a, b in zip(ref.range_grids, s.range_grids))
        print(f"noise-free {name} ({s.settings['per_hit']} per-hit) vs {ref_name}: {nd} of {ref.n_points} samples "
              f"differ in void/hit, max range difference {dm:.2e} m")
    # the two per-hit paths on the same backend, noise on
    if len(paths) == 2:
        a, ta = scan_mesh(V, F, rig, seed=0, backend=be, compute_coverage=False, per_hit="drjit")
        b, tb_ = scan_mesh(V, F, rig, seed=0, backend=be, compute_coverage=False, per_hit="numpy")
        nd = sum(int((np.isfinite(x) != np.isfinite(y)).sum()) for x, y in zip(a.range_grids, b.range_grids))
        dm = max(float(np.nanmax(np.abs(x.astype(float) - y))) for x, y in zip(a.range_grids, b.range_grids))
        line = (f"seed 0, noise on, {name0}: drjit per-hit {a.n_points} points, numpy {b.n_points}; "
                f"{nd} samples differ in void/hit, max range difference {dm:.2e} m")
        if a.n_points == b.n_points and np.array_equal(a.grid_index, b.grid_index):
            ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a.normals, b.normals), -1, 1)))
            line += (f", max point difference {np.abs(a.points - b.points).max():.2e} m, max normal angle "
                     f"{ang.max():.2e} deg, flags differ on {int((ta.flags != tb_.flags).sum())}")
        print(line)

    # coverage of the default-settings scan, both per-hit paths
    for path in paths:
        t0 = time.perf_counter()
        scan, truth = scan_mesh(V, F, rig, seed=0, per_hit=path)
        print(f"WBX scan (default backend {scan.settings['backend']}, {path} per-hit): {scan.n_points} points, "
              f"GT surface coverage {truth.coverage:.4f} (radius {truth.coverage_radius * 1000:.2f} mm; "
              f"with coverage: {time.perf_counter() - t0:.2f} s)")

    # noise statistics: a plate 1 m in front of one head, only range noise on
    import trimesh

    plate = trimesh.creation.box(extents=[1.3, 0.01, 0.5]).apply_translation([0, -0.1, 1.0])
    fb = load_rig("front_back").with_heads(["front"])
    base = fb.noise_free(keep_shadowing=False)
    q = replace(base, noise=replace(base.noise, range_noise=True), volume=replace(base.volume, radius=1.0))
    for path in paths:
        s, t = scan_mesh(plate.vertices, plate.faces, q, seed=3, compute_coverage=False, per_hit=path)
        zl = q.sweep.z_top - s.grid_index[:, 0] * q.sweep.z_step
        o = np.column_stack([np.zeros(s.n_points), np.full(s.n_points, -1.1), zl])
        rt = np.linalg.norm(t.gt_points - o, axis=1)
        rm = np.linalg.norm(s.points - o, axis=1)
        sig = noise_mod.laser_sigma(rt, np.cos(np.radians(t.incidence_deg.astype(float))), q.noise)
        print(f"laser noise check ({path} per-hit): {s.n_points} samples, std(measured - true) / rig sigma = "
              f"{np.std((rm - rt) / sig):.4f}, rig sigma {np.mean(sig) * 1000:.3f} mm")


def _first_drjit_scan(V, F, rig, be) -> str:
    """Time the first Dr.Jit-path scan of this process and say where its kernels came from."""
    import drjit as dr

    from scape_sim.scanner import scan_mesh

    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history_clear()
    t0 = time.perf_counter()
    scan_mesh(V, F, rig, seed=0, backend=be, compute_coverage=False, per_hit="drjit")
    dt = time.perf_counter() - t0
    hist = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    dr.set_flag(dr.JitFlag.KernelHistory, False)
    compiled = [k for k in hist if not k.get("cache_hit") and not k.get("cache_disk")]
    disk = [k for k in hist if k.get("cache_disk")]
    ms = sum(k.get("backend_time", 0.0) + k.get("codegen_time", 0.0) for k in hist)
    return (f"{dt:.3f} s ({len(hist)} kernels: {len(compiled)} compiled, {len(disk)} from the disk cache, "
            f"{len(hist) - len(compiled) - len(disk)} in memory; {ms:.0f} ms codegen + compile/load)")


if __name__ == "__main__":
    main()
