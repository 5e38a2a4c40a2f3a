"""Inputs the benchmarks keep between runs (data sets, templates, models), keyed on what made them.

Every cached input lives in its own folder ``ROOT/KIND-DIGEST``: ROOT is ``$SCAPE_BENCH_CACHE``
(default ``/tmp/scape_bench_cache``), KIND names what it holds (``data``, ``template``,
``model``) and DIGEST is a blake2b digest of the key: the JSON (sorted keys) of the settings that
made it together with the versions that decide its content (the scape-testbed package,
``scape_core.__version__``; for generated data sets also ``anny.__version__`` and the anny
topology). The key is written inside as ``cache_key.json``, last, and the folder is reused only
when that file holds exactly the expected key: other settings give another folder, and a folder
whose ``cache_key.json`` is missing, unreadable or different is rebuilt. A folder is built in a
temporary sibling (``.KIND-DIGEST.part-*``) and renamed into place, so an interrupted build
leaves nothing a later run would reuse. A reused folder is announced with one line naming it and
its settings. ``--no-cache`` (:func:`add_cache_arg`) builds afresh into a temporary folder that
is removed when the process exits, and reads nothing from the cache.

Delete ROOT (or a ``KIND-*`` folder in it) to drop the caches; nothing else refers to them.
"""

from __future__ import annotations

import argparse
import atexit
import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

ENV = "SCAPE_BENCH_CACHE"
DEFAULT_ROOT = Path("/tmp/scape_bench_cache")
KEY_FILE = "cache_key.json"
#: the generated data sets' settings besides their sizes (scape_sim.subjects.generate_datasets's defaults)
DATASET_SEED, DATASET_TISSUE, DATASET_STANCE_JITTER = 0, 1.0, 5.0


def default_root() -> Path:
    """``$SCAPE_BENCH_CACHE`` when set (and not empty), else ``/tmp/scape_bench_cache``."""
    return Path(os.environ.get(ENV) or DEFAULT_ROOT)


def package_versions() -> dict[str, str]:
    """The versions every cached input depends on: the scape-testbed package's."""
    import scape_core

    return {"scape_core": scape_core.__version__}


def make_key(kind: str, settings: dict, versions: dict | None = None) -> dict:
    """The full key of a cached input: ``{"kind", "settings", "versions"}`` in plain JSON form
    (tuples become lists), the package version always among the versions. Raises TypeError when
    the settings are not JSON data (a key must not depend on an object's repr)."""
    if not re.fullmatch(r"[a-z][a-z0-9_]*", kind):
        raise ValueError(f"cache kind must be a lower-case name ([a-z][a-z0-9_]*), got {kind!r}")
    if not isinstance(settings, dict):
        raise TypeError(f"cache settings must be a dict, got {type(settings).__name__}")
    key = {"kind": kind, "settings": settings, "versions": {**package_versions(), **(versions or {})}}
    return json.loads(json.dumps(key, sort_keys=True, allow_nan=False))


