"""The prefactored "vertices from triangle edges" solver (scape_core.deformation)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from scape_core.geometry.sparse import HAVE_CHOLMOD
from scape_core.model.deformation import DeformationSolver, edge_operator, edges_from_transforms
from scape_core.geometry.mesh import template_edges, triangle_stretch
from scape_core.errors import InputError
from scape_core.geometry.rotations import rotation_from_twist


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def test_edge_operator_gives_the_template_edges(sphere):
    V, F = sphere
    G = edge_operator(F, len(V))
    assert np.allclose((G @ V).reshape(-1, 2, 3), template_edges(V, F))


@pytest.mark.parametrize("anchor", ["mean", "vertex"])
def test_template_edges_reproduce_the_template(sphere, anchor):
    V, F = sphere
    s = DeformationSolver.build(V, F, anchor=anchor, anchor_vertex=5)
    Y = s.solve(s.edges_hat)
    assert np.abs(Y - V).max() < 1e-10


def test_triangle_stretch_of_rigid_scaled_and_stretched_meshes(sphere):
    """Principal stretches: (1, 1) under a rigid motion, (c, c) under a scale by c; a flat sheet
    stretched to twice its length along x gives (2, 1) on every triangle."""
    V, F = sphere
    R = rotation_from_twist(np.array([0.3, -1.2, 0.7]))
    assert np.allclose(triangle_stretch(V @ R.T + 0.2, V, F), 1.0)
    assert np.allclose(triangle_stretch(1.7 * V @ R.T, V, F), 1.7)
    g = np.stack(np.meshgrid(np.arange(5.0), np.arange(4.0), indexing="ij"), -1).reshape(-1, 2)
    P = np.column_stack([g, np.zeros(len(g))])
    Fs = np.array(
        [[i * 4 + j, (i + 1) * 4 + j, i * 4 + j + 1] for i in range(4) for j in range(3)]
        + [[(i + 1) * 4 + j, (i + 1) * 4 + j + 1, i * 4 + j + 1] for i in range(4) for j in range(3)])
    s = triangle_stretch(P * [2.0, 1.0, 1.0] @ R.T, P, Fs)
    assert np.allclose(s, [2.0, 1.0])


def test_rigid_transform_of_every_triangle_gives_the_rigidly_moved_mesh(sphere):
    V, F = sphere
    R = rotation_from_twist(np.array([0.3, -1.2, 0.7]))
    s = DeformationSolver.build(V, F, anchor="vertex", anchor_vertex=3)
    target = V @ R.T + np.array([0.1, 0.2, -0.3])
    Y = s.solve_transforms(np.broadcast_to(R, (len(F), 3, 3)), anchor_position=target[3])
    assert np.abs(Y - target).max() < 1e-10
    # mean anchor: the mean goes where asked
    s2 = DeformationSolver.build(V, F, anchor="mean")
    Y2 = s2.solve_transforms(np.broadcast_to(R, (len(F), 3, 3)), anchor_position=target.mean(axis=0))
    assert np.abs(Y2 - target).max() < 1e-10


def test_solution_is_the_least_squares_minimiser(sphere):
    V, F = sphere
    rng = np.random.default_rng(0)
    s = DeformationSolver.build(V, F)
    e = s.edges_hat + 0.01 * rng.normal(size=s.edges_hat.shape)
    Y = s.solve(e)
    G = edge_operator(F, len(V))
    grad = G.T @ ((G @ Y).reshape(-1, 2, 3) - e).reshape(-1, 3)
    assert np.abs(grad).max() < 1e-10          # normal equations hold
    assert np.allclose(Y.mean(axis=0), V.mean(axis=0))
    r0 = np.sum(s.edge_residual(Y, e) ** 2)
    r1 = np.sum(s.edge_residual(Y + 1e-3 * rng.normal(size=Y.shape), e) ** 2)
    assert r0 < r1


def test_soft_point_constraints_and_factor_reuse(sphere):
    V, F = sphere
    ids = np.array([0, 10, 20, 30])
    s = DeformationSolver.build(V, F).with_points(ids, 1.0)
    # consistent data: template edges and template points moved by c -> the moved template exactly
    c = np.array([0.5, -0.2, 1.0])
    Y = s.solve(s.edges_hat, points=V[ids] + c)
    assert np.abs(Y - (V + c)).max() < 1e-10
    # inconsistent points with a large weight are (nearly) met; the same factorization is reused
    Z = V[ids] + np.array([[0.05, 0, 0], [0, 0.05, 0], [0, 0, 0.05], [0, 0, 0]])
    strong = s.with_points(ids, 1e6)
    Ys = strong.solve(strong.edges_hat, points=Z)
    assert np.abs(Ys[ids] - Z).max() < 1e-4
    for _ in range(2):
        assert np.allclose(strong.solve(strong.edges_hat, points=Z), Ys)
    with pytest.raises(ValueError):
        s.solve(s.edges_hat)  # points are required


def test_batch_and_backends_agree(sphere):
    V, F = sphere
    rng = np.random.default_rng(1)
    e = template_edges(V, F)[None] + 0.01 * rng.normal(size=(3, len(F), 2, 3))
    s = DeformationSolver.build(V, F, backend="splu")
    assert s.backend == "splu"
    B = s.solve(e)
    assert B.shape == (3, len(V), 3)
    assert np.allclose(B[1], s.solve(e[1]))
    if HAVE_CHOLMOD:
        c = DeformationSolver.build(V, F, backend="cholmod")
        assert c.backend == "cholmod"
        assert np.allclose(c.solve(e[2]), B[2], atol=1e-10)


def _two_spheres_three_points(sphere):
    """Two copies of the sphere side by side (two components) and a solver with point
    constraints on three vertices of the first: (V2, F2, ids, solver)."""
    V, F = sphere
    V2 = np.vstack([V, V + [1.0, 0.0, 0.0]])
    F2 = np.vstack([F, F + len(V)])
    ids = np.array([0, 5, 9])
    return V2, F2, ids, DeformationSolver.build(V2, F2, point_indices=ids, point_weights=[10.0, 20.0, 30.0])


def test_a_batch_with_point_constraints_is_one_solve_per_item(sphere):
    """The batched solve (one factor solve, right-hand sides side by side) gives each item's own
    solve: point targets per item, and the unconstrained second component of the mesh placed on
    each item's anchor."""
    V2, F2, ids, s = _two_spheres_three_points(sphere)
    rng = np.random.default_rng(2)
    e = template_edges(V2, F2)[None] + 0.01 * rng.normal(size=(3, len(F2), 2, 3))
    Z = V2[ids][None] + 0.02 * rng.normal(size=(3, len(ids), 3))
    anc = V2.mean(0) + 0.05 * rng.normal(size=(3, 3))
    B = s.solve(e, points=Z, anchor_position=anc)
    assert B.shape == (3, len(V2), 3)
    for b in range(3):
        assert np.allclose(B[b], s.solve(e[b], points=Z[b], anchor_position=anc[b]), atol=1e-12)
    assert np.abs(s.edges_of(B) - np.stack([template_edges(Y, F2) for Y in B])).max() < 1e-15
    assert np.abs(s.edges_of(B[1]) - template_edges(B[1], F2)).max() < 1e-15
    with pytest.raises(ValueError, match="points must be"):
        s.solve(e, points=Z[0])


