"""The per-template work of registration as one explicit object, built once per template and
passed to every scan registered to it (:class:`PreparedTemplate`); named markers bound to it.

Everything a template needs for each scan but computes the same way for all of them lives on
the object, computed on first use and kept: the closest-point index of its surface, geodesic
rows from its vertices, the Correlated Correspondence nodes and their descriptors (per knob
set) and the decimated proxy of the stiff passes (per size). Nothing is kept anywhere else:
a function given no prepared template builds a fresh one for that call.

Shapes: template V (n, 3) float64 metres, F (m, 3) int64.
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Any, Mapping

import numpy as np

from scape_core.errors import InputError
from scape_core.geometry.mesh import check_template, geodesic_from, vertex_normals
from scape_core.geometry.pointcloud import farthest_point_sampling, fpfh
from scape_core.geometry.proximity import SurfaceIndex
from scape_core.registration.markers import MarkerPairs
from scape_core.registration.proxy import TemplateProxy, build_proxy


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


class PreparedTemplate:
    """A template mesh ``(V, F)`` (read-only copies) and its per-template work, each part
    computed on first use and kept on the object:

    * :attr:`surface`: the closest-point index of the surface (:class:`SurfaceIndex`);
    * :meth:`geodesics`: edge-path geodesic rows from vertices (:func:`geodesic_from`), one per
      source vertex, read-only (:attr:`geodesic_rows`);
    * :meth:`cc_nodes`: the Correlated Correspondence nodes and their FPFH per knob set
      (:attr:`cc_sides`);
    * :meth:`proxy`: the decimated proxy per size (:attr:`proxies`);
    * :meth:`check`: :func:`check_template`, run once.
    """

    def __init__(self, V: np.ndarray, F: np.ndarray):
        self.V = _frozen(np.array(V, dtype=np.float64))
        self.F = _frozen(np.array(F, dtype=np.int64))
        self._surface: SurfaceIndex | None = None
        self._rows: dict[int, np.ndarray] = {}
        self._cc: dict[tuple, tuple[np.ndarray, np.ndarray | None]] = {}
        self._proxies: dict[int, TemplateProxy] = {}
        self._checked = False

    @property
    def n_vertices(self) -> int:
        return int(len(self.V))

    def matches(self, V: np.ndarray, F: np.ndarray) -> bool:
        """Whether ``(V, F)`` is this template (same shapes and values)."""
        V, F = np.asarray(V), np.asarray(F)
        return V.shape == self.V.shape and F.shape == self.F.shape and \
            bool(np.array_equal(V, self.V)) and bool(np.array_equal(F, self.F))

    def check(self, where: str = "template") -> None:
        """:func:`check_template` on the template (raises :class:`InputError`); once."""
        if not self._checked:
            check_template(self.V, self.F, where=where)
            self._checked = True

    @property
    def surface(self) -> SurfaceIndex:
        """The closest-point index of the template's surface (built on first use)."""
        if self._surface is None:
            self._surface = SurfaceIndex(self.V, self.F)
        return self._surface

    def geodesics(self, sources: np.ndarray) -> np.ndarray:
        """(k, n) :func:`geodesic_from` rows for the vertex ids ``sources`` (k,), in that order
        (repeats included); each row is computed once and kept (read-only)."""
        sources = np.asarray(sources, dtype=np.int64).reshape(-1)
        missing = [int(v) for v in dict.fromkeys(sources.tolist()) if int(v) not in self._rows]
        if missing:
            G = _frozen(geodesic_from(self.V, self.F, np.array(missing)))
            for v, row in zip(missing, G):
                self._rows[v] = row
        return np.stack([self._rows[int(v)] for v in sources]) if len(sources) else np.zeros((0, self.n_vertices))

    @property
    def geodesic_rows(self) -> Mapping[int, np.ndarray]:
        """Read-only view of the geodesic rows computed so far: source vertex -> (n,) row."""
        return MappingProxyType(self._rows)

    def cc_nodes(self, n_nodes: int, seed: int, descriptor_radius: float | None) -> tuple[np.ndarray, np.ndarray | None]:
        """The Correlated Correspondence template side for one knob set: ``nodes`` (k,) vertex ids
        by farthest-point sampling from ``seed``, and their FPFH (k, 33) at ``descriptor_radius``
        (m), or None when ``descriptor_radius`` is None (descriptor off). Kept per knob set,
        read-only."""
        key = (int(n_nodes), int(seed), None if descriptor_radius is None else float(descriptor_radius))
        hit = self._cc.get(key)
        if hit is None:
            nodes = _frozen(farthest_point_sampling(self.V, n_nodes, seed))
            Dt = None
            if descriptor_radius is not None:
                V = np.array(self.V)                     # open3d takes writeable arrays only
                Dt = _frozen(fpfh(V, vertex_normals(V, self.F), descriptor_radius)[nodes])
            hit = self._cc[key] = (nodes, Dt)
        return hit

    @property
    def cc_sides(self) -> Mapping[tuple, tuple[np.ndarray, np.ndarray | None]]:
        """Read-only view of the CC template sides computed so far:
        (n_nodes, seed, descriptor_radius or None) -> (nodes, FPFH or None)."""
        return MappingProxyType(self._cc)

    def proxy(self, n_vertices: int) -> TemplateProxy:
        """The template decimated to about ``n_vertices`` vertices with its maps
        (:func:`build_proxy`), built once per size. Raises :class:`InputError` when decimation
        does not give a closed manifold."""
        n_vertices = int(n_vertices)
        hit = self._proxies.get(n_vertices)
        if hit is None:
            # (copies: open3d's decimation takes writeable arrays only)
            hit = self._proxies[n_vertices] = build_proxy(np.array(self.V), np.array(self.F), n_vertices,
                                                          surface=self.surface)
        return hit

    @property
    def proxies(self) -> Mapping[int, TemplateProxy]:
        """Read-only view of the proxies built so far: size asked -> proxy."""
        return MappingProxyType(self._proxies)


