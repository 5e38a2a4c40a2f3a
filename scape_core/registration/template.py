"""The template mesh: a closed, manifold, hole-filled mesh built from the scan of the template pose.

The SCAPE paper hole-fills the template scan with volumetric diffusion (Davis et al. 2002).
Here the volumetric step is screened Poisson reconstruction (open3d; Kazhdan & Hoppe 2013):
it fits an indicator function to the oriented points and extracts its zero level set, which
closes the scanner's holes (under the arms, crotch, soles, top of the head) with a smooth
membrane, like volumetric diffusion does. The surface is then reduced to the chosen number of
vertices (about 12,500 by default, the SCAPE template's size) by quadric-error decimation
(Garland & Heckbert) and checked: one connected component, edge-manifold, watertight, no
degenerate triangles.

Shapes: points (p, 3) float64 metres, normals (p, 3) unit (oriented outward, e.g. toward the
scanner head), result V (n, 3), F (m, 3) int64. Never imports scape_sim.
"""

from __future__ import annotations

import logging
from typing import Any, Callable
import time
from dataclasses import dataclass, field

import numpy as np

from scape_core.errors import InputError
from scape_core.geometry.mesh import check_template
from scape_core.geometry.pointcloud import remove_outliers
from scape_core.io.adapters import mesh_arrays, point_arrays
from scape_core.registration.scan_input import validate_scan

log = logging.getLogger(__name__)


DEFAULT_VERTICES = 12500

#: The fewest distinct scan points a template is built from (what ``validate_scan`` asks of the
#: point count, asked again of the distinct points and after the outlier test).
MIN_TEMPLATE_POINTS = 1000

#: The smallest bounding-box diagonal (m) of a template scan: a body is about 2 m; points within
#: 1 cm are not a body surface (or not in metres).
MIN_EXTENT_M = 0.01

#: The smallest ratio of the centred points' least to largest standard deviation (a standing body:
#: about 0.2): below it the points lie on a plane or a line and enclose no volume.
MIN_THICKNESS_RATIO = 0.01

#: What a template scan must be, said by every refusal.
_NEEDS = "a template scan must sample a closed body surface (in metres)"


@dataclass(frozen=True)
class TemplateResult:
    """vertices (n, 3), faces (m, 3) int64 and a JSON-able diagnostics dict."""

    vertices: np.ndarray
    faces: np.ndarray
    diagnostics: dict = field(default_factory=dict)