def test_column_solves_are_linear_and_place_once_like_solve(sphere):
    """solve_columns: column blocks side by side are solved independently and linearly (no
    anchor placement), so a combination of block solutions placed once is the solve of the
    combined edges; the unconstrained second component lands where solve puts it."""
    V2, F2, ids, s = _two_spheres_three_points(sphere)
    rng = np.random.default_rng(3)
    e0 = template_edges(V2, F2) + 0.01 * rng.normal(size=(len(F2), 2, 3))
    ec = 0.01 * rng.normal(size=(2, len(F2), 2, 3))
    Z = V2[ids] + 0.02 * rng.normal(size=(len(ids), 3))
    E = np.concatenate([e0.reshape(-1, 3), ec[0].reshape(-1, 3), ec[1].reshape(-1, 3)], axis=1)
    Pz = np.zeros((len(ids), 9))
    Pz[:, :3] = Z
    Yall = s.solve_columns(E, Pz)
    assert Yall.shape == (len(V2), 9)
    beta = np.array([0.7, -1.3])
    Y = s.place(Yall[:, :3] + beta[0] * Yall[:, 3:6] + beta[1] * Yall[:, 6:9])
    assert np.abs(Y - s.solve(e0 + beta[0] * ec[0] + beta[1] * ec[1], points=Z)).max() < 1e-12
    with pytest.raises(ValueError, match="edges must be"):
        s.solve_columns(E[1:])
    with pytest.raises(ValueError, match="point_rhs must be"):
        s.solve_columns(E, Pz[:, :3])