def digest(obj: Any, size: int = 10) -> str:
    """Hex blake2b digest (``size`` bytes) of the JSON of ``obj`` with sorted keys."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.blake2b(text.encode(), digest_size=size).hexdigest()


def folder_for(key: dict, root: Path | None = None) -> Path:
    """``ROOT/KIND-DIGEST`` for a key from :func:`make_key`."""
    return Path(root if root is not None else default_root()) / f"{key['kind']}-{digest(key)}"


def holds(folder: Path, key: dict) -> bool:
    """Whether ``folder`` is a finished cache entry of exactly ``key`` (its ``cache_key.json``)."""
    try:
        return json.loads((Path(folder) / KEY_FILE).read_text()) == key
    except (OSError, ValueError):
        return False


def _write_key(folder: Path, key: dict) -> None:
    (folder / KEY_FILE).write_text(json.dumps(key, indent=1, sort_keys=True) + "\n")


def _remove(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)


def _build_into(folder: Path, key: dict, build: Callable[[Path], None]) -> None:
    """``build(folder)`` then the key file; on any failure (KeyboardInterrupt too) the folder goes."""
    try:
        build(folder)
        _write_key(folder, key)
    except BaseException:
        _remove(folder)
        raise


def cached(kind: str, settings: dict, build: Callable[[Path], None], root: Path | None = None, *,
           versions: dict | None = None, fresh: bool = False, announce: bool = True) -> Path:
    """The folder holding the input ``kind`` made with ``settings``: reused from ``ROOT/KIND-DIGEST``
    when its ``cache_key.json`` matches, else made by ``build(folder)`` (which fills an existing
    empty folder) in a temporary sibling and renamed into place.

    ``versions``: what else decides the content, besides the package version (e.g. ``{"anny":
    "0.6.2"}``). ``fresh`` (``--no-cache``): build into a new temporary folder, removed at exit,
    and leave the cache alone. ``announce``: print one line when a cached folder is reused.
    A folder under the entry's name without the matching key (half-deleted, another key's
    collision, written by hand) is replaced.
    """
    key = make_key(kind, settings, versions)
    if fresh:
        folder = Path(tempfile.mkdtemp(prefix=f"scape_bench_{kind}-"))
        atexit.register(_remove, folder)
        _build_into(folder, key, build)
        return folder
    folder = folder_for(key, root)
    if holds(folder, key):
        if announce:
            print(f"cache: reusing {folder} ({kind}: {json.dumps(key['settings'], sort_keys=True)}; "
                  f"{json.dumps(key['versions'], sort_keys=True)})", flush=True)
        return folder
    folder.parent.mkdir(parents=True, exist_ok=True)
    part = Path(tempfile.mkdtemp(prefix=f".{folder.name}.part-", dir=folder.parent))
    _build_into(part, key, build)
    try:
        if folder.exists() or folder.is_symlink():
            if holds(folder, key):           # another run finished the same entry meanwhile
                _remove(part)
                return folder
            stale = Path(tempfile.mkdtemp(prefix=f".{folder.name}.stale-", dir=folder.parent))
            os.replace(folder, stale / "old")  # out of the way first: never a mix of old and new
            _remove(stale)
        os.rename(part, folder)
    except OSError:
        if holds(folder, key):               # lost a race to a run that built the same entry
            _remove(part)
            return folder
        _remove(part)
        raise
    return folder


def dataset(poses: int, bodies: int, *, seed: int = DATASET_SEED, tissue: float = DATASET_TISSUE,
            stance_jitter: float = DATASET_STANCE_JITTER, population: str = "survey", fresh: bool = False,
            root: Path | None = None) -> Path:
    """The generated pose and body data sets (:func:`scape_sim.subjects.generate_datasets`) of
    ``poses`` poses and ``bodies`` people, keyed on every argument of the generation and on the
    anny version and topology (``data-DIGEST``; the data set's files at the folder's top level)."""
    import anny

    from scape_sim.subjects import ANNY_TOPOLOGY, generate_datasets

    settings = {"generator": "scape_sim.subjects.generate_datasets", "poses": int(poses), "bodies": int(bodies),
                "seed": int(seed), "tissue": float(tissue), "stance_jitter": float(stance_jitter),
                "population": str(population)}

    def build(folder: Path) -> None:
        generate_datasets(folder, n_poses=settings["poses"], n_bodies=settings["bodies"], seed=settings["seed"],
                          tissue=settings["tissue"], stance_jitter=settings["stance_jitter"],
                          population=settings["population"])

    return cached("data", settings, build, root, fresh=fresh,
                  versions={"anny": str(anny.__version__), "anny_topology": ANNY_TOPOLOGY})


def key_of(folder: Path) -> dict | None:
    """The key a cache folder (or a ``--no-cache`` one) was made with, None for any other folder
    (a data set the user names with ``--data``: what made it is not known here)."""
    try:
        key = json.loads((Path(folder) / KEY_FILE).read_text())
    except (OSError, ValueError):
        return None
    return key if isinstance(key, dict) and {"kind", "settings", "versions"} <= key.keys() else None


def add_cache_arg(ap: argparse.ArgumentParser) -> None:
    """``--no-cache``: build every input afresh in a temporary folder (the cache is neither read nor written)."""
    ap.add_argument("--no-cache", action="store_true",
                    help=f"Build the generated inputs afresh in a temporary folder instead of reusing (and "
                         f"filling) the keyed cache under ${ENV} (default {DEFAULT_ROOT}).")
