"""Headless renders of meshes and point clouds for reports.

The renderer is mitsuba 3 (``llvm_ad_rgb``, path-traced, a few samples per pixel) when its
LLVM back-end works on this machine; that is probed once in a subprocess, since a wrong
libLLVM aborts the whole process on the first ray cast. Mitsuba's variant is process-wide: a
``cuda_ad_rgb`` or ``llvm_ad_rgb`` the scanner already set is kept, never switched
(:func:`mitsuba_render_variant`). Otherwise a matplotlib z-sorted polygon renderer is used
(slower, flat-shaded, always available).

World convention: metres, z up, the subject faces -y. Views are named: ``front`` (camera
on -y), ``back``, ``left`` (camera on +x, the subject's left), ``right``, ``three_quarter``.
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path

import numpy as np

from scape_core.io.files import atomic_path

log = logging.getLogger(__name__)

VIEWS = {
    "front": np.array([0.0, -1.0, 0.0]),
    "back": np.array([0.0, 1.0, 0.0]),
    "left": np.array([1.0, 0.0, 0.0]),
    "right": np.array([-1.0, 0.0, 0.0]),
    "three_quarter": np.array([0.6, -0.8, 0.0]),
}
SKIN = np.array([0.80, 0.66, 0.58])

@functools.lru_cache(maxsize=1)
def mitsuba_llvm_available() -> bool:
    """True if mitsuba's llvm_ad_rgb variant ray-casts here (the scanner's subprocess probe,
    which also points Dr.Jit at libLLVM 19; ``SCAPE_NO_MITSUBA=1`` disables it)."""
    from scape_sim.scanner.variants import probe_mitsuba_variant

    ok = probe_mitsuba_variant("llvm_ad_rgb")
    if not ok:
        log.warning("mitsuba llvm_ad_rgb unavailable; using the matplotlib renderer")
    return ok


RENDER_VARIANTS = ("llvm_ad_rgb", "cuda_ad_rgb")
"""The Mitsuba variants the renderer draws with."""


def mitsuba_render_variant() -> str | None:
    """The Mitsuba variant :func:`render_mesh` renders with, or None for the matplotlib renderer.

    Mitsuba's variant is process-wide (``mi.set_variant``), so the renderer never switches it
    under the scanner: a variant already set in this process is used when it renders
    (:data:`RENDER_VARIANTS`), any other (``scalar_rgb``) sends renders to matplotlib, and only
    with none set is ``llvm_ad_rgb`` used (when its probe passes; it is set on first render).
    """
    import os
    import sys

    if os.environ.get("SCAPE_NO_MITSUBA"):
        return None
    mi = sys.modules.get("mitsuba")  # not imported: no variant can be set yet
    current = mi.variant() if mi is not None else None
    if current in RENDER_VARIANTS:
        return current
    if current is not None:
        log.info("mitsuba variant %s is set in this process; using the matplotlib renderer", current)
        return None
    return "llvm_ad_rgb" if mitsuba_llvm_available() else None


def error_colors(err: np.ndarray, vmax: float, cmap: str = "turbo") -> np.ndarray:
    """(n, 3) float RGB in [0, 1] for per-vertex errors (m) on a 0..vmax scale."""
    import matplotlib

    cm = matplotlib.colormaps[cmap]
    return np.asarray(cm(np.clip(np.asarray(err) / max(vmax, 1e-12), 0.0, 1.0))[:, :3], dtype=np.float64)


def part_colors(labels: np.ndarray) -> np.ndarray:
    """(n, 3) distinct colours for integer labels (tab20)."""
    import matplotlib

    cm = matplotlib.colormaps["tab20"]
    return np.asarray(cm((np.asarray(labels) % 20) / 19.999)[:, :3], dtype=np.float64)


def _camera(V: np.ndarray, view: str, fov_deg: float, aspect: float) -> tuple[np.ndarray, np.ndarray, float]:
    d = VIEWS[view] / np.linalg.norm(VIEWS[view])
    lo, hi = V.min(0), V.max(0)
    centre = (lo + hi) / 2
    half_h = (hi[2] - lo[2]) / 2 * 1.08
    half_w = np.linalg.norm((hi - lo)[:2]) / 2 * 1.08
    half = max(half_h, half_w / aspect)
    dist = half / np.tan(np.radians(fov_deg) / 2) + np.linalg.norm((hi - lo)[:2]) / 2
    return centre + d * dist, centre, dist


def render_mesh(
    V: np.ndarray,
    F: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    path: str | Path | None = None,
    view: str = "front",
    size: tuple[int, int] = (360, 540),
    spp: int = 32,
    point_radius: float = 0.004,
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Render a mesh (V (n,3), F (m,3)) or, with F None, a point cloud, headless (a cloud's
    points as octahedra of ``point_radius`` m, one for each cell of that size).

    colors: (n, 3) per-vertex RGB in [0, 1] (default skin tone). ``bounds`` (lo, hi) frames
    the camera on a fixed box (so several renders share one scale); default: the mesh's own.
    Returns an (h, w, 3) uint8 image and writes it as PNG to ``path`` if given (atomically).
    """
    V = np.asarray(V, dtype=np.float64)
    if colors is None:
        colors = np.tile(SKIN, (len(V), 1))
    if view not in VIEWS:
        raise ValueError(f"unknown view {view!r}; allowed: {', '.join(VIEWS)}")
    frame = np.asarray(bounds if bounds is not None else (V.min(0), V.max(0)), dtype=np.float64)
    if mitsuba_render_variant() is not None:
        img = _render_mitsuba(V, F, colors, view, size, spp, point_radius, frame)
    else:
        img = _render_matplotlib(V, F, colors, view, size)
    if path is not None:
        import imageio.v3 as iio

        with atomic_path(path, suffix=".png") as tmp:
            iio.imwrite(tmp, img, extension=".png")
    return img


