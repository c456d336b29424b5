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
    chol.close()


def test_solve_before_factor_is_an_error():
    m = _spd(20, 3)
    chol = PatternCholesky(m.indptr, m.indices)
    with pytest.raises(RuntimeError, match="before a successful factor"):
        chol.solve(np.ones(20))


def test_refactorisations_read_the_new_values_whichever_way_they_reach_petsc():
    """The values go into PETSc's own array when it shares ours (probed), else through
    setValuesCSR: both routes refactorise with the new values, and the caller's array is never
    aliased (changing it after factor() changes nothing)."""
    m = _spd(120, 4)
    b = np.random.default_rng(5).normal(size=120)
    shared = PatternCholesky(m.indptr, m.indices)
    copied = PatternCholesky(m.indptr, m.indices)
    copied._shares_values = False
    for k in range(3):
        data = m.data * (1.0 + k) + (m.indices == np.repeat(np.arange(120), np.diff(m.indptr)))
        mk = sp.csr_matrix((data, m.indices, m.indptr), shape=m.shape)
        expected = np.linalg.solve(mk.toarray(), b)
        for chol in (shared, copied):
            chol.factor(data)
            data_before = data.copy()
            data *= 3.0  # the caller reuses its buffer
            x = chol.solve(b)
            data[...] = data_before
            assert np.abs(x - expected).max() <= 1e-10 * np.abs(expected).max()
        assert np.array_equal(shared.solve(b), copied.solve(b))  # the same factor, bit for bit
    shared.close()
    copied.close()


def test_factor_rejects_values_of_another_pattern():
    m = _spd(30, 6)
    chol = PatternCholesky(m.indptr, m.indices)
    with pytest.raises(InputError, match=f"needs {m.nnz} values"):
        chol.factor(np.ones(m.nnz + 1))
    chol.close()
