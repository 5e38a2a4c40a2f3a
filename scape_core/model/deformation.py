"""Vertices from per-triangle deformations: the one sparse, prefactored solver of SCAPE.

Every SCAPE stage that turns per-triangle deformations into a mesh (pose synthesis, shape
completion, animation) solves the seed's least-squares problem over triangle edges

    argmin_Y  sum_k sum_{j=2,3} c_k || e_kj - (y_kj - y_k1) ||^2  +  sum_l w_l || y_l - z_l ||^2

for the vertices ``Y`` (n, 3), given target edge vectors ``e_kj`` (m, 2, 3) (typically
``R_l[k] S_k Q_k v_hat_kj``), optional per-triangle weights ``c_k`` and optional soft point
constraints (the completion's marker term ``w_Z ||y_l - z_l||^2``: vertex ids ``l``, weights
``w_l``, target positions ``z_l``). The edge term only sees differences, so each connected
component of the mesh that carries no point constraint is pinned by an *anchor*:

- ``"mean"``: the component's vertex mean goes to ``anchor_position`` (default: the
  reference mesh's mean), the least-squares optimal translation when comparing to a target;
- ``"vertex"``: vertex ``anchor_vertex`` goes to ``anchor_position`` (default: its reference
  position).

The normal matrix ``G^T C G + P^T W P`` depends only on the topology, the triangle weights, the
anchor and the *set* of constrained vertices and their weights, never on the edges or the marker
positions, so it is factored once (CHOLMOD via scikit-sparse when importable, otherwise scipy's
SuperLU) and every :meth:`DeformationSolver.solve` is one sparse mat-vec and one
back-substitution with three right-hand sides (x, y, z). A completion loop that keeps its marker
set calls ``solver.with_points(ids, weights)`` once and then ``solve(edges, points=Z)`` per
iteration.

Units: whatever the edges and points are in (metres throughout scape-testbed).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from scape_core.errors import InputError
from scape_core.geometry.mesh import check_triangles, template_edges
from scape_core.geometry.sparse import HAVE_CHOLMOD, cholmod_symbolic, factorize

log = logging.getLogger(__name__)


ANCHORS = ("mean", "vertex")


def edges_from_transforms(T: np.ndarray, edges_hat: np.ndarray) -> np.ndarray:
    """Apply per-triangle 3x3 transforms to template edges: T (m, 3, 3), edges_hat (m, 2, 3) -> (m, 2, 3)."""
    return np.matmul(edges_hat, np.swapaxes(T, -1, -2))          # batched: ~2.5x faster than einsum


def edge_operator(F: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """Sparse G (2m, n) with (G Y)[2k + j - 2] = y_kj - y_k1 for j = 2, 3 (row-major edges)."""
    F = np.asarray(F, dtype=np.int64)
    m = len(F)
    rows = np.repeat(np.arange(2 * m), 2)
    cols = np.stack([F[:, 1], F[:, 0], F[:, 2], F[:, 0]], axis=1).reshape(-1)
    vals = np.tile([1.0, -1.0], 2 * m)
    return sp.csr_matrix((vals, (rows, cols)), shape=(2 * m, n_vertices))


@dataclass(frozen=True, eq=False)  # array fields: compare explicitly
class DeformationSolver:
    """Prefactored least-squares "vertices from triangle edges" (see the module docstring).

    Build with :meth:`build`; do not call the constructor directly. Fields:

    - ``reference`` (n, 3): the template (only placement defaults and components use it);
    - ``faces`` (m, 3); ``edges_hat`` (m, 2, 3): the template's edge vectors;
    - ``anchor``, ``anchor_vertex``; ``point_indices`` (L,), ``point_weights`` (L,);
    - ``triangle_weights`` (m,) or None (all ones);
    - ``backend``: "cholmod" or "splu"; ``factor_seconds``: the factorization's wall time.
    """

    reference: np.ndarray
    faces: np.ndarray
    edges_hat: np.ndarray
    anchor: str
    anchor_vertex: int
    point_indices: np.ndarray
    point_weights: np.ndarray
    triangle_weights: np.ndarray | None
    backend: str
    factor_seconds: float
    # internals
    _G: sp.csr_matrix = field(repr=False)
    _GtC: sp.csr_matrix = field(repr=False)            # (n_keep, 2m): (G C)^T restricted to kept columns
    _keep: np.ndarray = field(repr=False)             # (n_keep,) unknown vertex ids
    _comp: np.ndarray = field(repr=False)             # (n,) component label
    _free_comps: np.ndarray = field(repr=False)       # components pinned by the anchor
    _solve: Callable[[np.ndarray], np.ndarray] = field(repr=False)
    # shared by a solver and every solver derived from it by with_points (same template, faces,
    # triangle weights): the triangle check, the vertex components and, per set of eliminated
    # vertices, the assembled edge matrix and CHOLMOD's symbolic factorization
    _cache: dict = field(default_factory=dict, repr=False)

    # -- construction ------------------------------------------------------------------------

    @classmethod
    def build(
        cls,
        V_ref: np.ndarray,
        F: np.ndarray,
        *,
        anchor: str = "mean",
        anchor_vertex: int = 0,
        point_indices: np.ndarray | None = None,
        point_weights: np.ndarray | float | None = None,
        triangle_weights: np.ndarray | None = None,
        backend: str = "auto",
        where: str = "template",
        _G: sp.csr_matrix | None = None,
        _cache: dict | None = None,
    ) -> "DeformationSolver":
        """Factor the normal matrix for template ``V_ref`` (n, 3) m and faces ``F`` (m, 3).

        ``point_indices`` (L,) vertex ids of soft point constraints, ``point_weights`` (L,) or a
        scalar (dimensionless relative to an edge row of weight 1; e.g. the completion's w_Z);
        ``triangle_weights`` (m,) >= 0 weights c_k of each triangle's two edge rows. ``backend``:
        "auto" (CHOLMOD if importable, else SuperLU), "cholmod" or "splu". Raises InputError
        naming ``where`` on degenerate triangles or bad arguments.
        """
        t0 = time.perf_counter()
        cache = {} if _cache is None else _cache
        V_ref = np.asarray(V_ref, dtype=np.float64)
        F = np.asarray(F, dtype=np.int64)
        n = len(V_ref)
        if V_ref.ndim != 2 or V_ref.shape[1] != 3:
            raise InputError(f"{where}: expected vertices (n, 3), got shape {V_ref.shape}")
        if not cache.get("checked"):
            check_triangles(V_ref, F, where)
        if anchor not in ANCHORS:
            raise InputError(f"{where}: anchor must be one of {', '.join(ANCHORS)}, got {anchor!r}")
        if not (0 <= int(anchor_vertex) < n):
            raise InputError(f"{where}: anchor vertex {anchor_vertex} out of range [0, {n})")
        pidx = np.zeros(0, np.int64) if point_indices is None else np.asarray(point_indices, np.int64).reshape(-1)
        if pidx.size and (pidx.min() < 0 or pidx.max() >= n):
            raise InputError(f"{where}: point constraint vertex ids out of range [0, {n})")
        if point_weights is None:
            pw = np.ones(len(pidx))
        else:
            pw = np.broadcast_to(np.asarray(point_weights, np.float64), pidx.shape).copy()
        if pw.size and not (np.isfinite(pw).all() and (pw >= 0).all()):
            raise InputError(f"{where}: point weights must be finite and >= 0")
        tw = None
        if triangle_weights is not None:
            tw = np.asarray(triangle_weights, np.float64).reshape(-1)
            if tw.shape != (len(F),) or not (np.isfinite(tw).all() and (tw >= 0).all()):
                raise InputError(f"{where}: triangle weights must be (m,) finite and >= 0")

        G = edge_operator(F, n) if _G is None else _G
        # components of the vertex graph (isolated vertices are their own components)
        if "components" not in cache:
            adj = sp.coo_matrix((np.ones(3 * len(F)), (F.ravel(), F[:, [1, 2, 0]].ravel())), shape=(n, n))
            cache["components"] = connected_components(adj, directed=False)
        n_comp, comp = cache["components"]
        pinned = np.zeros(n_comp, bool)
        active = pidx[pw > 0]
        pinned[comp[active]] = True
        free_comps = np.flatnonzero(~pinned)
        # one eliminated (fixed at 0, shifted afterwards) vertex per free component
        first = np.full(n_comp, -1, np.int64)
        order = np.arange(n)[::-1]
        first[comp[order]] = order  # lowest vertex id of each component
        if not pinned[comp[anchor_vertex]]:
            first[comp[anchor_vertex]] = anchor_vertex
        elim = first[free_comps]
        keep_mask = np.ones(n, bool)
        keep_mask[elim] = False
        keep = np.flatnonzero(keep_mask)

        key = ("edges", elim.tobytes())
        if key not in cache:
            Gk = G[:, keep].tocsr()
            if tw is not None:
                GtC = (Gk.T @ sp.diags(np.repeat(tw, 2))).tocsr()
            else:
                GtC = Gk.T.tocsr()
            cache[key] = (GtC, (GtC @ Gk).tocsc())
        GtC, A = cache[key]
        if pidx.size:
            pos = np.full(n, -1, np.int64)
            pos[keep] = np.arange(len(keep))
            P = sp.coo_matrix((pw, (pos[pidx], pos[pidx])), shape=(len(keep), len(keep)))
            A = (A + P).tocsc()
        if len(keep) == 0:
            solve = lambda B: np.zeros((0, 3))  # noqa: E731
            name = "none"
        else:
            # the diagonal of G^T C G is structurally full wherever a vertex has a weighted edge,
            # so point weights rarely change the sparsity pattern: one symbolic factorization
            # (fill-reducing ordering) serves every point set with the same pattern
            sym = None
            if backend in ("auto", "cholmod") and HAVE_CHOLMOD:
                sym_key = ("symbolic", elim.tobytes())
                A = A.tocsc()
                A.sort_indices()
                cached = cache.get(sym_key)
                if cached is None or not (np.array_equal(cached[0], A.indptr) and np.array_equal(cached[1], A.indices)):
                    cached = cache[sym_key] = (A.indptr.copy(), A.indices.copy(), cholmod_symbolic(A))
                sym = cached[2]
            solve, name = factorize(A, backend, sym)
        cache["checked"] = True
        if "edges_hat" not in cache:
            cache["edges_hat"] = template_edges(V_ref, F)
        dt = time.perf_counter() - t0
        log.debug("deformation solver: %d unknowns, %d components, %s, factored in %.3f s", len(keep), n_comp, name, dt)
        return cls(
            reference=V_ref, faces=F, edges_hat=cache["edges_hat"], anchor=anchor,
            anchor_vertex=int(anchor_vertex), point_indices=pidx, point_weights=pw, triangle_weights=tw,
            backend=name, factor_seconds=dt, _G=G, _GtC=GtC, _keep=keep, _comp=comp, _free_comps=free_comps,
            _solve=solve, _cache=cache,
        )

    def with_points(self, indices: np.ndarray, weights: np.ndarray | float = 1.0) -> "DeformationSolver":
        """A new solver (new numeric factorization) with soft point constraints on vertex ids
        ``indices`` (L,) with ``weights`` (L,) or scalar. The edge operator, the triangle check,
        the assembled edge matrix and (CHOLMOD) the symbolic factorization are reused: the same
        factor as a fresh :meth:`build`, at about a fifth of its cost (a completion calls this once
        per correspondence round)."""
        return DeformationSolver.build(
            self.reference, self.faces, anchor=self.anchor, anchor_vertex=self.anchor_vertex,
            point_indices=indices, point_weights=weights, triangle_weights=self.triangle_weights,
            backend=self.backend if self.backend != "none" else "auto", _G=self._G, _cache=self._cache,
        )

    # -- properties ---------------------------------------------------------------------------

    @property
    def n_vertices(self) -> int:
        return len(self.reference)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    # -- solving ------------------------------------------------------------------------------

    def solve(
        self,
        edges: np.ndarray,
        *,
        points: np.ndarray | None = None,
        anchor_position: np.ndarray | None = None,
    ) -> np.ndarray:
        """Vertices (n, 3) from target edges (m, 2, 3) (or a batch (b, m, 2, 3) -> (b, n, 3)).

        ``points`` (L, 3): target positions z_l of the solver's point constraints (required when
        it has any; ``(b, L, 3)`` for a batch). ``anchor_position`` (3,) (or (b, 3)): where the
        anchor goes (see the module docstring); default the reference's.
        """
        edges = np.asarray(edges, dtype=np.float64)
        if edges.shape[-3:] != (self.n_faces, 2, 3):
            raise ValueError(f"edges must be (..., {self.n_faces}, 2, 3), got {edges.shape}")
        batch = edges.ndim == 4
        E = edges if batch else edges[None]
        b = len(E)
        # one factor solve for the whole batch: right-hand sides side by side, (n_keep, 3 b)
        rhs = self._GtC @ np.moveaxis(E.reshape(b, -1, 3), 0, 1).reshape(-1, 3 * b)
        if self.point_indices.size:
            if points is None:
                raise ValueError(f"this solver has {len(self.point_indices)} point constraints: pass points (L, 3)")
            Z = np.asarray(points, dtype=np.float64)
            want = (b, len(self.point_indices), 3) if batch else (len(self.point_indices), 3)
            if Z.shape != want:
                raise ValueError(f"points must be {want}, got {Z.shape}")
            Z = Z if batch else Z[None]
            pos = np.full(self.n_vertices, -1, np.int64)
            pos[self._keep] = np.arange(len(self._keep))
            np.add.at(rhs, pos[self.point_indices],
                      (self.point_weights[None, :, None] * Z).transpose(1, 0, 2).reshape(-1, 3 * b))
        Y = np.zeros((b, self.n_vertices, 3))
        if len(self._keep):
            X = np.asarray(self._solve(rhs)).reshape(len(self._keep), b, 3)
            Y[:, self._keep] = np.moveaxis(X, 1, 0)
        if len(self._free_comps):
            anc = None if anchor_position is None else np.asarray(anchor_position, np.float64)
            for i in range(b):
                self._place_free_components(Y[i], None if anc is None else (anc if anc.ndim == 1 else anc[i]))
        return Y if batch else Y[0]

    def solve_columns(self, edges: np.ndarray, point_rhs: np.ndarray | None = None) -> np.ndarray:
        """Raw solves for r right-hand sides given side by side: ``edges`` (2m, r), row 2k + j - 2
        holding edge j of triangle k (the layout of ``template_edges(...).reshape(2m, 3)``, with
        several such column blocks next to each other) -> (n, r).

        ``edges`` may be a scipy sparse matrix (most of a Jacobian's columns are zero on most
        triangles). ``point_rhs`` (L, r) or None: w_l z_l-style targets added at the solver's constrained
        vertices (a column block without point targets passes zeros there). No anchor placement:
        each component without point constraints keeps its eliminated vertex at the origin, which
        makes the solve linear in (edges, point_rhs), so solutions of separate column blocks can
        be combined linearly and then placed once with :meth:`place`."""
        E = edges if sp.issparse(edges) else np.asarray(edges, dtype=np.float64)
        if E.ndim != 2 or E.shape[0] != 2 * self.n_faces:
            raise ValueError(f"edges must be (2m = {2 * self.n_faces}, r), got {E.shape}")
        rhs = self._GtC @ E
        if sp.issparse(rhs):
            rhs = rhs.toarray()
        if point_rhs is not None and self.point_indices.size:
            Pz = np.asarray(point_rhs, dtype=np.float64)
            if Pz.shape != (len(self.point_indices), E.shape[1]):
                raise ValueError(f"point_rhs must be ({len(self.point_indices)}, {E.shape[1]}), got {Pz.shape}")
            pos = np.full(self.n_vertices, -1, np.int64)
            pos[self._keep] = np.arange(len(self._keep))
            np.add.at(rhs, pos[self.point_indices], self.point_weights[:, None] * Pz)
        Y = np.zeros((self.n_vertices, E.shape[1]))
        if len(self._keep):
            Y[self._keep] = self._solve(rhs)
        return Y

    def edge_rows(self, Y: np.ndarray) -> np.ndarray:
        """G Y: (2m, r) edge rows (row 2k + j - 2 = y_kj - y_k1) of r columns of vertex
        coordinates Y (n, r), e.g. the column blocks of :meth:`solve_columns`."""
        return self._G @ np.asarray(Y, np.float64)

    def place(self, Y: np.ndarray) -> np.ndarray:
        """Translate the components without point constraints of Y (n, 3) onto the default
        anchor, in place (what :meth:`solve` does after its back-substitution); returns Y."""
        if len(self._free_comps):
            self._place_free_components(Y, None)
        return Y

    def _place_free_components(self, Y: np.ndarray, anchor_position: np.ndarray | None) -> None:
        """Translate every component without point constraints onto its anchor (in place)."""
        ref = self.reference
        free = self._free_comps
        n_comp = int(self._comp.max()) + 1
        if self.anchor == "mean":
            base = ref.mean(axis=0)
            target0 = base if anchor_position is None else np.asarray(anchor_position, np.float64)
        else:
            base = ref[self.anchor_vertex]
            target0 = base if anchor_position is None else np.asarray(anchor_position, np.float64)
        shift_all = target0 - base
        counts = np.bincount(self._comp, minlength=n_comp).astype(np.float64)
        sums_y = np.stack([np.bincount(self._comp, weights=Y[:, a], minlength=n_comp) for a in range(3)], 1)
        sums_r = np.stack([np.bincount(self._comp, weights=ref[:, a], minlength=n_comp) for a in range(3)], 1)
        mean_y = sums_y / counts[:, None]
        mean_r = sums_r / counts[:, None]
        shift = np.zeros((n_comp, 3))
        shift[free] = mean_r[free] + shift_all - mean_y[free]
        if self.anchor == "vertex":
            ca = self._comp[self.anchor_vertex]
            if ca in set(free.tolist()):
                shift[ca] = target0 - Y[self.anchor_vertex]
        is_free = np.zeros(n_comp, bool)
        is_free[free] = True
        sel = is_free[self._comp]
        Y[sel] += shift[self._comp[sel]]

    def solve_transforms(self, T: np.ndarray, **kwargs: Any) -> np.ndarray:
        """Vertices (n, 3) from per-triangle 3x3 transforms T (m, 3, 3) applied to the template
        edges: edges = T @ v_hat. Keyword arguments as :meth:`solve`."""
        return self.solve(edges_from_transforms(np.asarray(T, np.float64), self.edges_hat), **kwargs)

    def edges_of(self, Y: np.ndarray) -> np.ndarray:
        """Edge vectors (as :func:`template_edges`) of vertices Y (n, 3) or a batch (b, n, 3):
        (m, 2, 3) or (b, m, 2, 3), through the sparse edge operator (one product for a batch)."""
        Y = np.asarray(Y, np.float64)
        if Y.ndim == 2:
            return (self._G @ Y).reshape(-1, 2, 3)
        b, n = Y.shape[:2]
        E = self._G @ np.moveaxis(Y, 0, 1).reshape(n, 3 * b)                # (2m, 3 b)
        return np.moveaxis(E.reshape(-1, 2, b, 3), 2, 0)

    def edge_residual(self, Y: np.ndarray, edges: np.ndarray) -> np.ndarray:
        """(m, 2) norms of (y_kj - y_k1) - e_kj for vertices Y (n, 3) and edges (m, 2, 3)."""
        d = (self._G @ np.asarray(Y, np.float64)).reshape(-1, 2, 3) - edges
        return np.linalg.norm(d, axis=2)