def _render_mitsuba(V, F, colors, view, size, spp, point_radius, frame) -> np.ndarray:
    import mitsuba as mi

    if mi.variant() not in RENDER_VARIANTS:  # none set (mitsuba_render_variant): never switch the scanner's
        mi.set_variant("llvm_ad_rgb")
    w, h = size
    origin, target, dist = _camera(frame, view, 28.0, w / h)
    if F is None or len(F) == 0:
        # points as small octahedra: cheap, and shaded like a surface; one a point_radius cell
        # (more overlap there and show nothing more)
        keep = _one_per_cell(V, point_radius)
        V, F, colors = _points_as_octahedra(V[keep], colors[keep], point_radius)
    d = (origin - target) / dist
    side = np.cross(d, [0, 0, 1.0])
    side /= np.linalg.norm(side) + 1e-9
    key = target + dist * (0.8 * d + 0.45 * side + np.array([0, 0, 0.5]))
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "direct", "emitter_samples": 2, "bsdf_samples": 2},
        "sensor": {
            "type": "perspective", "fov": 28.0, "fov_axis": "y",
            "to_world": mi.ScalarTransform4f().look_at(origin=origin.tolist(), target=target.tolist(),
                                                       up=[0, 0, 1]),
            "film": {"type": "hdrfilm", "width": w, "height": h, "rfilter": {"type": "gaussian"}},
            "sampler": {"type": "independent", "sample_count": spp},
        },
        "body": _mitsuba_mesh(mi, V, F, colors),
        "key": {"type": "directional", "direction": (target - key).tolist(),
                "irradiance": {"type": "rgb", "value": [1.5, 1.45, 1.4]}},
        "fill": {"type": "directional", "direction": (target - (origin + np.array([0, 0, dist * 0.3]) - 0.6 * dist * side)).tolist(),
                 "irradiance": {"type": "rgb", "value": [0.45, 0.47, 0.52]}},
        "env": {"type": "constant", "radiance": {"type": "rgb", "value": [0.22, 0.23, 0.26]}},
    })
    img = mi.render(scene, spp=spp)
    return np.asarray(mi.util.convert_to_bitmap(img))[..., :3].astype(np.uint8)


