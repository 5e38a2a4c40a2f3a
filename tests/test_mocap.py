"""GT motions and simulated optical motion capture."""

from __future__ import annotations

import numpy as np
import pytest

from scape_core.errors import InputError
from scape_sim import mocap, motions
from scape_sim import poses as P


@pytest.mark.parametrize("name", list(motions.MOTIONS))
def test_motions_are_smooth_within_limits_and_at_30_fps(name):
    m = motions.make_motion(name, fps=30)
    assert m.fps >= 30 and m.n_frames >= 60
    lo = np.array([j.lower for j in P.JOINTS])
    hi = np.array([j.upper for j in P.JOINTS])
    assert np.all(m.angles >= lo - 1e-9) and np.all(m.angles <= hi + 1e-9)
    step = np.abs(np.diff(m.angles, axis=0)).max()
    assert step < 12.0  # degrees per frame at 30 fps: no jumps
    assert np.ptp(m.angles, axis=0).max() > 30.0  # and it does move


def test_walk_goes_forward_and_turn_turns():
    walk = motions.make_motion("walk")
    assert walk.offset[-1, 1] < -2.0  # metres along -y, the facing direction
    turn = motions.make_motion("turn")
    assert turn.heading_deg[-1] == pytest.approx(120.0)


def test_marker_layout_is_a_full_body_set_on_distinct_vertices():
    mv = mocap.marker_vertices()
    assert 40 <= len(mv) <= 60 and len(set(mv.tolist())) == len(mv)
    names = mocap.MARKER_NAMES
    for n in names:
        if n[0] == "L" and n not in ("LFHD", "LBHD", "LASI", "LPSI"):
            assert "R" + n[1:] in names


def test_noise_statistics_and_dropouts_match_the_settings():
    rng = np.random.default_rng(0)
    F, M = 400, 50
    true = rng.normal(size=(F, M, 3))
    normals = np.tile([0.0, 0.0, 1.0], (F, M, 1))
    s = mocap.MocapSettings(noise_sigma=0.003, slide_sigma=0.0, dropout_rate=0.0)
    obs = mocap.simulate_mocap(true, normals, 30.0, s, rng)
    assert np.std(obs - true) == pytest.approx(0.003, rel=0.1)
    s = mocap.MocapSettings(noise_sigma=0.0, slide_sigma=0.005, slide_tau=0.5, dropout_rate=0.0)
    obs = mocap.simulate_mocap(true, normals, 30.0, s, rng)
    d = obs - true
    assert np.abs(d[..., 2]).max() < 1e-12  # sliding stays in the tangent plane
    assert np.std(d[..., :2]) == pytest.approx(0.005, rel=0.15)
    # smooth over time: frame-to-frame steps far smaller than white noise of that sigma would give
    assert np.std(np.diff(d[..., :2], axis=0)) < 0.4 * np.sqrt(2) * 0.005
    s = mocap.MocapSettings(noise_sigma=0.0, slide_sigma=0.0, dropout_rate=1.0, dropout_frames=(3, 5))
    obs = mocap.simulate_mocap(true, normals, 30.0, s, rng)
    missing = np.isnan(obs[..., 0])
    assert 0.05 < missing.mean() < 0.2
    assert np.isnan(obs).all(axis=-1)[missing].all()


@pytest.mark.parametrize("suffix", [".npz", ".csv"])
def test_marker_files_round_trip_with_missing_values(tmp_path, suffix):
    rng = np.random.default_rng(1)
    m = rng.normal(size=(5, 3, 3))
    m[2, 1] = np.nan
    path = tmp_path / f"m{suffix}"
    mocap.save_mocap(path, m, ("A", "B", "C"), 60.0)
    back, names, fps = mocap.load_mocap(path)
    assert names == ("A", "B", "C") and fps == 60.0
    np.testing.assert_allclose(back, m, atol=1e-6)
    assert np.isnan(back[2, 1]).all()


def test_bad_marker_files_give_clear_errors(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("frame,A.x,A.y\n0,1,2\n")
    with pytest.raises(InputError, match="bad.csv: expected a first line '# fps=N'"):
        mocap.load_mocap(p)
    p.write_text("# fps=30\nframe,A.x,A.y,B.z\n0,1,2,3\n")
    with pytest.raises(InputError, match="header must be frame followed by NAME.x"):
        mocap.load_mocap(p)
    with pytest.raises(InputError, match="unsupported marker file type '.c3d'"):
        mocap.load_mocap(tmp_path / "x.c3d")
    with pytest.raises(InputError, match="unknown motion 'moonwalk'; allowed: walk"):
        motions.make_motion("moonwalk")


def test_capture_writes_noisy_markers_and_truth(tmp_path):
    summary = mocap.capture_motion("squat", tmp_path, seed=2, fps=5.0)
    obs, names, fps = mocap.load_mocap(tmp_path / "markers.npz")
    truth = mocap.CaptureTruth.load(tmp_path / "truth.npz")
    assert obs.shape == truth.true_markers.shape == (summary["frames"], len(names), 3)
    assert np.allclose(truth.vertices[:, truth.marker_vertices], truth.true_markers, atol=1e-6)
    err = np.linalg.norm(obs - truth.true_markers, axis=-1)
    assert 0.002 < np.nanmedian(err) < 0.02
    # the squat goes down: the head drops by more than 25 cm at the bottom
    top = truth.vertices[:, :, 2].max(axis=1)
    assert top[0] - top.min() > 0.25
