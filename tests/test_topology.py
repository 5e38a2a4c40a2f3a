"""Registered meshes as real data sets ship them: the same vertices in the same order, each
triangulated its own way, are learned from with the template's faces; a different vertex order
is refused, naming the file."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import trimesh

from scape_core.errors import InputError
from scape_core.geometry.mesh import edge_ratio_spread
from scape_core.io.mesh import save_ply
from scape_core.model.registered_meshes import load_registered_meshes, same_topology


def _sphere():
    m = trimesh.creation.icosphere(subdivisions=3)
    return np.asarray(m.vertices) * [0.3, 0.2, 0.9], np.asarray(m.faces, np.int64)


def _flip_edges(V, F, fraction, seed):
    """F with the shared edge of a ``fraction`` of disjoint adjacent face pairs flipped."""
    m = trimesh.Trimesh(V, F, process=False)
    rng = np.random.default_rng(seed)
    F2, used = F.copy(), np.zeros(len(F), bool)
    order = rng.permutation(len(m.face_adjacency))
    for k in order[: int(fraction * len(order))]:
        f1, f2 = m.face_adjacency[k]
        if used[f1] or used[f2]:
            continue
        a, b = m.face_adjacency_edges[k]
        c, d = m.face_adjacency_unshared[k]
        F2[f1], F2[f2] = (c, d, a), (d, c, b)
        used[[f1, f2]] = True
    return F2


def test_retriangulated_meshes_with_the_template_vertex_order_are_learned_with_its_faces(tmp_path, caplog):
    X, F = _sphere()
    rng = np.random.default_rng(0)
    for i in range(3):
        # another pose and scale, vertices slid along the surface a little, a third of the faces re-cut
        V = X * (1.0 + 0.015 * i) + rng.normal(0, 0.002, X.shape)
        Fi = F if i == 0 else _flip_edges(V, F, 0.35, i)
        assert i == 0 or (Fi != F).any(axis=1).mean() > 0.2
        save_ply(tmp_path / f"pose_{i:03d}.ply", V, Fi)
    with caplog.at_level(logging.INFO, logger="scape_core.model.registered_meshes"):
        X2, F2, Ys, names = load_registered_meshes(tmp_path)
    assert np.array_equal(F2, F) and Ys.shape == (3, len(X), 3)
    assert "2 of 2 meshes are triangulated differently" in caplog.text


def test_a_mesh_whose_vertex_order_differs_is_refused_naming_it(tmp_path):
    X, F = _sphere()
    perm = np.random.default_rng(1).permutation(len(X))
    inv = np.argsort(perm)
    save_ply(tmp_path / "a.ply", X, F)
    save_ply(tmp_path / "b.ply", X[perm], inv[F])        # the same surface, vertices listed in another order
    with pytest.raises(InputError, match=r"b\.ply: its faces differ .* and so does its vertex order"):
        load_registered_meshes(tmp_path)


def test_the_order_check_measures_chords_not_stretch():
    X, F = _sphere()
    V = X * 1000.0                                          # millimetres: the check is scale-free
    med, p95 = edge_ratio_spread(X, F, V, _flip_edges(V, F, 0.5, 3))
    assert 0.5 < med < 1.5 and p95 < 2.5
    perm = np.random.default_rng(2).permutation(len(X))
    med, p95 = edge_ratio_spread(X, F, V[perm], np.argsort(perm)[F])
    assert med > 5
    assert same_topology(X, F, V, F) is True
    assert same_topology(X, F, V, _flip_edges(V, F, 0.5, 3)) is False


def test_the_order_check_compares_each_edge_with_itself():
    """A body's edges vary in length (short on the face and hands, long on the legs): a re-cut mesh
    of such a surface, in the template's order, passes however long its long edges are."""
    m = trimesh.creation.icosphere(subdivisions=3)
    X = np.asarray(m.vertices)
    F = np.asarray(m.faces, np.int64)
    z = X[:, 2]
    X[:, :2] *= np.where(z > 0, 1.0, 0.15)[:, None]          # a thin lower half: short edges there
    X[:, 2] = np.where(z > 0, 6 * z, z)                       # a long upper half: long edges there
    V = 1.1 * X
    FV = _flip_edges(V, F, 0.3, 1)
    med, p95 = edge_ratio_spread(X, F, V, FV)
    assert 0.5 < med < 1.5 and p95 < 2.5
    assert same_topology(X, F, V, FV) is False                # accepted, with the template's faces