def _mitsuba_mesh(mi, V: np.ndarray, F: np.ndarray, colors: np.ndarray):
    """A Mitsuba mesh built in memory (no file): V (n, 3) m, F (m, 3), colors (n, 3) in [0, 1] as
    its diffuse reflectance, smooth vertex normals."""
    props = mi.Properties()
    props["bsdf"] = mi.load_dict({"type": "diffuse",
                                  "reflectance": {"type": "mesh_attribute", "name": "vertex_color"}})
    mesh = mi.Mesh("body", len(V), len(F), props=props, has_vertex_normals=True, has_vertex_texcoords=False)
    mesh.add_attribute("vertex_color", 3, mi.Float(np.clip(colors, 0.0, 1.0).astype(np.float32).ravel()))
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(np.asarray(V, np.float32).ravel())
    params["faces"] = mi.UInt32(np.asarray(F, np.uint32).ravel())
    params.update()
    mesh.recompute_vertex_normals()
    return mesh


def _one_per_cell(P: np.ndarray, cell: float) -> np.ndarray:
    """Sorted indices (k,) of the first point (p, 3) in each cubic cell of side ``cell`` m."""
    _, idx = np.unique(np.floor(np.asarray(P) / cell).astype(np.int64), axis=0, return_index=True)
    return np.sort(idx)


def _points_as_octahedra(P: np.ndarray, colors: np.ndarray, r: float):
    offs = np.array([[r, 0, 0], [-r, 0, 0], [0, r, 0], [0, -r, 0], [0, 0, r], [0, 0, -r]])
    tri = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    n = len(P)
    V = (P[:, None, :] + offs[None]).reshape(-1, 3)
    F = (tri[None] + 6 * np.arange(n)[:, None, None]).reshape(-1, 3)
    C = np.repeat(colors, 6, axis=0)
    return V, F, C


def _render_matplotlib(V, F, colors, view, size) -> np.ndarray:
    import mpl_toolkits.mplot3d  # noqa: F401  (registers the "3d" projection)
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    w, h = size
    fig = agg_figure((w / 100, h / 100))
    ax = fig.add_axes([0, 0, 1, 1], projection="3d")
    d = VIEWS[view]
    ax.view_init(elev=5, azim=np.degrees(np.arctan2(d[1], d[0])))
    if F is None or len(F) == 0:
        ax.scatter(V[:, 0], V[:, 1], V[:, 2], c=colors, s=0.3, depthshade=False)
    else:
        tri = V[F]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
        light = np.array([0.3, -0.8, 0.5]) / np.linalg.norm([0.3, -0.8, 0.5])
        shade = 0.35 + 0.65 * np.clip(n @ light, 0, 1)
        fc = colors[F].mean(axis=1) * shade[:, None]
        ax.add_collection3d(Poly3DCollection(tri, facecolors=np.clip(fc, 0, 1), linewidths=0))
    lo, hi = V.min(0), V.max(0)
    c, r = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_axis_off()
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    return img


def agg_figure(figsize: tuple[float, float], dpi: int = 100):
    """A ``matplotlib.figure.Figure`` of ``figsize`` inches with its own Agg canvas: drawn and
    saved without pyplot, so the caller's matplotlib backend (a notebook's, say) is untouched
    and nothing is left in pyplot's figure registry."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def montage(images: list[np.ndarray], cols: int | None = None, pad: int = 4, bg: int = 255) -> np.ndarray:
    """Tile equally sized (h, w, 3) uint8 images into one image."""
    if not images:
        raise ValueError("no images")
    cols = cols or len(images)
    rows = (len(images) + cols - 1) // cols
    h, w = images[0].shape[:2]
    out = np.full((rows * h + (rows + 1) * pad, cols * w + (cols + 1) * pad, 3), bg, np.uint8)
    for i, im in enumerate(images):
        r, c = divmod(i, cols)
        out[pad + r * (h + pad): pad + r * (h + pad) + h, pad + c * (w + pad): pad + c * (w + pad) + w] = im[:h, :w]
    return out
