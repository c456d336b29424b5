"""Repeated sparse Cholesky factorisations of SPD matrices that share one sparsity pattern.

The interior point method of the contact projection (:mod:`porenet.contacts`) factorises
M + diag(d_k) for 10–30 diagonals d_k with M fixed: the pattern never changes, so the
fill-reducing ordering and the symbolic factorisation are done once and every further
factorisation is numeric only. Both are the compiled simplicial (up-looking) Cholesky of the
pressure solve (:mod:`porenet._flow_kernels`), with the same approximate minimum degree ordering
(:class:`porenet.flow.FillReducingOrdering`). Until 2026-12-23 this was PETSc's own Cholesky
(``PCCHOLESKY``, quotient minimum degree); replayed on the paper's φ = 0.71 slide-rule trace,
the kernels make the contact step ×1.2 faster (``benchmarks/pattern_cholesky.py``,
``benchmarks/contacts.py``, docs/dynamics.md).

Units: none (pure linear algebra).
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from porenet import _flow_kernels as _k
from porenet.errors import InputError

__all__ = ["PatternCache", "PatternCholesky", "import_petsc"]


def import_petsc() -> Any:
    """petsc4py's PETSc module. On the PyPI-wheel route the wheel's bootstrap package
    ``dolfinx_solver`` must be imported first: it loads the MPI runtime (``mpi4py.MPI``)
    that the vendored petsc4py links against (``from petsc4py import PETSc`` alone fails with
    ``libmpi.so.12: cannot open shared object file``). It does not import dolfinx."""
    try:
        import dolfinx_solver  # noqa: F401  (wheel route only; orders MPI first)
    except ImportError:
        pass
    try:
        from petsc4py import PETSc
    except ImportError as exc:  # pragma: no cover - depends on the installation
        raise InputError(
            "porenet needs petsc4py: on Debian/Ubuntu `apt-get install "
            "python3-petsc4py` (venv with --system-site-packages); with pip "
            "`pip install -e .[wheels]`; for the pressure alone flow.backend = 'scipy' "
            "avoids it"
        ) from exc
    return PETSc


@functools.cache
def _ordering() -> Any:
    """The fill-reducing ordering (looked up once: it probes PETSc for AMD, ≈ 0.5 ms)."""
    from porenet.flow import FillReducingOrdering  # (porenet.flow imports this module)

    return FillReducingOrdering()


class PatternCholesky:
    """Cholesky factorisations A = LLᵀ of SPD n×n matrices with one CSR pattern.

    ``indptr``/``indices``: the CSR (= CSC, the matrices are symmetric) pattern of the full
    matrix (both triangles, every diagonal entry stored). Made once per pattern: the ordering
    (AMD of the pattern's graph), the map from the pattern's entries to the permuted upper
    triangle and the symbolic analysis. :meth:`factor` takes the values in the pattern's order
    and factorises numerically; :meth:`solve` solves with the last factorisation. A pivot that
    is not positive (the matrix is not SPD to rounding) raises ``RuntimeError`` in
    :meth:`factor`.
    """

    def __init__(self, indptr: np.ndarray, indices: np.ndarray) -> None:
        indptr = np.asarray(indptr, dtype=np.int64)
        indices = np.asarray(indices, dtype=np.int64)
        n = self.n = int(indptr.size - 1)
        if n < 0 or indptr[0] != 0 or indptr[-1] != indices.size or (np.diff(indptr) < 0).any():
            raise InputError("PatternCholesky needs a CSR pattern (indptr from 0 to len(indices))")
        if indices.size and (indices.min() < 0 or indices.max() >= n):
            raise InputError(f"PatternCholesky: column indices must lie in [0, {n})")
        row = np.repeat(np.arange(n, dtype=np.int64), np.diff(indptr))
        diagonal = np.flatnonzero(row == indices)
        if not np.array_equal(row[diagonal], np.arange(n)):
            raise InputError("PatternCholesky needs every diagonal entry in the pattern, once")
        upper = np.flatnonzero(row < indices)
        ia, ib = row[upper], indices[upper]
        if n:
            self.perm = np.asarray(_ordering()(n, ia, ib), dtype=np.int64)
        else:
            self.perm = np.zeros(0, dtype=np.int64)
        pinv = np.empty(n, dtype=np.int64)
        pinv[self.perm] = np.arange(n)
        # upper(P A Pᵀ) in CSC by the pressure solve's compiled pass (each column: its diagonal,
        # then its off-diagonal entries); given the entries' positions in the pattern as values,
        # it returns where each entry of C comes from
        m = upper.size
        self._cp = np.empty(n + 1, dtype=np.int64)
        self._ci = np.empty(n + m, dtype=np.int64)
        where = np.empty(n + m)
        _k.permute_upper(
            ia, ib, -upper.astype(np.float64), m, diagonal.astype(np.float64),
            pinv, self._cp, self._ci, where, np.empty(n, dtype=np.int64),
        )  # fmt: skip
        self._source = where.astype(np.int64)
        self._cx = np.empty(self._source.size)
        self._nnz = indices.size
        i8 = np.int64
        self._parent = np.empty(n, i8)
        self._lp = np.empty(n + 1, i8)
        self._work = np.empty((3, max(2 * n, 1)), i8)
        lnz, flops = _k.symbolic_cholesky(
            self._cp, self._ci, self._parent, np.empty(n, i8), self._lp, self._work[0]
        )
        #: entries of L and multiply-adds of a numeric factorisation (Σ colcount²)
        self.factor_entries, self.flops = int(lnz), float(flops)
        self._li = np.empty(self.factor_entries, np.int32)
        self._lx = np.empty(self.factor_entries)
        self._x = np.empty(n)
        self._dinv = np.empty(n)
        self._y = np.empty(n)
        self._factored = False
        #: counts the factorisations: a caller that keeps several value sets compares it with
        #: the number :meth:`factor` returned to know whether its own is the current one
        self.version = 0

    def factor(self, data: np.ndarray) -> int:
        """Factorise the matrix with values ``data`` (in the pattern's order); returns the new
        :attr:`version`."""
        values = np.asarray(data, dtype=float)
        if values.shape != (self._nnz,):
            raise InputError(
                f"factor() needs {self._nnz} values (one per pattern entry), got {values.shape}"
            )
        np.take(values, self._source, out=self._cx)
        n, w = self.n, self._work
        self._factored = False
        status = _k.numeric_cholesky(
            self._cp, self._ci, self._cx, self._parent, self._lp, self._li, self._lx, self._x,
            w[0, :n], w[1, :n], w[2, :n],
        )  # fmt: skip
        if status:
            raise RuntimeError(
                f"Cholesky factorisation failed at pivot {status - 1} of {n} (not positive)"
            )
        _k.inverse_diagonal(self._lp, self._lx, self._dinv)
        self._factored = True
        self.version += 1
        return self.version

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """x with A x = ``rhs`` for the last factorised A."""
        if not self._factored:
            raise RuntimeError("PatternCholesky.solve before a successful factor()")
        b = np.ascontiguousarray(rhs, dtype=np.float64)
        if b.shape != (self.n,):
            raise InputError(f"solve() needs a right-hand side of shape ({self.n},), got {b.shape}")
        x = np.empty(self.n)
        _k.cholesky_solve(self._lp, self._li, self._lx, self._dinv, self.perm, b, x, self._y)
        return x


class PatternCache:
    """The last :class:`PatternCholesky` made through it, given again for an identical pattern.

    The ordering and the symbolic analysis are functions of the pattern alone, and every
    factorisation starts from the values, so a reused one factorises bit for bit as a new one
    would. Consecutive projections of a jammed layer mostly share their pattern (measured:
    146 of 149 steps of the paper's φ = 0.80 ``project`` runs), and the analysis is ≈ 7 % of
    their contact step. ``hits`` / ``misses`` count the reuses and the analyses; with
    ``reuse=False`` every pattern is analysed afresh (the reference the benchmark and the tests
    compare with)."""

    def __init__(self, reuse: bool = True) -> None:
        self.reuse = bool(reuse)
        self._indptr = self._indices = None
        self._last: PatternCholesky | None = None
        self.hits = self.misses = 0

    @property
    def last_pattern(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(indptr, indices) of the last pattern analysed, or None."""
        return None if self._indptr is None else (self._indptr, self._indices)

    def get(self, indptr: np.ndarray, indices: np.ndarray) -> PatternCholesky:
        """A :class:`PatternCholesky` on the CSR pattern (``indptr``, ``indices``)."""
        indptr = np.asarray(indptr, dtype=np.int64)
        indices = np.asarray(indices, dtype=np.int64)
        if (
            self.reuse
            and self._last is not None
            and np.array_equal(indptr, self._indptr)
            and np.array_equal(indices, self._indices)
        ):
            self.hits += 1
            return self._last
        self._last = PatternCholesky(indptr, indices)
        self._indptr, self._indices = indptr.copy(), indices.copy()
        self.misses += 1
        return self._last
