"""The sparse helpers of scape_core.geometry.sparse: fixed-pattern assembly and the factor modes."""

import numpy as np
import pytest
import scipy.sparse as sp

from scape_core.geometry.sparse import (
    HAVE_CHOLMOD,
    SIMPLICIAL_MAX,
    SparseSPD,
    SumPattern,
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


def test_sum_pattern_scatters_every_term():
    L = _spd(40, 3)
    rng = np.random.default_rng(4)
    B = sp.random(5, 40, density=0.1, random_state=5, format="csr")
    pat = SumPattern(L, sp.identity(40), B.T @ B)
    diag = pat.keys_positions(np.arange(40), np.arange(40))
    d = rng.random(40)
    data = 2.0 * pat.scatter(L) + pat.scatter(B.T @ sp.diags(np.arange(1.0, 6.0)) @ B)
    data[diag] += d
    want = 2.0 * L + B.T @ sp.diags(np.arange(1.0, 6.0)) @ B + sp.diags(d)
    A = pat.matrix(data)
    assert A.has_sorted_indices
    np.testing.assert_allclose(A.toarray(), want.toarray(), atol=1e-12)
    with pytest.raises(ValueError, match="outside the pattern"):
        SumPattern(sp.identity(4)).keys_positions(np.array([0]), np.array([3]))


def test_refactor_in_a_fixed_pattern_matches_a_fresh_factor():
    A = _spd(60, 6)
    pat = SumPattern(A, sp.identity(60))
    base = pat.scatter(A)
    diag = pat.keys_positions(np.arange(60), np.arange(60))
    f = SparseSPD(pat.matrix(base))
    b = np.random.default_rng(7).standard_normal((60, 3))
    for shift in (0.5, 2.0):
        data = base.copy()
        data[diag] += shift
        M = pat.matrix(data)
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
