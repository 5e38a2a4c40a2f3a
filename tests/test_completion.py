"""SCAPE shape completion from markers and partial scans: behaviour and bad input."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

from scape_core.completion.state import Completion, CompletionState
from scape_core.completion.settings import CompletionSettings
from scape_core.completion.complete import complete
from scape_core.completion.marker_map import with_marker_map
from scape_core.errors import InputError
from scape_core.io.files import write_json
from scape_core.model.skeleton import part_motions
from tests.test_shape_model import small_models


@pytest.fixture(scope="module")
def setup():
    from scape_sim.mocap import MARKER_NAMES, marker_vertices

    sm = small_models()
    model = sm["model"]
    ids = marker_vertices()
    mm = {n: int(i) for n, i in zip(MARKER_NAMES, ids)}
    # a mesh the model represents exactly: a training pose, a shape inside the PCA space
    R, _ = part_motions(model.template_vertices, sm["poses"][3], model.faces, model.face_parts, model.n_parts)
    beta = np.array([1.0, -0.6, 0.4])
    V = model.synthesize(R, beta, translation=np.array([0.1, -0.05, 1.0]))
    return {**sm, "mm": mm, "ids": ids, "R": R, "beta": beta, "V": V}


def _markers(V, mm, sigma=0.0, seed=0):
    rng = np.random.default_rng(seed)
    return {n: V[i] + rng.normal(scale=sigma, size=3) for n, i in mm.items()}


def _front_scan(V, F, noise=0.001, seed=0):
    """Stand-in partial scan: vertices visible from a camera on -y (ray cast), 1 mm noise."""
    import trimesh

    mesh = trimesh.Trimesh(V, F, process=False)
    cam = np.array([V[:, 0].mean(), -2.5, V[:, 2].mean()])
    d = V - cam
    dist = np.linalg.norm(d, axis=1)
    d /= dist[:, None]
    loc, ray, _ = mesh.ray.intersects_location(np.tile(cam, (len(V), 1)), d, multiple_hits=False)
    hit = np.full(len(V), np.inf)
    hit[ray] = np.linalg.norm(loc - cam, axis=1)
    vis = np.abs(hit - dist) < 2e-3
    rng = np.random.default_rng(seed)
    P = V[vis] + rng.normal(scale=noise, size=(int(vis.sum()), 3))
    N = np.asarray(mesh.vertex_normals)[vis]
    return P, N, vis


def test_markers_only_completion_recovers_a_representable_mesh(setup):
    steps = []
    res = complete(setup["model"], _markers(setup["V"], setup["mm"]), marker_map=setup["mm"],
                   progress=lambda *a: steps.append(a))
    assert steps == [(0, 2, "initialisation"), (1, 2, "fit"), (2, 2, "done")]
    assert isinstance(res, Completion)
    err = np.linalg.norm(res.vertices - setup["V"], axis=1)
    assert err.mean() < 6e-3, err.mean()
    assert res.vertices.shape == setup["V"].shape and res.shape.shape == (3,)
    assert not res.low_confidence, res.warnings
    assert len(res.log) >= 2 and all("energy" in r for r in res.log)
    # the energy goes down over each phase
    assert res.log[-1]["energy"] <= res.log[0]["energy"]


def test_noisy_markers_still_give_a_close_mesh_and_beat_the_mean_shape(setup):
    Z = _markers(setup["V"], setup["mm"], sigma=0.01, seed=1)
    res = complete(setup["model"], Z, marker_map=setup["mm"])
    res0 = complete(setup["model"], Z, marker_map=setup["mm"], fixed_shape=np.zeros(3))
    e = np.linalg.norm(res.vertices - setup["V"], axis=1).mean()
    e0 = np.linalg.norm(res0.vertices - setup["V"], axis=1).mean()
    assert e < 0.015 and e < e0
    assert np.allclose(res0.shape, 0.0)


def test_init_state_and_fixed_shape_reuse_a_previous_frame(setup):
    Z = _markers(setup["V"], setup["mm"])
    first = complete(setup["model"], Z, marker_map=setup["mm"])
    again = complete(setup["model"], Z, marker_map=setup["mm"], init=first.state, fixed_shape=first.shape)
    assert np.allclose(again.shape, first.shape)
    assert np.linalg.norm(again.vertices - first.vertices, axis=1).mean() < 2e-3
    assert again.diagnostics["init"] == "given"
    assert isinstance(first.state, CompletionState)


def test_marker_map_stored_in_the_model_is_used(setup):
    m = with_marker_map(setup["model"], setup["mm"])
    res = complete(m, _markers(setup["V"], setup["mm"]))
    assert np.linalg.norm(res.vertices - setup["V"], axis=1).mean() < 6e-3


def test_unknown_marker_names_nans_and_too_few_markers_raise(setup):
    m, mm = setup["model"], setup["mm"]
    Z = _markers(setup["V"], mm)
    with pytest.raises(InputError, match="unknown marker"):
        complete(m, {**Z, "NOSE_TIP": np.zeros(3)}, marker_map=mm)
    bad = dict(Z)
    bad["LFHD"] = np.array([np.nan, 0.0, 1.0])
    with pytest.raises(InputError, match="NaN"):
        complete(m, bad, marker_map=mm)
    with pytest.raises(InputError, match="at least"):
        complete(m, {k: Z[k] for k in list(Z)[:2]}, marker_map=mm)
    with pytest.raises(InputError, match="marker map"):
        complete(m, Z)  # the model stores no map and none is given
    with pytest.raises(InputError, match="nothing to complete"):
        complete(m)


def test_few_markers_complete_but_are_flagged_low_confidence(setup):
    Z = _markers(setup["V"], setup["mm"])
    few = {k: Z[k] for k in ("LFHD", "RFHD", "C7", "LASI", "RASI", "LKNE")}
    res = complete(setup["model"], few, marker_map=setup["mm"])
    assert res.low_confidence and any("markers" in w for w in res.warnings)


def test_model_without_shape_space_completes_with_the_template_shape_and_says_so(setup):
    pm = setup["pose_model"]
    res = complete(pm, _markers(setup["V"], setup["mm"]), marker_map=setup["mm"])
    assert res.shape is None and not res.diagnostics["shape_fitted"]
    assert any("no shape space" in w for w in res.warnings)
    assert np.isfinite(res.vertices).all()


def test_partial_front_scan_completion_fits_the_seen_side_and_completes_the_back(setup):
    V, F, m = setup["V"], setup["F"], setup["model"]
    P, N, vis = _front_scan(V, F)
    Z = _markers(V, setup["mm"], sigma=0.005)
    res = complete(m, Z, P, N, marker_map=setup["mm"])
    err = np.linalg.norm(res.vertices - V, axis=1)
    assert err[vis].mean() < 0.012 and err[~vis].mean() < 0.02, (err[vis].mean(), err[~vis].mean())
    assert 0.1 < res.diagnostics["coverage"] <= 1.0


def test_the_normal_test_follows_the_kind_of_scan_unless_set(setup):
    """normal_cos None (default): 0.7 for a single view (normals sharing a direction), 0.3 for an
    all-around scan; a set value applies to both; the fit records what it used."""
    from scape_core.completion.settings import NORMAL_COS_ALL_AROUND, NORMAL_COS_SINGLE_VIEW, normal_cos_for

    V, F, m = setup["V"], setup["F"], setup["model"]
    P, N, _ = _front_scan(V, F)
    around = -N                                    # turned: half point each way, no shared direction
    around[::2] = N[::2]
    auto, fixed = CompletionSettings(), CompletionSettings.from_dict({"correspondences": {"normal_cos": 0.5}})
    assert normal_cos_for(auto, N) == NORMAL_COS_SINGLE_VIEW == 0.7
    assert normal_cos_for(auto, around) == NORMAL_COS_ALL_AROUND == 0.3
    assert normal_cos_for(fixed, N) == normal_cos_for(fixed, around) == 0.5
    res = complete(m, _markers(V, setup["mm"], sigma=0.005), P, N, marker_map=setup["mm"])
    assert res.diagnostics["normal_cos"] == 0.7


def test_restarts_follow_the_kind_of_scan_unless_set(setup):
    from scape_core.completion.settings import RESTARTS_ALL_AROUND, RESTARTS_SINGLE_VIEW, restarts_for

    P, N, _ = _front_scan(setup["V"], setup["F"])
    around = -N
    around[::2] = N[::2]
    auto = CompletionSettings()
    assert restarts_for(auto, N) == RESTARTS_SINGLE_VIEW == 2 and restarts_for(auto, around) == RESTARTS_ALL_AROUND == 1
    assert restarts_for(CompletionSettings.from_dict({"restarts": {"count": 3}}), N) == restarts_for(CompletionSettings.from_dict({"restarts": {"count": 3}}), around) == 3


def test_the_part_hop_follows_the_kind_of_scan_unless_set(setup):
    from scape_core.completion.settings import hop_parts_for

    P, N, _ = _front_scan(setup["V"], setup["F"])
    around = -N
    around[::2] = N[::2]
    assert hop_parts_for(CompletionSettings(), N) == 1 and hop_parts_for(CompletionSettings(), around) == 0
    assert hop_parts_for(CompletionSettings.from_dict({"hop": {"parts": 4}}), around) == 4 and hop_parts_for(CompletionSettings.from_dict({"hop": {"parts": 0}}), N) == 0


def test_scan_points_far_from_the_completed_body_are_flagged(setup):
    """The post-fit check: a clean front scan leaves a unimodal scan-to-mesh distance
    distribution (not flagged); the same scan with a limb-sized cluster where the body has none
    (8 % of the points, 30 cm to the side) leaves a far tail and is flagged low-confidence."""
    V, F, m = setup["V"], setup["F"], setup["model"]
    P, N, _ = _front_scan(V, F)
    Z = _markers(V, setup["mm"], sigma=0.002)
    clean = complete(m, Z, P, N, marker_map=setup["mm"])
    assert clean.diagnostics["scan_to_model_p95_mm"] < 25.0
    assert not any("far from the completed body" in w for w in clean.warnings), clean.warnings
    k = int(0.08 * len(P))
    near = np.argsort(np.linalg.norm(P - P[np.argmax(P[:, 0])], axis=1))[:k]   # a patch at one side
    blob = P[near] + [0.3, 0.0, 0.0]
    res = complete(m, Z, np.vstack([P, blob]), np.vstack([N, N[near]]), marker_map=setup["mm"])
    assert res.diagnostics["scan_to_model_tail_ratio"] > 2.5 and res.diagnostics["scan_to_model_p95_mm"] > 25.0
    assert res.low_confidence and any("far from the completed body" in w for w in res.warnings), res.warnings


def test_scans_that_cover_almost_nothing_or_hold_nans_raise(setup):
    m = setup["model"]
    V = setup["V"]
    with pytest.raises(InputError, match="too few"):
        complete(m, scan_points=V[:50], scan_normals=np.tile([0, -1.0, 0], (50, 1)))
    P = V[:500].copy()
    P[3] = np.nan
    with pytest.raises(InputError, match="NaN"):
        complete(m, scan_points=P, scan_normals=np.tile([0, -1.0, 0], (500, 1)))
    with pytest.raises(InputError, match="normals"):
        complete(m, scan_points=V[:500], scan_normals=np.ones((10, 3)))


def test_scan_far_from_any_body_raises_or_is_flagged(setup):
    rng = np.random.default_rng(0)
    P = rng.normal(size=(400, 3)) * 0.01 + [5.0, 5.0, 5.0]   # a small blob far away
    N = np.tile([0, -1.0, 0], (400, 1))
    try:
        res = complete(setup["model"], scan_points=P, scan_normals=N,
                       settings=CompletionSettings.from_dict({"init": {"headings": 1}, "alternation": {"correspondence_rounds": 2}}))
    except InputError as exc:
        assert "covers almost nothing" in str(exc)
    else:
        assert res.low_confidence


def test_cli_complete_from_markers(setup, tmp_path):
    from scape_core.io.markers import write_markers
    from scape_core.io.mesh import load_mesh
    from scape_sim.cli import app

    mp = tmp_path / "model.npz"
    setup["model"].save(mp)
    mk = tmp_path / "z.json"
    write_markers(mk, _markers(setup["V"], setup["mm"]))
    mmap = tmp_path / "map.json"
    write_json(mmap, setup["mm"])
    out = tmp_path / "out.ply"
    r = CliRunner().invoke(app, ["complete", "--model", str(mp), "--markers", str(mk), "--marker-map", str(mmap),
                                 "--out", str(out)])
    assert r.exit_code == 0, r.output
    V, _ = load_mesh(out)
    assert np.linalg.norm(V - setup["V"], axis=1).mean() < 6e-3
    assert (tmp_path / "out.json").exists()
    # unknown marker name: one line, exit 2
    write_markers(mk, {**_markers(setup["V"], setup["mm"]), "XYZ": [0.0, 0.0, 1.0]})
    r = CliRunner().invoke(app, ["complete", "--model", str(mp), "--markers", str(mk), "--marker-map", str(mmap),
                                 "--out", str(out)])
    assert r.exit_code == 2 and "unknown marker" in r.output
    # a sensor position that is not three numbers, or one without a scan: one line, exit 2
    for bad, msg in (("1,2", "expected three numbers"), ("0,0,0", "--sensor needs a SCAN")):
        r = CliRunner().invoke(app, ["complete", "--model", str(mp), "--markers", str(mk), "--out", str(out),
                                     "--sensor", bad])
        assert r.exit_code == 2 and msg in r.output, r.output


def test_cli_complete_takes_the_depth_camera_a_scape_scan_records(setup, tmp_path):
    """A scape-scan from one depth camera records where it stood: ``scape complete SCAN`` uses its
    free space without being told (and says so); the report carries the body's share there."""
    from scape_core.io.files import read_json
    from scape_core.io.markers import write_markers
    from scape_sim.cli import app
    from scape_sim.scanner import load_rig, scan_mesh

    V, F = setup["V"], setup["F"]
    scan, _ = scan_mesh(V - [0.1, -0.05, 0.0], F, load_rig("kinect_v1_front"), seed=0, compute_coverage=False)
    assert np.allclose(scan.camera_position(), [0.0, -2.4, 0.95])
    sp = tmp_path / "scan.ply"
    scan.save(sp)
    mp = tmp_path / "model.npz"
    setup["model"].save(mp)
    mk = tmp_path / "z.json"
    write_markers(mk, _markers(V - [0.1, -0.05, 0.0], setup["mm"], sigma=0.005))
    mmap = tmp_path / "map.json"
    write_json(mmap, setup["mm"])
    out = tmp_path / "out.ply"
    r = CliRunner().invoke(app, ["complete", str(sp), "--model", str(mp), "--markers", str(mk), "--marker-map",
                                 str(mmap), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "one depth camera at 0.000, -2.400, 0.950 m" in r.output
    d = read_json(tmp_path / "out.json")["diagnostics"]
    assert 0.0 <= d["model_free_space_area_fraction"] < 0.005 and d["model_in_free_space"] is False


def test_scan_plus_markers_starts_from_the_marker_completion_and_improves_on_it(setup):
    """With markers and a scan the markers are fitted first exactly as in a markers-only
    completion (stiff pose phase, then pose + shape); the scan rounds then refine that result."""
    V, F, m = setup["V"], setup["F"], setup["model"]
    P, N, vis = _front_scan(V, F)
    Z = _markers(V, setup["mm"], sigma=0.01, seed=3)
    only = complete(m, Z, marker_map=setup["mm"])
    both = complete(m, Z, P, N, marker_map=setup["mm"])
    stages = [r["stage"] for r in both.log]
    n_markers = len(only.log)
    assert stages[:n_markers] == [r["stage"] for r in only.log]
    assert stages[n_markers].startswith("scan round")
    e_only = np.linalg.norm(only.vertices - V, axis=1)
    e_both = np.linalg.norm(both.vertices - V, axis=1)
    assert e_both[vis].mean() < e_only[vis].mean(), (e_both[vis].mean(), e_only[vis].mean())
    assert e_both.mean() <= e_only.mean() * 1.02, (e_both.mean(), e_only.mean())


def test_a_scan_fit_stopped_at_its_round_cap_is_continued_from_where_it_stopped(setup):
    """A scan fit that reaches correspondence_rounds without converging is continued for up to
    refine_rounds more (after the retry's tests, which see the fit before it): the log holds both
    fits, the first fit's figures are kept, and the continued fit is closer to the truth."""
    V, F, m, mm = setup["V"], setup["F"], setup["model"], setup["mm"]
    P, N, _ = _front_scan(V, F)
    Z = _markers(V, mm, sigma=0.01, seed=3)
    short = complete(m, Z, P, N, marker_map=mm, settings=CompletionSettings.from_dict({"alternation": {"correspondence_rounds": 2, "marker_scan_rounds": None}, "continuation": {"rounds": 0}}))
    assert not short.diagnostics["converged"] and "rounds_continued" not in short.diagnostics
    steps = []
    more = complete(m, Z, P, N, marker_map=mm, settings=CompletionSettings.from_dict({"alternation": {"correspondence_rounds": 2, "marker_scan_rounds": None}, "continuation": {"rounds": 10}}),
                    progress=lambda *a: steps.append(a))
    # markers + scan: no retries, no part hop; one continuation chunk (10 rounds, chunks of 10)
    assert steps == [(0, 3, "initialisation"), (1, 3, "fit"), (2, 3, "continuation"), (3, 3, "done")]
    d = more.diagnostics
    assert d["rounds_continued"] > 0 and d["iterations"] == len(more.log)
    def no_time(log):
        return [{k: v for k, v in r.items() if k != "seconds"} for r in log]

    assert no_time(more.log[:len(short.log)]) == no_time(short.log)
    assert any(r["stage"].startswith("continued: scan round") for r in more.log)
    assert d["before_continuing"]["energy"] == pytest.approx(short.diagnostics["energy"])
    assert d["init"] == "markers"
    e_short = np.linalg.norm(short.vertices - V, axis=1).mean()
    e_more = np.linalg.norm(more.vertices - V, axis=1).mean()
    assert e_more < e_short, (e_more, e_short)


def test_a_scan_fit_with_markers_runs_marker_scan_rounds_before_its_continuation(setup):
    """With markers and the Gauss-Newton continuation, the first fit of a scan runs
    marker_scan_rounds correspondence rounds (None: correspondence_rounds); without the
    Gauss-Newton stage or without the continuation it keeps correspondence_rounds."""
    V, F, m, mm = setup["V"], setup["F"], setup["model"], setup["mm"]
    P, N, _ = _front_scan(V, F)
    Z = _markers(V, mm, sigma=0.01, seed=3)

    def first_rounds(marker_scan_rounds, gauss_newton_iterations=20, refine_rounds=1):
        s = CompletionSettings.from_dict({
            "alternation": {"tolerance": 1e-30, "correspondence_rounds": 4, "marker_scan_rounds": marker_scan_rounds},
            "continuation": {"rounds": refine_rounds, "gauss_newton_iterations": gauss_newton_iterations}})
        res = complete(m, Z, P, N, marker_map=mm, settings=s)
        return len({r["stage"] for r in res.log if r["stage"].startswith("scan round")})

    assert first_rounds(marker_scan_rounds=2) == 2
    assert first_rounds(marker_scan_rounds=None) == 4
    assert first_rounds(marker_scan_rounds=2, gauss_newton_iterations=0) == 4
    assert first_rounds(marker_scan_rounds=2, refine_rounds=0) == 4


def test_the_scan_loop_stops_after_converged_rounds_calm_rounds_in_a_row(setup):
    """converged_rounds: the convergence test must hold that many rounds in a row (a tolerance
    of 1 makes every round after the first pass it); without the Gauss-Newton stage a fit with
    markers that converged is not continued, with it (the default) it is, Gauss-Newton first."""
    V, F, m, mm = setup["V"], setup["F"], setup["model"], setup["mm"]
    P, N, _ = _front_scan(V, F)
    Z = _markers(V, mm, sigma=0.005, seed=3)
    rounds = {}
    for k in (1, 3):
        s = CompletionSettings.from_dict({"alternation": {"tolerance": 1.0, "converged_rounds": k}, "continuation": {"gauss_newton_iterations": 0}})
        res = complete(m, Z, P, N, marker_map=mm, settings=s)
        assert res.diagnostics["converged"] and "rounds_continued" not in res.diagnostics
        rounds[k] = len({r["stage"] for r in res.log if r["stage"].startswith("scan round")})
    assert rounds == {1: 2, 3: 4}, rounds
    res = complete(m, Z, P, N, marker_map=mm, settings=CompletionSettings.from_dict({"alternation": {"tolerance": 1.0}}))
    d = res.diagnostics
    assert d["rounds_continued"] > 0 and d["gauss_newton"]["iterations"] > 0 and d["gauss_newton"]["accepted"] > 0


@pytest.mark.slow   # 32 s on 2 cores; the default suite is at its 10-minute budget
def test_a_marker_free_scan_fit_is_continued_even_when_it_met_the_convergence_test(setup):
    """Without markers the energy flattens before the limbs stop sliding home: a self-initialised
    fit that converged by ``tolerance`` is still continued (with ``refine_tolerance``, the shape
    refitted once per round); refine_rounds = 0 turns it off."""
    m, F = setup["model"], setup["F"]
    V = m.synthesize(setup["R"], np.array([0.6, -0.4, 0.2]), translation=np.array([0.0, 0.0, 1.0]))
    P, N, _ = _front_scan(V, F)
    # (one Gauss-Newton iteration per hop refit: the hop's choice is tested in test_pose_gn.py;
    # one fit, not the single view's two restarts: those have their own test)
    s = CompletionSettings.from_dict({"init": {"headings": 2}, "alternation": {"correspondence_rounds": 3, "tolerance": 1.0}, "continuation": {"rounds": 6}, "hop": {"gauss_newton_iterations": 1}, "restarts": {"count": 1}})
    off = complete(m, None, P, N, settings=s.merged({"continuation": {"rounds": 0}}))
    assert off.diagnostics["converged"] and "rounds_continued" not in off.diagnostics
    on = complete(m, None, P, N, settings=s)
    d = on.diagnostics
    assert d["init"] == "scan" and d["rounds_continued"] > 0
    assert d["part_hop"]["candidates"] == 12 and "accepted" in d["part_hop"]   # the largest part, 2 angles x 3 axes x 2
    assert d["before_continuing"]["energy"] == pytest.approx(off.diagnostics["energy"])
    assert any(r["stage"].startswith("continued: scan round") for r in on.log)
    assert np.linalg.norm(on.vertices - V, axis=1).mean() < np.linalg.norm(off.vertices - V, axis=1).mean()


@pytest.mark.slow   # 45 s; the default continuation (Gauss-Newton + 1 round) never extrapolates
def test_the_continuation_extrapolates_the_state_between_chunks_and_undoes_a_bad_jump(setup):
    """The continuation runs in chunks; every second chunk starts from the state extrapolated from
    the two before (a jump is kept only if its chunk explains the scan no worse); the jump itself
    doubles each part's last relative rotation, shape and translation change."""
    from scape_core.completion.continuation import extrapolate_state
    from scape_core.geometry.rotations import rotation_from_twist

    rng = np.random.default_rng(0)
    Ra = rotation_from_twist(rng.normal(scale=0.5, size=(4, 3)))
    D = rotation_from_twist(rng.normal(scale=0.2, size=(4, 3)))
    a = CompletionState(Ra, np.zeros(3), np.zeros(3))
    b = CompletionState(D @ Ra, np.array([1.0, 0.0, -2.0]), np.array([0.1, 0.0, 0.0]))
    c = extrapolate_state(a, b, 1.0)
    assert np.allclose(c.part_rotations, D @ D @ Ra) and np.allclose(c.shape, [2.0, 0.0, -4.0])
    assert np.allclose(c.translation, [0.2, 0.0, 0.0])
    same = extrapolate_state(a, b, 0.0)
    assert np.allclose(same.part_rotations, b.part_rotations) and np.allclose(same.shape, b.shape)

    m, F = setup["model"], setup["F"]
    V = m.synthesize(setup["R"], np.array([0.6, -0.4, 0.2]), translation=np.array([0.0, 0.0, 1.0]))
    P, N, _ = _front_scan(V, F)
    s = CompletionSettings.from_dict({"init": {"headings": 2}, "alternation": {"correspondence_rounds": 3, "tolerance": 1.0}, "continuation": {"rounds": 15, "chunk": 5}})
    res = complete(m, None, P, N, settings=s)
    ex = res.diagnostics["extrapolations"]
    assert ex["kept"] + ex["undone"] >= 1, ex                          # 3 chunks: one jump tried
    assert res.diagnostics["rounds_continued"] == len([r for r in res.log if r["stage"].startswith("continued:")])
    off = complete(m, None, P, N, settings=s.merged({"continuation": {"rounds": 0}}))
    assert np.linalg.norm(res.vertices - V, axis=1).mean() < np.linalg.norm(off.vertices - V, axis=1).mean()
    if ex["kept"] == 0:                                                 # an undone jump leaves no trace
        plain = complete(m, None, P, N, settings=s.merged({"continuation": {"extrapolation": 0.0}}))
        assert np.allclose(res.vertices, plain.vertices, atol=1e-12)


def test_a_continuation_chunk_that_leaves_the_scan_unexplained_is_not_taken(setup, monkeypatch):
    """Refining an unflagged fit must not end flagged: the first chunk that leaves part of the
    scan unexplained ends the continuation and the fit before it stands."""
    import scape_core.completion.fit as C
    from scape_core.completion.complete import complete

    V, F, m, mm = setup["V"], setup["F"], setup["model"], setup["mm"]
    P, N, _ = _front_scan(V, F)
    s = CompletionSettings.from_dict({"alternation": {"correspondence_rounds": 2}, "continuation": {"rounds": 30, "chunk": 5, "tolerance": 1e-12, "extrapolation": 0.0}})
    first = complete(m, None, P, N, init=CompletionState(setup["R"], setup["beta"], V.mean(0)), settings=s)
    assert not first.diagnostics["scan_unexplained"]
    real_fit, calls = C.fit_once, []

    def fit_that_goes_wrong_on_the_second_chunk(*args, **kwargs):
        c = real_fit(*args, **kwargs)
        calls.append(c)
        if len(calls) == 2:
            c = replace(c, diagnostics={**c.diagnostics, "scan_unexplained": True})
        return c

    monkeypatch.setattr(C, "fit_once", fit_that_goes_wrong_on_the_second_chunk)
    res = C.continue_fit(first, m, None, (P, N), None, None, None, s, 0.0)
    assert res.diagnostics["stopped_at_a_tail"] and len(calls) == 2
    assert np.array_equal(res.vertices, calls[0].vertices)          # the first chunk stands
    assert res.diagnostics["rounds_continued"] == len(calls[0].log)
    assert not res.diagnostics["scan_unexplained"]


@pytest.mark.slow   # about 25 s: an ablation of the shape step's schedule
def test_fitting_the_shape_in_the_first_step_of_each_round_only_fits_as_well(setup):
    V, F, m, mm = setup["V"], setup["F"], setup["model"], setup["mm"]
    P, N, _ = _front_scan(V, F)
    Z = _markers(V, mm, sigma=0.005, seed=3)
    err = {}
    for once in (False, True):
        res = complete(m, Z, P, N, marker_map=mm, settings=CompletionSettings.from_dict({"alternation": {"shape_first_step_only": once}}))
        err[once] = np.linalg.norm(res.vertices - V, axis=1).mean()
    assert err[True] < 0.012 and err[True] < 1.1 * err[False], err


def test_learned_pose_prior_is_stored_with_the_model_and_decides_what_the_markers_leave_free(setup):
    from dataclasses import replace
    from scape_core.model.pose_prior import PosePrior

    model, mm = setup["model"], setup["mm"]
    pp = model.pose_prior
    assert isinstance(pp, PosePrior) and pp.n_poses == len(setup["poses"])
    # one hand without any marker of its own: only the prior (and E_H) place it
    vp = np.zeros(model.n_vertices, int)
    vp[model.faces.ravel()] = np.repeat(model.face_parts, 3)
    hand = int(vp[mm["RFIN"]])
    Z = {n: z for n, z in _markers(setup["V"], mm, sigma=0.005, seed=3).items() if vp[mm[n]] != hand}
    assert complete(model, Z, marker_map=mm).diagnostics["pose_prior"]          # on by default
    on = complete(model, Z, marker_map=mm, settings=CompletionSettings.from_dict({"weights": {"pose_prior": 1e-3}}))   # a strong prior
    off = complete(model, Z, marker_map=mm, settings=CompletionSettings.from_dict({"weights": {"pose_prior": 0.0}}))
    assert on.diagnostics["pose_prior"] and not off.diagnostics["pose_prior"]
    xi_on = pp.deviations(on.part_rotations, model.part_parent)[hand]
    xi_off = pp.deviations(off.part_rotations, model.part_parent)[hand]
    P = pp.precision[hand]
    assert xi_on @ P @ xi_on < 0.1 * (xi_off @ P @ xi_off)      # the hand takes the learned mean
    # a model saved without a prior still completes, without one
    bare = replace(model, pose_prior=None)
    res = complete(bare, Z, marker_map=mm)
    assert not res.diagnostics["pose_prior"] and np.isfinite(res.vertices).all()


def test_shape_for_size_makes_the_mean_body_that_much_larger_or_smaller(setup):
    from scape_core.completion.init import shape_for_size

    model = setup["model"]
    R = np.tile(np.eye(3), (model.n_parts, 1, 1))
    mean = model.synthesize(R, np.zeros(len(model.shape_basis)))
    assert np.allclose(shape_for_size(model, 1.0), 0.0)
    h0 = np.ptp(mean[:, 2])
    for k in (0.92, 1.08):
        b = shape_for_size(model, k)
        h = np.ptp(model.synthesize(R, b)[:, 2])
        assert np.sign(h - h0) == np.sign(k - 1.0)                 # larger for k > 1, smaller for k < 1
        assert np.abs(b).max() <= 3.0 + 1e-12
    assert np.abs(shape_for_size(model, 3.0)).max() <= 3.0 + 1e-12   # clipped to 3 SD


@pytest.mark.parametrize("field, value", [("alternation.correspondence_rounds", 0), ("alternation.max_iterations", 0), ("alternation.inner_iterations", 1.5),
                                          ("weights.scan", 0.0), ("weights.pose_prior", -1.0), ("alternation.pose_iterations", -1),
                                          ("weights.marker", float("nan")), ("checks.unexplained_ratio", 0.0), ("checks.unexplained_distance", -1.0),
                                          ("init.fallback_above", -0.1), ("retry.runners_up", -1),
                                          ("retry.runners_up", 1.5), ("retry.search_from_fit", 1),
                                          ("retry.search_rounds", 0), ("continuation.rounds", -1),
                                          ("continuation.tolerance", -1e-5), ("alternation.converged_rounds", 0),
                                          ("alternation.shape_first_step_only", 1), ("continuation.chunk", -1),
                                          ("continuation.extrapolation", float("inf")), ("checks.void_distance", 0.0),
                                          ("checks.void_area", -0.01), ("correspondences.normal_cos", 1.0), ("correspondences.normal_cos", "0.7"),
                                          ("correspondences.normal_cos", True), ("free_space.enabled", 1), ("free_space.weight", -1.0),
                                          ("checks.free_space_area", float("nan")), ("restarts.count", 0), ("restarts.count", True),
                                          ("restarts.count", 1.5), ("restarts.workers", -1),
                                          ("continuation.gauss_newton_iterations", 1.5), ("weights.scan_marker", 0.0),
                                          ("weights.scan_marker", True), ("hop.parts", -1), ("hop.parts", 1.5),
                                          ("hop.angles_deg", ()), ("hop.angles_deg", (10.0, 180.0)),
                                          ("hop.angles_deg", 10.0), ("hop.gauss_newton_iterations", -1),
                                          ("alternation.marker_scan_rounds", 0), ("alternation.marker_scan_rounds", 2.0),
                                          ("alternation.marker_scan_rounds", True)])
def test_completion_settings_reject_values_that_cannot_run(field, value):
    group, name = field.split(".")
    with pytest.raises(InputError, match=field):
        CompletionSettings.from_dict({group: {name: value}})


def test_completion_settings_come_in_groups_from_nested_data():
    """Settings are nested groups; from_dict reads nested data (TOML, JSON) and names an unknown
    group or field; merged changes some knobs and keeps the rest; to_dict gives the data back."""
    from scape_core.completion import Alternation, Continuation

    s = CompletionSettings.from_dict({"alternation": {"correspondence_rounds": 4}, "seed": 2})
    assert s == CompletionSettings(alternation=Alternation(correspondence_rounds=4), seed=2)
    t = s.merged({"continuation": {"rounds": 0}})
    assert t.continuation == Continuation(rounds=0) and t.alternation == s.alternation and t.seed == 2
    assert CompletionSettings.from_dict(t.to_dict()) == t
    with pytest.raises(InputError, match="unknown group 'alternations'"):
        CompletionSettings.from_dict({"alternations": {}})
    with pytest.raises(InputError, match="unknown field alternation.rounds"):
        CompletionSettings.from_dict({"alternation": {"rounds": 3}})
    with pytest.raises(InputError, match="weights must be a table"):
        CompletionSettings.from_dict({"weights": 3.0})
    with pytest.raises(InputError, match="alternation must be Alternation"):
        CompletionSettings(alternation={"correspondence_rounds": 4})


def test_a_fit_that_leaves_the_scan_unexplained_is_retried_from_the_runners_up(setup):
    """The retry of a marker-free completion whose fit left part of the scan unexplained: a
    runner-up that fits no better is rejected, the next one that explains the scan is taken (and
    every try recorded); when none is better the first completion stands, flagged."""
    from scape_core.completion.fit import retry_from_other_starts
    from scape_core.geometry.rotations import rotation_from_twist

    m, F = setup["model"], setup["F"]
    R, V = setup["R"], setup["V"]
    P, N, _ = _front_scan(V, F)
    # without the Gauss-Newton stage, which would swing the limb back (tests/test_pose_gn.py)
    s = CompletionSettings.from_dict({"alternation": {"correspondence_rounds": 8}, "continuation": {"gauss_newton_iterations": 0}})

    def swung(part, angle):                         # one limb swung about x: a wrong pose
        from scape_core.completion.articulated import ArticulatedTemplate

        Rw = R.copy()
        D = rotation_from_twist(np.array([angle, 0.0, 0.0]))
        for p in ArticulatedTemplate(m).subtree(part):
            Rw[p] = D @ R[p]
        return CompletionState(Rw, np.zeros(3), V.mean(0))

    wrong, other_wrong = swung(15, np.pi / 2), swung(9, np.pi / 2)
    right = CompletionState(R, np.zeros(3), V.mean(0))
    first = complete(m, None, P, N, init=wrong, settings=s)
    first = replace(first, diagnostics={**first.diagnostics, "init": "scan", "init_info": {"runners_up": 2},
                                        "seconds_init": 0.0})
    assert first.diagnostics["scan_unexplained"], first.diagnostics["scan_to_model_tail_ratio"]
    err_first = np.linalg.norm(first.vertices - V, axis=1).mean()
    starts = [("runner-up 0", lambda: other_wrong), ("runner-up 1", lambda: right)]
    res = retry_from_other_starts(first, starts, m, (P, N), setup["mm"], None, None, s, 0.0)
    tries = res.diagnostics["retries"]
    assert [t["accepted"] for t in tries] == [False, True], tries
    err = np.linalg.norm(res.vertices - V, axis=1).mean()
    assert err < 0.02 and err < 0.5 * err_first, (err, err_first)
    assert not res.diagnostics["scan_unexplained"] and res.diagnostics["retried_from"] is not None
    assert res.diagnostics["init"] == "scan"
    # no better runner-up: the first completion is kept, low-confidence, saying so
    kept = retry_from_other_starts(first, starts[:1], m, (P, N), setup["mm"], None, None, s, 0.0)
    assert np.array_equal(kept.vertices, first.vertices)
    assert kept.low_confidence and any("no other start" in w for w in kept.warnings), kept.warnings
    assert [t["accepted"] for t in kept.diagnostics["retries"]] == [False]
    # the tries run in batches on the CPUs (forked here where the platform forks), taken in order:
    # the same outcome and record as one after the other, with the first search from the fit in
    # the runners-up's last batch
    def record(c):
        return [(t["start"], t["accepted"], round(t["scan_to_model_truncated_mm"], 9)) for t in c.diagnostics["retries"]]

    one_by_one, batched = (retry_from_other_starts(first, starts[:1], m, (P, N), setup["mm"], None, None,
                                                   s.merged({"restarts": {"workers": w}}), 0.0, search_from=lambda st: right)
                           for w in (1, 2))
    assert record(one_by_one) == record(batched), (record(one_by_one), record(batched))
    assert np.array_equal(one_by_one.vertices, batched.vertices)
    assert [t[:2] for t in record(batched)] == [("runner-up 0", False), ("search from the fit", True)]


def test_the_search_from_the_fit_is_repeated_from_its_own_fit_while_it_gets_closer(setup):
    """The last retry start (the search run again from a fit) goes in rounds: a round that
    explains the scan better than the fit it started from but is still flagged is searched from
    again; one that explains it worse ends the rounds; the first round that passes is taken."""
    from scape_core.completion.fit import retry_from_other_starts
    from scape_core.completion.articulated import ArticulatedTemplate
    from scape_core.geometry.rotations import rotation_from_twist

    m, F = setup["model"], setup["F"]
    R, V = setup["R"], setup["V"]
    P, N, _ = _front_scan(V, F)
    # without the Gauss-Newton stage, which would swing the limb back (tests/test_pose_gn.py)
    s = CompletionSettings.from_dict({"alternation": {"correspondence_rounds": 8}, "continuation": {"gauss_newton_iterations": 0}})

    def swung(angle, arm=0.0):                      # the right leg (and an arm) swung about x
        Rw = R.copy()
        for part, a in ((15, angle), (9, arm)):
            D = rotation_from_twist(np.array([a, 0.0, 0.0]))
            for p in ArticulatedTemplate(m).subtree(part):
                Rw[p] = D @ R[p]
        return CompletionState(Rw, np.zeros(3), V.mean(0))

    first = complete(m, None, P, N, init=swung(np.pi / 2), settings=s)
    first = replace(first, diagnostics={**first.diagnostics, "init": "scan", "init_info": {"runners_up": 0},
                                        "seconds_init": 0.0})
    assert first.diagnostics["scan_unexplained"]
    # a "search" that leads closer in steps: still flagged from the first fit, right from the next
    calls = []

    def search_from(state, answers):
        calls.append(state)
        return answers[len(calls) - 1]

    closer = swung(np.pi / 3)
    res = retry_from_other_starts(first, [], m, (P, N), setup["mm"], None, None, s, 0.0,
                                  search_from=lambda st: search_from(st, [closer, CompletionState(R, np.zeros(3), V.mean(0))]))
    tries = res.diagnostics["retries"]
    assert [t["start"] for t in tries] == ["search from the fit", "search from the fit, round 2"], tries
    assert [t["accepted"] for t in tries] == [False, True], tries
    assert tries[0]["scan_to_model_truncated_mm"] < first.diagnostics["scan_to_model_truncated_mm"]
    assert np.array_equal(calls[0].part_rotations, first.part_rotations)
    assert not np.array_equal(calls[1].part_rotations, first.part_rotations)   # round 2 from round 1's fit
    assert np.linalg.norm(res.vertices - V, axis=1).mean() < 0.02
    # a round that explains the scan worse than its start ends the rounds
    calls.clear()
    worse = swung(np.pi / 2, arm=np.pi / 2)
    kept = retry_from_other_starts(first, [], m, (P, N), setup["mm"], None, None, s, 0.0,
                                   search_from=lambda st: search_from(st, [worse, closer, closer]))
    assert len(kept.diagnostics["retries"]) == 1 and len(calls) == 1, kept.diagnostics["retries"]
    assert np.array_equal(kept.vertices, first.vertices) and kept.low_confidence
    # the number of rounds is a setting
    calls.clear()
    one = retry_from_other_starts(first, [], m, (P, N), setup["mm"], None, None,
                                  s.merged({"retry": {"search_rounds": 1}}), 0.0,
                                  search_from=lambda st: search_from(st, [closer, closer]))
    assert len(one.diagnostics["retries"]) == 1 and len(calls) == 1


def test_model_void_measures_the_body_where_an_all_around_scan_has_no_data():
    """``model_void``: the share of a mesh's area farther than the void distance from every scan
    point, counted inside the scan's bounding box only (a raised hand above the scanner's range is
    missing, not misplaced); None for a single view, whose far side is unseen by design."""
    import trimesh
    from scipy.spatial import cKDTree

    from scape_core.completion.objective import model_void

    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    P, fid = trimesh.sample.sample_surface(box, 6000, seed=1)
    N = box.face_normals[fid]
    tree = cKDTree(P)
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    inside = model_void(ball.vertices, ball.faces, P, N, tree)            # 0.9 m from every wall
    assert inside["area_fraction"] == pytest.approx(1.0) and inside["truncated_mm"] == pytest.approx(80.0)
    near = model_void(ball.vertices + [0.93, 0.0, 0.0], ball.faces, P, N, tree)   # at the wall: 0-0.17 m
    assert 0.0 < near["area_fraction"] < 0.6, near
    above = model_void(ball.vertices + [0.0, 0.0, 1.5], ball.faces, P, N, tree)   # out of the scanned volume
    assert above["area_fraction"] == 0.0 and above["truncated_mm"] == 0.0
    front = P[:, 1] < -0.99                                                # one face seen: a single view
    assert model_void(ball.vertices, ball.faces, P[front], np.tile([0.0, -1.0, 0.0], (int(front.sum()), 1)),
                       cKDTree(P[front])) is None


def test_an_all_around_completion_with_its_body_in_a_void_is_flagged(setup):
    """The body test in the completion's diagnostics: a good all-around fit is not flagged; with a
    void distance no fit can meet, the same fit is flagged, warned about and low-confidence."""
    import trimesh

    m, F, V, R = setup["model"], setup["F"], setup["V"], setup["R"]
    rng = np.random.default_rng(3)
    P = V + rng.normal(scale=0.001, size=V.shape)
    N = np.asarray(trimesh.Trimesh(V, F, process=False).vertex_normals)
    init = CompletionState(R, np.zeros(3), V.mean(0))
    s = CompletionSettings.from_dict({"alternation": {"correspondence_rounds": 4}, "continuation": {"rounds": 0}})
    good = complete(m, None, P, N, init=init, settings=s)
    d = good.diagnostics
    assert not d["model_in_void"] and d["model_void_area_fraction"] < s.checks.void_area, d["model_void_area_fraction"]
    assert not any("no data" in w for w in good.warnings)
    strict = complete(m, None, P, N, init=init, settings=s.merged({"checks": {"void_distance": 1e-4, "void_area": 1e-6}}))
    assert strict.diagnostics["model_in_void"] and strict.low_confidence
    assert any("all-around scan has no data" in w for w in strict.warnings), strict.warnings
    # a single view is never tested: its far side is unseen by design
    Pf, Nf, _ = _front_scan(V, F)
    front = complete(m, None, Pf, Nf, init=init, settings=s.merged({"checks": {"void_distance": 1e-4, "void_area": 1e-6}}))
    assert front.diagnostics["model_void_area_fraction"] is None and not front.diagnostics["model_in_void"]


def test_surface_metrics_see_only_the_distance_to_the_surface_not_sliding_along_it():
    import trimesh

    from scape_sim.evaluate.completion import surface_metrics

    s = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    V, F = np.asarray(s.vertices), np.asarray(s.faces)
    assert surface_metrics(V, F, V)["mean_mm"] < 1e-3
    a = np.radians(10.0)                      # slide every vertex along the sphere: 17 mm on the equator
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    slid = V @ Rz.T
    vertex_mm = np.linalg.norm(slid - V, axis=1).mean() * 1e3
    surf = surface_metrics(V, F, slid)
    assert vertex_mm > 10 and surf["mean_mm"] < 0.5, (vertex_mm, surf)
    grown = surface_metrics(V, F, V * 1.05, seen=V[:, 2] > 0)          # 5 mm off the surface everywhere
    assert abs(grown["mean_mm"] - 5.0) < 0.3 and abs(grown["seen"]["mean_mm"] - 5.0) < 0.3


def test_run_case_reports_surface_errors_and_the_fit_from_the_truth(setup):
    from scape_sim.evaluate.completion import oracle_state, run_case

    V, F, m, mm = setup["V"], setup["F"], setup["model"], setup["mm"]
    Z = _markers(V, mm)                              # exact markers
    res = run_case(m, V, F, m.face_parts, markers=Z, marker_map=mm, baselines=False, oracle_start=True)
    for meth in ("scape", "scape_from_truth"):
        met = res[meth]["metrics"]
        assert met["surface"]["mean_mm"] <= met["mean_mm"] + 1e-9, (meth, met)
    # the truth is representable: the model fitted to it is the mesh itself (to the 1.6 mm the
    # shape prior costs: beta comes out 4 % short), and a fit from there to exact markers
    # stays near it
    st = oracle_state(m, V)
    assert np.linalg.norm(m.synthesize(st.part_rotations, st.shape, translation=st.translation) - V, axis=1).mean() < 3e-3
    # (52 exact markers pin less than the whole mesh: measured 3.4 mm from the truth, 3.9 from
    # the markers' own initialisation)
    from_truth = res["scape_from_truth"]["metrics"]["mean_mm"]
    assert from_truth < 5.0 and from_truth <= res["scape"]["metrics"]["mean_mm"], (from_truth, res["scape"]["metrics"])
    # both fits scored on one footing: the exact markers cost little at either, the terms add up
    for meth in ("scape", "scape_from_truth"):
        o = res[meth]["objective"]
        assert o["scan"] == 0.0 and o["markers"] < 1e-3 and o["total"] == pytest.approx(sum(v for k, v in o.items() if k != "total"))
    with pytest.raises(ValueError, match="topology"):
        oracle_state(m, V[:-1])


def test_a_scan_without_normals_is_oriented_from_its_points_or_its_sensor(setup):
    from scape_core.geometry.pointcloud import is_single_view
    from scape_core.completion.scan_terms import check_scan

    V, F, m = setup["V"], setup["F"], setup["model"]
    P, N, vis = _front_scan(V, F)
    # the estimate faces the camera (-y) as the given normals do: still a single view
    _, Ne = check_scan(P, None)
    assert is_single_view(Ne) and np.mean(np.einsum("ij,ij->i", Ne, N) > 0) > 0.9
    Z = _markers(V, setup["mm"], sigma=0.005)
    res = complete(m, Z, P, None, marker_map=setup["mm"])
    assert res.diagnostics["scan_normals"] == "estimated"
    err = np.linalg.norm(res.vertices - V, axis=1)
    assert err[vis].mean() < 0.012 and err[~vis].mean() < 0.02, (err[vis].mean(), err[~vis].mean())
    # a sensor position turns every normal, given or estimated, to face it
    behind = np.array([V[:, 0].mean(), 2.5, V[:, 2].mean()])
    _, Ns = check_scan(P, N, behind)
    assert (np.einsum("ij,ij->i", Ns, behind - P) >= 0).all()
    # the camera known (a single view): the fit says how much of the body lies where it saw empty
    # space (none of a right fit); free_space off, no map
    cam = np.array([V[:, 0].mean(), -2.5, V[:, 2].mean()])
    # (a shorter fit from the markers: these only read the free-space figure of a right fit)
    quick = CompletionSettings.from_dict({"alternation": {"correspondence_rounds": 4}, "continuation": {"rounds": 0}})
    fs = complete(m, Z, P, N, marker_map=setup["mm"], sensor_position=cam, settings=quick)
    assert fs.diagnostics["model_free_space_area_fraction"] < 0.002 and not fs.diagnostics["model_in_free_space"]
    off = complete(m, Z, P, N, marker_map=setup["mm"], sensor_position=cam, settings=quick.merged({"free_space": {"enabled": False}}))
    assert off.diagnostics["model_free_space_area_fraction"] is None
    assert res.diagnostics["model_free_space_area_fraction"] is None       # no camera, no map
    with pytest.raises(InputError, match="sensor position must be 3 finite numbers"):
        complete(m, Z, P, None, marker_map=setup["mm"], sensor_position=[0.0, 1.0])
    with pytest.raises(InputError, match="sensor position given without scan points"):
        complete(m, Z, None, None, marker_map=setup["mm"], sensor_position=[0.0, 0.0, 0.0])


def test_the_completion_objective_counts_every_scan_point_and_prefers_the_right_body(setup):
    """``completion_objective`` scores completions of one scan on one footing: every scan point
    counts (truncated at the gate), so a fit that leaves a limb off its data scores worse than the
    right body although its logged energy counts fewer correspondences."""
    from scape_core.completion.objective import completion_objective
    from scape_core.completion.articulated import ArticulatedTemplate
    from scape_core.geometry.rotations import rotation_from_twist

    m, F, R, V, beta = setup["model"], setup["F"], setup["R"], setup["V"], setup["beta"]
    P, N, _ = _front_scan(V, F)
    # without the Gauss-Newton stage, which would swing the limb back (tests/test_pose_gn.py)
    s = CompletionSettings.from_dict({"alternation": {"correspondence_rounds": 8}, "continuation": {"gauss_newton_iterations": 0}})
    right = complete(m, None, P, N, init=CompletionState(R, beta, V.mean(0)), settings=s)
    Rw = R.copy()
    D = rotation_from_twist(np.array([np.pi / 2, 0.0, 0.0]))
    for p in ArticulatedTemplate(m).subtree(15):
        Rw[p] = D @ R[p]
    wrong = complete(m, None, P, N, init=CompletionState(Rw, beta, V.mean(0)), settings=s)
    assert wrong.diagnostics["scan_unexplained"]
    o_right, o_wrong = (completion_objective(m, c, P, N, settings=s) for c in (right, wrong))
    assert o_right["total"] < o_wrong["total"] and o_right["scan"] < o_wrong["scan"], (o_right, o_wrong)
    assert o_right["total"] == pytest.approx(sum(v for k, v in o_right.items() if k != "total"))
    assert all(v >= 0 for v in o_right.values())
    # a body nowhere near the scan: every point costs the gate
    far = replace(right, vertices=right.vertices + np.array([5.0, 0.0, 0.0]))
    o_far = completion_objective(m, far, P, N, settings=s, gate=0.03)
    assert o_far["scan"] == pytest.approx(s.weights.scan * 0.03 ** 2 * len(P) * min(1.0, s.correspondences.scan_subsample / len(P)))
    # markers: exact ones cost nothing, moved ones their weighted squared distance
    Z = _markers(right.vertices, setup["mm"])
    assert completion_objective(m, right, markers=Z, marker_map=setup["mm"], settings=s)["markers"] == pytest.approx(0.0, abs=1e-20)
    Z1 = {k: v + np.array([0.0, 0.0, 0.01]) for k, v in Z.items()}
    o_m = completion_objective(m, right, markers=Z1, marker_map=setup["mm"], settings=s)
    assert o_m["markers"] == pytest.approx(s.weights.marker * 1e-4 * len(Z1)) and o_m["scan"] == 0.0
    with pytest.raises(InputError, match="gate"):
        completion_objective(m, right, P, N, gate=0.0)



def test_markers_beside_a_scan_take_the_scan_marker_weight_and_markers_alone_keep_theirs(setup):
    """scan_marker_weight replaces marker_weight in a fit with a scan (None keeps it); a
    markers-only fit is untouched by it."""
    V, F, m, mm = setup["V"], setup["F"], setup["model"], setup["mm"]
    P, N, _ = _front_scan(V, F)
    Z = _markers(V, mm, sigma=0.01, seed=3)
    s = CompletionSettings.from_dict({"alternation": {"correspondence_rounds": 3, "marker_scan_rounds": None}, "continuation": {"rounds": 0}})
    a = complete(m, Z, P, N, marker_map=mm, settings=s.merged({"weights": {"scan_marker": 1.0}}))
    b = complete(m, Z, P, N, marker_map=mm, settings=s.merged({"weights": {"scan_marker": None, "marker": 1.0}}))
    c = complete(m, Z, P, N, marker_map=mm, settings=s.merged({"weights": {"scan_marker": None}}))
    assert np.allclose(a.vertices, b.vertices) and not np.allclose(a.vertices, c.vertices)
    mo = [complete(m, Z, marker_map=mm, settings=s.merged({"weights": {"scan_marker": w}})).vertices for w in (1.0, 30.0)]
    assert np.allclose(mo[0], mo[1])


@pytest.fixture(scope="module")
def heldout_case(setup):
    """A person the model never saw (anny, no shape coefficients make them), in a pose sampled apart
    from every data set, scanned by the noisy WBX, with 52 markers of 1 cm noise."""
    from scape_sim.evaluate.completion import make_heldout_cases, noisy_markers
    from scape_sim.scanner import load_rig, scan_mesh

    case = make_heldout_cases(1, seed=11)[0]
    V = case["vertices"]
    names = list(setup["mm"])
    ids = np.array([setup["mm"][n] for n in names])
    Z = noisy_markers(V, names, ids, 0.01, np.random.default_rng(11))
    scan, _ = scan_mesh(V, setup["F"], load_rig("cyberware_wbx"), seed=11, compute_coverage=False)
    return {"V": V, "Z": Z, "scan": scan}


@pytest.mark.slow
def test_a_held_out_person_in_a_held_out_pose_is_completed_or_flagged(setup, heldout_case):
    """Targets the model cannot represent exactly: a held-out anny person in a held-out pose, a
    noisy WBX scan, markers with 1 cm noise, and the 8-pose, 3-component test model. Measured:
    markers alone 47.6 mm (bound 25 % above); scan + markers 73.9 mm (a limb misplaced: 8 training
    poses do not span the held-out pose), which the completion must not report as a confident
    result: a scan fit worse than the markers' own is flagged low confidence, with warnings."""
    model = with_marker_map(setup["model"], setup["mm"])
    V, Z, scan = heldout_case["V"], heldout_case["Z"], heldout_case["scan"]
    markers = complete(model, Z)
    both = complete(model, Z, scan.points, scan.normals)
    err = {k: float(np.linalg.norm(c.vertices - V, axis=1).mean() * 1e3)
           for k, c in (("markers", markers), ("scan+markers", both))}
    assert err["markers"] < 1.25 * 47.6, err
    if err["scan+markers"] > err["markers"]:
        assert both.low_confidence and both.warnings, (err, both.warnings)


def test_the_nricp_baseline_starts_as_a_user_would_from_the_markers_or_rigid_icp():
    """rigid_template: Procrustes on the markers when there are any (exact for exact markers), else
    the centroids matched and a trimmed rigid ICP about the vertical, without SCAPE's pose search."""
    from types import SimpleNamespace

    import trimesh

    from scape_core.geometry.rotations import rotation_from_twist
    from scape_sim.evaluate.completion import rigid_template

    box = trimesh.creation.box(extents=(0.4, 0.25, 1.7)).subdivide().subdivide()
    X = np.asarray(box.vertices, np.float64)
    R = rotation_from_twist(np.array([0.0, 0.0, 0.35]))
    Y = X @ R.T + np.array([0.3, -0.2, 0.9])
    model = SimpleNamespace(template_vertices=X)
    ids = np.array([0, 5, 17, 40, 77])
    assert np.allclose(rigid_template(model, Y, ids, Y[ids]), Y, atol=1e-9)
    P = trimesh.sample.sample_surface(trimesh.Trimesh(Y, box.faces, process=False), 20000, seed=1)[0]
    Yi = rigid_template(model, P)
    centroids_only = X - X.mean(axis=0) + P.mean(axis=0)
    err, err0 = (np.linalg.norm(A - Y, axis=1).mean() for A in (Yi, centroids_only))
    assert err < 0.05 and err < 0.5 * err0, (err, err0)   # measured 0.030 m against 0.060
