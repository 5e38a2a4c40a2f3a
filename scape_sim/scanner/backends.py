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
import logging

import numpy as np

from scape_core.errors import InputError

from scape_sim.scanner.variants import (
    auto_mitsuba_variant,
    mitsuba_variant,
    requested_variant,
    set_llvm_path,
)

log = logging.getLogger(__name__)

BACKEND_ORDER = ("mitsuba", "open3d", "embreex")
"""Default preference, fastest first (measured, see docs/scanner.md)."""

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
        return (auto_mitsuba_variant() if listing else mitsuba_variant(variant)) is not None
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
        set_llvm_path()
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
        #: data other modules derive from this scene and keep with it (the Dr.Jit face tables)
        self.derived: dict = {}

    @property
    def mi(self):
        """The mitsuba module, with this backend's variant set."""
        return self._mi

    @property
    def scene(self):
        """The Mitsuba scene of (V, F)."""
        return self._scene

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
