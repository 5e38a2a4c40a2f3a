"""The sparse helpers of scape_core.geometry.sparse: fixed-pattern assembly and the factor modes."""

import numpy as np
import pytest
import scipy.sparse as sp

from scape_core.geometry.sparse import (
    HAVE_CHOLMOD,
    SIMPLICIAL_MAX,
    SparseSPD,
    TripletPattern,
    cholmod_mode,
    factorize,
)


def _spd(n: int, seed: int) -> sp.csc_matrix:
    rng = np.random.default_rng(seed)
    M = sp.random(n, n, density=0.05, random_state=seed, format="csr")
    return sp.csc_matrix(M @ M.T + sp.diags(1.0 + rng.random(n)))


def test_triplet_pattern_sums_duplicates_like_coo():
    rng = np.random.default_rng(0)
    rows = rng.integers(0, 30, 500)
    cols = rng.integers(0, 20, 500)
    pat = TripletPattern(rows, cols, (30, 20))
    for seed in (1, 2):
        vals = np.random.default_rng(seed).standard_normal(500)
        want = sp.coo_matrix((vals, (rows, cols)), shape=(30, 20)).toarray()
        got = pat.matrix(vals)
        assert got.has_sorted_indices
        np.testing.assert_allclose(got.toarray(), want, atol=1e-12)
    with pytest.raises(ValueError, match="values for"):
        pat.matrix(np.ones(3))


def test_triplet_pattern_of_a_sum_is_the_sum():
    """The registration's system: a Laplacian's edge triplets, the diagonal and marker triplets in
    one pattern; the symmetric sum's CSR arrays serve as its CSC ones."""
    rng = np.random.default_rng(4)
    n, E = 40, 90
    i, j = rng.integers(0, n, E), rng.integers(0, n, E)
    keep = i != j
    i, j = i[keep], j[keep]
    rm, cm = rng.integers(0, n, 12), rng.integers(0, n, 12)
    rows = np.concatenate([i, j, i, j, np.arange(n), rm, cm])
    cols = np.concatenate([i, j, j, i, np.arange(n), cm, rm])
    pat = TripletPattern(rows, cols, (n, n))
    w, d, m = rng.random(len(i)), rng.random(n), rng.random(12)
    A = pat.matrix(np.concatenate([w, w, -w, -w, d, m, m])).T.tocsc()
    want = sp.coo_matrix((np.concatenate([w, w, -w, -w, d, m, m]), (rows, cols)), shape=(n, n)).toarray()
    np.testing.assert_allclose(A.toarray(), want, atol=1e-12)
    np.testing.assert_allclose(want, want.T, atol=1e-12)


def test_refactor_in_a_fixed_pattern_matches_a_fresh_factor():
    A = _spd(60, 6)
    C = sp.coo_matrix(A)
    pat = TripletPattern(np.r_[C.row, np.arange(60)], np.r_[C.col, np.arange(60)], (60, 60))
    f = SparseSPD(pat.matrix(np.r_[C.data, np.zeros(60)]).T.tocsc())
    b = np.random.default_rng(7).standard_normal((60, 3))
    for shift in (0.5, 2.0):
        M = pat.matrix(np.r_[C.data, np.full(60, shift)]).T.tocsc()
        f.refactor(M)
        fresh, _ = factorize(M)
        np.testing.assert_allclose(f.solve(b), fresh(b), atol=1e-10)
        np.testing.assert_allclose(M @ f.solve(b), b, atol=1e-8)
    assert f.n_factor == 3


def test_cholmod_mode_by_size():
    assert cholmod_mode(1000) == "simplicial"
    assert cholmod_mode(SIMPLICIAL_MAX) == "simplicial"
    assert cholmod_mode(SIMPLICIAL_MAX + 1) == "auto"
    if HAVE_CHOLMOD:
        solve, name = factorize(_spd(50, 8))
        assert name == "cholmod"
