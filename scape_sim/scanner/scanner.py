"""The virtual scanner: ``scan_mesh(V, F, rig) -> (Scan, ScanTruth)``.

All rays of all enabled heads go to the backend in one ``cast`` call and all shadow
(witness) rays in one ``occluded`` call; everything else is vectorised numpy over the
hit samples and the per-head range grids. The order of the effects:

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
from scape_core.io.scan import Scan, grid_normals_at
from scape_sim.scanner import noise as noise_mod
from scape_sim.scanner import physics as phys
from scape_sim.scanner.backends import Backend, make_backend
from scape_sim.scanner.rig import CameraHead, Occluder, Rig, StripeHead
from scape_sim.scanner.truth import (FLAG_MIXED, FLAG_OCCLUDER, FLAG_ONE_WITNESS, FLAG_OUTLIER, ScanTruth,
                                     surface_coverage)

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


def candidate_rays(hr: "HeadRays", lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rays of a head that can meet the scene's bounding box [lo, hi] (exact culling:
    a ray that misses the box misses the scene). Returns local flat indices (k,) into the
    head's grid and the packed rays (k, 6) float32 ``[origin, unit direction]``."""
    pad = 1e-6
    lo = np.asarray(lo) - pad
    hi = np.asarray(hi) + pad
    if hr.row_z is not None:
        rows = np.flatnonzero((hr.row_z >= lo[2]) & (hr.row_z <= hi[2]))
        o2 = np.broadcast_to(np.asarray(hr.xy, float), (len(hr.col_dirs), 2))
        cols = np.flatnonzero(_slab(o2, hr.col_dirs[:, :2], lo[:2], hi[:2], hr.near, hr.far))
        C = len(hr.col_dirs)
        local = (rows[:, None] * C + cols[None, :]).reshape(-1)
        rays = np.empty((len(rows), len(cols), 6), np.float32)
        rays[..., 0] = hr.xy[0]
        rays[..., 1] = hr.xy[1]
        rays[..., 2] = hr.row_z[rows][:, None]
        rays[..., 3:] = hr.col_dirs[cols][None]
        return local, rays.reshape(-1, 6)
    ok = np.flatnonzero(_slab(hr.origins, hr.dirs, lo, hi, hr.near, hr.far))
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


