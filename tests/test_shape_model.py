"""The SCAPE body-shape model: S estimation, PCA, the model file, ``scape learn-shape``."""

from __future__ import annotations

import functools
import tempfile
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from scape_core.errors import InputError
from scape_core.io.files import read_json, write_json
from scape_core.io.mesh import load_mesh, save_ply
from scape_core.model.scape_model import ScapeModel, learn_pose_model
from scape_core.model.registered_meshes import load_registered_meshes
from scape_core.model.shape_model import estimate_shape_deformations, learn_shape_model, project_shape
from scape_core.model.skeleton import part_motions

N_POSES, N_BODIES = 8, 5


@functools.lru_cache(maxsize=1)
def small_models():
    """A small pose data set (8 poses) and body data set (5 people), a pose model and a shape
    model learned from 4 of the people (the 5th held out). Built once per test session."""
    from scape_sim.subjects import generate_datasets

    out = Path(tempfile.mkdtemp(prefix="scape_shape_test_"))
    # the uniform population: these tests' shapes (beta in the PCA's units) and figures were set on it
    generate_datasets(out, n_poses=N_POSES, n_bodies=N_BODIES, seed=5, population="uniform")
    X, F, Ys, _ = load_registered_meshes(out / "pose")
    pose_steps, shape_steps = [], []
    pose_model = learn_pose_model(X, F, Ys, progress=lambda *a: pose_steps.append(a))
    _, _, B, _ = load_registered_meshes(out / "body", template=out / "pose" / "pose_000.ply")
    bodies = B[1:]
    model, stats = learn_shape_model(pose_model, X, F, bodies[:4], n_components=3,
                                     progress=lambda *a: shape_steps.append(a))
    return {"dir": out, "pose_model": pose_model, "model": model, "stats": stats, "bodies": bodies,
            "poses": Ys, "X": X, "F": F, "progress": {"pose": pose_steps, "shape": shape_steps}}


@pytest.fixture(scope="module")
def sm():
    return small_models()


def test_shape_model_reproduces_a_training_body_from_its_own_coefficients(sm):
    model, stats, bodies = sm["model"], sm["stats"], sm["bodies"]
    for i in range(4):
        R, _ = part_motions(model.template_vertices, bodies[i], model.faces, model.face_parts, model.n_parts)
        V = model.synthesize(R, stats.coefficients[i], translation=bodies[i].mean(0))
        err = np.linalg.norm(V - bodies[i], axis=1)
        V0 = model.synthesize(R, np.zeros(3), translation=bodies[i].mean(0))
        err0 = np.linalg.norm(V0 - bodies[i], axis=1)
        # 3 components span the 4 centred people exactly: only the S estimation's residual remains
        assert err.mean() < 2e-3, err.mean()
        assert err.mean() < 0.3 * err0.mean()
    assert np.all(stats.pca_error_mm < 2.0) and np.all(stats.fit_error_mm < 1.0)


def test_learning_reports_progress_step_by_step(sm):
    """learn_pose_model: done 0..3 (skeleton, Q, regression); learn_shape_model: 0..N + 2 (each
    person's S, the PCA, the diagnostics); the last call says "done"."""
    for kind, total in (("pose", 3), ("shape", 4 + 2)):
        steps = sm["progress"][kind]
        assert [(d, t) for d, t, _ in steps] == [(i, total) for i in range(total + 1)], (kind, steps)
        assert steps[-1][2] == "done"


def test_variance_explained_is_reported_and_ordered(sm):
    st = sm["stats"]
    assert st.n_components == 3 and len(st.variance_explained) == 3
    assert np.all(np.diff(st.variance_explained) <= 1e-12)
    assert np.isclose(st.cumulative_explained[-1], 1.0, atol=1e-6)   # N - 1 components: all of it
    s = sm["model"].settings["shape"]
    assert s["n_components"] == 3 and len(s["variance_explained"]) == 3


def test_fewer_components_explain_less_and_the_basis_has_unit_variance_coefficients(sm):
    model, stats = learn_shape_model(sm["pose_model"], None, None, sm["bodies"][:4], n_components=1)
    assert model.shape_basis.shape[0] == 1 and 0 < stats.cumulative_explained[-1] < 1
    beta = sm["stats"].coefficients
    assert np.allclose(beta.mean(axis=0), 0.0, atol=1e-9)
    assert np.allclose(beta.std(axis=0, ddof=1), 1.0, atol=1e-6)


