"""Repeated sparse Cholesky factorisations on one pattern (porenet.cholesky)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from porenet.cholesky import PatternCholesky
from porenet.errors import InputError


def _spd(n, seed):
    rng = np.random.default_rng(seed)
    a = sp.random(n, n, density=4.0 / n, random_state=rng, format="csr")
    m = (a @ a.T + sp.eye(n)).tocsr()
    m.sort_indices()
    return m


def test_factor_solve_to_round_off_and_refactor_with_new_values():
    m = _spd(300, 1)
    chol = PatternCholesky(m.indptr, m.indices)
    b = np.random.default_rng(2).normal(size=300)
    v1 = chol.factor(m.data)
    x = chol.solve(b)
    assert np.abs(m @ x - b).max() <= 1e-12 * np.abs(b).max()
    # new values on the same pattern: a numeric refactorisation, a new version
    d = sp.diags(np.linspace(1.0, 1e3, 300)).tocsr()
    m2 = (m + d).tocsr()
    m2.sort_indices()
    assert np.array_equal(m2.indices, m.indices)
    v2 = chol.factor(m2.data)
    assert v2 == v1 + 1 == chol.version
    x2 = chol.solve(b)
    assert np.abs(m2 @ x2 - b).max() <= 1e-12 * np.abs(b).max()


def test_solve_before_factor_is_an_error():
    m = _spd(20, 3)
    chol = PatternCholesky(m.indptr, m.indices)
    with pytest.raises(RuntimeError, match="before a successful factor"):
        chol.solve(np.ones(20))


def test_refactorisations_read_the_new_values_and_never_alias_the_callers_array():
    """Each factor() reads the values it is given (a copy: changing the caller's array after
    factor() changes nothing), and the same values give the same solution bit for bit."""
    m = _spd(120, 4)
    b = np.random.default_rng(5).normal(size=120)
    chol = PatternCholesky(m.indptr, m.indices)
    first = None
    for k in range(3):
        data = m.data * (1.0 + k) + (m.indices == np.repeat(np.arange(120), np.diff(m.indptr)))
        mk = sp.csr_matrix((data, m.indices, m.indptr), shape=m.shape)
        expected = np.linalg.solve(mk.toarray(), b)
        chol.factor(data)
        data_before = data.copy()
        data *= 3.0  # the caller reuses its buffer
        x = chol.solve(b)
        data[...] = data_before
        assert np.abs(x - expected).max() <= 1e-10 * np.abs(expected).max()
        if k == 0:
            first = x
    chol.factor(m.data * 1.0 + (m.indices == np.repeat(np.arange(120), np.diff(m.indptr))))
    assert np.array_equal(chol.solve(b), first)


def test_a_matrix_that_is_not_positive_definite_fails_in_factor_and_blocks_solve():
    m = _spd(40, 7)
    chol = PatternCholesky(m.indptr, m.indices)
    chol.factor(m.data)
    bad = m.data.copy()
    bad[np.flatnonzero(m.indices == np.repeat(np.arange(40), np.diff(m.indptr)))[5]] = -1.0
    with pytest.raises(RuntimeError, match="not positive"):
        chol.factor(bad)
    with pytest.raises(RuntimeError, match="before a successful factor"):
        chol.solve(np.ones(40))


def test_a_pattern_without_its_diagonal_is_refused():
    m = sp.csr_matrix(np.array([[0.0, 1.0], [1.0, 2.0]]))
    m.eliminate_zeros()
    with pytest.raises(InputError, match="every diagonal entry"):
        PatternCholesky(m.indptr, m.indices)


def test_factor_rejects_values_of_another_pattern():
    m = _spd(30, 6)
    chol = PatternCholesky(m.indptr, m.indices)
    with pytest.raises(InputError, match=f"needs {m.nnz} values"):
        chol.factor(np.ones(m.nnz + 1))


def test_the_pattern_cache_reuses_an_identical_pattern_bit_for_bit():
    from porenet.cholesky import PatternCache

    m = _spd(200, 5)
    cache = PatternCache()
    first = cache.get(m.indptr, m.indices)
    assert cache.get(m.indptr.copy(), m.indices.copy()) is first  # equal arrays, other objects
    assert (cache.hits, cache.misses) == (1, 1)
    b = np.random.default_rng(6).normal(size=200)
    first.factor(m.data * 2.0)  # a reused factor starts from its values, not from the last ones
    first.factor(m.data)
    fresh = PatternCholesky(m.indptr, m.indices)
    fresh.factor(m.data)
    assert np.array_equal(first.solve(b), fresh.solve(b))
    other = _spd(200, 7)  # another pattern: analysed anew
    assert cache.get(other.indptr, other.indices) is not first and cache.misses == 2
    assert cache.get(m.indptr, m.indices) is not first  # only the last pattern is kept
