"""Meshes as a registration leaves them (scape_sim.perturb): the spreads the defaults make, the
vertex order kept, determinism, and the pose-model loader accepting a folder of them."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import trimesh

from scape_core.io.mesh import save_ply
from scape_core.model.registered_meshes import load_registered_meshes
from scape_sim.perturb import (
    NONE,
    RIGID_ONLY,
    RegistrationPerturbation,
    edge_ratio_percentiles,
    perturb_registration,
    surface_area,
)

#: the band the default sliding must land in on the simulated body (measured: about 0.70 / 1.43)
P5_BAND, P95_BAND = (0.65, 0.82), (1.30, 1.60)


def _ellipsoid():
    m = trimesh.creation.icosphere(subdivisions=4)
    return np.asarray(m.vertices) * [0.3, 0.2, 0.9], np.asarray(m.faces, np.int64)


@pytest.fixture(scope="module")
def body():
    from scape_sim.subjects import template_body

    return template_body()


def test_default_sliding_gives_the_measured_edge_ratio_spread_on_the_body(body):
    V, F = body
    V1, _ = perturb_registration(V, F, 1)
    V2, _ = perturb_registration(V, F, 2)
    p5, p95 = edge_ratio_percentiles(V1, V2, F)
    assert P5_BAND[0] < p5 < P5_BAND[1] and P95_BAND[0] < p95 < P95_BAND[1], (p5, p95)
    # without sliding the spread is only the two scales
    R1, _ = perturb_registration(V, F, 1, RIGID_ONLY)
    R2, _ = perturb_registration(V, F, 2, RIGID_ONLY)
    lo, hi = edge_ratio_percentiles(R1, R2, F)
    assert 0.95 < lo <= hi < 1.05


def test_area_sd_follows_the_scale_knob():
    V, F = _ellipsoid()
    a0 = surface_area(V, F)
    rel = [surface_area(*perturb_registration(V, F, k, RIGID_ONLY)) / a0 for k in range(60)]
    assert 0.009 < np.std(rel) < 0.018          # target 1.3 % (2 x scale_sigma 0.0065)
    assert abs(np.mean(rel) - 1) < 0.006


def test_vertex_order_kept_and_faces_recut_by_the_fraction():
    V, F = _ellipsoid()
    s = replace(NONE, slide_sigma=0.004, retriangulate_fraction=0.3)
    V2, F2 = perturb_registration(V, F, 5, s)
    d = np.linalg.norm(V2 - V, axis=1)
    assert d.max() < 5 * s.slide_sigma and np.sqrt(np.mean(d ** 2)) == pytest.approx(s.slide_sigma, rel=0.2)
    # back on the surface (reprojected): distance to the input mesh ~ 0
    _, dist, _ = trimesh.proximity.closest_point(trimesh.Trimesh(V, F, process=False), V2)
    assert dist.max() < 1e-9
    changed = (F2 != F).any(axis=1).mean()
    assert 0.25 < changed < 0.35
    # a clean mesh: no degenerate or duplicate faces, no duplicate edges, every vertex used
    assert (np.linalg.norm(np.cross(V2[F2[:, 1]] - V2[F2[:, 0]], V2[F2[:, 2]] - V2[F2[:, 0]]), axis=1) > 0).all()
    assert len(np.unique(np.sort(F2, axis=1), axis=0)) == len(F2)
    m2 = trimesh.Trimesh(V2, F2, process=False)
    assert m2.is_watertight and m2.is_winding_consistent and len(np.unique(F2)) == len(V)
    assert surface_area(V2, F2) == pytest.approx(surface_area(V, F), rel=0.01)


def test_rigid_parts_are_a_similarity_and_x_up():
    V, F = _ellipsoid()                                      # tallest along z (0.9 m)
    V2, F2 = perturb_registration(V, F, 7, RIGID_ONLY)
    assert np.array_equal(F2, F)
    ext = np.ptp(V2, axis=0)
    assert ext.argmax() == 0                                 # now x up
    D1 = np.linalg.norm(V[:, None] - V[None, ::50], axis=2)
    D2 = np.linalg.norm(V2[:, None] - V2[None, ::50], axis=2)
    s = D2.sum() / D1.sum()
    assert np.allclose(D2, s * D1, atol=1e-9) and abs(s - 1) < 0.05
    assert np.linalg.norm(V2.mean(axis=0)) > 0.05            # moved off the origin (range 2 m)


def test_deterministic_for_a_seed_and_different_across_seeds():
    V, F = _ellipsoid()
    a = perturb_registration(V, F, np.random.default_rng(3))
    b = perturb_registration(V, F, np.random.default_rng(3))
    c = perturb_registration(V, F, np.random.default_rng(4))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.allclose(a[0], c[0]) and not np.array_equal(a[1], c[1])
    V0, F0 = perturb_registration(V, F, 1, NONE)
    assert np.allclose(V0, V) and np.array_equal(F0, F)


def test_bad_knobs_are_refused():
    with pytest.raises(ValueError, match="retriangulate_fraction"):
        RegistrationPerturbation(retriangulate_fraction=1.5)
    with pytest.raises(ValueError, match="up_axis"):
        RegistrationPerturbation(up_axis="y")
    with pytest.raises(ValueError, match="slide_sigma"):
        RegistrationPerturbation(slide_sigma=-1.0)


def test_the_loader_reads_a_folder_of_perturbed_meshes_with_the_templates_faces(tmp_path):
    V, F = _ellipsoid()
    rng = np.random.default_rng(0)
    meshes = [perturb_registration(V * (1 + 0.02 * i), F, rng, replace(RegistrationPerturbation(), slide_sigma=0.004))
              for i in range(4)]
    for i, (Vi, Fi) in enumerate(meshes):
        save_ply(tmp_path / f"pose_{i:03d}.ply", Vi, Fi)
    _, F2, Ys, names = load_registered_meshes(tmp_path)
    assert np.array_equal(F2, meshes[0][1]) and not np.array_equal(F2, F)     # the (perturbed) template's faces
    assert np.allclose(Ys, np.stack([m[0] for m in meshes])) and names[0] == "pose_000.ply"
