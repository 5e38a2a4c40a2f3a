"""Marker-free pose initialisation (scape_core.pose_search) and marker-free scan completion."""

from __future__ import annotations

import numpy as np
import pytest

from scape_core.completion.complete import complete
from scape_core.errors import InputError
from scape_core.completion.articulated import ArticulatedTemplate
from scape_core.completion.search_settings import PoseSearchSettings, TrunkSettings
from scape_core.completion.pose_search import PoseSearch, articulated_search
from scape_core.geometry.rotations import rotation_grid
from scape_core.geometry.rotations import rotation_angle, rotation_from_twist
from scape_core.model.skeleton import part_motions
from tests.test_completion import _front_scan
from tests.test_shape_model import small_models


@pytest.fixture(scope="module")
def setup():
    sm = small_models()
    model = sm["model"]
    # a training pose's part rotations, its mesh; the other training poses are the candidates
    R, _ = part_motions(model.template_vertices, sm["poses"][3], model.faces, model.face_parts, model.n_parts)
    cands = [part_motions(model.template_vertices, Y, model.faces, model.face_parts, model.n_parts)[0]
             for i, Y in enumerate(sm["poses"]) if i != 3]
    return {**sm, "R": R, "cands": np.stack(cands)}


def test_rotation_grid_holds_the_identity_and_the_requested_angles():
    G = rotation_grid(10, (30.0, 90.0))
    assert G.shape == (21, 3, 3)
    ang = np.degrees(rotation_angle(G))
    assert ang[0] == pytest.approx(0.0, abs=1e-9)
    assert np.allclose(np.sort(ang[1:]), [30.0] * 10 + [90.0] * 10)
    assert np.allclose(np.einsum("kab,kcb->kac", G, G), np.eye(3), atol=1e-12)


def test_search_settings_take_knobs_by_name_and_name_the_bad_field():
    """The settings' groups take their knobs by field name (``for_view`` on top of the single-view
    defaults); a bad value or an unknown name raises an InputError naming it."""
    s = PoseSearchSettings.for_view(True, headings=3, workers=1)
    assert (s.trunk.headings, s.parallel.workers, s.selection.full_searches, s.selection.flip_twins) == (3, 1, 1, 0)
    assert s.trunk.tilt_deg == (30.0,) and not s.trunk.root_polish and not s.selection.root_before_full
    assert PoseSearchSettings.for_view(False) == PoseSearchSettings()
    assert PoseSearchSettings.for_view(True, full_searches=2).selection.full_searches == 2
    whole = PoseSearchSettings(trunk=TrunkSettings(headings=2)).with_knobs(seed=5)
    assert whole.trunk.headings == 2 and whole.sampling.seed == 5
    for knobs, name in ((dict(headings=0), "trunk.headings"), (dict(trim=1.5), "parts.trim"),
                        (dict(rigid="pelvis"), "trunk.rigid"), (dict(scales=()), "selection.scales"),
                        (dict(truncation=-1.0), "scoring.truncation"), (dict(workers=-1), "parallel.workers"),
                        (dict(root_polish=1), "trunk.root_polish")):
        with pytest.raises(InputError, match=name.replace(".", r"\.")):
            PoseSearchSettings.from_knobs(**knobs)
    with pytest.raises(InputError, match="no knob named 'headingz'"):
        PoseSearchSettings.from_knobs(headingz=4)


