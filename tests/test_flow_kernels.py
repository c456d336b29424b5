"""The compiled kernels of the pressure solve and the throats against plain-numpy references,
and the compiled solver against the scipy LU cross-check on a run's sequence of networks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from porenet import _flow_kernels as k
from porenet.curve import PermeabilityCurve
from porenet.errors import SolverError
from porenet.flow import (
    INLET,
    OUTLET,
    PressureSolver,
    _LaggedCholeskyCG,
    _Structure,
    throat_conductance,
)
from porenet.throats import _build_throats_numpy, build_throats

try:
    import petsc4py  # noqa: F401

    HAVE_PETSC = True
except ImportError:  # pragma: no cover
    HAVE_PETSC = False
requires_petsc = pytest.mark.skipif(not HAVE_PETSC, reason="petsc4py not installed")


def random_network(n: int, e: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A connected random pore graph: a chain (so every pore reaches the reservoirs), extra
    random throats (parallel ones and self-loops included) and reservoir throats."""
    rng = np.random.default_rng(seed)
    chain = np.column_stack([np.arange(n - 1), np.arange(1, n)])
    extra = rng.integers(0, n, size=(e, 2))
    res = np.array([[0, INLET], [n - 1, OUTLET], [INLET, n // 2], [OUTLET, INLET]])
    pores = np.concatenate([chain, extra, res, chain[:2]]).astype(np.int64)
    rng.shuffle(pores)
    g = np.exp(rng.uniform(-3, 3, pores.shape[0]))
    return pores, g


def dense_reference(pores: np.ndarray, g: np.ndarray, n: int):
    """L, c_in, c_out from the previous (scipy) assembly."""
    st = _Structure(pores, n)
    L = sp.csr_matrix((st.S @ g, st.indices, st.indptr), shape=(n, n)).toarray()
    c_in, c_out = st.reservoir_coefficients(g)
    return L, c_in, c_out


def throat_form(pores, g, n, scale=1.0):
    e = pores.shape[0]
    diag, c_in, c_out = np.empty(n), np.empty(n), np.empty(n)
    ia, ib, gi = np.empty(e, np.int64), np.empty(e, np.int64), np.empty(e)
    m = k.throat_system(pores, g, scale, INLET, OUTLET, diag, c_in, c_out, ia, ib, gi)
    return diag, c_in, c_out, ia, ib, gi, m


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_throat_system_and_products_match_numpy(seed):
    n = 23
    pores, g = random_network(n, 30, seed)
    L, c_in_ref, c_out_ref = dense_reference(pores, g, n)
    diag, c_in, c_out, ia, ib, gi, m = throat_form(pores, g, n)
    np.testing.assert_allclose(diag, np.diag(L), rtol=1e-14)
    np.testing.assert_allclose(c_in, c_in_ref, rtol=1e-14)
    np.testing.assert_allclose(c_out, c_out_ref, rtol=1e-14)
    x = np.random.default_rng(seed).standard_normal(n)
    y = np.empty(n)
    xy = k.laplacian_product(ia, ib, gi, m, diag, x, y)
    np.testing.assert_allclose(y, L @ x, rtol=1e-12, atol=1e-12 * np.abs(L).max())
    assert xy == pytest.approx(x @ L @ x, rel=1e-12)
    b = np.ones(n)
    r = np.empty(n)
    assert k.residual(ia, ib, gi, m, diag, x, b, r) == pytest.approx(np.linalg.norm(b - L @ x))
    np.testing.assert_allclose(r, b - L @ x, atol=1e-12 * np.abs(L).max())


@pytest.mark.parametrize("seed", [0, 3])
def test_floating_pores_matches_connected_components(seed):
    n = 40
    rng = np.random.default_rng(seed)
    pores = rng.integers(0, n, size=(35, 2)).astype(np.int64)
    pores = np.concatenate([pores, [[0, INLET], [5, OUTLET]]])
    g = np.ones(pores.shape[0])
    diag, c_in, c_out, ia, ib, gi, m = throat_form(pores, g, n)
    got = k.floating_pores(ia, ib, m, c_in, c_out, np.empty(n, np.int64))
    graph = sp.coo_matrix((np.ones(m), (ia[:m], ib[:m])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    touched = np.unique(label[(c_in > 0) | (c_out > 0)])
    expect = np.flatnonzero(~np.isin(label, touched))
    np.testing.assert_array_equal(got, expect)


def factorise(pores, g, n, perm, row_dtype=np.int64, pattern=None):
    """The kernels' factorisation of the network's L in the order ``perm``; ``pattern`` (a
    dict, optional) receives C = upper(P L Pᵀ) and the elimination tree."""
    diag, c_in, c_out, ia, ib, gi, m = throat_form(pores, g, n)
    pinv = np.empty(n, np.int64)
    pinv[perm] = np.arange(n)
    e = pores.shape[0]
    cp, ci, cx = np.empty(n + 1, np.int64), np.empty(n + e, np.int64), np.empty(n + e)
    k.permute_upper(ia, ib, gi, m, diag, pinv, cp, ci, cx, np.empty(n, np.int64))
    parent, cc, lp = np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n + 1, np.int64)
    lnz, flops = k.symbolic_cholesky(cp, ci, parent, cc, lp, np.empty(2 * n, np.int64))
    li, lx = np.empty(lnz, row_dtype), np.empty(lnz)
    w = [np.empty(n, np.int64) for _ in range(3)]
    status = k.numeric_cholesky(cp, ci, cx, parent, lp, li, lx, np.empty(n), *w)
    if pattern is not None:
        pattern.update(cp=cp, ci=ci, cx=cx, parent=parent)
    return status, lp, li, lx, (diag, c_in, c_out, ia, ib, gi, m), flops


@pytest.mark.parametrize("seed", [0, 1, 4])
def test_cholesky_matches_numpy(seed):
    n = 31
    pores, g = random_network(n, 40, seed)
    L, c_in, _ = dense_reference(pores, g, n)
    perm = np.random.default_rng(seed).permutation(n).astype(np.int64)
    status, lp, li, lx, _, flops = factorise(pores, g, n, perm)
    assert status == 0
    fac = np.zeros((n, n))
    for j in range(n):
        fac[li[lp[j] : lp[j + 1]], j] = lx[lp[j] : lp[j + 1]]
        assert li[lp[j]] == j  # diagonal first
    ref = np.linalg.cholesky(L[np.ix_(perm, perm)])
    np.testing.assert_allclose(fac, ref, atol=1e-12 * np.abs(ref).max())
    assert flops == pytest.approx(float(((np.abs(ref) > 0).sum(axis=0) ** 2).sum()), rel=0.5)
    x, y, dinv = np.empty(n), np.empty(n), np.empty(n)
    k.inverse_diagonal(lp, lx, dinv)
    k.cholesky_solve(lp, li, lx, dinv, perm, c_in, x, y)
    np.testing.assert_allclose(x, np.linalg.solve(L, c_in), rtol=1e-10)


def _up_looking_reference(cp, ci, cx, parent, lp):
    """Plain-Python statement of numeric_cholesky, operation for operation (same order of
    every floating-point operation), so the kernel must agree with it bit for bit."""
    n = cp.size - 1
    nextp = lp[:-1].copy()
    li = np.zeros(lp[n], np.int64)
    lx = np.zeros(lp[n])
    x = np.zeros(n)
    flag = np.full(n, -1)
    for kk in range(n):
        top, stack = [], []
        flag[kk] = kk
        for p in range(cp[kk], cp[kk + 1]):
            i = ci[p]
            if i <= kk:
                x[i] += cx[p]
            path = []
            while i < kk and flag[i] != kk:
                path.append(i)
                flag[i] = kk
                i = parent[i]
            stack = path + stack  # (the kernel's stack top: the latest path first)
        top = stack
        d = x[kk]
        x[kk] = 0.0
        for i in top:
            lki = x[i] / lx[lp[i]]
            x[i] = 0.0
            for p in range(lp[i] + 1, nextp[i]):
                x[li[p]] -= lx[p] * lki
            d -= lki * lki
            li[nextp[i]], lx[nextp[i]] = kk, lki
            nextp[i] += 1
        li[nextp[kk]], lx[nextp[kk]] = kk, np.sqrt(d)
        nextp[kk] += 1
    return li, lx


@pytest.mark.parametrize("seed", [0, 5])
def test_numeric_cholesky_is_bit_for_bit_its_reference(seed):
    """The kernels index unsigned for speed; the arithmetic must stay the reference's exactly
    (a run's bits depend on it)."""
    n = 40
    pores, g = random_network(n, 60, seed)
    perm = np.random.default_rng(seed).permutation(n).astype(np.int64)
    c = {}
    # int32 rows, as the solver keeps them
    status, lp, li, lx, _, _ = factorise(pores, g, n, perm, np.int32, pattern=c)
    assert status == 0
    ref_li, ref_lx = _up_looking_reference(c["cp"], c["ci"], c["cx"], c["parent"], lp)
    np.testing.assert_array_equal(li, ref_li)
    assert np.array_equal(lx, ref_lx)  # bit for bit, not to a tolerance


def test_cholesky_reports_a_singular_matrix():
    n = 6
    pores = np.array([[0, 1], [1, 2], [3, 4], [4, 5], [0, INLET]], dtype=np.int64)  # 3–5 float
    status, *_ = factorise(pores, np.ones(5), n, np.arange(n, dtype=np.int64))
    assert status > 0


@pytest.mark.parametrize("lagged", [False, True])
def test_pcg_matches_numpy(lagged):
    n = 29
    pores, g = random_network(n, 35, 7)
    L, c_in, c_out = dense_reference(pores, g, n)
    b = 2.0 * c_in + 0.5 * c_out
    g_pc = g * np.exp(0.3 * np.random.default_rng(1).standard_normal(g.size)) if lagged else g
    perm = np.arange(n, dtype=np.int64)
    status, lp, li, lx, _, _ = factorise(pores, g_pc, n, perm)
    diag, c_in, c_out, ia, ib, gi, m = throat_form(pores, g, n)
    dinv = np.empty(n)
    k.inverse_diagonal(lp, lx, dinv)
    x = np.zeros(n)
    ws = [np.empty(n) for _ in range(5)]
    its, rnorm, st = k.pcg(ia, ib, gi, m, diag, b, x, 1e-13, 200, lp, li, lx, dinv, perm, *ws)
    assert st == 1 and rnorm <= 1e-13
    assert (its <= 2) if not lagged else (its > 1)
    np.testing.assert_allclose(x, np.linalg.solve(L, b), rtol=1e-10)
    if lagged:
        x[:] = 0.0
        its, _, st = k.pcg(ia, ib, gi, m, diag, b, x, 1e-30, 2, lp, li, lx, dinv, perm, *ws)
        assert st == 0 and its == 2  # iteration cap


@pytest.mark.parametrize("n_system", [24, 29, 33])
def test_pcg_with_a_factor_of_another_size(n_system):
    """After pores were gained or lost at a line the lagged factor has another size nf: the
    preconditioner is R A⁻¹ Rᵀ on the first min(n, nf) pores and Jacobi on the rest."""
    nf = 29
    pores_f, g_f = random_network(nf, 35, 3)
    A_f, _, _ = dense_reference(pores_f, g_f, nf)
    perm = np.random.default_rng(5).permutation(nf).astype(np.int64)
    status, lp, li, lx, _, _ = factorise(pores_f, g_f, nf, perm)
    assert status == 0
    dinv = np.empty(nf)
    k.inverse_diagonal(lp, lx, dinv)
    pores, g = random_network(n_system, 40, 4)
    A, c_in, c_out = dense_reference(pores, g, n_system)
    diag, c_in, c_out, ia, ib, gi, m = throat_form(pores, g, n_system)
    # the preconditioner against its definition
    r = np.random.default_rng(6).standard_normal(n_system)
    z, y = np.empty(n_system), np.empty(nf)
    k._precondition(lp, li, lx, dinv, perm, diag, r, z, y)
    c = min(n_system, nf)
    ref = np.empty(n_system)
    pad = np.zeros(nf)
    pad[:c] = r[:c]
    ref[:c] = np.linalg.solve(A_f, pad)[:c]
    ref[c:] = r[c:] / np.diag(A)[c:]
    np.testing.assert_allclose(z, ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())
    # CG with it converges to the system's solution
    b = 2.0 * c_in + 0.5 * c_out
    x = np.zeros(n_system)
    ws = [np.empty(n_system) for _ in range(4)] + [np.empty(nf)]
    its, rnorm, st = k.pcg(ia, ib, gi, m, diag, b, x, 1e-13, 500, lp, li, lx, dinv, perm, *ws)
    assert st == 1 and rnorm <= 1e-13
    np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pore_graph_is_scipys_sorted_pattern_and_gives_the_same_ordering(seed):
    """The compiled pore graph equals scipy's COO → CSR (duplicates summed, indices sorted),
    parallel throats and isolated pores included, so the fill-reducing ordering sees the graph
    it saw before and returns the same order."""
    from porenet.cholesky import import_petsc
    from porenet.flow import FillReducingOrdering, fill_reducing_ordering_name

    rng = np.random.default_rng(seed)
    n = 300
    ia = rng.integers(0, n - 5, 900)  # the last pores isolated
    ib = (ia + rng.integers(1, 6, ia.size)) % (n - 5)
    ia, ib = np.r_[ia, ia[:40]], np.r_[ib, ib[:40]]  # parallel throats
    keep = ia != ib
    ia, ib = ia[keep], ib[keep]
    indptr, indices = k.pore_graph(n, ia, ib, ia.size)
    ref = sp.coo_matrix(
        (np.ones(2 * ia.size + n), (np.r_[ia, ib, np.arange(n)], np.r_[ib, ia, np.arange(n)])),
        shape=(n, n),
    ).tocsr()
    ref.sum_duplicates()
    ref.sort_indices()
    assert np.array_equal(indptr, ref.indptr) and np.array_equal(indices, ref.indices)
    PETSc = import_petsc()
    it = PETSc.IntType
    mat = PETSc.Mat().createAIJWithArrays(
        (n, n), (ref.indptr.astype(it), ref.indices.astype(it), ref.data), comm=PETSc.COMM_SELF
    )
    mat.assemble()
    rperm, _ = mat.getOrdering(fill_reducing_ordering_name(PETSc))
    expected = np.array(rperm.getIndices(), dtype=np.int64)
    mat.destroy()
    ordering = FillReducingOrdering()
    assert np.array_equal(ordering(n, ia, ib), expected)
    assert np.array_equal(np.sort(expected), np.arange(n))


def test_ordering_without_petsc_is_scipys_reverse_cuthill_mckee(monkeypatch):
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    import porenet.flow as flow
    from porenet.errors import InputError

    def no_petsc():
        raise InputError("no petsc4py here")

    monkeypatch.setattr(flow, "import_petsc", no_petsc)
    n = 40
    ia = np.arange(n - 1)
    ib = ia + 1
    ordering = flow.FillReducingOrdering()
    assert ordering.name == "rcm (scipy)"
    graph = sp.csr_matrix(sp.eye(n) + sp.diags([1, 1], [-1, 1], shape=(n, n)))
    expected = reverse_cuthill_mckee(graph, symmetric_mode=True)
    assert np.array_equal(ordering(n, ia, ib), expected)


def test_offdiagonal_csr_matches_scipy():
    n = 31
    pores, g = random_network(n, 40, 8)
    L, _, _ = dense_reference(pores, g, n)
    diag, c_in, c_out, ia, ib, gi, m = throat_form(pores, g, n)
    indptr, cursor = np.empty(n + 1, np.int64), np.empty(n, np.int64)
    indices, data = np.empty(2 * m, np.int64), np.empty(2 * m)
    k.offdiagonal_csr(ia, ib, gi, m, indptr, indices, data, cursor)
    off = sp.csr_matrix((data, indices, indptr), shape=(n, n)).toarray()  # (sums duplicates)
    np.testing.assert_allclose(off, L - np.diag(np.diag(L)), rtol=1e-14, atol=0)
    assert indptr[-1] == 2 * m  # parallel throats stay separate entries


def _dense_gauss_seidel(a, b, x, forward):
    x = x.copy()
    rows = range(len(b)) if forward else range(len(b) - 1, -1, -1)
    for i in rows:
        x[i] = (b[i] - a[i] @ x + a[i, i] * x[i]) / a[i, i]
    return x


def _smoothing_operands(n, seed):
    pores, g = random_network(n, 40, seed)
    L, c_in, c_out = dense_reference(pores, g, n)
    diag, c_in, c_out, ia, ib, gi, m = throat_form(pores, g, n)
    indptr, cursor = np.empty(n + 1, np.int64), np.empty(n, np.int64)
    indices, data = np.empty(2 * m, np.int64), np.empty(2 * m)
    k.offdiagonal_csr(ia, ib, gi, m, indptr, indices, data, cursor)
    return L, (pores, g), (diag, c_in, c_out, ia, ib, gi, m), (indptr, indices, data)


@pytest.mark.parametrize("forward", [True, False])
def test_gauss_seidel_and_csr_residual_match_numpy(forward):
    n = 27
    L, _, (diag, *_), (indptr, indices, data) = _smoothing_operands(n, 9)
    rng = np.random.default_rng(2)
    b, x0 = rng.standard_normal(n), rng.standard_normal(n)
    x = x0.copy()
    k.gauss_seidel(indptr, indices, data, 1.0 / diag, b, x, forward)
    np.testing.assert_allclose(x, _dense_gauss_seidel(L, b, x0, forward), rtol=1e-12)
    r = np.empty(n)
    k.csr_residual(indptr, indices, data, diag, b, x0, r)
    np.testing.assert_allclose(r, b - L @ x0, rtol=1e-12, atol=1e-12 * np.abs(b).max())


@pytest.mark.parametrize("lx_dtype", [np.float64, np.float32])
def test_smoothed_preconditioner_is_its_definition_and_symmetric_positive_definite(lx_dtype):
    """B r = GS_b(GS_f(r) + M⁻¹(r − L GS_f(r))), with M a lagged factor (of other
    conductances, stored in single or double precision): checked against dense numpy, and B
    symmetric positive definite, as CG needs."""
    n = 26
    L, (pores, g), (diag, *_), (indptr, indices, data) = _smoothing_operands(n, 10)
    g_lag = g * np.exp(0.5 * np.random.default_rng(3).standard_normal(g.size))
    perm = np.random.default_rng(4).permutation(n).astype(np.int64)
    status, lp, li, lx, _, _ = factorise(pores, g_lag, n, perm)
    assert status == 0
    M, _, _ = dense_reference(pores, g_lag, n)
    dinv = np.empty(n)
    k.inverse_diagonal(lp, lx, dinv)
    lx = lx.astype(lx_dtype)
    tol = 1e-12 if lx_dtype == np.float64 else 1e-5

    def apply(r, sweeps):
        z, t, u, y = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        k.smoothed_precondition(
            lp, li, lx, dinv, perm, diag, indptr, indices, data, 1.0 / diag, sweeps,
            r, z, t, u, y,
        )  # fmt: skip
        return z

    for sweeps in (1, 2):
        B = np.column_stack([apply(e, sweeps) for e in np.eye(n)])
        r = np.random.default_rng(sweeps).standard_normal(n)
        z = np.zeros(n)
        for _ in range(sweeps):
            z = _dense_gauss_seidel(L, r, z, True)
        z = z + np.linalg.solve(M, r - L @ z)
        for _ in range(sweeps):
            z = _dense_gauss_seidel(L, r, z, False)
        np.testing.assert_allclose(B @ r, z, rtol=tol, atol=tol * np.abs(z).max())
        np.testing.assert_allclose(B, B.T, rtol=0, atol=tol * np.abs(B).max())
        assert np.linalg.eigvalsh(0.5 * (B + B.T)).min() > 0.0


def test_smoothed_pcg_converges_in_fewer_iterations_than_the_lagged_factor_alone():
    """Both reach numpy's solution; smoothing the lagged factor saves iterations."""
    n = 60
    L, (pores, g), (diag, c_in, c_out, ia, ib, gi, m), csr = _smoothing_operands(n, 11)
    g_lag = g * np.exp(0.5 * np.random.default_rng(5).standard_normal(g.size))
    perm = np.arange(n, dtype=np.int64)
    _, lp, li, lx, _, _ = factorise(pores, g_lag, n, perm)
    dinv = np.empty(n)
    k.inverse_diagonal(lp, lx, dinv)
    b = 2.0 * c_in + 0.5 * c_out
    ws = [np.empty(n) for _ in range(5)]
    x_plain, x_smooth = np.zeros(n), np.zeros(n)
    its_plain, _, st_plain = k.pcg(
        ia, ib, gi, m, diag, b, x_plain, 1e-13, 500, lp, li, lx, dinv, perm, *ws
    )
    its_smooth, rnorm, st_smooth = k.smoothed_pcg(
        ia, ib, gi, m, diag, b, x_smooth, 1e-13, 500, lp, li, lx.astype(np.float32), dinv,
        perm, *ws, *csr, 1.0 / diag, 2, np.empty(n), np.empty(n),
    )  # fmt: skip
    assert st_plain == 1 and st_smooth == 1 and rnorm <= 1e-13
    exact = np.linalg.solve(L, b)
    np.testing.assert_allclose(x_smooth, exact, rtol=1e-9)
    np.testing.assert_allclose(x_plain, exact, rtol=1e-9)
    assert its_smooth < its_plain


def test_throat_flows_match_numpy():
    n = 17
    pores, g = random_network(n, 20, 3)
    rng = np.random.default_rng(3)
    p = rng.standard_normal(n)
    width = rng.uniform(1.0, 2.0, g.size)
    direction = rng.standard_normal((g.size, 2))
    q, vel = np.empty(g.size), np.empty((g.size, 2))
    q_in, q_out = k.throat_flows(
        pores, g, p, 2.0, 0.5, INLET, OUTLET, width, direction, 0.3, q, vel
    )
    ext = np.r_[p, 0.5, 2.0]  # index -2: outlet, -1: inlet
    q_ref = g * (ext[pores[:, 0]] - ext[pores[:, 1]])
    np.testing.assert_array_equal(q, q_ref)
    np.testing.assert_array_equal(vel, (q_ref / (width * 0.3))[:, None] * direction)
    s_in = (pores[:, 0] == INLET).astype(float) - (pores[:, 1] == INLET)
    s_out = (pores[:, 1] == OUTLET).astype(float) - (pores[:, 0] == OUTLET)
    assert q_in == pytest.approx(q_ref @ s_in, rel=1e-13, abs=1e-13)
    assert q_out == pytest.approx(q_ref @ s_out, rel=1e-13, abs=1e-13)


# ------------------------------------------------------------------------------------------
# a run's sequence of networks


def record_run(nx: int, steps: int, porosity: float = 0.71):
    from porenet.params import SimulationConfig
    from porenet.simulation import Simulation

    cfg = SimulationConfig().with_overrides(
        {
            "network.nx": nx,
            "network.ny": nx,
            "network.porosity": porosity,
            "run.checkpoint_every": 10**9,
            "dynamics.contact_rule": "slide",
        }
    )
    sim = Simulation(cfg)
    seq = []
    for _ in range(steps):
        sim.step()
        seq.append((sim.triangulation, sim.state.positions.copy(), sim.y_bounds))
    return sim, seq


@pytest.fixture(scope="module")
def run_sequence():
    return record_run(10, 30)


def test_throat_kernels_equal_numpy_reference_bitwise(run_sequence):
    sim, seq = run_sequence
    curve = sim.curve
    for tri, pos, (y_out, y_in) in seq[::6]:
        for res in ("lines", "outermost_grains"):
            a = build_throats(tri, pos, y_in, y_out, reservoir=res)
            b = _build_throats_numpy(tri, pos, y_in, y_out, reservoir=res)
            for f in ("grains", "pores", "width", "length", "direction", "barycentres"):
                np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
            d, mu = sim.diameter, 1e-3
            ref = a.width * d * (curve.kappa_over_d2(a.width / d) * (d * d)) / (mu * a.length)
            np.testing.assert_array_equal(throat_conductance(a.width, a.length, d, mu, curve), ref)


def test_conductance_kernel_covers_every_curve_rule():
    curve = PermeabilityCurve.load()
    x0, xn = curve.table_range
    d, mu = 30e-6, 1e-3
    w_over_d = np.r_[1.0 - 5e-7, 1.0, np.linspace(1.0, x0, 7), np.linspace(x0, xn, 40), xn, 5.0]
    w = w_over_d * d
    ln = np.linspace(0.3, 2.0, w.size) * d
    ref = w * d * (curve.kappa_over_d2(w / d) * (d * d)) / (mu * ln)
    np.testing.assert_array_equal(throat_conductance(w, ln, d, mu, curve), ref)
    from porenet.errors import InputError

    with pytest.raises(InputError, match="grains cannot overlap"):
        throat_conductance(np.r_[w, 0.9 * d], np.r_[ln, d], d, mu, curve)
    with pytest.raises(InputError, match="length"):
        throat_conductance(w, np.r_[ln[:-1], 0.0], d, mu, curve)


def test_conductance_segments_are_searchsorted_at_and_beside_every_knot():
    """The kernel finds each w/d's segment from a uniform grid and steps to it: it must be
    ``searchsorted(knots, w/d, 'right')`` exactly, at the knots, one ulp either side of them,
    at the grid points and at random, on the shipped curve and on a curve of two knots."""
    curve = PermeabilityCurve.load()
    rng = np.random.default_rng(3)
    d = 30e-6
    knots, *coefficients = curve._segments
    two_knots = (knots[[0, -1]], *(c[[0, 1, -1]] for c in coefficients))  # 3 segments
    tables = [curve._segments, two_knots]
    for knots, base, c0, c1, c2, c3 in tables:
        nk = knots.size
        grid = knots[0] + np.arange(4 * nk) * ((knots[-1] - knots[0]) / (4 * nk))
        x = np.concatenate(
            [knots, np.nextafter(knots, 0.0), np.nextafter(knots, 9.0), grid,
             np.nextafter(grid, 0.0), np.nextafter(grid, 9.0), rng.uniform(1.0, 4.0, 4000)]
        )  # fmt: skip
        w = x * d
        arg, seg = np.empty(w.size), np.empty(w.size, np.int64)
        lower = 1.0 - 1e-6
        ok = k.conductance_exponent(
            w, np.ones(w.size), d, lower, knots, base, c0, c1, c2, c3, arg, seg
        )
        assert ok
        np.testing.assert_array_equal(seg, np.searchsorted(knots, w / d, "right"))


def networks(sim, seq):
    out = []
    for tri, pos, (y_out, y_in) in seq:
        th = build_throats(tri, pos, y_in, y_out, reservoir=sim.config.flow.reservoir)
        g = throat_conductance(th.width, th.length, sim.diameter, 1e-3, sim.curve)
        out.append((th, g, len(tri.triangles)))
    return out


@pytest.fixture(params=["plain", "smoothed"])
def factor_path(request, monkeypatch):
    """The compiled solver's two ways of applying its factor: plain (the default below
    SMOOTHED_FROM_ENTRIES factor entries) and smoothed in single precision (forced here)."""
    if request.param == "smoothed":
        monkeypatch.setattr(_LaggedCholeskyCG, "SMOOTHED_FROM_ENTRIES", 0)
    return request.param


@requires_petsc
def test_compiled_solver_reproduces_scipy_lu_over_a_run(run_sequence, factor_path):
    from porenet.triangulation import triangulate

    sim, seq = run_sequence
    nets = networks(sim, seq)
    # a full re-triangulation (pores renumbered) in the middle of the sequence
    tri, pos, (y_out, y_in) = seq[15]
    full = triangulate(pos, sim.lx, y_in=y_in, y_out=y_out)
    th = build_throats(full, pos, y_in, y_out)
    nets.insert(
        16,
        (
            th,
            throat_conductance(th.width, th.length, sim.diameter, 1e-3, sim.curve),
            len(full.triangles),
        ),
    )
    args = (1000.0, 0.0, sim.lx, sim.ly, sim.diameter, 1e-3)
    fast, lu = PressureSolver("petsc", rtol=1e-12), PressureSolver("scipy")
    changed = 0
    prev = None
    for th, g, n in nets:
        a = fast.solve(th, g, n, *args)
        b = lu.solve(th, g, n, *args)
        np.testing.assert_allclose(a.pressure, b.pressure, rtol=0, atol=1e-11 * 1000.0)
        np.testing.assert_allclose(
            a.throat_flow, b.throat_flow, rtol=0, atol=1e-10 * abs(b.inlet_flow)
        )
        assert a.kappa_macro == pytest.approx(b.kappa_macro, rel=1e-11)
        assert a.rel_residual <= 1e-12
        assert abs(a.inlet_flow - a.outlet_flow) <= 1e-11 * a.inlet_flow
        if prev is not None and prev.shape == th.pores.shape:
            changed += not np.array_equal(prev, th.pores)
        prev = th.pores
    assert changed >= 5  # the sequence really flips edges
    assert fast.stats["topology_builds"] >= changed
    assert fast._compiled.smoothed == (factor_path == "smoothed")


def _split_throat(th, g, n, t):
    """The network with internal throat t = (a, b) replaced by a new pore n between a and b
    (two throats of twice the conductance): one pore and one throat more."""
    a, b = th.pores[t]
    fields = {}
    for name in ("grains", "pores", "width", "length", "direction", "barycentres"):
        arr = np.asarray(getattr(th, name))
        fields[name] = np.concatenate([arr, arr[t : t + 1]])
    fields["pores"][t] = [a, n]
    fields["pores"][-1] = [n, b]
    g2 = np.r_[g, g[t]]
    g2[t] *= 2.0
    g2[-1] *= 2.0
    return replace(th, **fields), g2, n + 1


@requires_petsc
def test_compiled_solver_keeps_its_factor_and_ordering_when_pores_come_and_go(
    run_sequence, factor_path
):
    """Pores gained or lost at a line resize the system; the solver keeps its lagged factor
    and ordering (extended, not redone) and still matches scipy's LU."""
    sim, seq = run_sequence
    nets = networks(sim, seq)
    internal = [np.flatnonzero((th.pores >= 0).all(axis=1)) for th, _, _ in nets]
    sequence = []
    for i, (th, g, n) in enumerate(nets):
        sequence.append((th, g, n))
        if i % 3 == 1:  # one pore more, then two, then back
            net1 = _split_throat(th, g, n, int(internal[i][5]))
            sequence.append(net1)
            sequence.append(_split_throat(*net1, int(internal[i][40])))
    args = (1000.0, 0.0, sim.lx, sim.ly, sim.diameter, 1e-3)
    fast, lu = PressureSolver("petsc", rtol=1e-12), PressureSolver("scipy")
    sizes = set()
    for th, g, n in sequence:
        a = fast.solve(th, g, n, *args)
        b = lu.solve(th, g, n, *args)
        np.testing.assert_allclose(a.pressure, b.pressure, rtol=0, atol=1e-11 * 1000.0)
        assert a.rel_residual <= 1e-12
        sizes.add(n)
    assert len(sizes) == 3
    resizes = sum(a[2] != b[2] for a, b in zip(sequence, sequence[1:], strict=False))
    assert resizes == 30
    # a resize does not force an ordering (a new solver per size ordered at every one of the
    # 30; here one at the start, and a few more when the work lost to the worse fill of the
    # extended ordering has paid for them, see _ordering_overdue)
    assert fast.stats["orderings"] <= resizes // 5
    assert fast.stats["pc_builds"] < len(sequence)


@requires_petsc
def test_fresh_compiled_solvers_are_deterministic(run_sequence):
    sim, seq = run_sequence
    nets = networks(sim, seq)
    args = (1000.0, 0.0, sim.lx, sim.ly, sim.diameter, 1e-3)
    runs = []
    for _ in range(2):
        s = PressureSolver("petsc")
        runs.append([s.solve(th, g, n, *args) for th, g, n in nets])
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a.pressure, b.pressure)
        assert a.iterations == b.iterations and a.refreshed == b.refreshed


@requires_petsc
def test_compiled_solver_detects_pores_cut_off_by_a_change(run_sequence):
    sim, seq = run_sequence
    th, g, n = networks(sim, seq[:1])[0]
    s = PressureSolver("petsc")
    s.solve(th, g, n, 1000.0, 0.0, sim.lx, sim.ly, sim.diameter, 1e-3)
    # cut pore 0 loose: every throat of it now joins the outlet (a self-contained change)
    pores = th.pores.copy()
    hit = np.flatnonzero((pores == 0).any(axis=1))
    for t in hit:
        other = pores[t, 1] if pores[t, 0] == 0 else pores[t, 0]
        pores[t] = [other, OUTLET] if other >= 0 else [other, OUTLET]
    pores[pores[:, 0] < 0] = [1, OUTLET]
    iso = replace(th, pores=pores)
    with pytest.raises(SolverError, match="connected to neither"):
        s.solve(iso, g, n, 1000.0, 0.0, sim.lx, sim.ly, sim.diameter, 1e-3)
    # the solver recovers on the next valid network
    ok = s.solve(th, g, n, 1000.0, 0.0, sim.lx, sim.ly, sim.diameter, 1e-3)
    assert ok.rel_residual <= 1e-12


def _refresh_cycles(cs: _LaggedCholeskyCG, iterations, solves: int) -> list[int]:
    """Lengths of the refresh cycles that ``want_refresh`` makes when the k-th solve after a
    refresh takes ``iterations(k)`` CG iterations (k = 1: with the exact factor)."""
    cycles, k = [], 0
    cs.start_cycle()
    for _ in range(solves):
        k += 1
        its = iterations(k)
        if its < 0:  # CG with the lagged factor failed after −its: rebuilt, solved again
            cs.lagged_solve_failed(-its)
            cycles.append(k)
            cs.start_cycle()
            k, its = 1, 1
        if cs.want_refresh(its, refresh_iterations=10**6):
            cycles.append(k)
            cs.start_cycle()
            k = 0
    return cycles


def _backoff_pattern(explore: int, cap: int, rounds: int) -> list[int]:
    """Cycle lengths after the first measurement when every re-measurement confirms that
    refreshing before every solve is cheapest: explore, 2·explore, … (≤ cap) short cycles,
    each followed by one cycle of two solves (the re-measurement)."""
    out, k = [], explore
    for _ in range(rounds):
        out += [1] * k + [2]
        k = min(2 * k, cap)
    return out


@pytest.mark.parametrize("explore", [16, 0])
def test_refresh_rule_refreshes_every_step_when_lagged_solves_cost_more_than_a_factor(explore):
    """The φ = 0.80 pattern: edge flips every step, 1 iteration with the exact factor, 45 with
    a factor one step old, a factorisation worth 16 iterations. Refreshing before every solve
    is cheapest (17 against 31 iterations' worth per step); the rule does it, re-measuring the
    lagged solve after 16, 32, 64, … such cycles (EXPLORE_AFTER, doubling up to EXPLORE_MAX).
    EXPLORE_AFTER = 0 is the rule before (the last solve predicts the next), which cannot see
    this and alternates."""
    cs = _LaggedCholeskyCG(4, 4)
    cs.factor_cost, cs.iteration_cost = 16.0, 1.0
    cs.EXPLORE_AFTER = cs.explore_after = explore
    cs.EXPLORE_MAX = 64
    cycles = _refresh_cycles(cs, lambda k: 1 if k == 1 else 45, 800)
    if explore:
        assert cycles[0] == 2  # the first lagged solve is measured once
        pattern = _backoff_pattern(explore, 64, 6)
        assert cycles[1 : 1 + len(pattern)] == pattern
        per_step = sum(16 + (1 if c == 1 else 1 + 45) for c in pattern) / sum(pattern)
        assert per_step < 1.1 * (16 + 1)  # nearly the optimum, 17 per step
    else:
        assert set(cycles) == {2}


def test_refresh_rule_measures_again_often_once_lagging_pays():
    """The interval between re-measurements returns to EXPLORE_AFTER when a re-measured
    lagged solve is cheap again (the flips stopped): the rule then keeps the factor."""
    cs = _LaggedCholeskyCG(4, 4)
    cs.factor_cost, cs.iteration_cost = 16.0, 1.0
    steps = [0]

    def its(k):
        steps[0] += 1
        return 1 if k == 1 else (45 if steps[0] < 200 else 2)

    cycles = _refresh_cycles(cs, its, 400)
    assert max(cycles[1:]) == 2  # while the flips lasted, short cycles only
    assert cs.explore_after == cs.EXPLORE_AFTER
    assert 400 - sum(cycles) > 100  # the factor is kept through the last 100+ solves


def test_refresh_rule_keeps_the_factor_while_lagged_solves_are_cheap():
    """Free-phase pattern: the lagged factor degrades slowly (2 + k iterations at the k-th
    solve): long cycles, the optimum of (F + Σ its)/K, not a refresh every step."""
    cs = _LaggedCholeskyCG(4, 4)
    cs.factor_cost, cs.iteration_cost = 40.0, 1.0
    cycles = _refresh_cycles(cs, lambda k: 1 if k == 1 else 2 + k, 400)
    # (40 + 1 + Σ_{k=2..K} (2 + k))/K is least near K = 9
    assert min(cycles[1:]) >= 7 and max(cycles) <= 11


def test_refresh_rule_learns_from_a_failed_lagged_solve():
    """Lagged solves that break down (or hit the short cap) count as the measurement of the
    first lagged solve: the rule then refreshes before every solve instead of alternating."""
    cs = _LaggedCholeskyCG(4, 4)
    cs.factor_cost, cs.iteration_cost = 16.0, 1.0
    cycles = _refresh_cycles(cs, lambda k: 1 if k == 1 else -100, 200)
    pattern = _backoff_pattern(cs.EXPLORE_AFTER, cs.EXPLORE_MAX, 3)
    assert cycles[0] == 2  # the first lagged solve, which failed
    assert cycles[1 : 1 + len(pattern)] == pattern


def test_new_ordering_once_the_worse_fill_has_cost_as_much_as_an_ordering():
    """Ski rental: the work spent beyond the ordering's own fill (factorisations and CG
    iterations through the larger factor) is summed; a new ordering is due once it exceeds
    ORDERING_PRICE factorisations at the ordering's fill."""
    cs = _LaggedCholeskyCG(4, 4)
    cs.ORDERING_PRICE = 1.0
    cs.ordering_cost, cs.ordering_lnz, cs.ordering_excess = 100.0, 10, 0.0
    assert not cs._ordering_overdue(100.0)  # the ordering's own fill: never due
    assert not cs._ordering_overdue(199.0)
    assert cs._ordering_overdue(201.0)
    cs.ordering_excess = 60.0  # e.g. two factorisations at 130
    assert not cs._ordering_overdue(139.0) and cs._ordering_overdue(141.0)
    # iterations through a factor with more entries than at the ordering count too
    cs.ordering_excess, cs.lnz = 0.0, 15
    cs.factor_cost, cs.iteration_cost = 1000.0, 1.0
    cs.start_cycle()
    cs.want_refresh(2, refresh_iterations=10**6)
    assert cs.ordering_excess == pytest.approx(2 * cs.SOLVE_ENTRY_UNITS * 5)


@requires_petsc
def test_the_ordering_check_prices_a_factorisation_as_the_solver_does(run_sequence, monkeypatch):
    """The factorisation offered to the ski-rental check costs what ``factor_cost`` says (the
    same work units): right after an ordering, a new analysis of the same matrix is not
    overdue and adds nothing to the excess."""
    sim, seq = run_sequence
    th, g, n = networks(sim, seq)[0]
    s = PressureSolver("petsc")
    s.solve(th, g, n, 1000.0, 0.0, sim.lx, sim.ly, sim.diameter, 1e-3)
    cs = s._compiled
    assert cs.orderings == 1 and cs.ordering_excess == 0.0
    offered = []
    real = cs._ordering_overdue
    monkeypatch.setattr(cs, "_ordering_overdue", lambda f: offered.append(f) or real(f))
    cs.symbolic_valid = False
    cs.refresh()
    assert offered == [cs.factor_cost] and cs.factor_cost == cs.ordering_cost
    assert cs.orderings == 1 and cs.ordering_excess == 0.0
    cs._add_ordering_excess(-1e9)  # lower fill saves nothing up
    assert cs.ordering_excess == 0.0


@requires_petsc
@pytest.mark.parametrize("porosity", [0.57, 0.80])
def test_the_papers_40x40_runs_stay_on_the_plain_factor_path(porosity):
    """The smoothed large-network path starts at SMOOTHED_FROM_ENTRIES factor entries; the
    paper's 40×40 runs must not reach it (their factor is ≈ 4e4 entries), or their bits, and
    the committed report's, would change with the path."""
    from porenet.params import SimulationConfig
    from porenet.simulation import Simulation

    cfg = SimulationConfig().with_overrides(
        {"network.nx": 40, "network.ny": 40, "network.porosity": porosity}
    )
    sim = Simulation(cfg)
    largest = 0
    for _ in range(150):
        sim.step()
        largest = max(largest, sim._solver._compiled.lnz)
    assert not sim._solver._compiled.smoothed
    assert 3 * largest < _LaggedCholeskyCG.SMOOTHED_FROM_ENTRIES


def test_changed_entries_is_numpys_comparison_and_stops_past_its_limit():
    rng = np.random.default_rng(9)
    w0, l0 = rng.uniform(1, 2, 500), rng.uniform(1, 2, 500)
    w, ln = w0.copy(), l0.copy()
    w[[5, 300]] += 1e-16 * w[[5, 300]]
    ln[[7, 300]] = np.nan
    w0[11], w[11] = 0.0, -0.0  # equal, as for numpy
    out = np.empty(200, np.int64)
    expected = np.flatnonzero((w != w0) | (ln != l0))
    assert expected.size == 3
    count = k.changed_entries(w, ln, w0, l0, 3, out)
    assert count == 3 and np.array_equal(out[:count], expected)
    assert k.changed_entries(w, ln, w0, l0, 2, out) == -1  # more than the limit
    assert k.changed_entries(w0, l0, w0, l0, 0, out) == 0
