"""Non-rigid registration: recovers a deformed copy, bridges holes, ignores outliers, reports failure."""

from __future__ import annotations

import numpy as np
import pytest

from scape_core.errors import InputError
from scape_core.registration.anderson import Anderson
from scape_core.registration.nonrigid import register
from scape_core.registration.markers import MarkerPairs
from scape_core.registration.config import (
    ArapPrior,
    FitChecks,
    LevelSchedule,
    PassSchedule,
    RegistrationConfig,
)
from scape_core.geometry.mesh import check_template
from scape_core.registration.pipeline import refine, refine_schedule, register_scan
from scape_core.registration.prepared import PreparedTemplate, bind_markers
import functools


# ---- shared helpers (also used by test_correspondence.py and test_template.py)


@functools.lru_cache(maxsize=1)
def small_body(n_vertices: int = 2500):
    from scape_core.registration.template import decimate
    from scape_sim.subjects import template_body

    V, F = template_body()
    return decimate(V, F, n_vertices)


def deform(V: np.ndarray) -> np.ndarray:
    """A smooth non-rigid deformation: a twist about z growing with height, a 3 % scale and a bulge."""
    z = V[:, 2]
    ang = np.radians(10.0) * (z - z.min()) / np.ptp(z)
    c, s = np.cos(ang), np.sin(ang)
    X = np.column_stack([c * V[:, 0] - s * V[:, 1], s * V[:, 0] + c * V[:, 1], z]) * 1.03
    X[:, 1] += 0.01 * np.sin(6.0 * z)
    return X + np.array([0.05, -0.02, 0.0])


def samples(V, F, n=60000, seed=0, noise=0.0):
    import trimesh

    m = trimesh.Trimesh(V, F, process=False)
    P, fid = trimesh.sample.sample_surface(m, n, seed=seed)
    N = m.face_normals[fid]
    if noise:
        P = P + np.random.default_rng(seed).normal(0, noise, P.shape)
    return P, N


def marker_vertices(V, k=10, seed=0):
    from scape_core.geometry.pointcloud import farthest_point_sampling

    return farthest_point_sampling(V, k, seed)


