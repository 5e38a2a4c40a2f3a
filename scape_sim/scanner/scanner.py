"""The virtual scanner: ``scan_mesh(V, F, rig) -> (Scan, ScanTruth)``.

All rays of all enabled heads go to the backend in one ``cast`` call and all shadow
(witness) rays in one ``occluded`` call; everything else is vectorised numpy over the
hit samples and the per-head range grids, one function per step in
:mod:`scape_sim.scanner.hits` -- or, with the Mitsuba backend on a JIT variant
(``per_hit="auto"`` / ``"drjit"``), the same steps as Dr.Jit kernels on that variant,
from the ray generation to the confidence (:mod:`scape_sim.scanner.drjit_hits`), the numpy
steps staying the reference. The order of the effects:

1. laser/camera rays -> first hit within the head's [near, far] range;
2. triangulation shadowing: valid where >= 1 witness (camera of a stripe head, the
   projector of a depth camera) sees the lit point;
3. dropout with probability rising with the incidence angle;
4. range noise (laser: along the ray; Kinect: axial in depth, lateral in the image plane);
5. mixed pixels at depth discontinuities of each head's range grid;
6. outliers: rare returns anywhere in [near, far] along the ray;
7. quantization (range step, or Kinect disparity);
8. returns outside the scan volume are voided;
9. normals estimated from each head's range grid; confidence.

Random draws are a counter-based hash of (seed, head, grid cell, effect)
(:func:`scape_sim.scanner.noise.cell_uniforms`): the same seed gives the same scan, and a
sample's noise does not depend on which other rays hit (so a grazing ray that one backend
hits and another misses changes that sample only).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from scape_core.errors import InputError
from scape_core.io.scan import Scan
import scape_sim.scanner.noise as noise_mod
from scape_sim.scanner.backends import Backend, make_backend
from scape_sim.scanner.hits import (HeadTable, Hits, confidence, dropout, exact_hits, face_table, grid_normals,
                                    measured_points, mixed_pixels, outliers, quantize, range_noise, shadowing)
from scape_sim.scanner.rig import CameraHead, Occluder, Rig, StripeHead
from scape_sim.scanner.truth import FLAG_OCCLUDER, FLAG_OUTLIER, ScanTruth, surface_coverage

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class HeadRays:
    """The rays of one head: ``origins``/``dirs`` (R*C, 3), grid ``shape`` (R, C),
    ``witness_offsets`` (k, 3) added to each ray origin to get its k witnesses, and the
    optical axis (camera heads; None for stripe heads)."""

    origins: np.ndarray
    dirs: np.ndarray
    shape: tuple[int, int]
    witness_offsets: np.ndarray
    near: float
    far: float
    axis: np.ndarray | None = None
    right: np.ndarray | None = None
    down: np.ndarray | None = None
    fx: float = 0.0
    row_z: np.ndarray | None = None        # stripe heads: (R,) laser height of each profile
    col_dirs: np.ndarray | None = None     # stripe heads: (C, 3) fan directions
    xy: tuple[float, float] | None = None  # stripe heads: laser (x, y)


def _slab(o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """(k,) bool: rays o + t d, t in [t0, t1], meet the box [lo, hi] (o, d (k, m))."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        a = (lo - o) * inv
        b = (hi - o) * inv
    tmin = np.nanmax(np.minimum(a, b), axis=1, initial=-np.inf)
    tmax = np.nanmin(np.maximum(a, b), axis=1, initial=np.inf)
    # a zero direction component: inside the slab or never
    inside = np.all((d != 0) | ((o >= lo) & (o <= hi)), axis=1)
    return inside & (np.maximum(tmin, t0) <= np.minimum(tmax, t1))


def candidate_cells(hr: "HeadRays", lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, ...]:
    """The cells of a head whose rays can meet the scene's bounding box [lo, hi] (exact
    culling: a ray that misses the box misses the scene): ``(rows, cols)`` (the selected
    profiles and fan columns) of a stripe head, whose candidates are every row x column in
    row-major order, or ``(cells,)`` flat grid indices of a camera head."""
    pad = 1e-6
    lo = np.asarray(lo) - pad
    hi = np.asarray(hi) + pad
    if hr.row_z is not None:
        rows = np.flatnonzero((hr.row_z >= lo[2]) & (hr.row_z <= hi[2]))
        o2 = np.broadcast_to(np.asarray(hr.xy, float), (len(hr.col_dirs), 2))
        cols = np.flatnonzero(_slab(o2, hr.col_dirs[:, :2], lo[:2], hi[:2], hr.near, hr.far))
        return rows, cols
    return (np.flatnonzero(_slab(hr.origins, hr.dirs, lo, hi, hr.near, hr.far)),)


