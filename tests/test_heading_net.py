"""The learned heading estimate: view images, angle conventions, the weights file, training, the search's starts."""

from __future__ import annotations

import numpy as np
import pytest

from scape_core.completion import heading_net as hn
from scape_core.completion.view_image import SIZE, relative_heading, toward_sensor, view_image
from scape_core.errors import InputError


def _slab(n=4000, seed=0):
    """Points on the front face (toward -y) of an asymmetric box person: wider at the top-left."""
    rng = np.random.default_rng(seed)
    P = np.c_[rng.uniform(-0.25, 0.25, n), np.full(n, -0.1), rng.uniform(0.0, 1.7, n)]
    arm = np.c_[rng.uniform(-0.7, -0.25, n // 4), np.full(n // 4, -0.1), rng.uniform(1.3, 1.4, n // 4)]
    P = np.r_[P, arm]
    N = np.tile([0.0, -1.0, 0.0], (len(P), 1))
    return P, N


def test_view_image_is_metric_masked_and_mirrors_with_the_scene():
    P, N = _slab()
    sensor = np.array([P[:, 0].mean(), -2.5, 1.0])                 # straight in front of the centroid
    vi = view_image(P, N, sensor)
    assert vi.image.shape == (2, SIZE, SIZE) and vi.image.dtype == np.float32
    assert set(np.unique(vi.image[1])) == {0.0, 1.0}
    assert np.allclose(vi.toward, [0, -1, 0]) and np.isclose(vi.toward_yaw, -np.pi / 2)
    # the sensor on -y looks along +y; its right is +x: the arm (at -x) shows on the image's left
    occupied_cols = np.flatnonzero(vi.image[1].any(0))
    assert SIZE / 2 - occupied_cols.min() > occupied_cols.max() - SIZE / 2
    # mirrored scene (x -> -x) gives the mirrored image
    Pm = P * [-1, 1, 1]
    assert np.array_equal(view_image(Pm, N, sensor * [-1, 1, 1]).image[1], vi.image[1][:, ::-1])
    # without a sensor the mean normal gives the same direction
    assert np.allclose(toward_sensor(P, N, None), vi.toward)


def test_view_image_refuses_an_all_around_scan():
    rng = np.random.default_rng(1)
    N = rng.normal(size=(500, 3))
    N -= N.mean(0)
    with pytest.raises(InputError, match="horizontal viewing direction"):
        view_image(rng.normal(size=(500, 3)), N)
    with pytest.raises(InputError, match="at least 10 points"):
        view_image(np.zeros((3, 3)), np.zeros((3, 3)))


def test_relative_heading_and_template_yaw_conventions():
    toward = np.array([0.0, -1.0, 0.0])
    a = np.radians(30.0)
    facing = np.array([np.sin(a), -np.cos(a), 0.0])       # toward turned +30 degrees about z
    assert np.isclose(np.degrees(relative_heading(facing, toward)), 30.0)
    assert np.isclose(abs(np.degrees(relative_heading(-toward, toward))), 180.0)
    # the template (facing -y) turned by template_yaw faces relative_deg from the sensor direction
    p = np.zeros(hn.BINS)
    p[4] = 1.0
    est = hn.HeadingEstimate(p, float(np.arctan2(toward[1], toward[0])))
    yaw = est.template_yaw(90.0)
    Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    assert np.isclose(np.degrees(relative_heading(Rz @ hn.TEMPLATE_FORWARD, toward)), 90.0)
    assert np.isclose(est.relative_deg(), 90.0)


def test_start_yaws_take_the_likely_modes_only():
    p = np.full(hn.BINS, 0.001)
    p[0], p[8] = 0.6, 0.35                                 # facing the sensor, or turned away
    p /= p.sum()
    est = hn.HeadingEstimate(p, -np.pi / 2)
    yaws = hn.start_yaws(est)
    assert len(yaws) == 2
    assert np.isclose(yaws[0], est.template_yaw(0.0), atol=0.01) and np.isclose(yaws[1], est.template_yaw(180.0), atol=0.01)
    p2 = np.zeros(hn.BINS)
    p2[[2, 3, 4, 5]] = [0.2, 0.35, 0.3, 0.15]              # one broad mode: one start, at its circular mean
    (h, mass), = hn.heading_modes(hn.HeadingEstimate(p2, 0.0))
    assert mass == pytest.approx(1.0) and 3 * 22.5 < h < 4 * 22.5
    p3 = p2 * 0.92
    p3[12] = 0.08                                          # a small second peak does not start the search
    assert len(hn.start_yaws(hn.HeadingEstimate(p3 / p3.sum(), 0.0))) == 1


def test_weights_files_are_checked_naming_the_file(tmp_path):
    with pytest.raises(InputError, match="no heading network weights"):
        hn.load_network(str(tmp_path / "missing.npz"))
    bad = tmp_path / "bad.npz"
    np.savez(bad, meta=np.array("{}"), p00=np.zeros((3, 3)))
    with pytest.raises(InputError, match="do not match"):
        hn.load_network(str(bad))


def test_the_shipped_weights_load_and_say_how_they_were_made():
    net, meta = hn.load_network(str(hn.weights_path()))
    assert meta["command"].startswith("scape learn-heading")
    assert meta["validation_views"] > 0 and 0.0 <= meta["within_45"] <= 1.0


def test_training_views_are_labelled_seeded_and_never_the_sealed_seed(tmp_path):
    from scape_sim.checkset import CHECK_SEED
    from scape_sim.heading_training import load_views, save_views, train_network, training_views

    with pytest.raises(InputError, match="sealed"):
        training_views(2, seed=CHECK_SEED)
    v = training_views(3, seed=5, workers=1)
    assert v.images.shape == (3, 2, SIZE, SIZE) and np.all(np.abs(v.headings) <= np.pi)
    assert np.array_equal(training_views(3, seed=5, workers=1).headings, v.headings)
    save_views(tmp_path / "v.npz", v, 5)
    v2 = load_views(tmp_path / "v.npz")
    assert np.array_equal(v2.images, v.images) and v2.names == v.names
    net, report = train_network(v2, epochs=1, validation=0.34)
    assert report["validation_views"] == 1
    hn.save_weights(tmp_path / "w.npz", net, {"command": "scape learn-heading (test)"})
    net2, meta = hn.load_network(str(tmp_path / "w.npz"))
    import torch

    with torch.no_grad():
        a = net(torch.from_numpy(v.images)).numpy()
        b = net2(torch.from_numpy(v.images)).numpy()
    assert np.allclose(a, b, atol=0.05)                      # float16 storage
    assert meta["command"] == "scape learn-heading (test)"


def test_the_estimate_tells_a_person_facing_the_sensor_from_one_turned_away():
    """Ordinary stance, Kinect in front: the shipped network's best heading within 45 degrees,
    facing and turned away (the front-back ambiguity the search cannot settle)."""
    from scape_sim import poses as P
    from scape_sim.heading_training import trunk_facing
    from scape_sim.scanner import load_rig, scan_mesh
    from scape_sim.subjects import Phenotype, body_model

    model = body_model()
    rest = model.rest_shape(Phenotype())
    rig = load_rig("kinect_v1_front")
    for heading in (0.0, 180.0, 100.0):
        inst = model.pose(rest, P.named_pose("scan_stance"), heading_deg=heading)
        scan, _ = scan_mesh(inst.vertices, model.faces, rig, seed=1, compute_coverage=False)
        sensor = np.asarray(scan.camera_position())
        est = hn.estimate_heading(scan.points, scan.normals, sensor)
        true = np.degrees(relative_heading(trunk_facing(inst.part_rotations), toward_sensor(scan.points, scan.normals,
                                                                                                sensor)))
        err = abs((est.relative_deg() - true + 180) % 360 - 180)
        assert err < 45, (heading, est.relative_deg(), true)


def test_the_cli_trains_and_writes_weights_that_load(tmp_path):
    from typer.testing import CliRunner

    from scape_sim.cli import app

    out = tmp_path / "w.npz"
    views = tmp_path / "views.npz"
    r = CliRunner().invoke(app, ["learn-heading", "--views", "3", "--epochs", "1", "--seed", "3", "--out", str(out),
                                 "--views-file", str(views)])
    assert r.exit_code == 0, r.output
    assert views.is_file() and "held out" in r.output
    _, meta = hn.load_network(str(out))
    assert meta["command"] == "scape learn-heading --views 3 --epochs 1 --seed 3 --views-file views.npz"
    r = CliRunner().invoke(app, ["learn-heading", "--epochs", "0", "--out", str(out)])
    assert r.exit_code == 2 and "--epochs" in r.output


def test_a_body_fitted_against_the_estimate_is_flagged():
    """complete's last check: a fitted body whose heading the estimate gives under 5 % is warned
    of and flagged low confidence; one it supports is left as it is; no estimate, no check."""
    from types import SimpleNamespace

    from scape_core.completion.complete import _check_heading
    from scape_core.completion.state import Completion

    p = np.full(hn.BINS, 0.001)
    p[0] = 1.0
    est = hn.HeadingEstimate(p / p.sum(), -np.pi / 2)       # the sensor on -y; the body faces it
    L = 3
    model = SimpleNamespace(root=0)

    def completed(yaw_deg, info=True):
        a = np.radians(yaw_deg)
        R = np.tile([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]], (L, 1, 1))
        diag = {"warnings": [], "low_confidence": False, "init_info": {"heading_net": est.to_dict() if info else None}}
        return Completion(np.zeros((4, 3)), R, np.zeros((2, 3)), None, np.zeros(3), diag)

    ok = _check_heading(model, completed(10.0))
    assert not ok.low_confidence and ok.diagnostics["heading_net_support"]["probability"] > 0.9
    turned = _check_heading(model, completed(180.0))
    assert turned.low_confidence and "turned round" in turned.warnings[-1]
    assert abs(turned.diagnostics["heading_net_support"]["fitted_relative_deg"] - 180.0) < 1e-6
    assert "heading_net_support" not in _check_heading(model, completed(180.0, info=False)).diagnostics


def test_probability_at_interpolates_between_bins_round_the_circle():
    p = np.zeros(hn.BINS)
    p[0], p[1] = 0.75, 0.25
    est = hn.HeadingEstimate(p, 0.0)
    step = 360.0 / hn.BINS
    got = hn.probability_at(est, np.array([0.0, step, step / 2, 360.0, -step / 2]))
    assert np.allclose(got, [0.75, 0.25, 0.5, 0.75, 0.375])


def test_views_all_around_needs_no_gap_of_half_a_circle():
    pts = np.zeros((10, 3))
    ring = lambda *deg: [np.array([np.cos(np.radians(a)), np.sin(np.radians(a)), 1.0]) for a in deg]  # noqa: E731
    assert hn.views_all_around(pts, ring(45, 135, 225, 315))            # the four WBX heads
    assert not hn.views_all_around(pts, ring(-90, 90))                  # front and back
    assert not hn.views_all_around(pts, ring(-45, -135))                # two front heads
    assert not hn.views_all_around(pts, ring(0, 100, 170))              # a 190-degree gap


def test_a_partial_multi_view_scan_is_read_view_by_view():
    """Front-and-back laser heads (not a single view, not all round): the scan's head views, the
    fused estimate within 45 degrees of the truth facing and turned away, and complete's choice
    of estimate: the fused one here, none for the four-head WBX."""
    from scape_sim import poses as P
    from scape_sim.heading_training import trunk_facing
    from scape_sim.scanner import load_rig, scan_mesh
    from scape_sim.subjects import Phenotype, body_model

    from scape_core.completion.complete import _heading_estimate

    model = body_model()
    rest = model.rest_shape(Phenotype())
    rig = load_rig("front_back")
    for heading in (20.0, 160.0):
        inst = model.pose(rest, P.named_pose("scan_stance"), heading_deg=heading)
        scan, _ = scan_mesh(inst.vertices, model.faces, rig, seed=1, compute_coverage=False)
        views = scan.head_views()
        assert len(views) == 2 and sum(len(i) for i, _ in views) == scan.n_points
        assert all(pos.shape == (3,) for _, pos in views)
        est = _heading_estimate((scan.points, scan.normals), None, views, None)
        assert est is not None
        facing = np.degrees(np.arctan2(*trunk_facing(inst.part_rotations)[[1, 0]]))
        got = np.degrees(est.toward_yaw) + est.relative_deg()
        assert abs((got - facing + 180) % 360 - 180) < 45, (heading, got, facing)
    wbx, _ = scan_mesh(inst.vertices, model.faces, load_rig("cyberware_wbx"), seed=1, compute_coverage=False)
    assert _heading_estimate((wbx.points, wbx.normals), None, wbx.head_views(), None) is None
