"""The report's building blocks: HTML (escaped tables, figures, the style sheet) and the image
cache (:class:`ImageCache`, ``DIR/report/images.json``).

Every image is cached like a stage: it is keyed by the cache keys of the stages it is drawn
from (which hash their configuration, seed, upstream stages and the code) and by the render
settings that decide it (size, samples per pixel, number of meshes, renderer); a rerun whose
keys match reuses the file, anything changed re-renders exactly the images it decides.
"""

from __future__ import annotations

import contextlib
import contextvars
import hashlib
import html
import json
import logging
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from scape_core.errors import InputError
from scape_core.io.files import read_json, write_json
from scape_sim.scenario import Scenario

log = logging.getLogger(__name__)


CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0;background:#f5f6f8;color:#1d2330}
header{background:#1d2330;color:#fff;padding:18px 32px}header h1{margin:0;font-size:22px}
header p{margin:6px 0 0;color:#c8cdd8}main{padding:12px 32px 40px;max-width:1400px}
section{background:#fff;border-radius:8px;box-shadow:0 1px 3px rgba(0,0,0,.08);padding:16px 22px;margin:18px 0}
h2{font-size:18px;margin:4px 0 12px}h3{font-size:15px;margin:14px 0 8px}
table{border-collapse:collapse;font-size:13px;margin:6px 0}th,td{border-bottom:1px solid #e3e6ec;padding:4px 10px;text-align:right}
th{background:#f0f2f6}td.l,th.l{text-align:left}figure{margin:8px 0}figcaption{font-size:12px;color:#5a6272}
img{max-width:100%;border-radius:4px}.cards{display:flex;flex-wrap:wrap;gap:10px;margin:4px 0 12px}
.card{background:#f0f4fb;border-radius:6px;padding:8px 14px;min-width:120px}.card .v{font-size:20px;font-weight:600}
.card .k{font-size:11px;color:#5a6272}details{margin-top:10px}summary{cursor:pointer;font-weight:600}.muted{color:#6b7384;font-size:12px}code{background:#f0f2f6;padding:1px 4px;border-radius:3px}
"""


def esc(x: object) -> str:
    """HTML-escape any value's string form."""
    return html.escape(str(x), quote=True)


def fmt(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def table(rows: list[dict], columns: list[str] | None = None, left: tuple[str, ...] = ()) -> str:
    """An HTML table of dict rows (values escaped)."""
    if not rows:
        return "<p class='muted'>(none)</p>"
    columns = columns or list(rows[0])
    head = "".join(f"<th class='{'l' if c in left else ''}'>{esc(c)}</th>" for c in columns)
    body = "".join(
        "<tr>" + "".join(f"<td class='{'l' if c in left else ''}'>{esc(fmt(r.get(c, '')))}</td>" for c in columns) + "</tr>"
        for r in rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def kv_table(d: dict) -> str:
    """Two-column table of a flat metrics dict."""
    rows = [{"figure": k, "value": v if not isinstance(v, (list, dict)) else str(v)} for k, v in d.items()]
    return table(rows, ["figure", "value"], left=("figure", "value"))


def figure(img_dir: Path, name: str, caption: str) -> str:
    rel = f"{img_dir.name}/{name}"
    return f"<figure><img src='{esc(rel)}' alt='{esc(caption)}'><figcaption>{esc(caption)}</figcaption></figure>"


# ------------------------------------------------------------------------------------------------
# The image cache
# ------------------------------------------------------------------------------------------------


def _sha256_file(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


class ImageCache:
    """The report's images, cached like the stages: ``DIR/report/images.json`` maps each
    image's name to ``{"key", "sha256", "meta"}``.

    ``key`` hashes everything that decides the image (see :func:`image`); ``sha256`` is the
    file's, so an image edited or half-written by something else is made again; ``meta`` is
    what the section needs from the image's inputs for its page (a caption's name, a table),
    so that a reused image needs none of its (large) inputs read. ``made`` and ``reused``
    list the names of this report's images.
    """

    INDEX = "images.json"

    def __init__(self, img_dir: Path, run_dir: Path):
        self.img_dir = Path(img_dir)
        self.run_dir = Path(run_dir)
        self.index = self.img_dir / self.INDEX
        try:
            old = read_json(self.index, expect=dict) if self.index.exists() else {}
        except InputError:  # a broken index only costs a re-render
            old = {}
        images = old.get("images") if old.get("format") == 1 else None
        self.old: dict[str, dict] = ({k: v for k, v in images.items() if isinstance(v, dict)}
                                     if isinstance(images, dict) else {})
        self.entries: dict[str, dict] = {}
        self.made: list[str] = []
        self.reused: list[str] = []
        self._stage_keys: dict[str, str | None] = {}
        self._renderer: str | None = None

    def stage_key(self, name: str) -> str | None:
        """The cache key of a finished stage of this run (from its ``stage.json``), or None."""
        if name not in self._stage_keys:
            try:
                self._stage_keys[name] = str(read_json(self.run_dir / "stages" / name / "stage.json", expect=dict)["key"])
            except (InputError, KeyError):
                self._stage_keys[name] = None
        return self._stage_keys[name]

    def get(self, name: str, stages: tuple[str, ...], settings: dict, make: Callable[[Path], dict | None],
            renders: bool = False) -> dict:
        """Reuse ``img_dir/name`` when its key matches, else ``make(path)`` (which writes the
        file and returns its meta dict, or None). Returns the meta dict."""
        keys = {s: self.stage_key(s) for s in stages}
        if renders and self._renderer is None:
            self._renderer = renderer_id()
        payload = {"image": name, "stages": keys, "settings": settings,
                   "renderer": self._renderer if renders else None, "format": 1}
        key = hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]
        path = self.img_dir / name
        rec = self.old.get(name)
        if (rec is not None and None not in keys.values() and rec.get("key") == key and path.is_file()
                and rec.get("sha256") == _sha256_file(path)):
            self.entries[name] = rec
            self.reused.append(name)
            return rec.get("meta") or {}
        meta = make(path) or {}
        self.entries[name] = {"key": key, "sha256": _sha256_file(path), "meta": meta}
        self.made.append(name)
        return meta

    def save(self) -> None:
        if self.entries != self.old:
            write_json(self.index, {"format": 1, "images": self.entries})


_CACHE: contextvars.ContextVar[ImageCache | None] = contextvars.ContextVar("scape_report_images", default=None)


@contextlib.contextmanager
def caching_images(img_dir: Path, run_dir: Path) -> Iterator[ImageCache]:
    """The image cache of one report: :func:`image` calls inside the block use it; it is saved
    (``images.json``) when the block ends, also on an error."""
    cache = ImageCache(img_dir, run_dir)
    token = _CACHE.set(cache)
    try:
        yield cache
    finally:
        _CACHE.reset(token)
        cache.save()


def image(img_dir: Path, name: str, stages: tuple[str, ...], settings: dict, make: Callable[[Path], dict | None],
          renders: bool = False) -> dict:
    """Make ``img_dir/name`` with ``make(path) -> meta`` unless the report's cache holds it.

    ``stages``: the stages whose outputs the image is drawn from (their cache keys go into
    its key); ``settings``: every other setting that decides it (size, spp, counts, ...);
    ``renders``: it is a 3-D render, so the renderer in use is part of the key too.
    Outside :func:`write_report` (no cache) the image is always made."""
    cache = _CACHE.get()
    if cache is None or cache.img_dir != Path(img_dir):
        return make(Path(img_dir) / name) or {}
    return cache.get(name, stages, settings, make, renders=renders)


def renderer_id() -> str:
    """Which renderer (with its version and Mitsuba variant) makes the 3-D renders now: part of
    a render's key, so a render made by another renderer is made again."""
    import importlib.metadata as md

    from scape_sim import render

    def version(pkg: str) -> str:
        try:
            return md.version(pkg)
        except md.PackageNotFoundError:
            return "?"

    variant = render.mitsuba_render_variant()
    if variant is not None:
        return f"mitsuba {version('mitsuba')} {variant}"
    return f"matplotlib {version('matplotlib')}"


def render_settings(scn: Scenario, **extra: Any) -> dict:
    r = scn.report
    return {"size": [r.image_width, r.image_height], "spp": r.spp, **extra}


# ------------------------------------------------------------------------------------------------
# Sections
# ------------------------------------------------------------------------------------------------


def save_png(path: Path, img: np.ndarray) -> None:
    import imageio.v3 as iio

    from scape_core.io.files import atomic_path

    with atomic_path(path, suffix=".png") as tmp:
        iio.imwrite(tmp, img, extension=".png")
