"""GT motions, simulated optical motion capture and the mocap files (NPZ, CSV, C3D, TRC)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from scape_core.errors import InputError
from scape_core.io import read_mocap, write_mocap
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


@pytest.mark.parametrize("suffix", [".npz", ".csv", ".c3d", ".trc"])
def test_marker_files_round_trip_with_missing_values(tmp_path, suffix):
    rng = np.random.default_rng(1)
    m = rng.normal(size=(5, 3, 3))
    m[2, 1] = np.nan
    m[:, 2] = np.nan                 # a marker never seen
    m[4, 0] = np.nan
    names = ("Left toe", "B", "Rt. Radial Styloid")
    path = tmp_path / f"m{suffix}"
    mocap.save_mocap(path, m, names, 60.0)
    back, names_back, fps = mocap.load_mocap(path)
    assert names_back == names and fps == 60.0 and back.dtype == np.float64
    # C3D holds float32 millimetres: 0.1 um on coordinates of a few metres
    np.testing.assert_allclose(back, m, atol=1e-6)
    assert np.array_equal(np.isnan(back), np.isnan(m))


def test_bad_marker_files_give_clear_errors(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("frame,A.x,A.y\n0,1,2\n")
    with pytest.raises(InputError, match="bad.csv: expected a first line '# fps=N'"):
        mocap.load_mocap(p)
    p.write_text("# fps=30\nframe,A.x,A.y,B.z\n0,1,2,3\n")
    with pytest.raises(InputError, match="header must be frame followed by NAME.x"):
        mocap.load_mocap(p)
    with pytest.raises(InputError, match="unsupported marker file type '.xyz'; allowed: .npz, .csv, .c3d, .trc"):
        mocap.load_mocap(tmp_path / "x.xyz")
    with pytest.raises(InputError, match="unknown motion 'moonwalk'; allowed: walk"):
        motions.make_motion("moonwalk")


def test_capture_writes_noisy_markers_and_truth(tmp_path):
    summary = mocap.capture_motion("squat", tmp_path, seed=2, fps=5.0)
    obs, names, fps = mocap.load_mocap(tmp_path / "markers.npz")
    c3d_obs, c3d_names, c3d_fps = read_mocap(tmp_path / "markers.c3d")
    assert c3d_names == names == mocap.MARKER_NAMES and c3d_fps == fps == 5.0
    np.testing.assert_allclose(c3d_obs, obs, atol=1e-6)
    assert np.array_equal(np.isnan(c3d_obs), np.isnan(obs))
    truth = mocap.CaptureTruth.load(tmp_path / "truth.npz")
    assert obs.shape == truth.true_markers.shape == (summary["frames"], len(names), 3)
    assert np.allclose(truth.vertices[:, truth.marker_vertices], truth.true_markers, atol=1e-6)
    err = np.linalg.norm(obs - truth.true_markers, axis=-1)
    assert 0.002 < np.nanmedian(err) < 0.02
    # the squat goes down: the head drops by more than 25 cm at the bottom
    top = truth.vertices[:, :, 2].max(axis=1)
    assert top[0] - top.min() > 0.25


# ============================================================================ C3D and TRC files
def _c3d_package(path, labels, points, rate=100.0, units="mm", scale=-1.0):
    """A C3D file written by the pure-Python ``c3d`` package: ``points`` (F, M, 4) x, y, z (in
    ``units``) and residual (-1: invalid)."""
    c3d = pytest.importorskip("c3d", reason="the c3d package (test extra) writes the other library's C3D")
    w = c3d.Writer(point_rate=rate, point_scale=scale, point_units=units.ljust(4))
    w.set_point_labels(list(labels))
    frames = []
    for p in points:
        pts = np.zeros((len(labels), 5), np.float32)
        pts[:, :4] = p
        frames.append((pts, np.zeros((0, 0), np.float32)))
    w.add_frames(frames)
    with open(path, "wb") as h, warnings.catch_warnings():
        warnings.simplefilter("ignore")            # "no analog data found"
        w.write(h)
    return path


def _c3d_package_read(path):
    """(labels, rate, units, xyz (F, M, 3), residual (F, M)) as the ``c3d`` package reads ``path``."""
    c3d = pytest.importorskip("c3d", reason="the c3d package (test extra) reads the tool's C3D")
    with open(path, "rb") as h, warnings.catch_warnings():
        warnings.simplefilter("ignore")            # "no analog data found"
        r = c3d.Reader(h)
        frames = [p for _, p, _ in r.read_frames()]
        labels = tuple(s.strip() for s in r.point_labels)
        units = r.get("POINT:UNITS").string_value.strip()
        rate = r.point_rate
    P = np.stack(frames).astype(np.float64)
    return labels, rate, units, P[..., :3], P[..., 3]


@pytest.mark.parametrize("units,scale,to_m", [("mm", -1.0, 1e-3), ("cm", 0.5, 1e-2), ("m", -1.0, 1.0)])
def test_a_c3d_written_by_another_library_reads_with_its_markers_and_gaps(tmp_path, units, scale, to_m):
    """The c3d package writes float (scale < 0) or integer (scale 0.5) data in mm, cm or m."""
    rng = np.random.default_rng(3)
    labels = ("Left toe", "LASI", "Rt. Radial Styloid")
    P = np.zeros((6, 3, 4))
    P[..., :3] = np.round(rng.uniform(-300, 300, size=(6, 3, 3))) / 2   # halves: exact as scaled integers
    P[2, 1] = [0, 0, 0, -1]          # invalid: residual -1
    P[4, 2, :3] = 0                  # invalid the other way writers mark it: all-zero coordinates
    path = _c3d_package(tmp_path / "other.c3d", labels, P, rate=100.0, units=units, scale=scale)
    Z, names, fps = read_mocap(path)
    assert names == labels and fps == 100.0 and Z.shape == (6, 3, 3)
    gaps = np.zeros((6, 3), bool)
    gaps[2, 1] = gaps[4, 2] = True
    assert np.array_equal(np.isnan(Z).any(axis=-1), gaps) and np.isnan(Z[gaps]).all()
    np.testing.assert_allclose(Z[~gaps], P[..., :3][~gaps] * to_m, rtol=1e-6, atol=1e-9 * (1 + 1000 * to_m))


def test_a_c3d_written_by_the_tool_reads_in_another_library_with_the_same_markers(tmp_path):
    rng = np.random.default_rng(4)
    Z = rng.uniform(-1.5, 1.5, size=(8, 4, 3))
    Z[3, 0] = np.nan
    Z[5:7, 2] = np.nan
    names = ("Left toe", "RASI", "Small of the Back", "x")
    write_mocap(tmp_path / "tool.c3d", Z, names, 120.0)
    labels, rate, units, xyz, residual = _c3d_package_read(tmp_path / "tool.c3d")
    assert labels == names and rate == 120.0 and units == "mm"
    gaps = np.isnan(Z).any(axis=-1)
    assert np.array_equal(residual < 0, gaps)
    np.testing.assert_allclose(xyz[~gaps] / 1000, Z[~gaps], rtol=1e-6, atol=1e-9)
    # and the tool reads its own file back the same
    back, names_back, fps = read_mocap(tmp_path / "tool.c3d")
    assert names_back == names and fps == 120.0
    np.testing.assert_allclose(back, Z, rtol=1e-6, atol=1e-9)


def test_c3d_past_255_markers_uses_labels2(tmp_path):
    Z = np.random.default_rng(5).normal(size=(2, 300, 3))
    names = tuple(f"m {i}" for i in range(300))
    write_mocap(tmp_path / "many.c3d", Z, names, 30.0)
    back, names_back, _ = read_mocap(tmp_path / "many.c3d")
    assert names_back == names
    np.testing.assert_allclose(back, Z, atol=1e-6)


#: a TRC file as OpenSim writes it (mm; a blank line after the axis labels; trailing tabs)
OPENSIM_TRC = (
    "PathFileType\t4\t(X/Y/Z)\tsubject01_walk1.trc\n"
    "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames\n"
    "60.00\t60.00\t3\t2\tmm\t60.00\t1\t3\n"
    "Frame#\tTime\tR.ASIS\t\t\tLeft toe\t\t\t\n"
    "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\t\n"
    "\n"
    "1\t0.000000\t1012.5\t950.25\t-120.0\t40.0\t55.5\t-910.0\t\n"
    "2\t0.016667\t1013.5\t951.25\t-121.0\t\t\t\t\n"
    "3\t0.033333\t1014.5\t952.25\t-122.0\t42.0\t57.5\t-912.0\t\n"
)


def test_a_trc_file_as_opensim_writes_it_reads_in_metres(tmp_path):
    path = tmp_path / "walk.trc"
    path.write_text(OPENSIM_TRC)
    Z, names, fps = read_mocap(path)
    assert names == ("R.ASIS", "Left toe") and fps == 60.0 and Z.shape == (3, 2, 3)
    np.testing.assert_allclose(Z[0], [[1.0125, 0.95025, -0.12], [0.04, 0.0555, -0.91]])
    np.testing.assert_allclose(Z[2, 1], [0.042, 0.0575, -0.912])
    assert np.isnan(Z[1, 1]).all() and not np.isnan(Z[1, 0]).any()


def _c3d_bytes(tmp_path) -> bytes:
    write_mocap(tmp_path / "good.c3d", np.ones((4, 2, 3)), ("A", "Left toe"), 30.0)
    return (tmp_path / "good.c3d").read_bytes()


@pytest.mark.parametrize("edit,needle", [
    pytest.param(lambda b: b[:700], "runs past the end of the file", id="cut-in-parameters"),
    pytest.param(lambda b: b[:1600], r"C3D data: 4 frames of 2 markers .* need \d+ bytes, the file has 1600",
                 id="cut-in-data"),
    pytest.param(lambda b: b[:-100], None, id="cut-after-data"),     # the empty last block is not needed
    pytest.param(lambda b: b[:300], "shorter than the 512-byte header", id="cut-in-header"),
    pytest.param(lambda b: b[:1] + b"\x00" + b[2:], "not a C3D file: byte 2 is 0x00, expected the C3D key 0x50",
                 id="wrong-magic"),
    pytest.param(lambda b: b"\x02\x50" + bytes(range(256)) * 3, "processor type", id="garbage-after-magic"),
])
def test_truncated_and_bad_c3d_files_give_one_line_naming_the_file(tmp_path, edit, needle):
    path = tmp_path / "bad.c3d"
    path.write_bytes(edit(_c3d_bytes(tmp_path)))
    if needle is None:
        assert read_mocap(path)[1] == ("A", "Left toe")
        return
    with pytest.raises(InputError, match=needle) as ei:
        read_mocap(path)
    assert str(ei.value).startswith(f"{path}: ") and "\n" not in str(ei.value)


def test_c3d_units_other_than_mm_cm_m_and_missing_analog_scales_are_refused(tmp_path):
    P = np.ones((2, 3, 4))
    path = _c3d_package(tmp_path / "inch.c3d", ("A", "B", "C"), P, units="in")
    with pytest.raises(InputError, match=r"inch.c3d: C3D parameter POINT:UNITS: units 'in', expected mm, cm or m"):
        read_mocap(path)
    # analog channels without ANALOG:SCALE / OFFSET (ezc3d reads past its arrays on such a file)
    c3d = pytest.importorskip("c3d")
    w = c3d.Writer(point_rate=100.0, analog_rate=200.0)
    w.set_point_labels(["A", "B", "C"])
    w.set_analog_labels(["F1", "F2"])
    w.add_frames([(np.zeros((3, 5), np.float32), np.zeros((2, 2), np.float32))] * 3)
    with open(tmp_path / "analog.c3d", "wb") as h, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        w.write(h)
    with pytest.raises(InputError, match=r"analog.c3d: C3D parameter ANALOG:SCALE has 0 values, expected one per "
                                         r"channel \(ANALOG:USED 2\)"):
        read_mocap(tmp_path / "analog.c3d")


def _trc_with(old: str, new: str) -> str:
    assert old in OPENSIM_TRC
    return OPENSIM_TRC.replace(old, new, 1)


@pytest.mark.parametrize("text,needle", [
    (_trc_with("1013.5\t951.25\t-121.0\t\t\t\t\n", "1013.5\t951.25\t-121.0\t\t\n"),
     r"line 8: 7 columns, expected 8 \(Frame#, Time and X, Y, Z of 2 markers\)"),
    (_trc_with("1014.5\t952.25\t-122.0\t42.0", "1014.5\t952.25\t-122.0\t42.0\t1"),
     r"line 9: 10 columns, expected 8"),
    (_trc_with("\tmm\t", "\tin\t"), r"line 3: Units: units 'in', expected mm, cm or m"),
    (_trc_with("\t3\t2\tmm", "\t3\t3\tmm"), r"line 4: 2 marker names in 7 columns, NumMarkers is 3"),
    (_trc_with("60.00\t60.00\t3", "60.00\t60.00\t4"), r"NumFrames is 4, the file has 3 data rows"),
    (_trc_with("60.00\t60.00\t3", "0\t60.00\t3"), r"line 3: DataRate '0', expected a finite number > 0"),
    (_trc_with("950.25", "9x0.25"), r"line 7: value '9x0.25' is not a number"),
    (_trc_with("\tZ2\t", "\t\t"), r"line 5: expected two empty cells then X1 Y1 Z1"),
    (_trc_with("Left toe", "Left\ttoe"), r"line 4: marker name 'toe' in column 7"),
    (_trc_with("NumMarkers\t", "Markers\t"), r"line 2: header names lack NumMarkers"),
    ("PathFileType\t4\n", "expected a TRC file"),
])
def test_bad_trc_files_give_one_line_naming_the_file(tmp_path, text, needle):
    path = tmp_path / "bad.trc"
    path.write_text(text)
    with pytest.raises(InputError, match=needle) as ei:
        read_mocap(path)
    assert str(ei.value).startswith(f"{path}: ") and "\n" not in str(ei.value)


def test_writing_what_cannot_be_read_back_is_refused(tmp_path):
    Z = np.zeros((2, 1, 3))
    with pytest.raises(InputError, match=r"m.c3d: fps must be a finite number > 0, got 0.0"):
        write_mocap(tmp_path / "m.c3d", Z, ("A",), 0.0)
    with pytest.raises(InputError, match=r"m.trc: marker name 'a\\tb': has control characters"):
        write_mocap(tmp_path / "m.trc", Z, ("a\tb",), 30.0)
    with pytest.raises(InputError, match=r"m.c3d: a C3D file holds 1 to 65535 frames"):
        write_mocap(tmp_path / "m.c3d", np.zeros((0, 1, 3)), ("A",), 30.0)
    with pytest.raises(InputError, match=r"m.xyz: unsupported marker file type '.xyz'"):
        write_mocap(tmp_path / "m.xyz", Z, ("A",), 30.0)
    assert not list(tmp_path.iterdir())               # nothing written, no temporary left behind


@pytest.mark.parametrize("suffix", [".npz", ".csv", ".c3d", ".trc", ".json"])
def test_names_as_users_files_write_them_round_trip_in_every_format(tmp_path, suffix):
    """Survey-style names with spaces, Vicon's subject prefixes and unlabelled trajectories,
    other scripts, quotes and commas: written and read back unchanged (JSON: a marker file)."""
    from scape_core.io.markers import read_markers, write_markers
    from scape_core.io.mocap import read_mocap, write_mocap

    names = ("Small of the Back", "Subject:LASI", "*12", 'Höhe "x", y', "a.b.x")
    Z = np.random.default_rng(0).normal(size=(3, len(names), 3))
    Z[1, 2] = np.nan
    path = tmp_path / f"m{suffix}"
    if suffix == ".json":
        write_markers(path, {n: Z[0, i] for i, n in enumerate(names)})
        assert sorted(read_markers(path)) == sorted(names)
        return
    write_mocap(path, Z, names, 30.0)
    Z2, names2, fps = read_mocap(path)
    assert names2 == names and fps == 30.0
    np.testing.assert_array_equal(np.isnan(Z2), np.isnan(Z))
    np.testing.assert_allclose(Z2[~np.isnan(Z)], Z[~np.isnan(Z)], atol=1e-5)