def test_several_components_keep_their_reference_offsets():
    a = trimesh.creation.icosphere(subdivisions=1, radius=0.1)
    b = trimesh.creation.box(extents=(0.1, 0.2, 0.3))
    V = np.vstack([a.vertices, np.asarray(b.vertices) + [1.0, 0, 0]])
    F = np.vstack([a.faces, np.asarray(b.faces) + len(a.vertices)])
    V = np.vstack([V, [[5.0, 5.0, 5.0]]])  # an unreferenced vertex
    s = DeformationSolver.build(V, F)
    assert np.abs(s.solve(s.edges_hat) - V).max() < 1e-10
    shift = np.array([0.3, 0.0, -0.1])
    assert np.abs(s.solve(s.edges_hat, anchor_position=V.mean(axis=0) + shift) - (V + shift)).max() < 1e-10


def test_degenerate_triangles_and_bad_arguments_raise_input_error(sphere):
    V, F = sphere
    Fd = F.copy()
    Fd[7] = [Fd[7, 0], Fd[7, 0], Fd[7, 1]]
    with pytest.raises(InputError, match="my_template.*degenerate"):
        DeformationSolver.build(V, Fd, where="my_template")
    Vc = V.copy()
    Vc[F[3, 1]] = Vc[F[3, 0]]  # collapse a vertex onto another: zero area
    with pytest.raises(InputError, match="degenerate"):
        DeformationSolver.build(Vc, F)
    with pytest.raises(InputError, match="anchor"):
        DeformationSolver.build(V, F, anchor="centroid")
    with pytest.raises(InputError, match="out of range"):
        DeformationSolver.build(V, F, point_indices=[len(V)])


def test_edges_from_transforms_matches_a_loop(sphere):
    V, F = sphere
    rng = np.random.default_rng(2)
    T = rng.normal(size=(len(F), 3, 3))
    e = template_edges(V, F)
    out = edges_from_transforms(T, e)
    k = 17
    assert np.allclose(out[k, 0], T[k] @ e[k, 0]) and np.allclose(out[k, 1], T[k] @ e[k, 1])


@pytest.mark.parametrize("backend", ["splu", "cholmod"])
def test_with_points_reuses_the_assembly_and_matches_a_fresh_build(sphere, backend):
    """with_points reuses the edge matrix and (CHOLMOD) the symbolic factorization across point
    sets, among them ones that change which vertices are eliminated and a mesh with an isolated
    vertex whose diagonal only a point weight fills: every derived solver solves exactly as a
    solver built from scratch with the same points."""
    if backend == "cholmod" and not HAVE_CHOLMOD:
        pytest.skip("scikit-sparse not installed")
    V, F = sphere
    V = np.vstack([V, [[1.0, 1.0, 1.0]]])                    # an isolated vertex (its own component)
    iso = len(V) - 1
    rng = np.random.default_rng(3)
    e = template_edges(V, F) + 0.01 * rng.normal(size=(len(F), 2, 3))
    base = DeformationSolver.build(V, F, backend=backend)
    sets = [(np.array([0, 5, 9]), 1.0), (np.array([2, 7, 40, 41]), np.array([0.3, 2.0, 5.0, 0.1])),
            (np.array([1, iso]), 4.0), (np.array([0, 5, 9]), 1.0), (np.array([3, iso]), 0.5)]
    derived = base
    for ids, w in sets:
        derived = derived.with_points(ids, w)                # chained: the cache is shared
        fresh = DeformationSolver.build(V, F, point_indices=ids, point_weights=w, backend=backend)
        Z = V[ids] + 0.02 * rng.normal(size=(len(ids), 3))
        Yd, Yf = derived.solve(e, points=Z), fresh.solve(e, points=Z)
        assert np.abs(Yd - Yf).max() < 1e-12
        assert derived.backend == fresh.backend == backend
    assert np.allclose(base.solve(e), DeformationSolver.build(V, F, backend=backend).solve(e), atol=1e-12)
