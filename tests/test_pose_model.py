"""Skeleton recovery, the SCAPE pose deformation model, the model file and the CLI."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest
from typer.testing import CliRunner

from scape_core.errors import InputError
from scape_core.io.files import load_npz, save_npz
from scape_core.io.mesh import load_mesh, read_ply_vertex_attributes, save_ply
from scape_core.model.scape_model import ScapeModel, fit_pose, learn_pose_model
from scape_core.model.registered_meshes import load_registered_meshes
from scape_core.model.pose_model import MIN_POSES, fit_regression, predict_deformations
from scape_core.geometry.rotations import nearest_rotation, rotation_from_twist, twist
from scape_core.geometry.rigid import procrustes
from scape_core.geometry.mesh import face_adjacency
from scape_core.model.skeleton import part_motions

N_POSES = 12


# ---------------------------------------------------------------------------------------------
# Rotations
# ---------------------------------------------------------------------------------------------


def _seed_twist(M):
    """The seed's formula, literally (valid away from 0 and pi)."""
    th = np.arccos((np.trace(M) - 1) / 2)
    return th / (2 * np.sin(th)) * np.array([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])


def test_twist_matches_the_seed_formula_and_round_trips():
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(200, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = rng.uniform(0.05, 3.0, size=200)
    t = axes * angles[:, None]
    R = rotation_from_twist(t)
    assert np.allclose(np.linalg.det(R), 1.0) and np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-12)
    assert np.allclose(twist(R), t, atol=1e-10)
    assert np.allclose(twist(R[5]), _seed_twist(R[5]), atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-8, 1e-5, 1e-3, np.pi - 1e-2, np.pi - 1e-4, np.pi - 1e-7, np.pi])
def test_twist_is_robust_near_zero_and_pi(angle):
    rng = np.random.default_rng(1)
    for _ in range(5):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        t = axis * angle
        R = rotation_from_twist(t)
        back = twist(R)
        assert np.all(np.isfinite(back))
        assert np.allclose(rotation_from_twist(back), R, atol=1e-9)
        if angle < np.pi - 1e-3:
            assert np.allclose(back, t, atol=1e-9)
        else:  # at pi, t and -t are the same rotation
            assert np.isclose(np.linalg.norm(back), angle, atol=1e-6)
            assert min(np.abs(back - t).max(), np.abs(back + t).max()) < 1e-5


def test_procrustes_recovers_a_rigid_motion_and_nearest_rotation_is_proper():
    rng = np.random.default_rng(2)
    X = rng.normal(size=(50, 3))
    R = rotation_from_twist(np.array([0.4, 2.0, -1.0]))
    Y = X @ R.T + [1.0, 2.0, 3.0]
    Rh, th = procrustes(X, Y)
    assert np.allclose(Rh, R) and np.allclose(th, [1.0, 2.0, 3.0])
    A = rng.normal(size=(10, 3, 3))
    Q = nearest_rotation(A)
    assert np.allclose(np.linalg.det(Q), 1.0)


def test_nearest_rotation_newton_path_matches_the_svd_on_large_stacks():
    """Stacks of >= 64 go through the Newton polar iteration; reflections and singular
    matrices fall back to the SVD. Both must give the same proper rotation."""
    from scape_core.geometry.rotations import _svd_nearest_rotation

    rng = np.random.default_rng(3)
    A = rng.normal(size=(500, 3, 3))                   # about half have det < 0
    A[:200] = rotation_from_twist(rng.normal(size=(200, 3))) + 0.05 * rng.normal(size=(200, 3, 3))
    A[200:210] = 0.0                                   # singular
    A[210:220, 2] = A[210:220, 1]                      # rank 2
    A[220:230] *= 1e-9                                 # tiny scale
    Q = nearest_rotation(A)
    ref = _svd_nearest_rotation(A)
    assert np.all(np.isfinite(Q))
    assert np.allclose(np.linalg.det(Q), 1.0)
    assert np.allclose(np.einsum("nji,njk->nik", Q, Q), np.eye(3), atol=1e-10)
    regular = np.r_[0:200, 220:500]
    assert np.abs(Q[regular] - ref[regular]).max() < 1e-10