def tangential_slide(X: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(n, 3) m: a smooth displacement of up to ~15 mm along the surface (normal part removed),
    which point-to-plane data cannot see."""
    from scape_core.geometry.mesh import vertex_normals

    Nx = vertex_normals(X, F)
    z = X[:, 2]
    d = np.column_stack([np.sin(9 * z), np.cos(7 * z), np.sin(5 * z + 1)]) * 0.015
    return d - (d * Nx).sum(1, keepdims=True) * Nx


@pytest.fixture(scope="module")
def body():
    V, F = small_body()
    X = deform(V)
    ids = marker_vertices(V, 10)
    return V, F, X, ids


def _markers(F, ids, X):
    return MarkerPairs.from_vertices(F, ids, X[ids])


def test_recovers_deformed_copy(body):
    V, F, X, ids = body
    P, N = samples(X, F, seed=1)
    r = register(V, F, P, N, _markers(F, ids, X))
    err = np.linalg.norm(r.vertices - X, axis=1)
    assert r.converged, r.message
    assert r.vertices.shape == V.shape
    assert err.mean() < 0.004 and np.median(err) < 0.003
    assert r.residual_median < 0.001
    assert r.iterations >= len(RegistrationConfig().levels.stiffness)


def test_template_rest_shape_undoes_a_start_that_slid_along_the_surface(body):
    """Point-to-plane data cannot see sliding; only the regulariser can. With the template as the
    ARAP rest shape a start whose vertices slid ~14 mm along the surface is pulled back, with the
    start itself as the rest shape the slide stays, and the distortion test reports that fit
    unconverged (the slide stretches the template: distortion about 0.065 against 0.001; the test
    uses the threshold 0.045 of the twenty-fifth session: the default, 0.07, is set for whole-body
    fits whose joints are softened, and a 14 mm slide of this small body passes it)."""
    V, F, X, ids = body
    P, N = samples(X, F, seed=1)
    d = tangential_slide(X, F)
    start = X + d
    errs = {}
    for rest in ("template", "init"):
        cfg = RegistrationConfig(arap=ArapPrior(rest_shape=rest), checks=FitChecks(fail_distortion=0.045))
        r = register(V, F, P, N, _markers(F, ids, X), initial_vertices=start, config=cfg)
        if rest == "template":
            assert r.converged, r.message
        else:
            assert not r.converged and "distortion" in r.message and r.residual_median < 0.002
        errs[rest] = float(np.linalg.norm(r.vertices - X, axis=1).mean())
    start_err = float(np.linalg.norm(d, axis=1).mean())
    assert errs["template"] < 0.4 * start_err
    assert errs["init"] > 0.7 * start_err
    with pytest.raises(InputError, match="rest_shape"):
        RegistrationConfig(arap=ArapPrior(rest_shape="previous"))


def test_clicks_hold_through_the_fine_levels(body):
    """Exact clicks are honoured at the end: with the default constant marker weight the fit from a
    start that slid along the surface ends within 2 mm of every click, and closer to the truth than
    with the old schedule fading the clicks to 0.1 at the finest level."""
    V, F, X, ids = body
    P, N = samples(X, F, seed=1)
    d = tangential_slide(X, F)
    m = _markers(F, ids, X)
    out = {}
    for name, cfg in (("default", RegistrationConfig()),
                      ("fading", RegistrationConfig(levels=LevelSchedule(marker_weight=(10.0, 3.0, 1.0, 0.3, 0.1))))):
        r = register(V, F, P, N, m, initial_vertices=X + d, config=cfg)
        assert r.converged, r.message
        out[name] = (float(np.linalg.norm(m.positions(r.vertices, F) - m.targets, axis=1).max()),
                     float(np.linalg.norm(r.vertices - X, axis=1).mean()))
    assert out["default"][0] < 0.002 < out["fading"][0], out
    assert out["default"][1] < out["fading"][1], out
    for bad in (-0.1, float("nan")):
        with pytest.raises(InputError, match="cc_weight"):
            RegistrationConfig(passes=PassSchedule(cc_weight=bad))


def test_smoothed_rotations_keep_rigid_motions_and_smooth_the_rotation_field(body):
    """The ARAP local step with averaged covariances (rotation_smoothing) still returns the exact
    rotation of a rigid motion, and gives a smoother rotation field on a noisy deformation."""
    from scipy.spatial.transform import Rotation

    from scape_core.registration.nonrigid import ArapSolver

    V, F, _, _ = body
    Rg = Rotation.from_rotvec([0.3, -0.5, 0.9]).as_matrix()
    Xr = V @ Rg.T + np.array([0.1, 0.2, -0.3])
    rng = np.random.default_rng(3)
    Xn = V + rng.normal(scale=0.002, size=V.shape)
    spread = {}
    for steps in (0, 8):
        a = ArapSolver(V, F, None, steps)
        assert np.abs(a.rotations(Xr) - Rg).max() < 1e-9
        R = a.rotations(Xn)
        i, j = a.edges[:, 0], a.edges[:, 1]
        spread[steps] = float(np.linalg.norm(R[i] - R[j], axis=(1, 2)).mean())
    assert spread[8] < 0.3 * spread[0]
    with pytest.raises(InputError, match="rotation_smoothing"):
        RegistrationConfig(arap=ArapPrior(rotation_smoothing=-1))


def test_arap_local_and_global_steps_match_their_per_edge_definitions(body):
    """The covariances and the right-hand side are computed by one-ring sparse products folded
    from the rest edges and weights; they equal the per-edge sums they stand for, also after
    the edge weights are scaled (joint softening)."""
    from scape_core.registration.nonrigid import ArapSolver
    from scape_core.geometry.rotations import nearest_rotation

    V, F, _, _ = body
    rng = np.random.default_rng(5)
    X = V + rng.normal(scale=0.005, size=V.shape)
    a = ArapSolver(V, F, None, 0)
    for scaled in (False, True):
        if scaled:
            a.scale_edges(rng.uniform(0.1, 1.0, len(a.edges)))
        i, j = a.edges[:, 0], a.edges[:, 1]
        outer = (a.w2 / 2)[:, None, None] * a.e0[:, :, None] * (X[i] - X[j])[:, None, :]   # (E, 3, 3)
        S = np.zeros((len(V), 3, 3))
        np.add.at(S, i, outer)
        np.add.at(S, j, outer)
        assert np.abs(a.rotations(X) - nearest_rotation(S.transpose(0, 2, 1))).max() < 1e-9
        R = nearest_rotation(rng.normal(size=(len(V), 3, 3)))
        r = (a.w2 / 2)[:, None] * np.einsum("eab,eb->ea", R[i] + R[j], a.e0)             # (E, 3)
        rhs = np.zeros((len(V), 3))
        np.add.at(rhs, i, r)
        np.add.at(rhs, j, -r)
        assert np.abs(a.rhs_arap(R) - rhs).max() < 1e-12 * max(1.0, np.abs(rhs).max())


def test_template_geodesics_match_dijkstra_and_are_kept_on_the_prepared_template(body):
    """The per-template geodesic rows (shared by CC and the MLS start) equal a fresh Dijkstra,
    in the order asked, repeats included; they are kept on the prepared template, and a second
    call computes nothing new (the same row objects). Without a prepared template nothing is
    kept between calls; a prepared template of another mesh is refused."""
    from scape_core.geometry.mesh import geodesic_from
    from scape_core.registration.geodesics import template_geodesics

    V, F, _, _ = body
    pt = PreparedTemplate(V, F)
    src = np.array([5, 17, 5, 400])
    G = template_geodesics(V, F, src, template=pt)
    assert np.array_equal(G, geodesic_from(V, F, src))
    rows = pt.geodesic_rows
    assert sorted(rows) == [5, 17, 400] and not rows[5].flags.writeable
    kept = {v: rows[v] for v in rows}
    G2 = template_geodesics(V, F, src[::-1], template=pt)
    assert np.array_equal(G2, G[::-1]) and len(rows) == 3 and all(rows[v] is kept[v] for v in kept)
    assert np.array_equal(template_geodesics(V, F, src), G)        # a fresh one for this call
    with pytest.raises(InputError, match="prepared template"):
        template_geodesics(V * 1.02, F, src, template=pt)


def test_without_normals_same_quality(body):
    V, F, X, ids = body
    P, _ = samples(X, F, seed=2)
    r = register(V, F, P, None, _markers(F, ids, X))
    err = np.linalg.norm(r.vertices - X, axis=1)
    assert r.converged and err.mean() < 0.005


def test_hole_is_bridged_smoothly(body):
    V, F, X, ids = body
    P, N = samples(X, F, seed=3)
    centre = X[np.argmin(np.abs(X[:, 2] - np.median(X[:, 2])) + np.abs(X[:, 1] - X[:, 1].min()))]  # front of the torso
    hole = np.linalg.norm(P - centre, axis=1) < 0.08
    r = register(V, F, P[~hole], N[~hole], _markers(F, ids, X))
    in_hole = np.linalg.norm(X - centre, axis=1) < 0.06
    assert in_hole.sum() >= 5
    err = np.linalg.norm(r.vertices - X, axis=1)
    assert err[in_hole].max() < 0.015          # follows its neighbours, not pulled to the rim
    # smooth: each hole vertex near the mean of its neighbours (no spikes)
    import trimesh

    m = trimesh.Trimesh(r.vertices, F, process=False)
    nb = m.vertex_neighbors
    lap = np.array([np.linalg.norm(r.vertices[i] - r.vertices[nb[i]].mean(0)) for i in np.flatnonzero(in_hole)])
    lap0 = np.array([np.linalg.norm(X[i] - X[nb[i]].mean(0)) for i in np.flatnonzero(in_hole)])
    assert lap.max() < 2.0 * lap0.max() + 0.002


def test_outliers_do_not_pull_vertices(body):
    V, F, X, ids = body
    P, N = samples(X, F, seed=4, noise=0.001)
    rng = np.random.default_rng(0)
    lo, hi = X.min(0) - 0.1, X.max(0) + 0.1
    far = rng.uniform(lo, hi, (1500, 3))
    # a dense clump 4 cm in front of the chest (a mixed-pixel / stray-object cluster)
    c = X[np.argmin(X[:, 1])] + np.array([0.0, -0.04, 0.0])
    clump = c + rng.normal(0, 0.004, (300, 3))
    PP = np.vstack([P, far, clump])
    NN = np.vstack([N, np.tile([0.0, 0.0, 1.0], (len(far) + len(clump), 1))])
    r = register(V, F, PP, NN, _markers(F, ids, X))
    err = np.linalg.norm(r.vertices - X, axis=1)
    assert r.converged
    assert err.mean() < 0.005
    assert err.max() < 0.03
    assert r.levels[-1]["outliers_removed"] >= 1000
    # register_scan drops them once, before CC and every pass, and reports how many it dropped
    tm = {f"m{i}": V[j] for i, j in enumerate(ids)}
    sm = {f"m{i}": X[j] for i, j in enumerate(ids)}
    r2, _ = register_scan(V, F, PP, NN, tm, sm, use_cc=False,
                          config=RegistrationConfig(passes=PassSchedule(stiff_passes=1, refine_passes=0)))
    assert r2.levels[-1]["outliers_removed"] == r.levels[-1]["outliers_removed"]


def test_prepare_scan_averages_then_drops_isolated_points(body):
    """``prepare_scan`` averages the scan on ``scan.voxel`` and then drops the isolated averaged
    points; ``coarser_scan`` averages a prepared scan again for the proxy passes, and gives the
    scan back when it is that coarse already."""
    from scape_core.registration.config import ScanPreparation
    from scape_core.registration.scan_input import coarser_scan, prepare_scan

    V, F, X, ids = body
    P, N = samples(X, F, seed=6)
    stray = X.max(0) + 0.2
    scan = prepare_scan(np.vstack([P, stray]), np.vstack([N, [0.0, 0.0, 1.0]]), RegistrationConfig())
    assert len(scan.points) < len(P) and scan.n_removed >= 1
    assert np.linalg.norm(scan.points - stray, axis=1).min() > 0.1
    assert scan.normals_given and np.allclose(np.linalg.norm(scan.normals, axis=1), 1.0)
    assert 0.002 < scan.spacing < 0.006
    raw = prepare_scan(P, None, RegistrationConfig(scan=ScanPreparation(voxel=0.0, remove_outliers=False)))
    assert len(raw.points) == len(P) and raw.n_removed == 0 and not raw.normals_given
    c = coarser_scan(scan, 0.008)
    assert len(c.points) < 0.6 * len(scan.points) and c.spacing > scan.spacing
    assert c.normals_given and np.allclose(np.linalg.norm(c.normals, axis=1), 1.0)
    d, _ = scan.tree.query(c.points)
    assert np.median(d) < 0.004                            # the averages lie on the scan
    assert coarser_scan(scan, 0.0) is scan and coarser_scan(scan, scan.spacing / 2) is scan
    assert scan.coarser(0.008) is scan.coarser(0.008)      # built once per voxel size


def test_unconverged_is_reported(body):
    V, F, X, ids = body
    P, N = samples(X, F, seed=5)
    part = P[:, 2] > np.percentile(P[:, 2], 93)          # only the head: most of the body has no data
    mk = _markers(F, ids, X)
    bad = MarkerPairs(mk.faces, mk.bary, mk.targets + np.array([0.0, 0.0, 0.5]), mk.weights, mk.names)
    r = register(V, F, P[part], N[part], bad)
    assert not r.converged
    assert "did not converge" in r.message
    assert np.isfinite(r.residual_median) or r.coverage < 0.3
    assert r.diagnostics["converged"] is False


def _bent(V: np.ndarray, degrees: float = 40.0, width: float = 0.04) -> np.ndarray:
    """The body bent forward about a horizontal axis at 55 % of its height, the bend spread over
    ``width`` (m): stiff above and below, the skin stretched and squeezed across the crease."""
    z = V[:, 2]
    zc = np.percentile(z, 55)
    t = np.clip((z - zc) / width * 0.5 + 0.5, 0.0, 1.0)
    ang = np.radians(degrees) * t * t * (3 - 2 * t)
    X = V.copy()
    X[:, 1] = np.cos(ang) * V[:, 1] - np.sin(ang) * (z - zc)
    X[:, 2] = zc + np.sin(ang) * V[:, 1] + np.cos(ang) * (z - zc)
    return X


def test_joint_softening_lets_a_pass_from_a_bent_fit_keep_its_crease(body):
    """Started from the truth of a bend (a fit), the isometric ARAP term pulls the crease's
    stretched skin back toward the template's shape; with the edges softened where the fit's
    rotations change (the default, 1.5 deg with the floor 0.02) the pass drifts a quarter as far
    (measured 2.7 against 11.7 mm; 6.0 with the old 3 deg / 0.1), and only there (about 16 % of the
    edges softened below half their weight; 9 % with the old setting)."""
    V, F, X, ids = body
    B = _bent(V)
    P, N = samples(B, F, seed=3)
    drift = {}
    soft = RegistrationConfig().arap.joint_softening_deg
    for th in (0.0, soft):
        r = register(V, F, P, N, _markers(F, ids, B), RegistrationConfig(arap=ArapPrior(joint_softening_deg=th)),
                     initial_vertices=B)
        assert r.converged, r.message
        drift[th] = float(np.linalg.norm(r.vertices - B, axis=1).mean())
        share = r.levels[-1]["softened_edge_share"]
        assert (share == 0.0) if th == 0 else (0.02 < share < 0.3)
    assert drift[soft] < 0.7 * drift[0.0]
    for bad in ({"joint_softening_deg": -1.0}, {"joint_softening_floor": 0.0}, {"joint_softening_floor": 1.5}):
        with pytest.raises(InputError, match="joint_softening"):
            RegistrationConfig(arap=ArapPrior(**bad))


def test_a_fit_that_stretches_the_template_far_from_its_shape_is_flagged(body):
    """The surface can fit while the correspondence is wrong, and such fits stretch the template
    (docs/registration.md calibrates the default threshold on the benchmark's scans). A body 1.3x
    taller at the same width is fitted closely and stretched (distortion about 0.02): reported
    unconverged, with its distortion, under fail_distortion 0.01, and converged under the
    default; the near-isometric deformed copy passes both."""
    V, F, X, ids = body
    P, N = samples(X, F, seed=1)
    strict = RegistrationConfig(checks=FitChecks(fail_distortion=0.01))
    ok = register(V, F, P, N, _markers(F, ids, X), strict)
    assert ok.converged and ok.distortion < 0.005
    assert ok.diagnostics["distortion"] == ok.distortion
    tall = V * np.array([1.0, 1.0, 1.3])
    Pt, Nt = samples(tall, F, seed=2)
    bad = register(V, F, Pt, Nt, _markers(F, ids, tall), strict)
    assert bad.residual_median < 0.002 and bad.coverage > 0.9       # the surface fits ...
    assert not bad.converged and "distortion" in bad.message and bad.distortion > 0.01
    assert np.isfinite(bad.vertices).all() and bad.vertices.shape == V.shape
    default = register(V, F, Pt, Nt, _markers(F, ids, tall))
    assert default.converged and default.distortion == pytest.approx(bad.distortion)
    with pytest.raises(InputError, match="fail_distortion"):
        RegistrationConfig(checks=FitChecks(fail_distortion=0.0))


def test_bad_inputs(body):
    V, F, X, ids = body
    P, N = samples(X, F, n=2000, seed=6)
    with pytest.raises(InputError, match="only 10 points"):
        register(V, F, P[:10], N[:10], _markers(F, ids, X))
    Pn = P.copy()
    Pn[3] = np.nan
    with pytest.raises(InputError, match="NaN"):
        register(V, F, Pn, N, _markers(F, ids, X))
    F2 = np.vstack([F, [[F[0, 0], F[0, 1], F[5, 2]], [F[0, 0], F[0, 1], F[9, 2]]]])
    with pytest.raises(InputError, match="not manifold"):
        check_template(V, F2)
    with pytest.raises(InputError, match="not among the template markers"):
        bind_markers(V, F, {"wrist_l": V[0], "knee_l": V[1]}, {"wrist_l": X[0], "nose": X[1]})
    with pytest.raises(InputError, match="shape"):
        register(V, F, P, N[:5], _markers(F, ids, X))


def test_register_scan_stage_with_named_markers(body):
    V, F, X, ids = body
    P, N = samples(X, F, seed=7)
    tm = {f"m{i}": V[j] for i, j in enumerate(ids)}
    sm = {f"m{i}": X[j] for i, j in enumerate(ids)}
    r, cc = register_scan(V, F, P, N, tm, sm, use_cc=False,
                          config=RegistrationConfig(passes=PassSchedule(stiff_passes=0, refine_passes=0)))
    assert cc is None and r.converged
    assert np.linalg.norm(r.vertices - X, axis=1).mean() < 0.005
    # a refining pass runs the whole schedule again from the fit and does not make it worse
    r2, _ = register_scan(V, F, P, N, tm, sm, use_cc=False,
                          config=RegistrationConfig(passes=PassSchedule(stiff_passes=0, refine_passes=1)))
    n_levels = len(RegistrationConfig().levels.stiffness)
    assert r2.converged and len([lv for lv in r2.levels if "level" in lv]) == 2 * n_levels
    assert r2.iterations > r.iterations and "refine_pass_1" in r2.times
    # (within 10 %: on this small body the pass is about neutral, 1.59 -> 1.68 mm on an AMD EPYC
    # machine, within 5 % on the machine the test was written on)
    assert np.linalg.norm(r2.vertices - X, axis=1).mean() <= np.linalg.norm(r.vertices - X, axis=1).mean() * 1.10
    # stiff passes: one level each at the stiff settings, before the refining passes
    cfg = RegistrationConfig(passes=PassSchedule(stiff_passes=2, refine_passes=1))
    steps = []
    r3, _ = register_scan(V, F, P, N, tm, sm, use_cc=False, config=cfg, progress=lambda *a: steps.append(a))
    # progress: done 0..4 over the first pass and the three that follow, each named as it starts
    assert steps == [(0, 4, "first pass"), (1, 4, "stiff pass 1 of 2"), (2, 4, "stiff pass 2 of 2"),
                     (3, 4, "refine pass 1 of 1"), (4, 4, "done")]
    lv3 = [lv for lv in r3.levels if "level" in lv]
    assert r3.converged and len(lv3) == 2 * n_levels + 2
    assert [lv["stiffness"] for lv in lv3[n_levels:n_levels + 2]] == [cfg.passes.stiff_stiffness] * 2
    assert lv3[n_levels]["max_distance_m"] == cfg.passes.stiff_max_distance and "refine_pass_3" in r3.times
    assert np.linalg.norm(r3.vertices - X, axis=1).mean() <= np.linalg.norm(r.vertices - X, axis=1).mean() * 1.10
    for bad in ({"refine_passes": -1}, {"stiff_passes": -1}, {"stiff_stiffness": 0.0}, {"stiff_iterations": 0},
                {"refine_anderson": -1}):
        with pytest.raises(InputError, match=next(iter(bad)).split("_")[0]):
            RegistrationConfig(passes=PassSchedule(**bad))


def test_anderson_acceleration_reaches_a_slowly_contracting_fixed_point_much_sooner():
    """x <- M x + b with M's eigenvalues spread over [0, 0.98]: after 25 steps plain iterations are
    still 42 % of the fixed point's norm away from it, Anderson (depth 5) 1.4 % (measured).
    A residual that jumps (a spoilt step) drops the history."""
    rng = np.random.default_rng(0)
    Q, _ = np.linalg.qr(rng.normal(size=(40, 40)))
    M = Q @ np.diag(np.linspace(0.0, 0.98, 40)) @ Q.T
    b = rng.normal(size=40)
    x_star = np.linalg.solve(np.eye(40) - M, b)
    err = {}
    for depth in (0, 5):
        x = np.zeros(40)
        acc = Anderson(depth) if depth else None
        for _ in range(25):
            g = M @ x + b
            x = acc.step(x, g) if acc else g
        err[depth] = np.linalg.norm(x - x_star) / np.linalg.norm(x_star)
    assert err[0] > 0.3 and err[5] < 0.05 * err[0], err
    acc = Anderson(3)
    acc.step(np.zeros(3), np.ones(3))
    acc.step(np.ones(3), np.full(3, 1.5))
    out = acc.step(np.full(3, 1.5), np.full(3, 100.0))     # residual 98.5^2 * 3 >> 0.5^2 * 3
    assert acc.restarts == 1 and np.allclose(out, 100.0)
    with pytest.raises(ValueError, match="depth"):
        Anderson(0)


def test_accelerated_stiff_pass_moves_a_misplaced_body_further_in_the_same_iterations(body):
    """From the unbent template onto the bent body's scan, one stiff pass (the default stiff
    settings, 12 ICP iterations) ends closer with Anderson acceleration than without (measured
    20.7 against 31.0 mm mean vertex error)."""
    V, F, X, ids = body
    B = _bent(V)
    P, N = samples(B, F, seed=3)
    err = {}
    for depth in (0, RegistrationConfig().passes.refine_anderson):
        cfg = refine_schedule(RegistrationConfig(passes=PassSchedule(refine_anderson=depth, stiff_passes=1,
                                                                     refine_passes=0)))[0]
        assert cfg.levels.stiffness == (cfg.passes.stiff_stiffness,)
        assert cfg.levels.iterations == cfg.passes.stiff_iterations and cfg.levels.anderson == depth
        r = register(V, F, P, N, _markers(F, ids, B), cfg, initial_vertices=V.copy())
        assert r.converged, r.message
        err[depth] = float(np.linalg.norm(r.vertices - B, axis=1).mean())
    assert err[5] < 0.8 * err[0], err


def test_cli_register_end_to_end(tmp_path, body):
    from typer.testing import CliRunner

    from scape_core.io.markers import write_markers
    from scape_core.io.mesh import load_mesh, save_ply
    from scape_sim.cli import app

    V, F, X, ids = body
    P, N = samples(X, F, n=40000, seed=8)
    save_ply(tmp_path / "T.ply", V, F)
    save_ply(tmp_path / "scans" / "s1.ply", P, None, vertex_attributes={"nx": N[:, 0], "ny": N[:, 1], "nz": N[:, 2]})
    write_markers(tmp_path / "TM.json", {f"m{i}": V[j] for i, j in enumerate(ids)})
    write_markers(tmp_path / "mk" / "s1.json", {f"m{i}": X[j] for i, j in enumerate(ids)})
    runner = CliRunner()
    res = runner.invoke(app, ["register", "--template", str(tmp_path / "T.ply"), "--template-markers",
                              str(tmp_path / "TM.json"), str(tmp_path / "scans" / "s1.ply"), "--scan-markers",
                              str(tmp_path / "mk"), "--out", str(tmp_path / "out"), "--no-cc"])
    assert res.exit_code == 0, res.output
    Vr, Fr = load_mesh(tmp_path / "out" / "s1.ply")
    assert np.array_equal(Fr, F)
    assert np.linalg.norm(Vr - X, axis=1).mean() < 0.005
    # resumable: the same inputs and settings again skip the scan, --force and a changed scan redo it
    args = ["register", "--template", str(tmp_path / "T.ply"), "--template-markers", str(tmp_path / "TM.json"),
            str(tmp_path / "scans" / "s1.ply"), "--scan-markers", str(tmp_path / "mk"), "--out", str(tmp_path / "out"),
            "--no-cc"]
    stamp = (tmp_path / "out" / "s1.json").stat().st_mtime_ns
    res = runner.invoke(app, args)
    assert res.exit_code == 0 and "already registered" in res.output, res.output
    assert (tmp_path / "out" / "s1.json").stat().st_mtime_ns == stamp
    res = runner.invoke(app, args + ["--force"])
    assert res.exit_code == 0 and "already registered" not in res.output, res.output
    assert (tmp_path / "out" / "s1.json").stat().st_mtime_ns != stamp
    save_ply(tmp_path / "scans" / "s1.ply", P[::2], None,
             vertex_attributes={"nx": N[::2, 0], "ny": N[::2, 1], "nz": N[::2, 2]})
    res = runner.invoke(app, args)
    assert res.exit_code == 0 and "already registered" not in res.output, res.output
    # a scan marker naming a landmark the template lacks: one-line error, exit 2
    write_markers(tmp_path / "mk" / "s1.json", {"nose": X[0], "m1": X[ids[1]], "m2": X[ids[2]]})
    res = runner.invoke(app, ["register", "--template", str(tmp_path / "T.ply"), "--template-markers",
                              str(tmp_path / "TM.json"), str(tmp_path / "scans" / "s1.ply"), "--scan-markers",
                              str(tmp_path / "mk"), "--out", str(tmp_path / "out2")])
    assert res.exit_code == 2
    assert "not among the template markers" in res.output


def test_cli_register_config_file_is_validated_and_recorded(tmp_path, body):
    import json

    from typer.testing import CliRunner

    from scape_core.io.markers import write_markers
    from scape_core.io.mesh import save_ply
    from scape_sim.cli import app

    V, F, X, ids = body
    P, N = samples(X, F, n=40000, seed=9)
    save_ply(tmp_path / "T.ply", V, F)
    save_ply(tmp_path / "s1.ply", P, None, vertex_attributes={"nx": N[:, 0], "ny": N[:, 1], "nz": N[:, 2]})
    write_markers(tmp_path / "TM.json", {f"m{i}": V[j] for i, j in enumerate(ids)})
    write_markers(tmp_path / "s1.markers.json", {f"m{i}": X[j] for i, j in enumerate(ids)})
    args = ["register", "--template", str(tmp_path / "T.ply"), "--template-markers", str(tmp_path / "TM.json"),
            str(tmp_path / "s1.ply"), "--no-cc"]
    runner = CliRunner()
    cfg = tmp_path / "reg.toml"
    cfg.write_text('[registration.arap]\nrest_shape = "level"\n'
                   '[registration.levels]\nstiffness = [10, 1, 0.1]\nmarker_weight = [3, 1, 0.1]\n'
                   'max_distance = [0.05, 0.02, 0.01]\n[cc.sampling]\nn_candidates = 8\n')
    res = runner.invoke(app, args + ["--out", str(tmp_path / "out"), "--config", str(cfg)])
    assert res.exit_code == 0, res.output
    diag = json.loads((tmp_path / "out" / "s1.json").read_text())
    assert diag["settings"]["registration"]["arap"]["rest_shape"] == "level"
    assert diag["settings"]["registration"]["levels"]["stiffness"] == [10.0, 1.0, 0.1]
    from scape_sim.commands.register import load_register_settings

    assert load_register_settings(cfg)[1].sampling.n_candidates == 8       # (--no-cc: not recorded)
    d = RegistrationConfig()
    assert len([lv for lv in diag["levels"] if "stiffness" in lv]) == \
        3 * (1 + d.passes.refine_passes) + d.passes.stiff_passes
    for text, expected in (('[registration.arap]\nrest_shap = "level"\n', "registration.arap.rest_shap: unknown key"),
                           ('[registration]\nrest_shape = "level"\n', "registration.rest_shape: unknown key"),
                           ('[registration.arap]\nrest_shape = "previous"\n', "rest_shape 'previous', expected one of"),
                           ('[registration.levels]\nstiffness = [10, 1]\n', "one entry per level"),
                           ('[cc.sampling]\nn_nodes = "many"\n', "cc.sampling.n_nodes: expected an integer")):
        cfg.write_text(text)
        res = runner.invoke(app, args + ["--out", str(tmp_path / "bad"), "--config", str(cfg)])
        assert res.exit_code == 2, res.output
        assert str(cfg) in res.output and expected in res.output, res.output
    assert not (tmp_path / "bad").exists()


def test_part_placement_error_separates_twist_from_other_rigid_errors():
    """The evaluation's diagnosis: a part twisted about its own long axis is found with its angle
    and fully undone by both corrections; a part shifted sideways is undone only by the rigid one."""
    from scipy.spatial.transform import Rotation

    from scape_sim.evaluate.registration import part_placement_error

    rng = np.random.default_rng(0)
    th = rng.uniform(0, 2 * np.pi, 400)
    z = rng.uniform(0, 0.4, 400)
    limb = np.column_stack([0.05 * np.cos(th), 0.03 * np.sin(th), z])      # elliptic, elongated along z
    G = np.vstack([limb, limb + [0.3, 0.0, 0.0]])
    parts = np.repeat([0, 1], 400)
    X = G.copy()
    c1 = G[parts == 1].mean(0)
    X[parts == 1] = (G[parts == 1] - c1) @ Rotation.from_rotvec([0, 0, np.radians(25)]).as_matrix().T + c1
    X[parts == 0] += [0.0, 0.01, 0.0]
    out = part_placement_error(X, G, parts, ["a", "b"])
    assert abs(out["part_twist_deg"]["b"] - 25.0) < 0.5 and out["part_twist_deg"]["a"] < 0.5
    assert out["corr_mean_mm_part_rigid"] < 1e-6
    # the shift of part a (10 mm) stays after undoing the twist; part b is then exact
    assert abs(out["corr_mean_mm_part_untwisted"] - 5.0) < 0.1


def test_a_pass_with_the_shared_template_term_matches_one_that_builds_its_own(body):
    """refine builds the template's ARAP term once and rescales it per pass (the cotangent weights,
    Laplacian and random walk do not change with scale): the pass ends where one that builds the
    term at the scaled rest shape ends, to rounding."""
    from scape_core.registration.nonrigid import ArapSolver

    V, F, X, ids = body
    B = _bent(V)
    P, N = samples(B, F, seed=5)
    m = _markers(F, ids, B)
    cfg = RegistrationConfig(levels=LevelSchedule(stiffness=(10.0,), marker_weight=(30.0,), max_distance=(0.04,),
                                                  iterations=6))
    own = register(V, F, P, N, m, cfg, initial_vertices=1.05 * B)
    shared = register(V, F, P, N, m, cfg, initial_vertices=1.05 * B, template_checked=True,
                      arap_template=ArapSolver(V, F, m.matrix(F, len(V)), cfg.arap.rotation_smoothing))
    assert np.abs(own.vertices - shared.vertices).max() < 1e-9
    assert own.distortion == pytest.approx(shared.distortion, rel=1e-9)


def test_the_scenario_register_defaults_are_the_registration_defaults():
    """The scenario's [register] table repeats five RegistrationConfig knobs with their own defaults
    (scape_sim/scenario.py): a scenario that leaves them out must run what `scape register` runs."""
    from scape_sim.scenario import RegisterConfig

    scen, reg = RegisterConfig(), RegistrationConfig()
    for group, name in (("passes", "stiff_passes"), ("passes", "fine_stiff_passes"), ("passes", "coarse_vertices"),
                        ("passes", "refine_passes"), ("checks", "fail_distortion")):
        assert getattr(scen, name) == getattr(getattr(reg, group), name), name


def test_the_template_proxy_carries_fits_both_ways(body):
    """The decimated proxy of the stiff passes (scape_core.proxy): a rigid motion of the template
    restricted to the proxy and prolonged back is the same motion (to rounding), a smooth non-rigid deformation comes back
    within a few millimetres, and markers move to the proxy's closest surface points."""
    from scape_core.registration.prepared import template_proxy
    from scape_core.geometry.rotations import rotation_from_twist

    V, F, X, ids = body
    pt = PreparedTemplate(V, F)
    proxy = template_proxy(V, F, 800, template=pt)
    assert 700 <= proxy.n_vertices <= 900 and proxy is template_proxy(V, F, 800, template=pt)   # kept on pt
    assert dict(pt.proxies) == {800: proxy} and pt.proxy(800) is proxy
    check_template(proxy.V, proxy.F)
    Rm = rotation_from_twist(np.array([0.3, -0.5, 0.8]))
    moved = V @ Rm.T + np.array([0.2, -0.1, 0.4])
    assert np.abs(proxy.restrict(V) - proxy.V).max() < 1e-12
    back = proxy.prolong(proxy.restrict(moved))
    assert np.abs(back - moved).max() < 1e-9
    back = proxy.prolong(proxy.restrict(X))
    assert np.linalg.norm(back - X, axis=1).mean() < 0.002
    mk = _markers(F, ids, X)
    mc = proxy.markers(mk, V)
    assert mc.names == mk.names and np.array_equal(mc.targets, mk.targets)
    # these markers sit on template vertices: on the proxy they are as far from them as the
    # prolongation's offsets of those vertices (the proxy's distance from the template there)
    moved_by = np.linalg.norm(mc.positions(np.asarray(proxy.V), np.asarray(proxy.F)) - mk.positions(V, F), axis=1)
    assert np.allclose(moved_by, np.linalg.norm(proxy.offsets[ids], axis=1), atol=1e-9)


