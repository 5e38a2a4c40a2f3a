"""Correlated Correspondence: loopy BP finds the joint optimum; CC markers land near the truth."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from scape_core.registration.config import CCConfig, CCSampling
from scape_core.registration.correspondence import (
    _greedy_vertex_cover,
    _loopy_bp,
    correlated_correspondence,
)
from scape_core.registration.prepared import PreparedTemplate
from scape_core.geometry.pointcloud import farthest_point_sampling
from scape_core.errors import InputError
from scape_core.registration.markers import MarkerPairs
from tests.test_registration import deform, marker_vertices, samples, small_body


def test_loopy_bp_exact_on_a_tree():
    rng = np.random.default_rng(0)
    k, C = 5, 4
    U = rng.uniform(0, 3, (k, C))
    edges = np.array([[0, 1], [1, 2], [1, 3], [3, 4]])
    Pw = rng.uniform(0, 3, (len(edges), C, C))
    _, lab, _ = _loopy_bp(U, edges, Pw, iterations=50, damping=0.0)

    def energy(l):
        return U[np.arange(k), l].sum() + sum(Pw[e, l[a], l[b]] for e, (a, b) in enumerate(edges))

    best = min(itertools.product(range(C), repeat=k), key=lambda l: energy(np.array(l)))
    assert np.isclose(energy(lab), energy(np.array(best)))


def test_pairwise_terms_change_the_answer():
    # unaries prefer label 0 for node 1 weakly; a strong pairwise term prefers agreement with node 0 (label 1)
    U = np.array([[5.0, 0.0], [0.0, 0.5]])
    Pw = np.array([[[0.0, 10.0], [10.0, 0.0]]])
    _, lab, _ = _loopy_bp(U, np.array([[0, 1]]), Pw, 20, 0.0)
    assert list(lab) == [1, 1]


def test_fps_spreads_points():
    X = np.random.default_rng(1).uniform(size=(2000, 3))
    idx = farthest_point_sampling(X, 50, seed=0)
    assert len(set(idx.tolist())) == 50
    from scipy.spatial.distance import pdist

    assert pdist(X[idx]).min() > 0.05


@pytest.fixture(scope="module")
def cc_case():
    V, F = small_body()
    X = deform(V)
    P, N = samples(X, F, n=80000, seed=11)
    ids = marker_vertices(V, 8, seed=3)
    hand = MarkerPairs.from_vertices(F, ids, X[ids])
    return V, F, X, P, N, hand


def test_cc_markers_are_accurate(cc_case):
    V, F, X, P, N, hand = cc_case
    r = correlated_correspondence(V, F, P, N, hand, CCConfig(sampling=CCSampling(n_nodes=150, seed=0)))
    assert len(r.node_vertices) == 150
    assert r.accepted.sum() >= 60
    err = np.linalg.norm(r.labels_xyz - X[r.node_vertices], axis=1)[r.accepted]
    assert np.median(err) < 0.02
    assert (err > 0.05).mean() < 0.15
    assert len(r.markers) == r.accepted.sum()
    assert r.diagnostics["bp_iterations"] >= 1


def test_cc_on_a_prepared_scan_uses_its_points_and_tree(cc_case):
    """Given a :class:`PreparedScan` (as ``register_scan`` passes it) CC labels and snaps onto
    its averaged points, with the same accuracy as on the raw scan."""
    from scape_core.registration.config import RegistrationConfig
    from scape_core.registration.scan_input import prepare_scan

    V, F, X, P, N, hand = cc_case
    scan = prepare_scan(P, N, RegistrationConfig())
    assert len(scan.points) < len(P)
    r = correlated_correspondence(V, F, scan, None, hand, CCConfig(sampling=CCSampling(n_nodes=150, seed=0)))
    assert r.accepted.sum() >= 60
    d, _ = scan.tree.query(r.labels_xyz)
    assert d.max() == 0.0                                  # every label is one of the prepared points
    err = np.linalg.norm(r.labels_xyz - X[r.node_vertices], axis=1)[r.accepted]
    assert np.median(err) < 0.02
    assert (err > 0.05).mean() < 0.15


def test_cc_needs_hand_markers(cc_case):
    V, F, X, P, N, hand = cc_case
    two = MarkerPairs(hand.faces[:2], hand.bary[:2], hand.targets[:2], hand.weights[:2], hand.names[:2])
    with pytest.raises(InputError, match="at least 3 hand markers"):
        correlated_correspondence(V, F, P, N, two)


def test_greedy_vertex_cover_covers_every_edge():
    rng = np.random.default_rng(4)
    edges = np.unique(np.sort(rng.integers(0, 40, (150, 2)), axis=1), axis=0)
    edges = edges[edges[:, 0] != edges[:, 1]]
    cover = _greedy_vertex_cover(edges, 40)
    assert (cover[edges[:, 0]] | cover[edges[:, 1]]).all()
    assert cover.sum() < 40
    star = np.array([[0, i] for i in range(1, 10)])               # a star: its centre covers it
    assert np.flatnonzero(_greedy_vertex_cover(star, 10)).tolist() == [0]


def test_cc_template_side_is_kept_on_the_prepared_template(cc_case):
    V, F, X, P, N, hand = cc_case
    pt = PreparedTemplate(V, F)
    cfg = CCConfig(sampling=CCSampling(n_nodes=120, seed=0))
    r1 = correlated_correspondence(V, F, P, N, hand, cfg, template=pt)
    assert len(pt.cc_sides) == 1
    (nodes, Dt), = pt.cc_sides.values()
    n_rows = len(pt.geodesic_rows)
    r2 = correlated_correspondence(V, F, P, N, hand, cfg, template=pt)      # kept template side: same answer
    assert len(pt.cc_sides) == 1 and len(pt.geodesic_rows) == n_rows
    assert pt.cc_sides[(120, 0, cfg.unary.descriptor_radius)][0] is nodes and r2.node_vertices is nodes
    assert np.array_equal(r1.labels_xyz, r2.labels_xyz) and np.array_equal(r1.accepted, r2.accepted)
    # another knob set is a new entry on the same object, not a stale hit
    r5 = correlated_correspondence(V, F, P, N, hand, cfg.updated("sampling", n_nodes=100), template=pt)
    assert len(pt.cc_sides) == 2 and r5.diagnostics["n_nodes"] == 100
    # another template (the same mesh, scaled) is another object; the first refuses it
    pt3 = PreparedTemplate(V * 1.02, F)
    r3 = correlated_correspondence(V * 1.02, F, P, N, hand, cfg, template=pt3)
    assert len(pt3.cc_sides) == 1 and r3.diagnostics["n_nodes"] == 120
    with pytest.raises(InputError, match="prepared template"):
        correlated_correspondence(V * 1.02, F, P, N, hand, cfg, template=pt)
    r4 = correlated_correspondence(V, F, P, N, hand, cfg)      # no template: recomputed from scratch, same answer
    assert np.array_equal(r1.labels_xyz, r4.labels_xyz)


def test_candidate_geodesics_in_chunks_equal_one_undirected_search():
    """The pairwise term's scan geodesics, found DIJKSTRA_CHUNK sources at a time over the
    symmetric k-NN graph as directed searches, equal one undirected search from all sources
    gathered at once (the truncation beyond the limit included)."""
    from scipy.sparse.csgraph import dijkstra

    from scape_core.registration import correspondence as corr
    from scape_core.geometry.pointcloud import knn_graph
    from scape_core.registration.correspondence import _candidate_geodesics

    Q = np.random.default_rng(5).uniform(size=(900, 3)) * [0.3, 0.3, 0.05]
    G = knn_graph(Q, 8, 0.1)
    sources = np.random.default_rng(6).choice(900, 300, replace=False)
    rows = np.random.default_rng(7).integers(0, 300, (400, 4))
    cols = np.random.default_rng(8).integers(0, 900, (400, 4))
    limit = 0.15
    D = dijkstra(G, directed=False, indices=sources, limit=limit)
    expect = D[rows[:, :, None], cols[:, None, :]]
    assert np.isinf(expect).any() and np.isfinite(expect).any()
    assert corr.DIJKSTRA_CHUNK < len(sources)                  # several chunks, the last one partial
    assert np.array_equal(_candidate_geodesics(G, sources, limit, rows, cols), expect)
