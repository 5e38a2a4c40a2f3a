"""Tests of the virtual scanner (scape_sim.scanner) and the Scan container (scape_core.scan).

Every scene is built here from trimesh primitives (no files outside the repo); one slow
test scans the real template body when scape_sim.subjects provides it.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import trimesh

from scape_core.errors import InputError
from scape_core.io.scan import Scan
from scape_sim.scanner import (Occluder, RigError, ScanTruth, available_backends, load_rig,
                               make_backend, place_mesh, rig_from_dict, scan_mesh, truth_path)
from scape_sim.scanner import noise as noise_mod
from scape_sim.scanner.truth import FLAG_MIXED, FLAG_OCCLUDER, FLAG_ONE_WITNESS, FLAG_OUTLIER
from scape_sim.scanner.rig import RIGS_DIR

REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------- fixtures
def _capsule(p0, p1, r):
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    L = np.linalg.norm(p1 - p0)
    m = trimesh.creation.capsule(height=L, radius=r, count=[24, 24])
    m.apply_transform(trimesh.geometry.align_vectors([0, 0, 1], (p1 - p0) / L))
    m.apply_translation((p0 + p1) / 2)
    return m


@pytest.fixture(scope="module")
def person() -> trimesh.Trimesh:
    """A watertight 1.72 m capsule person in A-pose with flat feet, world convention (z up, facing -y)."""
    parts = [
        trimesh.creation.box(extents=[0.1, 0.24, 0.06]).apply_translation([0.1, -0.05, 0.03]),   # feet
        trimesh.creation.box(extents=[0.1, 0.24, 0.06]).apply_translation([-0.1, -0.05, 0.03]),
        _capsule([0.1, 0, 0.07], [0.1, 0, 0.85], 0.07),      # legs (feet on the floor)
        _capsule([-0.1, 0, 0.07], [-0.1, 0, 0.85], 0.07),
        _capsule([0, 0, 0.85], [0, 0, 1.35], 0.16),          # torso
        _capsule([0.22, 0, 1.36], [0.40, 0, 0.85], 0.045),   # arms, A-pose
        _capsule([-0.22, 0, 1.36], [-0.40, 0, 0.85], 0.045),
        _capsule([0, 0, 1.4], [0, 0, 1.55], 0.05),           # neck
        trimesh.creation.icosphere(subdivisions=3, radius=0.1).apply_translation([0, 0, 1.62]),
    ]
    m = trimesh.boolean.union(parts)
    assert m.is_watertight
    return m


@pytest.fixture(scope="module")
def wbx():
    return load_rig("cyberware_wbx")


@pytest.fixture(scope="module")
def wbx_scan(person, wbx):
    return scan_mesh(person.vertices, person.faces, wbx, seed=0)


def _plate(center, normal, w=1.2, h=0.6, thick=0.01):
    """A thin box whose big face, of w x h metres, faces ``normal`` (horizontal)."""
    m = trimesh.creation.box(extents=[w, thick, h])
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    ang = math.atan2(n[0], -n[1])
    m.apply_transform(trimesh.transformations.rotation_matrix(ang, [0, 0, 1]))
    m.apply_translation(center)
    return m


def _quiet(rig, **physics):
    """A rig with every effect off, then ``physics``/noise keys switched as given."""
    base = rig.noise_free(keep_shadowing=False)
    ph = {k: v for k, v in physics.items() if hasattr(base.physics, k)}
    nz = {k: v for k, v in physics.items() if hasattr(base.noise, k)}
    return replace(base, physics=replace(base.physics, **ph), noise=replace(base.noise, **nz))


# ------------------------------------------------------------------------------ rigs
def test_shipped_rigs_load_and_match_the_issue():
    wbx = load_rig("cyberware_wbx")
    assert len(wbx.heads) == 4 and all(h.kind == "stripe" for h in wbx.heads)
    assert all(h.samples == 512 for h in wbx.heads)
    assert wbx.sweep.z_step == pytest.approx(0.002)
    assert wbx.volume.z_max - wbx.volume.z_min == pytest.approx(2.0)
    assert 2 * wbx.volume.radius == pytest.approx(1.2)
    # the four heads surround the subject: front, back and both sides
    pos = np.array([h.position for h in wbx.heads])
    assert (pos[:, 0] > 0).any() and (pos[:, 0] < 0).any() and (pos[:, 1] > 0).any() and (pos[:, 1] < 0).any()
    kin = load_rig("kinect_v1_front")
    (cam,) = kin.heads
    assert (cam.width, cam.height) == (640, 480) and kin.noise.model == "nguyen2012"
    assert cam.position[1] < 0  # in front of the subject (who faces -y)
    for name in ("wbx_single_head", "front_back"):
        assert 1 <= len(load_rig(name).heads) < 4


def _rig_data():
    import tomllib

    return tomllib.loads((RIGS_DIR / "cyberware_wbx.toml").read_text())


@pytest.mark.parametrize("edit, needle", [
    (lambda d: d.update(colour="red"), "colour: unknown key"),
    (lambda d: d["physics"].update(shadows=True), "physics.shadows: unknown key"),
    (lambda d: d["head"][0].update(samples=-512), "head[0].samples: -512 must be a positive integer"),
    (lambda d: d["sweep"].update(z_step=-0.002), "sweep.z_step: -0.002 must be > 0"),
    (lambda d: d["sweep"].update(z_step=0), "sweep.z_step: 0.0 must be > 0"),
    (lambda d: d["noise"].update(model="gauss"), "noise.model: 'gauss' (allowed: laser, nguyen2012)"),
    (lambda d: d["head"][1].update(kind="lidar"), "head[1].kind: 'lidar' (allowed: stripe, camera)"),
    (lambda d: d["physics"].update(dropout="yes"), "physics.dropout: 'yes' must be true or false"),
    (lambda d: d["head"][0].update(position=[1.0]), "head[0].position"),
])
def test_bad_rig_is_one_line_error_naming_file_and_key(edit, needle):
    d = _rig_data()
    edit(d)
    with pytest.raises(RigError) as exc:
        rig_from_dict(d, source="rigs/bad.toml")
    msg = str(exc.value)
    assert msg.startswith("rigs/bad.toml: ") and needle in msg and "\n" not in msg


def test_unknown_key_lists_allowed_keys():
    d = _rig_data()
    d["volume"]["diameter"] = 1.2
    with pytest.raises(RigError, match=r"allowed: radius, z_max, z_min"):
        rig_from_dict(d, source="x.toml")


def test_unknown_rig_name_and_bad_toml(tmp_path):
    with pytest.raises(RigError, match="unknown rig 'nope'.*cyberware_wbx"):
        load_rig("nope")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [unclosed\n")
    with pytest.raises(RigError, match="bad.toml: not valid TOML"):
        load_rig(bad)


# ----------------------------------------------------------------------- bad meshes
def test_scan_mesh_rejects_bad_arrays(wbx):
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]])
    with pytest.raises(InputError, match="NaN"):
        scan_mesh(np.where(np.eye(3, dtype=bool), np.nan, V), [[0, 1, 2]], wbx)
    with pytest.raises(InputError, match="no triangle faces"):
        scan_mesh(V, np.zeros((0, 3), int), wbx)
    with pytest.raises(InputError, match="every head is switched off"):
        scan_mesh(V, [[0, 1, 2]], replace(wbx, heads=tuple(replace(h, enabled=False) for h in wbx.heads)))


def _run_cli(args):
    from typer.testing import CliRunner

    from scape_sim.cli import app

    return CliRunner().invoke(app, args)


def test_cli_bad_inputs_are_one_line_errors(tmp_path):
    good = tmp_path / "tri.ply"
    trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]]).export(good)
    # an ASCII OFF file with a NaN vertex
    off = tmp_path / "nanv.off"
    off.write_text("OFF\n3 1 0\n0 0 0\nnan 0 0\n0 1 0\n3 0 1 2\n")
    pts = tmp_path / "cloud.ply"
    trimesh.PointCloud(np.random.default_rng(0).random((10, 3))).export(pts)
    empty = tmp_path / "empty.obj"
    empty.write_text("")
    junk = tmp_path / "junk.ply"
    junk.write_bytes(b"\x00\x01 this is not a mesh" * 10)
    out = tmp_path / "out"
    for path, needle in ((off, "NaN"), (pts, "no faces"), (empty, "empty file"), (junk, "not a readable mesh"),
                         (tmp_path / "missing.ply", "file not found")):
        res = _run_cli(["scan", str(path), "--out", str(out)])
        assert res.exit_code == 2, res.output
        lines = [ln for ln in res.output.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], res.output
    res = _run_cli(["scan", str(good), "--out", str(out), "--rig", "nope"])
    assert res.exit_code == 2 and "unknown rig 'nope'" in res.output
    res = _run_cli(["scan", str(good), "--out", str(out), "--backend", "povray"])
    assert res.exit_code == 2 and "unknown backend 'povray'" in res.output
    res = _run_cli(["scan", str(good), "--out", str(out), "--up", "w"])
    assert res.exit_code == 2 and "allowed x, y, z" in res.output


# -------------------------------------------------------------------- the WBX scan
def test_wbx_scan_is_a_plausible_scan(wbx_scan, person):
    scan, truth = wbx_scan
    n = scan.n_points
    assert n > 100_000
    assert scan.points.dtype == np.float64 and scan.head_id.dtype == np.uint8
    assert scan.confidence.dtype == np.float32 and (scan.confidence >= 0).all() and (scan.confidence <= 1).all()
    assert set(np.unique(scan.head_id)) == {0, 1, 2, 3}
    assert [g.shape for g in scan.range_grids] == [(1001, 512)] * 4
    assert sum(int(np.isfinite(g).sum()) for g in scan.range_grids) == n
    assert np.allclose(np.linalg.norm(scan.normals, axis=1), 1.0)
    assert truth.face_id.shape == (n,) and truth.bary.shape == (n, 3) and truth.gt_points.shape == (n, 3)
    assert scan.settings["backend"] in available_backends()
    # noisy points are near, not on, the GT surface (about 1 mm noise)
    err = np.linalg.norm(scan.points - truth.gt_points, axis=1)
    clean = truth.flags & (FLAG_OUTLIER | FLAG_MIXED) == 0
    assert 0.0003 < np.median(err[clean]) < 0.003
    # estimated normals are the scanner's, not GT: close to but not equal to the face normals
    ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", scan.normals, person.face_normals[truth.face_id]), -1, 1)))
    assert 1.0 < np.median(ang[clean]) < 20.0


def test_wbx_coverage_and_where_it_misses(wbx_scan, person):
    """>= 90 % of the GT surface is sampled; the misses are where a real WBX misses."""
    _, truth = wbx_scan
    assert truth.coverage >= 0.90
    fc = truth.face_coverage
    area, nrm, cen = person.area_faces, person.face_normals, person.triangles_center
    uncovered = (1.0 - fc) * area
    facing_up_down = np.abs(nrm[:, 2]) > 0.7                       # top of the head, soles, shoulders' tops
    under_arms = (np.abs(cen[:, 0]) > 0.1) & (np.abs(cen[:, 0]) < 0.35) & (cen[:, 2] > 0.95) & (cen[:, 2] < 1.4)
    crotch = (np.abs(cen[:, 0]) < 0.17) & (cen[:, 2] > 0.6) & (cen[:, 2] < 0.95)
    between_legs = (np.abs(cen[:, 0]) < 0.17) & (cen[:, 2] < 0.95) & (nrm[:, 0] * np.sign(cen[:, 0]) < -0.3)
    expected = facing_up_down | under_arms | crotch | between_legs
    assert uncovered[expected].sum() >= 0.95 * uncovered.sum()
    assert uncovered[under_arms].sum() > 0.2 * uncovered.sum()     # the armpits are the big hole
    soles = (cen[:, 2] < 0.001) & (nrm[:, 2] < -0.99)               # flat soles on the floor
    cap = (cen[:, 2] > 1.70) & (nrm[:, 2] > 0.98)                    # the crown, seen only at grazing angles
    share = lambda sel: (fc[sel] * area[sel]).sum() / area[sel].sum()  # noqa: E731
    assert share(soles) < 0.2 and share(cap) < 0.6
    # the flanks, front and back of torso and legs away from those places are fully seen
    open_side = ~expected & (np.abs(nrm[:, 2]) < 0.3)
    assert (1 - uncovered[open_side].sum() / area[open_side].sum()) > 0.99


def test_same_seed_same_scan_other_seed_other_noise(person, wbx):
    rig = wbx.with_heads(["left_front"])
    a, ta = scan_mesh(person.vertices, person.faces, rig, seed=7, compute_coverage=False)
    b, tb = scan_mesh(person.vertices, person.faces, rig, seed=7, compute_coverage=False)
    c, _ = scan_mesh(person.vertices, person.faces, rig, seed=8, compute_coverage=False)
    assert a.n_points == b.n_points
    assert np.array_equal(a.points, b.points) and np.array_equal(a.normals, b.normals)
    assert np.array_equal(a.confidence, b.confidence) and np.array_equal(ta.face_id, tb.face_id)
    assert not (a.n_points == c.n_points and np.array_equal(a.points, c.points))


# -------------------------------------------------------------- backends, no noise
def test_noise_free_samples_lie_on_the_gt_surface(person, wbx):
    scan, truth = scan_mesh(person.vertices, person.faces, wbx.noise_free(), seed=0, compute_coverage=False)
    tri = person.vertices[person.faces[truth.face_id]]
    on_face = np.einsum("ij,ijk->ik", truth.bary, tri)
    assert np.abs(scan.points - on_face).max() < 1e-6
    # and independently of the scanner's own bookkeeping: distance to the closest GT point
    sub = np.random.default_rng(0).choice(scan.n_points, 3000, replace=False)
    _, dist, _ = trimesh.proximity.closest_point(person, scan.points[sub])
    assert dist.max() < 1e-6


def test_every_backend_returns_the_same_samples(person, wbx):
    backends = available_backends()
    assert "embreex" in backends and "open3d" in backends
    # shadowing stays on: shadow rays must agree too. The profiles are offset by 0.3 mm so that
    # no laser plane runs exactly through a ring of the primitives' vertices (there, rays graze
    # along shared edges and Embree builds may legitimately disagree; see docs/scanner.md).
    rig = replace(wbx, sweep=replace(wbx.sweep, z_top=2.0 - 0.0003)).noise_free()
    scans = {b: scan_mesh(person.vertices, person.faces, rig, seed=0, backend=b, compute_coverage=False)[0]
             for b in backends}
    ref = scans[backends[0]]
    for b, s in scans.items():
        assert s.settings["backend"] == b
        for g0, g1 in zip(ref.range_grids, s.range_grids):
            assert np.array_equal(np.isfinite(g0), np.isfinite(g1)), f"{b}: voids differ"
            both = np.isfinite(g0)
            assert np.abs(g0[both].astype(np.float64) - g1[both]).max() < 1e-5, b
        assert np.abs(s.points - ref.points).max() < 1e-5


def test_backend_interface_and_fallback():
    box = trimesh.creation.box(extents=[1, 1, 1])
    o = np.array([[0, -5, 0.1], [0, -5, 3.0]])
    d = np.array([[0, 2, 0], [0, 1, 0.0]])  # not unit: normalised by cast
    for name in available_backends():
        be = make_backend(name, box.vertices, box.faces)
        t, f, uv = be.cast(o, d)
        assert t[0] == pytest.approx(4.5, abs=1e-6) and f[0] >= 0 and np.isfinite(uv[0]).all()
        assert t[1] == np.inf and f[1] == -1 and np.isnan(uv[1]).all()
        occ = be.occluded(np.array([[0, -5, 0.1], [0, -5, 0.1]]), np.array([[0, 5, 0.1], [0, -1, 0.1]]))
        assert occ.tolist() == [True, False]
    with pytest.raises(InputError, match="unknown backend"):
        make_backend("povray", box.vertices, box.faces)


def test_scan_that_hits_nothing_is_an_empty_scan_on_every_backend(tmp_path):
    # (an empty ray batch would crash Dr.Jit uncatchably: the backends never send one)
    box = trimesh.creation.box(extents=[0.1, 0.1, 0.1]).apply_translation([5, 5, 1])
    for name in available_backends():
        for rig in ("cyberware_wbx", "kinect_v1_front"):
            s, t = scan_mesh(box.vertices, box.faces, load_rig(rig), backend=name)
            assert s.n_points == 0 and t.coverage == 0.0
        s.save(tmp_path / f"{name}.ply")
        assert Scan.load(tmp_path / f"{name}.ply").n_points == 0


def test_backend_fallback_chain_and_safe_probe(monkeypatch):
    from scape_sim.scanner import backends as B
    from scape_sim.scanner import variants as V

    box = trimesh.creation.box(extents=[1, 1, 1])
    first = available_backends()[0]

    class Broken(B.Backend):
        name = first

        def __init__(self, V, F):
            raise RuntimeError("driver exploded")

    monkeypatch.setitem(B._CLASSES, first, Broken)
    be = make_backend(None, box.vertices, box.faces)  # default: falls through to the next one
    assert be.name == available_backends()[1]
    be = make_backend(first, box.vertices, box.faces, strict=False)
    assert be.name != first
    # a variant that cannot work is reported unavailable by the subprocess probe, not a crash here
    monkeypatch.setenv(V.NO_PROBE_CACHE_ENV, "1")  # really run it
    V.probe_mitsuba_variant.cache_clear()
    assert V.probe_mitsuba_variant("no_such_variant_rgb", timeout=60) is False
    assert "exited with" in V.probe_reason("no_such_variant_rgb")


@pytest.fixture
def fake_probe(monkeypatch):
    """probe_mitsuba_variant answering from a dict (variant -> passes), with a reason on failure."""
    from scape_sim.scanner import variants as V

    verdicts = {"cuda_ad_rgb": False, "llvm_ad_rgb": True, "scalar_rgb": True}
    monkeypatch.setattr(V, "probe_mitsuba_variant", lambda v, timeout=120.0: verdicts[v])
    monkeypatch.setattr(V, "probe_reason", lambda v: f"{v} says no")
    monkeypatch.setattr(V, "_mitsuba_installed", lambda: True)
    monkeypatch.delenv(V.VARIANT_ENV, raising=False)
    monkeypatch.delenv("SCAPE_NO_MITSUBA", raising=False)
    return verdicts


def test_mitsuba_variant_choice_option_env_auto(fake_probe, monkeypatch):
    from scape_sim.scanner import backends as B
    from scape_sim.scanner import variants as V

    monkeypatch.setattr(V, "_has_gpu", lambda: False)
    assert V.mitsuba_variant() == V.mitsuba_variant("auto") == "llvm_ad_rgb"
    monkeypatch.setattr(V, "_has_gpu", lambda: True)
    assert V.mitsuba_variant() == "llvm_ad_rgb"  # a GPU whose probe fails: the CPU variant
    fake_probe["cuda_ad_rgb"] = True
    assert V.mitsuba_variant() == "cuda_ad_rgb"
    # the environment variable decides when the option / scenario key says auto; an explicit one wins
    monkeypatch.setenv(V.VARIANT_ENV, "scalar_rgb")
    assert V.mitsuba_variant() == V.mitsuba_variant("auto") == "scalar_rgb"
    assert V.mitsuba_variant("llvm_ad_rgb") == "llvm_ad_rgb"
    assert B.default_backend_name() == "mitsuba"
    # an explicit variant that fails its probe is an InputError with the reason, never a fallback
    fake_probe["scalar_rgb"] = False
    for call in (lambda: V.mitsuba_variant(), lambda: B.default_backend_name(),
                 lambda: make_backend(None, *_tri(), strict=False)):
        with pytest.raises(InputError, match="variant 'scalar_rgb' does not work here: scalar_rgb says no"):
            call()
    assert make_backend("embreex", *_tri(), variant="scalar_rgb").name == "embreex"  # only Mitsuba's
    monkeypatch.setenv(V.VARIANT_ENV, "rgb_on_paper")
    with pytest.raises(InputError, match="SCAPE_MITSUBA_VARIANT 'rgb_on_paper'.*allowed: auto, cuda_ad_rgb"):
        V.mitsuba_variant()
    with pytest.raises(InputError, match="variant 'scalar_spectral' is not one"):
        V.mitsuba_variant("scalar_spectral")


def _tri():
    return np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]), np.array([[0, 1, 2]])


def test_scan_variant_option_and_scenario_key(tmp_path, fake_probe, monkeypatch):
    from scape_sim.config import ConfigError
    from scape_sim.scenario import load_scenario

    good = tmp_path / "tri.ply"
    trimesh.Trimesh(*_tri()).export(good)
    fake_probe["cuda_ad_rgb"] = False
    res = _run_cli(["scan", str(good), "--out", str(tmp_path / "o"), "--variant", "cuda_ad_rgb"])
    assert res.exit_code == 2 and "variant 'cuda_ad_rgb' does not work here: cuda_ad_rgb says no" in res.output
    res = _run_cli(["scan", str(good), "--out", str(tmp_path / "o"), "--variant", "gpu"])
    assert res.exit_code == 2 and "variant 'gpu' is not one" in res.output, res.output
    scn = tmp_path / "s.toml"
    scn.write_text('[scan]\nvariant = "scalar_rgb"\n')
    assert load_scenario(scn).scan.variant == "scalar_rgb"
    scn.write_text("[scan]\n")
    assert load_scenario(scn).scan.variant == "auto"
    scn.write_text('[scan]\nvariant = "cuda"\n')
    with pytest.raises(ConfigError, match="variant"):
        load_scenario(scn)


def test_scalar_variant_scans_a_tiny_rig_like_llvm():
    from scape_sim.scanner import variants as V

    if not (V.probe_mitsuba_variant("scalar_rgb") and V.probe_mitsuba_variant("llvm_ad_rgb")):
        pytest.skip("mitsuba scalar_rgb / llvm_ad_rgb unavailable here")
    box = trimesh.creation.box(extents=[0.3, 0.3, 0.6]).apply_translation([0, 0, 1.0])
    rig = load_rig("kinect_v1_front").with_fov(0.1).noise_free()  # about 3,000 rays
    scans = {v: scan_mesh(box.vertices, box.faces, rig, compute_coverage=False, variant=v)[0]
             for v in ("scalar_rgb", "llvm_ad_rgb")}
    for v, s in scans.items():
        assert s.settings["backend"] == "mitsuba" and s.settings["backend_variant"] == v
    assert scans["scalar_rgb"].n_points == scans["llvm_ad_rgb"].n_points > 1000
    assert np.abs(scans["scalar_rgb"].points - scans["llvm_ad_rgb"].points).max() < 1e-6


def test_probe_result_is_cached_on_disk_under_its_key(tmp_path, monkeypatch):
    import json

    from scape_sim.scanner import variants as V

    calls = []
    verdict = {"v": True}

    def run_probe(variant, timeout):
        calls.append(variant)
        return verdict["v"], "ok" if verdict["v"] else "exited with -6"

    monkeypatch.setattr(V, "_run_probe", run_probe)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv("SCAPE_NO_MITSUBA", raising=False)
    monkeypatch.delenv(V.NO_PROBE_CACHE_ENV, raising=False)
    lib = tmp_path / "libLLVM.so"
    lib.write_bytes(b"x" * 10)
    monkeypatch.setenv("DRJIT_LIBLLVM_PATH", str(lib))
    path = V.probe_cache_path()
    assert path == tmp_path / "cache" / "scape-testbed" / "mitsuba_probe.json"
    v = "test_only_rgb"  # a name of its own: the in-process cache never answers another test

    def probe():
        V.probe_mitsuba_variant.cache_clear()  # as in a fresh process
        return V.probe_mitsuba_variant(v)

    try:
        assert probe() is True and calls == [v] and path.exists()
        assert probe() is True and calls == [v]  # from the disk cache
        assert "cached" in V.probe_reason(v)
        lib.write_bytes(b"x" * 11)  # another libLLVM: probe again
        assert probe() is True and calls == [v] * 2
        verdict["v"] = False
        monkeypatch.setenv("DRJIT_LIBLLVM_PATH", str(tmp_path / "other.so"))
        assert probe() is False and calls == [v] * 3
        assert probe() is False and calls == [v] * 3  # a failure is reused too (it is keyed the same)
        entries = json.loads(path.read_text())["entries"]
        assert len(entries) == 1 and entries[0]["key"]["variant"] == v and entries[0]["ok"] is False
        path.write_text("{not json")  # corrupt: probe again and rewrite it
        verdict["v"] = True
        assert probe() is True and calls == [v] * 4 and json.loads(path.read_text())["entries"][0]["ok"]
        monkeypatch.setenv(V.NO_PROBE_CACHE_ENV, "1")
        assert probe() is True and calls == [v] * 5
        monkeypatch.delenv(V.NO_PROBE_CACHE_ENV)
        verdict["v"] = None  # a timeout says nothing about the variant: never cached
        monkeypatch.setenv("DRJIT_LIBLLVM_PATH", str(lib) + ".gone")
        assert probe() is False and probe() is False and calls == [v] * 7
    finally:
        V.probe_mitsuba_variant.cache_clear()


def test_default_backend_stops_at_the_first_that_works_and_the_cli_imports_light():
    import subprocess
    import sys

    code = ("import sys\n"
            "import scape_sim.cli\n"
            "assert 'trimesh' not in sys.modules and 'open3d' not in sys.modules, 'heavy CLI import'\n"
            "from scape_sim.scanner.backends import default_backend_name, mitsuba_variant\n"
            "name = default_backend_name()\n"
            "assert name != 'mitsuba' or 'open3d' not in sys.modules, 'open3d imported'\n"
            "print(name)\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=False)
    assert res.returncode == 0, res.stdout + res.stderr


def test_renderer_keeps_the_variant_the_scanner_set(monkeypatch):
    import sys
    import types

    from scape_sim import render

    monkeypatch.delenv("SCAPE_NO_MITSUBA", raising=False)
    monkeypatch.setattr(render, "mitsuba_llvm_available", lambda: True)
    fake = types.SimpleNamespace(variant=lambda: current)
    monkeypatch.setitem(sys.modules, "mitsuba", fake)
    for current, expected in (("cuda_ad_rgb", "cuda_ad_rgb"), ("llvm_ad_rgb", "llvm_ad_rgb"),
                              ("scalar_rgb", None), (None, "llvm_ad_rgb")):
        assert render.mitsuba_render_variant() == expected, current
    monkeypatch.setattr(render, "mitsuba_llvm_available", lambda: False)
    current = None
    assert render.mitsuba_render_variant() is None


# ------------------------------------------------------------------------ physics
def _slot_scene():
    """A back wall 1 m in front of the head with a deep, narrow horizontal slot in front of it,
    and a shelf (ledge) above a free patch of wall."""
    # (no face lies exactly in a laser plane: the profiles are at multiples of 2 mm)
    wall = _plate([0, 0.1, 1.0003], [0, -1, 0], w=1.0, h=1.0)
    slab_hi = trimesh.creation.box(extents=[0.6, 0.25, 0.1]).apply_translation([-0.2, -0.03, 1.0655])  # slot 1.0005-1.0155
    slab_lo = trimesh.creation.box(extents=[0.6, 0.25, 0.1]).apply_translation([-0.2, -0.03, 0.9505])
    ledge = trimesh.creation.box(extents=[0.3, 0.25, 0.02]).apply_translation([0.3, -0.03, 1.2005])
    return trimesh.util.concatenate([wall, slab_hi, slab_lo, ledge])


def _front_head_rig(**physics):
    rig = load_rig("front_back").with_heads(["front"])
    rig = replace(rig, volume=replace(rig.volume, radius=1.0))
    return _quiet(rig, **physics)


def test_triangulation_shadowing_removes_points_no_camera_sees():
    m = _slot_scene()
    off, t_off = scan_mesh(m.vertices, m.faces, _front_head_rig(triangulation_shadowing=False), compute_coverage=False)
    on, t_on = scan_mesh(m.vertices, m.faces, _front_head_rig(triangulation_shadowing=True), compute_coverage=False)
    assert on.n_points < off.n_points
    # independent visibility check of every shadow-free sample with embreex
    rig = _front_head_rig()
    head = rig.enabled_heads[0]
    be = make_backend("embreex", m.vertices, m.faces)
    P = t_off.gt_points
    seen = np.zeros((2, len(P)), bool)
    fn = m.face_normals[t_off.face_id]
    for k, dz in enumerate((head.baseline, -head.baseline)):
        # the camera of each sample's profile: laser height (grid row) +- baseline
        z_laser = rig.sweep.z_top - off.grid_index[:, 0] * rig.sweep.z_step
        cam = np.column_stack([np.full(len(P), head.position[0]), np.full(len(P), head.position[1]), z_laser + dz])
        seg = cam - P
        u = seg / np.linalg.norm(seg, axis=1, keepdims=True)
        front = np.einsum("ij,ij->i", seg, fn) > 0
        seen[k] = front & ~be.occluded(P + 1e-4 * u, cam)
    keep_expected = seen.any(axis=0)
    key = lambda s: set(map(tuple, s.grid_index.tolist()))  # noqa: E731
    assert key(on) == {tuple(g) for g, k in zip(off.grid_index.tolist(), keep_expected) if k}
    # the back wall inside the slot (z in 1.0..1.015, x < 0.1) is seen by the laser, by no camera
    in_slot = (off.points[:, 2] > 1.0) & (off.points[:, 2] < 1.015) & (off.points[:, 0] < 0.05) & (off.points[:, 1] > 0.09)
    assert in_slot.sum() > 50 and not keep_expected[in_slot].any()
    # just under the ledge only the lower camera sees the wall: kept, flagged single-camera
    one = (t_on.flags & FLAG_ONE_WITNESS) != 0
    under = (on.points[:, 0] > 0.2) & (on.points[:, 2] < 1.19) & (on.points[:, 2] > 1.1) & (on.points[:, 1] > 0.09)
    assert one[under].sum() > 50
    assert (on.confidence[one] < on.confidence[~one].max()).all()


def test_the_floor_blocks_the_cameras_below_it(person, wbx):
    rig = wbx.with_heads(["left_front"])
    b = rig.heads[0].baseline
    on, t_on = scan_mesh(person.vertices, person.faces, _quiet(rig, triangulation_shadowing=True, floor=True),
                         compute_coverage=False)
    off, t_off = scan_mesh(person.vertices, person.faces, _quiet(rig, triangulation_shadowing=True, floor=False),
                           compute_coverage=False)
    low_on = rig.sweep.z_top - on.grid_index[:, 0] * rig.sweep.z_step < b - 0.01     # lower camera under the floor
    low_off = rig.sweep.z_top - off.grid_index[:, 0] * rig.sweep.z_step < b - 0.01
    assert low_on.sum() > 1000
    assert ((t_on.flags[low_on] & FLAG_ONE_WITNESS) != 0).all()
    assert ((t_off.flags[low_off] & FLAG_ONE_WITNESS) != 0).mean() < 0.5
    assert on.n_points <= off.n_points


def test_dropout_grows_with_incidence():
    from scape_sim.scanner.physics import dropout_probability

    rig = _front_head_rig(dropout=True)
    ph = rig.physics
    th = np.array([0.0, 30.0, ph.dropout_start_deg, (ph.dropout_start_deg + ph.dropout_end_deg) / 2, ph.dropout_end_deg])
    pr = dropout_probability(th, ph)
    assert pr[0] == pytest.approx(ph.dropout_base) and pr[-1] == pytest.approx(1.0)
    assert np.all(np.diff(pr) >= 0) and pr[3] > pr[2]
    # a cylinder: returns vanish toward its grazing flanks
    cyl = trimesh.creation.cylinder(radius=0.3, height=0.4, sections=256).apply_translation([0, 0, 1.0])
    s0, t0 = scan_mesh(cyl.vertices, cyl.faces, _front_head_rig(dropout=False), compute_coverage=False)
    s1, t1 = scan_mesh(cyl.vertices, cyl.faces, rig, seed=1, compute_coverage=False)
    assert s1.n_points < s0.n_points
    lost = lambda a, b: 1 - b / max(a, 1)  # noqa: E731
    lo0, lo1 = (t0.incidence_deg < 40).sum(), (t1.incidence_deg < 40).sum()
    hi0, hi1 = (t0.incidence_deg > 70).sum(), (t1.incidence_deg > 70).sum()
    assert lost(lo0, lo1) < 0.01 < lost(hi0, hi1)


def test_laser_noise_matches_the_rig_sigma():
    """Range noise along the ray: std of (measured - true) / sigma(r, incidence) is 1 +- 10 %, 100k+ samples."""
    rig = _front_head_rig(range_noise=True)
    plate = _plate([0, -0.1, 1.0], [0, -1, 0], w=1.3, h=0.5)  # 1.0 m from the head
    scan, truth = scan_mesh(plate.vertices, plate.faces, rig, seed=3, compute_coverage=False)
    assert scan.n_points >= 100_000
    head_z = rig.sweep.z_top - scan.grid_index[:, 0] * rig.sweep.z_step
    origin = np.column_stack([np.zeros(scan.n_points), np.full(scan.n_points, -1.1), head_z])
    r_true = np.linalg.norm(truth.gt_points - origin, axis=1)
    r_meas = np.linalg.norm(scan.points - origin, axis=1)
    sigma = noise_mod.laser_sigma(r_true, np.cos(np.radians(truth.incidence_deg.astype(float))), rig.noise)
    z = (r_meas - r_true) / sigma
    assert abs(z.mean()) < 0.02
    assert 0.9 < z.std() < 1.1
    assert 0.0008 < sigma.mean() < 0.0013  # about 1 mm at 1 m: a laser scanner


def test_quantization_and_outliers_and_mixed_pixels(person):
    rig = _front_head_rig(quantization=True)
    plate = _plate([0, -0.1, 1.0], [0, -1, 0], w=0.6, h=0.2)
    s, _ = scan_mesh(plate.vertices, plate.faces, rig, compute_coverage=False)
    q = s.ranges().astype(np.float64) / rig.noise.quantization_step
    assert np.abs(q - np.round(q)).max() < 0.01
    rig = _front_head_rig(outliers=True, outlier_rate=0.01, mixed_pixels=True, mixed_pixel_prob=1.0)
    s, t = scan_mesh(person.vertices, person.faces, rig, compute_coverage=False)
    out = (t.flags & FLAG_OUTLIER) != 0
    assert 0.005 < out.mean() < 0.015
    err = np.linalg.norm(s.points - t.gt_points, axis=1)
    assert np.median(err[out]) > 0.05
    mixed = (t.flags & FLAG_MIXED) != 0
    assert mixed.sum() > 100
    assert np.median(err[mixed & ~out]) > 0.005  # floating between fore- and background
    assert np.median(err[~mixed & ~out]) < 1e-6


def test_out_of_volume_returns_are_voided():
    far_plate = _plate([0, 0.8, 1.0], [0, -1, 0], w=0.4, h=0.2)    # behind the 0.6 m volume radius
    tall = trimesh.creation.box(extents=[0.2, 0.2, 0.2]).apply_translation([0, 0, 2.15])  # above z_max = 2
    m = trimesh.util.concatenate([far_plate, tall])
    rig = load_rig("front_back").with_heads(["front"])
    rig = replace(rig, sweep=replace(rig.sweep, z_top=2.3))
    s_on, _ = scan_mesh(m.vertices, m.faces, _quiet(rig, out_of_volume_void=True), compute_coverage=False)
    s_off, _ = scan_mesh(m.vertices, m.faces, _quiet(rig, out_of_volume_void=False), compute_coverage=False)
    assert s_off.n_points > 1000
    assert s_on.n_points == 0 or (np.hypot(s_on.points[:, 0], s_on.points[:, 1]) <= 0.6).all()
    assert s_on.n_points < 0.01 * s_off.n_points


def test_kinect_noise_follows_nguyen_2012():
    rig = _quiet(load_rig("kinect_v1_front"), range_noise=True)
    plate = _plate([0, 0.0, 0.95], [0, -1, 0], w=1.6, h=1.4)  # fronto-parallel, z = 2.4 m
    s, t = scan_mesh(plate.vertices, plate.faces, rig, seed=5, compute_coverage=False)
    assert s.n_points >= 100_000
    cam = np.array(rig.heads[0].position)
    z_true = t.gt_points[:, 1] - cam[1]
    z_meas = s.points[:, 1] - cam[1]
    sig = noise_mod.nguyen_sigma_z(z_true, np.radians(t.incidence_deg.astype(float)))
    assert sig.mean() == pytest.approx(0.0012 + 0.0019 * (2.4 - 0.4) ** 2, rel=0.02)
    zz = (z_meas - z_true) / sig
    assert abs(zz.mean()) < 0.02 and 0.9 < zz.std() < 1.1
    # disparity quantization: depth steps of about z^2 / (f b) / 8 at 2.4 m
    rq = _quiet(load_rig("kinect_v1_front"), quantization=True)
    sq, tq = scan_mesh(plate.vertices, plate.faces, rq, compute_coverage=False)
    levels = np.unique(np.round(sq.points[:, 1] - cam[1], 6))
    step = 2.4 ** 2 / (580 * 0.075) / 8
    assert len(levels) <= 3 and np.abs(levels - 2.4).max() <= step
    # the extra term above 60 degrees
    assert noise_mod.nguyen_sigma_z(np.array([1.0]), np.radians([70.0]))[0] > noise_mod.nguyen_sigma_z(
        np.array([1.0]), np.radians([50.0]))[0]


def test_kinect_partial_view(person):
    s, t = scan_mesh(person.vertices, person.faces, load_rig("kinect_v1_front"), seed=0)
    assert 0.25 < t.coverage < 0.6          # one view sees less than half of a body
    assert (s.points[:, 1] < 0.05).mean() > 0.95  # only the front (-y) side
    assert s.range_grids[0].shape == (480, 640)


# -------------------------------------------------------------- occlusion controls
def test_heads_off_fov_and_occluders_reduce_coverage(person, wbx, wbx_scan):
    _, full = wbx_scan
    V, F = person.vertices, person.faces
    two, t_two = scan_mesh(V, F, wbx.with_heads(["left_front", "right_front"]), seed=0)
    assert set(np.unique(two.head_id)) == {0, 1} and two.head_names == ("left_front", "right_front")
    assert t_two.coverage < full.coverage - 0.2
    narrow, t_narrow = scan_mesh(V, F, wbx.with_fov(0.3), seed=0)
    assert narrow.range_grids[0].shape == (1001, round(512 * 0.3))
    assert t_narrow.coverage < full.coverage - 0.05   # the arms leave the field of view
    pole = Occluder(kind="pole", center=(0.0, -0.35, 1.0), radius=0.05, height=2.0)
    box = Occluder(kind="box", center=(0.35, 0.35, 1.2), size=(0.1, 0.1, 0.4))
    occ, t_occ = scan_mesh(V, F, wbx, seed=0, occluders=[pole, box])
    assert t_occ.coverage < full.coverage - 0.005
    on_occ = (t_occ.flags & FLAG_OCCLUDER) != 0
    assert on_occ.sum() > 1000 and (t_occ.face_id[on_occ] == -1).all() and (t_occ.face_id[~on_occ] >= 0).all()
    with pytest.raises(RigError, match="unknown head"):
        wbx.with_heads(["top"])
    with pytest.raises(RigError, match="fov"):
        wbx.with_fov(0.0)


# ------------------------------------------------------------------- scan I/O
def test_scan_save_load_roundtrip_and_conversions(tmp_path, wbx_scan):
    scan, truth = wbx_scan
    ply = tmp_path / "s.ply"
    scan.save(ply)
    truth.save(truth_path(ply))
    assert (tmp_path / "s.json").exists() and truth_path(ply).name == "s.truth.npz"
    back = Scan.load(ply)
    assert np.array_equal(back.points, scan.points) and np.array_equal(back.head_id, scan.head_id)
    assert np.allclose(back.normals, scan.normals) and np.array_equal(back.confidence, scan.confidence)
    assert back.head_names == scan.head_names and back.rig_name == "cyberware_wbx"
    for g0, g1 in zip(scan.range_grids, back.range_grids):
        assert np.array_equal(g0, g1, equal_nan=True)
    assert back.settings["backend"] == scan.settings["backend"] and back.settings["rig"]["name"] == "cyberware_wbx"
    assert np.array_equal(back.transform, scan.transform)
    tb = ScanTruth.load(truth_path(ply))
    assert np.array_equal(tb.face_id, truth.face_id) and tb.coverage == truth.coverage
    o3 = back.to_open3d()
    assert len(o3.points) == scan.n_points and o3.has_normals()
    tm = back.to_trimesh()
    assert isinstance(tm, trimesh.PointCloud) and len(tm.vertices) == scan.n_points
    # saving twice gives the same bytes
    scan.save(tmp_path / "t.ply")
    assert (tmp_path / "t.ply").read_bytes() == ply.read_bytes()


def test_scape_core_scan_does_not_import_scape_sim():
    src = (REPO / "scape_core" / "io" / "scan.py").read_text()
    assert "scape_sim" not in src.replace("must not import scape_sim", "")


# ----------------------------------------------------------- placement and CLI
def test_placement_puts_a_y_up_mesh_in_the_world_frame(person):
    # the same person exported y-up (facing +z) and moved away from the origin
    R = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0.0]])  # world -> y-up
    Vy = person.vertices @ R.T + np.array([3.0, -1.0, 7.0])
    Vz, _ = place_mesh(person.vertices, up="z")  # the world-frame person, bbox-centred
    lo, hi = Vz.min(axis=0), Vz.max(axis=0)
    assert abs(lo[2]) < 1e-12 and np.allclose((lo[:2] + hi[:2]) / 2, 0) and np.abs(Vz - person.vertices).max() < 0.05
    Vw, T = place_mesh(Vy, up="y")
    assert np.allclose(Vw, Vz, atol=1e-9)
    assert T.shape == (4, 4) and np.allclose(T[:3, :3] @ R, np.eye(3))
    assert np.allclose(Vy @ T[:3, :3].T + T[:3, 3], Vw)
    Vx, _ = place_mesh(person.vertices[:, [2, 0, 1]], up="x")
    assert np.allclose(Vx, Vz, atol=1e-9)
    with pytest.raises(InputError, match="allowed x, y, z"):
        place_mesh(person.vertices, up="w")


def test_cli_scans_a_folder_in_another_convention(tmp_path, person):
    src = tmp_path / "in"
    src.mkdir()
    R = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0.0]])
    trimesh.Trimesh(person.vertices @ R.T + [1, 2, 3], person.faces).export(src / "a.obj")
    trimesh.Trimesh(person.vertices @ R.T, person.faces).export(src / "b.ply")
    out = tmp_path / "out"
    res = _run_cli(["scan", str(src), "--rig", "wbx_single_head", "--out", str(out), "--up", "y", "--seed", "3"])
    assert res.exit_code == 0, res.output
    for name in ("a", "b"):
        s = Scan.load(out / f"{name}.ply")
        t = ScanTruth.load(out / f"{name}.truth.npz")
        assert s.n_points == len(t.face_id) > 10_000 and s.rig_name == "wbx_single_head"
        assert s.settings["seed"] == 3 and s.points[:, 2].min() > -0.01
        assert not np.allclose(s.transform, np.eye(4))
    # placement removed the offset: the same samples (OBJ text rounding may flip a grazing one)
    a, b = Scan.load(out / "a.ply"), Scan.load(out / "b.ply")
    ga, gb = a.range_grids[0], b.range_grids[0]
    both = np.isfinite(ga) & np.isfinite(gb)
    assert (np.isfinite(ga) != np.isfinite(gb)).sum() <= 1e-3 * both.sum()
    d = np.abs(ga[both].astype(float) - gb[both])
    assert np.median(d) == 0 and d.max() < 1.5e-4  # at most one 0.1 mm quantization step


@pytest.mark.slow
def test_wbx_scan_of_the_template_body():
    subjects = pytest.importorskip("scape_sim.subjects")
    if not hasattr(subjects, "template_body"):
        pytest.skip("scape_sim.subjects.template_body not available")
    V, F = subjects.template_body()
    rig = load_rig("cyberware_wbx")
    scan, truth = scan_mesh(V, F, rig, seed=0)
    assert truth.coverage >= 0.90
    assert scan.n_points > 200_000
    # backends agree on the real body too, up to the rare ray that runs exactly along an edge
    scans = [scan_mesh(V, F, rig.noise_free(), backend=b, compute_coverage=False)[0] for b in available_backends()]
    for s in scans[1:]:
        diff = sum(int((np.isfinite(a) != np.isfinite(b)).sum()) for a, b in zip(scans[0].range_grids, s.range_grids))
        assert diff <= 1e-4 * scans[0].n_points
        for a, b in zip(scans[0].range_grids, s.range_grids):
            both = np.isfinite(a) & np.isfinite(b)
            assert np.abs(a[both].astype(float) - b[both]).max() < 1e-5


def test_cli_heading_turns_the_mesh_and_the_truth_follows(tmp_path, person):
    """``scape scan --heading 90`` turns the person a quarter about z before placement: the scan's
    transform (GT frame -> scan frame) holds the turn, the scan differs from heading 0, and the GT
    vertices mapped by the transform, at the truth's faces and barycentrics, lie on the scan points."""
    from scape_sim.markers import apply_transform
    from scape_sim.scanner.placement import heading_rotation

    src = tmp_path / "p.ply"
    person.export(src)
    V = np.asarray(person.vertices, float)
    F = np.asarray(person.faces)
    scans = {}
    for deg in (0, 90):
        out = tmp_path / f"h{deg}"
        res = _run_cli(["scan", str(src), "--rig", "kinect_v1_front", "--out", str(out), "--heading", str(deg),
                        "--noise-free", "--no-coverage"])
        assert res.exit_code == 0, res.output
        s, t = Scan.load(out / "p.ply"), ScanTruth.load(out / "p.truth.npz")
        assert np.allclose(s.transform[:3, :3], heading_rotation(deg), atol=1e-12)
        on = t.face_id >= 0
        Vs = apply_transform(V, s.transform)
        P = np.einsum("nk,nkd->nd", t.bary[on], Vs[F[t.face_id[on]]])
        assert np.abs(P - t.gt_points[on]).max() < 1e-5
        assert np.median(np.linalg.norm(P - s.points[on], axis=1)) < 2e-3      # noise-free: quantization only
        scans[deg] = s
    assert np.allclose(heading_rotation(90) @ [0, -1, 0], [1, 0, 0])             # facing -y turns to face +x
    assert scans[0].n_points != scans[90].n_points
    res = _run_cli(["scan", str(src), "--out", str(tmp_path / "bad"), "--heading", "400"])
    assert res.exit_code == 2 and "--heading: expected a finite number >= -360 and <= 360" in res.output
