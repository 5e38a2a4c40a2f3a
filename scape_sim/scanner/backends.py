"""Ray-casting backends behind one interface.

Every backend answers the same two questions about a fixed triangle scene:

* :meth:`Backend.cast` -- first hit of each ray: ``(t, face_id, bary_uv)``;
* :meth:`Backend.occluded` -- whether anything lies on each segment (shadow rays).

The accelerated (float32) first-hit search is the backend's own; the hit is then
*refined in float64* on the face the backend found (exact ray/plane intersection,
Moeller-Trumbore), so that every backend returns the same distances to ~1e-9 m
and the same barycentric coordinates whenever it finds the same face.

Backends, fastest first on a 2-core CPU (see ``benchmarks/bench_scanner.py``):

``mitsuba``  Mitsuba 3 ``cuda_ad_rgb`` on a GPU, else ``llvm_ad_rgb`` on the CPU (or the
             variant chosen: :func:`mitsuba_variant`, ``SCAPE_MITSUBA_VARIANT``). The LLVM
             variant needs libLLVM (19 here); a wrong libLLVM aborts the whole process at
             the first ray cast, uncatchably, so it is probed in a *subprocess* before it
             is used in this one (the result cached on disk: :func:`probe_mitsuba_variant`).
``open3d``   ``open3d.t.geometry.RaycastingScene`` (Embree inside).
``embreex``  Embree through ``trimesh.ray.ray_pyembree.RayMeshIntersector.intersects_first``.

:func:`available_backends` lists those that work here, :func:`default_backend_name`
picks the fastest (stopping at the first that works), :func:`make_backend` builds one (``name=None`` -> default, with a
fallback chain when a named one is unavailable only if ``strict=False``).
"""

from __future__ import annotations

import functools
import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from scape_core.errors import InputError

log = logging.getLogger(__name__)

BACKEND_ORDER = ("mitsuba", "open3d", "embreex")
"""Default preference, fastest first (measured, see docs/scanner.md)."""

_LLVM_CANDIDATES = (
    "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1",
    "/usr/lib/x86_64-linux-gnu/libLLVM-19.so.1",
    "/usr/lib/x86_64-linux-gnu/libLLVM-19.so",
    "/usr/lib/llvm-19/lib/libLLVM.so.1",
    "/usr/lib/llvm-19/lib/libLLVM-19.so",
)


def _set_llvm_path() -> None:
    """Point Dr.Jit at libLLVM 19 if the user has not chosen one."""
    if os.environ.get("DRJIT_LIBLLVM_PATH"):
        return
    for cand in _LLVM_CANDIDATES:
        if Path(cand).exists():
            os.environ["DRJIT_LIBLLVM_PATH"] = cand
            return


_PROBE_SCRIPT = r"""
import sys
import numpy as np
import drjit as dr
import mitsuba as mi
mi.set_variant(sys.argv[1])
m = mi.Mesh("probe", 3, 1, has_vertex_normals=False, has_vertex_texcoords=False)
p = mi.traverse(m)
p["vertex_positions"] = type(p["vertex_positions"])(np.array([0, 0, 0, 1, 0, 0, 0, 1, 0], np.float32))
p["faces"] = type(p["faces"])(np.array([0, 1, 2], np.uint32))
p.update()
s = mi.load_dict({"type": "scene", "m": m})
r = mi.Ray3f(mi.Point3f(0.2, 0.2, 1.0), mi.Vector3f(0.0, 0.0, -1.0))
pi = s.ray_intersect_preliminary(r)
dr.eval(pi.t)
t = float(np.asarray(pi.t).ravel()[0])
assert abs(t - 1.0) < 1e-5, t
print("ok", t)
"""

VARIANTS = ("cuda_ad_rgb", "llvm_ad_rgb", "scalar_rgb")
"""The Mitsuba variants the scanner can cast rays with (``scalar_rgb``: one ray per call, slow)."""

VARIANT_ENV = "SCAPE_MITSUBA_VARIANT"
"""Environment variable choosing the variant when the option / scenario key says ``auto``."""

NO_PROBE_CACHE_ENV = "SCAPE_NO_PROBE_CACHE"
"""Set to 1 to probe in a subprocess every time (no on-disk cache of the probe's result)."""

_PROBE_REASONS: dict[str, str] = {}


def _has_gpu() -> bool:
    return shutil.which("nvidia-smi") is not None or Path("/dev/nvidia0").exists()


