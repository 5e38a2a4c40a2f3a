"""The scanner's per-hit pipeline as Dr.Jit kernels on the Mitsuba variant of the ray cast.

:func:`scan_hits_drjit` is the ``per_hit="drjit"`` path of
:func:`scape_sim.scanner.scanner.scan_mesh`: the same steps, in the same order and with the
same formulas, as the numpy reference in :mod:`scape_sim.scanner.hits` (which stays the path
of the open3d / embreex backends and of ``per_hit="numpy"``), but the data stay on the Dr.Jit
side from the ray generation to the confidence, and are converted to numpy once, for the kept
samples, to build the :class:`~scape_core.io.scan.Scan` and its truth:

1. the candidate rays (bounding-box culling in numpy on the small per-head tables: rows x
   columns of a stripe head, the pixels of a camera) are generated in a kernel from their
   index (float32 tables rounded as the numpy path rounds its packed rays) and cast with
   ``scene.ray_intersect_preliminary``; the hits are compressed;
2. exact float64 ray/face-plane distance on the face found, range gate, incidence;
3. witness (shadow) rays built in float64, rounded to float32, one ``scene.ray_test`` batch
   per witness slot (all in one kernel);
4. dropout, range noise, mixed pixels (scatter into a per-head range grid, gather the four
   neighbours), outliers, quantization, scan-volume voiding;
5. grid normals (scatter of the measured points, relative to the head's first kept sample,
   into float32 grids; gathers of the neighbours 2 and 1 samples away), confidence, flags,
   barycentric coordinates.

Every random draw is :func:`dr_cell_uniforms`, the splitmix64 hash of
:func:`scape_sim.scanner.noise.cell_uniforms` in UInt64 arithmetic: bit for bit the same
uniforms. Precision as in numpy: float64 for geometry, noise and measurement, float32 only
where the numpy path uses it (the accelerated cast's rays, the grid-normal differences).
The kernels are written against the variant's array types (``drjit.llvm.ad`` on
``llvm_ad_rgb``, ``drjit.cuda.ad`` on ``cuda_ad_rgb``); per-scan scalars (seed key, rig
constants) are opaque, so one set of compiled kernels serves every seed and rig of the same
structure (Dr.Jit also caches compiled kernels on disk).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from scape_sim.scanner.drjit_kernels import (DrTypes, HeadConstant, HeadSelect, dot, dr_cell_normals,
                                            dr_cell_uniforms, power, scene_face_tables)
from scape_sim.scanner.physics import SHADOW_EPS
from scape_sim.scanner.truth import FLAG_MIXED, FLAG_OCCLUDER, FLAG_ONE_WITNESS, FLAG_OUTLIER

@dataclass(frozen=True, eq=False)
class DrjitHits:
    """The kept samples of a drjit-path scan, as numpy arrays (p samples, sample order as
    the numpy path): ``head`` (p,) uint8, ``grid_index`` (row, col) (p, 2) int32,
    ``face`` (p,) int64 scene face, ``measured``, ``normals``, ``gt_points``, ``bary`` (p, 3)
    float64, ``confidence`` (p,) float32, ``incidence_deg`` (p,) float32, ``flags`` (p,)
    uint8 (occluder flag included), ``grids`` one (R, C) float32 range grid per head; the
    ray counts and the seconds of the casts."""

    head: np.ndarray
    grid_index: np.ndarray
    face: np.ndarray
    measured: np.ndarray
    normals: np.ndarray
    gt_points: np.ndarray
    bary: np.ndarray
    confidence: np.ndarray
    incidence_deg: np.ndarray
    flags: np.ndarray
    grids: tuple
    n_primary: int
    n_cast: int
    n_shadow: int
    timings: dict


class _Pipeline:
    """One scan's tables on the Dr.Jit side (see :func:`scan_hits_drjit`)."""

    def __init__(self, backend, rays, heads, cands, SV: np.ndarray, SF: np.ndarray, n_subject_faces: int, key: int,
                 rig):
        mi = backend.mi
        T = self.T = DrTypes(mi)
        dr = self.dr = T.dr
        self.mi, self.scene = mi, backend.scene
        self.rays, self.heads, self.rig = rays, heads, rig
        H = self.H = len(rays)
        U32, F64, F32 = T.U32, T.F64, T.F32

        sizes, ncols, rofs, cofs, ccofs, rzofs, cdofs, camdofs = ([] for _ in range(8))
        rows_all, cols_all, camc_all, rowz_all, coldirs_all, camdirs_all = [], [], [], [], [], []
        rowz_sel, coldirs_sel = [], []
        n_r = n_c = n_cc = n_rz = n_cd = n_camd = 0
        org = np.zeros((H, 3))
        for h, (hr, cand) in enumerate(zip(rays, cands)):
            rofs.append(n_r); cofs.append(n_c); ccofs.append(n_cc)
            rzofs.append(n_rz); cdofs.append(n_cd); camdofs.append(n_camd)
            if hr.row_z is not None:
                rows, cols = cand
                sizes.append(len(rows) * len(cols))
                ncols.append(max(len(cols), 1))
                rows_all.append(rows); cols_all.append(cols)
                rowz_sel.append(hr.row_z[rows]); coldirs_sel.append(hr.col_dirs[cols])
                n_r += len(rows); n_c += len(cols)
                rowz_all.append(hr.row_z); n_rz += len(hr.row_z)
                coldirs_all.append(hr.col_dirs); n_cd += len(hr.col_dirs)
                org[h, :2] = hr.xy
            else:
                (ok,) = cand
                sizes.append(len(ok))
                ncols.append(1)
                camc_all.append(ok); n_cc += len(ok)
                camdirs_all.append(hr.dirs); n_camd += len(hr.dirs)
                org[h] = hr.origins[0] if len(hr.origins) else 0.0
        self.has_stripe = any(r.row_z is not None for r in rays)
        self.has_cam = any(r.row_z is None for r in rays)
        self.sizes = np.array(sizes, np.int64)
        self.starts = np.concatenate([[0], np.cumsum(self.sizes)])
        self.n_cand = int(self.starts[-1])

        def cat(parts, dtype, width=None):
            if not parts:  # a dummy row: Dr.Jit tables are never empty
                return np.zeros(1 if width is None else width, dtype)
            return np.ascontiguousarray(np.concatenate(parts).astype(dtype).reshape(-1))

        def tab(values, dtype):
            return HeadConstant(self, values, dtype)

        self.start_k = [dr.opaque(U32, int(s)) for s in self.starts[1:-1]]
        self.t_start = tab(self.starts[:-1], U32)
        self.t_ncols, self.t_rofs, self.t_cofs, self.t_ccofs = (tab(v, U32) for v in (ncols, rofs, cofs, ccofs))
        self.t_rzofs, self.t_cdofs, self.t_camdofs = (tab(v, U32) for v in (rzofs, cdofs, camdofs))
        shapes = np.array(heads.shapes, np.int64).reshape(-1, 2)
        self.goff_np = np.concatenate([[0], np.cumsum(shapes[:, 0] * shapes[:, 1])])
        self.n_cells = int(self.goff_np[-1])
        self.t_goff, self.t_R, self.t_C = tab(self.goff_np[:-1], U32), tab(shapes[:, 0], U32), tab(shapes[:, 1], U32)
        self.rows_all, self.cols_all = U32(cat(rows_all, np.uint32)), U32(cat(cols_all, np.uint32))
        self.camc_all = U32(cat(camc_all, np.uint32))
        self.rowz_all = F64(cat(rowz_all, np.float64))
        self.coldirs_all = F64(cat(coldirs_all, np.float64, 3))
        self.camdirs_all = F64(cat(camdirs_all, np.float64, 3))
        # the cast's float32 rays, rounded in numpy as the numpy path rounds them
        self.rowz_sel32 = F32(cat(rowz_sel, np.float32))
        self.coldirs_sel32 = F32(cat(coldirs_sel, np.float32, 3))
        self.camdirs32 = F32(cat(camdirs_all, np.float32, 3))
        self.t_org, self.t_org32 = tab(org, F64), tab(org.astype(np.float32), F32)
        self.t_near, self.t_far, self.t_fx = tab(heads.near, F64), tab(heads.far, F64), tab(heads.fx, F64)
        self.t_axis, self.t_right, self.t_down = tab(heads.axis, F64), tab(heads.right, F64), tab(heads.down, F64)
        self.t_is_cam = tab(np.asarray(heads.is_cam, np.uint32), U32)
        self.t_nwit = tab(heads.n_wit, U32)
        self.kmax = int(np.max(heads.n_wit))
        self.t_woff = [tab(np.asarray(heads.witness_offsets[k], np.float64), F64) for k in range(self.kmax)]
        self.face_geo, self.face_n, self.face_off = scene_face_tables(backend, SV, SF)
        self.n_sub = int(n_subject_faces)
        self.key = dr.opaque(T.U64, int(key))

    # ------------------------------------------------------------------ helpers
    def c(self, v: float):
        """An opaque Float64 scalar (kernels do not recompile when it changes)."""
        return self.dr.opaque(self.T.F64, float(v))

    def g(self, table, idx, active=True):
        return self.dr.gather(type(table), table, idx, active)

    def gv(self, table, idx, active=True):
        """A Float64 3-vector from a flat (k, 3) table."""
        return self.dr.gather(self.T.V3d, table, idx, active)

    def udiv(self, a, b):
        """``a // b`` of UInt32 arrays, through Float64 (exact for 32-bit operands: the true
        quotient of ``a + 0.5`` is at least ``0.5 / b`` from an integer); a vector integer
        division is scalar code on the CPU. Lanes where b is 0 (past the end) get 0."""
        dr, T = self.dr, self.T
        return T.U32(dr.floor((T.F64(a) + 0.5) / T.F64(dr.maximum(b, 1))))

    def sel_index(self, i) -> HeadSelect:
        """The heads of candidate ray indices ``i`` (heads in cast order)."""
        dr, U32 = self.dr, self.T.U32
        masks = [i >= s for s in self.start_k]
        h = dr.zeros(U32, dr.width(i))
        for m in masks:
            h += dr.select(m, U32(1), U32(0))
        return HeadSelect(h, masks)

    def sel_head(self, h) -> HeadSelect:
        """The heads of lanes whose head index (UInt32) is ``h``."""
        return HeadSelect(h, [h >= k for k in range(1, self.H)])

    def at(self, tab: HeadConstant, hs: HeadSelect, width):
        return tab.at(hs, width)

    def ray_of(self, i, f32: bool = False):
        """(heads, cell, origin, direction) of candidate rays ``i``: a :class:`HeadSelect`, the
        UInt32 cell and Float64 3-vectors, the values of :func:`scape_sim.scanner.scanner.rays_at`;
        with ``f32`` only the float32 origin and direction of the cast (cell None)."""
        dr, T = self.dr, self.T
        n = dr.width(i)
        hs = self.sel_index(i)
        j = i - self.at(self.t_start, hs, n)
        is_cam = (self.at(self.t_is_cam, hs, n) != 0) if (self.has_stripe and self.has_cam) else None
        cell = o = d = None
        if self.has_stripe:
            st = ~is_cam if is_cam is not None else True
            nc = self.at(self.t_ncols, hs, n)
            rr = self.udiv(j, nc)
            cc = j - rr * nc
            if f32:
                o = self.at(self.t_org32, hs, n)
                o.z = self.g(self.rowz_sel32, self.at(self.t_rofs, hs, n) + rr, st)
                d = dr.gather(T.V3f, self.coldirs_sel32, self.at(self.t_cofs, hs, n) + cc, st)
            else:
                row = self.g(self.rows_all, self.at(self.t_rofs, hs, n) + rr, st)
                col = self.g(self.cols_all, self.at(self.t_cofs, hs, n) + cc, st)
                cell = row * self.at(self.t_C, hs, n) + col
                o = self.at(self.t_org, hs, n)
                o.z = self.g(self.rowz_all, self.at(self.t_rzofs, hs, n) + row, st)
                d = self.gv(self.coldirs_all, self.at(self.t_cdofs, hs, n) + col, st)
        if self.has_cam:
            cm = is_cam if is_cam is not None else True
            cell_c = self.g(self.camc_all, self.at(self.t_ccofs, hs, n) + j, cm)
            if f32:
                o_c = self.at(self.t_org32, hs, n)
                d_c = dr.gather(T.V3f, self.camdirs32, self.at(self.t_camdofs, hs, n) + cell_c, cm)
            else:
                o_c = self.at(self.t_org, hs, n)
                d_c = self.gv(self.camdirs_all, self.at(self.t_camdofs, hs, n) + cell_c, cm)
            if o is None:
                cell, o, d = cell_c, o_c, d_c
            else:
                cell = None if f32 else dr.select(cm, cell_c, cell)
                o = dr.select(cm, o_c, o)
                d = dr.select(cm, d_c, d)
        return hs, cell, o, d

    def f32v(self, v):
        F32 = self.T.F32
        return F32(v.x), F32(v.y), F32(v.z)

    # ----------------------------------------------------------------- the steps
    def primary(self):
        """Cast every candidate ray; returns the candidate indices (UInt32) of the hits and the
        face of each candidate's hit (UInt32, evaluated)."""
        dr, T, mi = self.dr, self.T, self.mi
        i = dr.arange(T.U32, self.n_cand)
        _, _, o, d = self.ray_of(i, f32=True)
        ray = mi.Ray3f(mi.Point3f(o.x, o.y, o.z), mi.Vector3f(d.x, d.y, d.z))
        pi = self.scene.ray_intersect_preliminary(ray, coherent=True)
        hit = dr.isfinite(pi.t)
        face = pi.prim_index
        dr.eval(hit, face)
        return dr.compress(hit), face

    def geometry(self, ci, face_all):
        """The hit samples' geometry (evaluated): head, cell, face, origin, direction, exact
        float64 distance t to the face's plane, point, normal facing the ray, cos and angle
        (deg) of incidence; the samples outside their head's [near, far] are dropped."""
        dr = self.dr
        n = dr.width(ci)
        hs, cell, o, d = self.ray_of(ci)
        face = self.g(face_all, ci)
        fn = self.gv(self.face_n, face)
        cos_in = -dot(fn, d)
        th = (dot(fn, o) - self.g(self.face_off, face)) / cos_in
        ok = (th > 0) & (th >= self.at(self.t_near, hs, n)) & (th <= self.at(self.t_far, hs, n))
        P = o + th * d
        nrm = dr.select(cos_in < 0, -fn, fn)
        cos_in = dr.abs(cos_in)
        theta = dr.acos(dr.clip(cos_in, 0.0, 1.0)) * (180.0 / math.pi)
        s = dict(h=hs.h, cell=cell, face=face, o=o, d=d, t=th, P=P, nrm=nrm, cos_in=cos_in, theta=theta)
        dr.eval(ok, *s.values())
        sel = dr.compress(ok)
        if dr.width(sel) < dr.width(ok):
            s = {k: dr.gather(type(v), v, sel) for k, v in s.items()}
            if dr.width(sel):
                dr.eval(*s.values())
        return s

    def shadowing(self, s):
        """n_seen (UInt32) and the number of shadow rays cast. Witness slot k of every sample
        is one ``ray_test`` batch over the samples (contiguous loads; one kernel for all)."""
        dr, T, mi = self.dr, self.T, self.mi
        ph = self.rig.physics
        n, K = dr.width(s["t"]), self.kmax
        hs = self.sel_head(s["h"])
        nwit_h = self.at(self.t_nwit, hs, n)
        if not ph.triangulation_shadowing:
            return nwit_h, 0
        P, o, nrm = s["P"], s["o"], s["nrm"]
        maxt = mi.Float(float(np.float32(1.0 - 1e-6)))
        same_k = bool((np.asarray(self.heads.n_wit) == K).all())
        vis_all = []
        for k in range(K):
            off = self.at(self.t_woff[k], hs, n)
            seg = (o - P) + off
            front = dot(seg, nrm) > 0
            f = SHADOW_EPS / dr.sqrt(dot(seg, seg))
            ro = P + seg * f
            rd = seg * (1.0 - f)
            ray = mi.Ray3f(mi.Point3f(*self.f32v(ro)), mi.Vector3f(*self.f32v(rd)), maxt, mi.Float(0.0), [])
            vis = front & ~self.scene.ray_test(ray)
            if ph.floor:
                fz = self.c(ph.floor_z)
                vis &= ~((P.z >= fz - 1e-9) & (o.z + off.z < fz))
            if not same_k:  # heads with fewer witnesses than the most: slot k does not exist
                vis &= nwit_h > k
            vis_all.append(vis)
        dr.eval(vis_all)
        n_seen = dr.zeros(T.U32, n)
        for vis in vis_all:
            n_seen += dr.select(vis, T.U32(1), T.U32(0))
        return n_seen, K * n

    def gv_s(self, v, i):
        """Gather a 3-vector of evaluated arrays at ``i``."""
        return self.dr.gather(type(v), v, i)

    def measure(self, s, n_seen):
        """Dropout, range noise, mixed pixels, outliers, quantization, volume: returns the
        measured range r, point Q, lateral offset (or None), keep mask and flags (UInt32)."""
        dr, T = self.dr, self.T
        ph, nz, vol = self.rig.physics, self.rig.noise, self.rig.volume
        key, h, cell = self.key, s["h"], s["cell"]
        n = dr.width(s["t"])
        hs = self.sel_head(h)
        keep = n_seen >= 1
        if ph.dropout:
            a = (s["theta"] - self.c(ph.dropout_start_deg)) / self.c(ph.dropout_end_deg - ph.dropout_start_deg)
            sp = dr.clip(a, 0.0, 1.0)
            base = self.c(ph.dropout_base)
            p = base + (1.0 - base) * sp * sp
            keep &= dr_cell_uniforms(T, key, h, cell, 0) >= p
        # range noise (hits.range_noise)
        th, cos_in = s["t"], s["cos_in"]
        cam_heads = bool(np.any(self.heads.is_cam))
        use_noise = nz.range_noise or nz.lateral_noise
        n_streams = (3 if (nz.lateral_noise and cam_heads) else 1) if use_noise else 0
        gs = [dr_cell_normals(T, key, h, cell, k + 1) for k in range(n_streams)]
        zero = dr.zeros(T.F64, n)
        g = gs + [zero] * (3 - len(gs))
        r = th
        lateral = None
        is_cam = (self.at(self.t_is_cam, hs, n) != 0) if cam_heads else None
        if nz.model == "nguyen2012" and cam_heads and not self.has_stripe:
            any_cam = n > 0
        elif nz.model == "nguyen2012" and cam_heads:
            any_cam = bool(dr.any(is_cam)) if n else False
        else:
            any_cam = False
        if nz.model == "laser" or not any_cam:
            if nz.range_noise:
                c_ = dr.clip(cos_in, 0.1, 1.0)
                sig = (self.c(nz.range_sigma) * power(dr, th / self.c(nz.reference_range), nz.range_power)
                       / power(dr, c_, nz.incidence_power))
                r = r + g[0] * sig
        cos_ax = None
        if nz.model == "nguyen2012" and any_cam:
            cos_ax = dr.select(is_cam, dot(s["d"], self.at(self.t_axis, hs, n)), 1.0)
            z = th * cos_ax
            theta = s["theta"] * (math.pi / 180.0)
            if nz.range_noise:
                z = dr.select(is_cam, z + g[0] * self._nguyen_sigma_z(z, theta), z)
            r = dr.select(is_cam, z / cos_ax, r)
            if nz.lateral_noise:
                sl = self._nguyen_sigma_lateral_px(theta) * z / self.at(self.t_fx, hs, n)
                lat = (g[1] * sl) * self.at(self.t_right, hs, n) + (g[2] * sl) * self.at(self.t_down, hs, n)
                lateral = dr.select(is_cam, lat, 0.0)
        flags = dr.zeros(T.U32, n)
        gidx = self.at(self.t_goff, hs, n) + cell
        if ph.mixed_pixels:
            dr.eval(keep, r)
            grid = dr.full(T.F64, math.nan, self.n_cells)
            dr.scatter(grid, r, gidx, keep)
            C = self.at(self.t_C, hs, n)
            R = self.at(self.t_R, hs, n)
            row = self.udiv(cell, C)
            col = cell - row * C
            jump = self.c(ph.mixed_pixel_jump)
            back = dr.full(T.F64, math.nan, n)
            # the 4-neighbours (r+1, c), (r-1, c), (r, c+1), (r, c-1); the furthest background wins
            for inb, nb_idx in ((row + 1 < R, gidx + C), (row >= 1, gidx - C), (col + 1 < C, gidx + 1),
                                (col >= 1, gidx - 1)):
                act = keep & inb
                nb = dr.gather(T.F64, grid, nb_idx, act)
                far = act & (nb - r > jump)
                back = dr.select(far & ~(back >= nb), nb, back)
            cand = keep & dr.isfinite(back)
            u0 = dr_cell_uniforms(T, key, h, cell, 6)
            u1 = dr_cell_uniforms(T, key, h, cell, 7)
            pick = cand & (u0 < self.c(ph.mixed_pixel_prob))
            r = dr.select(pick, r + u1 * (back - r), r)
            flags |= dr.select(pick, T.U32(FLAG_MIXED), T.U32(0))
        if ph.outliers:
            out = keep & (dr_cell_uniforms(T, key, h, cell, 4) < self.c(ph.outlier_rate))
            u1 = dr_cell_uniforms(T, key, h, cell, 5)
            near, far = self.at(self.t_near, hs, n), self.at(self.t_far, hs, n)
            r = dr.select(out, near + u1 * (far - near), r)
            if lateral is not None:
                lateral = dr.select(out, 0.0, lateral)
            flags |= dr.select(out, T.U32(FLAG_OUTLIER), T.U32(0))
        if nz.quantization:
            if nz.model == "laser":
                if nz.quantization_step > 0:
                    stp = self.c(nz.quantization_step)
                    r = dr.round(r / stp) * stp
            elif cam_heads:
                if cos_ax is None:
                    cos_ax = dr.select(is_cam, dot(s["d"], self.at(self.t_axis, hs, n)), 1.0)
                z = r * cos_ax
                fb = self.at(self.t_fx, hs, n) * self.c(nz.baseline)
                sub = self.c(nz.subpixel)
                dq = dr.round(fb / dr.maximum(z, 1e-6) * sub) / sub
                zq = fb / dr.maximum(dq, 1.0 / nz.subpixel)
                r = dr.select(is_cam, zq / cos_ax, r)
        o, d = s["o"], s["d"]
        Q = o + r * d
        if lateral is not None:
            Q = Q + lateral
        keep &= r > 0
        if ph.out_of_volume_void:
            r2 = Q.x * Q.x + Q.y * Q.y
            keep &= (r2 <= self.c(vol.radius ** 2)) & (Q.z >= self.c(vol.z_min)) & (Q.z <= self.c(vol.z_max))
        dr.eval(r, Q, keep, flags)
        return r, Q, keep, flags

    def _nguyen_sigma_z(self, z, theta):
        dr = self.dr
        s = 0.0012 + 0.0019 * ((z - 0.4) * (z - 0.4))
        th = dr.minimum(theta, math.pi / 2 - 1e-3)
        extra = 0.0001 / dr.sqrt(dr.maximum(z, 1e-6)) * (th * th) / ((math.pi / 2 - th) * (math.pi / 2 - th))
        return s + dr.select(theta > math.radians(60.0), extra, 0.0)

    def _nguyen_sigma_lateral_px(self, theta):
        dr = self.dr
        th = dr.minimum(theta, math.pi / 2 - 1e-3)
        return 0.8 + 0.035 * th / (math.pi / 2 - th)

    def kept_outputs(self, s, n_seen, r, Q, keep, flags):
        """Grid normals, confidence and truth of the kept samples, every output as numpy
        (None when no sample is kept). Computed over all hit samples (contiguous loads), each
        kept sample writing its outputs at its rank among the kept ones (the numpy order)."""
        dr, T = self.dr, self.T
        kept = dr.compress(keep)
        p = dr.width(kept)
        if p == 0:
            return None
        U32, F32, F64 = T.U32, T.F32, T.F64
        n = dr.width(keep)
        h, cell = s["h"], s["cell"]
        hs = self.sel_head(h)
        # every scatter target exists before the first scatter (a new target's memset would
        # launch the pending scatters as kernels of their own)
        G = dr.full(F32, math.nan, 3 * self.n_cells)  # (cells, 3) interleaved
        grid = dr.full(F32, math.nan, self.n_cells)
        first = dr.zeros(U32, self.H)
        buf3 = {name: dr.empty(F64, 3 * p) for name in ("Q", "n", "P", "bary")}
        gi = dr.empty(T.I32, 2 * p)
        outs = dict(head=dr.empty(T.U8, p), face=dr.empty(T.I64, p), conf=dr.empty(F32, p),
                    inc=dr.empty(F32, p), flags=dr.empty(T.U8, p))
        rank = dr.prefix_sum(dr.select(keep, U32(1), U32(0)))
        dr.eval(G, grid, first, buf3, gi, outs, rank)
        # the reference point of each head: its first kept sample (as grid_normals_at)
        hk = self.g(h, kept)
        q = dr.arange(U32, p)
        prev = self.g(hk, dr.maximum(q, 1) - 1)
        dr.scatter(first, kept, hk, (q == 0) | (prev != hk))
        ref = self.gv_s(Q, self.g(first, h))
        rel = T.V3f(F32(Q.x - ref.x), F32(Q.y - ref.y), F32(Q.z - ref.z))
        gidx = self.at(self.t_goff, hs, n) + cell
        dr.scatter(G, rel, gidx, keep)
        dr.eval()
        C = self.at(self.t_C, hs, n)
        R = self.at(self.t_R, hs, n)
        row = self.udiv(cell, C)
        col = cell - row * C
        jump = self.rig_jump()
        j2 = np.float32(jump * jump)
        thr = {st: dr.opaque(F32, float(j2 * np.float32(st * st))) for st in (1, 2)}

        tangents, oks = [], []
        for along_row in (True, False):
            pair = []
            okp = None
            for sign in (1, -1):
                q_ = found = None
                for step in (2, 1):
                    if along_row:
                        inb = (row + step < R) if sign > 0 else (row >= step)
                        off = gidx + step * C if sign > 0 else gidx - step * C
                    else:
                        inb = (col + step < C) if sign > 0 else (col >= step)
                        off = gidx + step if sign > 0 else gidx - step
                    inb &= keep
                    v = dr.gather(T.V3f, G, off, inb)
                    dd = v - rel
                    ok = inb & (dot(dd, dd) < thr[step])
                    if q_ is None:
                        q_, found = v, ok
                    else:
                        q_ = dr.select(~found & ok, v, q_)
                        found = found | ok
                pair.append(dr.select(found, q_, rel))
                okp = found if okp is None else (okp | found)
            tangents.append(pair[0] - pair[1])
            oks.append(okp)
        a, b = tangents[1], tangents[0]  # np.cross(t_col, t_row), in float32
        n32 = T.V3f(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x)
        nv = T.V3d(F64(n32.x), F64(n32.y), F64(n32.z))
        norm = dr.sqrt(dot(nv, nv))
        okn = oks[0] & oks[1] & (norm > 0)
        d = s["d"]
        vd = d / dr.sqrt(dot(d, d))
        nv = nv / dr.select(norm > 0, norm, 1.0)
        nv = dr.select(dot(nv, vd) > 0, -nv, nv)
        nv = dr.select(okn, nv, -vd)
        # confidence, flags
        cos_est = dr.clip(-dot(nv, d), 0.0, 1.0)
        all_seen = n_seen >= self.at(self.t_nwit, hs, n)
        conf = cos_est * dr.select(all_seen, 1.0, 0.7) * dr.select(okn, 1.0, 0.5)
        face = s["face"]
        on_occ = face >= self.n_sub
        fl = flags | dr.select(all_seen, U32(0), U32(FLAG_ONE_WITNESS)) | dr.select(on_occ, U32(FLAG_OCCLUDER), U32(0))
        # truth: barycentrics on the face, the true point
        P = s["P"]
        v0 = dr.gather(T.V3d, self.face_geo, face * 3, keep)
        A = dr.gather(T.V3d, self.face_geo, face * 3 + 1, keep)
        B = dr.gather(T.V3d, self.face_geo, face * 3 + 2, keep)
        rel64 = P - v0
        bu = dot(rel64, A)
        bv = dot(rel64, B)
        # (p, 3) / (p, 2) outputs interleaved by one nested scatter each: zero-copy numpy views
        for name, vec in (("Q", Q), ("n", nv), ("P", P), ("bary", T.V3d(1.0 - bu - bv, bu, bv))):
            dr.scatter(buf3[name], vec, rank, keep)
        dr.scatter(gi, T.mod.Array2i(T.I32(row), T.I32(col)), rank, keep)
        dr.scatter(grid, F32(r), gidx, keep)
        for name, v in (("head", T.U8(h)), ("face", dr.select(on_occ, T.I64(-1), T.I64(face))), ("conf", F32(conf)),
                        ("inc", F32(s["theta"])), ("flags", T.U8(fl))):
            dr.scatter(outs[name], v, rank, keep)
        dr.eval()
        npo = {k: v.numpy() for k, v in outs.items()}
        grid_np = grid.numpy()
        grids = tuple(grid_np[self.goff_np[i]:self.goff_np[i + 1]].reshape(self.heads.shapes[i])
                      for i in range(self.H))
        return dict(head=npo["head"], face=npo["face"], confidence=npo["conf"], incidence_deg=npo["inc"],
                    flags=npo["flags"], measured=buf3["Q"].numpy().reshape(p, 3),
                    normals=buf3["n"].numpy().reshape(p, 3), gt_points=buf3["P"].numpy().reshape(p, 3),
                    bary=buf3["bary"].numpy().reshape(p, 3), grid_index=gi.numpy().reshape(p, 2), grids=grids)

    def rig_jump(self) -> float:
        return max(self.rig.physics.mixed_pixel_jump, 5 * self.rig.nominal_spacing)


