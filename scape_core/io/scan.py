"""The ``Scan``: what a range scanner returns, and nothing else.

A scan is fused points in world coordinates (metres), a normal per point estimated
from the range grid as the scanner's own software would (never ground-truth normals),
the id of the head that saw each point, a confidence in [0, 1], and the per-head
range grids (range along the head's ray, NaN where the sample is a void). The method
(scape_core) consumes it; it works the same on a real scan converted to this type.

On disk a scan is ``NAME.ply`` (binary point cloud; per-vertex ``nx ny nz head_id
confidence row col range``) plus ``NAME.json`` (rig name, head names, grid shapes,
settings and the 4x4 transform that placed the input in the scanner frame). The range
grids are rebuilt from the per-point ``row``/``col``/``range`` on load, so the pair is
complete. This module must not import scape_sim.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scape_core.errors import InputError
from scape_core.io.files import read_json, write_json
from scape_core.io.mesh import read_ply_vertex_attributes, save_ply
from scape_core.validate import check_finite, check_memory

SCAN_FORMAT = "scape-scan/1"


@dataclass(frozen=True, eq=False)
class Scan:
    """A fused multi-head range scan.

    points      (n, 3) float64, world metres (z up, floor z = 0, subject at x = y = 0 facing -y)
    normals     (n, 3) float64, unit, estimated from the range grid, facing the head
    head_id     (n,) uint8, index into ``head_names``
    confidence  (n,) float32 in [0, 1] (incidence from the estimated normal, camera agreement)
    grid_index  (n, 2) int32, (row, col) of each point in its head's range grid
    range_grids tuple of (rows, cols) float32 per head: range (m) along the ray, NaN = void
    head_names  tuple of str
    rig_name    str
    settings    dict: rig, seed, backend that ran, timings, ... (JSON-able)
    transform   (4, 4) float64: input frame -> scanner frame, applied to the input mesh
    """

    points: np.ndarray
    normals: np.ndarray
    head_id: np.ndarray
    confidence: np.ndarray
    grid_index: np.ndarray
    range_grids: tuple[np.ndarray, ...]
    head_names: tuple[str, ...]
    rig_name: str
    settings: dict[str, Any] = field(default_factory=dict)
    transform: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self):
        n = self.points.shape[0]
        if self.points.shape != (n, 3) or self.normals.shape != (n, 3):
            raise ValueError("points and normals must be (n, 3)")
        for name, arr, shape in (("head_id", self.head_id, (n,)), ("confidence", self.confidence, (n,)),
                                 ("grid_index", self.grid_index, (n, 2))):
            if arr.shape != shape:
                raise ValueError(f"{name}: shape {arr.shape}, expected {shape}")
        if len(self.range_grids) != len(self.head_names):
            raise ValueError("one range grid per head")

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    def ranges(self) -> np.ndarray:
        """(n,) float32 range of every point, read from its head's grid."""
        out = np.empty(self.n_points, np.float32)
        for h, g in enumerate(self.range_grids):
            m = self.head_id == h
            out[m] = g[self.grid_index[m, 0], self.grid_index[m, 1]]
        return out

    def camera_position(self) -> np.ndarray | None:
        """(3,) m: the centre of the depth camera that took this scan, in the scan's frame, when
        one camera head saw every point (a single depth image), read from the rig recorded in
        ``settings["rig"]`` (the instrument's calibration, never the subject); None otherwise
        (several heads, laser-stripe heads, or no rig recorded). ``complete`` uses it to tell
        the free space the camera saw (:mod:`scape_core.completion.free_space`)."""
        heads = (self.settings.get("rig") or {}).get("heads") or []
        seen = set(np.unique(self.head_id).tolist())
        used = [h for h in heads if isinstance(h, dict) and h.get("name") in self.head_names
                and self.head_names.index(h["name"]) in seen]
        if len(used) != 1 or used[0].get("kind") != "camera":
            return None
        try:
            pos = np.asarray(used[0].get("position", ()), np.float64)
        except (TypeError, ValueError):
            return None
        if pos.shape != (3,) or not np.isfinite(pos).all():
            return None
        return pos                      # heads and points are both in the scanner frame

    def head_views(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """[(indices (k,) int64 of the points one head saw, that head's position (3,) m)] for every
        head that saw points and whose position the rig in ``settings["rig"]`` records (a camera's
        centre; a stripe head's place on the floor, (x, y), given the height of its points'
        centroid); [] when the rig records none. The completion's learned heading estimate reads
        each view from its head's direction (:func:`scape_core.completion.heading_net.estimate_heading_views`)."""
        heads = {h.get("name"): h for h in (self.settings.get("rig") or {}).get("heads") or [] if isinstance(h, dict)}
        out = []
        for k, name in enumerate(self.head_names):
            idx = np.flatnonzero(self.head_id == k)
            h = heads.get(name)
            if h is None or not len(idx):
                continue
            try:
                pos = np.asarray(h.get("position", ()), np.float64)
            except (TypeError, ValueError):
                continue
            if pos.shape == (2,):
                pos = np.array([pos[0], pos[1], float(self.points[idx, 2].mean())])
            if pos.shape == (3,) and np.isfinite(pos).all():
                out.append((idx, pos))
        return out

    def head_points(self, head: int | str) -> np.ndarray:
        """Boolean (n,) mask of the points seen by one head (index or name)."""
        h = self.head_names.index(head) if isinstance(head, str) else int(head)
        return self.head_id == h

    # ------------------------------------------------------------------ I/O
    def save(self, path: str | os.PathLike) -> tuple[Path, Path]:
        """Write ``path`` (.ply) and the JSON sidecar beside it; returns both paths."""
        path = Path(path)
        if path.suffix.lower() != ".ply":
            raise InputError(f"{path}: a scan is saved as .ply")
        save_ply(path, self.points, None, vertex_attributes={
            "nx": self.normals[:, 0], "ny": self.normals[:, 1], "nz": self.normals[:, 2],
            "head_id": self.head_id.astype(np.uint8),
            "confidence": self.confidence.astype(np.float32),
            "row": self.grid_index[:, 0].astype(np.int32),
            "col": self.grid_index[:, 1].astype(np.int32),
            "range": self.ranges(),
        })
        side = sidecar_path(path)
        write_json(side, {
            "format": SCAN_FORMAT,
            "rig_name": self.rig_name,
            "head_names": list(self.head_names),
            "grid_shapes": [list(g.shape) for g in self.range_grids],
            "n_points": self.n_points,
            "settings": self.settings,
            "transform": np.asarray(self.transform, dtype=np.float64),
        })
        return path, side

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Scan":
        """Read a scan written by :meth:`save`.

        InputError naming the file (the PLY or its JSON sidecar) and the field for: a missing
        file, a sidecar that is not a JSON object or lacks a field (``format``, ``rig_name``,
        ``head_names``, ``grid_shapes``) or has one of the wrong type, a PLY without the scan's
        vertex properties, NaN/inf values, head ids or grid indices outside the sidecar's heads
        and grids, grids too large for ``SCAPE_MAX_MEMORY_GB``."""
        path = Path(path)
        if not path.exists():
            raise InputError(f"{path}: file not found")
        side = sidecar_path(path)
        meta = _read_sidecar(side)
        a = read_ply_vertex_attributes(path)
        need = ("x", "y", "z", "nx", "ny", "nz", "head_id", "confidence", "row", "col", "range")
        missing = [k for k in need if k not in a]
        if missing:
            raise InputError(f"{path}: missing vertex properties {', '.join(missing)} (a scan PLY has "
                             f"{' '.join(need)})")
        n = len(a["x"])
        if meta["n_points"] is not None and meta["n_points"] != n:
            raise InputError(f"{side}: n_points is {meta['n_points']}, the PLY {path.name} has {n} points")
        for k in ("nx", "ny", "nz", "confidence", "range"):
            check_finite(f"{path}: vertex property {k}", a[k])
        for k in ("head_id", "row", "col"):
            if a[k].dtype.kind not in "iu":
                raise InputError(f"{path}: vertex property {k} has type {a[k].dtype}, expected integers")
        conf = a["confidence"]
        if conf.size and (conf.min() < 0 or conf.max() > 1):
            raise InputError(f"{path}: vertex property confidence: values from {conf.min():g} to {conf.max():g}, "
                             f"expected values in [0, 1]")
        pts = np.column_stack([a["x"], a["y"], a["z"]]).astype(np.float64).reshape(-1, 3)
        nrm = np.column_stack([a["nx"], a["ny"], a["nz"]]).astype(np.float64).reshape(-1, 3)
        shapes = meta["grid_shapes"]
        hid64 = a["head_id"].astype(np.int64)
        if n and (hid64.min() < 0 or hid64.max() >= len(shapes)):
            raise InputError(f"{path}: vertex property head_id: values from {hid64.min()} to {hid64.max()}, "
                             f"the sidecar {side.name} names {len(shapes)} heads")
        hid = hid64.astype(np.uint8)
        r64, c64 = a["row"].astype(np.int64), a["col"].astype(np.int64)
        grids = []
        for h, shape in enumerate(shapes):
            m = hid == h
            if m.any():
                r, c = r64[m], c64[m]
                if r.min() < 0 or r.max() >= shape[0] or c.min() < 0 or c.max() >= shape[1]:
                    raise InputError(f"{path}: vertex properties row/col of head {h} ({meta['head_names'][h]}) "
                                     f"outside its {shape[0]} x {shape[1]} range grid (sidecar {side.name})")
            g = np.full(shape, np.nan, np.float32)
            g[r64[m], c64[m]] = a["range"][m]
            grids.append(g)
        gi = np.column_stack([r64, c64]).astype(np.int32).reshape(-1, 2)
        return cls(points=pts, normals=nrm, head_id=hid, confidence=conf.astype(np.float32),
                   grid_index=gi, range_grids=tuple(grids), head_names=meta["head_names"],
                   rig_name=meta["rig_name"], settings=meta["settings"], transform=meta["transform"])

    # ------------------------------------------------------------ conversions
    def to_open3d(self):
        """An ``open3d.geometry.PointCloud`` with points and normals."""
        import open3d as o3d

        pc = o3d.geometry.PointCloud()
        pc.points = o3d.utility.Vector3dVector(self.points)
        pc.normals = o3d.utility.Vector3dVector(self.normals)
        return pc

    def to_trimesh(self):
        """A ``trimesh.PointCloud``; head id, confidence and normals in ``metadata``/vertex attrs."""
        import trimesh

        pc = trimesh.PointCloud(self.points.copy())
        pc.metadata["normals"] = self.normals.copy()
        pc.metadata["head_id"] = self.head_id.copy()
        pc.metadata["confidence"] = self.confidence.copy()
        return pc


def sidecar_path(path: str | os.PathLike) -> Path:
    """``NAME.ply`` -> ``NAME.json``."""
    return Path(path).with_suffix(".json")


def _read_sidecar(side: Path) -> dict[str, Any]:
    """The checked fields of a scan's JSON sidecar: format, rig_name, head_names (tuple of str),
    grid_shapes (list of (rows, cols)), n_points (int or None), settings (dict), transform (4, 4)."""
    if not side.exists():
        raise InputError(f"{side}: scan sidecar not found (a scan is NAME.ply plus NAME.json)")
    meta = read_json(side, expect=dict)

    def field_error(name: str, expected: str) -> InputError:
        got = meta.get(name, None)
        shown = "missing" if name not in meta else f"got {_short(got)}"
        return InputError(f"{side}: field {name}: expected {expected}, {shown}")

    if meta.get("format") != SCAN_FORMAT:
        if "format" not in meta:
            raise field_error("format", repr(SCAN_FORMAT))
        raise InputError(f"{side}: not a scan sidecar (field format {_short(meta.get('format'))}, "
                         f"expected {SCAN_FORMAT!r})")
    rig_name = meta.get("rig_name")
    if not isinstance(rig_name, str):
        raise field_error("rig_name", "a string")
    names = meta.get("head_names")
    if not isinstance(names, list) or not all(isinstance(h, str) and h for h in names):
        raise field_error("head_names", "a list of head names (non-empty strings)")
    if len(set(names)) != len(names):
        raise field_error("head_names", "distinct head names")
    if len(names) > 256:
        raise field_error("head_names", "at most 256 heads (a point's head id is one byte)")
    shapes = meta.get("grid_shapes")
    if (not isinstance(shapes, list) or len(shapes) != len(names)
            or not all(isinstance(g, list) and len(g) == 2
                       and all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2**31 for v in g)
                       for g in shapes)):
        raise field_error("grid_shapes", f"a list of {len(names)} [rows, cols] pairs of integers >= 0 "
                                         f"(one per head in head_names)")
    cells = float(sum(r * c for r, c in shapes))
    check_memory(f"{side}: field grid_shapes", 4.0 * cells, f"range grids of {cells:.0f} samples")
    n_points = meta.get("n_points")
    if n_points is not None and (isinstance(n_points, bool) or not isinstance(n_points, int) or n_points < 0):
        raise field_error("n_points", "an integer >= 0")
    settings = meta.get("settings", {})
    if settings is None:
        settings = {}
    if not isinstance(settings, dict):
        raise field_error("settings", "an object ({...})")
    rig = settings.get("rig")
    if rig is not None and (not isinstance(rig, dict) or not isinstance(rig.get("heads", []), list)):
        raise InputError(f"{side}: field settings.rig: expected an object with a list of heads, got {_short(rig)}")
    tr = meta.get("transform")
    if tr is None:
        T = np.eye(4)
    else:
        ok = (isinstance(tr, list) and len(tr) == 4
              and all(isinstance(r, list) and len(r) == 4
                      and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in r) for r in tr))
        try:
            T = np.asarray(tr, dtype=np.float64) if ok else None
        except OverflowError:  # an integer beyond the float range
            T = None
        if T is None or not np.isfinite(T).all():
            raise field_error("transform", "a 4 x 4 list of finite numbers")
    return {"format": SCAN_FORMAT, "rig_name": rig_name, "head_names": tuple(names),
            "grid_shapes": [tuple(g) for g in shapes], "n_points": n_points, "settings": settings,
            "transform": T}


