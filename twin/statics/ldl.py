"""Sparse symmetric LDL' factorisations of one model's tangents, on one fixed sparsity pattern.

Every tangent of a corotational model has the same pattern (the pieces' dofs do not change), so
the pattern is built once (:class:`Pattern`: the assembled matrix's CSC arrays and where each
piece entry goes) and each tangent only sums its values into it. The factorisation is QDLDL's
(the ``qdldl`` package, from the OSQP project): an LDL' with an AMD ordering and no pivoting,
whose numeric refactorisation on a known pattern skips the ordering and the symbolic analysis
that SciPy's SuperLU repeats every time; and its D gives the inertia (the count of negative
eigenvalues, Sylvester's law) that the stability checks need, where SuperLU gives it only when
it happened to pivot on the diagonal (``tests/test_twin_ldl.py`` checks solves and inertia
against dense ones).

A factorisation lives in a QDLDL solver of a small pool (:class:`Factors`): it keeps its solver
for as long as it is referenced (a load-path point, a warm start's cache), and the solver goes
back to the pool when it is dropped, so that no live factorisation is overwritten by a later one.
"""

from __future__ import annotations

import weakref

import numpy as np
import qdldl
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

F64 = NDArray[np.float64]


class Pattern:
    """The CSC pattern (n x n) of matrices assembled from the entries ``(rows, cols)``
    (duplicates summed), and the position of each entry in it."""

    def __init__(self, rows: NDArray[np.int64], cols: NDArray[np.int64], n: int):
        self.n = n
        lin = np.asarray(cols, dtype=np.int64) * n + np.asarray(rows, dtype=np.int64)
        uniq, self.position = np.unique(lin, return_inverse=True)
        self.indices = (uniq % n).astype(np.int32)
        self.indptr = np.searchsorted(uniq // n, np.arange(n + 1)).astype(np.int32)
        diag = np.searchsorted(uniq, np.arange(n, dtype=np.int64) * (n + 1))
        if not np.array_equal(uniq[np.minimum(diag, len(uniq) - 1)], np.arange(n, dtype=np.int64) * (n + 1)):
            raise ValueError("the tangent pattern lacks a diagonal entry (a dof no piece touches)")
        self.diagonal = diag
        self.nnz = len(uniq)
        rows_u, cols_u = uniq % n, uniq // n
        self.upper_entries = rows_u <= cols_u  # (column order is kept: still CSC)
        self.upper_indices = self.indices[self.upper_entries]
        self.upper_indptr = np.searchsorted(cols_u[self.upper_entries], np.arange(n + 1)).astype(np.int32)

    def values(self, entries: F64) -> F64:
        """The assembled matrix's CSC data (nnz,) of the entries' values (in the order of ``rows, cols``)."""
        return np.bincount(self.position, weights=entries, minlength=self.nnz).astype(np.float64, copy=False)

    def matrix(self, values: F64) -> sp.csc_matrix:
        """The assembled matrix of the entries' ``values`` (in the order of ``rows, cols``)."""
        return self.csc(self.values(values))

    def csc(self, data: F64) -> sp.csc_matrix:
        """The matrix of CSC ``data`` (nnz,) on this pattern."""
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))

    def upper(self, mat: sp.csc_matrix) -> sp.csc_matrix:
        """The upper triangle of ``mat`` (from :meth:`matrix`), as QDLDL reads it."""
        return sp.csc_matrix((mat.data[self.upper_entries], self.upper_indices, self.upper_indptr),
                             shape=(self.n, self.n))

    def shifted(self, mat: sp.csc_matrix, mu: float) -> sp.csc_matrix:
        """``mat + mu I`` on the same pattern (``mat`` from :meth:`matrix`)."""
        data = mat.data.copy()
        data[self.diagonal] += mu
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))


class LDL:
    """One factorisation ``P A P' = (I + L) D (I + L)'`` of a symmetric matrix ``A``."""

    def __init__(self, solver: qdldl.Solver, pool: list[qdldl.Solver]):
        self._solver = solver
        lower, d, perm = solver.factors()
        self._lower: sp.csc_matrix = lower
        self.pivots: F64 = np.asarray(d, dtype=np.float64)
        self.perm: NDArray[np.int64] = np.asarray(perm, dtype=np.int64)
        weakref.finalize(self, pool.append, solver)

    def solve(self, b: F64) -> F64:
        return np.asarray(self._solver.solve(np.asarray(b, dtype=np.float64)), dtype=np.float64)

    def positive_definite(self) -> bool:
        return bool(np.all(self.pivots > 0))

    def negative_count(self) -> int:
        """The number of negative eigenvalues of ``A`` (Sylvester's law of inertia)."""
        return int(np.count_nonzero(self.pivots < 0))

    def pivot_direction(self) -> tuple[F64, float] | None:
        """``x`` with ``x' A x = d_j`` for the most negative pivot ``d_j``, and ``d_j``; None when
        no pivot is negative: ``x = P' (I + L)^-T e_j``."""
        j = int(np.argmin(self.pivots))
        if self.pivots[j] >= 0:
            return None
        e = np.zeros(len(self.pivots))
        e[j] = 1.0
        unit_lower = (self._lower + sp.identity(len(e), format="csc")).T.tocsr()
        y = np.asarray(spla.spsolve_triangular(unit_lower, e, lower=False, unit_diagonal=True), dtype=np.float64)
        x = np.empty_like(y)
        x[self.perm] = y
        return x, float(self.pivots[j])


class Factors:
    """LDL' factorisations of matrices on one pattern (``pattern``: the matrices come from its
    :meth:`Pattern.matrix`, and their upper triangle is cut without a sparse conversion), each in
    its own pooled QDLDL solver."""

    def __init__(self, pattern: Pattern | None = None) -> None:
        self._free: list[qdldl.Solver] = []
        self.pattern = pattern

    def factor(self, mat: sp.csc_matrix) -> LDL | None:
        """The factorisation of ``mat`` (symmetric, on the pattern of the earlier ones), or None
        where a pivot is zero (a singular or badly indefinite matrix)."""
        solver = self._free.pop() if self._free else None
        pat = self.pattern
        a = pat.upper(mat) if pat is not None and mat.nnz == pat.nnz else sp.triu(mat, format="csc")
        try:
            if solver is None:
                solver = qdldl.Solver(a, upper=True)
            else:
                solver.update(a, upper=True)
        except (ValueError, RuntimeError):
            return None  # (the solver's state is undefined now: it is dropped)
        ldl = LDL(solver, self._free)
        if not np.all(np.isfinite(ldl.pivots)) or np.any(ldl.pivots == 0):
            return None
        return ldl
