"""Repeated sparse Cholesky factorisations of SPD matrices that share one sparsity pattern.

The interior point method of the contact projection (:mod:`porenet.contacts`) factorises
M + diag(d_k) for 15–30 diagonals d_k with M fixed: the pattern never changes, so the
fill-reducing ordering and the symbolic factorisation are done once and every further
factorisation is numeric only. SuperLU (``scipy.sparse.linalg.splu``) cannot keep its symbolic
work between calls; PETSc's own Cholesky (``PCCHOLESKY``, the factorisation the pressure solve
uses as its preconditioner) does, on the Debian and the PyPI-wheel PETSc alike. PETSc performs
the numeric factorisation lazily, at the first solve after :meth:`PatternCholesky.factor`.
Measured on a 2159-row jammed-pile matrix: 0.42 ms per factorisation and solve against 2.4 ms
for SuperLU (``docs/dynamics.md``).

Units: none (pure linear algebra).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from porenet.errors import InputError

__all__ = ["PatternCholesky", "import_petsc"]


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


class PatternCholesky:
    """Cholesky factorisations A = LLᵀ of SPD n×n matrices with one CSR pattern.

    ``indptr``/``indices``: the CSR (= CSC, the matrices are symmetric) pattern with sorted
    column indices, the full matrix (both triangles). :meth:`factor` takes the values in that
    pattern; the first call orders and analyses, later calls refactorise numerically.
    :meth:`solve` solves with the last factorisation. A zero pivot raises ``RuntimeError``, in
    :meth:`solve` (where PETSc factorises) or :meth:`factor`; PETSc's factorisation is an
    LDLᵀ without pivoting, so it does not check positivity: pass SPD matrices. Call
    :meth:`close` (or let the object be collected) to free the PETSc objects.
    """

    def __init__(self, indptr: np.ndarray, indices: np.ndarray) -> None:
        PETSc = import_petsc()
        self._petsc = PETSc
        it = PETSc.IntType
        self.n = int(len(indptr) - 1)
        self._indptr = np.ascontiguousarray(indptr, dtype=it)
        self._indices = np.ascontiguousarray(indices, dtype=it)
        self._vals = np.zeros(len(indices), dtype=PETSc.ScalarType)
        self._mat = PETSc.Mat().createAIJWithArrays(
            (self.n, self.n), (self._indptr, self._indices, self._vals), comm=PETSc.COMM_SELF
        )
        self._mat.assemble()
        self._shares_values = self._reads_value_array()
        ksp = PETSc.KSP().create(comm=PETSc.COMM_SELF)
        ksp.setType("preonly")
        pc = ksp.getPC()
        pc.setType("cholesky")
        pc.setFactorSolverType("petsc")
        # quotient minimum degree: the least fill of PETSc's orderings on the jammed-pile
        # matrices (2159 rows: 18.8k entries against 24.9k for nested dissection, 0.42 against
        # 0.54 ms per factorisation and solve)
        pc.setFactorOrdering("qmd")
        # no zero-pivot threshold (PETSc's default, ~1e-12 absolute, rejects the tiny but
        # legitimate pivots of the nearly singular interior point matrices; SuperLU accepts
        # them too): only an exact zero fails
        pc.setFactorPivot(zeropivot=1e-300)
        ksp.setOperators(self._mat)
        self._ksp = ksp
        self._b, self._x = self._mat.createVecs()
        self._factored = False
        #: counts the factorisations: a caller that keeps several value sets compares it with
        #: the number :meth:`factor` returned to know whether its own is the current one
        self.version = 0

    def factor(self, data: np.ndarray) -> int:
        """Factorise the matrix with values ``data`` (in the pattern's order); returns the new
        :attr:`version`."""
        values = np.asarray(data, dtype=float)
        if values.shape != self._vals.shape:
            raise InputError(
                f"factor() needs {self._vals.size} values (one per pattern entry), got "
                f"{values.shape}"
            )
        if self._shares_values:
            # the matrix reads our value array: write it and tell PETSc the values changed
            # (setValuesCSR walks the pattern again: 0.2 of the 1.5–1.7 ms of an interior
            # point iteration on 2 800–2 950-row jammed-pile matrices; same factor bits)
            self._vals[...] = values
            self._mat.stateIncrease()
        else:
            self._mat.setValuesCSR(self._indptr, self._indices, values)
        self._mat.assemble()
        self._factored = False
        try:
            self._ksp.setUp()
        except self._petsc.Error as exc:
            raise RuntimeError(f"Cholesky factorisation failed: {exc}") from None
        pc = self._ksp.getPC()
        # petsc4py < 3.19 has no getFailedReason: there the failure shows in solve()
        if hasattr(pc, "getFailedReason") and pc.getFailedReason() != 0:
            raise RuntimeError("Cholesky factorisation failed: zero or negative pivot")
        self._factored = True
        self.version += 1
        return self.version

    def _reads_value_array(self) -> bool:
        """Whether the PETSc matrix works on ``self._vals`` itself (MatCreateSeqAIJWithArrays
        does not copy; probed, not assumed, so that a PETSc that copies still gets its values
        through setValuesCSR)."""
        if not self._vals.size:
            return False
        row = int(np.searchsorted(self._indptr, 0, side="right") - 1)
        col = int(self._indices[0])
        self._vals[0] = 1.0
        self._mat.stateIncrease()
        shared = self._mat.getValue(row, col) == 1.0
        self._vals[0] = 0.0
        self._mat.stateIncrease()
        return bool(shared and self._mat.getValue(row, col) == 0.0)

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """x with A x = ``rhs`` for the last factorised A."""
        if not self._factored:
            raise RuntimeError("PatternCholesky.solve before a successful factor()")
        self._b.setArray(rhs)
        self._ksp.solve(self._b, self._x)
        if self._ksp.getConvergedReason() < 0:
            raise RuntimeError("Cholesky solve failed (a failed factorisation)")
        return self._x.getArray().copy()

    def close(self) -> None:
        for obj in (self._ksp, self._mat, self._b, self._x):
            obj.destroy()

    def __del__(self) -> None:  # pragma: no cover - interpreter shutdown order varies
        try:
            self.close()
        except Exception:
            pass