def _empty(heads, n_primary, n_cast, n_shadow, timings) -> DrjitHits:
    z3 = np.zeros((0, 3))
    return DrjitHits(head=np.zeros(0, np.uint8), grid_index=np.zeros((0, 2), np.int32),
                     face=np.zeros(0, np.int64), measured=z3, normals=z3.copy(), gt_points=z3.copy(), bary=z3.copy(),
                     confidence=np.zeros(0, np.float32), incidence_deg=np.zeros(0, np.float32),
                     flags=np.zeros(0, np.uint8),
                     grids=tuple(np.full(s, np.nan, np.float32) for s in heads.shapes),
                     n_primary=n_primary, n_cast=n_cast, n_shadow=n_shadow, timings=timings)


def scan_hits_drjit(backend, rays, heads, cands, SV: np.ndarray, SF: np.ndarray, n_subject_faces: int, key: int,
                    rig) -> DrjitHits:
    """The per-hit pipeline of one scan in Dr.Jit kernels.

    backend a JIT-variant :class:`~scape_sim.scanner.backends.MitsubaBackend` over the scene;
    rays the :class:`~scape_sim.scanner.scanner.HeadRays` of the enabled heads, heads their
    :class:`~scape_sim.scanner.hits.HeadTable`, cands each head's candidate cells
    (:func:`~scape_sim.scanner.scanner.candidate_cells`), (SV, SF) the scene (its face table:
    :func:`scene_face_tables`), ``n_subject_faces`` the subject's faces
    (the occluders' follow), key the seed's :func:`~scape_sim.scanner.noise.sample_key`.
    Returns the kept samples as numpy (:class:`DrjitHits`)."""
    timings: dict[str, float] = {}
    n_primary = int(sum(r.shape[0] * r.shape[1] for r in rays))
    t0 = time.perf_counter()
    pl = _Pipeline(backend, rays, heads, cands, SV, SF, n_subject_faces, key, rig)
    if pl.n_cand == 0:  # an empty batch crashes Dr.Jit: never cast one
        return _empty(heads, n_primary, 0, 0, timings)
    ci, face_all = pl.primary()
    n_hit = pl.dr.width(ci)
    timings["cast_primary"] = time.perf_counter() - t0
    if n_hit == 0:
        return _empty(heads, n_primary, pl.n_cand, 0, timings)
    s = pl.geometry(ci, face_all)
    if pl.dr.width(s["t"]) == 0:
        return _empty(heads, n_primary, pl.n_cand, 0, timings)
    t0 = time.perf_counter()
    n_seen, n_shadow = pl.shadowing(s)
    timings["cast_shadow"] = time.perf_counter() - t0
    r, Q, keep, flags = pl.measure(s, n_seen)
    t0 = time.perf_counter()
    out = pl.kept_outputs(s, n_seen, r, Q, keep, flags)
    timings["normals"] = time.perf_counter() - t0
    if out is None:
        return _empty(heads, n_primary, pl.n_cand, n_shadow, timings)
    return DrjitHits(n_primary=n_primary, n_cast=pl.n_cand, n_shadow=n_shadow, timings=timings, **out)