def _short(v: Any) -> str:
    """A value for an error message, at most 60 characters."""
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


def grid_normals_at(P: np.ndarray, shape: tuple[int, int], idx: np.ndarray, view_dirs: np.ndarray,
                    max_jump: float = 0.01, step: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Normals of a range grid at some of its samples, as scanner software computes them.

    P (R*C, 3) float grid points, row-major, NaN = void; ``shape`` (R, C); idx (k,)
    flat indices of valid samples; view_dirs (k, 3) ray directions (sensor -> point).
    Along rows and along columns the tangent is the central difference of the
    neighbours ``step`` samples away (falling back to ``step - 1`` ... 1 samples, then
    to a one-sided difference), skipping voids and neighbours further than
    ``max_jump`` (m) per sample of separation (a depth discontinuity). The normal is the
    cross product of the two tangents, oriented toward the sensor. No ground truth is used.
    Returns normals (k, 3) float64 unit and ok (k,) bool; where no tangent pair exists ok
    is False and the normal is ``-view_dir``.
    """
    R, C = shape
    idx = np.asarray(idx, dtype=np.int64)
    r, c = np.divmod(idx, C)
    # pad the grid with a void border ``step`` wide: neighbours need no bounds checks.
    # float32 relative to one grid point: the differences are mm-scale, 1e-7 m is plenty
    Cp = C + 2 * step
    P = np.asarray(P).reshape(R, C, 3)
    ref = np.asarray(P.reshape(-1, 3)[idx[0]], np.float64) if len(idx) else np.zeros(3)
    Pp = np.full(((R + 2 * step) * Cp, 3), np.nan, np.float32)
    Pp.reshape(R + 2 * step, Cp, 3)[step:step + R, step:step + C] = P - ref
    ip = (r + step) * Cp + (c + step)
    p0 = np.take(Pp, ip, axis=0)
    j2 = np.float32(max_jump * max_jump)

    def side(off: int) -> tuple[np.ndarray, np.ndarray]:
        """Neighbour ``step`` .. 1 samples away along flat offset ``off`` (else the centre); found mask."""
        q = np.take(Pp, ip + step * off, axis=0)
        d = q - p0
        found = np.einsum("ij,ij->i", d, d) < j2 * step * step  # NaN (void) -> False
        for s in range(step - 1, 0, -1):
            miss = np.flatnonzero(~found)
            if miss.size == 0:
                break
            nb = np.take(Pp, ip[miss] + s * off, axis=0)
            d = nb - p0[miss]
            ok = np.einsum("ij,ij->i", d, d) < j2 * s * s
            q[miss[ok]] = nb[ok]
            found[miss[ok]] = True
        q[~found] = p0[~found]
        return q, found

    tangents = []
    oks = []
    for off in (Cp, 1):  # down the grid's rows, along its columns
        fw, okf = side(off)
        bw, okb = side(-off)
        tangents.append(fw - bw)
        oks.append(okf | okb)
    n = np.cross(tangents[1], tangents[0]).astype(np.float64)
    norm = np.sqrt(np.einsum("ij,ij->i", n, n))
    ok = oks[0] & oks[1] & (norm > 0)
    vd = np.asarray(view_dirs, dtype=np.float64)
    vd = vd / np.sqrt(np.einsum("ij,ij->i", vd, vd))[:, None]
    n = n / np.where(norm > 0, norm, 1.0)[:, None]
    n *= np.where(np.einsum("ij,ij->i", n, vd) > 0, -1.0, 1.0)[:, None]
    n[~ok] = -vd[~ok]
    return n, ok


def estimate_grid_normals(P: np.ndarray, view_dirs: np.ndarray, max_jump: float = 0.01,
                          step: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """:func:`grid_normals_at` over a whole grid: P (R, C, 3) NaN = void, view_dirs
    (R, C, 3) or (3,). Returns normals (R, C, 3) (NaN at voids) and ok (R, C) bool."""
    P = np.asarray(P, dtype=np.float64)
    R, C = P.shape[:2]
    flat = P.reshape(-1, 3)
    idx = np.flatnonzero(np.isfinite(flat[:, 0]))
    vd = np.broadcast_to(np.asarray(view_dirs, dtype=np.float64), P.shape).reshape(-1, 3)[idx]
    n, ok = grid_normals_at(flat, (R, C), idx, vd, max_jump, step)
    out = np.full_like(flat, np.nan)
    out[idx] = n
    okg = np.zeros(R * C, bool)
    okg[idx] = ok
    return out.reshape(R, C, 3), okg.reshape(R, C)
