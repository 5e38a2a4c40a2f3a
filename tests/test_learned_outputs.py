"""Learning and template inputs that cannot give a usable result end as one-line InputErrors
(exit 2 from the CLI), never a traceback and never a file of garbage: bad learning settings,
negative smoothness, non-finite learned arrays, meshes that do not move, degenerate template
scans, a non-manifold mesh as the template, and --out paths that cannot be written.

Everything runs on tiny synthetic meshes built here (a bendable tube "arm" of a few hundred
triangles, an icosphere), so the file takes seconds."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from scape_core.errors import InputError
from scape_core.io.mesh import save_ply
from scape_core.model.scape_model import PoseLearningSettings, ScapeModel, learn_pose_model
from scape_core.model.shape_model import ShapeLearningSettings, estimate_shape_deformations, learn_shape_model
from scape_sim.cli import app


# ---------------------------------------------------------------------------------------------
# Tiny articulated data: a tube bent at its joints
# ---------------------------------------------------------------------------------------------


def _rotz(deg: float) -> np.ndarray:
    t = np.radians(deg)
    return np.array([[np.cos(t), -np.sin(t), 0.0], [np.sin(t), np.cos(t), 0.0], [0.0, 0.0, 1.0]])


def arm(angles, seg=0.3, nu=12, rings=8, radius=0.04):
    """(V, F): a tube of len(angles) + 1 segments along x (m); joint k, at x = (k + 1) seg, bends
    by angles[k] deg about z, blended over +-radius so that the tube does not fold."""
    ns = len(angles) + 1
    nv = ns * rings + 1
    u = np.linspace(0, 2 * np.pi, nu, endpoint=False)
    x = np.linspace(0, ns * seg, nv)
    V = np.stack([np.repeat(x, nu), np.tile(radius * np.cos(u), nv), np.tile(radius * np.sin(u), nv)], 1)
    i, j = np.meshgrid(np.arange(nv - 1), np.arange(nu), indexing="ij")
    a = i * nu + j
    b = i * nu + (j + 1) % nu
    F = np.concatenate([np.stack([a, b, b + nu], -1).reshape(-1, 3), np.stack([a, b + nu, a + nu], -1).reshape(-1, 3)])
    X = V.copy()
    for k in reversed(range(len(angles))):      # distal joints first
        c0 = np.array([(k + 1) * seg, 0.0, 0.0])
        w = np.clip((X[:, 0] - c0[0] + radius) / (2 * radius), 0, 1)
        for s in np.unique(w):
            sel = w == s
            V[sel] = (V[sel] - c0) @ _rotz(angles[k] * s).T + c0
    return V, F.astype(np.int64)


N_MESHES = 8
BEND = np.linspace(0, 60, N_MESHES)             # the first joint bends 0-60 deg


@pytest.fixture(scope="module")
def arms():
    """Template and 8 poses of a 3-segment arm: joint 1 bends 0-60 deg, joint 2 only 0-2 deg."""
    X, F = arm([0, 0])
    Ys = np.stack([arm([a, b])[0] for a, b in zip(BEND, np.linspace(2, 0, N_MESHES))])
    return X, F, Ys


@pytest.fixture(scope="module")
def arm_files(arms, tmp_path_factory):
    """The arms as PLY files, and a 2-part pose model learned from them (saved)."""
    X, F, Ys = arms
    d = tmp_path_factory.mktemp("arms")
    (d / "meshes").mkdir()
    for i, Y in enumerate(Ys):
        save_ply(d / "meshes" / f"arm_{i:02d}.ply", Y, F)
    model = learn_pose_model(X, F, Ys, PoseLearningSettings(n_parts=2))
    model.save(d / "pose.npz")
    return {"dir": d, "meshes": d / "meshes", "model": d / "pose.npz", "pose_model": model}


def one_line_error(res, *needles: str) -> str:
    """Assert a CLI result is exit 2 with exactly one ``error:`` line (holding ``needles``) and no
    traceback; return that line."""
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output
    errs = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(errs) == 1, res.output
    for n in needles:
        assert n in errs[0], errs[0]
    return errs[0]


def invoke(*args: str):
    return CliRunner().invoke(app, [str(a) for a in args])


# ---------------------------------------------------------------------------------------------
# 1. Learning settings: finite and in range, refused where the settings are built
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("field,value", [
    ("ridge", math.nan), ("ridge", math.inf), ("ridge", -1e-4), ("smoothness", math.nan), ("smoothness", -1.0),
    ("n_parts", 1), ("n_parts", 2.5), ("n_parts", True), ("seed", -1), ("seed", 1.5), ("potts", -0.5),
    ("joint_ridge", 0.0), ("identity_weight", 0.0), ("prior_min_sd_deg", 0.0), ("em_iterations", -1),
    ("n_patches", 0), ("instance_scale", "yes"), ("instance_scale", 1),
])
def test_pose_learning_settings_refuse_bad_values(field, value):
    with pytest.raises(InputError, match=rf"PoseLearningSettings\.{field}"):
        PoseLearningSettings(**{field: value})
    PoseLearningSettings(ridge=0.0, smoothness=0.0, potts=0.0, em_iterations=0)   # the edges of the ranges


@pytest.mark.parametrize("field,value", [
    ("smoothness", -1.0), ("smoothness", math.nan), ("n_components", 0), ("n_components", 2.0),
    ("identity_weight", 0.0), ("identity_weight", math.inf),
])
def test_shape_learning_settings_refuse_bad_values(field, value):
    with pytest.raises(InputError, match=rf"ShapeLearningSettings\.{field}"):
        ShapeLearningSettings(**{field: value})


def test_the_solvers_refuse_bad_settings_passed_directly(arms, arm_files):
    from scape_core.model.pose_model import estimate_deformations, fit_regression

    X, F, Ys = arms
    parts = np.zeros(len(F), np.int64)
    R = np.broadcast_to(np.eye(3), (len(Ys), 1, 3, 3))
    with pytest.raises(InputError, match="smoothness"):
        estimate_deformations(X, F, Ys, parts, R, smoothness=-1.0)
    with pytest.raises(InputError, match="identity_weight"):
        estimate_deformations(X, F, Ys, parts, R, identity_weight=0.0)
    with pytest.raises(InputError, match="ridge"):
        fit_regression(np.zeros((N_MESHES, len(F), 3, 3)), np.zeros((N_MESHES, 1, 3)),
                       np.zeros((len(F), 2), np.int64), ridge=math.nan)
    with pytest.raises(InputError, match="smoothness"):
        estimate_shape_deformations(arm_files["pose_model"], Ys[:2], smoothness=-1.0)


def test_cli_learn_pose_refuses_a_nan_ridge_and_writes_nothing(arm_files, tmp_path):
    out = tmp_path / "m.npz"
    one_line_error(invoke("learn-pose", arm_files["meshes"], "--out", out, "--ridge", "nan"), "--ridge", "nan")
    one_line_error(invoke("learn-pose", arm_files["meshes"], "--out", out, "--smoothness", "-1"), "--smoothness")
    one_line_error(invoke("learn-pose", arm_files["meshes"], "--out", out, "--parts", "1"), "--parts")
    assert not out.exists()


# ---------------------------------------------------------------------------------------------
# 2. learn-shape --smoothness -1: refused up front (it used to fail inside CHOLMOD)
# ---------------------------------------------------------------------------------------------


def test_cli_learn_shape_refuses_negative_smoothness(arm_files, tmp_path):
    out = tmp_path / "shape.npz"
    one_line_error(invoke("learn-shape", arm_files["meshes"], "--model", arm_files["model"], "--out", out,
                          "--smoothness", "-1"), "--smoothness", ">= 0")
    one_line_error(invoke("learn-shape", arm_files["meshes"], "--model", arm_files["model"], "--out", out,
                          "--components", "0"), "--components")
    assert not out.exists()


# ---------------------------------------------------------------------------------------------
# 3. Learned arrays must be finite before anything is written
# ---------------------------------------------------------------------------------------------


def test_non_finite_learned_arrays_raise_and_are_never_saved(arms, arm_files, tmp_path, monkeypatch):
    import dataclasses

    import scape_core.model.scape_model as sm_mod
    import scape_core.model.shape_model as shape_mod

    X, F, Ys = arms
    real_fit = sm_mod.fit_scaled_regression
    monkeypatch.setattr(sm_mod, "fit_scaled_regression",
                        lambda *a, **k: (lambda A, scales: (A * np.nan, scales))(*real_fit(*a, **k)))
    with pytest.raises(InputError, match=r"regression coefficients have \d+ of \d+ values NaN.*ridge"):
        learn_pose_model(X, F, Ys, PoseLearningSettings(n_parts=2), where="arms")
    monkeypatch.undo()
    # a model with NaN coefficients is refused by save, and no file appears
    bad = dataclasses.replace(arm_files["pose_model"], regression=arm_files["pose_model"].regression * np.nan)
    out = tmp_path / "bad.npz"
    with pytest.raises(InputError, match=r"bad\.npz: not written.*regression has \d+ of \d+ values NaN"):
        bad.save(out)
    assert not out.exists()
    # the shape model: non-finite S is refused before the PCA
    monkeypatch.setattr(shape_mod, "estimate_shape_deformations",
                        lambda model, Ys, **k: (np.full((len(Ys), model.n_faces, 3, 3), np.inf),
                                                np.broadcast_to(np.eye(3), (len(Ys), model.n_parts, 3, 3))))
    with pytest.raises(InputError, match=r"shape deformations S have \d+ of \d+ values NaN or infinite"):
        learn_shape_model(arm_files["pose_model"], None, None, Ys[:3], 2)


def test_cli_learn_pose_writes_no_model_when_learning_goes_non_finite(arm_files, tmp_path, monkeypatch):
    import scape_core.model.scape_model as sm_mod

    real = sm_mod.estimate_deformations
    monkeypatch.setattr(sm_mod, "estimate_deformations", lambda *a, **k: real(*a, **k) * np.nan)
    out = tmp_path / "m.npz"
    one_line_error(invoke("learn-pose", arm_files["meshes"], "--out", out, "--parts", "2"),
                   "pose deformations Q", "NaN", "no model was written")
    assert not out.exists()


# ---------------------------------------------------------------------------------------------
# 4. The skeleton needs motion: meshes that do not move are refused; joints that barely move warn
# ---------------------------------------------------------------------------------------------


def test_meshes_that_do_not_move_are_refused(arms):
    from scape_core.geometry.rotations import rotation_from_twist

    X, F, _ = arms
    same = np.repeat(X[None], 9, axis=0)
    with pytest.raises(InputError, match=r"arms: the meshes do not move.*9 meshes, largest rotation .* deg.*"
                                         r"different poses"):
        learn_pose_model(X, F, same, PoseLearningSettings(n_parts=2), where="arms")
    # one pose turned rigidly is no articulation either
    rng = np.random.default_rng(0)
    R = rotation_from_twist(rng.normal(size=(9, 3)))
    moved = np.einsum("iab,vb->iva", R, X) + rng.normal(size=(9, 1, 3))
    with pytest.raises(InputError, match="do not move"):
        learn_pose_model(X, F, moved, PoseLearningSettings(n_parts=2), where="arms")


def test_cli_learn_pose_on_identical_meshes_is_one_line(arms, tmp_path):
    X, F, _ = arms
    d = tmp_path / "same"
    d.mkdir()
    for i in range(9):
        save_ply(d / f"m{i}.ply", X, F)
    out = tmp_path / "m.npz"
    one_line_error(invoke("learn-pose", d, "--out", out, "--parts", "2"), "do not move", "9 meshes",
                   "different poses")
    assert not out.exists()


def test_an_arm_that_bends_learns_and_a_joint_that_barely_moves_warns(arms, caplog):
    from scape_core.model.skeleton import MIN_JOINT_MOTION_DEG, _motion_warnings, region_rotations_deg

    X, F, Ys = arms
    # the motion measure: each segment's turn, the overall rigid motion removed
    rot = region_rotations_deg(X, Ys, F, np.zeros(len(F), np.int64))
    assert rot.max() < 1e-4                                   # one region = the whole mesh: nothing left
    with caplog.at_level(logging.WARNING):
        m = learn_pose_model(X, F, Ys, PoseLearningSettings(n_parts=3), where="arms")
    sk = m.settings["skeleton"]
    assert m.n_parts == 3 and 40 < sk["largest_patch_rotation_deg"] < 70
    jmax = sorted(sk["joint_max_rotation_deg"])
    assert jmax[0] < MIN_JOINT_MOTION_DEG < jmax[1]
    assert len(sk["warnings"]) == 1 and "1 of 2 joints never rotate by 5 deg" in sk["warnings"][0]
    assert any("joints never rotate" in r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
    # both joints bending: no warning
    Ys2 = np.stack([arm([a, b])[0] for a, b in zip(BEND, np.linspace(45, 0, N_MESHES))])
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        m2 = learn_pose_model(X, F, Ys2, PoseLearningSettings(n_parts=3), where="arms")
    assert m2.settings["skeleton"]["warnings"] == []
    assert not [r for r in caplog.records if "never rotate" in r.getMessage()]
    # tiny parts are reported with their sizes
    w = _motion_warnings("set", 9, 26692, np.array([6, 7, 5000, 21679]), np.array([30.0, 40.0, 50.0]),
                         np.array([0, 0, 0]), np.array([1, 2, 3]))
    assert len(w) == 1 and "2 of 4 parts have fewer than 27 triangles (sizes 6, 7 of 26692)" in w[0]


# ---------------------------------------------------------------------------------------------
# 5. Template: degenerate scans and solver failures are one-line errors; a non-manifold mesh says
#    what makes a template of it
# ---------------------------------------------------------------------------------------------


def _degenerate_scans():
    rng = np.random.default_rng(0)
    t = rng.uniform(0, 1, 5000)
    return {
        "identical": (np.tile([[0.1, 0.2, 0.9]], (5000, 1)), "lie within 0 m"),
        "collinear": (np.outer(t, [0.2, 0.3, 1.7]), "on a line"),
        "coplanar": (np.column_stack([t, rng.uniform(0, 1, 5000), np.full(5000, 0.5)]), "on a plane"),
        "too few": (rng.normal(size=(40, 3)), "only 40 points"),
        "few distinct": (np.repeat(rng.normal(size=(50, 3)), 100, axis=0), "only 50 distinct points"),
    }


@pytest.mark.parametrize("case", list(_degenerate_scans()))
def test_template_refuses_degenerate_point_sets(case):
    from scape_core.registration.template import build_template

    P, msg = _degenerate_scans()[case]
    with pytest.raises(InputError, match=f"scan.ply: .*{msg}"):
        build_template(P, None, n_vertices=500, depth=6, where="scan.ply")


def test_cli_template_from_identical_points_names_the_scan(tmp_path):
    scan = tmp_path / "points.ply"
    save_ply(scan, np.tile([[0.1, 0.2, 0.9]], (5000, 1)), None)
    out = tmp_path / "T.ply"
    one_line_error(invoke("template", scan, "--out", out), "points.ply", "5000 points")
    assert not out.exists()
    one_line_error(invoke("template", scan, "--out", out, "--depth", "30"), "--depth")


def test_a_solver_failure_while_building_the_template_is_an_input_error(monkeypatch):
    from scipy.spatial import QhullError

    import scape_core.registration.template as tmod

    def boom(*a, **k):
        raise QhullError("QH6019 qhull input error: input is cospherical\nWhile executing: qhull d Qbb Qt")

    monkeypatch.setattr(tmod, "_build_template", boom)
    rng = np.random.default_rng(1)
    P = rng.normal(size=(3000, 3))
    P /= np.linalg.norm(P, axis=1, keepdims=True)
    with pytest.raises(InputError, match=r"s\.ply: building the template failed \(QH6019 .*cospherical\);"):
        tmod.build_template(P, None, n_vertices=200, depth=5, where="s.ply")


def test_a_non_manifold_mesh_as_the_template_says_scape_template_rebuilds_it(tmp_path):
    import trimesh

    from scape_core.registration.template import template_from_mesh

    s = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    V, F = np.asarray(s.vertices), np.asarray(s.faces, np.int64)
    a, b = F[0, 0], F[0, 1]                      # one non-manifold edge: a fin on edge (a, b)
    V2 = np.vstack([V, (V[a] + V[b]) / 2 * 1.1])
    F2 = np.vstack([F, [[a, b, len(V)]]])
    with pytest.raises(InputError, match=r"fin\.ply: not manifold .*`scape template fin\.ply --out T\.ply`"):
        template_from_mesh(V2, F2, where="fin.ply")
    mesh = tmp_path / "fin.ply"
    save_ply(mesh, V2, F2)
    one_line_error(invoke("template", mesh, "--oracle", mesh, "--out", tmp_path / "T.ply"),
                   "not manifold", "scape template", "without --oracle")


# ---------------------------------------------------------------------------------------------
# 6. --out: a folder where a file is expected, or a path under a file, is refused before any work
# ---------------------------------------------------------------------------------------------


def test_out_paths_that_cannot_be_written_are_refused(arm_files, tmp_path):
    folder = tmp_path / "a_folder.npz"
    folder.mkdir()
    afile = tmp_path / "a_file"
    afile.write_text("x")
    # learn-pose: before the meshes are even read (a folder that does not exist is not reached)
    one_line_error(invoke("learn-pose", tmp_path / "missing", "--out", folder), "--out", "is a folder")
    one_line_error(invoke("learn-pose", tmp_path / "missing", "--out", afile / "m.npz"), "--out", "a_file")
    # template: the PLY and its .json report
    scan = tmp_path / "missing.ply"
    one_line_error(invoke("template", scan, "--out", afile / "T.ply"), "--out", "a_file")
    (tmp_path / "T.ply").mkdir()
    one_line_error(invoke("template", scan, "--out", tmp_path / "T.ply"), "is a folder")
    (tmp_path / "U.json").mkdir()
    one_line_error(invoke("template", scan, "--out", tmp_path / "U.ply"), "U.json", "is a folder")
    # learn-shape: the model file is checked when it is saved
    one_line_error(invoke("learn-shape", arm_files["meshes"], "--model", arm_files["model"], "--out", folder,
                          "--components", "2"), "is a folder")
    # the library: ScapeModel.save
    with pytest.raises(InputError, match="is a folder"):
        arm_files["pose_model"].save(folder)
    with pytest.raises(InputError, match="a_file"):
        arm_files["pose_model"].save(afile / "m.npz")
    assert ScapeModel.load(arm_files["model"]).n_parts == 2      # what was written still loads