def prepared_template(V: np.ndarray, F: np.ndarray, template: PreparedTemplate | None = None) -> PreparedTemplate:
    """``template`` when given (it must be the template ``(V, F)``: :class:`InputError` otherwise),
    else a fresh :class:`PreparedTemplate` of ``(V, F)``."""
    if template is None:
        return PreparedTemplate(V, F)
    if not template.matches(V, F):
        raise InputError(f"template: the prepared template ({template.n_vertices} vertices) is not the mesh given "
                         f"({np.shape(V)[0]} vertices, other coordinates or faces)")
    return template


def template_proxy(V: np.ndarray, F: np.ndarray, n_vertices: int,
                   template: PreparedTemplate | None = None) -> TemplateProxy:
    """The template ``(V, F)`` decimated to about ``n_vertices`` vertices with its maps: kept on
    ``template`` (a :class:`PreparedTemplate` of ``(V, F)``) when given, else built for this call.
    Raises :class:`InputError` when decimation does not give a closed manifold (checked with
    :func:`check_template` when the proxy is built)."""
    return prepared_template(V, F, template).proxy(n_vertices)


def bind_markers(V: np.ndarray, F: np.ndarray, template_markers: dict[str, Any], scan_markers: dict[str, Any],
                 where: str = "scan markers", template: PreparedTemplate | None = None) -> MarkerPairs:
    """Pair named template markers (positions on/near the template ``(V, F)``) with the scan's
    markers of the same name.

    Every scan marker must name a template marker (InputError otherwise); template markers
    the scan lacks are ignored. Template positions are snapped to the closest surface point
    (with ``template``'s surface index when given, a :class:`PreparedTemplate` of ``(V, F)``).
    """
    unknown = sorted(set(scan_markers) - set(template_markers))
    if unknown:
        raise InputError(f"{where}: marker(s) {', '.join(unknown)} not among the template markers "
                         f"({', '.join(sorted(template_markers))})")
    names = tuple(n for n in template_markers if n in scan_markers)
    if not names:
        return MarkerPairs.concat()
    tp = np.array([np.asarray(template_markers[n], float) for n in names])
    sp_ = np.array([np.asarray(scan_markers[n], float) for n in names])
    if not (np.isfinite(tp).all() and np.isfinite(sp_).all()):
        raise InputError(f"{where}: NaN or infinite marker coordinates")
    surface = prepared_template(V, F, template).surface
    face, bary, _ = surface.closest(tp)
    return MarkerPairs(face, bary, sp_, np.ones(len(names)), names)