def probe_cache_path() -> Path:
    """Where probe results are cached: ``$XDG_CACHE_HOME/scape-testbed/mitsuba_probe.json``
    (``~/.cache/...`` without XDG_CACHE_HOME)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "scape-testbed" / "mitsuba_probe.json"


def _stamp(path: str | os.PathLike | None) -> list | None:
    """[resolved path, size, mtime_ns] of a file, or None when there is none."""
    if not path:
        return None
    try:
        real = os.path.realpath(path)
        st = os.stat(real)
    except OSError:
        return None
    return [real, st.st_size, st.st_mtime_ns]


def _probe_key(variant: str) -> dict:
    """Everything that decides whether ``variant`` casts a ray in a fresh process here: a
    cached result is reused only when every field is the same."""
    import hashlib
    import importlib.util
    import platform
    from importlib import metadata

    def dist(name: str) -> list:
        try:
            version = metadata.version(name)
        except metadata.PackageNotFoundError:
            version = None
        try:
            spec = importlib.util.find_spec(name)
            origin = spec.origin if spec else None
        except (ImportError, ValueError):
            origin = None
        return [version, _stamp(origin)]

    try:
        with open("/proc/driver/nvidia/version") as fh:
            driver = fh.readline().strip()
    except OSError:
        driver = None
    llvm = os.environ.get("DRJIT_LIBLLVM_PATH")
    return {
        "variant": variant,
        "probe": hashlib.sha256(_PROBE_SCRIPT.encode()).hexdigest()[:16],
        "mitsuba": dist("mitsuba"),
        "drjit": dist("drjit"),
        "python": [sys.executable, sys.version],
        "libllvm": [llvm, _stamp(llvm)],
        "ld_library_path": os.environ.get("LD_LIBRARY_PATH"),
        "gpu": [_has_gpu(), driver, os.environ.get("CUDA_VISIBLE_DEVICES")],
        "host": [platform.node(), platform.machine()],
    }


def _read_probe_cache(path: Path) -> list:
    try:
        data = json.loads(path.read_text())
        entries = data["entries"] if data.get("format") == 1 else []
        return [e for e in entries if isinstance(e, dict) and isinstance(e.get("key"), dict)
                and isinstance(e.get("ok"), bool)]
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        return []  # missing or corrupt: probe again (and rewrite it)


def _write_probe_cache(path: Path, key: dict, ok: bool, reason: str) -> None:
    import tempfile

    same = (key["variant"], key["python"], key["host"])
    entries = [e for e in _read_probe_cache(path)
               if (e["key"].get("variant"), e["key"].get("python"), e["key"].get("host")) != same]
    entries = entries[-31:] + [{"key": key, "ok": ok, "reason": reason}]
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".mitsuba_probe.", suffix=".part", dir=path.parent)
        with os.fdopen(fd, "w") as fh:
            json.dump({"format": 1, "entries": entries}, fh, indent=1)
        os.replace(tmp, path)
    except OSError as exc:  # a read-only home: the probe simply is not cached
        log.info("mitsuba probe cache %s not written: %s", path, exc)
        try:
            os.unlink(tmp)
        except (OSError, NameError):
            pass


def _run_probe(variant: str, timeout: float) -> tuple[bool | None, str]:
    """(ok, reason) of the subprocess probe; ok None when it timed out or could not start
    (not a verdict on the variant: never cached)."""
    try:
        res = subprocess.run([sys.executable, "-c", _PROBE_SCRIPT, variant], capture_output=True,
                             text=True, timeout=timeout, env=dict(os.environ))
    except (subprocess.TimeoutExpired, OSError) as exc:
        return None, f"{type(exc).__name__}: {exc}"
    if res.returncode == 0 and res.stdout.startswith("ok"):
        return True, "ok"
    tail = res.stderr.strip().splitlines()
    return False, f"probe subprocess exited with {res.returncode}" + (f": {tail[-1][-300:]}" if tail else "")


@functools.lru_cache(maxsize=None)
def probe_mitsuba_variant(variant: str, timeout: float = 120.0) -> bool:
    """True when Mitsuba ``variant`` can cast a ray; probed in a subprocess (a wrong libLLVM
    aborts the process that casts), once per process, its result cached on disk
    (:func:`probe_cache_path`) under a key of everything that decides it (:func:`_probe_key`).
    :func:`probe_reason` says why a probe failed.

    Set ``SCAPE_NO_MITSUBA=1`` to skip Mitsuba entirely, ``SCAPE_NO_PROBE_CACHE=1`` to probe
    without the disk cache.
    """
    if os.environ.get("SCAPE_NO_MITSUBA"):
        _PROBE_REASONS[variant] = "SCAPE_NO_MITSUBA is set"
        return False
    _set_llvm_path()
    use_cache = not os.environ.get(NO_PROBE_CACHE_ENV)
    key = _probe_key(variant)
    path = probe_cache_path()
    if use_cache:
        for e in _read_probe_cache(path):
            if e["key"] == key:
                _PROBE_REASONS[variant] = str(e.get("reason", "")) + " (cached result; see docs/scanner.md)"
                log.debug("mitsuba %s probe: cached %s", variant, e["ok"])
                return e["ok"]
    ok, reason = _run_probe(variant, timeout)
    _PROBE_REASONS[variant] = reason
    if not ok:
        log.info("mitsuba %s probe failed: %s", variant, reason)
    if use_cache and ok is not None:
        _write_probe_cache(path, key, ok, reason)
    return bool(ok)


def probe_reason(variant: str) -> str:
    """Why the last probe of ``variant`` in this process passed or failed (``"ok"`` on a pass)."""
    return _PROBE_REASONS.get(variant, "probe failed")


def requested_variant(variant: str | None = None) -> str:
    """The variant asked for: ``variant`` (the ``--variant`` option or the scenario's
    ``[scan] variant``) unless it is None or ``auto``, else ``$SCAPE_MITSUBA_VARIANT``, else
    ``auto``. InputError for a name outside ``auto`` + :data:`VARIANTS`."""
    for source, v in (("mitsuba variant", variant), (VARIANT_ENV, os.environ.get(VARIANT_ENV))):
        v = (v or "").strip()
        if not v:
            continue
        if v != "auto" and v not in VARIANTS:
            raise InputError(f"{source} {v!r} is not one the scanner supports (allowed: auto, {', '.join(VARIANTS)})")
        if v != "auto":
            return v
    return "auto"


def _mitsuba_installed() -> bool:
    try:
        import importlib.util

        return importlib.util.find_spec("mitsuba") is not None
    except Exception:
        return False


def mitsuba_variant(variant: str | None = None) -> str | None:
    """The Mitsuba variant the scanner uses here, or None when Mitsuba is unusable.

    ``variant`` None or ``auto`` (and no ``$SCAPE_MITSUBA_VARIANT``): ``cuda_ad_rgb`` when a
    GPU is present and its probe passes, else ``llvm_ad_rgb`` when its probe passes, else
    None. An explicitly chosen variant (see :func:`requested_variant`) is returned when its
    probe passes; otherwise InputError naming the variant and the probe's reason.
    """
    req = requested_variant(variant)
    if req != "auto":
        if not _mitsuba_installed():
            raise InputError(f"mitsuba variant {req!r} requested, but mitsuba is not installed")
        if not probe_mitsuba_variant(req):
            raise InputError(f"mitsuba variant {req!r} does not work here: {probe_reason(req)} "
                             "(see docs/scanner.md, 'Backends')")
        return req
    return _auto_mitsuba_variant()


def _auto_mitsuba_variant() -> str | None:
    """``auto``: cuda_ad_rgb when a GPU is present and its probe passes, else llvm_ad_rgb when
    its probe passes, else None."""
    if not _mitsuba_installed():
        return None
    for v in (("cuda_ad_rgb",) if _has_gpu() else ()) + ("llvm_ad_rgb",):
        if probe_mitsuba_variant(v):
            return v
    return None


def _module_ok(name: str) -> bool:
    try:
        __import__(name)
        return True
    except Exception:
        return False


@functools.lru_cache(maxsize=None)
def available_backends() -> tuple[str, ...]:
    """Names of the backends that work in this environment, fastest first (imports each one;
    Mitsuba counts when its automatic variant works)."""
    return tuple(b for b in BACKEND_ORDER if _backend_works(b, None, listing=True))


def _backend_works(name: str, variant: str | None = None, listing: bool = False) -> bool:
    """Whether backend ``name`` works here; for ``mitsuba``, with ``variant`` (InputError when an
    explicitly chosen variant fails its probe), or when ``listing``, with the automatic rule
    whatever was chosen."""
    if name == "mitsuba":
        return (_auto_mitsuba_variant() if listing else mitsuba_variant(variant)) is not None
    return _module_ok(name)


def default_backend_name(variant: str | None = None) -> str:
    """The fastest backend that works (``BACKEND_ORDER``, checked in order, stopping at the first:
    open3d and embreex are not even imported when Mitsuba works); InputError if none works.
    An explicitly chosen Mitsuba ``variant`` (:func:`requested_variant`) means Mitsuba, and
    InputError when that variant fails its probe."""
    if requested_variant(variant) != "auto":
        mitsuba_variant(variant)  # raises with the probe's reason
        return "mitsuba"
    for name in BACKEND_ORDER:
        if _backend_works(name):
            return name
    raise InputError("no ray-casting backend available (install mitsuba, open3d or embreex)")


def refine_hits(V: np.ndarray, F: np.ndarray, origins: np.ndarray, dirs: np.ndarray,
                face_id: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact float64 ray/triangle-plane intersection on the faces a backend found.

    V (n, 3) float64, F (m, 3) int; origins, dirs (k, 3) (dirs need not be unit);
    face_id (k,) int, -1 for a miss. Returns t (k,) float64 in units of ``|dir|``
    (inf for a miss) and bary_uv (k, 2) float64 (NaN for a miss) with
    ``p = (1-u-v) V[F[f,0]] + u V[F[f,1]] + v V[F[f,2]]`` (Moeller-Trumbore).
    """
    k = face_id.shape[0]
    t = np.full(k, np.inf)
    uv = np.full((k, 2), np.nan)
    hit = np.flatnonzero(face_id >= 0)
    if hit.size == 0:
        return t, uv
    tri = F[face_id[hit]]
    v0 = np.ascontiguousarray(V[tri[:, 0]].T)
    e1 = np.ascontiguousarray(V[tri[:, 1]].T) - v0
    e2 = np.ascontiguousarray(V[tri[:, 2]].T) - v0
    o = np.ascontiguousarray(np.asarray(origins, np.float64)[hit].T)
    d = np.ascontiguousarray(np.asarray(dirs, np.float64)[hit].T)
    px = d[1] * e2[2] - d[2] * e2[1]
    py = d[2] * e2[0] - d[0] * e2[2]
    pz = d[0] * e2[1] - d[1] * e2[0]
    det = e1[0] * px + e1[1] * py + e1[2] * pz
    inv = 1.0 / np.where(det == 0.0, 1e-300, det)
    s = o - v0
    u = (s[0] * px + s[1] * py + s[2] * pz) * inv
    qx = s[1] * e1[2] - s[2] * e1[1]
    qy = s[2] * e1[0] - s[0] * e1[2]
    qz = s[0] * e1[1] - s[1] * e1[0]
    t[hit] = (e2[0] * qx + e2[1] * qy + e2[2] * qz) * inv
    uv[hit, 0] = u
    uv[hit, 1] = (d[0] * qx + d[1] * qy + d[2] * qz) * inv
    return t, uv