# ---------------------------------------------------------------------------------------------
# A small pose data set, learned once through the CLI
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    from scape_sim.cli import app
    from scape_sim.subjects import generate_datasets

    out = tmp_path_factory.mktemp("pose_model")
    generate_datasets(out, n_poses=N_POSES, n_bodies=0, seed=1)
    model_path = out / "pose_model.npz"
    res = CliRunner().invoke(app, ["learn-pose", str(out / "pose"), "--out", str(model_path)])
    assert res.exit_code == 0, res.output
    X, F, Ys, names = load_registered_meshes(out / "pose")
    return {"dir": out, "model_path": model_path, "model": ScapeModel.load(model_path), "X": X, "F": F, "Ys": Ys,
            "names": names, "output": res.output}


def test_skeleton_agrees_with_the_ground_truth_parts(learned):
    from scape_sim.evaluate.pose_model import skeleton_agreement
    from scape_sim.subjects import DatasetTruth

    m = learned["model"]
    truth = DatasetTruth.load(learned["dir"] / "truth" / "pose.npz")
    ag = skeleton_agreement(m.face_parts, truth.face_parts)
    assert m.n_parts == 16 and m.n_joints == 15
    assert ag.overall > 0.8, ag
    # big parts (head, hands, feet) are found almost exactly even from 12 poses
    for p in ("head", "hand_l", "hand_r", "foot_l", "foot_r"):
        assert ag.per_part[p] > 0.9, (p, ag.per_part[p])


def test_parts_are_contiguous_and_the_tree_is_a_tree(learned):
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    m = learned["model"]
    adj = face_adjacency(m.faces)
    for part in range(m.n_parts):
        sel = np.flatnonzero(m.face_parts == part)
        assert len(sel) > 0
        mask = (m.face_parts[adj[:, 0]] == part) & (m.face_parts[adj[:, 1]] == part)
        g = sp.coo_matrix((np.ones(mask.sum()), (adj[mask, 0], adj[mask, 1])), shape=(len(m.faces),) * 2)
        _, comp = connected_components(g, directed=False)
        assert len(np.unique(comp[sel])) == 1, f"part {part} is not contiguous"
    assert sorted(np.r_[m.root, m.joint_child].tolist()) == list(range(m.n_parts))  # every part once
    assert (m.part_parent[m.joint_child] == m.joint_parent).all()
    # joint centres lie near the body (within 10 cm of some template vertex)
    d = np.linalg.norm(m.joint_centres[:, None] - m.template_vertices[None], axis=2).min(axis=1)
    assert d.max() < 0.10


def test_synthesis_reproduces_the_training_poses_and_beats_rigid_parts(learned):
    m, Ys = learned["model"], learned["Ys"]
    scape_err, rigid_err = [], []
    for i in range(1, N_POSES):
        scape_err.append(fit_pose(m, Ys[i]).mean_error)
        rigid_err.append(fit_pose(m, Ys[i], pose_deformation=False).mean_error)
    assert np.mean(scape_err) < 0.003, scape_err          # m
    assert np.mean(scape_err) < 0.3 * np.mean(rigid_err)
    # the template pose itself: Q ~ I, R = I
    assert fit_pose(m, Ys[0]).mean_error < 0.001


def test_identity_q_and_one_rigid_rotation_reproduce_a_rigidly_posed_template(learned):
    m = learned["model"]
    G = rotation_from_twist(np.array([0.2, -0.5, 1.1]))
    target = m.template_vertices @ G.T + [0.3, -0.2, 0.05]
    V = m.synthesize(np.broadcast_to(G, (m.n_parts, 3, 3)), pose_deformation=False,
                     translation=target.mean(axis=0))
    assert np.abs(V - target).max() < 1e-9
    # and fit_pose recovers every part's rotation as G
    fit = fit_pose(m, target, pose_deformation=False)
    assert np.allclose(fit.part_rotations, G, atol=1e-9)
    assert fit.errors.max() < 1e-9


