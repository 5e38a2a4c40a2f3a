"""A decimated proxy of the template, and the maps between the two surfaces.

The stiff passes of :func:`scape_core.registration.refine` move whole limbs (they undo what
the first, marker-driven pass placed or twisted wrong); that is low-frequency work, and a
template of about 3,000 vertices does it for a quarter of the cost of the 12,500-vertex one,
so more passes fit in the same time. The proxy is the template decimated (quadric error,
open3d, :func:`scape_core.registration.template.decimate`) and two maps:

* restriction, fine -> proxy: each proxy vertex is a point on the fine template's surface
  (face, barycentric coordinates) plus an offset carried in that fine triangle's frame, so a
  fit of the fine template gives the proxy's start;
* prolongation, proxy -> fine: each fine vertex is a point on the proxy's surface plus an
  offset (the decimation error, a millimetre or two) carried in the local frame of that proxy
  triangle, so a fit of the proxy gives the fine template's start, its offsets turned with the
  surface.

Markers on the fine template are moved onto the proxy through the same closest-point map.
The proxy and the maps depend only on the template: :class:`scape_core.registration.PreparedTemplate`
keeps the proxy it builds, so registering many scans to one template builds it once.

Shapes: fine template ``V`` (n, 3) metres, ``F`` (m, 3); proxy (c, 3), (mc, 3).
Never imports scape_sim.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from scape_core.geometry.mesh import check_template, triangle_frames
from scape_core.geometry.proximity import SurfaceIndex
from scape_core.registration.markers import MarkerPairs
from scape_core.registration.template import decimate

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TemplateProxy:
    """The decimated template ``V`` (c, 3), ``F`` (mc, 3) and the maps (see the module doc).

    fine_face (c,), fine_bary (c, 3), fine_offsets (c, 3), fine_frames0 (c, 3, 3): each proxy
    vertex as a point on the fine template's surface plus an offset, and that fine triangle's
    frame in the template pose;
    proxy_face (n,), proxy_bary (n, 3), offsets (n, 3): each fine vertex as a point on the
    proxy's surface plus an offset (m) in the template pose; frames0 (mc, 3, 3) the proxy
    triangles' frames in the template pose (:func:`triangle_frames`); fine_F (m, 3) the fine
    template's faces; surface: the closest-point index of the proxy's surface."""

    V: np.ndarray
    F: np.ndarray
    fine_face: np.ndarray
    fine_bary: np.ndarray
    fine_offsets: np.ndarray
    fine_frames0: np.ndarray
    proxy_face: np.ndarray
    proxy_bary: np.ndarray
    offsets: np.ndarray
    frames0: np.ndarray
    fine_F: np.ndarray
    surface: SurfaceIndex

    @property
    def n_vertices(self) -> int:
        return int(len(self.V))

    def restrict(self, X: np.ndarray) -> np.ndarray:
        """(c, 3) the proxy's vertices on a fit ``X`` (n, 3) of the fine template (each its point
        on the fine triangle plus its offset turned with that triangle; exact for the template
        itself and any rigid motion of it)."""
        Ff = self.fine_F[self.fine_face]
        Rt = np.einsum("kab,kcb->kac", triangle_frames(X, Ff), self.fine_frames0)
        return np.einsum("ka,kad->kd", self.fine_bary, X[Ff]) + np.einsum("kab,kb->ka", Rt, self.fine_offsets)

    def prolong(self, Xc: np.ndarray) -> np.ndarray:
        """(n, 3) the fine template's vertices on a fit ``Xc`` (c, 3) of the proxy: each its
        point on the proxy triangle plus its offset turned by that triangle's rotation (the
        frame in the fit times the frame in the template pose, transposed)."""
        Rt = np.einsum("mab,mcb->mac", triangle_frames(Xc, self.F), self.frames0)   # (mc, 3, 3)
        base = np.einsum("ka,kad->kd", self.proxy_bary, Xc[self.F[self.proxy_face]])
        return base + np.einsum("nab,nb->na", Rt[self.proxy_face], self.offsets)

    def markers(self, markers: MarkerPairs | None, V: np.ndarray) -> MarkerPairs | None:
        """``markers`` on the fine template (``V`` its vertices) moved to the closest points of the
        proxy's surface, with the same targets, weights and names."""
        if markers is None or not len(markers):
            return markers
        face, bary, _ = self.surface.closest(markers.positions(V, self.fine_F))
        return MarkerPairs(face, bary, markers.targets, markers.weights, markers.names)


def build_proxy(V: np.ndarray, F: np.ndarray, n_vertices: int, surface: SurfaceIndex | None = None) -> TemplateProxy:
    """The template ``(V, F)`` decimated to about ``n_vertices`` vertices with its maps (built
    afresh; :meth:`scape_core.registration.PreparedTemplate.proxy` keeps it per template).
    ``surface``: the template's closest-point index when the caller has one. Raises
    :class:`scape_core.errors.InputError` when decimation does not give a closed manifold (checked
    with :func:`check_template`)."""

    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    Vc, Fc = decimate(V, F, int(n_vertices))
    check_template(Vc, Fc, where="template proxy")
    fine_face, fine_bary, _ = (surface if surface is not None else SurfaceIndex(V, F)).closest(Vc)
    fine_offsets = Vc - np.einsum("ka,kad->kd", fine_bary, V[F[fine_face]])
    surface_c = SurfaceIndex(Vc, Fc)
    proxy_face, proxy_bary, _ = surface_c.closest(V)
    offsets = V - np.einsum("ka,kad->kd", proxy_bary, Vc[Fc[proxy_face]])
    proxy = TemplateProxy(Vc, Fc, fine_face, fine_bary, fine_offsets, triangle_frames(V, F[fine_face]),
                          proxy_face, proxy_bary, offsets, triangle_frames(Vc, Fc), F.copy(), surface_c)
    for arr in (proxy.V, proxy.F, proxy.fine_face, proxy.fine_bary, proxy.fine_offsets, proxy.fine_frames0,
                proxy.proxy_face, proxy.proxy_bary, proxy.offsets, proxy.frames0, proxy.fine_F):
        arr.setflags(write=False)
    log.info("template proxy: %d -> %d vertices, offsets up to %.1f mm", len(V), len(Vc),
             1e3 * float(np.linalg.norm(offsets, axis=1).max()))
    return proxy
