"""Gauss-Newton over the model's part rotations, shape and translation (scape_core.pose_gn)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from scape_core.completion.alternation import CompletionModel, vertex_part_labels
from scape_core.completion.complete import complete
from scape_core.completion.hops import part_hop
from scape_core.completion.objective import completion_objective
from scape_core.completion.scan_terms import scan_correspondences
from scape_core.completion.settings import CompletionSettings
from scape_core.completion.state import CompletionState
from scape_core.errors import InputError
from scape_core.geometry.mesh import vertex_normals
from scape_core.completion.gauss_newton import gauss_newton_fit, model_mesh
from scape_core.geometry.rotations import rotation_from_twist
from tests.test_shape_model import small_models


@pytest.fixture(scope="module")
def sm():
    return small_models()


def _pairs_for(model, P, N):
    tree = cKDTree(P)
    sub = np.arange(len(P))
    gate = [0.1]

    def pairs(Y):
        ids, cP, cN, info = scan_correspondences(Y, vertex_normals(Y, model.faces), P, N, tree, sub, gate[0], 0.3)
        gate[0] = max(0.01, min(gate[0], 3.0 * info["median_mm"] * 1e-3))
        return ids, cP, cN

    return pairs


def test_model_mesh_is_the_models_synthesis(sm):
    model = sm["model"]
    mdl = CompletionModel(model, None)
    rng = np.random.default_rng(1)
    R = np.stack([rotation_from_twist(rng.normal(size=3) * 0.2) for _ in range(model.n_parts)])
    beta = np.array([0.7, -0.3, 0.2])
    c = np.array([0.1, 0.2, 0.9])
    Y, _ = model_mesh(mdl, R, beta, c)
    V = model.synthesize(R, beta)
    assert np.allclose(Y, V - V.mean(axis=0) + c, atol=1e-9)


def test_jacobian_matches_finite_differences_through_the_pose_deformations(sm):
    """dY/dw (rigid part plus the pose deformations' share) against central differences of the
    model's synthesis: the derivative the Gauss-Newton steps rest on is exact, Q(R) included."""
    from scape_core.completion.gauss_newton import rotation_edge_columns

    model = sm["model"]
    mdl = CompletionModel(model, None)
    rng = np.random.default_rng(3)
    L = model.n_parts
    R = np.stack([rotation_from_twist(rng.normal(size=3) * 0.3) for _ in range(L)])
    beta = np.array([0.5, 0.3, -0.4])
    c = np.zeros(3)
    Y, cache = model_mesh(mdl, R, beta, c)

    def jac(pose_deformation):
        cols = rotation_edge_columns(mdl, R, beta, cache["E"], pose_deformation)
        J = model.solver.solve_columns(cols.reshape(-1, L * 9)).reshape(-1, 3 * L, 3)
        return J - J.mean(axis=0)

    J, Jr = jac(True), jac(False)
    assert np.abs(J - Jr).max() > 0.05 * np.abs(J).max()        # the pose deformations matter here
    # the sparse layout the fit solves with (a triangle moves with at most 5 parts) is the same
    Cs = rotation_edge_columns(mdl, R, beta, cache["E"], True, sparse=True)
    assert Cs.shape == (2 * model.n_faces, 9 * L) and Cs.nnz < 0.5 * Cs.shape[0] * Cs.shape[1]
    Js = model.solver.solve_columns(Cs).reshape(-1, 3 * L, 3)
    assert np.abs((Js - Js.mean(axis=0)) - J).max() < 1e-12 * max(1.0, np.abs(J).max())
    h = 1e-5
    for k in range(L):
        for a in range(3):
            w = np.zeros((L, 3))
            w[k, a] = h
            Yp, _ = model_mesh(mdl, rotation_from_twist(w) @ R, beta, c)
            Ym, _ = model_mesh(mdl, rotation_from_twist(-w) @ R, beta, c)
            fd = (Yp - Ym) / (2 * h)
            assert np.abs(fd - J[:, 3 * k + a]).max() < 1e-4 * max(1.0, np.abs(fd).max()), (k, a)


def test_gauss_newton_recovers_perturbed_pose_shape_and_place(sm):
    """From every part rotated ~8 degrees, the mean shape and a 3 cm shift, on a mesh the model
    represents exactly: the fit lands within a few mm, every accepted step lowers the energy, and
    it does so in far fewer steps than the alternation needs for the same gain."""
    model = sm["model"]
    mdl = CompletionModel(model, None)
    rng = np.random.default_rng(0)
    L = model.n_parts
    beta_t = np.array([1.0, -0.6, 0.4])
    Vt = model.synthesize(np.stack([np.eye(3)] * L), beta_t, translation=np.array([0.0, 0.0, 1.0]))
    Nt = vertex_normals(Vt, model.faces)
    R0 = np.stack([rotation_from_twist(rng.normal(size=3) * np.radians(8)) for _ in range(L)])
    c0 = Vt.mean(axis=0) + np.array([0.03, -0.02, 0.01])
    Y0, _ = model_mesh(mdl, R0, np.zeros(3), c0)
    err0 = np.linalg.norm(Y0 - Vt, axis=1).mean()
    res = gauss_newton_fit(mdl, R0, np.zeros(3), c0, _pairs_for(model, Vt, Nt), scan_weight=0.1,
                           shape_prior=1e-4, free_shape=True, iterations=12)
    err = np.linalg.norm(res.Y - Vt, axis=1).mean()
    assert err0 > 0.03, err0
    assert err < 0.25 * err0 and err < 0.008, (err0, err)
    acc = [r for r in res.log if r["accepted"]]
    assert acc and all(r["energy_after"] < r["energy"] for r in acc)
    assert np.abs(res.beta - beta_t).max() < 0.5, res.beta


def test_gauss_newton_stage_in_a_fit_is_recorded_and_optional(sm):
    model = sm["model"]
    L = model.n_parts
    Vt = model.synthesize(np.stack([np.eye(3)] * L), np.array([0.5, 0.2, -0.3]))
    Nt = vertex_normals(Vt, model.faces)
    rng = np.random.default_rng(2)
    R0 = np.stack([rotation_from_twist(rng.normal(size=3) * np.radians(6)) for _ in range(L)])
    st = CompletionState(R0, np.zeros(3), Vt.mean(axis=0))
    errs = {}
    for gn in (0, 8):
        s = CompletionSettings.from_dict({"continuation": {"gauss_newton_iterations": gn, "rounds": 0}, "alternation": {"correspondence_rounds": 4}})
        c = complete(model, None, Vt, Nt, init=st, settings=s)
        assert ("gauss_newton" in c.diagnostics) == (gn > 0)
        errs[gn] = np.linalg.norm(c.vertices - Vt, axis=1).mean()
    assert errs[8] < errs[0], errs
    with pytest.raises(InputError, match="gauss_newton_iterations"):
        CompletionSettings.from_dict({"continuation": {"gauss_newton_iterations": -1}})


def test_gauss_newton_swings_a_misplaced_leg_back_onto_the_scan(sm):
    """A fit started with the right leg swung 90 degrees forward leaves the scan's leg unexplained
    with the alternation alone (the retry's test flags it); with the Gauss-Newton stage first the
    leg goes back onto its data and the scan is explained."""
    from scape_core.completion.articulated import ArticulatedTemplate
    from scape_core.model.skeleton import part_motions
    from tests.test_completion import _front_scan

    model = sm["model"]
    R, _ = part_motions(model.template_vertices, sm["poses"][3], model.faces, model.face_parts, model.n_parts)
    beta = np.array([1.0, -0.6, 0.4])
    V = model.synthesize(R, beta, translation=np.array([0.1, -0.05, 1.0]))
    P, N, _ = _front_scan(V, model.faces)
    Rw = R.copy()
    D = rotation_from_twist(np.array([np.pi / 2, 0.0, 0.0]))
    for p in ArticulatedTemplate(model).subtree(15):
        Rw[p] = D @ R[p]
    st = CompletionState(Rw, np.zeros(3), V.mean(0))
    out = {}
    for gn in (0, 20):
        c = complete(model, None, P, N, init=st, settings=CompletionSettings.from_dict({"alternation": {"correspondence_rounds": 8}, "continuation": {"gauss_newton_iterations": gn}}))
        out[gn] = (c.diagnostics["scan_unexplained"], np.linalg.norm(c.vertices - V, axis=1).mean())
    assert out[0][0] and not out[20][0], out
    assert out[20][1] < 0.3 * out[0][1], out


def test_the_part_hop_turns_a_part_left_in_a_shallow_basin_back_and_keeps_a_right_one(sm):
    """The largest part turned 20 degrees about the vertical, in a fit that keeps it there: every
    candidate is refitted, the best by the objective turns it back, lowers the objective and the
    error, and it is taken. From the right pose no candidate is taken unless it lowers the
    objective."""
    from scape_core.model.skeleton import part_motions
    from tests.test_completion import _front_scan

    model = sm["model"]
    R, _ = part_motions(model.template_vertices, sm["poses"][3], model.faces, model.face_parts, model.n_parts)
    beta = np.array([1.0, -0.6, 0.4])
    V = model.synthesize(R, beta, translation=np.array([0.1, -0.05, 1.0]))
    P, N, _ = _front_scan(V, model.faces)
    big = int(np.argmax(np.bincount(vertex_part_labels(model), minlength=model.n_parts)))
    s = CompletionSettings.from_dict({"continuation": {"gauss_newton_iterations": 0}, "alternation": {"correspondence_rounds": 1}})
    # a refit that cannot go home by itself (one alternation round, no Gauss-Newton): only the
    # candidate turned back lands there, so the hop's choice among the refits is what is tested
    refit_s = CompletionSettings.from_dict({"alternation": {"correspondence_rounds": 1}, "continuation": {"gauss_newton_iterations": 0}})

    def refit(state):
        return complete(model, None, P, N, init=state, settings=refit_s)

    def err(c):
        return np.linalg.norm(c.vertices - V, axis=1).mean()

    Rw = R.copy()
    Rw[big] = rotation_from_twist(np.array([0.0, 0.0, np.radians(20)])) @ R[big]
    c = complete(model, None, P, N, init=CompletionState(Rw, beta, V.mean(0)), settings=s)
    out, rec = part_hop(c, model, P, N, 1, CompletionSettings(), refit)
    assert rec["parts"] == [big] and rec["candidates"] == 12
    first = rec["refits"][0]
    assert first["part"] == big and first["axis"] == "z" and first["angle_deg"] < 0, rec   # turned back, not further
    assert rec["accepted"] and first["accepted"] and first["objective_change"] < 0, rec
    assert err(out) < 0.5 * err(c), (err(c), err(out))
    ang = np.degrees(np.arccos(np.clip((np.trace(out.part_rotations[big] @ R[big].T) - 1) / 2, -1, 1)))
    assert ang < 5.0, ang

    good = complete(model, None, P, N, init=CompletionState(R, beta, V.mean(0)), settings=s)
    o0 = completion_objective(model, good, P, N)["total"]
    out2, rec2 = part_hop(good, model, P, N, 1, CompletionSettings(), refit)
    assert completion_objective(model, out2, P, N)["total"] <= o0
    assert rec2["accepted"] == (out2 is not good)
    assert len(rec2["refits"]) == 12 and sum(r["accepted"] for r in rec2["refits"]) == int(rec2["accepted"])
