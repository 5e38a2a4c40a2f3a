"""Benchmark: one joint (b) step of the completion (Y and beta for fixed part rotations).

    python -m benchmarks.bench_completion_step [--model model.npz] [--data DIR] [--constrained 8000]
        [--repeats 20] [--components 10]

Step (b) of the completion's alternation solves Y (n, 3) and the shape coefficients beta (d,)
jointly for fixed part rotations R: Y = Y_0 + sum_c beta_c Y_c, where Y_0 solves the edges
R mu u with the point targets and each Y_c the edges R B_c u without them, then beta from the
d x d normal equations. Two implementations of the same algebra, timed in the same run on the
same model, rotations and constraint set:

- ``column blocks`` (what :mod:`scape_core.completion` uses): the d + 1 edge sets built by two
  matmuls batched over the triangles straight into the solver's row layout (2m, 3 (d + 1)), one
  back-substitution with all 3 (d + 1) right-hand sides (``DeformationSolver.solve_columns``),
  beta from one Gram matrix of the stacked residuals;
- ``per-basis batch`` (the baseline, the implementation before 2026-12-18): e_c = R_k B_ck u_k as
  a (d, m, 2, 3) batch (R_k times the basis matrices side by side, then times u_k), the batched ``DeformationSolver.solve`` (which moves the batch axis into
  the right-hand side and back), residuals by ``edges_of``, beta from per-basis inner products.

The constraint set is ``--constrained`` random vertices with weight 0.1 and targets 1 cm off
the template (the scan term's structure: a fixed set of vertices, one factorization); the
rotations are random (0.3 rad per axis). Prints the time per step of each, their ratio and the
largest difference between the two Y (m). Then the factorization a completion makes once per
correspondence round: a fresh ``DeformationSolver.build`` with the point set against
``with_points`` (the assembled edge matrix and CHOLMOD's symbolic factorization reused), best of
``--repeats`` random point sets, and the largest difference between their solves. Last, the
Jacobian one Gauss-Newton iteration of :mod:`scape_core.completion.gauss_newton` solves for, dY/dw of every part
rotation (the rigid share and the pose deformations' through Q): ``sparse rows`` (what the fit
uses: the edge columns as a CSR matrix with the model's fixed pattern, a triangle moving with at
most 5 parts, then one back-substitution) against ``dense columns`` (the baseline, the
implementation before 2026-12-22: a (m, 2, L, 3, 3) array filled by fancy indexing, mostly zeros),
and the largest difference between the two Jacobians. Needs a model with a shape space
(``--model``, else one is learned from the data set as in ``bench_completion``).

Without ``--model`` the data set is ``--data`` (used as given; the model is then learned in every
run), else the default generated one, and the model comes from the keyed cache
(:mod:`benchmarks.cache`, under ``$SCAPE_BENCH_CACHE``, default /tmp/scape_bench_cache):
``data-DIGEST`` keyed on poses, bodies, seed, tissue, stance jitter and the package and anny
versions; ``model-DIGEST/model.npz`` keyed on that data set's key, ``--components`` and the
learning settings (shared with ``bench_completion`` and ``bench_animation``). ``--no-cache``
generates and learns both afresh in a temporary folder.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from benchmarks.cache import add_cache_arg


def per_basis_step(mdl, solver, R, ids, w, Z, u, lam):
    """The baseline: the (b) step with one batched solve over the d basis edge sets."""
    from scape_core.model.deformation import edges_from_transforms

    Rk = R[mdl.parts]
    m, d = len(Rk), mdl.d
    e0 = edges_from_transforms(Rk @ mdl.mu, u)
    # (R_k B_ck) u_k for every c: R_k [B_0k .. B_dk], rows regrouped by (a, c), times u_k
    Bcat = mdl.B.transpose(1, 2, 0, 3).reshape(m, 3, 3 * d)
    P = np.matmul(Rk, Bcat).reshape(m, 3 * d, 3)
    ec = np.ascontiguousarray(np.matmul(P, np.swapaxes(u, 1, 2)).reshape(m, 3, d, 2).transpose(2, 0, 3, 1))
    Y0 = solver.solve(e0, points=Z)
    r0 = (solver.edges_of(Y0) - e0).reshape(-1)
    p0 = Y0[ids] - Z
    Yc = solver.solve(ec, points=np.zeros((d,) + Z.shape))
    rc = (solver.edges_of(Yc) - ec).reshape(d, -1)
    sw = np.sqrt(w)
    pcf = (Yc[:, ids] * sw[None, :, None]).reshape(d, -1)
    p0w = (p0 * sw[:, None]).reshape(-1)
    M = rc @ rc.T + pcf @ pcf.T + lam * np.eye(d)
    g = rc @ r0 + pcf @ p0w
    beta = -np.linalg.solve(M, g)
    return Y0 + np.einsum("c,cna->na", beta, Yc), beta


def dense_rotation_columns(mdl, R, beta, E):
    """The baseline: d edges / dw (m, 2, L, 3, 3) as a dense array (pose_gn before 2026-12-22)."""
    from scape_core.completion.gauss_newton import axes_cross
    from scape_core.geometry.rotations import right_jacobian_inv

    m, L = len(mdl.parts), mdl.L
    rows = np.arange(m)
    cols = np.zeros((m, 2, L, 3, 3))
    cols[rows, :, mdl.parts] = axes_cross(E)
    model = mdl.m
    sk = model.skeleton
    tj = np.asarray(model.triangle_joints)
    AV = mdl.m.regression_edges
    S = mdl.S(beta)
    RSt = np.swapaxes(R[mdl.parts] @ S, 1, 2)
    Dt = np.swapaxes(right_jacobian_inv(sk.joint_twists(R)) @ np.swapaxes(R[sk.joint_child], 1, 2), 1, 2)
    child, par = np.asarray(sk.joint_child)[tj], np.asarray(sk.joint_parent)[tj]
    for slot in range(2):
        e = np.matmul(AV[:, slot], RSt).reshape(m, 2, 3, 3)
        de = np.matmul(Dt[tj[:, slot]][:, None], e)
        cols[rows, :, child[:, slot]] += de
        cols[rows, :, par[:, slot]] -= de
    return cols


def _time(f, repeats):
    f()
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = f()
    return (time.perf_counter() - t0) / repeats, out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None)
    ap.add_argument("--data", default=None)
    ap.add_argument("--components", type=int, default=10)
    ap.add_argument("--constrained", type=int, default=8000)
    ap.add_argument("--repeats", type=int, default=20)
    add_cache_arg(ap)
    args = ap.parse_args(argv)

    from scape_core.completion.alternation import CompletionModel, AlternationProblem
    from scape_core.model.scape_model import ScapeModel
    from scape_core.geometry.rotations import rotation_from_twist

    if args.model:
        model = ScapeModel.load(args.model)
    else:
        from benchmarks.bench_completion import _dataset, trained_model

        model = trained_model(_dataset(args.data, fresh=args.no_cache), args.components, fresh=args.no_cache)[0]
    if not model.has_shape_model:
        raise SystemExit(f"{args.model}: the model has no shape space; the (b) step then solves Y alone")
    rng = np.random.default_rng(0)
    mdl = CompletionModel(model, None)
    R = np.stack([rotation_from_twist(rng.normal(size=3) * 0.3) for _ in range(mdl.L)])
    k = min(args.constrained, model.n_vertices)
    ids = np.sort(rng.choice(model.n_vertices, k, replace=False))
    w = np.full(k, 0.1)
    Z = model.template_vertices[ids] + 0.01 * rng.normal(size=(k, 3))
    solver = model.solver.with_points(ids, w)
    lam = 1e-3
    prob = AlternationProblem(mdl, lam, True)
    u = mdl.unrotated(R)
    t_new, (Y_new, b_new, _) = _time(lambda: prob.solve_b(solver, R, ids, w, Z, u, None), args.repeats)
    t_old, (Y_old, b_old) = _time(lambda: per_basis_step(mdl, solver, R, ids, w, Z, u, lam), args.repeats)
    dY = float(np.abs(Y_new - Y_old).max())
    print(f"(b) step, {model.n_vertices} vertices, {model.n_faces} triangles, d = {mdl.d}, "
          f"{k} constrained vertices, {solver.backend}, mean of {args.repeats}")
    print(f"{'implementation':>18s} {'ms / step':>10s} {'ratio':>6s}")
    print(f"{'per-basis batch':>18s} {t_old * 1e3:10.1f} {1.0:6.2f}")
    print(f"{'column blocks':>18s} {t_new * 1e3:10.1f} {t_new / t_old:6.2f}")
    print(f"largest |Y difference| {dY:.2e} m, |beta difference| {float(np.abs(b_new - b_old).max()):.2e}")

    # the factorization each correspondence round makes: a fresh build against with_points, which
    # reuses the assembled edge matrix and (CHOLMOD) the symbolic factorization
    from scape_core.model.deformation import DeformationSolver

    sets = [np.sort(rng.choice(model.n_vertices, k, replace=False)) for _ in range(args.repeats)]
    base = model.solver
    fresh = lambda i: DeformationSolver.build(base.reference, base.faces, anchor=base.anchor,  # noqa: E731
                                              anchor_vertex=base.anchor_vertex, point_indices=sets[i],
                                              point_weights=0.1, backend=base.backend)
    t_fresh = min(_time(lambda: fresh(i), 1)[0] for i in range(len(sets)))
    t_reuse = min(_time(lambda: base.with_points(sets[i], 0.1), 1)[0] for i in range(len(sets)))
    e = mdl.edges_fixed(R, u)
    targets = [model.template_vertices[ids_] + 0.01 for ids_ in sets]
    dF = max(float(np.abs(fresh(i).solve(e, points=targets[i])
                          - base.with_points(sets[i], 0.1).solve(e, points=targets[i])).max()) for i in range(3))
    print(f"\nfactorization per correspondence round ({k} constrained vertices, best of {len(sets)} point sets)")
    print(f"{'implementation':>18s} {'ms':>10s} {'ratio':>6s}")
    print(f"{'fresh build':>18s} {t_fresh * 1e3:10.1f} {1.0:6.2f}")
    print(f"{'with_points':>18s} {t_reuse * 1e3:10.1f} {t_reuse / t_fresh:6.2f}")
    print(f"largest |Y difference| between the two solvers' solves {dF:.2e} m")

    # the Gauss-Newton iteration's Jacobian: every part rotation's columns, built and solved
    from scape_core.completion.gauss_newton import model_mesh, rotation_edge_columns

    beta = 0.5 * rng.normal(size=mdl.d)
    _, cache = model_mesh(mdl, R, beta, np.zeros(3))
    L = mdl.L
    t_dense, J_dense = _time(lambda: base.solve_columns(dense_rotation_columns(mdl, R, beta, cache["E"])
                                                       .reshape(-1, 9 * L)), args.repeats)
    t_sparse, J_sparse = _time(lambda: base.solve_columns(rotation_edge_columns(mdl, R, beta, cache["E"],
                                                                                sparse=True)), args.repeats)
    dJ = float(np.abs(J_dense - J_sparse).max())
    C = rotation_edge_columns(mdl, R, beta, cache["E"], sparse=True)
    print(f"\nGauss-Newton Jacobian dY/dw ({L} parts, {9 * L} right-hand sides, "
          f"{C.nnz} of {C.shape[0] * C.shape[1]} edge entries non-zero), mean of {args.repeats}")
    print(f"{'implementation':>18s} {'ms':>10s} {'ratio':>6s}")
    print(f"{'dense columns':>18s} {t_dense * 1e3:10.1f} {1.0:6.2f}")
    print(f"{'sparse rows':>18s} {t_sparse * 1e3:10.1f} {t_sparse / t_dense:6.2f}")
    print(f"largest |dY/dw difference| {dJ:.2e} m/rad")
    return {"per_basis_ms": t_old * 1e3, "column_blocks_ms": t_new * 1e3, "max_dY_m": dY,
            "fresh_build_ms": t_fresh * 1e3, "with_points_ms": t_reuse * 1e3, "max_factor_dY_m": dF,
            "jacobian_dense_ms": t_dense * 1e3, "jacobian_sparse_ms": t_sparse * 1e3, "max_dJ": dJ}


if __name__ == "__main__":
    main()