def test_articulated_template_is_the_template_at_rest_and_keeps_joints_connected(setup):
    model = setup["model"]
    art = ArticulatedTemplate(model)
    L = model.n_parts
    X, N = art.pose(np.tile(np.eye(3), (L, 1, 1)), np.zeros(3))
    assert np.allclose(X, model.template_vertices)
    # a rotated child moves about its joint: the joint centre, carried by parent and child, agrees
    R = np.tile(np.eye(3), (L, 1, 1))
    child = next(l for l in art.order if l != art.root and art.children[l])
    for p in art.subtree(child):
        R[p] = rotation_from_twist(np.array([0.0, 0.8, 0.3]))
    P = art.posed_pivots(R, np.array([0.1, 0.0, 0.0]))
    assert np.allclose(P[child], art.pivot[child] + [0.1, 0.0, 0.0])
    X2, _ = art.pose(R, np.array([0.1, 0.0, 0.0]))
    fixed = art.members[art.root]
    assert np.allclose(X2[fixed], model.template_vertices[fixed] + [0.1, 0.0, 0.0])
    moved = art.members[child]
    assert np.linalg.norm(X2[moved] - model.template_vertices[moved], axis=1).max() > 0.02


@pytest.mark.slow   # about 35 s; the facing-away and front-scan tests keep the search in the default suite
def test_search_recovers_a_pose_from_an_all_around_scan(setup):
    """The articulated template in a known pose, sampled all around: the search finds it."""
    model = setup["model"]
    art = ArticulatedTemplate(model)
    t_true = np.array([0.2, -0.1, 0.0])
    X, N = art.pose(setup["R"], t_true)
    res = articulated_search(model, X, N, setup["cands"], PoseSearchSettings.from_knobs(headings=4, workers=2))
    err = np.linalg.norm(res.vertices - X, axis=1)
    assert err.mean() < 0.025 and np.median(err) < 0.01, (err.mean(), np.median(err))
    assert res.part_rotations.shape == (model.n_parts, 3, 3)
    assert not res.info["single_view"]
    # the trunk starts, quick sweeps and full searches in two forked workers find what one process does
    one = articulated_search(model, X, N, setup["cands"], PoseSearchSettings.from_knobs(headings=4, workers=1))
    assert np.array_equal(one.part_rotations, res.part_rotations) and np.array_equal(one.translation, res.translation)
    for k in ("trunk_scores", "quick_scores", "full_scores", "part_searches", "scale"):
        assert one.info[k] == res.info[k], k


def test_marker_free_front_scan_completion_beats_whole_body_candidates(setup):
    """A single front view of a mesh the model represents, no markers: automatic initialisation
    then the SCAPE alternation. The pose is not among the candidates (the other training poses);
    the articulated search must beat the whole-body candidate search it extends."""
    from scape_core.completion.settings import CompletionSettings

    model = setup["model"]
    beta = np.array([0.8, -0.5, 0.3])
    V = model.synthesize(setup["R"], beta, translation=np.array([0.1, -0.05, 1.0]))
    P, N, vis = _front_scan(V, setup["F"])
    pc = np.stack([model.skeleton.joint_twists(R) for R in setup["cands"]])
    errs = {}
    for method in ("articulated", "candidates"):
        # one fit each (restarts: their own test), without the continuation (Gauss-Newton and the
        # part hop polish either start: 4.2 against 7.5 mm; the alternation alone 7.5 against 78)
        res = complete(model, scan_points=P, scan_normals=N, pose_candidates=pc,
                       settings=CompletionSettings.from_dict({"init": {"method": method}, "restarts": {"count": 1}, "continuation": {"rounds": 0}}))
        assert res.diagnostics["init"] == "scan"
        if method == "articulated":
            assert res.diagnostics["init_info"]["learned_prior"] is True
        errs[method] = float(np.linalg.norm(res.vertices - V, axis=1).mean())
    assert res.diagnostics["init_info"]["hypotheses"] > 1
    assert errs["articulated"] < 0.05 and errs["articulated"] < 0.75 * errs["candidates"], errs