def test_stiff_passes_on_the_proxy_end_on_the_full_template(body):
    """With a proxy (coarse_vertices), all but the last fine_stiff_passes stiff passes run on it:
    their levels say so, their stiffness is scaled by the proxy's vertex share, the result has
    the template's topology and fits the scan as well as passes on the full template do."""
    V, F, X, ids = body
    P, N = samples(X, F, seed=7)
    tm = {f"m{i}": V[j] for i, j in enumerate(ids)}
    sm = {f"m{i}": X[j] for i, j in enumerate(ids)}
    err = {}
    for coarse in (0, 800):
        cfg = RegistrationConfig(passes=PassSchedule(stiff_passes=4, fine_stiff_passes=1, coarse_vertices=coarse,
                                                     refine_passes=1))
        r, _ = register_scan(V, F, P, N, tm, sm, use_cc=False, config=cfg)
        assert r.converged, r.message
        assert r.vertices.shape == V.shape
        lv = [x for x in r.levels if "level" in x]
        on_proxy = [x for x in lv if "proxy_vertices" in x]
        n_levels = len(cfg.levels.stiffness)
        assert len(lv) == 2 * n_levels + 4
        if coarse:
            # the first pass (its level schedule) and the first three stiff passes run on the proxy
            assert on_proxy == lv[:n_levels + 3] and "proxy" in r.times
            share = on_proxy[0]["proxy_vertices"] / len(V)
            assert [x["stiffness"] for x in on_proxy[:n_levels]] == \
                pytest.approx([w * share for w in cfg.levels.stiffness])
            assert on_proxy[n_levels]["stiffness"] == pytest.approx(cfg.passes.stiff_stiffness * share)
            assert lv[n_levels + 3]["stiffness"] == cfg.passes.stiff_stiffness and "proxy_vertices" not in lv[n_levels + 3]
        else:
            assert not on_proxy
        err[coarse] = float(np.linalg.norm(r.vertices - X, axis=1).mean())
    assert err[800] < 0.005 and err[800] < 1.5 * err[0], err
    # a proxy too large for the template is not used: the passes run on the full template
    r, _ = register_scan(V, F, P, N, tm, sm, use_cc=False,
                         config=RegistrationConfig(passes=PassSchedule(stiff_passes=2, fine_stiff_passes=1,
                                                                       coarse_vertices=2000, refine_passes=0)))
    assert not any("proxy_vertices" in x for x in r.levels)
    # a first fit on the proxy needs passes on the proxy to go on from it
    with pytest.raises(InputError, match="proxy"):
        refine(V, F, P, N, _markers(F, ids, X), RegistrationConfig(passes=PassSchedule(coarse_vertices=0)), r,
               first_on_proxy=True)
    for bad in ({"coarse_vertices": 50}, {"fine_stiff_passes": -1}):
        with pytest.raises(InputError, match=next(iter(bad))):
            RegistrationConfig(passes=PassSchedule(**bad))


