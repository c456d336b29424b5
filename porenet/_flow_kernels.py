"""Compiled (numba) kernels of the pressure solve and the throat geometry (DESIGN §2).

Each kernel is small, typed by its arguments, cached on disk (``cache=True``) and has a
plain-numpy reference test in ``tests/test_flow_kernels.py``. The callers in
:mod:`porenet.flow` and :mod:`porenet.throats` own the buffers; the kernels that allocate are
noted (:func:`floating_pores` its result and a flag array, :func:`pore_graph` the pattern).

Kernels:

* :func:`throat_system` — the scaled graph Laplacian in "throat form" (diagonal, the internal
  throats as (a, b, g) triples, parallel throats kept as separate terms, reservoir throats on
  the diagonal and in the right-hand side coefficients) in one pass over the throats;
  :func:`scale_rhs`, :func:`laplacian_product`, :func:`residual` use that form.
* :func:`floating_pores` — the connectivity check: a union–find (path halving) over the
  internal throats; returns the pores whose group has no reservoir throat.
* :func:`pore_graph` — the sorted symmetric pattern of the pore graph (the input of the
  fill-reducing ordering); :func:`permute_upper` — the upper triangle of the permuted
  matrix in CSC, the input of the factorisation.
* :func:`symbolic_cholesky` / :func:`numeric_cholesky` / :func:`inverse_diagonal` /
  :func:`cholesky_solve` — a simplicial up-looking sparse Cholesky A = L Lᵀ of a
  symmetrically permuted SPD matrix (CSparse's ``cs_schol``/``cs_chol`` algorithm, T. Davis,
  *Direct Methods for Sparse Linear Systems*, SIAM 2006): elimination tree, column counts
  from the row patterns (``ereach``), numeric factor, reciprocal pivots, and the two
  triangular solves.
* :func:`pcg` — conjugate gradients on L in throat form, preconditioned by the factor above,
  warm-started, stopping on the recursively updated (unpreconditioned) residual norm.
* :func:`smoothed_pcg` — the same CG with the factor applied between Gauss–Seidel sweeps on
  the current matrix (:func:`smoothed_precondition`, over the off-diagonal CSR of
  :func:`offdiagonal_csr`; :func:`gauss_seidel`, :func:`csr_residual`): the large-network path.
* :func:`throat_flows` — the flow and mean velocity of every throat and the reservoir flows.
* :func:`throat_geometry` — widths, lengths, directions and barycentres of all throats in
  one pass (the arithmetic of :func:`porenet.throats.build_throats`).
* :func:`conductance_exponent` / :func:`conductance_finish` — the throat conductances from
  the curve in two halves around numpy's exponential (the segment of each w/d found from a
  uniform grid, the argument of the segment's Hermite cubic of ln κ; then κ, the dilute rule
  above the table and g), and :func:`changed_entries`, the throats whose width or length
  changed since the last call.

Units: none inside the linear algebra; SI (m) in :func:`throat_geometry`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# --------------------------------------------------------------------------------------------
# the linear system of one step, straight from the throats (no sorted pattern is ever built)


@njit(cache=True)
def throat_system(
    pores, g, scale, inlet, outlet, diag, c_in, c_out, ia, ib, gi
):  # pragma: no cover
    """Scaled graph Laplacian L of the throats in "throat form", one pass.

    ``pores`` (E,2) int64, ``g`` (E,) conductances, ``scale`` the factor applied to them.
    Writes ``diag`` (n): L_ii; ``c_in``/``c_out`` (n): Σ g of each pore's inlet / outlet
    throats (b = c_in·p_in + c_out·p_out); ``ia``/``ib``/``gi`` (capacity E): the internal
    throats (a ≠ b, both pores), whose entries are L_ab = L_ba −= g. Parallel throats stay
    separate terms (they add up in every product). Throats with both ends on reservoirs, or
    a == b, contribute nothing. Returns the number m of internal throats.
    """
    n = diag.shape[0]
    for i in range(n):
        diag[i] = 0.0
        c_in[i] = 0.0
        c_out[i] = 0.0
    m = 0
    for t in range(pores.shape[0]):
        a = pores[t, 0]
        b = pores[t, 1]
        gt = g[t] * scale
        if a >= 0:
            if b >= 0:
                if a != b:
                    diag[a] += gt
                    diag[b] += gt
                    ia[m] = a
                    ib[m] = b
                    gi[m] = gt
                    m += 1
                continue
            diag[a] += gt
            if b == inlet:
                c_in[a] += gt
            elif b == outlet:
                c_out[a] += gt
        elif b >= 0:
            diag[b] += gt
            if a == inlet:
                c_in[b] += gt
            elif a == outlet:
                c_out[b] += gt
    return m


@njit(cache=True)
def scale_rhs(c_in, c_out, p_in, p_out, rhs):  # pragma: no cover - compiled
    """rhs = c_in·p_in + c_out·p_out."""
    for i in range(rhs.shape[0]):
        rhs[i] = c_in[i] * p_in + c_out[i] * p_out


@njit(cache=True)
def floating_pores(ia, ib, m, c_in, c_out, root):  # pragma: no cover - compiled
    """Pores that no reservoir reaches through the internal throats (union–find).

    ``root`` (n) int64 workspace. Returns the sorted indices of the pores whose group has no
    reservoir throat (empty exactly when L is symmetric positive definite).
    """
    n = root.shape[0]
    for i in range(n):
        root[i] = i
    for t in range(m):
        a = ia[t]
        while root[a] != a:  # path halving
            root[a] = root[root[a]]
            a = root[a]
        b = ib[t]
        while root[b] != b:
            root[b] = root[root[b]]
            b = root[b]
        if a != b:
            if a < b:
                root[b] = a
            else:
                root[a] = b
    touched = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        r = i
        while root[r] != r:
            r = root[r]
        root[i] = r
        if c_in[i] > 0.0 or c_out[i] > 0.0:
            touched[r] = True
    count = 0
    for i in range(n):
        if not touched[root[i]]:
            count += 1
    out = np.empty(count, dtype=np.int64)
    k = 0
    for i in range(n):
        if not touched[root[i]]:
            out[k] = i
            k += 1
    return out


@njit(cache=True)
def laplacian_product(ia, ib, gi, m, diag, x, y):  # pragma: no cover - compiled
    """y = L x for L in throat form; returns xᵀ y."""
    n = diag.shape[0]
    for i in range(n):
        y[i] = diag[i] * x[i]
    for t in range(m):
        a = np.uint64(ia[t])  # (unsigned indices: no negative-index wraparound check)
        b = np.uint64(ib[t])
        gt = gi[t]
        y[a] -= gt * x[b]
        y[b] -= gt * x[a]
    return _dot(x, y)


@njit(cache=True)
def residual(ia, ib, gi, m, diag, x, b, r):  # pragma: no cover - compiled
    """r = b − L x; returns ‖r‖₂."""
    laplacian_product(ia, ib, gi, m, diag, x, r)
    for i in range(b.shape[0]):
        r[i] = b[i] - r[i]
    return np.sqrt(_dot(r, r))


# --------------------------------------------------------------------------------------------
# sparse Cholesky (simplicial, up-looking)


@njit(cache=True)
def permute_upper(ia, ib, gi, m, diag, pinv, cp, ci, cx, w):  # pragma: no cover - compiled
    """C = upper triangle of P L Pᵀ in CSC for L in throat form (``pinv[i]``: position of
    pore i in the elimination order). ``cp`` (n+1), ``ci``/``cx`` (capacity n + m), ``w`` (n)
    workspace. Each column holds its diagonal first, then one entry per internal throat
    (parallel throats give repeated rows; the factorisation adds them). Returns nnz(C).
    """
    n = diag.shape[0]
    for j in range(n):
        w[j] = 1
    for t in range(m):
        a = pinv[ia[t]]
        b = pinv[ib[t]]
        w[a if a > b else b] += 1
    cp[0] = 0
    for j in range(n):
        cp[j + 1] = cp[j] + w[j]
    for i in range(n):
        j = pinv[i]
        q = cp[j]
        ci[q] = j
        cx[q] = diag[i]
        w[j] = q + 1
    for t in range(m):
        a = pinv[ia[t]]
        b = pinv[ib[t]]
        if a > b:
            c, r = a, b
        else:
            c, r = b, a
        q = w[c]
        ci[q] = r
        cx[q] = -gi[t]
        w[c] = q + 1
    return cp[n]


@njit(cache=True)
def pore_graph(n, ia, ib, m):  # pragma: no cover - compiled
    """The symmetric pattern of L as CSR (indptr, indices): each row sorted, the diagonal and
    one entry per neighbour (parallel throats merged), as scipy's COO → CSR with
    ``sum_duplicates`` and ``sort_indices`` gives it (the input of the fill-reducing
    ordering, which must see the same graph to return the same order)."""
    start = np.zeros(n + 1, dtype=np.int64)
    for j in range(n):
        start[j + 1] = 1
    for t in range(m):
        start[ia[t] + 1] += 1
        start[ib[t] + 1] += 1
    for j in range(n):
        start[j + 1] += start[j]
    raw = np.empty(start[n], dtype=np.int64)
    fill = start[:n].copy()
    for j in range(n):
        raw[fill[j]] = j
        fill[j] += 1
    for t in range(m):
        a, b = ia[t], ib[t]
        raw[fill[a]] = b
        fill[a] += 1
        raw[fill[b]] = a
        fill[b] += 1
    indptr = np.empty(n + 1, dtype=np.int64)
    indptr[0] = 0
    q = 0
    for j in range(n):  # sort each (short) row in place, then keep the distinct entries
        lo, hi = start[j], start[j + 1]
        for r in range(lo + 1, hi):
            v = raw[r]
            k = r - 1
            while k >= lo and raw[k] > v:
                raw[k + 1] = raw[k]
                k -= 1
            raw[k + 1] = v
        for r in range(lo, hi):
            if r == lo or raw[r] != raw[r - 1]:
                raw[q] = raw[r]
                q += 1
        indptr[j + 1] = q
    return indptr, raw[:q].copy()


@njit(cache=True)
def _etree(cp, ci, parent, ancestor):  # pragma: no cover - compiled
    n = cp.shape[0] - 1
    for k in range(n):
        parent[k] = -1
        ancestor[k] = -1
        for p in range(np.uint64(cp[k]), np.uint64(cp[k + 1])):
            i = ci[p]
            while i != -1 and i < k:
                u = np.uint64(i)  # (i ≥ 0 here; unsigned: see numeric_cholesky)
                inext = ancestor[u]
                ancestor[u] = k
                if inext == -1:
                    parent[u] = k
                i = inext


@njit(cache=True)
def symbolic_cholesky(cp, ci, parent, colcount, lp, work):  # pragma: no cover - compiled
    """Elimination tree ``parent`` and column pointers ``lp`` of L for C = upper(P A Pᵀ).

    ``colcount`` (n) receives the number of entries of each column of L (diagonal included),
    ``work`` (2n) workspace. Returns (nnz(L), flops) with flops = Σ_j colcount_j², the cost
    of a numeric factorisation in multiply-adds (up to a constant).
    """
    n = cp.shape[0] - 1
    ancestor = work[:n]
    flag = work[n:]
    _etree(cp, ci, parent, ancestor)
    for k in range(n):
        colcount[k] = 1
        flag[k] = -1
    for k in range(n):  # row k of L: the nodes of the etree reached from C(:,k)
        flag[k] = k
        for p in range(np.uint64(cp[k]), np.uint64(cp[k + 1])):
            i = ci[p]
            # i ≥ 0 here: k is an etree ancestor of every row i < k of C(:,k), so the walk
            # meets k or a node flagged for k before it could reach a root (parent −1)
            while i < k and flag[np.uint64(i)] != k:
                u = np.uint64(i)
                colcount[u] += 1
                flag[u] = k
                i = parent[u]
    lp[0] = 0
    flops = 0.0
    for k in range(n):
        lp[k + 1] = lp[k] + colcount[k]
        flops += float(colcount[k]) * float(colcount[k])
    return lp[n], flops


@njit(cache=True)
def numeric_cholesky(cp, ci, cx, parent, lp, li, lx, x, stack, flag, nextp):  # pragma: no cover
    """L (CSC, diagonal first in each column) with C = L Lᵀ; C = upper(P A Pᵀ), ``parent`` and
    ``lp`` from :func:`symbolic_cholesky` of this very pattern (the row-pattern walks index
    unsigned and rely on ``parent`` being C's elimination tree: with a stale tree they could
    leave the arrays, and numba checks no bounds). Workspace: ``x`` (n float),
    ``stack``/``flag``/``nextp`` (n int).

    Returns 0 on success, or k+1 when the k-th pivot is not positive (A not SPD).
    """
    n = cp.shape[0] - 1
    for k in range(n):
        nextp[k] = lp[k]
        flag[k] = -1
        x[k] = 0.0
    for k in range(n):
        # nonzero pattern of row k of L (ereach), in topological order on the stack top
        top = n
        flag[k] = k
        for p in range(np.uint64(cp[k]), np.uint64(cp[k + 1])):
            i = ci[p]
            if i <= k:
                x[np.uint64(i)] += cx[p]
            length = 0
            while i < k and flag[np.uint64(i)] != k:
                u = np.uint64(i)
                stack[length] = i  # the path, reversed below onto the top of the stack
                length += 1
                flag[u] = k
                i = parent[u]
            while length > 0:
                length -= 1
                top -= 1
                stack[top] = stack[length]
        d = x[k]
        x[k] = 0.0
        for t in range(top, n):  # sparse triangular solve for row k
            i = stack[t]
            lki = x[i] / lx[lp[i]]
            x[i] = 0.0
            # unsigned indices: numba checks signed ones for negative-index wraparound, which
            # costs a third of the factorisation's time here
            for p in range(np.uint64(lp[i] + 1), np.uint64(nextp[i])):
                x[np.uint64(li[p])] -= lx[p] * lki
            d -= lki * lki
            p = nextp[i]
            nextp[i] = p + 1
            li[p] = k
            lx[p] = lki
        if not d > 0.0:
            return k + 1
        p = nextp[k]
        nextp[k] = p + 1
        li[p] = k
        lx[p] = np.sqrt(d)
    return 0


@njit(cache=True)
def inverse_diagonal(lp, lx, dinv):  # pragma: no cover - compiled
    """dinv[j] = 1 / L_jj (the solves multiply: a division would sit on their critical path)."""
    for j in range(dinv.shape[0]):
        dinv[j] = 1.0 / lx[lp[j]]


@njit(cache=True)
def cholesky_solve(lp, li, lx, dinv, perm, b, x, y):  # pragma: no cover - compiled
    """x = A⁻¹ b with P A Pᵀ = L Lᵀ (``dinv`` from :func:`inverse_diagonal`; ``y`` n
    workspace; ``x`` may not alias ``b``). The backward sweep's dot products use four partial
    sums (a fixed order: the result is deterministic).

    ``b`` and ``x`` may be shorter than the factor (nb < n): then x = R A⁻¹ Rᵀ b with R the
    restriction to the first nb unknowns (b padded with zeros), which is still SPD; used when
    pores were removed since the factorisation."""
    n = lp.shape[0] - 1
    nb = b.shape[0]
    for k in range(n):
        i = perm[k]
        y[k] = b[i] if i < nb else 0.0
    one = np.uint64(1)
    for j in range(n):  # L y = P b (unsigned indices, see numeric_cholesky)
        yj = y[j] * dinv[j]
        y[j] = yj
        for p in range(np.uint64(lp[j] + 1), np.uint64(lp[j + 1])):
            y[np.uint64(li[p])] -= lx[p] * yj
    for j in range(n - 1, -1, -1):  # Lᵀ z = y
        p = np.uint64(lp[j] + 1)
        stop = np.uint64(lp[j + 1])
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        s3 = 0.0
        while p + np.uint64(3) < stop:
            s0 += lx[p] * y[np.uint64(li[p])]
            s1 += lx[p + one] * y[np.uint64(li[p + one])]
            s2 += lx[p + np.uint64(2)] * y[np.uint64(li[p + np.uint64(2)])]
            s3 += lx[p + np.uint64(3)] * y[np.uint64(li[p + np.uint64(3)])]
            p += np.uint64(4)
        while p < stop:
            s0 += lx[p] * y[np.uint64(li[p])]
            p += one
        y[j] = (y[j] - ((s0 + s1) + (s2 + s3))) * dinv[j]
    for k in range(n):
        i = perm[k]
        if i < nb:
            x[i] = y[k]


@njit(cache=True)
def _dot(a, b):  # pragma: no cover - compiled
    """aᵀb with four partial sums (fixed order, deterministic)."""
    n = a.shape[0]
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    s3 = 0.0
    i = 0
    while i + 3 < n:
        s0 += a[i] * b[i]
        s1 += a[i + 1] * b[i + 1]
        s2 += a[i + 2] * b[i + 2]
        s3 += a[i + 3] * b[i + 3]
        i += 4
    while i < n:
        s0 += a[i] * b[i]
        i += 1
    return (s0 + s1) + (s2 + s3)


# --------------------------------------------------------------------------------------------
# conjugate gradients


@njit(cache=True)
def _precondition(lp, li, lx, dinv, perm, diag, r, z, y):  # pragma: no cover - compiled
    """z = M⁻¹ r for the (possibly differently sized) factor; see :func:`pcg`."""
    n = r.shape[0]
    nf = lp.shape[0] - 1
    if nf >= n:
        cholesky_solve(lp, li, lx, dinv, perm, r, z, y)
        return
    # pores appended since the factorisation: the factor on the first nf, Jacobi on the rest
    cholesky_solve(lp, li, lx, dinv, perm, r[:nf], z[:nf], y)
    for i in range(nf, n):
        z[i] = r[i] / diag[i]


@njit(cache=True)
def pcg(
    ia, ib, gi, m, diag, b, x, atol, max_it, lp, li, lx, dinv, perm, r, z, pvec, q, y
):  # pragma: no cover - compiled
    """Preconditioned CG on L x = b (L in throat form) from the guess in ``x`` (in place).

    Preconditioner: the Cholesky factor (lp, li, lx, dinv, perm) of some SPD matrix (exact for
    L itself, or lagged), of any size nf: when the system has n ≠ nf unknowns (pores added or
    removed at the lines since the factorisation, ids kept), it is applied to the first
    min(n, nf) unknowns (see :func:`cholesky_solve`) and unknowns nf … n − 1 are scaled by
    1/diag — a block-diagonal SPD preconditioner. Stops when the recursively updated residual
    ‖r‖₂ ≤ ``atol`` (also checked before the first iteration) or after ``max_it`` iterations.
    Workspace r, z, pvec, q (n) and y (nf). Returns (iterations, ‖r‖₂, status): status 1
    converged, 0 iteration cap, −1 breakdown (pᵀLp ≤ 0 or a non-finite value: not SPD).
    """
    ei = np.empty(0, np.int64)
    ef = np.empty(0, np.float64)
    return _pcg(
        ia, ib, gi, m, diag, b, x, atol, max_it, lp, li, lx, dinv, perm, r, z, pvec, q, y,
        False, ei, ei, ef, ef, 0, ef, ef,
    )  # fmt: skip


@njit(cache=True)
def smoothed_pcg(
    ia, ib, gi, m, diag, b, x, atol, max_it, lp, li, lx, dinv, perm, r, z, pvec, q, y,
    indptr, indices, data, ldinv, sweeps, t, u,
):  # pragma: no cover - compiled  # fmt: skip
    """:func:`pcg` with the factor wrapped in Gauss–Seidel smoothing on the current matrix
    (:func:`smoothed_precondition`); (indptr, indices, data) its off-diagonal CSR from
    :func:`offdiagonal_csr`, ``ldinv`` = 1/diag, workspace t, u (n)."""
    return _pcg(
        ia, ib, gi, m, diag, b, x, atol, max_it, lp, li, lx, dinv, perm, r, z, pvec, q, y,
        True, indptr, indices, data, ldinv, sweeps, t, u,
    )  # fmt: skip


@njit(cache=True)
def _pcg(
    ia, ib, gi, m, diag, b, x, atol, max_it, lp, li, lx, dinv, perm, r, z, pvec, q, y,
    smooth, indptr, indices, data, ldinv, sweeps, t, u,
):  # pragma: no cover - compiled  # fmt: skip
    n = b.shape[0]
    rnorm = residual(ia, ib, gi, m, diag, x, b, r)
    if rnorm <= atol:
        return 0, rnorm, 1
    if not np.isfinite(rnorm):
        return 0, rnorm, -1
    if smooth:
        smoothed_precondition(
            lp, li, lx, dinv, perm, diag, indptr, indices, data, ldinv, sweeps, r, z, t, u, y
        )
    else:
        _precondition(lp, li, lx, dinv, perm, diag, r, z, y)
    for i in range(n):
        pvec[i] = z[i]
    rz = _dot(r, z)
    for it in range(1, max_it + 1):
        pq = laplacian_product(ia, ib, gi, m, diag, pvec, q)
        if not (pq > 0.0 and np.isfinite(pq)):
            return it, rnorm, -1
        alpha = rz / pq
        for i in range(n):
            x[i] += alpha * pvec[i]
            r[i] -= alpha * q[i]
        rnorm = np.sqrt(_dot(r, r))
        if rnorm <= atol:
            return it, rnorm, 1
        if not np.isfinite(rnorm):
            return it, rnorm, -1
        if smooth:
            smoothed_precondition(
                lp, li, lx, dinv, perm, diag, indptr, indices, data, ldinv, sweeps, r, z, t, u, y
            )
        else:
            _precondition(lp, li, lx, dinv, perm, diag, r, z, y)
        rz_new = _dot(r, z)
        beta = rz_new / rz
        rz = rz_new
        for i in range(n):
            pvec[i] = z[i] + beta * pvec[i]
    return max_it, rnorm, 0


# --------------------------------------------------------------------------------------------
# Gauss–Seidel smoothing around a lagged factor (large networks, see flow._LaggedCholeskyCG)


@njit(cache=True)
def offdiagonal_csr(ia, ib, gi, m, indptr, indices, data, cursor):  # pragma: no cover
    """The off-diagonal part of L (entries −g) in CSR, from the internal throats.

    ``indptr`` (n+1), ``indices``/``data`` (capacity 2m), ``cursor`` (n) workspace. A row
    lists its throats in throat order; parallel throats stay separate entries (they add up in
    every product)."""
    n = indptr.shape[0] - 1
    for i in range(n + 1):
        indptr[i] = 0
    for k in range(m):
        indptr[ia[k] + 1] += 1
        indptr[ib[k] + 1] += 1
    for i in range(n):
        indptr[i + 1] += indptr[i]
        cursor[i] = indptr[i]
    for k in range(m):
        a = ia[k]
        b = ib[k]
        p = cursor[a]
        indices[p] = b
        data[p] = -gi[k]
        cursor[a] = p + 1
        p = cursor[b]
        indices[p] = a
        data[p] = -gi[k]
        cursor[b] = p + 1


@njit(cache=True)
def gauss_seidel(indptr, indices, data, ldinv, b, x, forward):  # pragma: no cover - compiled
    """One Gauss–Seidel sweep on (D + O) x = b in place (O off-diagonal CSR, ``ldinv`` = 1/D):
    rows in increasing order when ``forward``, else in decreasing order."""
    n = ldinv.shape[0]
    for k in range(n):
        i = k if forward else n - 1 - k
        s = b[i]
        for p in range(np.uint64(indptr[i]), np.uint64(indptr[i + 1])):
            s -= data[p] * x[np.uint64(indices[p])]
        x[i] = s * ldinv[i]


@njit(cache=True)
def csr_residual(indptr, indices, data, diag, b, x, r):  # pragma: no cover - compiled
    """r = b − (D + O) x."""
    for i in range(diag.shape[0]):
        s = b[i] - diag[i] * x[i]
        for p in range(np.uint64(indptr[i]), np.uint64(indptr[i + 1])):
            s -= data[p] * x[np.uint64(indices[p])]
        r[i] = s


@njit(cache=True)
def smoothed_precondition(
    lp, li, lx, dinv, perm, diag, indptr, indices, data, ldinv, sweeps, r, z, t, u, y
):  # pragma: no cover - compiled
    """z = B r: ``sweeps`` forward Gauss–Seidel sweeps on L z = r from zero, the factor's
    correction z += M⁻¹ (r − L z), as many backward sweeps. With M SPD and the backward sweeps
    the transpose of the forward ones, B is symmetric positive definite (a symmetric multiplicative
    combination), as CG needs; it damps the high-frequency error that the lagged factor leaves
    behind where conductances changed since it was made."""
    n = r.shape[0]
    for i in range(n):
        z[i] = 0.0
    for _ in range(sweeps):
        gauss_seidel(indptr, indices, data, ldinv, r, z, True)
    csr_residual(indptr, indices, data, diag, r, z, t)
    _precondition(lp, li, lx, dinv, perm, diag, t, u, y)
    for i in range(n):
        z[i] += u[i]
    for _ in range(sweeps):
        gauss_seidel(indptr, indices, data, ldinv, r, z, False)


@njit(cache=True)
def throat_flows(
    pores, g, p, p_in, p_out, inlet, outlet, width, direction, d, q, vel
):  # pragma: no cover
    """Throat flows Q = g·(p_a − p_b) (reservoir ends at p_in / p_out), velocities
    v = Q/(w·d)·direction; returns (flow out of the inlet, flow into the outlet)."""
    q_in = 0.0
    q_out = 0.0
    for t in range(pores.shape[0]):
        a = pores[t, 0]
        b = pores[t, 1]
        pa = p[a] if a >= 0 else (p_in if a == inlet else p_out)
        pb = p[b] if b >= 0 else (p_in if b == inlet else p_out)
        qt = g[t] * (pa - pb)
        q[t] = qt
        f = qt / (width[t] * d)
        vel[t, 0] = f * direction[t, 0]
        vel[t, 1] = f * direction[t, 1]
        if a == inlet:
            q_in += qt
        elif a == outlet:
            q_out -= qt
        if b == inlet:
            q_in -= qt
        elif b == outlet:
            q_out += qt
    return q_in, q_out


# --------------------------------------------------------------------------------------------
# throat geometry and conductance


@njit(cache=True, error_model="numpy")
def throat_geometry(
    x,
    y,
    lx,
    triangles,
    shifts,
    edges,
    edge_shift,
    edge_triangles,
    hull,
    hull_top,
    y_in,
    y_out,
    lines,
    min_fraction,
    inlet,
    outlet,
    width,
    length,
    direction,
    pores,
    bx,
    by,
):  # pragma: no cover - compiled
    """All throats of a triangulation in one pass, with the arithmetic (and so the values)
    of :func:`porenet.throats.build_throats`: barycentres ``bx``/``by`` (x not yet wrapped),
    ``width``, ``length``, ``direction`` and ``pores`` (E,2); hull throats end on the lines
    (``lines`` True) or at the midpoint of their hull edge."""
    third = 1.0 / 3.0
    inv_lx = 1.0 / lx
    for t in range(triangles.shape[0]):
        a = triangles[t, 0]
        b = triangles[t, 1]
        c = triangles[t, 2]
        s = shifts[t, 0] + shifts[t, 1] + shifts[t, 2]
        bx[t] = (x[a] + x[b] + x[c] + lx * s) * third
        by[t] = (y[a] + y[b] + y[c]) * third
    for e in range(edges.shape[0]):
        i = edges[e, 0]
        j = edges[e, 1]
        ex = x[j] + edge_shift[e] * lx - x[i]
        ey = y[j] - y[i]
        width[e] = np.sqrt(ex * ex + ey * ey)
        t0 = edge_triangles[e, 0]
        t1 = edge_triangles[e, 1]
        pores[e, 0] = t0
        pores[e, 1] = t1
        if t1 < 0:  # hull: below
            continue
        dx = bx[t1] - bx[t0]
        dx -= lx * np.rint(dx * inv_lx)
        dy = by[t1] - by[t0]
        ln = np.sqrt(dx * dx + dy * dy)
        length[e] = ln
        direction[e, 0] = dx / ln
        direction[e, 1] = dy / ln
    for k in range(hull.shape[0]):
        e = hull[k]
        t0 = edge_triangles[e, 0]
        top = hull_top[k]
        if lines:
            dx = bx[t0] - bx[t0]
            dx -= lx * np.rint(dx * inv_lx)
            dy = (y_in if top else y_out) - by[t0]
        else:
            i = edges[e, 0]
            j = edges[e, 1]
            mx = 0.5 * (x[i] + x[j] + edge_shift[e] * lx)
            dxh = mx - bx[t0]
            dx = dxh - lx * np.rint(dxh * inv_lx)
            dy = 0.5 * (y[i] + y[j]) - by[t0]
        ln = np.sqrt(dx * dx + dy * dy)
        direction[e, 0] = dx / ln
        if lines:
            direction[e, 1] = 1.0 if top else -1.0
        else:
            direction[e, 1] = dy / ln
        floor = min_fraction * width[e]
        length[e] = floor if floor > ln else ln
        pores[e, 1] = inlet if top else outlet


@njit(cache=True)
def conductance_exponent(
    w, ln, d, lower, knots, base, c0, c1, c2, c3, arg, seg
):  # pragma: no cover
    """First half of g = w·d·κ(w/d)/(μ·l): the segment of every w/d in the curve's table
    (``searchsorted(knots, w/d, 'right')``) and the argument of the exponential of its
    Hermite cubic of ln κ (PermeabilityCurve.kappa_over_d2's arithmetic). Returns
    False as soon as a w/d is below ``lower`` (or NaN) or a length is not positive: the
    caller then takes the checked path, which raises the error."""
    nk = knots.shape[0]
    # a uniform grid over [knots[0], knots[-1]) with the segment at each grid point: the
    # lookup starts there and steps to the exact segment (a binary search over the knots cost
    # most of this kernel; a third of the throats, touching grains, lie below knots[0])
    x0 = knots[0]
    x1 = knots[nk - 1]
    nb = 4 * nk
    inv_h = nb / (x1 - x0) if x1 > x0 else 0.0
    if not inv_h < np.inf:  # (knots a subnormal apart: start every search at knots[0])
        inv_h = 0.0
    start = np.empty(nb, np.int64)
    lo = 0
    for b in range(nb):
        xb = x0 + b / inv_h if inv_h > 0.0 else x0
        while lo < nk and knots[lo] <= xb:
            lo += 1
        start[b] = lo
    for t in range(w.shape[0]):
        xv = w[t] / d
        if not (xv >= lower and ln[t] > 0.0):
            return False
        if xv < x0:
            lo = 0
        elif xv >= x1:
            lo = nk
        else:  # the first knot > xv, from the grid point at or below xv (either way exact)
            lo = start[min(int((xv - x0) * inv_h), nb - 1)]
            while lo > 0 and knots[lo - 1] > xv:
                lo -= 1
            while lo < nk and knots[lo] <= xv:
                lo += 1
        seg[t] = lo
        dx = xv - base[lo]
        arg[t] = c0[lo] + dx * (c1[lo] + dx * (c2[lo] + dx * c3[lo]))
    return True


@njit(cache=True)
def changed_entries(w, ln, w0, l0, limit, out):  # pragma: no cover - compiled
    """Positions i where ``w[i] != w0[i]`` or ``ln[i] != l0[i]`` (as numpy's ``!=``: NaN is
    always changed, ±0 equal), written to ``out``; returns their number, or −1 as soon as
    there are more than ``limit`` (the caller then evaluates everything)."""
    c = 0
    for i in range(w.shape[0]):
        if w[i] != w0[i] or ln[i] != l0[i]:
            if c == limit:
                return -1
            out[c] = i
            c += 1
    return c


@njit(cache=True)
def conductance_finish(w, ln, d, mu, kexp, seg, nk, kinf, xn, kn, g):  # pragma: no cover
    """Second half: κ/d² = exp(arg) (computed by numpy between the two halves, so the values
    equal the curve's), the dilute rule above the table, then g = w·d·κ/(μ·l)."""
    dd = d * d
    for t in range(w.shape[0]):
        k = kexp[t]
        if seg[t] == nk:
            r = xn / (w[t] / d)
            k = kinf - (kinf - kn) * (r * r)
        g[t] = w[t] * d * (k * dd) / (mu * ln[t])