def test_held_out_body_is_closer_with_its_projected_shape_than_with_the_mean(sm):
    model, body = sm["model"], sm["bodies"][4]
    S, R = estimate_shape_deformations(model, body[None])
    beta = project_shape(model, S[0])
    e = np.linalg.norm(model.synthesize(R[0], beta, translation=body.mean(0)) - body, axis=1).mean()
    e0 = np.linalg.norm(model.synthesize(R[0], np.zeros(3), translation=body.mean(0)) - body, axis=1).mean()
    assert e < e0


def test_model_file_round_trip_keeps_the_shape_model(sm, tmp_path):
    model = sm["model"]
    p = tmp_path / "m.npz"
    model.save(p)
    back = ScapeModel.load(p)
    assert back.has_shape_model and np.array_equal(back.shape_basis, model.shape_basis)
    R = np.tile(np.eye(3), (model.n_parts, 1, 1))
    b = np.array([0.5, -1.0, 0.2])
    assert np.allclose(back.synthesize(R, b), model.synthesize(R, b))
    assert back.settings["shape"]["n_components"] == 3


def test_the_learned_extras_are_typed_fields_that_survive_the_file(sm, tmp_path):
    """The pose prior, pose candidates and marker map are model fields saved in the NPZ; a
    version-1 file, which kept them inside its settings JSON, is read into the same fields."""
    import dataclasses
    import json

    from scape_core.io.files import load_npz, save_npz

    m = sm["model"]
    assert m.pose_prior is not None and m.pose_candidates is None and m.marker_map == {}
    pc = np.zeros((2, m.n_joints, 3))
    pc[1, 0] = [0.1, 0.2, 0.3]
    m = dataclasses.replace(m, pose_candidates=pc, marker_map={"LTOE": 3, "Small of the Back": 7})
    p = tmp_path / "m.npz"
    m.save(p)
    back = ScapeModel.load(p)
    assert np.array_equal(back.pose_candidates, pc) and back.marker_map == m.marker_map
    assert np.array_equal(back.pose_prior.mean, m.pose_prior.mean)          # the prior that was written
    assert np.array_equal(back.pose_prior.precision, m.pose_prior.precision)
    # the same content in the version-1 layout
    d = load_npz(p)
    settings = json.loads(str(d.pop("settings")))
    settings.update(pose_prior=json.loads(str(d.pop("pose_prior"))), marker_map=json.loads(str(d.pop("marker_map"))),
                    pose_candidates=d.pop("pose_candidates").tolist())
    d.update(version=np.array(1), settings=np.array(json.dumps(settings)))
    v1 = tmp_path / "v1.npz"
    save_npz(v1, **d)
    old = ScapeModel.load(v1)
    assert old.marker_map == m.marker_map and np.array_equal(old.pose_candidates, pc)
    assert np.array_equal(old.pose_prior.mean, m.pose_prior.mean)
    assert not {"pose_prior", "marker_map", "pose_candidates"} & set(old.settings)
    bad = tmp_path / "bad.npz"
    save_npz(bad, **{**load_npz(p), "pose_candidates": np.zeros((2, 3))})
    with pytest.raises(InputError, match="pose_candidates"):
        ScapeModel.load(bad)


def test_bad_body_sets_raise_input_error(sm):
    pm = sm["pose_model"]
    with pytest.raises(InputError, match="at least 2"):
        learn_shape_model(pm, None, None, sm["bodies"][:1], 3)
    with pytest.raises(InputError, match="faces differ"):
        learn_shape_model(pm, None, sm["F"][::-1], sm["bodies"][:3], 3)
    bad = sm["bodies"][:3].copy()
    bad[1, 7] = np.nan
    with pytest.raises(InputError, match="NaN"):
        learn_shape_model(pm, None, None, bad, 3)