@pytest.mark.parametrize("view", ["front", "all-around"])
def test_batched_rotation_scores_equal_one_score_per_rotation(setup, view):
    """The search scores a configuration rotated about a joint in batches (one k-d tree, the scan
    samples rotated the other way, samples that cannot gain skipped): the same scores as one
    evaluation per rotation, and points outside the distance field's grid read the truncation."""
    from scape_core.completion.articulated import PartScorer

    model = setup["model"]
    art = ArticulatedTemplate(model)
    X, N = art.pose(setup["R"], np.zeros(3))
    if view == "front":
        P, N, _ = _front_scan(X, setup["F"])
    else:
        P = X
    st = PoseSearchSettings.from_knobs(scan_points=300)
    sc = PartScorer(art, P, N, st, np.random.default_rng(0))
    assert sc.single_view == (view == "front")
    R = np.tile(np.eye(3), (art.L, 1, 1))
    l = next(p for p in art.order if p != art.root and art.children[p])
    parts = art.subtree(l)
    W, NW = art.pose_parts(R, np.zeros(3), parts, art.members)
    aw = np.concatenate([art.area[art.members[p]] for p in parts])
    c = art.posed_pivots(R, np.zeros(3))[l]
    d_fixed = sc.fixed_distances(art.pose_parts(R, np.zeros(3), [art.root], art.members)[0])
    assert (d_fixed < sc.tau).any() and (d_fixed == sc.tau).any()
    local = np.arange(len(sc.S))
    D = rotation_grid(6, (30.0, 90.0, 150.0))
    one = np.array([sc.score((W - c) @ Dk.T + c, NW @ Dk.T, aw, d_fixed, local) for Dk in D])
    assert np.allclose(sc.score_rotated(W, NW, aw, d_fixed, local, c, D), one, rtol=0, atol=1e-15)
    assert len(set(np.round(one, 12))) > 5                  # the rotations really score differently
    far = np.array([[50.0, 0.0, 0.0], [0.0, -50.0, 3.0]])
    assert np.all(sc.scan_distance(far) == sc.tau)
    assert sc.scan_distance(P[:5]).max() < 1e-9 + sc.h


@pytest.mark.slow   # 28 s; the search's free-space weight is 0 by default
def test_the_free_space_term_scores_a_limb_in_front_of_the_scan_and_is_batched_alike(setup):
    """With the scan's free space (a front view, its camera known), a part rotated off the scan
    toward the camera pays for its area there; the right pose pays nothing; the batched scores
    still equal one score per rotation."""
    from scape_core.completion.free_space import FreeSpaceMap
    from scape_core.completion.articulated import PartScorer

    model = setup["model"]
    art = ArticulatedTemplate(model)
    X, N = art.pose(setup["R"], np.zeros(3))
    P, Np, _ = _front_scan(X, setup["F"])
    cam = np.array([X[:, 0].mean(), -2.5, X[:, 2].mean()])
    fs = FreeSpaceMap(P, cam)
    st = PoseSearchSettings.from_knobs(scan_points=300, free_space_weight=1.0)
    sc = PartScorer(art, P, Np, st, np.random.default_rng(0), fs)
    sc0 = PartScorer(art, P, Np, st, np.random.default_rng(0))
    assert sc0.free_space is None and sc.free_space is fs
    R = setup["R"]
    l = next(p for p in art.order if p != art.root and art.children[p] and len(art.subtree(p)) >= 2)
    parts = art.subtree(l)
    W, NW = art.pose_parts(R, np.zeros(3), parts, art.members)
    aw = np.concatenate([art.area[art.members[p]] for p in parts])
    c = art.posed_pivots(R, np.zeros(3))[l]
    d_fixed = sc.fixed_distances(art.pose_parts(R, np.zeros(3), [art.root], art.members)[0])
    local = np.arange(len(sc.S))
    assert sc.free_cost(W, NW, aw) == pytest.approx(0.0, abs=1e-12)     # the right pose: nothing in free space
    D = rotation_grid(8, (45.0, 90.0))
    one = np.array([sc.score((W - c) @ Dk.T + c, NW @ Dk.T, aw, d_fixed, local) for Dk in D])
    zero = np.array([sc0.score((W - c) @ Dk.T + c, NW @ Dk.T, aw, d_fixed, local) for Dk in D])
    cost = np.array([sc.free_cost((W - c) @ Dk.T + c, NW @ Dk.T, aw) for Dk in D])
    assert np.allclose(one - zero, cost, rtol=0, atol=1e-15)
    assert (cost > 0).sum() >= 3 and cost.max() > 1e-4                # some rotations put the limb in free space
    assert np.allclose(sc.score_rotated(W, NW, aw, d_fixed, local, c, D), one, rtol=0, atol=1e-15)
    off = PoseSearchSettings.from_knobs(scan_points=300, free_space_weight=0.0)
    assert PartScorer(art, P, Np, off, np.random.default_rng(0), fs).free_space is None
    # the whole search takes the term (every batched path: grid, candidates, look-ahead) only when
    # weighted: weight 0 with the map is the search without it, weight 1 scores (and here places) otherwise
    runs = [articulated_search(model, P, Np, setup["cands"], PoseSearchSettings.for_view(True, free_space_weight=w),
                               free_space=f) for w, f in ((0.0, fs), (0.0, None), (1.0, fs))]
    assert runs[0].score == runs[1].score and np.array_equal(runs[0].part_rotations, runs[1].part_rotations)
    assert runs[2].score != runs[0].score


