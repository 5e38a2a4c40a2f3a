"""SCAPE animation from mocap markers: tracking, dropouts, evaluation, LBS baseline, CLI, bad input."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from scape_core.animation.animate import (
    Animation,
    AnimationSettings,
    animate,
    check_marker_sequence,
    fill_missing_markers,
    neighbour_table,
    predict_state,
)
from scape_core.completion.state import CompletionState
from scape_core.completion.marker_map import with_marker_map
from scape_core.errors import InputError
from scape_core.geometry.rotations import rotation_from_twist
from tests.test_shape_model import small_models

DROP_MARKER, DROP_FRAMES = 7, slice(3, 9)   # one marker lost for six frames of a 5 fps clip
SETTINGS = AnimationSettings(shape_frames=1)


@pytest.fixture(scope="module")
def clip():
    """A short walk at 5 fps captured without random dropouts, one marker dropped by hand, and
    the small test model (8 poses, 4 people, 3 shape components) with the mocap marker map."""
    from scape_sim.mocap import MARKER_NAMES, CaptureTruth, MocapSettings, capture_motion, load_mocap, marker_vertices

    out = Path(tempfile.mkdtemp(prefix="scape_anim_test_"))
    capture_steps, steps = [], []
    capture_motion("walk", out, seed=3, fps=5, settings=MocapSettings(dropout_rate=0.0),
                   progress=lambda *a: capture_steps.append(a))
    Z, names, fps = load_mocap(out / "markers.npz")
    Zd = Z.copy()
    Zd[DROP_FRAMES, DROP_MARKER] = np.nan
    truth = CaptureTruth.load(out / "truth.npz")
    mm = {n: int(i) for n, i in zip(MARKER_NAMES, marker_vertices())}
    model = with_marker_map(small_models()["model"], mm)
    anim = animate(model, Zd, list(names), fps, SETTINGS, progress=lambda *a: steps.append(a))
    return {"dir": out, "Z": Z, "Zd": Zd, "names": list(names), "fps": fps, "truth": truth, "model": model,
            "mm": mm, "anim": anim, "progress": steps, "capture_progress": capture_steps}


def test_capture_and_animation_report_progress_frame_by_frame(clip):
    """capture_motion: done 0..frames; animate: done 0..total over the shape frame, then every frame."""
    n = clip["anim"].n_frames
    assert [(d, t) for d, t, _ in clip["capture_progress"]] == [(f, n) for f in range(n + 1)]
    steps = clip["progress"]
    total = SETTINGS.shape_frames + n
    assert [(d, t) for d, t, _ in steps] == [(i, total) for i in range(total + 1)]
    assert steps[0][2].startswith("shape from frame") and steps[1][2] == f"frame 1 of {n}" and steps[-1][2] == "done"


def test_animation_follows_the_markers_and_beats_a_static_template(clip):
    anim, G, model = clip["anim"], clip["truth"].vertices, clip["model"]
    assert isinstance(anim, Animation)
    assert anim.vertices.shape == G.shape and anim.n_frames == len(clip["Z"]) and len(anim.states) == anim.n_frames
    assert anim.shape is not None and anim.shape.shape == (3,)
    err = np.linalg.norm(anim.vertices - G, axis=2).mean(axis=1)
    # the template rigidly placed on each frame's marker centroid: what "not following" costs
    vids = np.array([clip["mm"][n] for n in clip["names"]])
    static = np.stack([model.template_vertices - model.template_vertices[vids].mean(0) + np.nanmean(z, axis=0)
                       for z in clip["Zd"]])
    err_static = np.linalg.norm(static - G, axis=2).mean(axis=1)
    # the 8-pose test model has a coarse skeleton: 32.8-34.3 mm on walks of seeds 3-5 (the
    # benchmark's full model: ~9 mm); bound 25 % above
    assert err.mean() < 0.042, err
    assert err.mean() < 0.5 * err_static.mean(), (err.mean(), err_static.mean())
    r = anim.diagnostics["marker_residual_mm"]
    assert np.all(np.isfinite(r)) and r.mean() < 30.0, r
    assert anim.diagnostics["observed"][DROP_FRAMES].max() == len(clip["names"]) - 1
    assert anim.seconds > 0 and anim.frames_per_second > 0


def test_a_dropped_marker_does_not_make_the_mesh_jump(clip):
    from scape_sim.evaluate.animation import evaluate_animation

    met = evaluate_animation(clip["anim"].vertices, clip["truth"], markers=clip["Zd"])
    s = met["scape"]
    assert list(met["dropout_frames"]) == [DROP_FRAMES.start, DROP_FRAMES.stop]
    jr, jg = s["jump_mm"], s["gt_jump_mm"]
    d = met["dropout_frames"]
    # the result moves no more than the body itself (plus a margin) where the marker drops / returns
    assert np.all(jr[d] <= 1.5 * jg[d] + 10.0), (jr[d], jg[d])
    assert np.all(jr[1:] <= 2.0 * jg[1:] + 20.0), (jr, jg)


def test_evaluation_and_lbs_baseline(clip):
    from scape_sim.evaluate.animation import (evaluate_animation, lbs_baseline, plot_errors, summary,
                                              vertex_part_weights)

    W = vertex_part_weights(clip["model"])
    assert W.shape == (clip["model"].n_vertices, clip["model"].n_parts) and np.allclose(W.sum(1), 1.0)
    lbs = lbs_baseline(clip["model"], clip["Zd"], clip["names"], clip["mm"])
    assert lbs.shape == clip["truth"].vertices.shape and np.isfinite(lbs).all()
    met = evaluate_animation(clip["anim"].vertices, clip["truth"], lbs, markers=clip["Zd"])
    for k in ("scape", "lbs"):
        m = met[k]
        assert m["per_frame_mean_mm"].shape == (len(clip["Z"]),)
        assert np.all(m["per_frame_p95_mm"] >= m["per_frame_mean_mm"])
        assert m["mean_mm"] > 0
    # LBS from the same markers follows the body too, but SCAPE animation beats it clearly
    # (measured on walks of seeds 3-5: SCAPE 32.8-34.3 mm, LBS 76.6-90.8 mm)
    assert met["lbs"]["mean_mm"] < 100.0
    assert met["scape"]["mean_mm"] < 0.6 * met["lbs"]["mean_mm"], (met["scape"]["mean_mm"], met["lbs"]["mean_mm"])
    # a perfect animation scores zero
    perfect = evaluate_animation(clip["truth"].vertices, clip["truth"])
    assert perfect["scape"]["mean_mm"] == 0.0 and perfect["scape"]["max_jump_ratio"] <= 1.0 + 1e-9
    png = clip["dir"] / "errors.png"
    plot_errors(met, png, fps=clip["fps"])
    assert png.stat().st_size > 1000
    s = summary(met)
    assert isinstance(s["scape"]["mean_mm"], float) and "per_frame_mean_mm" not in s["scape"]
    with pytest.raises(InputError):
        evaluate_animation(clip["anim"].vertices[:-1], clip["truth"])


def test_fill_missing_markers_moves_with_the_neighbours():
    X = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1], [1, 1, 1.0]])
    nb = neighbour_table(X)
    Rz = rotation_from_twist(np.array([0.0, 0.0, 0.3]))
    Z = X @ Rz.T + np.array([0.02, 0.0, -0.01])
    Z[0] = np.nan
    last = np.zeros(5, np.int64)            # every marker last seen in reference frame 0 (= X)
    out, filled = fill_missing_markers(Z, X[None], last, nb, 3, rigid=True)
    assert filled.tolist() == [True, False, False, False, False]
    assert np.allclose(out[0], [0.02, 0.0, -0.01]) and np.allclose(out[1:], Z[1:])
    out_t, _ = fill_missing_markers(Z, X[None], last, nb, 3, rigid=False)
    assert np.allclose(out_t[0], np.mean(Z[1:4] - X[1:4], axis=0))
    # never seen before: stays missing
    out_n, filled_n = fill_missing_markers(Z, X[None], np.array([-1, 0, 0, 0, 0]), nb, 3)
    assert not filled_n.any() and np.isnan(out_n[0]).all()


def test_in_filling_option_runs_and_fills_the_dropped_marker(clip):
    Zs = clip["Zd"][:6]
    anim = animate(clip["model"], Zs, clip["names"], clip["fps"], AnimationSettings(shape_frames=0, fill_missing=True))
    assert anim.diagnostics["filled"][:3].sum() == 0 and anim.diagnostics["filled"][3:6].min() == 1
    assert np.allclose(anim.shape, 0.0)   # shape_frames=0: the mean shape


def test_constant_velocity_prediction():
    R0 = rotation_from_twist(np.tile([0.0, 0.0, 0.1], (2, 1)))
    R1 = rotation_from_twist(np.tile([0.0, 0.0, 0.2], (2, 1)))
    p = predict_state(CompletionState(R1, None, np.array([0.2, 0, 0])),
                      CompletionState(R0, None, np.array([0.1, 0, 0])), 1.0)
    assert np.allclose(p.part_rotations, rotation_from_twist(np.tile([0.0, 0.0, 0.3], (2, 1))))
    assert np.allclose(p.translation, [0.3, 0, 0])


def test_bad_input_raises_input_error(clip):
    model, Z, names = clip["model"], clip["Zd"], clip["names"]
    with pytest.raises(InputError, match="unknown marker"):
        animate(model, Z, ["nope"] + names[1:], 5.0, SETTINGS)
    with pytest.raises(InputError, match="names"):
        animate(model, Z, names[:-1], 5.0, SETTINGS)
    with pytest.raises(InputError, match="frames, markers, 3"):
        animate(model, Z[:, :, :2], names, 5.0, SETTINGS)
    with pytest.raises(InputError, match="duplicate"):
        check_marker_sequence(Z, [names[0]] * len(names), clip["mm"])
    Zi = Z.copy()
    Zi[0, 0, 0] = np.inf
    with pytest.raises(InputError, match="finite"):
        animate(model, Zi, names, 5.0, SETTINGS)
    with pytest.raises(InputError, match="fps"):
        animate(model, Z, names, 0.0, SETTINGS)
    Zf = Z.copy()
    Zf[0, 3:] = np.nan
    with pytest.raises(InputError, match="frame 0"):
        animate(model, Zf, names, 5.0, SETTINGS)


def test_cli_animate_writes_the_sequence_and_rejects_a_bad_marker_file(clip, tmp_path):
    from scape_sim.cli import app

    mpath = tmp_path / "model.npz"
    clip["model"].save(mpath)
    short = tmp_path / "short.npz"
    from scape_sim.mocap import save_mocap

    save_mocap(short, clip["Zd"][:4], clip["names"], clip["fps"])
    runner = CliRunner()
    res = runner.invoke(app, ["animate", "--model", str(mpath), str(short), "--out", str(tmp_path / "o"),
                              "--ply-frames", "--shape-frames", "1"])
    assert res.exit_code == 0, res.output
    d = np.load(tmp_path / "o" / "animation.npz")
    assert d["vertices"].shape == (4, clip["model"].n_vertices, 3) and d["vertices"].dtype == np.float32
    assert len(list((tmp_path / "o" / "frames").glob("*.ply"))) == 4
    bad = tmp_path / "bad.csv"
    bad.write_text("frame,x,y\n1,2\n")
    res = runner.invoke(app, ["animate", "--model", str(mpath), str(bad), "--out", str(tmp_path / "o2")])
    assert res.exit_code == 2 and "error:" in res.output


@pytest.mark.slow
def test_cli_animate_with_truth_renders_a_gif(clip, tmp_path):
    from scape_sim.cli import app

    mpath = tmp_path / "model.npz"
    clip["model"].save(mpath)
    res = CliRunner().invoke(app, ["animate", "--model", str(mpath), str(clip["dir"] / "markers.npz"), "--out",
                                   str(tmp_path / "o"), "--truth", str(clip["dir"] / "truth.npz"),
                                   "--shape-frames", "1", "--gif-step", "4"])
    assert res.exit_code == 0, res.output
    for f in ("animation.gif", "errors.png", "metrics.json", "animation.json"):
        assert (tmp_path / "o" / f).stat().st_size > 100