def mesh_checks(V: np.ndarray, F: np.ndarray) -> dict:
    """Topology report: components, manifold/watertight flags, Euler characteristic, genus."""
    import trimesh

    m = trimesh.Trimesh(V, F, process=False)
    e = np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1).astype(np.int64)
    _, counts = np.unique(e[:, 0] * np.int64(max(len(V), 1)) + e[:, 1], return_counts=True)  # 1-D keys: fast
    n_comp = int(trimesh.graph.connected_components(m.face_adjacency, nodes=np.arange(len(F)), min_len=1).__len__())
    chi = int(len(V) - len(counts) + len(F))
    return {
        "n_vertices": int(len(V)), "n_faces": int(len(F)), "components": n_comp,
        "edge_manifold": bool((counts <= 2).all()), "watertight": bool((counts == 2).all()),
        "boundary_edges": int((counts == 1).sum()), "euler_characteristic": chi,
        "genus": int((2 - chi) // 2) if (counts == 2).all() and n_comp == 1 else None,
        "winding_consistent": bool(m.is_winding_consistent),
    }


def _largest_component(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    m = trimesh.Trimesh(V, F, process=False)
    comps = trimesh.graph.connected_components(m.face_adjacency, nodes=np.arange(len(F)), min_len=1)
    if len(comps) <= 1:
        return V, F
    big = max(comps, key=len)
    F2 = F[np.sort(big)]
    used, inv = np.unique(F2.ravel(), return_inverse=True)
    return V[used], inv.reshape(-1, 3).astype(np.int64)


def _clean(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop degenerate / duplicate triangles and unused vertices (order kept otherwise)."""
    area2 = np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    good = (area2 > 1e-14) & (F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])
    F = F[good]
    S = np.sort(F, axis=1).astype(np.int64)
    n = np.int64(max(len(V), 1))
    if len(V) < 2**21:                  # 1-D keys (n^3 < 2^63): far faster than unique rows
        _, first = np.unique((S[:, 0] * n + S[:, 1]) * n + S[:, 2], return_index=True)
    else:
        _, first = np.unique(S, axis=0, return_index=True)
    F = F[np.sort(first)]
    used, inv = np.unique(F.ravel(), return_inverse=True)
    return V[used], inv.reshape(-1, 3).astype(np.int64)


def decimate(V: np.ndarray, F: np.ndarray, n_vertices: int, where: str = "template") -> tuple[np.ndarray, np.ndarray]:
    """Quadric-error decimation (open3d) of a closed mesh to about ``n_vertices`` vertices.

    Retries with slightly different targets until the result is a clean closed manifold.
    """
    import open3d as o3d

    src = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F.astype(np.int32)))
    last = None
    for k, jitter in enumerate((1.0, 0.99, 1.01, 0.98, 1.02)):
        target = int(round((2 * n_vertices - 4) * jitter))     # closed genus-0: m = 2n - 4
        mesh = src.simplify_quadric_decimation(target_number_of_triangles=target)
        mesh.remove_degenerate_triangles()
        mesh.remove_duplicated_triangles()
        mesh.remove_duplicated_vertices()
        mesh.remove_unreferenced_vertices()
        V2 = np.asarray(mesh.vertices, dtype=np.float64).copy()
        F2 = np.asarray(mesh.triangles, dtype=np.int64).copy()
        V2, F2 = _largest_component(*_clean(V2, F2))
        chk = mesh_checks(V2, F2)
        if not chk["watertight"] and chk["edge_manifold"]:
            import trimesh

            tm = trimesh.Trimesh(V2, F2, process=False)
            trimesh.repair.fill_holes(tm)
            trimesh.repair.fix_winding(tm)
            V2, F2 = _clean(np.asarray(tm.vertices, float), np.asarray(tm.faces, np.int64))
            chk = mesh_checks(V2, F2)
        last = (V2, F2, chk)
        if chk["watertight"] and chk["edge_manifold"] and chk["winding_consistent"]:
            return V2, F2
    V2, F2, chk = last
    raise InputError(f"{where}: decimation to {n_vertices} vertices did not give a closed manifold mesh ({chk}); "
                     f"the points may not sample one closed surface (or try another --depth or --vertices)")


def check_point_spread(P: np.ndarray, where: str = "template scan") -> None:
    """InputError naming ``where`` unless the points ``P`` (p, 3) can enclose a body: at least
    MIN_TEMPLATE_POINTS distinct points, a bounding-box diagonal of at least MIN_EXTENT_M and
    centred points of full rank (least / largest standard deviation at least MIN_THICKNESS_RATIO;
    a plane or a line encloses nothing). What Poisson reconstruction and the normal orientation
    (qhull) need; checked before either runs."""
    P = np.asarray(P, np.float64)
    ext = P.max(axis=0) - P.min(axis=0)
    diag = float(np.linalg.norm(ext))
    if diag < MIN_EXTENT_M:
        raise InputError(f"{where}: all {len(P)} points lie within {diag:.3g} m (bounding box "
                         f"{ext[0]:.3g} x {ext[1]:.3g} x {ext[2]:.3g} m, at least {MIN_EXTENT_M:g} m across "
                         f"needed); {_NEEDS}")
    n_distinct = len(np.unique(P, axis=0))
    if n_distinct < MIN_TEMPLATE_POINTS:
        raise InputError(f"{where}: only {n_distinct} distinct points (of {len(P)}), need at least "
                         f"{MIN_TEMPLATE_POINTS}; {_NEEDS}")
    sd = np.sqrt(np.maximum(np.linalg.eigvalsh(np.cov((P - P.mean(axis=0)).T)), 0.0))[::-1]   # descending
    if sd[1] < MIN_THICKNESS_RATIO * sd[0]:
        raise InputError(f"{where}: the points lie on a line (standard deviations {sd[0]:.3g}, {sd[1]:.3g}, "
                         f"{sd[2]:.3g} m along their principal axes); {_NEEDS}")
    if sd[2] < MIN_THICKNESS_RATIO * sd[0]:
        raise InputError(f"{where}: the points lie on a plane (standard deviations {sd[0]:.3g}, {sd[1]:.3g}, "
                         f"{sd[2]:.3g} m along their principal axes, the least under {MIN_THICKNESS_RATIO:g} x "
                         f"the largest); {_NEEDS}")


def build_template(
    points: np.ndarray,
    normals: np.ndarray | None = None,
    n_vertices: int = DEFAULT_VERTICES,
    depth: int = 9,
    point_weight: float = 4.0,
    remove_outlier_points: bool = True,
    where: str = "template scan",
    progress: Callable[[int, int, str], None] | None = None,
) -> TemplateResult:
    """Closed, manifold, hole-filled template from a scan of the template pose.

    points (p, 3), normals (p, 3) oriented outward (or None: estimated and oriented by
    consistent tangent planes, slower and less reliable); n_vertices: target size (>= 100);
    depth: Poisson octree depth (1-12; 9 -> ~4 mm cells over a 2 m body); point_weight: the
    screening weight (interpolation of the samples). Raises InputError naming ``where`` on bad
    input (too few or degenerate points: :func:`check_point_spread`), when a solver fails on the
    points (qhull, Poisson) or when no closed manifold mesh results. ``progress``: optional
    ``progress(done, total, what)`` over the 4 steps (outlier test and normals, screened Poisson,
    clean-up and decimation, checks), done = 0, ..., 4, ``what`` naming the step then running.
    """
    from scipy.spatial import QhullError

    t0 = time.perf_counter()
    P, N = validate_scan(points, normals, where=where, min_points=MIN_TEMPLATE_POINTS)
    if isinstance(n_vertices, (bool, np.bool_)) or not isinstance(n_vertices, (int, np.integer)) or n_vertices < 100:
        raise InputError(f"template: --vertices must be an integer >= 100, got {n_vertices!r}")
    if isinstance(depth, (bool, np.bool_)) or not isinstance(depth, (int, np.integer)) or not 1 <= depth <= 12:
        raise InputError(f"template: --depth must be an integer from 1 to 12 (the Poisson octree depth), got {depth!r}")
    if not (isinstance(point_weight, (int, float, np.integer, np.floating)) and np.isfinite(point_weight)
            and point_weight >= 0):
        raise InputError(f"template: point_weight must be a finite number >= 0, got {point_weight!r}")
    check_point_spread(P, where)
    if progress:
        progress(0, TEMPLATE_STEPS, "outlier test and normals" if N is None else "outlier test")
    if remove_outlier_points:
        keep = remove_outliers(P)
        P = P[keep]
        N = N[keep] if N is not None else None
        if len(P) < MIN_TEMPLATE_POINTS:
            raise InputError(f"{where}: only {len(P)} points pass the outlier test (of {len(keep)}), need at "
                             f"least {MIN_TEMPLATE_POINTS}; {_NEEDS}")
        check_point_spread(P, where + " (after the outlier test)")
    try:
        return _build_template(P, N, n_vertices, depth, point_weight, t0, where, progress)
    except (QhullError, RuntimeError, np.linalg.LinAlgError) as exc:
        # open3d reports qhull's and its own failures as RuntimeError: one line, naming the scan
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{where}: building the template failed ({first}); {_NEEDS}") from None


#: the steps :func:`build_template` reports
TEMPLATE_STEPS = 4


def _build_template(P: np.ndarray, N: np.ndarray | None, n_vertices: int, depth: int, point_weight: float,
                    t0: float, where: str, progress: Callable[[int, int, str], None] | None = None
                    ) -> TemplateResult:
    """:func:`build_template` once the points are checked: normals, Poisson, decimation."""
    import open3d as o3d

    def step(done: int, what: str) -> None:
        if progress:
            progress(done, TEMPLATE_STEPS, what)

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    if N is None:
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=20))
        pc.orient_normals_consistent_tangent_plane(20)
        # outward on average: normals point away from the centroid
        Nn = np.asarray(pc.normals)
        if np.einsum("ij,ij->i", Nn, P - P.mean(0)).mean() < 0:
            pc.normals = o3d.utility.Vector3dVector(-Nn)
    else:
        pc.normals = o3d.utility.Vector3dVector(N)
    step(1, f"screened Poisson (depth {depth})")
    # one thread: open3d's multi-threaded Poisson is not deterministic (the template, and so every
    # registration figure, changed from run to run); on 2 cores one thread is also faster (5.0 vs 6.2 s)
    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        pc, depth=depth, scale=1.1, linear_fit=False, n_threads=1, point_weight=point_weight)
    t_poisson = time.perf_counter() - t0
    V = np.asarray(mesh.vertices, dtype=np.float64).copy()
    F = np.asarray(mesh.triangles, dtype=np.int64).copy()
    if len(F) == 0:
        raise InputError(f"{where}: Poisson reconstruction (depth {depth}) gave no surface; {_NEEDS}")
    step(2, f"clean-up and decimation to {n_vertices} vertices")
    V, F = _largest_component(*_clean(V, F))
    if len(F) == 0:
        raise InputError(f"{where}: Poisson reconstruction (depth {depth}) gave only degenerate triangles; {_NEEDS}")
    chk0 = mesh_checks(V, F)   # marching cubes may leave a few stray boundary edges; decimate() repairs
    Vd, Fd = decimate(V, F, n_vertices, where)
    step(3, "checks")
    check_template(Vd, Fd, where + " (the built template)")
    # distance of the template to the scan points it was built from (how faithful the fill is where data exist)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(Vd).query(P[:: max(1, len(P) // 50000)], workers=-1)
    diag = {
        "method": "screened_poisson+quadric_decimation", "poisson_depth": depth, "point_weight": point_weight,
        "poisson_vertices": int(len(V)), "poisson_boundary_edges": chk0["boundary_edges"], "target_vertices": int(n_vertices),
        "scan_points_used": int(len(P)), "scan_to_template_vertex_median_m": float(np.median(d)),
        "times_s": {"poisson": t_poisson, "total": time.perf_counter() - t0},
        **mesh_checks(Vd, Fd),
    }
    log.info("template: %d vertices, %d faces, watertight=%s in %.1f s", len(Vd), len(Fd), diag["watertight"],
             diag["times_s"]["total"])
    step(TEMPLATE_STEPS, "done")
    return TemplateResult(Vd, Fd, diag)


def check_usable_template(V: np.ndarray, F: np.ndarray, where: str = "template") -> None:
    """:func:`~scape_core.geometry.mesh.check_template`, whose message for a mesh that is not a
    clean manifold says that ``scape template`` on it rebuilds a usable template from its points."""
    try:
        check_template(V, F, where)
    except InputError as exc:
        msg = str(exc)
        if any(k in msg for k in ("not manifold", "not a clean mesh", "zero-area", "expected a triangle mesh")):
            name = where if where != "template" else "MESH"
            raise InputError(f"{msg}; it cannot be used as it is, but `scape template {name} --out T.ply` "
                             f"(without --oracle) rebuilds a closed manifold template from its points") from None
        raise


def template_from_mesh(V: Any, F: np.ndarray | None = None, n_vertices: int | None = None,
                       where: str = "template") -> TemplateResult:
    """Use an existing closed mesh as the template (the ``oracle`` ablation uses the GT mesh).

    ``V`` (n, 3) and ``F`` (m, 3) arrays, or with ``F`` None any mesh
    :func:`~scape_core.io.adapters.mesh_arrays` takes (a ``trimesh.Trimesh``, an open3d
    ``TriangleMesh``, a mesh file).
    With ``n_vertices`` it is decimated to that size; otherwise kept as is. Checked manifold:
    InputError naming ``where`` otherwise, saying that ``scape template`` on the mesh (it reads
    the vertices and normals as a scan and rebuilds the surface) makes a usable template.
    """
    V, F = mesh_arrays(V, F, where)
    check_usable_template(V, F, where)
    if n_vertices is not None and n_vertices < len(V):
        V, F = decimate(V, F, n_vertices, where)
    return TemplateResult(V, F, {"method": "mesh", **mesh_checks(V, F)})


def template_from_scan(scan, n_vertices: int = DEFAULT_VERTICES, depth: int = 9,
                       progress: Callable[[int, int, str], None] | None = None) -> TemplateResult:
    """Scenario-runner stage: the template from a ``Scan`` (or a (points, normals) pair);
    ``progress`` as for :func:`build_template`."""

    P, N = point_arrays(scan)
    return build_template(P, N, n_vertices=n_vertices, depth=depth, progress=progress)