def test_synthesize_accepts_joint_twists(learned):
    m, Ys = learned["model"], learned["Ys"]
    R, _ = part_motions(m.template_vertices, Ys[3], m.faces, m.face_parts, m.n_parts)
    tw = m.skeleton.joint_twists(R)
    V1 = m.synthesize(R)
    V2 = m.synthesize(tw, root_rotation=R[m.root])
    assert np.abs(V1 - V2).max() < 1e-9


def _twists_and_joints(rng, N=20, m=30, J=4):
    """Random joint twists (N, J, 3) and triangle joints (m, 2) for regression tests."""
    tw = rng.normal(scale=0.5, size=(N, J, 3))
    tj = np.stack([rng.integers(0, J, m), rng.integers(0, J, m)], axis=1)
    tj[:, 1] = (tj[:, 0] + 1) % J
    return tw, tj


def test_regression_is_exact_for_linear_data():
    rng = np.random.default_rng(3)
    tw, tj = _twists_and_joints(rng)
    A_true = rng.normal(size=(len(tj), 9, 7))
    Q = predict_deformations(A_true, tw, tj)
    A = fit_regression(Q, tw, tj, ridge=0.0)
    assert np.allclose(A, A_true, atol=1e-8)
    with pytest.raises(InputError, match="at least"):
        fit_regression(Q[: MIN_POSES - 1], tw[: MIN_POSES - 1], tj)


def test_model_file_round_trip(learned, tmp_path):
    m = learned["model"]
    p = tmp_path / "m.npz"
    m.save(p)
    m2 = ScapeModel.load(p)
    R = np.broadcast_to(np.eye(3), (m.n_parts, 3, 3))
    assert np.array_equal(m2.synthesize(R), m.synthesize(R))
    assert m2.settings["n_instances"] == N_POSES
    p2 = tmp_path / "m2.npz"
    m2.save(p2)
    assert p.read_bytes() == p2.read_bytes()  # deterministic bytes


def test_corrupt_model_files_raise_input_error_naming_the_file(learned, tmp_path):
    good = learned["model_path"]
    trunc = tmp_path / "truncated.npz"
    trunc.write_bytes(good.read_bytes()[:5000])
    with pytest.raises(InputError, match="truncated.npz"):
        ScapeModel.load(trunc)
    d = load_npz(good)
    bad = dict(d)
    bad["regression"] = d["regression"][:, :, :5]
    save_npz(tmp_path / "shape.npz", **bad)
    with pytest.raises(InputError, match=r"shape.npz.*regression"):
        ScapeModel.load(tmp_path / "shape.npz")
    ver = dict(d)
    ver["version"] = np.array(99)
    save_npz(tmp_path / "ver.npz", **ver)
    with pytest.raises(InputError, match=r"ver.npz.*version 99"):
        ScapeModel.load(tmp_path / "ver.npz")
    miss = {k: v for k, v in d.items() if k != "faces"}
    save_npz(tmp_path / "miss.npz", **miss)
    with pytest.raises(InputError, match=r"miss.npz.*faces"):
        ScapeModel.load(tmp_path / "miss.npz")
    with zipfile.ZipFile(tmp_path / "notnpz.npz", "w") as z:
        z.writestr("x.txt", "hello")
    with pytest.raises(InputError, match="notnpz.npz"):
        ScapeModel.load(tmp_path / "notnpz.npz")


