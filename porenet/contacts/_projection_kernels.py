"""Compiled helpers of the frictionless projection's QP solvers (:mod:`porenet.contacts.slide`).

The slide rule and the ``project`` push-back spend most of a step in the active-set solver's
set-up of its Newton matrices, not in their factorisations (measured at 40×40 grains, jammed
pile: 12 ms of a 24 ms step in ``_Rows.newton_solver``, 4 ms of it gathering Gram blocks with
numpy index arithmetic and 2 ms in ``np.unique``), and the interior point method's in the Gram
matrix (scipy's sparse product, 0.8 ms a QP at 1684 rows) and numpy's set and clip routines.
These kernels do the same index work and the same floating-point operations in the same order
as the numpy and scipy statements they replace, so the results are bit for bit those of the
numpy path; ``tests/test_projection_kernels.py`` compares them with those statements (kept
there as the plain-numpy reference).

Constraint rows as in :class:`porenet.contacts.slide._Rows`: a pair row k has four entries
(``pcols[k]``, ``pvals[k]``), a wall row one (``wcols``, ``wvals``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = [
    "apply_rows",
    "apply_rows_transposed",
    "clip",
    "count_distinct",
    "gram_block_csc",
    "gram_csc",
    "largest_step",
    "masked_gram_values",
    "members",
    "subtract_rows_transposed",
    "unique_inverse",
]


@njit(cache=True)
def gram_csc(pcols, pvals, wcols, wvals, size):  # pragma: no cover - compiled
    """M = AAᵀ (nc × nc) of the rows (A: ``size`` coordinates) as scipy computes
    ``(a_mat @ a_mat.T).tocsc()`` for ``a_mat`` the rows in CSR (a pair row's four entries in
    their order, then the wall rows): returns (data, indices, indptr) of M in CSC with sorted
    indices (int32 indices, as scipy's for these sizes).

    Bit for bit scipy's arithmetic: Aᵀ converted to CSR lists each coordinate's rows in
    ascending order; ``csr_matmat`` accumulates entry (i, k) of row i over row i's entries in
    their order, starting from 0, and drops the entries whose sum is zero (explicit zeros of a
    pinned grain or exactly orthogonal normals); the CSC conversion keeps each column's rows in
    ascending order."""
    kp = pcols.shape[0]
    nw = wcols.shape[0]
    nc = kp + nw
    # Aᵀ in CSR: the rows touching each coordinate, ascending
    tp = np.zeros(size + 1, np.int64)
    for k in range(kp):
        for t in range(4):
            tp[pcols[k, t] + 1] += 1
    for k in range(nw):
        tp[wcols[k] + 1] += 1
    for v in range(size):
        tp[v + 1] += tp[v]
    t_rows = np.empty(tp[size], np.int64)
    t_vals = np.empty(tp[size], np.float64)
    fill = tp[:size].copy()
    for k in range(kp):
        for t in range(4):
            c = pcols[k, t]
            t_rows[fill[c]] = k
            t_vals[fill[c]] = pvals[k, t]
            fill[c] += 1
    for k in range(nw):
        c = wcols[k]
        t_rows[fill[c]] = kp + k
        t_vals[fill[c]] = wvals[k]
        fill[c] += 1
    # M = A·Aᵀ in CSR, row by row (scipy's csr_matmat: a linked list of the touched columns)
    cap = 16 * nc + 1
    r_ptr = np.zeros(nc + 1, np.int64)
    r_col = np.empty(cap, np.int64)
    r_val = np.empty(cap, np.float64)
    sums = np.zeros(nc, np.float64)
    nxt = np.full(nc, -1, np.int64)
    nnz = 0
    for i in range(nc):
        head = -2
        length = 0
        for e in range(4 if i < kp else 1):
            if i < kp:
                j = pcols[i, e]
                v = pvals[i, e]
            else:
                j = wcols[i - kp]
                v = wvals[i - kp]
            for q in range(tp[j], tp[j + 1]):
                k = t_rows[q]
                sums[k] += v * t_vals[q]
                if nxt[k] == -1:
                    nxt[k] = head
                    head = k
                    length += 1
        if nnz + length > r_col.shape[0]:
            grow = max(2 * r_col.shape[0], nnz + length)
            r_col = _grown(r_col, grow)
            r_val = _grown(r_val, grow)
        for _ in range(length):
            if sums[head] != 0.0:
                r_col[nnz] = head
                r_val[nnz] = sums[head]
                nnz += 1
            temp = head
            head = nxt[head]
            nxt[temp] = -1
            sums[temp] = 0.0
        r_ptr[i + 1] = nnz
    # to CSC (scipy's csr_tocsc): each column's rows in ascending order
    indptr = np.zeros(nc + 1, np.int32)
    for q in range(nnz):
        indptr[r_col[q] + 1] += 1
    for c in range(nc):
        indptr[c + 1] += indptr[c]
    indices = np.empty(nnz, np.int32)
    data = np.empty(nnz, np.float64)
    slot = indptr[:nc].astype(np.int64)
    for i in range(nc):
        for q in range(r_ptr[i], r_ptr[i + 1]):
            c = r_col[q]
            indices[slot[c]] = i
            data[slot[c]] = r_val[q]
            slot[c] += 1
    return data, indices, indptr


@njit(cache=True)
def _grown(a, size):  # pragma: no cover - compiled
    out = np.empty(size, a.dtype)
    out[: a.shape[0]] = a
    return out


@njit(cache=True)
def members(values, table):  # pragma: no cover - compiled
    """``np.isin(values, table)`` for integer arrays: whether each value occurs in ``table``."""
    t = np.sort(table)
    out = np.zeros(values.shape[0], np.bool_)
    if t.shape[0] == 0:
        return out
    pos = np.searchsorted(t, values)
    for k in range(values.shape[0]):
        p = pos[k]
        out[k] = p < t.shape[0] and t[p] == values[k]
    return out


@njit(cache=True)
def gram_block_csc(indptr, indices, data, rows, nc, shift):  # pragma: no cover - compiled
    """M[rows][:, rows] + ``shift``·I for a symmetric CSC matrix M (nc × nc, sorted indices) and
    sorted ``rows``: returns (data, indices, indptr) of the block in CSC, entries in M's order
    within each column."""
    nr = rows.shape[0]
    local = np.full(nc, -1, np.int64)
    for c in range(nr):
        local[rows[c]] = c
    total = 0
    for c in range(nr):
        r = rows[c]
        total += indptr[r + 1] - indptr[r]
    out_data = np.empty(total, np.float64)
    out_indices = np.empty(total, np.int64)
    out_indptr = np.zeros(nr + 1, np.int64)
    q = 0
    for c in range(nr):
        r = rows[c]
        for p in range(indptr[r], indptr[r + 1]):
            i = local[indices[p]]
            if i >= 0:
                v = data[p]
                if i == c:
                    v += shift
                out_data[q] = v
                out_indices[q] = i
                q += 1
        out_indptr[c + 1] = q
    return out_data[:q], out_indices[:q], out_indptr


@njit(cache=True)
def unique_inverse(values, size):  # pragma: no cover - compiled
    """``np.unique(values, return_inverse=True)`` for integers in [0, size) (both results
    int64; no bounds check: the callers pass grain or coordinate indices)."""
    pos = np.full(size, -1, np.int64)
    for v in values:
        pos[v] = 0
    m = 0
    for v in range(size):
        if pos[v] == 0:
            pos[v] = m
            m += 1
    uniq = np.empty(m, np.int64)
    for v in range(size):
        if pos[v] >= 0:
            uniq[pos[v]] = v
    inverse = np.empty(values.shape[0], np.int64)
    for k in range(values.shape[0]):
        inverse[k] = pos[values[k]]
    return uniq, inverse


@njit(cache=True)
def count_distinct(pcols, rp, wcols, rw, size):  # pragma: no cover - compiled
    """How many distinct coordinates the pair rows ``rp`` and the wall rows ``rw`` touch."""
    seen = np.zeros(size, np.bool_)
    m = 0
    for k in rp:
        for t in range(4):
            v = pcols[k, t]
            if not seen[v]:
                seen[v] = True
                m += 1
    for k in rw:
        v = wcols[k]
        if not seen[v]:
            seen[v] = True
            m += 1
    return m


@njit(cache=True)
def apply_rows(pcols, pvals, wcols, wvals, c):  # pragma: no cover - compiled
    """A·c: per pair row the four products summed left to right (numpy's order for a length-4
    row sum), then the wall rows."""
    kp = pcols.shape[0]
    nw = wcols.shape[0]
    out = np.empty(kp + nw, np.float64)
    for k in range(kp):
        s = 0.0
        for t in range(4):
            s += pvals[k, t] * c[pcols[k, t]]
        out[k] = s
    for k in range(nw):
        out[kp + k] = wvals[k] * c[wcols[k]]
    return out


@njit(cache=True)
def apply_rows_transposed(pcols, pvals, wcols, wvals, lam, size):  # pragma: no cover
    """Aᵀλ (length ``size``): the pair rows accumulated in row order (as ``np.bincount``), the
    wall rows accumulated apart and added after (as the numpy statement does)."""
    out = np.zeros(size, np.float64)
    _add_pair_rows(pcols, pvals, lam, out)
    if wcols.shape[0]:
        walls = np.zeros(size, np.float64)
        _add_wall_rows(wcols, wvals, lam, pcols.shape[0], walls)
        for v in range(size):
            out[v] += walls[v]
    return out


@njit(cache=True)
def _add_pair_rows(pcols, pvals, lam, out):  # pragma: no cover - compiled
    """out += (pair rows)ᵀ λ, accumulated in row order."""
    for k in range(pcols.shape[0]):
        lk = lam[k]
        for t in range(4):
            out[pcols[k, t]] += pvals[k, t] * lk


@njit(cache=True)
def _add_wall_rows(wcols, wvals, lam, kp, out):  # pragma: no cover - compiled
    """out += (wall rows)ᵀ λ[kp:], accumulated in row order."""
    for k in range(wcols.shape[0]):
        out[wcols[k]] += wvals[k] * lam[kp + k]


@njit(cache=True)
def subtract_rows_transposed(pcols, pvals, wcols, wvals, y, b):  # pragma: no cover
    """b − Aᵀy, as the numpy statement orders it: (b − pair rows) − wall rows, each
    accumulated in row order."""
    size = b.shape[0]
    acc = np.zeros(size, np.float64)
    _add_pair_rows(pcols, pvals, y, acc)
    x = np.empty(size, np.float64)
    for v in range(size):
        x[v] = b[v] - acc[v]
    if wcols.shape[0]:
        for v in range(size):
            acc[v] = 0.0
        _add_wall_rows(wcols, wvals, y, pcols.shape[0], acc)
        for v in range(size):
            x[v] -= acc[v]
    return x


@njit(cache=True)
def largest_step(x, dx):  # pragma: no cover - compiled
    """Largest α ≤ 1 with x + α·dx ≥ 0 (x > 0), as ``min(1, min(−x/dx over dx < 0))``; a NaN
    among the ratios gives 1, as that Python statement does."""
    found = False
    nan = False
    m = np.inf
    for k in range(x.shape[0]):
        if dx[k] < 0.0:
            found = True
            v = -x[k] / dx[k]
            if v != v:
                nan = True
            elif v < m:
                m = v
    if not found or nan:
        return 1.0
    return min(1.0, m)


@njit(cache=True)
def masked_gram_values(data, rows, cols, diag, on, shift):  # pragma: no cover - compiled
    """The values of M[sel][:, sel] + shift·I on M's whole pattern, identity rows outside
    ``sel`` (``on``): ``np.where(on[rows] & on[cols], data, 0.0)``, then the diagonal entries
    (positions ``diag``, one per column in column order) plus ``np.where(on, shift, 1.0)``."""
    if diag.shape[0] != on.shape[0]:  # (numpy's statement fails to broadcast here)
        raise ValueError("masked_gram_values: one diagonal entry per column is needed")
    out = np.empty(data.shape[0], np.float64)
    for p in range(data.shape[0]):
        out[p] = data[p] if on[rows[p]] and on[cols[p]] else 0.0
    for c in range(diag.shape[0]):
        out[diag[c]] += shift if on[c] else 1.0
    return out


@njit(cache=True)
def clip(x, lo, hi):  # pragma: no cover - compiled
    """``np.clip(x, lo, hi)`` for floats: min(max(x, lo), hi) with max(a, b) = a > b ? a : b
    and min(a, b) = a < b ? a : b, a NaN in x kept (numpy 1.x's loop). Bit for bit numpy's for
    bounds 0 < lo ≤ hi, on numpy 1.x and 2.x; they differ in the sign of a zero result for
    bounds of ±0 (numpy 2.x) and for NaN bounds (numpy 1.x ignores them, 2.x and this return
    NaN), differences that the interior point correctors absorb (see the call)."""
    out = np.empty(x.shape[0], np.float64)
    for k in range(x.shape[0]):
        v = x[k]
        if v == v:
            v = v if v > lo else lo
        if v == v:
            v = v if v < hi else hi
        out[k] = v
    return out
