"""Outward normals for scans given without them (scape_core.normals)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from scape_core.geometry.normals import convexity_vote, estimate_oriented_normals, view_direction
from tests.test_shape_model import small_models


@pytest.fixture(scope="module")
def body():
    sm = small_models()
    return trimesh.Trimesh(sm["poses"][3], sm["F"], process=False)


def _surface_sample(mesh, n, noise, seed=0):
    """n points on the mesh with Gaussian noise (m per axis) and the true outward normals."""
    P, fid = trimesh.sample.sample_surface(mesh, n, seed=seed)
    rng = np.random.default_rng(seed)
    return P + rng.normal(scale=noise, size=P.shape), np.asarray(mesh.face_normals)[fid]


def _front_view(mesh, n, noise, cam, seed=0):
    """The sampled points a camera at ``cam`` sees (first ray hit), with their true normals."""
    P, n_true = _surface_sample(mesh, n, 0.0, seed)
    d = P - cam
    dist = np.linalg.norm(d, axis=1)
    loc, ray, _ = mesh.ray.intersects_location(np.tile(cam, (len(P), 1)), d / dist[:, None], multiple_hits=False)
    hit = np.full(len(P), np.inf)
    hit[ray] = np.linalg.norm(loc - cam, axis=1)
    vis = np.abs(hit - dist) < 2e-3
    rng = np.random.default_rng(seed + 1)
    return P[vis] + rng.normal(scale=noise, size=(int(vis.sum()), 3)), n_true[vis]


def test_an_all_around_bare_scan_gets_outward_normals(body):
    P, n_true = _surface_sample(body, 60000, 0.002)
    assert view_direction(P) is None                      # seen from around, not one layer
    N = estimate_oriented_normals(P)
    assert np.allclose(np.linalg.norm(N, axis=1), 1.0)
    agree = np.einsum("ij,ij->i", N, n_true) > 0
    assert agree.mean() > 0.97, agree.mean()
    # the shape's vote: outward normals of a body point away from their neighbours
    assert convexity_vote(P, n_true) > 0 > convexity_vote(P, -n_true)


def test_a_single_view_bare_scan_faces_its_sensor_whichever_side_it_is_on(body):
    c = body.vertices.mean(0)
    for side in (-1.0, 1.0):
        cam = c + np.array([0.0, side * 2.5, 0.0])
        P, n_true = _front_view(body, 80000, 0.003, cam)
        d = view_direction(P)
        assert d is not None and abs(d[1]) > 0.9, d       # the camera's axis
        N = estimate_oriented_normals(P)
        agree = np.einsum("ij,ij->i", N, n_true) > 0
        assert agree.mean() > 0.95, (side, agree.mean())


def test_a_given_sensor_position_decides_the_side(body):
    P, _ = _surface_sample(body, 20000, 0.002)
    s = body.vertices.mean(0) + np.array([0.0, -2.5, 0.0])
    N = estimate_oriented_normals(P, sensor=s)
    assert (np.einsum("ij,ij->i", N, s - P) >= 0).all()
    N2 = estimate_oriented_normals(P, sensor=-s)
    assert (np.einsum("ij,ij->i", N2, -s - P) >= 0).all()
    assert np.allclose(np.abs(np.einsum("ij,ij->i", N, N2)), 1.0)   # the same planes, turned


def test_a_sparse_or_tiny_cloud_still_gets_outward_normals(body):
    # 5000 points on a 1.7 m body, about 2 cm apart (measured 94 % on the right side; 60k: > 97 %)
    P, n_true = _surface_sample(body, 5000, 0.0, seed=3)
    N = estimate_oriented_normals(P)
    assert np.mean(np.einsum("ij,ij->i", N, n_true) > 0) > 0.9
    # a handful of points on a cap of a 1 m sphere: one side for all, outward (+z)
    rng = np.random.default_rng(1)
    a, t = rng.uniform(0, 2 * np.pi, 15), rng.uniform(0, np.radians(15), 15)
    cap = np.column_stack([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)])
    N = estimate_oriented_normals(cap)
    assert (N[:, 2] > 0.9).all(), N