class Backend:
    """A triangle scene that casts rays.

    Subclasses implement the two accelerated primitives over packed float32 rays
    ``(k, 6) = [ox, oy, oz, dx, dy, dz]``: :meth:`first_faces` (unit directions; face id
    of the first hit) and :meth:`occluded_rays` (the direction is the whole segment;
    is anything hit for s in (0, 1)). :meth:`cast` and :meth:`occluded` are the
    float64 conveniences on top (the scanner packs its own rays, to skip the copies).
    """

    name = "base"

    def __init__(self, V: np.ndarray, F: np.ndarray):
        self.V = np.ascontiguousarray(V, dtype=np.float64)
        self.F = np.ascontiguousarray(F, dtype=np.int64)
        if self.F.shape[0] == 0:
            raise InputError("ray-casting scene has no triangles")

    # -- accelerated primitives ------------------------------------------------------
    def first_faces(self, rays: np.ndarray) -> np.ndarray:
        """Face id (k,) int64 of the first hit of each ray (-1 = miss); rays (k, 6) float32, unit dirs."""
        if len(rays) == 0:  # an empty batch crashes Dr.Jit uncatchably: never send one
            return np.zeros(0, np.int64)
        return self._first_faces(np.ascontiguousarray(rays, np.float32))

    def occluded_rays(self, rays: np.ndarray) -> np.ndarray:
        """(k,) bool: a hit at ``o + s * seg``, s in (0, 1); rays (k, 6) float32 ``[o, seg]``."""
        if len(rays) == 0:
            return np.zeros(0, bool)
        return np.asarray(self._occluded_rays(np.ascontiguousarray(rays, np.float32)), dtype=bool)

    # -- to implement by each backend ------------------------------------------------
    def _first_faces(self, rays: np.ndarray) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def _occluded_rays(self, rays: np.ndarray) -> np.ndarray:
        """Default: first hits along the normalised segment, refined in float64."""
        seg = rays[:, 3:].astype(np.float64)
        dist = np.sqrt(np.einsum("ij,ij->i", seg, seg))
        d = seg / np.maximum(dist, 1e-30)[:, None]
        unit = np.concatenate([rays[:, :3], d.astype(np.float32)], axis=1)
        f = self._first_faces(unit)
        t, _ = refine_hits(self.V, self.F, rays[:, :3], d, f)
        return t < dist * (1 - 1e-6)

    # -- public --------------------------------------------------------------------
    def cast(self, origins: np.ndarray, dirs: np.ndarray, unit: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First hit of every ray.

        origins, dirs (k, 3) float (metres); dirs are normalised here unless the caller
        says they are ``unit``. Returns ``t`` (k,) float64 metres along the unit direction
        (inf = miss), ``face_id`` (k,) int64 (-1 = miss) and ``bary_uv`` (k, 2) float64
        (NaN = miss), the hit being ``(1-u-v) A + u B + v C`` of triangle ``F[face_id]``.
        The accelerator finds the face in float32; t and uv are then refined in float64
        on that face (exact, and identical across backends that find the same face).
        """
        origins = np.asarray(origins, dtype=np.float64)
        dirs = np.asarray(dirs, dtype=np.float64)
        if not unit:
            dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        if origins.shape[0] == 0:
            return np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 2))
        rays = np.empty((len(origins), 6), np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = dirs
        f = self.first_faces(rays)
        t, uv = refine_hits(self.V, self.F, origins, dirs, f)
        bad = ~(t > 0)  # a hit behind the origin is a miss
        if bad.any():
            t[bad] = np.inf
            uv[bad] = np.nan
            f = f.copy()
            f[bad] = -1
        return t, f, uv

    def occluded(self, origins: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """Whether the open segment from each origin to its target hits the scene.

        origins, targets (k, 3) float metres; callers offset origins off the surface.
        Returns (k,) bool.
        """
        if len(origins) == 0:
            return np.zeros(0, bool)
        rays = np.empty((len(origins), 6), np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = np.asarray(targets, np.float64) - np.asarray(origins, np.float64)
        return np.asarray(self.occluded_rays(rays), dtype=bool)


class EmbreexBackend(Backend):
    """Embree through trimesh (``RayMeshIntersector.intersects_first``)."""

    name = "embreex"

    def __init__(self, V, F):
        super().__init__(V, F)
        import trimesh
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        mesh = trimesh.Trimesh(self.V, self.F, process=False, validate=False)
        self._rmi = RayMeshIntersector(mesh)

    def _first_faces(self, rays):
        return np.asarray(self._rmi.intersects_first(rays[:, :3], rays[:, 3:]), dtype=np.int64)


class Open3DBackend(Backend):
    """``open3d.t.geometry.RaycastingScene``."""

    name = "open3d"

    def __init__(self, V, F):
        super().__init__(V, F)
        import open3d as o3d

        self._o3c = o3d.core
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(self.V.astype(np.float32)),
                                  o3d.core.Tensor(self.F.astype(np.uint32)))

    def _first_faces(self, rays):
        ans = self._scene.cast_rays(self._o3c.Tensor.from_numpy(np.ascontiguousarray(rays, np.float32)))
        f = ans["primitive_ids"].numpy().astype(np.int64)
        f[f == 4294967295] = -1
        return f

    def _occluded_rays(self, rays):
        # directions need not be unit: t is in units of |seg|, so tfar < 1 ends at the target.
        r = self._o3c.Tensor.from_numpy(np.ascontiguousarray(rays, np.float32))
        return self._scene.test_occlusions(r, tnear=0.0, tfar=1.0 - 1e-6).numpy()


class MitsubaBackend(Backend):
    """Mitsuba 3 (``cuda_ad_rgb`` / ``llvm_ad_rgb``, or ``scalar_rgb`` one ray per call), after a
    subprocess probe; ``variant`` as in :func:`mitsuba_variant` (None: automatic)."""

    name = "mitsuba"

    def __init__(self, V, F, variant: str | None = None):
        super().__init__(V, F)
        chosen = mitsuba_variant(variant)
        if chosen is None:
            raise InputError("mitsuba backend unavailable here (probe failed; see docs/scanner.md)")
        _set_llvm_path()
        import drjit as dr
        import mitsuba as mi

        if mi.variant() != chosen:
            mi.set_variant(chosen)
        self.variant = chosen
        self._scalar = chosen.startswith("scalar")
        self._dr, self._mi = dr, mi
        mesh = mi.Mesh("scene", self.V.shape[0], self.F.shape[0], has_vertex_normals=False,
                       has_vertex_texcoords=False)
        p = mi.traverse(mesh)
        p["vertex_positions"] = type(p["vertex_positions"])(self.V.astype(np.float32).ravel())
        p["faces"] = type(p["faces"])(self.F.astype(np.uint32).ravel())
        p.update()
        self._scene = mi.load_dict({"type": "scene", "m": mesh})

    def _ray(self, rays, maxt=None):
        mi = self._mi
        c = np.ascontiguousarray(np.asarray(rays, np.float32).T)
        o = mi.Point3f(c[0], c[1], c[2])
        d = mi.Vector3f(c[3], c[4], c[5])
        if maxt is None:
            return mi.Ray3f(o, d)
        return mi.Ray3f(o, d, mi.Float(maxt), mi.Float(0.0), [])

    def _first_faces(self, rays):
        if self._scalar:
            return self._first_faces_scalar(rays)
        pi = self._scene.ray_intersect_preliminary(self._ray(rays), coherent=True)
        t, f = pi.t, pi.prim_index
        self._dr.eval(t, f)
        t = t.numpy()
        f = f.numpy().astype(np.int64)
        f[~np.isfinite(t)] = -1
        return f

    def _first_faces_scalar(self, rays):
        mi, scene = self._mi, self._scene
        out = np.full(len(rays), -1, np.int64)
        for i, r in enumerate(rays.tolist()):
            pi = scene.ray_intersect_preliminary(mi.Ray3f(mi.Point3f(r[0], r[1], r[2]),
                                                          mi.Vector3f(r[3], r[4], r[5])))
            if pi.t < float("inf"):
                out[i] = pi.prim_index
        return out

    def _occluded_rays(self, rays):
        if self._scalar:
            mi, scene = self._mi, self._scene
            maxt = float(np.float32(1.0 - 1e-6))
            return np.array([scene.ray_test(mi.Ray3f(mi.Point3f(r[0], r[1], r[2]), mi.Vector3f(r[3], r[4], r[5]),
                                                     maxt, 0.0, [])) for r in rays.tolist()], dtype=bool)
        # Mitsuba's maxt is in units of |d|: pass the segment as the direction, maxt < 1
        hit = self._scene.ray_test(self._ray(rays, np.full(len(rays), 1.0 - 1e-6, np.float32)))
        self._dr.eval(hit)
        return hit.numpy()


_CLASSES = {"mitsuba": MitsubaBackend, "open3d": Open3DBackend, "embreex": EmbreexBackend}


def make_backend(name: str | None, V: np.ndarray, F: np.ndarray, strict: bool = True,
                 variant: str | None = None) -> Backend:
    """Build backend ``name`` (None = :func:`default_backend_name`) on the scene (V, F).

    A named backend that is unavailable raises InputError when ``strict``, else the
    next available one in ``BACKEND_ORDER`` is used (the returned object's ``name``
    says which one runs). ``variant`` is Mitsuba's (:func:`mitsuba_variant`; ignored by the
    other backends); one chosen explicitly that fails its probe is an InputError, never a
    fallback. The other backends are only imported when the first choice fails.
    """
    if name is not None and name not in _CLASSES:
        raise InputError(f"unknown backend {name!r} (allowed: {', '.join(BACKEND_ORDER)})")
    if name is None:
        chain, more = [default_backend_name(variant)], True
    elif _backend_works(name, variant):
        chain, more = [name], not strict
    elif strict:
        avail = available_backends()
        raise InputError(f"backend {name!r} is not available here (available: {', '.join(avail) or 'none'})")
    else:
        chain, more = [], True
    errors = []
    i = 0
    while True:
        if i == len(chain) and more:  # the first choice failed: now look at the others
            chain += [b for b in available_backends() if b not in chain]
            more = False
        if i == len(chain):
            break
        b = chain[i]
        i += 1
        try:
            return _CLASSES[b](V, F, variant=variant) if b == "mitsuba" else _CLASSES[b](V, F)
        except InputError:
            raise
        except Exception as exc:  # a backend that imports but fails: try the next one
            errors.append(f"{b}: {exc}")
            log.warning("backend %s failed (%s); falling back", b, exc)
    raise InputError("no ray-casting backend could be built (" + "; ".join(errors) + ")")