def face_table(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(m, 13) float64 per face: v0 (3), dual vectors A, B (3 + 3) with barycentric
    ``u = (p - v0) . A``, ``v = (p - v0) . B``, unit normal n (3) and plane offset ``n . v0``.
    Degenerate faces get zeros (never hit by a ray)."""
    v0, v1, v2 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    e1, e2 = v1 - v0, v2 - v0
    d00 = np.einsum("ij,ij->i", e1, e1)
    d01 = np.einsum("ij,ij->i", e1, e2)
    d11 = np.einsum("ij,ij->i", e2, e2)
    den = d00 * d11 - d01 * d01
    inv = np.where(den > 0, 1.0 / np.where(den > 0, den, 1.0), 0.0)
    n = np.cross(e1, e2)
    nn = np.linalg.norm(n, axis=1)
    n = n / np.where(nn > 0, nn, 1.0)[:, None]
    out = np.empty((len(F), 13))
    out[:, 0:3] = v0
    out[:, 3:6] = (d11[:, None] * e1 - d01[:, None] * e2) * inv[:, None]
    out[:, 6:9] = (d00[:, None] * e2 - d01[:, None] * e1) * inv[:, None]
    out[:, 9:12] = n
    out[:, 12] = np.einsum("ij,ij->i", n, v0)
    return out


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


def scan_mesh(V: np.ndarray, F: np.ndarray, rig: Rig, seed: int = 0, backend: str | Backend | None = None,
              occluders: tuple[Occluder, ...] | list[Occluder] = (), transform: np.ndarray | None = None,
              compute_coverage: bool = True, coverage_radius: float | None = None,
              coverage_samples: int = 200_000) -> tuple[Scan, ScanTruth]:
    """Scan the mesh (V, F) (world frame, metres) with ``rig``.

    V (n, 3) float, F (m, 3) int; ``seed`` for every random draw; ``backend`` a name
    (``mitsuba``/``open3d``/``embreex``), a built :class:`Backend` over
    :func:`build_scene` of this mesh and occluders, or None for the fastest available;
    ``occluders`` are added to the rig's own; ``transform`` (4, 4) is recorded in the
    scan (the placement that was applied to the input). With ``compute_coverage`` the
    truth carries the GT surface coverage (radius default: 2x the rig's nominal spacing).
    Returns the :class:`Scan` and its :class:`ScanTruth` (same sample order).
    """
    t_start = time.perf_counter()
    V, F = _check_mesh(V, F)
    heads = rig.enabled_heads
    if not heads:
        raise InputError(f"rig {rig.name}: every head is switched off")
    occ_all = tuple(rig.occluders) + tuple(occluders)
    m_subject = len(F)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    SV, SF = build_scene(V, F, occ_all)
    be = backend if isinstance(backend, Backend) else make_backend(backend, SV, SF)
    timings["build_scene"] = time.perf_counter() - t0
    key = noise_mod.sample_key(seed)
    ph, nz = rig.physics, rig.noise

    # ---- rays of every head (culled to the scene's bounding box), one cast -----------
    rays = [head_rays(h, rig) for h in heads]
    lo, hi = SV.min(axis=0), SV.max(axis=0)
    cands = [candidate_rays(r, lo, hi) for r in rays]
    sizes = np.array([len(c[0]) for c in cands])
    packed = np.concatenate([c[1] for c in cands]) if len(cands) > 1 else cands[0][1]
    t0 = time.perf_counter()
    face_all = be.first_faces(packed)
    timings["cast_primary"] = time.perf_counter() - t0
    n_primary = int(sum(r.shape[0] * r.shape[1] for r in rays))
    n_cast = len(packed)
    del packed

    # hits: exact float64 rays and distances (refined on the face the accelerator found)
    starts = np.concatenate([[0], np.cumsum(sizes)])
    hit_pos = np.flatnonzero(face_all >= 0)
    hh = (np.searchsorted(starts, hit_pos, side="right") - 1).astype(np.int64)
    local = np.concatenate([c[0] for c in cands])[hit_pos]
    O_h = np.empty((len(hit_pos), 3))
    dh = np.empty((len(hit_pos), 3))
    for h, r in enumerate(rays):
        m = hh == h
        O_h[m], dh[m] = rays_at(r, local[m])
    fh = face_all[hit_pos]
    tab = np.take(face_table(SV, SF), fh, axis=0)  # (k, 13): v0, dual u, dual v, unit normal, plane offset
    fn = tab[:, 9:12]
    cos_in = -np.einsum("ij,ij->i", fn, dh)
    with np.errstate(divide="ignore", invalid="ignore"):
        th = (np.einsum("ij,ij->i", fn, O_h) - tab[:, 12]) / cos_in  # exact float64 ray/plane distance
    near_h = np.array([r.near for r in rays])
    far_h = np.array([r.far for r in rays])
    ok = (th > 0) & (th >= near_h[hh]) & (th <= far_h[hh])
    if not ok.all():
        sel_ok = np.flatnonzero(ok)
        hh, local, fh, th, cos_in = hh[sel_ok], local[sel_ok], fh[sel_ok], th[sel_ok], cos_in[sel_ok]
        O_h, dh, tab = (np.take(a, sel_ok, axis=0) for a in (O_h, dh, tab))
    fn = tab[:, 9:12]
    P = O_h + th[:, None] * dh
    fn = np.where((cos_in < 0)[:, None], -fn, fn)  # hit from behind (open/occluder): face the ray
    cos_in = np.abs(cos_in)
    theta_deg = np.degrees(np.arccos(np.clip(cos_in, 0.0, 1.0)))

    # ---- triangulation shadowing (all witness rays in one occluded call) -----------
    n_wit = np.array([len(r.witness_offsets) for r in rays])
    kmax = int(n_wit.max())
    n_hit = len(th)
    seen = np.zeros((kmax, n_hit), bool)
    t0 = time.perf_counter()
    n_shadow = 0
    if ph.triangulation_shadowing and n_hit:
        offs = [np.array([r.witness_offsets[min(k, len(r.witness_offsets) - 1)] for r in rays])[hh]
                for k in range(kmax)]
        seen, n_shadow = phys.witness_visible(be, P, fn, O_h, offs)
        if ph.floor:  # the subject stands on an opaque floor: a witness below it sees nothing above it
            above = P[:, 2] >= ph.floor_z - 1e-9
            for k in range(kmax):
                seen[k] &= ~(above & (O_h[:, 2] + offs[k][:, 2] < ph.floor_z))
        for k in range(kmax):  # heads with fewer witnesses than the most: slot k does not exist
            if not (n_wit > k).all():
                seen[k] &= n_wit[hh] > k
    else:
        for k in range(kmax):
            seen[k] = n_wit[hh] > k
    timings["cast_shadow"] = time.perf_counter() - t0
    n_seen = seen.sum(axis=0)
    keep = n_seen >= 1

    # ---- dropout -----------------------------------------------------------------
    if ph.dropout:
        keep &= noise_mod.cell_uniforms(key, hh, local, 0) >= phys.dropout_probability(theta_deg, ph)

    # ---- range noise ----------------------------------------------------------------
    cam_heads = [i for i, r in enumerate(rays) if r.axis is not None]
    n_streams = (3 if (nz.lateral_noise and cam_heads) else 1) if (nz.range_noise or nz.lateral_noise) else 0
    g = np.zeros((3, n_hit))
    for k in range(n_streams):
        g[k] = noise_mod.cell_normals(key, hh, local, k + 1)
    r_meas = th.copy()
    lateral = np.zeros((n_hit, 3))
    is_cam = np.isin(hh, cam_heads)
    if nz.model == "laser" or not is_cam.any():
        if nz.range_noise:
            r_meas = r_meas + g[0] * noise_mod.laser_sigma(th, cos_in, nz)
    if nz.model == "nguyen2012" and is_cam.any():
        axis = np.array([r.axis if r.axis is not None else np.zeros(3) for r in rays])[hh]
        cos_ax = np.einsum("ij,ij->i", dh, axis)
        cos_ax = np.where(is_cam, cos_ax, 1.0)
        z = th * cos_ax
        theta = np.radians(theta_deg)
        if nz.range_noise:
            z = np.where(is_cam, z + g[0] * noise_mod.nguyen_sigma_z(z, theta), z)
        r_meas = np.where(is_cam, z / cos_ax, r_meas)
        if nz.lateral_noise:
            right = np.array([r.right if r.right is not None else np.zeros(3) for r in rays])[hh]
            down = np.array([r.down if r.down is not None else np.zeros(3) for r in rays])[hh]
            fxs = np.array([r.fx if r.axis is not None else 1.0 for r in rays])[hh]
            sl = noise_mod.nguyen_sigma_lateral_px(theta) * z / fxs
            lateral = np.where(is_cam[:, None], (g[1] * sl)[:, None] * right + (g[2] * sl)[:, None] * down, 0.0)

    # ---- per-head grids: mixed pixels ------------------------------------------------
    flags = np.zeros(n_hit, np.uint8)
    if ph.mixed_pixels:
        for h, r in enumerate(rays):
            sel = np.flatnonzero((hh == h) & keep)
            grid = np.full(r.shape[0] * r.shape[1], np.nan)
            grid[local[sel]] = r_meas[sel]
            rows = np.flatnonzero(np.isfinite(grid.reshape(r.shape)).any(axis=1))
            if rows.size == 0:
                continue
            r0, r1 = rows[0], rows[-1] + 1
            sub = grid.reshape(r.shape)[r0:r1]
            new, mixed = phys.mixed_pixels(sub, ph.mixed_pixel_jump, ph.mixed_pixel_prob, key, h, r0 * r.shape[1])
            flat_new = new.reshape(-1)
            loc = local[sel] - r0 * r.shape[1]
            r_meas[sel] = flat_new[loc]
            flags[sel[mixed.reshape(-1)[loc]]] |= FLAG_MIXED

    # ---- outliers -------------------------------------------------------------------
    if ph.outliers:
        out = np.flatnonzero(keep & (noise_mod.cell_uniforms(key, hh, local, 4) < ph.outlier_rate))
        u1 = noise_mod.cell_uniforms(key, hh[out], local[out], 5)
        r_meas[out] = near_h[hh[out]] + u1 * (far_h[hh[out]] - near_h[hh[out]])
        lateral[out] = 0.0
        flags[out] |= FLAG_OUTLIER

    # ---- quantization ------------------------------------------------------------------
    if nz.quantization:
        if nz.model == "laser":
            r_meas = noise_mod.quantize_range(r_meas, nz.quantization_step)
        elif is_cam.any():
            fxs = np.array([r.fx if r.axis is not None else 1.0 for r in rays])[hh]
            z = r_meas * cos_ax
            zq = noise_mod.quantize_disparity(np.maximum(z, 1e-6), fxs, nz.baseline, nz.subpixel)
            r_meas = np.where(is_cam, zq / cos_ax, r_meas)

    # ---- measured points, volume --------------------------------------------------------
    Q = O_h + r_meas[:, None] * dh + lateral
    keep &= r_meas > 0
    if ph.out_of_volume_void:
        keep &= phys.inside_volume(Q, rig.volume)

    # ---- normals from the range grids, confidence ------------------------------------
    t0 = time.perf_counter()
    kept = np.flatnonzero(keep)
    normals = np.empty((len(kept), 3))
    ok_n = np.ones(len(kept), bool)
    grids = []
    jump = max(ph.mixed_pixel_jump, 5 * rig.nominal_spacing)
    for h, r in enumerate(rays):
        R_, C_ = r.shape
        sel = np.flatnonzero(hh[kept] == h)
        ks = kept[sel]
        grid = np.full(R_ * C_, np.nan, np.float32)
        grid[local[ks]] = r_meas[ks]
        grids.append(grid.reshape(R_, C_))
        if ks.size == 0:
            continue
        # only the band of rows/cols with samples (the padded grid is rebuilt inside)
        rr, cc = np.divmod(local[ks], C_)
        r0, c0 = rr.min(), cc.min()
        Rb, Cb = rr.max() - r0 + 1, cc.max() - c0 + 1
        sub = (rr - r0) * Cb + (cc - c0)
        Pg = np.full((Rb * Cb, 3), np.nan)
        Pg[sub] = Q[ks]
        normals[sel], ok_n[sel] = grid_normals_at(Pg, (Rb, Cb), sub, dh[ks], max_jump=jump)
    timings["normals"] = time.perf_counter() - t0
    cos_est = np.clip(-np.einsum("ij,ij->i", normals, dh[kept]), 0.0, 1.0)
    all_seen = n_seen[kept] >= n_wit[hh[kept]]
    conf = cos_est * np.where(all_seen, 1.0, 0.7) * np.where(ok_n, 1.0, 0.5)
    flags[kept[~all_seen]] |= FLAG_ONE_WITNESS

    # ---- outputs -------------------------------------------------------------------------
    rr, cc = np.divmod(local[kept], np.array([r.shape[1] for r in rays])[hh[kept]])
    f_kept = fh[kept]
    on_occ = f_kept >= m_subject
    flags[kept[on_occ]] |= FLAG_OCCLUDER
    rel = P[kept] - tab[kept, 0:3]
    bu = np.einsum("ij,ij->i", rel, tab[kept, 3:6])
    bv = np.einsum("ij,ij->i", rel, tab[kept, 6:9])
    bary = np.column_stack([1.0 - bu - bv, bu, bv])
    timings["total_scan"] = time.perf_counter() - t_start
    settings = {
        "rig": rig.to_dict(),
        "seed": int(seed),
        "backend": be.name,
        "backend_variant": getattr(be, "variant", None),
        "n_primary_rays": int(n_primary),
        "n_cast_rays": int(n_cast),
        "n_shadow_rays": n_shadow,
        "n_points": int(len(kept)),
        "occluders": [o.__dict__ for o in occ_all],
        "timings_s": timings,
    }
    scan = Scan(points=Q[kept], normals=normals, head_id=hh[kept].astype(np.uint8),
                confidence=conf.astype(np.float32), grid_index=np.column_stack([rr, cc]).astype(np.int32),
                range_grids=tuple(grids), head_names=tuple(h.name for h in heads), rig_name=rig.name,
                settings=settings, transform=np.eye(4) if transform is None else np.asarray(transform, float))
    cov, cov_r, face_cov = float("nan"), float("nan"), np.zeros(0, np.float32)
    if compute_coverage:
        cov_r = coverage_radius if coverage_radius is not None else 2.0 * rig.nominal_spacing
        good = ~on_occ & ((flags[kept] & FLAG_OUTLIER) == 0)
        cov, face_cov = surface_coverage(V, F, P[kept][good], cov_r, n_samples=coverage_samples)
    truth = ScanTruth(face_id=np.where(on_occ, -1, f_kept).astype(np.int64), bary=bary, gt_points=P[kept],
                      incidence_deg=theta_deg[kept].astype(np.float32), flags=flags[kept],
                      coverage=cov, coverage_radius=float(cov_r), face_coverage=face_cov)
    log.info("scanned %s with %s: %d points, %.3f s%s", rig.name, be.name, len(kept), timings["total_scan"],
             f", coverage {cov:.3f}" if compute_coverage else "")
    return scan, truth

