"""Completion from the testbed's own registrations (issue 42): the scenario checks, and the pieces
that carry the truth to the template. The stage itself is tested in test_shape_model.py, beside
the small models it shares."""

from __future__ import annotations

import numpy as np
import pytest

from scape_sim.config import ConfigError


def test_template_face_parts_and_the_marker_map_on_the_template():
    from scape_sim.evaluate.registration import template_face_parts
    from scape_sim.markers import marker_map_on_template

    face = np.array([0, 1, 1, 2])                        # template vertex -> GT face
    gt_parts = np.array([5, 6, 7])                       # GT face -> part
    F = np.array([[0, 1, 2], [1, 2, 3], [0, 3, 1]])
    assert template_face_parts(face, gt_parts, F).tolist() == [6, 6, 5]
    rng = np.random.default_rng(0)
    V = rng.normal(size=(500, 3))
    pos = {"a": V[10] + 1e-4, "b": V[20], "far": np.array([50.0, 0, 0])}
    assert marker_map_on_template(V, pos, click_noise=0.0) == {"a": 10, "b": 20}
    noisy = marker_map_on_template(V, pos, click_noise=0.3, seed=1)
    assert set(noisy) == {"a", "b"}


_BASE = ("[subjects]\nposes = 12\nbodies = 4\n[scan]\ndatasets = {scan}\n[register]\ndatasets = {reg}\n"
         "max_scans = {max_scans}\n[pose_model]\nmeshes = {pm}\nheldout = 4\n[completion]\nmeshes = {cm}\n")


@pytest.mark.parametrize(
    "fields, message",
    [
        (dict(pm="'ground_truth'", cm="'registered'"),
         r"completion.meshes: registered needs pose_model.meshes to include 'registered'"),
        (dict(pm="'registered'", cm="'ground_truth'"),
         r"completion.meshes: ground_truth needs pose_model.meshes to include 'ground_truth'"),
        (dict(reg="['pose']"), r"completion.meshes: registered needs scan.datasets and register.datasets to "
                               r"include \"body\""),
        (dict(max_scans=14), r"register.max_scans = 14 stops before them; set register.max_scans = 0 \(all\) or >= 16"),
        (dict(cm="['registered', 'registered']"), r"completion.meshes: names a source twice"),
        (dict(cm="'scans'"), r"completion.meshes"),
    ],
)
def test_completion_from_registrations_needs_its_pose_model_and_every_body_scan(tmp_path, fields, message):
    from scape_sim.scenario import load_scenario

    args = dict(scan="['pose', 'body']", reg="['pose', 'body']", max_scans=0, pm="['ground_truth', 'registered']",
                cm="['ground_truth', 'registered']") | fields
    path = tmp_path / "s.toml"
    path.write_text(_BASE.format(**args))
    with pytest.raises(ConfigError, match=message):
        load_scenario(path)


def test_animation_needs_the_gt_topology_model(tmp_path):
    from scape_sim.scenario import load_scenario

    text = _BASE.format(scan="['pose', 'body']", reg="['pose', 'body']", max_scans=0, pm="'registered'",
                        cm="'registered'")
    path = tmp_path / "s.toml"
    path.write_text(text)
    assert load_scenario(path).completion.sources == ("registered",)
    path.write_text(text + "[animation]\n")
    with pytest.raises(ConfigError, match=r"\[animation\] and \[sweep\] use the GT-topology model"):
        load_scenario(path)


def test_registered_figures_are_set_beside_their_oracle_figures():
    from scape_sim.oracle_compare import registered_vs_oracle

    stages = {
        "pose_model": {"metrics": {"heldout_scape_mean_mm": 2.0, "registered.heldout_scape_mean_mm": 5.5,
                                   "registered.oracle_heldout_scape_mean_mm": 1.5, "skeleton_agreement": 0.9,
                                   "registered.skeleton_agreement": 0.8, "registered.learn_seconds": 3.0,
                                   "learn_seconds": 9.0, "registered.template_pose_mean_mm": 1.2}},
        "completion": {"metrics": {"wbx.scape_mean_mm": 4.0, "registered.wbx.scape_mean_mm": 6.0,
                                   "registered.wbx.gain_vs_nricp_mm": 3.0, "wbx.gain_vs_nricp_mm": 2.0,
                                   "registered.kinect.scape_mean_mm": float("nan"), "kinect.scape_mean_mm": 9.0}},
        "register": {"metrics": {"corr_mean_mm": 10.0}},
    }
    rows = {(r["stage"], r["figure"]): r for r in registered_vs_oracle(stages)}
    assert set(rows) == {("pose_model", "heldout_scape_mean_mm"), ("pose_model", "skeleton_agreement"),
                         ("completion", "wbx.scape_mean_mm")}
    # the pose model's like-for-like oracle: the same held-out poses as the registered model
    assert rows[("pose_model", "heldout_scape_mean_mm")]["oracle"] == 1.5
    assert rows[("pose_model", "heldout_scape_mean_mm")]["difference"] == pytest.approx(4.0)
    assert rows[("completion", "wbx.scape_mean_mm")]["difference"] == pytest.approx(2.0)
    assert registered_vs_oracle({"register": {"metrics": {"corr_mean_mm": 1.0}}}) == []


def test_the_report_shows_the_side_by_side_table_only_when_there_is_one():
    from scape_sim.report import _side_by_side

    assert _side_by_side({}) == ""
    html = _side_by_side({"registered_vs_oracle": [{"stage": "completion", "figure": "wbx.scape_mean_mm",
                                                    "registered": 6.0, "oracle": 4.0, "difference": 2.0}]})
    assert "beside the oracle" in html and "wbx.scape_mean_mm" in html and "<table" in html