def test_bad_mesh_folders_raise_input_error_naming_the_file(learned, tmp_path):
    X, F = learned["X"], learned["F"]
    d = tmp_path / "meshes"
    d.mkdir()
    for i in range(3):
        save_ply(d / f"m{i}.ply", learned["Ys"][i], F)
    save_ply(d / "m3_fewer.ply", learned["Ys"][3][:-10], F[np.all(F < len(X) - 10, axis=1)])
    with pytest.raises(InputError, match="m3_fewer.ply.*vertices"):
        load_registered_meshes(d)
    (d / "m3_fewer.ply").unlink()
    perm = np.random.default_rng(0).permutation(len(X))     # the same surface, vertices in another order
    save_ply(d / "m4_faces.ply", learned["Ys"][4][perm], np.argsort(perm)[F])
    with pytest.raises(InputError, match="m4_faces.ply.*faces differ.*vertex order"):
        load_registered_meshes(d)
    (d / "m4_faces.ply").unlink()
    # too few poses for the regression
    X3, F3, Y3, _ = load_registered_meshes(d)
    with pytest.raises(InputError, match="at least 7"):
        learn_pose_model(X3, F3, Y3, where=str(d))
    # a degenerate template triangle
    Xd = X.copy()
    Xd[F[10, 1]] = Xd[F[10, 0]]
    save_ply(d / "a_template.ply", Xd, F)
    with pytest.raises(InputError, match="a_template.ply.*degenerate"):
        load_registered_meshes(d)
    with pytest.raises(InputError, match="no meshes"):
        load_registered_meshes(tmp_path)


def test_cli_fit_writes_reconstruction_and_error(learned, tmp_path):
    from scape_sim.cli import app

    out = tmp_path / "fit.ply"
    mesh = learned["dir"] / "pose" / "pose_004.ply"
    res = CliRunner().invoke(app, ["fit", "--model", str(learned["model_path"]), str(mesh), "--out", str(out)])
    assert res.exit_code == 0, res.output
    V, F = load_mesh(out)
    assert np.array_equal(F, learned["F"])
    err = read_ply_vertex_attributes(out)["error"]
    Y, _ = load_mesh(mesh)
    assert np.allclose(err, np.linalg.norm(V - Y, axis=1), atol=1e-6)
    assert err.mean() < 0.005
    # bad inputs: one line, exit 2, naming the file
    bad = tmp_path / "bad_model.npz"
    bad.write_bytes(b"not a zip")
    res = CliRunner().invoke(app, ["fit", "--model", str(bad), str(mesh), "--out", str(out)])
    assert res.exit_code == 2 and "bad_model.npz" in res.output
    other = tmp_path / "other.ply"
    save_ply(other, learned["X"][:100], None)
    res = CliRunner().invoke(app, ["fit", "--model", str(learned["model_path"]), str(other), "--out", str(out)])
    assert res.exit_code == 2 and "other.ply" in res.output


def test_cli_learn_pose_bad_folder(tmp_path):
    from scape_sim.cli import app

    res = CliRunner().invoke(app, ["learn-pose", str(tmp_path), "--out", str(tmp_path / "m.npz")])
    assert res.exit_code == 2 and "no meshes" in res.output


def test_lbs_weights_are_a_partition_of_unity(learned):
    from scape_sim.evaluate.pose_model import chain_translations, fit_lbs_weights, lbs_candidates, lbs_vertices

    m, Ys = learned["model"], learned["Ys"]
    X, F = m.template_vertices, m.faces
    R, t = part_motions(X, Ys, F, m.face_parts, m.n_parts)
    cand = lbs_candidates(m)
    W = fit_lbs_weights(X, Ys, R, t, cand)
    assert (W >= 0).all() and np.allclose(W.sum(axis=1), 1.0)
    assert (W[cand < 0] == 0).all()
    # the template pose (R = I, chain translations 0) is reproduced exactly by any partition of unity
    V = lbs_vertices(X, R[0] * 0 + np.eye(3), chain_translations(m, R[:1] * 0 + np.eye(3), np.zeros((1, 3)))[0], cand, W)
    assert np.abs(V - X).max() < 1e-12


