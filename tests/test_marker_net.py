"""The learned marker estimate (scape_core.completion.marker_net), its training and the learned start of marker-free completion."""

import numpy as np
import pytest

from scape_core.completion import marker_net as mn
from scape_core.completion.view_image import view_image
from scape_core.errors import InputError
from tests.test_completion import setup  # noqa: F401  (the small model and a mesh it represents)


def _slab(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    P = np.column_stack([rng.uniform(-0.25, 0.25, n), rng.uniform(-0.05, 0.05, n), rng.uniform(0.0, 1.7, n)])
    N = np.tile([0.0, -1.0, 0.0], (n, 1))
    return P + [0.3, 0.1, 0.0], N


def test_the_view_frame_round_trips_and_matches_the_image():
    P, N = _slab()
    sensor = np.array([0.3, -2.5, 1.0])
    vi = view_image(P, N, sensor)
    V = vi.to_view(P)
    assert np.allclose(vi.from_view(V), P)
    assert np.isclose(V[:, 1].min(), 0.0)                         # up from the lowest point
    assert abs(np.median(V[:, 2])) < 1e-9                         # depth from the median depth
    assert abs(V[:, 0].mean()) < 1e-9                             # across from the centroid
    # the viewer's right: +x when the sensor looks along +y
    assert np.allclose(vi.axes()[0], [1.0, 0.0, 0.0], atol=1e-3) and np.allclose(vi.axes()[2], [0.0, 1.0, 0.0], atol=1e-3)


def test_mirror_names_pair_left_and_right_and_keep_the_midline():
    names = ["LSHO", "RSHO", "C7", "RBAK", "LKNE", "RKNE"]
    assert mn.mirror_name("LSHO") == "RSHO" and mn.mirror_name("C7") == "C7"
    kept = mn.mirrored_names(names)
    assert kept == ["LSHO", "RSHO", "C7", "LKNE", "RKNE"]          # RBAK has no partner
    perm = mn.mirror_permutation(kept)
    assert [kept[i] for i in perm] == ["RSHO", "LSHO", "C7", "RKNE", "LKNE"]


def test_weights_files_are_checked_naming_the_file(tmp_path):
    with pytest.raises(InputError, match="missing.npz.*learn-markers"):
        mn.load_network(str(tmp_path / "missing.npz"))
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not an npz")
    with pytest.raises(InputError, match="bad.npz"):
        mn.load_network(str(bad))
    with pytest.raises(ValueError, match="markers"):
        mn.save_weights(tmp_path / "w.npz", mn.build_network(2), {"command": "x"})


def test_multi_view_estimates_are_the_median_of_the_views(tmp_path, monkeypatch):
    """Every large enough view is read on its own; the markers are their per-axis median and the
    spread says how far the views disagree; a view too small is passed over."""
    calls = []

    def fake(points, normals, sensor, weights):
        calls.append(len(points))
        k = len(calls)
        return ["A", "B"], np.array([[0.0, 0.0, float(k)], [1.0, 1.0, 1.0]])

    monkeypatch.setattr(mn, "predict_view", fake)
    monkeypatch.setattr(mn, "_rms", lambda weights, n: np.array([0.05, 0.1]))
    P, N = _slab(2000)
    views = [(np.arange(0, 600), np.zeros(3)), (np.arange(600, 1300), np.ones(3)),
             (np.arange(1300, 1400), np.ones(3)), (np.arange(1400, 2000), np.ones(3))]
    est = mn.estimate_markers_views(P, N, views)
    assert calls == [600, 700, 600]
    assert np.allclose(est.positions, [[0, 0, 2.0], [1, 1, 1]]) and np.allclose(est.spread, [1.0, 0.0])
    assert est.as_markers({"B": 3}).keys() == {"B"}
    assert np.allclose(est.weights(), [1.0, 0.25])                 # inverse square of the held-out error
    assert mn.estimate_markers_views(P, N, [(np.arange(10), np.zeros(3))]) is None


def test_training_learns_view_frame_markers_and_the_weights_load(tmp_path):
    """Views made with markers train the regressor (mirrored and shifted batches); the saved
    float16 weights give the same markers; views without markers are refused by name."""
    import torch

    from scape_sim.heading_training import TrainingViews, load_views, save_views, training_views
    from scape_sim.marker_training import labels, marker_names, train_marker_network

    v = training_views(3, seed=5, workers=1)
    names, Y = labels(v)
    assert names == marker_names() and Y.shape == (3, len(names), 3)
    assert np.all(Y[:, :, 1] > -0.1) and np.all(Y[:, :, 1] < 2.1)   # up, from the scan's lowest point
    save_views(tmp_path / "v.npz", v, 5)
    assert np.array_equal(load_views(tmp_path / "v.npz").markers, v.markers)
    net, got, report = train_marker_network(v, epochs=2, validation=0.34)
    assert got == names and report["validation_views"] == 1 and report["mean_error_mm"] > 0
    mn.save_weights(tmp_path / "w.npz", net, {"markers": names, "command": "test"})
    net2, meta = mn.load_network(str(tmp_path / "w.npz"))
    with torch.no_grad():
        a, b = net(torch.from_numpy(v.images)).numpy(), net2(torch.from_numpy(v.images)).numpy()
    assert np.allclose(a, b, atol=0.01) and meta["markers"] == names
    with pytest.raises(InputError, match="no marker positions"):
        labels(TrainingViews(v.images, v.headings, v.names, None))


def test_learned_init_is_a_validated_setting():
    from scape_core.completion.settings import CompletionSettings

    s = CompletionSettings().merged({"init": {"method": "learned", "marker_net": "w.npz"}})
    assert s.init.method == "learned" and s.init.marker_net == "w.npz"
    with pytest.raises(InputError, match="init.method"):
        CompletionSettings().merged({"init": {"method": "guess"}})
    with pytest.raises(InputError, match="init.marker_net"):
        CompletionSettings().merged({"init": {"marker_net": ""}})


def test_a_learned_start_places_the_model_and_the_scan_fit_goes_on_without_the_markers(setup, monkeypatch):
    """init.method = "learned": the estimated markers (here the truth's plus 2 cm of noise) place
    the model; the scan fit then runs without them and no search runs; when the fit from a start
    it cannot recover from (every marker 0.4 m off to one side) leaves the scan unexplained, the
    whole fit runs again from the articulated search, and the record says so."""
    import importlib

    cm = importlib.import_module("scape_core.completion.complete")
    from scape_core.completion.settings import CompletionSettings
    from tests.test_completion import _front_scan

    m, F, V, mm = setup["model"], setup["F"], setup["V"], setup["mm"]
    P, N, _ = _front_scan(V, F)
    names = sorted(mm)
    rng = np.random.default_rng(0)
    truth = np.array([V[mm[n]] for n in names])

    def est(offset):
        X = truth + rng.normal(scale=0.02, size=truth.shape) + offset
        return mn.MarkerEstimate(names, X, np.ones(len(names), np.int64), np.zeros(len(names)))

    s = CompletionSettings.from_dict({"init": {"method": "learned"}, "restarts": {"count": 1}, "hop": {"parts": 0}})
    monkeypatch.setattr(cm, "_marker_estimate", lambda *a: est(0.0))
    c = cm.complete(m, None, P, N, marker_map=mm, settings=s)
    assert c.diagnostics["init"] == "learned markers" and c.diagnostics["init_info"]["markers"] == len(names)
    assert "part_searches" not in c.diagnostics["init_info"] and not c.diagnostics.get("retries")
    assert c.diagnostics["n_markers"] == 0                              # the fit itself has none
    assert c.diagnostics["learned_start"]["kept"]
    assert np.linalg.norm(c.vertices - V, axis=1).mean() < 0.02
    monkeypatch.setattr(cm, "_marker_estimate", lambda *a: est(np.array([0.4, 0.0, 0.0])))
    far = cm.complete(m, None, P, N, marker_map=mm, settings=s)
    rec = far.diagnostics["learned_start"]
    assert not rec["kept"] and rec["scan_to_model_truncated_mm"] > 2 * far.diagnostics["scan_to_model_truncated_mm"], rec
    assert far.diagnostics["init"] == "scan" and "part_searches" in far.diagnostics["init_info"]


def test_the_cli_trains_from_views_files_and_says_how(tmp_path):
    """learn-markers makes views into the first --views-file when none exists, trains on several
    existing ones, records each file's views and seed, and refuses a mix of present and missing."""
    from typer.testing import CliRunner

    from scape_sim.cli import app

    out, a, b = tmp_path / "w.npz", tmp_path / "a.npz", tmp_path / "b.npz"
    r = CliRunner().invoke(app, ["learn-markers", "--views", "3", "--epochs", "1", "--seed", "3", "--out", str(out),
                                 "--views-file", str(a)])
    assert r.exit_code == 0, r.output
    assert a.is_file() and "marker error" in r.output
    a.rename(b)
    r = CliRunner().invoke(app, ["learn-markers", "--views", "3", "--epochs", "1", "--seed", "4", "--out", str(out),
                                 "--views-file", str(a)])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, ["learn-markers", "--epochs", "1", "--seed", "0", "--out", str(out),
                                 "--views-file", str(a), "--views-file", str(b)])
    assert r.exit_code == 0, r.output
    _, meta = mn.load_network(str(out))
    assert meta["command"] == "scape learn-markers --epochs 1 --seed 0 --views-file a.npz --views-file b.npz"
    assert [(s["views"], s["seed"]) for s in meta["view_sources"]] == [(3, 4), (3, 3)] and meta["views"] == 6
    assert len(meta["marker_rms_mm"]) == len(meta["markers"])
    r = CliRunner().invoke(app, ["learn-markers", "--epochs", "1", "--out", str(out), "--views-file", str(a),
                                 "--views-file", str(tmp_path / "missing.npz")])
    assert r.exit_code == 2 and "missing.npz" in r.output