def test_one_prepared_template_for_many_scans_gives_what_each_scan_gets_alone(body):
    """The per-template work (surface index, CC nodes and geodesic rows, the proxy) is kept on the
    PreparedTemplate passed in, and nowhere else: two scans registered in a row with one prepared
    template end exactly where each ends registered alone (each call then builds its own), and the
    object holds one CC side and one proxy after both."""
    V, F, X, ids = body
    scans = {"deformed": X, "bent": _bent(V)}
    tm = {f"m{i}": V[j] for i, j in enumerate(ids)}
    cfg = RegistrationConfig(passes=PassSchedule(stiff_passes=3, fine_stiff_passes=1, coarse_vertices=800,
                                                 refine_passes=0))
    args = {name: (*samples(S, F, n=40000, seed=12), {f"m{i}": S[j] for i, j in enumerate(ids)})
            for name, S in scans.items()}
    pt = PreparedTemplate(V, F)
    in_row = {name: register_scan(V, F, P, N, tm, sm, config=cfg, template=pt) for name, (P, N, sm) in args.items()}
    assert len(pt.cc_sides) == 1 and list(pt.proxies) == [800] and len(pt.geodesic_rows) > 0
    for name, (P, N, sm) in args.items():
        alone, cc_alone = register_scan(V, F, P, N, tm, sm, config=cfg)
        res, cc = in_row[name]
        assert res.converged, res.message
        assert any("proxy_vertices" in lv for lv in res.levels)
        assert np.array_equal(res.vertices, alone.vertices), name
        assert np.array_equal(cc.labels_xyz, cc_alone.labels_xyz) and np.array_equal(cc.accepted, cc_alone.accepted)
        assert res.message == alone.message and res.levels == alone.levels
    with pytest.raises(InputError, match="prepared template"):
        register_scan(V * 1.02, F, *args["bent"][:2], tm, args["bent"][2], config=cfg, template=pt)