def test_skeleton_agreement_is_invariant_to_part_ids():
    from scape_sim.evaluate.pose_model import skeleton_agreement

    rng = np.random.default_rng(4)
    gt = rng.integers(0, 16, 1000)
    perm = rng.permutation(16)
    assert skeleton_agreement(perm[gt], gt).overall == 1.0
    noisy = perm[gt].copy()
    noisy[:100] = (noisy[:100] + 1) % 16
    assert abs(skeleton_agreement(noisy, gt).overall - 0.9) < 0.02


@pytest.mark.slow
def test_heldout_evaluation_scape_beats_baselines(tmp_path_factory):
    # 30 poses: with only ~9 training poses the 7-coefficient regression overfits and LBS can win
    from scape_sim.evaluate.pose_model import evaluate_pose_model
    from scape_sim.subjects import generate_datasets

    out = tmp_path_factory.mktemp("pose_model_30")
    generate_datasets(out, n_poses=30, n_bodies=0, seed=2)
    rep = evaluate_pose_model(out, n_heldout=6, seed=0)
    assert rep["skeleton"]["agreement"] > 0.85
    e = rep["heldout_error"]
    assert e["scape"]["mean_mm"] < e["rigid"]["mean_mm"]
    assert e["scape"]["mean_mm"] < e["lbs"]["mean_mm"]


