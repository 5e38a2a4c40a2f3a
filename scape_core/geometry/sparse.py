"""Sparse symmetric positive definite solvers: one CHOLMOD probe, one factorisation routine.

CHOLMOD (scikit-sparse, optional) when importable, else ``scipy.sparse.linalg.splu``.
CHOLMOD runs its simplicial (LDL') factorization for systems up to :data:`SIMPLICIAL_MAX`
unknowns: the mesh-sized, very sparse systems of this package factor and solve faster that way
than supernodally; above that CHOLMOD chooses.
:func:`factorize` factors a matrix once for many back-substitutions (the deformation solver);
:class:`SparseSPD` keeps one factor and refactors it in place for a matrix with the same
sparsity pattern (the registration's ICP iterations).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from scape_core.errors import InputError

try:  # CHOLMOD (scikit-sparse); optional
    from sksparse.cholmod import analyze as cholmod_analyze  # type: ignore
    from sksparse.cholmod import cholesky as _cholmod_cholesky  # type: ignore

    HAVE_CHOLMOD = True
except Exception:  # pragma: no cover - depends on the environment
    _cholmod_cholesky = cholmod_analyze = None
    HAVE_CHOLMOD = False

#: Unknowns up to which CHOLMOD is asked for its simplicial factorization (above: its own choice).
SIMPLICIAL_MAX = 300_000


def cholmod_mode(n: int) -> str:
    """The CHOLMOD factorization mode for an (n, n) system: "simplicial" up to
    :data:`SIMPLICIAL_MAX` unknowns, else "auto"."""
    return "simplicial" if n <= SIMPLICIAL_MAX else "auto"


def cholmod_symbolic(A: sp.spmatrix) -> Any:
    """CHOLMOD's symbolic factorization (fill-reducing ordering) of A's pattern, in the mode of
    :func:`cholmod_mode`, for :func:`factorize`'s ``symbolic``. Needs scikit-sparse."""
    if not HAVE_CHOLMOD:
        raise InputError("CHOLMOD is not available (pip install scikit-sparse==0.4.16)")
    return cholmod_analyze(sp.csc_matrix(A), mode=cholmod_mode(A.shape[0]))


def factorize(A: sp.spmatrix, backend: str = "auto",
               symbolic: Any = None) -> tuple[Callable[[np.ndarray], np.ndarray], str]:
    """Factor a sparse SPD matrix; return (solve(B) for B (n, r), backend name). ``symbolic``:
    a CHOLMOD symbolic factorization (:func:`cholmod_symbolic`) of a matrix with A's sparsity
    pattern, reused instead of a new fill-reducing ordering (CHOLMOD only; the same factor)."""
    A = sp.csc_matrix(A)
    if backend not in ("auto", "cholmod", "splu"):
        raise ValueError(f"backend must be auto, cholmod or splu, got {backend!r}")
    if backend in ("auto", "cholmod") and HAVE_CHOLMOD:
        fac = symbolic.cholesky(A) if symbolic is not None else _cholmod_cholesky(A, mode=cholmod_mode(A.shape[0]))
        return (lambda B: fac(B)), "cholmod"
    if backend == "cholmod":
        raise InputError("backend 'cholmod' requested but scikit-sparse is not importable "
                         "(pip install scikit-sparse==0.4.16)")
    lu = splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    return (lambda B: lu.solve(np.ascontiguousarray(B))), "splu"


class SparseSPD:
    """Factor a symmetric positive definite sparse matrix; refactor with the same pattern.

    CHOLMOD (scikit-sparse) when importable: symbolic analysis once, numeric refactor per
    call to :meth:`refactor`. Otherwise ``scipy.sparse.linalg.splu``.
    """

    def __init__(self, A: sp.spmatrix, backend: str | None = None):
        self.backend = backend or ("cholmod" if HAVE_CHOLMOD else "splu")
        self.n_factor = 0
        self._factor = None
        self.refactor(A)

    def refactor(self, A: sp.spmatrix) -> None:
        A = sp.csc_matrix(A)
        if self.backend == "cholmod":
            if self._factor is None:
                self._factor = _cholmod_cholesky(A, mode=cholmod_mode(A.shape[0]))
            else:
                self._factor.cholesky_inplace(A)
        else:
            self._factor = splu(A, permc_spec="MMD_AT_PLUS_A")
        self.n_factor += 1

    def solve(self, b: np.ndarray) -> np.ndarray:
        if self.backend == "cholmod":
            return self._factor(b)
        return self._factor.solve(b)


class TripletPattern:
    """A sparse matrix assembled from (row, col, value) triplets whose positions never change:
    the CSR structure and each triplet's slot in it (duplicates summed) are found once, so a
    matrix with new values is one ``bincount`` (no sort). For operators rebuilt with new weights
    on a fixed mesh (the registration's ARAP terms, rescaled and softened per pass).

    rows, cols (t,) int: the triplets' positions; ``shape``: the matrix's (rows, cols)."""

    def __init__(self, rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]):
        rows = np.asarray(rows, np.int64).ravel()
        cols = np.asarray(cols, np.int64).ravel()
        if rows.shape != cols.shape:
            raise ValueError(f"TripletPattern: {rows.shape} rows for {cols.shape} cols")
        self.shape = (int(shape[0]), int(shape[1]))
        keys, self._slot = np.unique(rows * self.shape[1] + cols, return_inverse=True)
        self.indices = keys % self.shape[1]
        self.indptr = np.searchsorted(keys // self.shape[1], np.arange(self.shape[0] + 1))
        self.n_triplets = len(rows)

    def matrix(self, values: np.ndarray) -> sp.csr_matrix:
        """The CSR matrix of the triplets with ``values`` (t,) (sorted indices)."""
        values = np.asarray(values, np.float64).ravel()
        if len(values) != self.n_triplets:
            raise ValueError(f"TripletPattern: {len(values)} values for {self.n_triplets} triplets")
        data = np.bincount(self._slot.ravel(), weights=values, minlength=len(self.indices))
        return sp.csr_matrix((data, self.indices, self.indptr), shape=self.shape)