def test_config_groups_validate_each_field_by_its_dotted_name():
    """Every group refuses a meaningless value with an InputError naming group.field; the
    top-level configs refuse a group of the wrong type; ``updated`` replaces fields of one group."""
    from scape_core.registration.config import (
        CCConfig,
        CCInference,
        CCPairwise,
        CCSampling,
        CCUnary,
        DataTerm,
        InitialAlignment,
        ScanPreparation,
    )

    cases = [(LevelSchedule, {"tol": -1.0}, "levels.tol"), (LevelSchedule, {"inner": 0}, "levels.inner"),
             (LevelSchedule, {"coarse_marker_fade": ()}, "levels.coarse_marker_fade"),
             (DataTerm, {"robust_scale": 0.0}, "data.robust_scale"),
             (DataTerm, {"point_to_point": 1.5}, "data.point_to_point"),
             (ScanPreparation, {"voxel": -0.001}, "scan.voxel"),
             (InitialAlignment, {"mls_smoothing": 0.0}, "start.mls_smoothing"),
             (ArapPrior, {"rest_shape": "previous"}, "arap.rest_shape"),
             (FitChecks, {"fail_coverage": 2.0}, "checks.fail_coverage"),
             (PassSchedule, {"stiff_max_distance": 0.0}, "passes.stiff_max_distance"),
             (CCSampling, {"n_nodes": 1}, "sampling.n_nodes"), (CCUnary, {"prior_sigma": 0.0}, "unary.prior_sigma"),
             (CCPairwise, {"sigma_pair_abs": 0.0}, "pairwise.sigma_pair_abs"),
             (CCInference, {"damping": 1.0}, "inference.damping")]
    for cls, bad, name in cases:
        with pytest.raises(InputError, match=name.replace(".", r"\.")):
            cls(**bad)
    with pytest.raises(InputError, match="levels must be LevelSchedule.*got dict"):
        RegistrationConfig(levels={"stiffness": (1.0,)})
    with pytest.raises(InputError, match="sampling must be CCSampling.*got dict"):
        CCConfig(sampling={"n_nodes": 10})
    cfg = RegistrationConfig().updated("passes", refine_passes=3)
    assert cfg.passes.refine_passes == 3 and cfg.passes.stiff_passes == PassSchedule().stiff_passes
    assert cfg.levels == LevelSchedule()
    with pytest.raises(InputError, match="passes.refine_passes"):
        cfg.updated("passes", refine_passes=-1)