def test_learning_is_deterministic(learned, tmp_path):
    from scape_sim.cli import app

    out = tmp_path / "again.npz"
    res = CliRunner().invoke(app, ["learn-pose", str(learned["dir"] / "pose"), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert out.read_bytes() == learned["model_path"].read_bytes()


# ---------------------------------------------------------------------------------------------
# Learning from registrations, evaluated through the dense correspondence (issue 42)
# ---------------------------------------------------------------------------------------------


def _gt_as_registrations(d):
    """The GT meshes as 'registrations' of a template equal to GT pose_000: the carried truth is
    then the GT itself."""
    from pathlib import Path

    X, F, Ys, names = load_registered_meshes(d / "pose", d / "pose" / "pose_000.ply")
    return X, F, Ys, {Path(n).stem: Y for n, Y in zip(names, Ys)}


def _learn_is(monkeypatch, model):
    """Replace the learning (seconds) by the fixture's model; returns the list of training sets seen."""
    import scape_sim.evaluate.pose_model as pm

    seen = []
    monkeypatch.setattr(pm, "learn_pose_model", lambda X, F, Ys, *a, **k: seen.append(np.array(Ys)) or model)
    return seen


def test_registered_evaluation_of_gt_meshes_equals_the_gt_path(learned, monkeypatch):
    from scape_sim.evaluate.pose_model import evaluate_registered_pose_model, heldout_split, skeleton_agreement
    from scape_sim.subjects import DatasetTruth

    model = learned["model"]
    seen = _learn_is(monkeypatch, model)
    X, F, Ys, regs = _gt_as_registrations(learned["dir"])
    rep = evaluate_registered_pose_model(learned["dir"], X, F, regs, n_heldout=4, seed=0)
    train, held = heldout_split(len(Ys), 4, 0)                     # the GT path's split
    assert rep["train"] == [f"pose_{i:03d}" for i in train] and rep["heldout"] == [f"pose_{i:03d}" for i in held]
    assert np.array_equal(seen[0], Ys[train]) and rep["n_learned"] == len(train) and rep["n_left_out"] == 0
    for key, pd in (("scape", True), ("rigid", False)):
        want = np.mean([fit_pose(model, Ys[i], pose_deformation=pd).errors for i in held]) * 1e3
        assert rep["heldout_error"][key]["mean_mm"] == pytest.approx(want, rel=1e-6, abs=1e-6)
        assert rep["heldout_vs_registration"][key]["mean_mm"] == pytest.approx(want, rel=1e-6, abs=1e-6)
    assert rep["registration_error"]["max_mm"] < 1e-6
    assert rep["template_pose"]["vs_gt"]["mean_mm"] == pytest.approx(fit_pose(model, Ys[0]).errors.mean() * 1e3,
                                                                    rel=1e-6)
    gt_parts = DatasetTruth.load(learned["dir"] / "truth" / "pose.npz").face_parts
    assert rep["skeleton"]["agreement"] == pytest.approx(skeleton_agreement(model.face_parts, gt_parts).overall)


def test_pose_model_stage_leaves_out_unconverged_registrations(learned, monkeypatch, tmp_path):
    from scape_core.io.files import read_json, write_json
    from scape_sim.evaluate.pose_model import heldout_split
    from scape_sim.scenario import PoseModelConfig, RegisterConfig, ScanConfig, Scenario
    from scape_sim.stage import StageContext
    from scape_sim.stages import stage_pose_model

    seen = _learn_is(monkeypatch, learned["model"])
    X, F, Ys, regs = _gt_as_registrations(learned["dir"])
    train, held = heldout_split(len(Ys), 4, 0)
    bad = {f"pose_{train[3]:03d}", f"pose_{held[1]:03d}"}        # one training pose, one held-out pose
    reg = tmp_path / "register"
    save_ply(reg / "template.ply", X, F)
    for name, Y in regs.items():
        save_ply(reg / "pose" / f"{name}.ply", Y, F)
    write_json(reg / "registrations.json", {"scans": [{"scan": f"pose/{n}", "converged": n not in bad,
                                                       "message": "test"} for n in regs]})
    scn = Scenario(scan=ScanConfig(), register=RegisterConfig(), pose_model=PoseModelConfig(meshes="registered"))
    sdir = tmp_path / "pose_model"
    sdir.mkdir()
    m = stage_pose_model(StageContext(scn, tmp_path, sdir, {"subjects": learned["dir"], "register": reg}, seed=0))
    assert m["registered.n_learned"] == len(train) - 1 and m["registered.n_left_out"] == 2
    assert m["registered.n_unconverged"] == 2 and m["registered.n_heldout"] == 3
    assert len(seen[0]) == len(train) - 1
    rep = read_json(sdir / "evaluation_registered.json")
    assert set(rep["left_out"] + rep["heldout_left_out"]) == bad and not bad & set(rep["train"] + rep["heldout"])
    assert m["registered.heldout_registration_mean_mm"] < 1e-6
    # registered only: its model and report are the stage's main files too (the report reads them)
    for f in ("pose_model.npz", "evaluation.json", "heldout_example.npz", "pose_model_registered.npz"):
        assert (sdir / f).exists()


@pytest.mark.slow
def test_registered_learning_from_gt_meshes_equals_the_gt_path(learned):
    """The real learning (no stand-in): GT meshes as registrations give the GT path's figures."""
    from scape_sim.evaluate.pose_model import evaluate_pose_model, evaluate_registered_pose_model

    X, F, _, regs = _gt_as_registrations(learned["dir"])
    gt = evaluate_pose_model(learned["dir"], n_heldout=4, seed=0)
    rep = evaluate_registered_pose_model(learned["dir"], X, F, regs, n_heldout=4, seed=0)
    for key in ("scape", "rigid"):
        assert rep["heldout_error"][key]["mean_mm"] == pytest.approx(gt["heldout_error"][key]["mean_mm"], rel=1e-6)
    assert rep["skeleton"]["agreement"] == pytest.approx(gt["skeleton"]["agreement"])


@pytest.mark.slow
def test_registered_pose_model_scenario_end_to_end(tmp_path):
    """scenarios/registered_pose_model.toml (about 4-5 minutes on 2 cores; renders off)."""
    import dataclasses
    from pathlib import Path

    from scape_sim.runner import run_scenario
    from scape_sim.scenario import ReportConfig, load_scenario

    scn = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "registered_pose_model.toml")
    scn = dataclasses.replace(scn, report=ReportConfig(renders=0))
    m = run_scenario(scn, tmp_path / "run")["stages"]["pose_model"]["metrics"]
    assert m["registered.n_learned"] >= 7
    assert m["registered.n_learned"] + m["registered.n_heldout"] + m["registered.n_left_out"] == 12
    assert m["registered.n_left_out"] == m["registered.n_unconverged"]
    for k in ("heldout_scape_mean_mm", "heldout_rigid_mean_mm", "heldout_registration_mean_mm",
              "template_pose_mean_mm", "oracle_heldout_scape_mean_mm"):
        assert 0 < m[f"registered.{k}"] < 100, k
    assert m["registered.template_pose_mean_mm"] < 3.0                       # 1.6 mm at seed 0
    assert m["registered.heldout_scape_mean_mm"] < m["registered.heldout_rigid_mean_mm"]
    assert m["heldout_scape_mean_mm"] > 0                                    # the oracle, unchanged names


def test_scaled_regression_recovers_each_instance_scale():
    from scape_core.model.pose_model import fit_scaled_regression

    rng = np.random.default_rng(3)
    tw, tj = _twists_and_joints(rng)
    A_true = 0.1 * rng.normal(size=(len(tj), 9, 7))
    A_true[:, :, 6] += np.eye(3).ravel()
    s = 1 + 0.02 * rng.normal(size=len(tw))
    Q = s[:, None, None, None] * predict_deformations(A_true, tw, tj)
    g = np.exp(np.log(s).mean())
    A, scales = fit_scaled_regression(Q, tw, tj, ridge=0.0)
    assert np.abs(scales - s / g).max() < 1e-5
    assert np.abs(A - g * A_true).max() < 1e-5
    # the plain regression cannot separate them
    assert np.abs(fit_regression(Q, tw, tj, ridge=0.0) - g * A_true).max() > 1e-3
    with pytest.raises(InputError, match="per-instance scales do not converge"):
        fit_scaled_regression(np.zeros_like(Q), tw, tj)
    with pytest.raises(InputError, match="at least"):
        fit_scaled_regression(Q[: MIN_POSES - 1], tw[: MIN_POSES - 1], tj)
    still = tw.copy()
    still[:, tj[0, 0]] = 0.0                                  # a joint that never moves, no ridge
    for fit in (fit_regression, fit_scaled_regression):
        with pytest.raises(InputError, match=r"twists of joints \d+ and \d+ do not vary .*--ridge"):
            fit(Q, still, tj, ridge=0.0)


def test_learn_pose_says_how_the_mesh_sizes_vary(learned):
    m = learned["model"]
    sc = np.asarray(m.settings["instance_scale"]["scales"])
    assert len(sc) == N_POSES and abs(np.log(sc).mean()) < 1e-6          # geometric mean 1 (6 digits kept)
    assert f"mesh sizes beside the pose: standard deviation {100 * np.std(sc):.2f} %" in learned["output"]


def test_each_mesh_own_size_stays_out_of_the_pose_model(learned):
    """Meshes of one person that differ in size (as registrations do): the per-instance scale
    finds each one's size, and the model reconstructs the unscaled template pose better than the
    plain regression does."""
    from scape_core.model.scape_model import PoseLearningSettings

    X, F, Ys = learned["X"], learned["F"], learned["Ys"]
    rng = np.random.default_rng(5)
    f = np.r_[1.0, 1 + 0.02 * rng.normal(size=len(Ys) - 1)]
    Yf = np.stack([c + fi * (Y - c) for Y, fi in zip(Ys, f) for c in [Y.mean(axis=0)]])
    scaled = learn_pose_model(X, F, Yf)
    found = np.array(scaled.settings["instance_scale"]["scales"])
    rel = f / np.exp(np.log(f).mean())
    # within a quarter of the 2 % spread applied (the poses' own soft tissue changes size a little too)
    assert np.abs(found - rel).max() < 0.005, (found, rel)
    assert np.corrcoef(found, rel)[0, 1] > 0.95
    plain = learn_pose_model(X, F, Yf, PoseLearningSettings(instance_scale=False))
    assert plain.settings["instance_scale"]["sd_percent"] == 0.0
    assert fit_pose(scaled, Ys[0]).mean_error < fit_pose(plain, Ys[0]).mean_error