def candidate_rays(hr: "HeadRays", lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rays of a head that can meet the scene's bounding box [lo, hi]
    (:func:`candidate_cells`). Returns local flat indices (k,) into the head's grid and the
    packed rays (k, 6) float32 ``[origin, unit direction]``."""
    cand = candidate_cells(hr, lo, hi)
    if hr.row_z is not None:
        rows, cols = cand
        C = len(hr.col_dirs)
        local = (rows[:, None] * C + cols[None, :]).reshape(-1)
        rays = np.empty((len(rows), len(cols), 6), np.float32)
        rays[..., 0] = hr.xy[0]
        rays[..., 1] = hr.xy[1]
        rays[..., 2] = hr.row_z[rows][:, None]
        rays[..., 3:] = hr.col_dirs[cols][None]
        return local, rays.reshape(-1, 6)
    (ok,) = cand
    rays = np.empty((len(ok), 6), np.float32)
    rays[:, :3] = hr.origins[ok]
    rays[:, 3:] = hr.dirs[ok]
    return ok, rays


def rays_at(hr: "HeadRays", local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float64 origins and unit directions (k, 3) of a head's rays at flat grid indices ``local``."""
    if hr.row_z is not None:
        r, c = np.divmod(local, len(hr.col_dirs))
        o = np.empty((len(local), 3))
        o[:, 0] = hr.xy[0]
        o[:, 1] = hr.xy[1]
        o[:, 2] = hr.row_z[r]
        return o, hr.col_dirs[c]
    return hr.origins[local], hr.dirs[local]


def stripe_rays(head: StripeHead, rig: Rig) -> HeadRays:
    """Rays of a laser-stripe head: row r at height ``z_top - r z_step``, col c across the fan."""
    sw = rig.sweep
    R, C = sw.n_profiles, head.samples
    px, py = head.position
    u = np.array([head.look_at[0] - px, head.look_at[1] - py, 0.0])
    D = np.linalg.norm(u)
    u /= D
    lat = np.array([u[1], -u[0], 0.0])  # horizontal, perpendicular to the view
    s = ((np.arange(C) + 0.5) / C - 0.5) * head.stripe_width
    d = u[None, :] * D + s[:, None] * lat[None, :]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    z = sw.z_top - np.arange(R) * sw.z_step
    b = head.baseline
    # the full (R*C, 3) ray arrays are never built: candidate_rays() makes the ones that can hit
    return HeadRays(np.zeros((0, 3)), np.zeros((0, 3)), (R, C),
                    np.array([[0.0, 0.0, b], [0.0, 0.0, -b]]), head.near, head.far,
                    row_z=z, col_dirs=d, xy=(float(px), float(py)))


def camera_frame(head: CameraHead) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(right, down, forward) unit vectors of a camera head in the world."""
    f = np.asarray(head.look_at, float) - np.asarray(head.position, float)
    f /= np.linalg.norm(f)
    r = np.cross(f, np.asarray(head.up, float))
    if np.linalg.norm(r) < 1e-9:
        raise InputError(f"head {head.name}: up is parallel to the viewing direction")
    r /= np.linalg.norm(r)
    dn = np.cross(f, r)
    return r, dn, f


def camera_rays(head: CameraHead) -> HeadRays:
    """Rays of a pinhole depth camera, row-major over (height, width) pixels."""
    r, dn, f = camera_frame(head)
    v, u = np.mgrid[0:head.height, 0:head.width]
    x = (u + 0.5 - head.cx) / head.fx
    y = (v + 0.5 - head.cy) / head.fy
    d = x[..., None] * r + y[..., None] * dn + f
    d = (d / np.linalg.norm(d, axis=-1, keepdims=True)).reshape(-1, 3)
    o = np.broadcast_to(np.asarray(head.position, float), d.shape)
    po = np.asarray(head.projector_offset, float)
    proj = po[0] * r + po[1] * dn + po[2] * f
    return HeadRays(np.ascontiguousarray(o), d, (head.height, head.width), proj[None, :], head.near, head.far,
                    axis=f, right=r, down=dn, fx=head.fx)


def head_rays(head, rig: Rig) -> HeadRays:
    return stripe_rays(head, rig) if isinstance(head, StripeHead) else camera_rays(head)


def occluder_mesh(occ: Occluder) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh (V, F) of an occluder (box, or vertical cylinder / pole)."""
    import trimesh

    if occ.kind == "box":
        m = trimesh.creation.box(extents=occ.size)
    else:
        m = trimesh.creation.cylinder(radius=occ.radius, height=occ.height, sections=32)
    return np.asarray(m.vertices) + np.asarray(occ.center), np.asarray(m.faces)


def build_scene(V: np.ndarray, F: np.ndarray, occluders) -> tuple[np.ndarray, np.ndarray]:
    """The subject (first ``len(F)`` faces) plus the occluders' triangles."""
    Vs, Fs, off = [V], [F], len(V)
    for occ in occluders:
        ov, of = occluder_mesh(occ)
        Vs.append(ov)
        Fs.append(of + off)
        off += len(ov)
    return np.concatenate(Vs), np.concatenate(Fs)


def _check_mesh(V, F) -> tuple[np.ndarray, np.ndarray]:
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or len(V) == 0:
        raise InputError(f"mesh: vertices must be a non-empty (n, 3) array, got shape {V.shape}")
    if not np.isfinite(V).all():
        raise InputError(f"mesh: {int((~np.isfinite(V).all(axis=1)).sum())} vertices have NaN or infinite coordinates")
    if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise InputError(f"mesh: no triangle faces (faces shape {F.shape})")
    if F.min() < 0 or F.max() >= len(V):
        raise InputError(f"mesh: face indices out of range [0, {len(V)})")
    return V, F



def head_table(rays: list[HeadRays]) -> HeadTable:
    """The per-head constants of the heads' rays (one :class:`HeadRays` per enabled head)."""
    n_wit = np.array([len(r.witness_offsets) for r in rays])
    kmax = int(n_wit.max())
    offsets = np.array([[r.witness_offsets[min(k, len(r.witness_offsets) - 1)] for r in rays]
                        for k in range(kmax)])
    return HeadTable(near=np.array([r.near for r in rays]), far=np.array([r.far for r in rays]),
                     shapes=tuple(r.shape for r in rays), n_wit=n_wit, witness_offsets=offsets,
                     is_cam=np.array([r.axis is not None for r in rays]),
                     axis=np.array([r.axis if r.axis is not None else np.zeros(3) for r in rays]),
                     right=np.array([r.right if r.right is not None else np.zeros(3) for r in rays]),
                     down=np.array([r.down if r.down is not None else np.zeros(3) for r in rays]),
                     fx=np.array([r.fx if r.axis is not None else 1.0 for r in rays]))


@dataclass(frozen=True, eq=False)
class PrimaryCast:
    """The primary rays that hit: ``head``, ``cell`` (k,) int64 head index and flat grid
    index, ``face`` (k,) the scene face the backend found, ``origin``, ``direction`` (k, 3)
    float64 ray origin (m) and unit direction; ``n_primary`` rays in all grids,
    ``n_cast`` rays cast (after culling) and ``seconds`` spent in the cast."""

    head: np.ndarray
    cell: np.ndarray
    face: np.ndarray
    origin: np.ndarray
    direction: np.ndarray
    n_primary: int
    n_cast: int
    seconds: float


def cast_primary(backend: Backend, rays: list[HeadRays], lo: np.ndarray, hi: np.ndarray) -> PrimaryCast:
    """Cast the rays of every head that can meet the scene's bounding box [lo, hi] (3,)
    (m) in one ``first_faces`` call; returns the rays that hit and the face each hit."""
    cands = [candidate_rays(r, lo, hi) for r in rays]
    sizes = np.array([len(c[0]) for c in cands])
    packed = np.concatenate([c[1] for c in cands]) if len(cands) > 1 else cands[0][1]
    t0 = time.perf_counter()
    face_all = backend.first_faces(packed)
    seconds = time.perf_counter() - t0
    n_primary = int(sum(r.shape[0] * r.shape[1] for r in rays))
    n_cast = len(packed)
    del packed
    starts = np.concatenate([[0], np.cumsum(sizes)])
    hit_pos = np.flatnonzero(face_all >= 0)
    hh = (np.searchsorted(starts, hit_pos, side="right") - 1).astype(np.int64)
    local = np.concatenate([c[0] for c in cands])[hit_pos]
    O_h = np.empty((len(hit_pos), 3))
    dh = np.empty((len(hit_pos), 3))
    for h, r in enumerate(rays):
        m = hh == h
        O_h[m], dh[m] = rays_at(r, local[m])
    return PrimaryCast(head=hh, cell=local, face=face_all[hit_pos], origin=O_h, direction=dh,
                       n_primary=n_primary, n_cast=n_cast, seconds=seconds)


def build_scan(hits: Hits, heads: HeadTable, kept: np.ndarray, normals: np.ndarray, conf: np.ndarray,
               grids: tuple[np.ndarray, ...], rig: Rig, settings: dict, transform: np.ndarray | None) -> Scan:
    """The :class:`Scan` of the kept samples ``kept`` (p,): measured points, estimated
    normals (p, 3), head ids, confidence (p,), (row, col) grid indices and the range grids."""
    hh = hits.head[kept]
    rr, cc = np.divmod(hits.cell[kept], np.array([s[1] for s in heads.shapes])[hh])
    return scan_from_arrays(hits.measured[kept], normals, hh.astype(np.uint8), conf.astype(np.float32),
                            np.column_stack([rr, cc]).astype(np.int32), grids, rig, settings, transform)


def scan_from_arrays(points: np.ndarray, normals: np.ndarray, head_id: np.ndarray, conf: np.ndarray,
                     grid_index: np.ndarray, grids: tuple[np.ndarray, ...], rig: Rig, settings: dict,
                     transform: np.ndarray | None) -> Scan:
    """The :class:`Scan` of p kept samples: points, normals (p, 3) float64, head_id (p,) uint8,
    conf (p,) float32, grid_index (p, 2) int32 and one range grid per head."""
    return Scan(points=points, normals=normals, head_id=head_id, confidence=conf, grid_index=grid_index,
                range_grids=grids, head_names=tuple(h.name for h in rig.enabled_heads), rig_name=rig.name,
                settings=settings, transform=np.eye(4) if transform is None else np.asarray(transform, float))


def build_truth(hits: Hits, kept: np.ndarray, V: np.ndarray, F: np.ndarray, compute_coverage: bool,
                coverage_radius: float, coverage_samples: int) -> ScanTruth:
    """The :class:`ScanTruth` of the kept samples ``kept`` (p,): subject face (-1 and
    ``FLAG_OCCLUDER`` on an occluder, whose faces follow the ``len(F)`` subject faces),
    barycentric coordinates (p, 3), true points (m), incidence (deg) and flags. With
    ``compute_coverage`` the GT surface coverage of (V, F) within ``coverage_radius`` (m)
    of the true points that are neither outliers nor on an occluder (``coverage_samples``
    surface samples); else coverage and radius are NaN."""
    f_kept = hits.face[kept]
    on_occ = f_kept >= len(F)
    flags = hits.flags[kept]
    flags[on_occ] |= FLAG_OCCLUDER
    tab = hits.face_rows
    P = hits.point[kept]
    rel = P - tab[kept, 0:3]
    bu = np.einsum("ij,ij->i", rel, tab[kept, 3:6])
    bv = np.einsum("ij,ij->i", rel, tab[kept, 6:9])
    bary = np.column_stack([1.0 - bu - bv, bu, bv])
    return truth_from_arrays(np.where(on_occ, -1, f_kept).astype(np.int64), bary, P,
                             hits.theta_deg[kept].astype(np.float32), flags, V, F, compute_coverage,
                             coverage_radius, coverage_samples)


def truth_from_arrays(face_id: np.ndarray, bary: np.ndarray, P: np.ndarray, incidence_deg: np.ndarray,
                      flags: np.ndarray, V: np.ndarray, F: np.ndarray, compute_coverage: bool,
                      coverage_radius: float, coverage_samples: int) -> ScanTruth:
    """The :class:`ScanTruth` of p kept samples: subject face (p,) int64 (-1 on an occluder),
    barycentrics and true points (p, 3), incidence (p,) float32 and flags (p,) uint8
    (``FLAG_OCCLUDER`` set); the coverage as in :func:`build_truth`."""
    cov, cov_r, face_cov = float("nan"), float("nan"), np.zeros(0, np.float32)
    if compute_coverage:
        cov_r = coverage_radius
        good = (face_id >= 0) & ((flags & FLAG_OUTLIER) == 0)
        cov, face_cov = surface_coverage(V, F, P[good], cov_r, n_samples=coverage_samples)
    return ScanTruth(face_id=face_id, bary=bary, gt_points=P, incidence_deg=incidence_deg, flags=flags,
                     coverage=cov, coverage_radius=float(cov_r), face_coverage=face_cov)


PER_HIT = ("auto", "drjit", "numpy")
"""Where the per-hit work runs (``scan_mesh(per_hit=...)``): ``drjit`` kernels on the Mitsuba
variant of the cast (:mod:`scape_sim.scanner.drjit_hits`), the ``numpy`` reference
(:mod:`scape_sim.scanner.hits`), or ``auto``: drjit when the backend is Mitsuba with a JIT
variant (``llvm_ad_rgb``, ``cuda_ad_rgb``), else numpy."""


def check_per_hit(per_hit: str | None) -> str:
    """The ``per_hit`` option checked (None -> ``auto``); InputError naming it and the allowed values."""
    v = "auto" if per_hit is None else per_hit
    if not isinstance(v, str) or v not in PER_HIT:
        raise InputError(f"per_hit {per_hit!r} is not one the scanner supports (allowed: {', '.join(PER_HIT)})")
    return v


def resolve_per_hit(per_hit: str, be: Backend) -> str:
    """``drjit`` or ``numpy`` for a checked ``per_hit`` and the backend that casts: ``drjit``
    needs the Mitsuba backend on a JIT variant (InputError otherwise)."""
    jit = be.name == "mitsuba" and hasattr(be, "_scene") and not getattr(be, "_scalar", True)
    if per_hit == "auto":
        return "drjit" if jit else "numpy"
    if per_hit == "drjit" and not jit:
        what = f"mitsuba {getattr(be, 'variant', '')}" if be.name == "mitsuba" else be.name
        raise InputError(f"per_hit 'drjit' needs the mitsuba backend on a JIT variant (llvm_ad_rgb or "
                         f"cuda_ad_rgb); this scan casts with {what} (use per_hit 'numpy' or 'auto')")
    return per_hit


def scan_mesh(V: np.ndarray, F: np.ndarray, rig: Rig, seed: int = 0, backend: str | Backend | None = None,
              occluders: tuple[Occluder, ...] | list[Occluder] = (), transform: np.ndarray | None = None,
              compute_coverage: bool = True, coverage_radius: float | None = None,
              coverage_samples: int = 200_000, variant: str | None = None,
              per_hit: str = "auto") -> tuple[Scan, ScanTruth]:
    """Scan the mesh (V, F) (world frame, metres) with ``rig``.

    V (n, 3) float, F (m, 3) int; ``seed`` for every random draw; ``backend`` a name
    (``mitsuba``/``open3d``/``embreex``), a built :class:`Backend` over
    :func:`build_scene` of this mesh and occluders, or None for the fastest available;
    ``occluders`` are added to the rig's own; ``transform`` (4, 4) is recorded in the
    scan (the placement that was applied to the input). With ``compute_coverage`` the
    truth carries the GT surface coverage (radius default: 2x the rig's nominal spacing).
    ``variant`` is Mitsuba's (``auto``/None, ``llvm_ad_rgb``, ``cuda_ad_rgb``, ``scalar_rgb``;
    see :func:`scape_sim.scanner.variants.mitsuba_variant`); ``settings["backend_variant"]``
    records the one that ran. ``per_hit`` (:data:`PER_HIT`): where the per-hit work runs,
    ``auto`` (Dr.Jit kernels with a JIT Mitsuba variant, else numpy), ``drjit`` or ``numpy``;
    ``settings["per_hit"]`` records the one that ran.
    Returns the :class:`Scan` and its :class:`ScanTruth` (same sample order).
    """
    t_start = time.perf_counter()
    V, F = _check_mesh(V, F)
    per_hit = check_per_hit(per_hit)
    heads = rig.enabled_heads
    if not heads:
        raise InputError(f"rig {rig.name}: every head is switched off")
    occ_all = tuple(rig.occluders) + tuple(occluders)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    SV, SF = build_scene(V, F, occ_all)
    be = backend if isinstance(backend, Backend) else make_backend(backend, SV, SF, variant=variant)
    timings["build_scene"] = time.perf_counter() - t0
    path = resolve_per_hit(per_hit, be)
    key = noise_mod.sample_key(seed)
    ph, nz = rig.physics, rig.noise

    rays = [head_rays(h, rig) for h in heads]
    table = head_table(rays)
    cov_r = coverage_radius if coverage_radius is not None else 2.0 * rig.nominal_spacing
    settings = {
        "rig": rig.to_dict(),
        "seed": int(seed),
        "backend": be.name,
        "backend_variant": getattr(be, "variant", None),
        "per_hit": path,
    }
    if path == "drjit":
        from scape_sim.scanner.drjit_hits import scan_hits_drjit

        lo, hi = SV.min(axis=0), SV.max(axis=0)
        cands = [candidate_cells(r, lo, hi) for r in rays]
        res = scan_hits_drjit(be, rays, table, cands, SV, SF, len(F), key, rig)
        timings.update(res.timings)
        timings["total_scan"] = time.perf_counter() - t_start
        settings.update({"n_primary_rays": res.n_primary, "n_cast_rays": res.n_cast, "n_shadow_rays": res.n_shadow,
                         "n_points": int(len(res.head)), "occluders": [o.__dict__ for o in occ_all],
                         "timings_s": timings})
        scan = scan_from_arrays(res.measured, res.normals, res.head, res.confidence, res.grid_index, res.grids,
                                rig, settings, transform)
        truth = truth_from_arrays(res.face, res.bary, res.gt_points, res.incidence_deg, res.flags, V, F,
                                  compute_coverage, cov_r, coverage_samples)
        log.info("scanned %s with %s (drjit per-hit): %d points, %.3f s%s", rig.name, be.name, scan.n_points,
                 timings["total_scan"], f", coverage {truth.coverage:.3f}" if compute_coverage else "")
        return scan, truth

    cast = cast_primary(be, rays, SV.min(axis=0), SV.max(axis=0))
    timings["cast_primary"] = cast.seconds
    face_rows = np.take(face_table(SV, SF), cast.face, axis=0)
    hits = exact_hits(face_rows, cast.head, cast.cell, cast.face, cast.origin, cast.direction, table)
    t0 = time.perf_counter()
    hits, n_shadow = shadowing(be, hits, table, ph)
    timings["cast_shadow"] = time.perf_counter() - t0
    hits = dropout(hits, key, ph)
    hits = range_noise(hits, table, key, nz)
    hits = mixed_pixels(hits, table, key, ph)
    hits = outliers(hits, table, key, ph)
    hits = quantize(hits, table, nz)
    hits = measured_points(hits, rig.volume, ph)
    t0 = time.perf_counter()
    kept, normals, ok_n, grids = grid_normals(hits, table, max(ph.mixed_pixel_jump, 5 * rig.nominal_spacing))
    timings["normals"] = time.perf_counter() - t0
    conf, hits = confidence(hits, table, kept, normals, ok_n)

    timings["total_scan"] = time.perf_counter() - t_start
    settings.update({
        "n_primary_rays": int(cast.n_primary),
        "n_cast_rays": int(cast.n_cast),
        "n_shadow_rays": n_shadow,
        "n_points": int(len(kept)),
        "occluders": [o.__dict__ for o in occ_all],
        "timings_s": timings,
    })
    scan = build_scan(hits, table, kept, normals, conf, grids, rig, settings, transform)
    truth = build_truth(hits, kept, V, F, compute_coverage, cov_r, coverage_samples)
    log.info("scanned %s with %s: %d points, %.3f s%s", rig.name, be.name, len(kept), timings["total_scan"],
             f", coverage {truth.coverage:.3f}" if compute_coverage else "")
    return scan, truth
