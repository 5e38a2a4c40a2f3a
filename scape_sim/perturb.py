"""Meshes "as a registration leaves them": one perfect simulated mesh made to look like a mesh of a
real registered data set (issue 42, item 4c).

Registered meshes of one person in a public data set differ from the simulation's perfect pose
data set in ways that have nothing to do with the pose:

- vertex i is not exactly the same skin point in every mesh: the registration slides vertices
  along the surface (and skin stretches), so an edge's length between two meshes changes by far
  more than the pose explains (5th / 95th percentile ratios about 0.75 / 1.45);
- the surface area varies between meshes (about 1.3 % standard deviation, 7 % range);
- each mesh is triangulated its own way (25-40 % of the faces differ from the first mesh's), the
  vertex order being shared;
- they come in another axis convention (x up), with the origin anywhere and any heading.

:func:`perturb_registration` does each of these to one mesh (V (n, 3) m, F (m, 3)), in this order,
with the knobs of :class:`RegistrationPerturbation`:

1. **sliding** (``slide_sigma``, ``slide_smoothing_steps``): Gaussian noise per vertex, smoothed
   over the mesh graph by a few steps of the uniform Laplacian (scipy.sparse; the field is then
   correlated over a few edges, not white), projected onto each vertex's tangent plane (the
   area-weighted vertex normal of the input) and scaled so the displacement's root-mean-square
   length is ``slide_sigma``; each vertex is moved by it and, with ``reproject``, put back onto
   the input surface (its closest point, trimesh.proximity). Without reprojection the vertex stays
   off the surface by about d^2 / (2 r) (d the displacement, r the local radius of curvature: well
   under 0.1 mm for millimetre slides on a body). Edge lengths change by the field's differences
   across each edge: this is both the sliding and the skin stretch of the real data;
2. **retriangulation** (``retriangulate_fraction``): edge flips of disjoint adjacent face pairs
   until about that share of the faces differ from the input's (each flip re-cuts 2 faces); the
   vertex list and order are untouched. A flip is skipped when the new edge already exists (it
   would duplicate an edge), when either new triangle is thin (its smallest angle under
   ``min_flip_angle_deg``) or when it would fold the surface (a new normal against the pair's);
3. **scale** (``scale_sigma``): one isotropic scale per mesh, 1 + N(0, scale_sigma), about the
   mesh's centroid. The area scales with its square: the area's relative standard deviation is
   about 2 * scale_sigma, hence the default 0.0065 for the measured 1.3 % (sliding with
   reprojection keeps the area within a few 0.1 %);
4. **heading** (``random_heading``): a rotation by a uniform angle about the input's up axis (z,
   the simulation's world convention) through the centroid;
5. **axis convention** (``up_axis``): "x" re-labels the axes so the input's z (up) becomes x (a
   proper rotation: (x, y, z) -> (z, x, y) as new (x, y, z)); "z" keeps the simulation's;
6. **origin** (``random_origin``): a translation uniform in the cube [-origin_range, origin_range]^3 m.

Steps 3-6 are rigid (a similarity); only 1 and 2 change the shape, and 2 not the vertices.
Everything is drawn from the ``rng`` given (a numpy Generator, or a seed), in a fixed order: the
same rng state gives the same mesh. :func:`edge_ratio_percentiles` measures the edge-length
spread two meshes in correspondence actually have, so tests and benchmarks report what was made.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from scape_core.geometry.mesh import triangle_areas, unique_edges, vertex_normals

__all__ = [
    "NONE",
    "RIGID_ONLY",
    "RegistrationPerturbation",
    "edge_ratio_percentiles",
    "perturb_registration",
    "surface_area",
]


@dataclass(frozen=True)
class RegistrationPerturbation:
    """The knobs of :func:`perturb_registration` (defaults: the measured figures of a public data set).

    slide_sigma: m, root-mean-square length of the tangential vertex displacement (default
        0.001: with the default smoothing, two independently perturbed copies of the simulated body
        (13k vertices; edges 1.6 / 7 / 32 mm at the 5th / 50th / 95th percentile, the short ones on
        the face and hands) have edge-length ratios with 5th / 95th percentiles of about 0.70 /
        1.43, against 0.75 / 1.45 measured on real data; the pooled spread is driven by the short
        edges, and it scales with slide_sigma over the edge length, so another mesh needs another
        value: measure with :func:`edge_ratio_percentiles`). 0 turns sliding off.
    slide_smoothing_steps: uniform-Laplacian smoothing steps of the noise (step weight 0.5;
        default 2): more steps give a smoother field (longer correlation over the surface, less
        edge stretch for the same slide_sigma).
    reproject: put each slid vertex back onto the input surface (closest point; default True).
    retriangulate_fraction: share of faces re-cut by edge flips (default 0.3; 0 turns it off).
    min_flip_angle_deg: degrees, no flip makes a triangle with a smaller angle (default 10).
    scale_sigma: relative standard deviation of the per-mesh isotropic scale (default 0.0065:
        area standard deviation about 1.3 %).
    random_heading: rotate by a uniform angle in [0, 2 pi) about the up axis (default True).
    up_axis: "x" (default: the data set's convention) or "z" (the simulation's: no change).
    random_origin: translate uniformly within origin_range (default True).
    origin_range: m, half side of the cube the translation is drawn from (default 2.0).
    """

    slide_sigma: float = 0.001
    slide_smoothing_steps: int = 2
    reproject: bool = True
    retriangulate_fraction: float = 0.3
    min_flip_angle_deg: float = 10.0
    scale_sigma: float = 0.0065
    random_heading: bool = True
    up_axis: str = "x"
    random_origin: bool = True
    origin_range: float = 2.0

    def __post_init__(self) -> None:
        for name in ("slide_sigma", "scale_sigma", "origin_range", "min_flip_angle_deg"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"RegistrationPerturbation.{name} must be a finite number >= 0, got {v!r}")
        if not (0.0 <= self.retriangulate_fraction <= 1.0):
            raise ValueError(f"RegistrationPerturbation.retriangulate_fraction must be in [0, 1], "
                             f"got {self.retriangulate_fraction!r}")
        if not (isinstance(self.slide_smoothing_steps, int) and self.slide_smoothing_steps >= 0):
            raise ValueError(f"RegistrationPerturbation.slide_smoothing_steps must be an integer >= 0, "
                             f"got {self.slide_smoothing_steps!r}")
        if self.up_axis not in ("x", "z"):
            raise ValueError(f"RegistrationPerturbation.up_axis must be 'x' or 'z', got {self.up_axis!r}")


#: only the rigid parts (scale, heading, axes, origin): no sliding, no retriangulation
RIGID_ONLY = RegistrationPerturbation(slide_sigma=0.0, retriangulate_fraction=0.0)
#: nothing at all (the identity)
NONE = RegistrationPerturbation(slide_sigma=0.0, retriangulate_fraction=0.0, scale_sigma=0.0,
                                random_heading=False, up_axis="z", random_origin=False)

#: z up -> x up as a proper rotation: new (x, y, z) = old (z, x, y)
_Z_TO_X_UP = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def surface_area(V: np.ndarray, F: np.ndarray) -> float:
    """m^2, the sum of the triangle areas."""
    return float(triangle_areas(np.asarray(V, np.float64), np.asarray(F, np.int64)).sum())


def edge_ratio_percentiles(V1: np.ndarray, V2: np.ndarray, F: np.ndarray,
                           q: tuple[float, float] = (5.0, 95.0)) -> tuple[float, float]:
    """The ``q`` percentiles (default 5th, 95th) of the length ratio |e in V2| / |e in V1| over the
    unique edges of F, V1 and V2 (n, 3) in correspondence (vertex i the same point). Rigid motions
    do not change it; a scale between the meshes does (it is part of what is measured)."""
    E = unique_edges(np.asarray(F, np.int64))
    V1, V2 = np.asarray(V1, np.float64), np.asarray(V2, np.float64)
    l1 = np.linalg.norm(V1[E[:, 0]] - V1[E[:, 1]], axis=1)
    l2 = np.linalg.norm(V2[E[:, 0]] - V2[E[:, 1]], axis=1)
    ok = l1 > 0
    r = l2[ok] / l1[ok]
    lo, hi = np.percentile(r, q)
    return float(lo), float(hi)


def _adjacency(F: np.ndarray, n: int) -> sp.csr_matrix:
    """(n, n) row-normalised vertex adjacency (the uniform Laplacian's averaging operator)."""
    E = unique_edges(F)
    A = sp.coo_matrix((np.ones(2 * len(E)), (np.r_[E[:, 0], E[:, 1]], np.r_[E[:, 1], E[:, 0]])), shape=(n, n)).tocsr()
    deg = np.asarray(A.sum(axis=1)).ravel()
    return sp.diags(1.0 / np.maximum(deg, 1.0)) @ A


def _slide(V: np.ndarray, F: np.ndarray, rng: np.random.Generator, s: RegistrationPerturbation) -> np.ndarray:
    noise = rng.standard_normal(V.shape)
    if s.slide_sigma == 0:
        return V.copy()
    M = _adjacency(F, len(V))
    for _ in range(s.slide_smoothing_steps):
        noise = 0.5 * noise + 0.5 * (M @ noise)
    N = vertex_normals(V, F)
    t = noise - np.einsum("ij,ij->i", noise, N)[:, None] * N          # onto each tangent plane
    rms = float(np.sqrt(np.mean(np.einsum("ij,ij->i", t, t))))
    V2 = V + t * (s.slide_sigma / max(rms, 1e-300))
    if s.reproject:
        import trimesh

        mesh = trimesh.Trimesh(V, F, process=False)
        V2, _, _ = trimesh.proximity.closest_point(mesh, V2)
        V2 = np.asarray(V2, np.float64)
    return V2


def _min_angle(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Smallest interior angle (rad) of triangles (A, B, C), each (k, 3)."""
    def ang(p, q, r):
        u, v = q - p, r - p
        c = np.einsum("ij,ij->i", u, v) / np.maximum(np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1), 1e-300)
        return np.arccos(np.clip(c, -1.0, 1.0))
    return np.minimum(np.minimum(ang(A, B, C), ang(B, C, A)), ang(C, A, B))


def _retriangulate(V: np.ndarray, F: np.ndarray, rng: np.random.Generator,
                   s: RegistrationPerturbation) -> np.ndarray:
    """F with edge flips of disjoint adjacent face pairs until about ``retriangulate_fraction`` of
    the faces differ (or no admissible pair is left); the vertices are untouched."""
    import trimesh

    m = trimesh.Trimesh(V, F, process=False)
    adj = np.asarray(m.face_adjacency, np.int64)
    order = rng.permutation(len(adj))
    F2 = F.copy()
    target = round(s.retriangulate_fraction * len(F) / 2)
    if target == 0 or len(adj) == 0:
        return F2
    ab = np.asarray(m.face_adjacency_edges, np.int64)               # the shared edge (a, b)
    cd = np.asarray(m.face_adjacency_unshared, np.int64)            # (c in f1, d in f2)
    a, b, c, d = ab[:, 0], ab[:, 1], cd[:, 0], cd[:, 1]
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    pair_n = fn[adj[:, 0]] + fn[adj[:, 1]]
    # new faces (c, d, a) and (d, c, b), oriented like the pair (swap c, d where they are not)
    n1 = np.cross(V[d] - V[c], V[a] - V[c])
    swap = np.einsum("ij,ij->i", n1, pair_n) < 0
    c, d = np.where(swap, d, c), np.where(swap, c, d)
    n1 = np.cross(V[d] - V[c], V[a] - V[c])
    n2 = np.cross(V[c] - V[d], V[b] - V[d])
    ok = (np.einsum("ij,ij->i", n1, pair_n) > 0) & (np.einsum("ij,ij->i", n2, pair_n) > 0)
    lim = np.radians(s.min_flip_angle_deg)
    ok &= (_min_angle(V[c], V[d], V[a]) > lim) & (_min_angle(V[d], V[c], V[b]) > lim)
    ok &= c != d
    n = len(V)
    E = unique_edges(F)
    edges = set((E[:, 0] * np.int64(n) + E[:, 1]).tolist())
    used = np.zeros(len(F), bool)
    done = 0
    for k in order:
        if done >= target:
            break
        f1, f2 = adj[k]
        if not ok[k] or used[f1] or used[f2]:
            continue
        ck, dk = int(c[k]), int(d[k])
        key = min(ck, dk) * n + max(ck, dk)
        if key in edges:                                            # the new edge exists: would duplicate it
            continue
        ak, bk = int(a[k]), int(b[k])
        edges.discard(min(ak, bk) * n + max(ak, bk))
        edges.add(key)
        F2[f1], F2[f2] = (ck, dk, ak), (dk, ck, bk)
        used[[f1, f2]] = True
        done += 1
    return F2


def perturb_registration(V: np.ndarray, F: np.ndarray, rng: np.random.Generator | int | None = None,
                         settings: RegistrationPerturbation = RegistrationPerturbation()
                         ) -> tuple[np.ndarray, np.ndarray]:
    """(V2 (n, 3) m, F2 (m, 3)): one mesh V (n, 3) m, F (m, 3) as a registration leaves it (sliding,
    retriangulation, scale, heading, axis convention, origin; the module docstring). Vertex i of V2
    is vertex i of V moved (the order is kept); F2 has F's rows except the re-cut ones. ``rng``: a
    numpy Generator (advanced) or a seed; the same state gives the same result."""
    s = settings
    if not isinstance(s, RegistrationPerturbation):
        raise TypeError(f"settings must be RegistrationPerturbation, got {type(s).__name__}")
    rng = np.random.default_rng(rng)
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise ValueError(f"V must be (n, 3) and F (m, 3), got {V.shape} and {F.shape}")
    # every draw is made whether or not its knob is on, so one knob does not shift the others' draws
    V2 = _slide(V, F, rng, s)
    F2 = _retriangulate(V2, F, rng, s)
    scale = 1.0 + s.scale_sigma * rng.standard_normal()
    heading = rng.uniform(0.0, 2.0 * np.pi)
    offset = rng.uniform(-1.0, 1.0, 3) * s.origin_range
    centre = V2.mean(axis=0)
    V2 = centre + scale * (V2 - centre)
    if s.random_heading:
        ch, sh = np.cos(heading), np.sin(heading)
        Rz = np.array([[ch, -sh, 0.0], [sh, ch, 0.0], [0.0, 0.0, 1.0]])
        V2 = centre + (V2 - centre) @ Rz.T
    if s.up_axis == "x":
        V2 = V2 @ _Z_TO_X_UP.T
    if s.random_origin:
        V2 = V2 + offset
    return V2, F2
