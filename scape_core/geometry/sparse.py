"""Sparse symmetric positive definite solvers: one CHOLMOD probe, one factorisation routine.

CHOLMOD (scikit-sparse, optional) when importable, else ``scipy.sparse.linalg.splu``.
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


def factorize(A: sp.spmatrix, backend: str = "auto",
               symbolic: Any = None) -> tuple[Callable[[np.ndarray], np.ndarray], str]:
    """Factor a sparse SPD matrix; return (solve(B) for B (n, r), backend name). ``symbolic``:
    a CHOLMOD symbolic factorization (``sksparse.cholmod.analyze``) of a matrix with A's sparsity
    pattern, reused instead of a new fill-reducing ordering (CHOLMOD only; the same factor)."""
    A = sp.csc_matrix(A)
    if backend not in ("auto", "cholmod", "splu"):
        raise ValueError(f"backend must be auto, cholmod or splu, got {backend!r}")
    if backend in ("auto", "cholmod") and HAVE_CHOLMOD:
        fac = symbolic.cholesky(A) if symbolic is not None else _cholmod_cholesky(A)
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
                self._factor = _cholmod_cholesky(A)
            else:
                self._factor.cholesky_inplace(A)
        else:
            self._factor = splu(A, permc_spec="MMD_AT_PLUS_A")
        self.n_factor += 1

    def solve(self, b: np.ndarray) -> np.ndarray:
        if self.backend == "cholmod":
            return self._factor(b)
        return self._factor.solve(b)