@pytest.mark.slow   # 42 s on 2 cores; the default suite is at its 10-minute budget
def test_restarts_keep_the_fit_the_objective_scores_lowest_in_parallel_or_not(setup):
    """``restarts``: whole marker-free fits from seeds seed, seed + 1, ...; the one with the lowest
    completion objective is kept, and the forked workers give the same fits as running them in turn."""
    from scape_core.completion.settings import CompletionSettings
    from scape_core.completion.objective import completion_objective

    model = setup["model"]
    V = model.synthesize(setup["R"], np.array([0.8, -0.5, 0.3]), translation=np.array([0.1, -0.05, 1.0]))
    P, N, _ = _front_scan(V, setup["F"])
    pc = np.stack([model.skeleton.joint_twists(R) for R in setup["cands"]])
    quick = CompletionSettings.from_dict({"continuation": {"rounds": 0}, "retry": {"runners_up": 0, "search_from_fit": False},
                                          "alternation": {"correspondence_rounds": 6}, "init": {"headings": 2}})
    # each seed's fit on its own (what the restarts run in turn with restart_workers = 1)
    alone = [complete(model, scan_points=P, scan_normals=N, pose_candidates=pc,
                      settings=quick.merged({"seed": k, "restarts": {"count": 1}})) for k in (0, 1)]
    objective = [completion_objective(model, c, P, N, settings=quick)["total"] for c in alone]
    res = complete(model, scan_points=P, scan_normals=N, pose_candidates=pc,
                   settings=quick.merged({"restarts": {"count": 2, "workers": 2}}))
    rs = res.diagnostics["restarts"]
    assert [r["seed"] for r in rs] == [0, 1] and sum(r["chosen"] for r in rs) == 1
    best = min(rs, key=lambda r: r["objective"])
    assert best["chosen"]
    assert completion_objective(model, res, P, N, settings=quick)["total"] == \
        pytest.approx(best["objective"], rel=1e-12)
    # the forked workers give the same fits as running them alone
    assert [r["objective"] for r in rs] == pytest.approx(objective, rel=1e-12)
    assert np.array_equal(res.vertices, alone[int(np.argmin(objective))].vertices)
    with pytest.raises(InputError, match="restarts"):
        CompletionSettings.from_dict({"restarts": {"count": 0}})