def test_cli_learn_shape_adds_the_shape_model_to_the_model_file(sm, tmp_path):
    from scape_sim.cli import app

    pm_path = tmp_path / "pose.npz"
    sm["pose_model"].save(pm_path)
    out = tmp_path / "model.npz"
    res = CliRunner().invoke(app, ["learn-shape", str(sm["dir"] / "body"), "--model", str(pm_path), "--out", str(out),
                                   "--components", "3"])
    assert res.exit_code == 0, res.output
    m = ScapeModel.load(out)
    assert m.has_shape_model and m.shape_basis.shape[0] == 3
    assert "variance" in res.output
    assert m.pose_prior.to_dict() == sm["pose_model"].pose_prior.to_dict()          # kept from the pose model
    # a pose model saved before the prior existed: --pose-dir learns it, else a note says it is missing
    import dataclasses
    old = dataclasses.replace(sm["pose_model"], pose_prior=None)
    old.save(pm_path)
    res = CliRunner().invoke(app, ["learn-shape", str(sm["dir"] / "body"), "--model", str(pm_path), "--out", str(out),
                                   "--components", "3"])
    assert res.exit_code == 0 and "no pose prior" in res.output and ScapeModel.load(out).pose_prior is None
    res = CliRunner().invoke(app, ["learn-shape", str(sm["dir"] / "body"), "--model", str(pm_path), "--out", str(out),
                                   "--components", "3", "--pose-dir", str(sm["dir"] / "pose")])
    assert res.exit_code == 0 and "learned the pose prior" in res.output, res.output
    pp = ScapeModel.load(out).pose_prior
    assert np.allclose(pp.precision, sm["pose_model"].pose_prior.precision)
    # a folder with meshes of another topology: one-line error, exit 2
    res = CliRunner().invoke(app, ["learn-shape", str(tmp_path), "--model", str(pm_path), "--out", str(out)])
    assert res.exit_code == 2 and "error:" in res.output


# ---------------------------------------------------------------------------------------------
# The completion stage's shape space from registrations of the body data set (issue 42)
# ---------------------------------------------------------------------------------------------


def _registered_run(tmp_path, sm, unconverged=()):
    """A run folder whose register stage holds the GT meshes as 'registrations' of a template equal
    to GT pose_000 (so the carried truth is the GT itself), and whose pose model stage holds the
    fixture's pose model under both names."""
    d = sm["dir"]
    reg, pm = tmp_path / "register", tmp_path / "pose_model"
    X, F = load_mesh(d / "pose" / "pose_000.ply")
    save_ply(reg / "template.ply", X, F)
    rows = []
    for f in sorted((d / "body").glob("*.ply")):
        save_ply(reg / "body" / f.name, load_mesh(f)[0], F)
        rows.append({"scan": f"body/{f.stem}", "kind": "body", "converged": f.stem not in unconverged,
                     "message": "test"})
    write_json(reg / "registrations.json", {"scans": rows})
    pm.mkdir(parents=True)
    for name in ("pose_model.npz", "pose_model_registered.npz"):
        sm["pose_model"].save(pm / name)
    return {"subjects": d, "register": reg, "pose_model": pm}


def _run_stage(tmp_path, inputs, meshes):
    from scape_sim.completion_stage import stage_completion
    from scape_sim.scenario import (CompletionConfig, PoseModelConfig, RegisterConfig, ReportConfig, ScanConfig,
                                    Scenario)
    from scape_sim.stage import StageContext

    scn = Scenario(scan=ScanConfig(datasets=("pose", "body")),
                   register=RegisterConfig(datasets=("pose", "body"), click_noise=0.0),
                   pose_model=PoseModelConfig(meshes=("ground_truth", "registered")),
                   completion=CompletionConfig(meshes=meshes, components=3, cases=1, inputs=("markers",),
                                               baselines=False),
                   report=ReportConfig(renders=0))
    sdir = tmp_path / "completion"
    sdir.mkdir()
    return stage_completion(StageContext(scn, tmp_path, sdir, inputs, seed=0)), sdir


