"""The per-hit physics of the virtual scanner, one function per step over arrays.

:func:`scape_sim.scanner.scanner.scan_mesh` casts the primary rays, then runs these steps
in order on the hit samples (all heads together):

1. :func:`exact_hits`: exact float64 ray/face-plane distances, range gate, incidence;
2. :func:`shadowing`: triangulation shadowing (which witnesses see each lit point);
3. :func:`dropout`: returns lost with a probability rising with the incidence angle;
4. :func:`range_noise`: laser noise along the ray, or Nguyen 2012 axial + lateral noise;
5. :func:`mixed_pixels`: mixed pixels at depth jumps of each head's range grid;
6. :func:`outliers`: rare returns anywhere in the head's [near, far] along the ray;
7. :func:`quantize`: range step, or disparity quantization of camera heads;
8. :func:`measured_points`: the measured points, voided outside the scan volume;
9. :func:`grid_normals`: normals from each head's range grid;
10. :func:`confidence`: per-point confidence and the one-witness flag.

The samples travel from step to step in a :class:`Hits` (each step returns a new one);
the per-head constants are a :class:`HeadTable`. Random draws come from
:func:`scape_sim.scanner.noise.cell_uniforms` / ``cell_normals`` keyed by (head, grid
cell, stream): stream 0 dropout, 1-3 range / lateral noise, 4-5 outliers, 6-7 mixed
pixels. Units are metres and degrees unless a name says otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from scape_core.io.scan import grid_normals_at
import scape_sim.scanner.noise as noise_mod
import scape_sim.scanner.physics as phys
from scape_sim.scanner.rig import Noise, Physics, Volume
from scape_sim.scanner.truth import FLAG_MIXED, FLAG_ONE_WITNESS, FLAG_OUTLIER


@dataclass(frozen=True, eq=False)
class HeadTable:
    """Per-head constants of the H enabled heads, indexed by a sample's head index.

    ``near``, ``far`` (H,) float range gate (m); ``shapes`` the (R, C) range grid of each
    head; ``n_wit`` (H,) int witnesses per head; ``witness_offsets`` (kmax, H, 3) float
    witness k of a head sits at its ray origin + ``witness_offsets[k, h]`` (m; a head with
    fewer witnesses repeats its last one); ``is_cam`` (H,) bool depth cameras; ``axis``,
    ``right``, ``down`` (H, 3) unit camera frame vectors (zeros for stripe heads); ``fx``
    (H,) focal length (px; 1.0 for stripe heads).
    """

    near: np.ndarray
    far: np.ndarray
    shapes: tuple[tuple[int, int], ...]
    n_wit: np.ndarray
    witness_offsets: np.ndarray
    is_cam: np.ndarray
    axis: np.ndarray
    right: np.ndarray
    down: np.ndarray
    fx: np.ndarray

    @property
    def cam_heads(self) -> list[int]:
        """Indices of the camera heads."""
        return [int(h) for h in np.flatnonzero(self.is_cam)]


@dataclass(frozen=True, eq=False)
class Hits:
    """The n hit samples of a scan, every array in the same sample order.

    Geometry (fixed after :func:`exact_hits`): ``head`` (n,) int64 head index, ``cell``
    (n,) int64 flat grid index in its head's (R, C) grid, ``face`` (n,) int64 scene face,
    ``face_rows`` (n, 13) float64 the face's :func:`face_table`
    row, ``origin``, ``direction`` (n, 3) float64 ray origin (m) and unit direction, ``t`` (n,)
    true distance (m), ``point`` (n, 3) true hit point (m), ``normal`` (n, 3) unit face
    normal facing the ray, ``cos_in`` (n,) cosine and ``theta_deg`` (n,) angle of incidence.

    Measurement (updated by the steps): ``r_meas`` (n,) measured range along the ray (m),
    ``lateral`` (n, 3) lateral offset (m), ``flags`` (n,) uint8 truth flags, ``keep``
    (n,) bool valid return, ``n_seen`` (n,) int witnesses that see the point, ``measured``
    (n, 3) measured point (m; None before :func:`measured_points`).
    """

    head: np.ndarray
    cell: np.ndarray
    face: np.ndarray
    face_rows: np.ndarray
    origin: np.ndarray
    direction: np.ndarray
    t: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    cos_in: np.ndarray
    theta_deg: np.ndarray
    r_meas: np.ndarray
    lateral: np.ndarray
    flags: np.ndarray
    keep: np.ndarray
    n_seen: np.ndarray
    measured: np.ndarray | None = None

    @property
    def n(self) -> int:
        """The number of samples."""
        return len(self.t)


def exact_hits(face_rows: np.ndarray, head: np.ndarray, cell: np.ndarray, face: np.ndarray, origin: np.ndarray,
               dirs: np.ndarray, heads: HeadTable) -> Hits:
    """Exact float64 hits on the faces the accelerator found, gated to each head's range.

    face_rows (k, 13) the hit faces' face-table rows (v0, dual u, dual v, unit normal,
    plane offset); head, cell, face (k,) int; origin, dirs (k, 3) float64 rays (m, unit).
    The distance is the exact ray/face-plane distance; hits outside the head's
    [near, far] (or behind the origin) are dropped. A face hit from behind gets its
    normal flipped to face the ray. Returns the n <= k kept samples, with the measured
    range equal to the true distance, no lateral offset, no flags and every sample kept.
    """
    fn = face_rows[:, 9:12]
    cos_in = -np.einsum("ij,ij->i", fn, dirs)
    with np.errstate(divide="ignore", invalid="ignore"):
        th = (np.einsum("ij,ij->i", fn, origin) - face_rows[:, 12]) / cos_in  # exact float64 ray/plane distance
    ok = (th > 0) & (th >= heads.near[head]) & (th <= heads.far[head])
    if not ok.all():
        sel_ok = np.flatnonzero(ok)
        head, cell, face, th, cos_in = head[sel_ok], cell[sel_ok], face[sel_ok], th[sel_ok], cos_in[sel_ok]
        origin, dirs, face_rows = (np.take(a, sel_ok, axis=0) for a in (origin, dirs, face_rows))
    fn = face_rows[:, 9:12]
    P = origin + th[:, None] * dirs
    fn = np.where((cos_in < 0)[:, None], -fn, fn)  # hit from behind (open/occluder): face the ray
    cos_in = np.abs(cos_in)
    theta_deg = np.degrees(np.arccos(np.clip(cos_in, 0.0, 1.0)))
    n = len(th)
    return Hits(head=head, cell=cell, face=face, face_rows=face_rows, origin=origin, direction=dirs, t=th, point=P,
                normal=fn, cos_in=cos_in, theta_deg=theta_deg, r_meas=th.copy(), lateral=np.zeros((n, 3)),
                flags=np.zeros(n, np.uint8), keep=np.ones(n, bool), n_seen=np.zeros(n, np.int64))


def shadowing(backend, hits: Hits, heads: HeadTable, physics: Physics) -> tuple[Hits, int]:
    """Triangulation shadowing: a sample is valid where at least one witness sees it.

    The witnesses of sample i are its ray origin + ``heads.witness_offsets[k, head[i]]``;
    all shadow rays go to ``backend`` in one occluded call (see
    :func:`scape_sim.scanner.physics.witness_visible`). With ``physics.floor`` a witness
    below the floor sees no point above it. With shadowing off every witness sees every
    sample. Returns the hits with ``n_seen`` (n,) and ``keep = n_seen >= 1`` set, and the
    number of shadow rays cast.
    """
    n_wit, hh = heads.n_wit, hits.head
    kmax = int(n_wit.max())
    n_hit = hits.n
    seen = np.zeros((kmax, n_hit), bool)
    n_shadow = 0
    if physics.triangulation_shadowing and n_hit:
        offs = [heads.witness_offsets[k][hh] for k in range(kmax)]
        seen, n_shadow = phys.witness_visible(backend, hits.point, hits.normal, hits.origin, offs)
        if physics.floor:  # the subject stands on an opaque floor: a witness below it sees nothing above it
            above = hits.point[:, 2] >= physics.floor_z - 1e-9
            for k in range(kmax):
                seen[k] &= ~(above & (hits.origin[:, 2] + offs[k][:, 2] < physics.floor_z))
        for k in range(kmax):  # heads with fewer witnesses than the most: slot k does not exist
            if not (n_wit > k).all():
                seen[k] &= n_wit[hh] > k
    else:
        for k in range(kmax):
            seen[k] = n_wit[hh] > k
    n_seen = seen.sum(axis=0)
    return replace(hits, n_seen=n_seen, keep=n_seen >= 1), n_shadow


def dropout(hits: Hits, key: int, physics: Physics) -> Hits:
    """Drop returns with :func:`scape_sim.scanner.physics.dropout_probability` of their
    incidence angle (stream 0 uniforms). Returns the hits with ``keep`` (n,) updated."""
    if not physics.dropout:
        return hits
    p = phys.dropout_probability(hits.theta_deg, physics)
    return replace(hits, keep=hits.keep & (noise_mod.cell_uniforms(key, hits.head, hits.cell, 0) >= p))


def axis_cosine(hits: Hits, heads: HeadTable) -> np.ndarray:
    """(n,) cosine between each ray and its camera's optical axis (1.0 for stripe heads):
    depth along the axis is ``r_meas * axis_cosine``."""
    cos_ax = np.einsum("ij,ij->i", hits.direction, heads.axis[hits.head])
    return np.where(heads.is_cam[hits.head], cos_ax, 1.0)


def range_noise(hits: Hits, heads: HeadTable, key: int, noise: Noise) -> Hits:
    """Range noise on the true distance ``t`` (n,) (m).

    ``laser`` (or a rig without cameras): Gaussian along the ray with
    :func:`scape_sim.scanner.noise.laser_sigma`. ``nguyen2012``: camera samples get axial
    noise in depth (:func:`~scape_sim.scanner.noise.nguyen_sigma_z`) and lateral noise in
    the image plane (:func:`~scape_sim.scanner.noise.nguyen_sigma_lateral_px`, converted
    to metres at the sample's depth). Standard normals from streams 1 (range) and 2, 3
    (lateral right, down). Returns the hits with ``r_meas`` (n,) and ``lateral`` (n, 3) set.
    """
    hh, th, cos_in = hits.head, hits.t, hits.cos_in
    n_hit = hits.n
    cam_heads = heads.cam_heads
    n_streams = (3 if (noise.lateral_noise and cam_heads) else 1) if (noise.range_noise or noise.lateral_noise) else 0
    g = np.zeros((3, n_hit))
    for k in range(n_streams):
        g[k] = noise_mod.cell_normals(key, hh, hits.cell, k + 1)
    r_meas = th.copy()
    lateral = np.zeros((n_hit, 3))
    is_cam = heads.is_cam[hh]
    if noise.model == "laser" or not is_cam.any():
        if noise.range_noise:
            r_meas = r_meas + g[0] * noise_mod.laser_sigma(th, cos_in, noise)
    if noise.model == "nguyen2012" and is_cam.any():
        cos_ax = axis_cosine(hits, heads)
        z = th * cos_ax
        theta = np.radians(hits.theta_deg)
        if noise.range_noise:
            z = np.where(is_cam, z + g[0] * noise_mod.nguyen_sigma_z(z, theta), z)
        r_meas = np.where(is_cam, z / cos_ax, r_meas)
        if noise.lateral_noise:
            sl = noise_mod.nguyen_sigma_lateral_px(theta) * z / heads.fx[hh]
            lateral = np.where(is_cam[:, None],
                               (g[1] * sl)[:, None] * heads.right[hh] + (g[2] * sl)[:, None] * heads.down[hh], 0.0)
    return replace(hits, r_meas=r_meas, lateral=lateral)


def mixed_pixels(hits: Hits, heads: HeadTable, key: int, physics: Physics) -> Hits:
    """Mixed pixels at depth discontinuities of each head's range grid.

    The kept samples of head h fill its (R, C) grid with their measured ranges; on the
    band of rows that has samples, :func:`scape_sim.scanner.physics.mixed_pixels` moves
    samples next to a jump of more than ``physics.mixed_pixel_jump`` (m) toward the
    background (streams 6, 7). Returns the hits with ``r_meas`` (n,) updated and
    ``FLAG_MIXED`` set on the moved samples.
    """
    if not physics.mixed_pixels:
        return hits
    hh, local = hits.head, hits.cell
    r_meas = hits.r_meas.copy()
    flags = hits.flags.copy()
    for h, shape in enumerate(heads.shapes):
        sel = np.flatnonzero((hh == h) & hits.keep)
        grid = np.full(shape[0] * shape[1], np.nan)
        grid[local[sel]] = r_meas[sel]
        rows = np.flatnonzero(np.isfinite(grid.reshape(shape)).any(axis=1))
        if rows.size == 0:
            continue
        r0, r1 = rows[0], rows[-1] + 1
        sub = grid.reshape(shape)[r0:r1]
        new, mixed = phys.mixed_pixels(sub, physics.mixed_pixel_jump, physics.mixed_pixel_prob, key, h,
                                       r0 * shape[1])
        flat_new = new.reshape(-1)
        loc = local[sel] - r0 * shape[1]
        r_meas[sel] = flat_new[loc]
        flags[sel[mixed.reshape(-1)[loc]]] |= FLAG_MIXED
    return replace(hits, r_meas=r_meas, flags=flags)


def outliers(hits: Hits, heads: HeadTable, key: int, physics: Physics) -> Hits:
    """Outliers: a kept sample with a stream-4 uniform below ``physics.outlier_rate``
    returns a range uniform in its head's [near, far] (stream 5), no lateral offset, and
    ``FLAG_OUTLIER``. Returns the hits with ``r_meas``, ``lateral`` and ``flags`` updated."""
    if not physics.outliers:
        return hits
    hh = hits.head
    out = np.flatnonzero(hits.keep & (noise_mod.cell_uniforms(key, hh, hits.cell, 4) < physics.outlier_rate))
    u1 = noise_mod.cell_uniforms(key, hh[out], hits.cell[out], 5)
    r_meas, lateral, flags = hits.r_meas.copy(), hits.lateral.copy(), hits.flags.copy()
    r_meas[out] = heads.near[hh[out]] + u1 * (heads.far[hh[out]] - heads.near[hh[out]])
    lateral[out] = 0.0
    flags[out] |= FLAG_OUTLIER
    return replace(hits, r_meas=r_meas, lateral=lateral, flags=flags)


def quantize(hits: Hits, heads: HeadTable, noise: Noise) -> Hits:
    """Quantization of the measured range (n,) (m): ``laser`` rounds it to
    ``noise.quantization_step``; otherwise camera samples get their depth quantized in
    disparity (:func:`scape_sim.scanner.noise.quantize_disparity`). Returns the hits with
    ``r_meas`` updated."""
    if not noise.quantization:
        return hits
    r_meas = hits.r_meas
    if noise.model == "laser":
        return replace(hits, r_meas=noise_mod.quantize_range(r_meas, noise.quantization_step))
    is_cam = heads.is_cam[hits.head]
    if not is_cam.any():
        return hits
    cos_ax = axis_cosine(hits, heads)
    z = r_meas * cos_ax
    zq = noise_mod.quantize_disparity(np.maximum(z, 1e-6), heads.fx[hits.head], noise.baseline, noise.subpixel)
    return replace(hits, r_meas=np.where(is_cam, zq / cos_ax, r_meas))


def measured_points(hits: Hits, volume: Volume, physics: Physics) -> Hits:
    """The measured points ``origin + r_meas direction + lateral`` (n, 3) (m); returns with a
    non-positive range, or (with ``physics.out_of_volume_void``) outside the scan
    cylinder, are voided. Returns the hits with ``measured`` and ``keep`` set."""
    Q = hits.origin + hits.r_meas[:, None] * hits.direction + hits.lateral
    keep = hits.keep & (hits.r_meas > 0)
    if physics.out_of_volume_void:
        keep &= phys.inside_volume(Q, volume)
    return replace(hits, measured=Q, keep=keep)


def grid_normals(hits: Hits, heads: HeadTable, jump: float) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                     tuple[np.ndarray, ...]]:
    """Normals of the kept samples from each head's grid of measured points.

    For each head, the kept samples' measured points fill the band of rows/cols that
    has samples and :func:`scape_core.io.scan.grid_normals_at` estimates their normals,
    not across neighbours more than ``jump`` (m) apart. Returns ``kept`` (p,) indices of
    the kept samples, ``normals`` (p, 3) unit, ``ok`` (p,) bool (False: the fallback
    normal) and the range grids, one (R, C) float32 per head (NaN where void).
    """
    kept = np.flatnonzero(hits.keep)
    normals = np.empty((len(kept), 3))
    ok_n = np.ones(len(kept), bool)
    grids = []
    local, Q, dh = hits.cell, hits.measured, hits.direction
    for h, (R_, C_) in enumerate(heads.shapes):
        sel = np.flatnonzero(hits.head[kept] == h)
        ks = kept[sel]
        grid = np.full(R_ * C_, np.nan, np.float32)
        grid[local[ks]] = hits.r_meas[ks]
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
    return kept, normals, ok_n, tuple(grids)


def confidence(hits: Hits, heads: HeadTable, kept: np.ndarray, normals: np.ndarray,
               ok_n: np.ndarray) -> tuple[np.ndarray, Hits]:
    """Confidence (p,) float64 of the kept samples ``kept`` (p,): the cosine between the
    estimated normal (p, 3) and the ray, x 0.7 when not every witness saw the point, x 0.5
    where the normal is a fallback (``ok_n`` (p,) False). Returns it and the hits with
    ``FLAG_ONE_WITNESS`` set on those samples."""
    cos_est = np.clip(-np.einsum("ij,ij->i", normals, hits.direction[kept]), 0.0, 1.0)
    all_seen = hits.n_seen[kept] >= heads.n_wit[hits.head[kept]]
    conf = cos_est * np.where(all_seen, 1.0, 0.7) * np.where(ok_n, 1.0, 0.5)
    flags = hits.flags.copy()
    flags[kept[~all_seen]] |= FLAG_ONE_WITNESS
    return conf, replace(hits, flags=flags)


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