@pytest.mark.slow   # 18-27 s on 2 cores; the default suite is at its 10-minute budget
def test_candidate_fallback_runs_only_when_the_articulated_search_scores_badly(setup):
    """The whole-body candidate search is a fallback: skipped when the articulated search already
    explains the scan (its two-sided score under ``init_fallback_above``), run (and recorded)
    when the threshold is 0."""
    from scape_core.completion.settings import CompletionSettings

    model = setup["model"]
    V = model.synthesize(setup["R"], np.zeros(3), translation=np.array([0.0, 0.0, 1.0]))
    P, N, _ = _front_scan(V, setup["F"])
    info = {}
    for above in (0.1, 0.0):
        res = complete(model, scan_points=P, scan_normals=N,
                       settings=CompletionSettings.from_dict({"init": {"headings": 2, "fallback_above": above}, "alternation": {"correspondence_rounds": 1}, "continuation": {"rounds": 0}, "restarts": {"count": 1}}))
        info[above] = res.diagnostics["init_info"]
    assert info[0.1]["rigid_score_mm"] < 100.0
    assert info[0.1]["candidates_score_mm"] is None
    assert info[0.0]["candidates_score_mm"] is not None and info[0.0]["candidates_score_mm"] > 0


@pytest.mark.slow   # 25 s; an option test (pose_prior = 0)
def test_pose_prior_zero_turns_the_learned_prior_off_in_the_marker_free_search_too(setup):
    from scape_core.completion.settings import CompletionSettings

    model = setup["model"]
    V = model.synthesize(setup["R"], np.zeros(3), translation=np.array([0.0, 0.0, 1.0]))
    P, N, _ = _front_scan(V, setup["F"])
    res = complete(model, scan_points=P, scan_normals=N,
                   settings=CompletionSettings.from_dict({"weights": {"pose_prior": 0.0}, "init": {"headings": 2}, "alternation": {"correspondence_rounds": 1}, "continuation": {"rounds": 0}}))
    assert res.diagnostics["init_info"]["learned_prior"] is False
    assert res.diagnostics["pose_prior"] is False


def test_all_around_scan_of_a_body_facing_away_is_not_built_backwards(setup):
    """A torso is nearly front-back symmetric: from a single start heading the trunk fit alone
    cannot tell the body from its twin turned 180 degrees. The search tries the twin and the
    whole-body score with the learned pose prior picks the right one."""

    model = setup["model"]
    prior = model.pose_prior
    assert prior is not None
    art = ArticulatedTemplate(model)
    Rz = rotation_from_twist(np.array([0.0, 0.0, np.pi]))
    R_true = np.einsum("ab,lbc->lac", Rz, setup["R"])
    X, N = art.pose(R_true, np.array([0.1, 0.2, 0.0]))
    chest = {}
    for twins in (0, 1):
        res = articulated_search(model, X, N, setup["cands"],
                                 PoseSearchSettings.from_knobs(headings=1, tilt_deg=(), flip_twins=twins), pose_prior=prior)
        chest[twins] = float(np.degrees(rotation_angle(res.part_rotations[art.root].T @ R_true[art.root])))
        if twins:
            err = np.linalg.norm(res.vertices - X, axis=1)
    assert chest[1] < 20.0 and err.mean() < 0.03, (chest, err.mean())
    assert chest[0] > 90.0, chest          # without the twin the only start heading faces the wrong way


@pytest.mark.slow   # 18-27 s on 2 cores; the default suite is at its 10-minute budget
def test_runners_up_are_the_other_trunk_placements_searched_in_full_on_request(setup):
    """``alternative(k)``: the hypotheses that lost, for a caller that can reject the winner. A
    runner-up searched in full on request equals the same one searched in full up front, and the
    facing-away body's runner-up is its twin turned about the up axis."""

    model = setup["model"]
    art = ArticulatedTemplate(model)
    Rz = rotation_from_twist(np.array([0.0, 0.0, np.pi]))
    R_true = np.einsum("ab,lbc->lac", Rz, setup["R"])
    X, N = art.pose(R_true, np.array([0.1, 0.2, 0.0]))
    prior = model.pose_prior
    kw = dict(headings=1, tilt_deg=(), flip_twins=1, root_polish=False)
    lazy = articulated_search(model, X, N, setup["cands"], PoseSearchSettings.from_knobs(full_searches=1, **kw), pose_prior=prior)
    eager = articulated_search(model, X, N, setup["cands"], PoseSearchSettings.from_knobs(full_searches=2, **kw), pose_prior=prior)
    assert lazy.n_alternatives == eager.n_alternatives == 1
    assert isinstance(lazy.alternative.__self__, PoseSearch)        # the runners-up come from the search
    a_lazy, a_eager = lazy.alternative(0), eager.alternative(0)
    assert np.allclose(lazy.part_rotations, eager.part_rotations, atol=1e-12)
    assert np.allclose(a_lazy["part_rotations"], a_eager["part_rotations"], atol=1e-12)
    assert a_lazy["score"] == pytest.approx(a_eager["score"], abs=1e-12) and a_lazy["score"] >= lazy.score
    turn = np.degrees(rotation_angle(a_lazy["part_rotations"][art.root].T @ lazy.part_rotations[art.root]))
    assert turn > 120.0, turn
    Xa, _ = art.pose(a_lazy["part_rotations"], a_lazy["translation"], a_lazy["scale"])
    assert np.allclose(a_lazy["center"], Xa.mean(0))


