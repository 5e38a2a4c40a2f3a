"""Template: closed, manifold, hole-filled, the requested size, close to the surface it came from;
marker files: round trip and validation; simulated clicks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scape_core.errors import InputError
from scape_core.io.markers import read_markers, validate_markers, write_markers
from scape_core.registration.template import build_template, mesh_checks, template_from_mesh
from tests.test_registration import samples, small_body


def test_template_from_holey_scan_is_closed_and_close():
    V, F = small_body()
    P, N = samples(V, F, n=60000, seed=0, noise=0.0005)
    top = P[:, 2] > np.percentile(P[:, 2], 97)         # a hole at the top of the head
    soles = N[:, 2] < -0.8                              # and under the feet
    keep = ~(top | soles)
    steps = []
    r = build_template(P[keep], N[keep], n_vertices=1500, depth=7, progress=lambda *a: steps.append(a))
    assert [(d, t) for d, t, _ in steps] == [(i, 4) for i in range(5)] and steps[-1][2] == "done"
    chk = mesh_checks(r.vertices, r.faces)
    assert chk["watertight"] and chk["edge_manifold"] and chk["components"] == 1
    assert abs(len(r.vertices) - 1500) < 0.05 * 1500
    import trimesh

    _, d, _ = trimesh.proximity.closest_point(trimesh.Trimesh(V, F, process=False), r.vertices)
    assert np.median(d) < 0.005
    # the top-of-head hole (the top 3 % of the points: a 10 cm cap) is closed by a dome that
    # recovers most of the missing height, not a flat membrane at the rim (68 % measured on an
    # AMD EPYC machine, over 70 % on the machine the test was written on)
    rim = P[keep][:, 2].max()
    assert r.vertices[:, 2].max() > rim + 0.6 * (V[:, 2].max() - rim)


def test_template_from_mesh_and_bad_input():
    V, F = small_body()
    r = template_from_mesh(V, F)
    assert r.vertices.shape == V.shape
    with pytest.raises(InputError):
        build_template(np.full((5000, 3), np.nan), None)
    with pytest.raises(InputError, match="at least"):
        build_template(V[:50], None)


def test_marker_json_round_trip(tmp_path):
    m = {"wrist_l": np.array([0.4, -0.03, 0.9]), "knee_r": np.array([-0.1, -0.05, 0.5])}
    p = tmp_path / "m.json"
    write_markers(p, m)
    back = read_markers(p)
    assert set(back) == set(m)
    for k in m:
        assert np.allclose(back[k], m[k])
    # a plain name -> [x, y, z] object is accepted too
    q = tmp_path / "plain.json"
    q.write_text(json.dumps({"navel": [0, -0.1, 1.0]}))
    assert np.allclose(read_markers(q)["navel"], [0, -0.1, 1.0])


@pytest.mark.parametrize("obj,msg", [
    ({"bad\x07name": [0, 0, 0]}, "bad marker name"),
    ({"a": [0, 0]}, r"\[x, y, z\]"),
    ({"a": ["x", 0, 0]}, r"\[x, y, z\]"),
    ({"a": [float("nan"), 0, 0]}, "NaN"),
    ({}, "no markers"),
    ([1, 2], "JSON object"),
    ({"a": [0, 0, 500.0]}, "metres"),
])
def test_marker_validation_errors(obj, msg):
    with pytest.raises(InputError, match=msg):
        validate_markers(obj)


def test_marker_file_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_markers(tmp_path / "none.json")
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        read_markers(p)


def test_simulated_clicks_noise_and_holes():
    from scape_sim.markers import click_markers

    V, F = small_body()
    P, _ = samples(V, F, n=40000, seed=2)
    lm = {"a": V[0], "b": V[100], "c": V[500], "d": V[1000], "far": V[0] + np.array([0, 0, 1.0])}
    c0 = click_markers(P, lm, click_noise=0.0, seed=0)
    assert "far" not in c0                          # a landmark in a hole is not clicked
    assert all(np.linalg.norm(c0[k] - lm[k]) < 0.01 for k in c0)
    c1 = click_markers(P, lm, click_noise=0.01, seed=0)
    c2 = click_markers(P, lm, click_noise=0.01, seed=0)
    assert all(np.array_equal(c1[k], c2[k]) for k in c1)          # seeded
    err = np.array([np.linalg.norm(c1[k] - lm[k]) for k in c1])
    assert 0.001 < err.mean() < 0.03
    with pytest.raises(InputError, match="could be clicked"):
        click_markers(P, {"far": lm["far"]}, min_markers=1)
