"""The scanner's Dr.Jit per-hit path (scape_sim/scanner/drjit_hits.py) against the numpy reference.

Both paths run on the same Mitsuba backend (so the primary rays and the faces they hit are the
same); the scans must agree sample for sample. Skipped where Mitsuba has no JIT variant here
(llvm_ad_rgb / cuda_ad_rgb), as the other Mitsuba tests are.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import trimesh

from scape_core.errors import InputError
from scape_sim.scanner import Occluder, build_scene, load_rig, make_backend, scan_mesh
from scape_sim.scanner import noise as noise_mod
from scape_sim.scanner.truth import FLAG_MIXED, FLAG_OCCLUDER, FLAG_ONE_WITNESS, FLAG_OUTLIER


def _jit_variant():
    from scape_sim.scanner.variants import mitsuba_variant

    try:
        v = mitsuba_variant()
    except InputError:
        return None
    return v if v in ("llvm_ad_rgb", "cuda_ad_rgb") else None


needs_jit = pytest.mark.skipif(_jit_variant() is None, reason="no Mitsuba JIT variant (llvm_ad_rgb / cuda_ad_rgb) here")


@pytest.fixture(scope="module")
def body() -> trimesh.Trimesh:
    """A small standing figure: torso capsule, head sphere, two leg capsules, a box on the floor."""
    parts = [
        trimesh.creation.capsule(height=0.5, radius=0.16, count=[16, 16]).apply_translation([0, 0, 1.1]),
        trimesh.creation.icosphere(subdivisions=2, radius=0.1).apply_translation([0, 0, 1.55]),
        trimesh.creation.capsule(height=0.7, radius=0.07, count=[12, 12]).apply_translation([0.1, 0, 0.45]),
        trimesh.creation.capsule(height=0.7, radius=0.07, count=[12, 12]).apply_translation([-0.1, 0, 0.45]),
        trimesh.creation.box(extents=[0.3, 0.2, 0.05]).apply_translation([0, -0.05, 0.025]),
    ]
    return trimesh.util.concatenate(parts)


def _small_wbx(**physics):
    """The WBX at a coarse grid (201 profiles x 128 samples a head), every effect on; the mixed
    pixels and outliers frequent enough to be seen on a small scan."""
    rig = load_rig("cyberware_wbx")
    rig = replace(rig, sweep=replace(rig.sweep, z_step=0.01), heads=tuple(replace(h, samples=128) for h in rig.heads))
    ph = dict(mixed_pixel_prob=0.5, outlier_rate=0.01)
    ph.update(physics)
    return replace(rig, physics=replace(rig.physics, **ph))


def _both(V, F, rig, seed=3, **kw):
    SV, SF = build_scene(V, F, tuple(rig.occluders) + tuple(kw.get("occluders", ())))
    be = make_backend("mitsuba", SV, SF)
    out = {p: scan_mesh(V, F, rig, seed=seed, backend=be, compute_coverage=False, per_hit=p, **kw)
           for p in ("drjit", "numpy")}
    return out["drjit"], out["numpy"]


def _assert_agree(a, b, max_void_diff=0.0):
    """Scans (scan, truth) a and b agree: hit/void pattern (up to a share ``max_void_diff`` of
    grazing rays), then on the common samples ranges, points, normals, confidence and truth."""
    (sa, ta), (sb, tb) = a, b
    n_diff = sum(int((np.isfinite(x) != np.isfinite(y)).sum()) for x, y in zip(sa.range_grids, sb.range_grids))
    assert n_diff <= max_void_diff * max(sa.n_points, 1)
    for x, y in zip(sa.range_grids, sb.range_grids):
        both = np.isfinite(x) & np.isfinite(y)
        assert np.abs(x[both].astype(np.float64) - y[both]).max(initial=0.0) <= 1e-6
    key_a = sa.head_id.astype(np.int64) * 2**32 + sa.grid_index[:, 0].astype(np.int64) * 2**16 + sa.grid_index[:, 1]
    key_b = sb.head_id.astype(np.int64) * 2**32 + sb.grid_index[:, 0].astype(np.int64) * 2**16 + sb.grid_index[:, 1]
    common, ia, ib = np.intersect1d(key_a, key_b, return_indices=True)
    assert len(common) >= (1 - max_void_diff) * max(sa.n_points, sb.n_points)
    assert np.abs(sa.points[ia] - sb.points[ib]).max(initial=0.0) < 1e-9
    dots = np.einsum("ij,ij->i", sa.normals[ia], sb.normals[ib])
    assert np.all(dots > np.cos(1e-4)), "normals differ by more than 0.1 mrad"
    assert np.abs(sa.confidence[ia] - sb.confidence[ib]).max(initial=0.0) < 1e-5
    assert np.array_equal(ta.face_id[ia], tb.face_id[ib])
    assert np.array_equal(ta.flags[ia], tb.flags[ib])
    assert np.abs(ta.gt_points[ia] - tb.gt_points[ib]).max(initial=0.0) < 1e-9
    assert np.abs(ta.bary[ia] - tb.bary[ib]).max(initial=0.0) < 1e-9
    assert np.abs(ta.incidence_deg[ia] - tb.incidence_deg[ib]).max(initial=0.0) < 1e-3
    return ia, ib


# ------------------------------------------------------------------------------ hash
@needs_jit
def test_drjit_hash_draws_the_same_uniforms_as_numpy_bit_for_bit():
    import mitsuba as mi

    from scape_sim.scanner.drjit_kernels import DrTypes, dr_cell_normals, dr_cell_uniforms

    make_backend("mitsuba", *build_scene(*_tri(), ()))  # sets the variant
    T = DrTypes(mi)
    rng = np.random.default_rng(0)
    head = rng.integers(0, 6, 20_000)
    cell = rng.integers(0, 4_000_000, 20_000)
    for seed in (0, 1, 12345):
        key = noise_mod.sample_key(seed)
        kd = T.dr.opaque(T.U64, key)
        for stream in (0, 4, 5, 6, 7, 1001, 1006):
            u = dr_cell_uniforms(T, kd, T.U32(head.astype(np.uint32)), T.U32(cell.astype(np.uint32)), stream)
            assert np.array_equal(u.numpy(), noise_mod.cell_uniforms(key, head, cell, stream)), (seed, stream)
        g = dr_cell_normals(T, kd, T.U32(head.astype(np.uint32)), T.U32(cell.astype(np.uint32)), 1)
        assert np.abs(g.numpy() - noise_mod.cell_normals(key, head, cell, 1)).max() < 1e-13


def _tri():
    return np.array([[0, 0, 1.0], [1, 0, 1.0], [0, 1, 1.0]]), np.array([[0, 1, 2]])


# ------------------------------------------------------------------- path agreement
@needs_jit
def test_drjit_and_numpy_per_hit_paths_give_the_same_wbx_scan(body):
    rig = _small_wbx()
    a, b = _both(body.vertices, body.faces, rig)
    assert a[0].settings["per_hit"] == "drjit" and b[0].settings["per_hit"] == "numpy"
    assert a[0].settings["backend"] == b[0].settings["backend"] == "mitsuba"
    assert a[0].n_points > 10_000
    _assert_agree(a, b, max_void_diff=1e-3)
    flags = a[1].flags
    for f in (FLAG_MIXED, FLAG_OUTLIER, FLAG_ONE_WITNESS):  # every effect shows up, and agrees
        assert (flags & f).any(), f
    for k in ("n_primary_rays", "n_cast_rays", "n_shadow_rays", "n_points"):
        assert abs(a[0].settings[k] - b[0].settings[k]) <= 1e-3 * b[0].settings[k] + 2, k


@needs_jit
def test_drjit_path_agrees_with_occluders_floor_and_effects_off(body):
    rig = _small_wbx().with_occluders([Occluder(kind="pole", center=(0.35, -0.35, 1.0), radius=0.03)])
    a, b = _both(body.vertices, body.faces, rig, seed=11)
    _assert_agree(a, b, max_void_diff=1e-3)
    assert (a[1].flags & FLAG_OCCLUDER).any() and (a[1].face_id[(a[1].flags & FLAG_OCCLUDER) > 0] == -1).all()
    quiet = _small_wbx(triangulation_shadowing=False, dropout=False, mixed_pixels=False, outliers=False,
                       out_of_volume_void=False, floor=False)
    quiet = replace(quiet, noise=replace(quiet.noise, range_noise=False, quantization=False))
    a, b = _both(body.vertices, body.faces, quiet)
    _assert_agree(a, b)
    assert a[0].settings["n_shadow_rays"] == 0
    # noise off: the returns lie on the GT surface
    assert np.abs(a[0].points - a[1].gt_points).max() < 1e-9


@needs_jit
def test_drjit_path_agrees_on_a_depth_camera_and_a_mixed_rig(body):
    kin = load_rig("kinect_v1_front").with_fov(0.3)
    a, b = _both(body.vertices, body.faces, kin, seed=2)
    assert a[0].n_points > 1000
    _assert_agree(a, b, max_void_diff=1e-3)
    # stripe and camera heads together, both noise models
    wbx = _small_wbx()
    mixed = replace(wbx, heads=(wbx.heads[0],) + kin.heads)
    for model in ("nguyen2012", "laser"):
        rig = replace(mixed, noise=replace(kin.noise if model == "nguyen2012" else wbx.noise, model=model))
        a, b = _both(body.vertices, body.faces, rig, seed=4)
        assert set(np.unique(a[0].head_id)) == {0, 1}
        _assert_agree(a, b, max_void_diff=1e-3)


@needs_jit
def test_drjit_path_seeds_and_empty_scans(body):
    rig = _small_wbx()
    SV, SF = build_scene(body.vertices, body.faces, ())
    be = make_backend("mitsuba", SV, SF)
    s1, _ = scan_mesh(body.vertices, body.faces, rig, seed=7, backend=be, compute_coverage=False)
    s2, _ = scan_mesh(body.vertices, body.faces, rig, seed=7, backend=be, compute_coverage=False)
    s3, _ = scan_mesh(body.vertices, body.faces, rig, seed=8, backend=be, compute_coverage=False)
    assert s1.settings["per_hit"] == "drjit"  # auto on a JIT Mitsuba variant
    assert np.array_equal(s1.points, s2.points) and np.array_equal(s1.normals, s2.normals)
    assert not (s1.n_points == s3.n_points and np.array_equal(s1.points, s3.points))
    # nothing in the rays' way; hits that are all voided (outside the scan volume); no head sees
    far = trimesh.creation.box(extents=[0.1, 0.1, 0.1]).apply_translation([5, 5, 1])
    outside = trimesh.creation.box(extents=[0.05, 0.05, 1.0]).apply_translation([0.9, 0.0, 1.0])
    for m in (far, outside):
        s, t = scan_mesh(m.vertices, m.faces, _small_wbx(outliers=False), per_hit="drjit", compute_coverage=True)
        assert s.n_points == 0 and t.coverage == 0.0 and len(t.face_id) == 0
        assert [g.shape for g in s.range_grids] == [(201, 128)] * 4 and all(np.isnan(g).all() for g in s.range_grids)


def test_per_hit_option_is_checked_and_recorded(body):
    tri = _tri()
    msg = r"per_hit 'gpu' is not one the scanner supports \(allowed: auto, drjit, numpy\)"
    with pytest.raises(InputError, match=msg):
        scan_mesh(*tri, load_rig("wbx_single_head"), per_hit="gpu")
    from scape_sim.scanner import available_backends

    other = [b for b in available_backends() if b != "mitsuba"]
    if other:
        with pytest.raises(InputError, match="per_hit 'drjit' needs the mitsuba backend"):
            scan_mesh(*tri, load_rig("wbx_single_head"), backend=other[0], per_hit="drjit")
        s, _ = scan_mesh(body.vertices, body.faces, _small_wbx(), backend=other[0], compute_coverage=False)
        assert s.settings["per_hit"] == "numpy"


def test_per_hit_cli_option_and_scenario_key(tmp_path):
    from typer.testing import CliRunner

    from scape_sim.cli import app
    from scape_sim.config import ConfigError
    from scape_sim.scenario import load_scenario

    good = tmp_path / "tri.ply"
    trimesh.Trimesh(*_tri()).export(good)
    res = CliRunner().invoke(app, ["scan", str(good), "--out", str(tmp_path / "o"), "--per-hit", "gpu"])
    assert res.exit_code == 2 and "per_hit 'gpu' is not one the scanner supports" in res.output, res.output
    assert not (tmp_path / "o").exists()                     # refused before any work
    res = CliRunner().invoke(app, ["scan", str(good), "--out", str(tmp_path / "o"), "--per-hit", "numpy",
                                   "--rig", "wbx_single_head", "--no-coverage", "--no-place"])
    assert res.exit_code == 0, res.output
    import json
    assert json.loads((tmp_path / "o" / "tri.json").read_text())["settings"]["per_hit"] == "numpy"
    scn = tmp_path / "s.toml"
    scn.write_text('[scan]\nper_hit = "numpy"\n')
    assert load_scenario(scn).scan.per_hit == "numpy"
    scn.write_text("[scan]\n")
    assert load_scenario(scn).scan.per_hit == "auto"
    scn.write_text('[scan]\nper_hit = "gpu"\n')
    with pytest.raises(ConfigError, match="per_hit"):
        load_scenario(scn)