def test_the_shipped_weights_load_say_how_they_were_made_and_place_a_person_in_the_stance():
    """The shipped network: its meta names the markers, their held-out errors and the command;
    for a person in the scanning stance seen by the Kinect from the front and from the side its
    markers lie within 10 cm of the truth on average."""
    from scape_sim import poses as P
    from scape_sim.mocap import MARKER_NAMES, marker_vertices
    from scape_sim.scanner import load_rig, scan_mesh
    from scape_sim.subjects import Phenotype, body_model

    _, meta = mn.load_network(str(mn.weights_path()))
    assert meta["command"].startswith("scape learn-markers") and len(meta["marker_rms_mm"]) == len(meta["markers"])
    model = body_model()
    rest = model.rest_shape(Phenotype())
    rig = load_rig("kinect_v1_front")
    mv = dict(zip(MARKER_NAMES, marker_vertices()))
    for heading in (0.0, 90.0):
        inst = model.pose(rest, P.named_pose("scan_stance"), heading_deg=heading)
        scan, _ = scan_mesh(inst.vertices, model.faces, rig, seed=1, compute_coverage=False)
        est = mn.estimate_markers(scan.points, scan.normals, np.asarray(scan.camera_position()))
        err = [np.linalg.norm(p - inst.vertices[mv[n]]) for n, p in zip(est.names, est.positions)]
        assert np.mean(err) < 0.10, (heading, np.mean(err))


def test_the_complete_command_takes_the_start_and_refuses_an_unknown_one(tmp_path):
    from typer.testing import CliRunner

    from scape_sim.cli import app

    r = CliRunner().invoke(app, ["complete", "--model", str(tmp_path / "m.npz"), "--markers", str(tmp_path / "z.json"),
                                 "--out", str(tmp_path / "o.ply"), "--init", "guess"])
    assert r.exit_code == 2 and "--init" in r.output, r.output