def test_registrations_equal_to_the_truth_give_the_oracle_figures(tmp_path):
    """GT meshes as registrations, markers mapped with no click noise: the registered source learns
    the same shape space and completes the same case to the same error as the GT source."""
    sm = small_models()
    m, sdir = _run_stage(tmp_path, _registered_run(tmp_path, sm), ("ground_truth", "registered"))
    assert m["meshes"] == ["ground_truth", "registered"]
    assert m["registered.n_bodies_learned"] == m["registered.shape_components"] + 3   # 6 bodies, 3 components
    assert m["registered.n_bodies_left_out"] == 0 and m["registered.n_markers_mapped"] == 52
    assert m["registered.markers.scape_mean_mm"] == pytest.approx(m["markers.scape_mean_mm"], abs=0.01)
    assert m["registered.shape_variance_explained"] == pytest.approx(m["shape_variance_explained"], abs=1e-4)
    for f in ("model.npz", "model_registered.npz", "completions.json", "completions_registered.json",
              "shape_stats_registered.json"):
        assert (sdir / f).exists(), f
    assert read_json(sdir / "completions_registered.json")["meshes"] == "registered"


def test_unconverged_body_registrations_are_left_out_and_registered_alone_writes_the_main_files(tmp_path, caplog):
    from scape_sim.completion_stage import converged_registrations, learn_shape, registered_source
    from scape_sim.scenario import CompletionConfig, RegisterConfig, Scenario
    from scape_sim.stage import StageContext

    sm = small_models()
    bodies = sorted(p.stem for p in (sm["dir"] / "body").glob("*.ply"))
    inputs = _registered_run(tmp_path, sm, unconverged={bodies[1]})
    regs, left_out = converged_registrations(inputs["register"], "body", "test")
    assert left_out == [bodies[1]] and list(regs) == [b for b in bodies if b != bodies[1]]
    assert f"test: {bodies[1]} left out: its registration did not converge" in caplog.text
    assert converged_registrations(inputs["register"], "pose", "test") == ({}, [])
    scn = Scenario(register=RegisterConfig(click_noise=0.0), completion=CompletionConfig(components=3))
    sdir = tmp_path / "completion"
    sdir.mkdir()
    ctx = StageContext(scn, tmp_path, sdir, inputs, seed=0)
    src = registered_source(ctx)
    assert len(src.Ys) == len(bodies) and src.notes["n_bodies_left_out"] == 1
    _, figs = learn_shape(ctx, src, main=True)           # registered alone: also the main names
    assert figs["registered.n_bodies_learned"] == len(bodies) and figs["registered.shape_components"] == 3
    for f in ("model.npz", "model_registered.npz", "shape_stats.json", "shape_stats_registered.json"):
        assert (sdir / f).exists(), f


def test_animation_stage_animates_with_the_model_from_registrations_too(tmp_path):
    """With model_registered.npz beside model.npz the same capture is animated by both; a
    'registered' model in the GT topology (template = GT pose_000) scores as the GT one."""
    from scape_core.completion.marker_map import with_marker_map
    from scape_sim.mocap import MARKER_NAMES, marker_vertices
    from scape_sim.scenario import AnimationConfig, Scenario
    from scape_sim.stage import StageContext
    from scape_sim.stages import stage_animation

    sm = small_models()
    inputs = _registered_run(tmp_path, sm)
    comp = tmp_path / "completion_in"
    comp.mkdir()
    model = with_marker_map(sm["model"], {n: int(i) for n, i in zip(MARKER_NAMES, marker_vertices())})
    for name in ("model.npz", "model_registered.npz"):
        model.save(comp / name)
    scn = Scenario(animation=AnimationConfig(motions=("walk",), fps=2.0, shape_frames=1))
    sdir = tmp_path / "animation"
    sdir.mkdir()
    m = stage_animation(StageContext(scn, tmp_path, sdir, {**inputs, "completion": comp}, seed=0))
    assert m["registered.walk.frames"] == m["walk.frames"] > 0
    assert m["registered.walk.scape_mean_mm"] == pytest.approx(m["walk.scape_mean_mm"], abs=0.05)
    assert m["registered.walk.lbs_mean_mm"] == pytest.approx(m["walk.lbs_mean_mm"], abs=0.05)
    for f in ("animation.npz", "registered_animation.npz", "metrics.json", "registered_metrics.json",
              "registered_errors.png"):
        assert (sdir / "walk" / f).exists(), f