def test_cli_register_a_scan_that_covers_nothing_names_the_scan_not_an_output(tmp_path, body):
    """A scan that matches no part of the template (a tiny cloud far away): Correlated
    Correspondence accepts no markers; the command warns naming the scan, writes no empty
    .cc.json, and reports the registration as not converged (exit 1), not an error about its output."""
    from typer.testing import CliRunner

    from scape_core.io.markers import write_markers
    from scape_core.io.mesh import save_ply
    from scape_sim.cli import app

    V, F, X, ids = body
    P, N = samples(X, F, n=2000, seed=8)
    save_ply(tmp_path / "T.ply", V, F)
    save_ply(tmp_path / "s1.ply", P * 0.01 + 5.0, None, vertex_attributes={"nx": N[:, 0], "ny": N[:, 1], "nz": N[:, 2]})
    write_markers(tmp_path / "TM.json", {f"m{i}": V[j] for i, j in enumerate(ids)})
    write_markers(tmp_path / "s1.markers.json", {f"m{i}": X[j] * 0.01 + 5.0 for i, j in enumerate(ids)})
    res = CliRunner().invoke(app, ["register", "--template", str(tmp_path / "T.ply"), "--template-markers",
                                   str(tmp_path / "TM.json"), str(tmp_path / "s1.ply"), "--out", str(tmp_path / "out")])
    assert res.exit_code == 1, res.output
    assert "s1.ply: Correlated Correspondence accepted no markers" in res.output
    assert "cc.json" not in res.output and not (tmp_path / "out" / "s1.cc.json").exists()
    assert (tmp_path / "out" / "s1.unconverged.ply").exists()


def test_concurrent_pairs_and_rotations_equal_the_serial_ones(body):
    """An ICP iteration's closest-point query runs in a worker thread while the rotations are
    fitted: the pairs (those beyond the distance limit included) and the rotations are exactly
    the serial ones."""
    from scape_core.registration.nonrigid import ArapSolver, data_pairs, pairs_and_rotations
    from scape_core.registration.scan_input import prepare_scan

    V, F, X, ids = body
    cfg = RegistrationConfig()
    scan = prepare_scan(*samples(X, F, seed=3), cfg)
    arap = ArapSolver(V, F, None, cfg.arap.rotation_smoothing)
    Y = V + 0.3 * (X - V)
    for _ in range(2):                                   # the second call reuses the worker thread
        (ok, dn, nq, p), R = pairs_and_rotations(Y, F, scan, 0.01, cfg, arap)
        ok0, dn0, nq0, p0 = data_pairs(Y, F, scan, 0.01, cfg)
        assert ok.any() and not ok.all()
        for a, b in ((ok, ok0), (dn, dn0), (nq, nq0), (p, p0), (R, arap.rotations(Y))):
            assert np.array_equal(a, b)
