"""Mitsuba variants: which one the scanner uses, and whether it can cast a ray here.

A wrong libLLVM aborts the whole process at Mitsuba's first ray cast, uncatchably, so a variant
is probed in a *subprocess* before it is used (:func:`probe_mitsuba_variant`), and the result is
cached on disk under a key of everything that decides it (:func:`probe_cache_path`). The variant
is chosen by :func:`requested_variant` (``--variant``, the scenario key, ``SCAPE_MITSUBA_VARIANT``)
and resolved by :func:`mitsuba_variant` (``auto``: :func:`auto_mitsuba_variant`).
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

from scape_core.errors import InputError

log = logging.getLogger(__name__)

_LLVM_CANDIDATES = (
    "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1",
    "/usr/lib/x86_64-linux-gnu/libLLVM-19.so.1",
    "/usr/lib/x86_64-linux-gnu/libLLVM-19.so",
    "/usr/lib/llvm-19/lib/libLLVM.so.1",
    "/usr/lib/llvm-19/lib/libLLVM-19.so",
)


def set_llvm_path() -> None:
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
    set_llvm_path()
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
    return auto_mitsuba_variant()


def auto_mitsuba_variant() -> str | None:
    """``auto``: cuda_ad_rgb when a GPU is present and its probe passes, else llvm_ad_rgb when
    its probe passes, else None."""
    if not _mitsuba_installed():
        return None
    for v in (("cuda_ad_rgb",) if _has_gpu() else ()) + ("llvm_ad_rgb",):
        if probe_mitsuba_variant(v):
            return v
    return None