def test_search_from_a_fitted_state_keeps_a_right_pose_and_the_state_shape(setup):
    """The retry's last start: the articulated search run again from a fitted state's trunk
    placement. From the true state it stays at the true pose, with the state's shape."""
    from scipy.spatial import cKDTree

    from scape_core.completion.state import CompletionState
    from scape_core.completion.init import init_from_scan, pose_candidates_from_model

    model = setup["model"]
    beta = np.array([0.5, 0.0, -0.3])
    V = model.synthesize(setup["R"], beta, translation=np.array([0.0, 0.1, 1.0]))
    P, N, _ = _front_scan(V, setup["F"])
    pc = np.stack([model.skeleton.joint_twists(R) for R in setup["cands"]])
    _, _, info = init_from_scan(model, P, N, cKDTree(P), headings=2, pose_candidates=pc)
    assert info["runners_up"] >= 1 and callable(info["_runner_up"]) and callable(info["_search_from"])
    st = info["_search_from"](CompletionState(setup["R"], beta, V.mean(0)))
    assert np.array_equal(st.shape, beta)
    Y = model.synthesize(st.part_rotations, beta, translation=st.translation)
    err = np.linalg.norm(Y - V, axis=1)
    assert np.median(err) < 0.02, np.median(err)


@pytest.mark.slow   # 18-27 s on 2 cores; the default suite is at its 10-minute budget
def test_root_polish_places_the_root_of_a_bent_trunk(setup):
    """A bent trunk: the root part's side of the body leans one way, the rest of the trunk chain
    (and what hangs from it) the other. The chain, aligned as one rigid body, sits between its
    parts' tilts; ``root_polish`` adds each kept placement with its root part re-aligned alone,
    and the search, ranking both by score, ends closer to the true body."""
    model = setup["model"]
    art = ArticulatedTemplate(model)
    trunk = art.trunk()
    assert len(trunk) >= 2
    y = np.array([0.0, 1.0, 0.0])
    R_true = np.empty((model.n_parts, 3, 3))
    for p in range(model.n_parts):
        lower = any(p in art.subtree(q) for q in trunk[1:])
        R_true[p] = rotation_from_twist(np.radians(-30.0 if lower else 45.0) * y)
    X, N = art.pose(R_true, np.array([0.0, 0.0, 0.1]))
    out = {}
    for polish in (False, True):
        res = articulated_search(model, X, N, setup["cands"],
                                 PoseSearchSettings.from_knobs(headings=1, tilt_deg=(30.0,), keep_headings=1, flip_twins=0,
                                                    root_polish=polish))
        kept = [np.degrees(rotation_angle(np.asarray(Rr).T @ R_true[art.root])) for Rr in res.info["trunk_rotations"]]
        out[polish] = (len(kept), min(kept), float(np.linalg.norm(res.vertices - X, axis=1).mean()))
    assert out[True][0] == 2 * out[False][0], out          # one more placement per kept one
    assert out[True][1] <= out[False][1], out
    assert out[True][2] < 0.5 * out[False][2], out
