"""The tangents' fixed-pattern assembly and LDL' factorisations (``metatwin.twin.statics.ldl``) against
SciPy's COO assembly, dense solves and eigenvalues."""

import numpy as np
import scipy.sparse as sp

from metatwin.twin.statics.ldl import Factors, Pattern


def _random_system(rng, n=60, m=400):
    rows, cols = rng.integers(0, n, m), rng.integers(0, n, m)
    rows, cols = np.r_[rows, cols, np.arange(n)], np.r_[cols, rows, np.arange(n)]  # symmetric, with a diagonal
    return rows, cols, n


def _values(rng, rows, cols, n, shift):
    half = rng.normal(size=(len(rows) - n) // 2)
    return np.r_[half, half, shift + rng.normal(size=n)]


def test_pattern_assembles_as_scipy_sums_duplicates_and_shifts_the_diagonal():
    rng = np.random.default_rng(0)
    rows, cols, n = _random_system(rng)
    pat = Pattern(rows, cols, n)
    vals = rng.normal(size=len(rows))
    want = sp.csc_matrix((vals, (rows, cols)), shape=(n, n)).toarray()
    assert np.abs(pat.matrix(vals).toarray() - want).max() < 1e-12
    assert np.abs(pat.shifted(pat.matrix(vals), 0.3).toarray() - want - 0.3 * np.eye(n)).max() < 1e-12


def test_ldl_solves_counts_negative_eigenvalues_and_finds_a_negative_direction():
    rng = np.random.default_rng(1)
    rows, cols, n = _random_system(rng)
    pat, factors = Pattern(rows, cols, n), Factors()
    for shift in (8.0, 1.0, -0.5):  # positive definite, then more and more indefinite
        a = pat.matrix(_values(rng, rows, cols, n, shift))
        dense = a.toarray()
        ldl = factors.factor(a)
        assert ldl is not None
        b = rng.normal(size=n)
        assert np.abs(ldl.solve(b) - np.linalg.solve(dense, b)).max() < 1e-8 * np.abs(np.linalg.solve(dense, b)).max()
        negative = int(np.sum(np.linalg.eigvalsh(dense) < 0))
        assert ldl.negative_count() == negative
        assert ldl.positive_definite() == (negative == 0)
        found = ldl.pivot_direction()
        if negative == 0:
            assert found is None
        else:
            x, d_j = found
            assert d_j < 0 and abs(x @ dense @ x - d_j) < 1e-9 * max(1.0, abs(d_j))


def test_live_factorisations_are_not_overwritten_by_later_ones():
    rng = np.random.default_rng(2)
    rows, cols, n = _random_system(rng)
    pat, factors = Pattern(rows, cols, n), Factors()
    a1, a2 = (pat.matrix(_values(rng, rows, cols, n, 6.0)) for _ in range(2))
    b = rng.normal(size=n)
    first = factors.factor(a1)
    x1 = first.solve(b)
    second = factors.factor(a2)  # a second solver: the first is still referenced
    assert np.array_equal(first.solve(b), x1)
    assert np.abs(second.solve(b) - np.linalg.solve(a2.toarray(), b)).max() < 1e-8 * np.abs(x1).max()
    del first
    third = factors.factor(a1)  # reuses the first's solver: numeric refactorisation on the pattern
    assert np.abs(third.solve(b) - x1).max() < 1e-10 * np.abs(x1).max()


def test_factors_on_a_pattern_cut_its_upper_triangle_as_scipy_does():
    rng = np.random.default_rng(3)
    rows, cols, n = _random_system(rng)
    pat = Pattern(rows, cols, n)
    a = pat.matrix(_values(rng, rows, cols, n, 0.5))
    assert np.abs(pat.upper(a).toarray() - sp.triu(a).toarray()).max() == 0.0
    b = rng.normal(size=n)
    on, off = Factors(pat).factor(a), Factors().factor(a)
    assert np.abs(on.solve(b) - off.solve(b)).max() < 1e-10 * np.abs(off.solve(b)).max()
    assert on.negative_count() == off.negative_count() > 0
