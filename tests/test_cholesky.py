"""Repeated sparse Cholesky factorisations on one pattern (porenet.cholesky)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from porenet.cholesky import PatternCholesky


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
