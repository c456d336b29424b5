"""Pressure field of the pore network: conductances, assembly and the PETSc/scipy solves.

The network (DESIGN §3.4) has T pores (the Delaunay triangles) and E throats (the edges). A
throat joins two pores, or a pore and a reservoir: ``INLET`` (top line, p_in) or ``OUTLET``
(bottom line, p_out). Mass conservation at every pore (the paper's eq. 2),

    Σ_j g_ij (p_i − p_j) = 0,    g = w·d·κ(w/d) / (μ·l)   [m³/(Pa·s)],

is a graph Laplacian L p = b once the reservoir pressures are moved to the right-hand side:
for a throat between pore i and a reservoir at p_r, L_ii += g and b_i += g·p_r. L is
symmetric positive definite exactly when every connected group of pores touches a reservoir;
:class:`PressureSolver` checks that whenever the topology changes and raises
:class:`~porenet.errors.SolverError` otherwise (an undetermined pressure is never returned).

Solvers (``PressureSolver(backend=..., pc=...)``):

``petsc``, ``pc="cholesky"`` (default)
    Conjugate gradients, convergence ‖b − L p‖₂ ≤ max(rtol·Q_total, round-off floor) on the
    true residual (rtol from :class:`~porenet.params.FlowParams`, default 1e-12),
    warm-started from the previous pressure and preconditioned by an exact sparse Cholesky
    factorisation of the matrix of some earlier step (*lagged*). Because CG iterates to the
    stated tolerance on the *current* matrix, a lagged preconditioner changes only the cost,
    never the answer. CG and the factorisation are compiled kernels
    (:mod:`porenet._flow_kernels`, numba); PETSc supplies the fill-reducing ordering
    (AMD; QMD where PETSc lacks SuiteSparse).
    The system is rebuilt from the throats in one O(E) pass per step (no sparsity pattern is
    kept, so edge flips cost nothing extra); the connectivity check runs when the topology
    changed; the factor is refreshed when a deterministic work model says a refactorisation
    is cheaper than the iterations the lagged one costs (docs/flow.md §3).
``petsc``, ``pc="petsc-cholesky"`` / ``"gamg"`` / ``"icc"``
    The same CG through petsc4py's KSP with PETSc's own lagged Cholesky (the previous default),
    GAMG or ICC; the CSR structure is rebuilt when ``throats.pores`` changes.
``scipy``
    The independent cross-check: ``scipy.sparse.linalg.splu`` (SuperLU, symmetric mode,
    minimum-degree ordering of LᵀL+L) refactorised at each solve; exact to round-off.

Units: SI throughout (m, Pa, Pa·s, m³/s).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from porenet import _flow_kernels as _k
from porenet.cholesky import import_petsc
from porenet.curve import KAPPA_EMPTY_OVER_D2, W_OVER_D_TOLERANCE, PermeabilityCurve
from porenet.errors import InputError, SolverError, require

#: reservoir markers in ``Throats.pores`` (must equal ``porenet.throats.INLET/OUTLET``)
INLET = -1
OUTLET = -2

_BACKENDS = ("petsc", "scipy")
_PCS = ("cholesky", "petsc-cholesky", "gamg", "icc")


class ThroatsLike(Protocol):
    """What the flow needs from ``porenet.throats.Throats``."""

    pores: np.ndarray  # (E, 2) int: pore index or INLET / OUTLET
    width: np.ndarray  # (E,) m
    length: np.ndarray  # (E,) m
    direction: np.ndarray  # (E, 2) unit vector from pores[:, 0] towards pores[:, 1]


# --------------------------------------------------------------------------------------------
# conductance


def throat_conductance(
    width: np.ndarray,
    length: np.ndarray,
    diameter: float,
    viscosity: float,
    curve: Any,
) -> np.ndarray:
    """Hydraulic conductance g = w·d·κ(w/d)/(μ·l) of each throat, m³/(Pa·s).

    ``width`` w and ``length`` l in m (arrays of shape (E,)), ``diameter`` d in m,
    ``viscosity`` μ in Pa·s, ``curve`` a :class:`~porenet.curve.PermeabilityCurve` (κ from its
    monotone interpolant). Raises :class:`InputError` for w/d < 1 (overlapping grains) or a
    non-positive length.
    """
    w = np.asarray(width, dtype=float)
    ln = np.asarray(length, dtype=float)
    if isinstance(curve, PermeabilityCurve) and w.ndim == 1 and w.shape == ln.shape and w.size:
        # compiled path, same values: segment lookup and Horner in a kernel, exp by numpy
        knots, base, c0, c1, c2, c3 = curve._segments
        arg = np.empty(w.size)
        seg = np.empty(w.size, dtype=np.int64)
        if _k.conductance_exponent(
            w, ln, float(diameter), 1.0 - W_OVER_D_TOLERANCE, knots, base, c0, c1, c2, c3, arg, seg
        ):
            np.exp(arg, out=arg)
            g = np.empty(w.size)
            _k.conductance_finish(
                w,
                ln,
                float(diameter),
                float(viscosity),
                arg,
                seg,
                knots.size,
                KAPPA_EMPTY_OVER_D2,
                float(knots[-1]),
                float(curve.table_kappa_over_d2[-1]),
                g,
            )
            return g
    if not ln.size or not ln.min() > 0.0:
        if ln.size:
            i = int(np.argmin(np.where(np.isnan(ln), -np.inf, ln)))
            raise InputError(
                f"throat {i} has length l = {ln[i]!r} m: allowed (0, inf) (degenerate pore pair)"
            )
        return np.zeros(0)
    kappa = curve.kappa_over_d2(w / diameter) * (diameter * diameter)
    return w * diameter * kappa / (viscosity * ln)


class ConductanceCache:
    """:func:`throat_conductance` for one run's curve, recomputing only the throats whose width
    or length changed (bitwise) since the previous call.

    g is a pure function of (w, l), elementwise, so a throat whose w and l are bitwise those of
    the same position in the previous call has bitwise the previous g, whatever throat sits
    there now: the result is always identical to a fresh :func:`throat_conductance`. In a
    jammed layer almost nothing moves (in the 40×40 benchmark state, 16 grains by round-off)
    and the curve evaluation was half of the throat cost of a step; elsewhere every throat
    changes and the check (compiled, :func:`porenet._flow_kernels.changed_entries`) stops
    after the first quarter of the throats that changed."""

    def __init__(self, diameter: float, viscosity: float, curve: Any) -> None:
        self.diameter = float(diameter)
        self.viscosity = float(viscosity)
        self.curve = curve
        self._w: np.ndarray | None = None
        self._l: np.ndarray | None = None
        self._g: np.ndarray | None = None
        self._changed = np.empty(0, np.int64)

    def __call__(self, width: np.ndarray, length: np.ndarray) -> np.ndarray:
        """g (m³/(Pa·s)) of the throats, read-only."""
        w = np.asarray(width, dtype=float)
        ln = np.asarray(length, dtype=float)
        g = None
        same = self._g is not None and self._w.shape == w.shape and self._l.shape == ln.shape
        if same and w.ndim == 1 and ln.shape == w.shape:
            limit = w.size // 4
            if self._changed.size != limit + 1:
                self._changed = np.empty(limit + 1, np.int64)
            # a compiled scan, which stops once more than a quarter of the throats changed
            count = _k.changed_entries(
                np.ascontiguousarray(w), np.ascontiguousarray(ln), self._w, self._l, limit,
                self._changed,
            )  # fmt: skip
            if count >= 0:
                changed = self._changed[:count]
                g = self._g.copy()
                if changed.size:
                    try:
                        g[changed] = self._conductance(w[changed], ln[changed])
                    except InputError:
                        g = None  # the full evaluation below names the throat by its index
        if g is None:
            g = self._conductance(w, ln)
        g.setflags(write=False)  # returned and kept: a caller cannot corrupt the next call
        self._w, self._l, self._g = w.copy(), ln.copy(), g
        return g

    def _conductance(self, w: np.ndarray, ln: np.ndarray) -> np.ndarray:
        return throat_conductance(w, ln, self.diameter, self.viscosity, self.curve)


# --------------------------------------------------------------------------------------------
# results


@dataclass(frozen=True, eq=False)  # arrays inside: compare fields explicitly
class FlowSolution:
    """The solved flow (SI units).

    pressure        (T,) pore pressures, Pa
    throat_flow     (E,) Q, m³/s, positive from ``pores[:, 0]`` to ``pores[:, 1]``
    throat_velocity (E, 2) v_f = Q/(w·d)·direction: magnitude |Q|/(w·d), m/s, pointing from
                    the upstream to the downstream end (DESIGN §3.5)
    inlet_flow      total flow leaving the inlet reservoir into the network, m³/s
    outlet_flow     total flow entering the outlet reservoir, m³/s
    kappa_macro     μ·Q·ly/(lx·d·Δp), m², with Q the mean of inlet and outlet flow
    iterations      Krylov iterations of this solve (0 for a direct solve)
    backend         "petsc" or "scipy"
    refreshed       whether the preconditioner/factorisation was (re)built in this solve
    rel_residual    ‖b − L p‖₂ / Q_total: a bound on every pore's mass imbalance relative
                    to the total flow (the solver's convergence measure, ≤ rtol)
    """

    pressure: np.ndarray
    throat_flow: np.ndarray
    throat_velocity: np.ndarray
    inlet_flow: float
    outlet_flow: float
    kappa_macro: float
    iterations: int
    backend: str
    refreshed: bool = False
    rel_residual: float = 0.0


def pore_mass_balance(throats: ThroatsLike, flow: FlowSolution, n_pores: int) -> np.ndarray:
    """Net inflow Σ Q_in − Σ Q_out at each pore (m³/s, shape (n_pores,)); zero when conserved."""
    pores = np.asarray(throats.pores)
    q = np.asarray(flow.throat_flow, dtype=float)
    a, b = pores[:, 0], pores[:, 1]
    ma, mb = a >= 0, b >= 0
    return np.bincount(b[mb], weights=q[mb], minlength=n_pores) - np.bincount(
        a[ma], weights=q[ma], minlength=n_pores
    )


# --------------------------------------------------------------------------------------------
# structure: everything that depends on the topology only


def _validate_pores(pores: np.ndarray, n_pores: int) -> None:
    """InputError unless ``pores`` is an (E, 2) integer array of pore indices or markers.

    (Called whenever the topology changed, i.e. nearly every step: the messages are built only
    on failure; formatting a dtype costs more than the checks.)"""
    if not (pores.ndim == 2 and pores.shape[1] == 2 and pores.shape[0] >= 1):
        raise InputError(f"throats.pores must have shape (E, 2) with E >= 1, got {pores.shape}")
    if not np.issubdtype(pores.dtype, np.integer):
        raise InputError(f"throats.pores must hold integers, got dtype {pores.dtype}")
    if not (isinstance(n_pores, int | np.integer) and n_pores >= 1):
        raise InputError(f"n_pores = {n_pores!r} is out of range: allowed integers >= 1")
    lo, hi = int(pores.min()), int(pores.max())
    if not (lo >= OUTLET and hi < n_pores):
        raise InputError(
            f"throats.pores values span [{lo}, {hi}]: allowed pore indices [0, {n_pores - 1}] "
            f"or the reservoir markers INLET = {INLET}, OUTLET = {OUTLET}"
        )


class _Structure:
    """CSR pattern of L and the linear maps conductance → matrix entries / right-hand side."""

    def __init__(self, pores: np.ndarray, n_pores: int) -> None:
        pores = np.asarray(pores)
        _validate_pores(pores, n_pores)
        n = int(n_pores)
        e = pores.shape[0]
        self.pores = pores.copy()
        self.n = n
        self.n_throats = e
        a, b = pores[:, 0], pores[:, 1]
        internal = (a >= 0) & (b >= 0) & (a != b)
        bnd_a = (a >= 0) & (b < 0)  # pore a — reservoir b
        bnd_b = (b >= 0) & (a < 0)  # reservoir a — pore b
        ti = np.flatnonzero(internal)
        ta = np.flatnonzero(bnd_a)
        tb = np.flatnonzero(bnd_b)
        ia = a[ti].astype(np.int64)
        ib = b[ti].astype(np.int64)
        m = ti.size
        # CSR pattern: the diagonal (always present) and both off-diagonal entries of each
        # internal throat; parallel throats share an entry
        keys = np.concatenate([np.arange(n, dtype=np.int64) * (n + 1), ia * n + ib, ib * n + ia])
        ukey, inverse = np.unique(keys, return_inverse=True)
        inverse = inverse.ravel()
        dslot = inverse[:n]
        self.nnz = ukey.size
        self.indices = ukey % n
        self.indptr = np.searchsorted(ukey // n, np.arange(n + 1), side="left").astype(np.int64)
        # data = S @ g: S (nnz × E) in CSC form, built column by column (no sorting):
        # internal throat → +g at (a,a), (b,b), −g at (a,b), (b,a); reservoir throat → +g at (p,p)
        counts = np.zeros(e, dtype=np.int64)
        counts[ti] = 4
        counts[ta] = 1
        counts[tb] = 1
        col_ptr = np.concatenate([[0], np.cumsum(counts)])
        rows_s = np.empty(col_ptr[-1], dtype=np.int64)
        vals_s = np.empty(col_ptr[-1])
        first = col_ptr[ti]
        rows_s[first] = dslot[ia]
        rows_s[first + 1] = dslot[ib]
        rows_s[first + 2] = inverse[n : n + m]
        rows_s[first + 3] = inverse[n + m :]
        vals_s[first] = vals_s[first + 1] = 1.0
        vals_s[first + 2] = vals_s[first + 3] = -1.0
        rows_s[col_ptr[ta]] = dslot[a[ta]]
        rows_s[col_ptr[tb]] = dslot[b[tb]]
        vals_s[col_ptr[ta]] = 1.0
        vals_s[col_ptr[tb]] = 1.0
        self.S = sp.csc_matrix((vals_s, rows_s, col_ptr), shape=(self.nnz, e))
        # right-hand side: b_i = Σ g·p_r over pore i's reservoir throats
        r_pore = np.concatenate([a[ta], b[tb]]).astype(np.int64)
        r_thr = np.concatenate([ta, tb])
        r_kind = np.concatenate([b[ta], a[tb]])
        self.in_pore, self.in_thr = r_pore[r_kind == INLET], r_thr[r_kind == INLET]
        self.out_pore, self.out_thr = r_pore[r_kind == OUTLET], r_thr[r_kind == OUTLET]
        # inlet/outlet flow: signed indicators on the throat flow Q (from pores[:,0] to [:,1])
        self.s_in = (a == INLET).astype(float) - (b == INLET).astype(float)
        self.s_out = (b == OUTLET).astype(float) - (a == OUTLET).astype(float)
        self._check_connected(r_pore)

    def reservoir_coefficients(self, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(c_in, c_out): Σ g of each pore's inlet / outlet throats, so b = c_in·p_in + c_out·p_out."""
        c_in = np.bincount(self.in_pore, weights=g[self.in_thr], minlength=self.n)
        c_out = np.bincount(self.out_pore, weights=g[self.out_thr], minlength=self.n)
        return c_in, c_out

    def _check_connected(self, r_pore: np.ndarray) -> None:
        n = self.n
        graph = sp.csr_matrix(
            (np.ones(self.nnz), self.indices, self.indptr), shape=(n, n)
        )  # the pattern of L is the pore graph (plus self-loops, harmless)
        ncomp, label = connected_components(graph, directed=False)
        touched = np.zeros(ncomp, dtype=bool)
        touched[label[r_pore]] = True
        if not touched.all():
            floating = np.flatnonzero(~touched[label])
            groups = int((~touched).sum())
            raise SolverError(
                f"{floating.size} pore(s) in {groups} group(s) are connected to neither the "
                f"inlet nor the outlet reservoir (e.g. pores {floating[:8].tolist()}): their "
                "pressure is undetermined and the conductance matrix is singular"
            )

    def same(self, pores: np.ndarray, n_pores: int) -> bool:
        return (
            n_pores == self.n
            and pores.shape == self.pores.shape
            and np.array_equal(pores, self.pores)
        )


# --------------------------------------------------------------------------------------------
# the compiled path: CG with a lagged exact Cholesky, both numba kernels


class _LaggedCholeskyCG:
    """PCG on L p = b, L in "throat form", preconditioned by a lagged exact Cholesky factor.

    Everything per step is a compiled kernel over preallocated buffers (porenet._flow_kernels):
    the system (diagonal, reservoir coefficients, internal throat list) is rebuilt from the
    throats in one O(E) pass, so an edge flip costs nothing extra — no sparsity pattern is
    kept for L at all. The preconditioner is the Cholesky factor of the matrix of the last
    refresh (a fill-reducing ordering reused across refreshes, an O(nnz(L)) symbolic analysis
    when the topology changed since the factor, a numeric factorisation); its pattern need
    not match the current L (CG only applies it as an operator). Edge flips make the ordering
    worse for the current graph (at 40×40 from the lattice, 2.2 M flops per factorisation
    after 200 steps against 1.2 M with a fresh ordering), so a new one is computed once the
    work lost to the worse fill since the last ordering exceeds its price (``_ordering_overdue``).

    Refresh by measured need, in deterministic work units (multiply-adds, not seconds, so a
    run is reproducible, calibrated against time by benchmarks/pressure_work_units.py): a
    factorisation costs F = Σ_j c_j² + 27·nnz(L) (numeric plus symbolic), a CG iteration
    I = 5.7·nnz(L) + 1.2·(m + n) (plus ``SMOOTHING_UNITS``·m on the smoothed path of large
    networks, where the factor is applied between Gauss–Seidel sweeps, see
    ``SMOOTHED_FROM_ENTRIES``). The factor is rebuilt before the next
    solve when that solve is predicted to cost more than the average cost per solve since the
    last refresh (the classic rule that minimises the mean cost of a refresh cycle), when a
    solve needed more than ``refresh_iterations``, or at once when CG with the lagged factor
    broke down or hit its short cap.

    The prediction is the last solve's cost, except right after a refresh: that solve had the
    exact factor (about one iteration) and says nothing about the first lagged one, which can
    cost far more (edge flips every step change a few dozen conductances by O(1): 40–48
    iterations at φ = 0.80 against 1 after a refresh). There the prediction is the cost of the
    first lagged solve last measured, so when refreshing every step is cheapest the cycle has
    length one; after ``explore_after`` such cycles one lagged solve is taken again to re-measure
    (16 at first, doubling up to 256 while the measurements confirm it).
    """

    #: cycles of length one (refresh before every solve) before one lagged solve is measured
    #: again; the interval doubles, up to EXPLORE_MAX, each time the measurement confirms that
    #: lagging does not pay (at φ = 0.80 a re-measured lagged solve costs 45–60 iterations,
    #: five factorisations' worth), and returns to EXPLORE_AFTER when it does pay
    EXPLORE_AFTER = 16
    EXPLORE_MAX = 256
    #: the price of a new fill-reducing ordering, in factorisations at the ordering's own fill
    #: (set on 2026-12-18 from AMD with its graph 1.5–2.4 ms against a factorisation with its
    #: analysis at fresh fill 1.5–1.9 ms; with the faster kernels of 2026-12-20 an ordering
    #: costs 2.2–3.5 factorisations at 40×40, benchmarks/pressure_work_units.py, docs/flow.md)
    ORDERING_PRICE = 1.0
    #: work units (flops of the numeric factorisation) per factor entry: in the factorisation
    #: with its symbolic analysis, in one CG iteration (two triangular sweeps), and per pore
    #: and internal throat in one CG iteration (product, updates, dots); measured by
    #: benchmarks/pressure_work_units.py
    #: (2026-12-18, three fits: 0.68–0.76 ns per flop; 27–32, 5.7–6.2 and 1.2–3.8 flops' time,
    #: the last poorly determined and ≤ 12 % of an iteration at 40×40; these constants are the
    #: first fit, misfit ≤ 7 % over 3 k–20 k pores; the stored fit of 2026-12-20 differs, see
    #: docs/flow.md). Before,
    #: 8, 2 and 2–6 were assumed, which priced an iteration at half its time.
    FACTOR_ENTRY_UNITS = 27.0
    SOLVE_ENTRY_UNITS = 5.7
    VECTOR_UNITS = 1.2
    #: factor entries from which CG applies the factor smoothed (``_k.smoothed_pcg``) and
    #: stored in single precision. In large networks a factorisation costs hundreds of CG
    #: iterations, so the factor is lagged for many steps, and the iterations, which the
    #: lagged factor needs for the conductances that changed since it was made, are the cost:
    #: Gauss–Seidel sweeps on the current matrix before and after it halve them or better
    #: (free phase per step: 14.2 → 7.7 at 100×100 grains, 19.2 → 7.7 at 200×200, 21 → 8.2 at
    #: 400×400), and single precision makes each factor solve ≈ 15 % cheaper
    #: (memory traffic; the factor is only a preconditioner, and a lagged one is a far coarser
    #: approximation than 1e-7). At 40×40 grains (3.8e4 entries) the factor is refreshed nearly
    #: every step and smoothing does not pay (measured ×0.97); at 100×100 (3.4e5–3.8e5) it
    #: does (×1.29 per step). The threshold sits between, at 5× the 40×40 factor, so that no
    #: 40×40 run changes path (a stale ordering fills the factor by far less: 2.2 M against
    #: 1.2 M flops per factorisation after 200 free steps; docs/flow.md).
    SMOOTHED_FROM_ENTRIES = 200_000
    #: Gauss–Seidel sweeps before and after the factor in the smoothed path
    SMOOTHING_SWEEPS = 2
    #: work units per internal throat of the smoothing in one iteration: 2·SMOOTHING_SWEEPS
    #: sweeps and a residual over the 2m off-diagonal entries, each entry priced as one of the
    #: factor's in a triangular sweep (SOLVE_ENTRY_UNITS / 2)
    SMOOTHING_UNITS = (2 * SMOOTHING_SWEEPS + 1) * 2 * SOLVE_ENTRY_UNITS / 2

    def __init__(self, n: int, e: int) -> None:
        self._allocate_system(n, e)
        self.x = np.zeros(n, np.float64)
        self.m = 0
        # factor (of the matrix of the last refresh; its size nf may differ from n)
        self.perm: np.ndarray | None = None
        self.ordering: FillReducingOrdering | None = None  # made at the first ordering
        self.ordering_lnz = 0
        self.ordering_cost = 0.0  # factor_cost at the ordering's own topology
        self.ordering_excess = 0.0  # work spent since beyond ordering_cost (see _order)
        self._allocate_factor(n)
        self.li = np.empty(0, np.int32)
        self.lx = np.empty(0, np.float64)
        self.smoothed = False  # the factor is applied smoothed, from lx_single (see above)
        self.lx_single = np.empty(0, np.float32)
        self.orderings = 0
        self.factored = False
        self.symbolic_valid = False  # lp/parent/colcount describe the current topology
        self.lnz = 0
        self.factor_cost = 0.0
        self.iteration_cost = 0.0
        self.cycle_cost = 0.0
        self.cycle_solves = 0
        self.first_lagged_its: int | None = None  # iterations of the last measured 2nd solve
        self.short_cycles = 0  # cycles of length one since it was measured
        self.explore_after = self.EXPLORE_AFTER  # short cycles before the next measurement

    def _allocate_system(self, n: int, e: int) -> None:
        """Buffers of the system: n pores, e throats."""
        self.n, self.e = n, e
        f8, i8 = np.float64, np.int64
        self.pores = np.full((e, 2), np.iinfo(i8).min, dtype=i8)  # never equal to real input
        self.diag = np.empty(n, f8)
        self.c_in = np.empty(n, f8)
        self.c_out = np.empty(n, f8)
        self.rhs = np.empty(n, f8)
        self.x0 = np.zeros(n, f8)
        self.ia = np.empty(e, i8)
        self.ib = np.empty(e, i8)
        self.gi = np.empty(e, f8)
        self.work_f = np.empty((4, n), f8)  # r, z, p, q of CG
        self.root = np.empty(n, i8)
        self.pinv = np.empty(n, i8)
        self.cp = np.empty(n + 1, i8)
        self.ci = np.empty(n + e, i8)
        self.cx = np.empty(n + e, f8)
        self.work_i = np.empty((3, 2 * n), i8)
        # the smoothed path: off-diagonal CSR of L, 1/diag, workspace (allocated on first use)
        self.csr: tuple[np.ndarray, ...] | None = None
        self.csr_current = False

    def _allocate_factor(self, n: int) -> None:
        """Buffers of a factor of size n (except its entries li, lx, sized by the analysis)."""
        f8, i8 = np.float64, np.int64
        self.parent = np.empty(n, i8)
        self.colcount = np.empty(n, i8)
        self.lp = np.empty(n + 1, i8)
        self.dinv = np.empty(n, f8)
        self.y = np.empty(n, f8)  # workspace of the triangular solves

    def resize(self, n: int, e: int) -> None:
        """A new number of pores or throats (a triangle gained or lost at a line).

        The pore ids of the triangulation stay put except at the lines, so the lagged factor
        (applied to the first min(n, nf) pores, see ``_k.pcg``), its ordering (extended by the
        new pores, eliminated last) and the warm start are kept: a full new ordering costs
        more than a factorisation and was, at φ = 0.80, needed every few steps."""
        x = self.x
        self._allocate_system(n, e)
        self.x = np.empty(n, np.float64)
        k = min(n, x.size)
        self.x[:k] = x[:k]
        self.x[k:] = x.mean() if x.size else 0.0
        self.symbolic_valid = False

    # -------------------------------------------------------------------- per step
    def load(
        self, pores: np.ndarray, g: np.ndarray, scale: float, changed: bool | None = None
    ) -> bool:
        """Rebuild the system for this step; returns whether the topology changed (``changed``:
        the caller's comparison of ``pores`` with the last ones, if it made one).

        The connectivity check (every group of pores reaches a reservoir) runs only when the
        topology changed: an O(E) union–find over the internal throats."""
        if changed is None:
            changed = not np.array_equal(pores, self.pores)
        if changed:
            self.pores[...] = pores
            self.symbolic_valid = False
        self.csr_current = False  # (the smoothed path's CSR of L, rebuilt once per system)
        self.m = _k.throat_system(
            self.pores,
            g,
            scale,
            INLET,
            OUTLET,
            self.diag,
            self.c_in,
            self.c_out,
            self.ia,
            self.ib,
            self.gi,
        )
        if changed:
            floating = _k.floating_pores(self.ia, self.ib, self.m, self.c_in, self.c_out, self.root)
            if floating.size:
                self.pores[0, 0] = np.iinfo(np.int64).min  # check again next time
                raise SolverError(
                    f"{floating.size} pore(s) are connected to neither the inlet nor the "
                    f"outlet reservoir (e.g. pores {floating[:8].tolist()}): their pressure is "
                    "undetermined and the conductance matrix is singular"
                )
        return changed

    def refresh(self) -> None:
        """Factorise the current matrix (ordering and symbolic analysis reused if valid)."""
        n = self.n
        if self.lp.size != n + 1:
            self._allocate_factor(n)
        if self.perm is None:
            self._order()  # (sets pinv)
        else:
            if self.perm.size != n:
                # pores gained or lost at the lines since the ordering: drop the lost ids and
                # eliminate the new ones last (the fill check below reorders if that costs much)
                old = self.perm
                self.perm = np.concatenate([old[old < n], np.arange(old.size, n, dtype=np.int64)])
            self.pinv[self.perm] = np.arange(n)  # pinv is reallocated with the system
        self._permute()
        if not self.symbolic_valid:
            lnz, flops = _k.symbolic_cholesky(
                self.cp, self.ci, self.parent, self.colcount, self.lp, self.work_i[0]
            )
            if self._ordering_overdue(self._factor_cost(lnz, flops)):
                lnz, flops = self._order()
            self.lnz = int(lnz)
            if self.li.size < lnz:
                cap = int(1.2 * lnz)
                self.li = np.empty(cap, np.int32)  # 4-byte rows: less memory traffic per solve
                self.lx = np.empty(cap, np.float64)
            self.factor_cost = self._factor_cost(lnz, flops)
            self.symbolic_valid = True
        self._add_ordering_excess(self.factor_cost - self.ordering_cost)
        w = self.work_i
        status = _k.numeric_cholesky(
            self.cp,
            self.ci,
            self.cx,
            self.parent,
            self.lp,
            self.li,
            self.lx,
            self.y,
            w[0, :n],
            w[1, :n],
            w[2, :n],
        )
        if status:
            self.factored = False
            raise SolverError(
                f"Cholesky factorisation of the conductance matrix failed at pivot {status - 1} "
                f"of {n} (the matrix is not positive definite)"
            )
        _k.inverse_diagonal(self.lp, self.lx, self.dinv)
        self.smoothed = self.lnz >= self.SMOOTHED_FROM_ENTRIES
        if self.smoothed:
            if self.lx_single.size < self.lnz:
                self.lx_single = np.empty(self.li.size, np.float32)
            self.lx_single[: self.lnz] = self.lx[: self.lnz]
        self.iteration_cost = self._iteration_cost()
        self.factored = True
        self.start_cycle()

    def start_cycle(self) -> None:
        """A refresh cycle begins (the factor was just rebuilt): its cost so far is F."""
        self.cycle_cost = self.factor_cost
        self.cycle_solves = 0

    def _permute(self) -> None:
        """The current matrix, permuted to the current ordering (upper triangle, CSC)."""
        _k.permute_upper(
            self.ia, self.ib, self.gi, self.m, self.diag, self.pinv,
            self.cp, self.ci, self.cx, self.work_i[0],
        )  # fmt: skip

    def _order(self) -> tuple[int, float]:
        """A new fill-reducing ordering, the matrix permuted to it and its symbolic analysis;
        returns (entries of the factor, flops of a factorisation)."""
        if self.ordering is None:
            self.ordering = FillReducingOrdering()
        self.perm = self.ordering(self.n, self.ia[: self.m], self.ib[: self.m])
        self.orderings += 1
        self.pinv[self.perm] = np.arange(self.n)
        self._permute()
        lnz, flops = _k.symbolic_cholesky(
            self.cp, self.ci, self.parent, self.colcount, self.lp, self.work_i[0]
        )
        self.ordering_lnz = int(lnz)
        self.ordering_cost = self._factor_cost(lnz, flops)
        self.ordering_excess = 0.0
        self.symbolic_valid = False
        return lnz, flops

    def _factor_cost(self, lnz: float, flops: float) -> float:
        """Work units of a factorisation with nnz(L) = ``lnz`` and Σc² = ``flops``."""
        return float(flops) + self.FACTOR_ENTRY_UNITS * float(lnz)

    def _iteration_cost(self) -> float:
        """Work units of one CG iteration with the current factor (and smoothing, if on)."""
        cost = self.SOLVE_ENTRY_UNITS * self.lnz + self.VECTOR_UNITS * (self.m + self.n)
        if self.smoothed:
            cost += self.SMOOTHING_UNITS * self.m
        return cost

    def _add_ordering_excess(self, work: float) -> None:
        """Account work spent beyond (or, if negative, saved against) the ordering's own fill;
        the total never goes below zero, so a stretch of lower fill (pores lost at a line,
        lucky flips) does not build up credit that would delay a needed ordering."""
        self.ordering_excess = max(0.0, self.ordering_excess + work)

    def _ordering_overdue(self, factor_cost: float) -> bool:
        """Whether to order anew before a factorisation of cost ``factor_cost`` with the
        current ordering (ski rental): when the work spent beyond what the ordering's own fill
        would cost (factorisations, and CG iterations through the larger factor), this one
        included, exceeds the price of a new ordering, ``ORDERING_PRICE`` factorisations."""
        excess = self.ordering_excess + factor_cost - self.ordering_cost
        return excess > self.ORDERING_PRICE * self.ordering_cost

    def cg(self, atol: float, max_it: int) -> tuple[int, float, int]:
        if self.smoothed:
            return self._smoothed_cg(atol, max_it)
        r, z, pv, q = self.work_f
        y = self.y
        its, rnorm, status = _k.pcg(
            self.ia,
            self.ib,
            self.gi,
            self.m,
            self.diag,
            self.rhs,
            self.x,
            atol,
            max_it,
            self.lp,
            self.li,
            self.lx,
            self.dinv,
            self.perm,
            r,
            z,
            pv,
            q,
            y,
        )
        return int(its), float(rnorm), int(status)

    def _smoothed_cg(self, atol: float, max_it: int) -> tuple[int, float, int]:
        """CG with the single-precision factor wrapped in Gauss–Seidel sweeps on the current
        matrix (its off-diagonal CSR rebuilt from the throats, O(m), once per system)."""
        n, m = self.n, self.m
        if self.csr is None or self.csr[1].size < 2 * m:
            e = max(m, self.e)
            f8, i8 = np.float64, np.int64
            self.csr = (
                np.empty(n + 1, i8), np.empty(2 * e, i8), np.empty(2 * e, f8), np.empty(n, i8),
                np.empty(n, f8), np.empty((2, n), f8),
            )  # fmt: skip
            self.csr_current = False
        indptr, indices, data, cursor, ldinv, tu = self.csr
        if not self.csr_current:  # (a solve may call CG again on the same system)
            _k.offdiagonal_csr(self.ia, self.ib, self.gi, m, indptr, indices, data, cursor)
            np.divide(1.0, self.diag, out=ldinv)
            self.csr_current = True
        r, z, pv, q = self.work_f
        its, rnorm, status = _k.smoothed_pcg(
            self.ia, self.ib, self.gi, m, self.diag, self.rhs, self.x, atol, max_it,
            self.lp, self.li, self.lx_single, self.dinv, self.perm, r, z, pv, q, self.y,
            indptr, indices, data, ldinv, self.SMOOTHING_SWEEPS, tu[0], tu[1],
        )  # fmt: skip
        return int(its), float(rnorm), int(status)

    def true_residual(self) -> float:
        return float(
            _k.residual(
                self.ia, self.ib, self.gi, self.m, self.diag, self.x, self.rhs, self.work_f[0]
            )
        )

    def want_refresh(self, its: int, refresh_iterations: int) -> bool:
        """Account one solve of ``its`` iterations; True when the factor should be rebuilt."""
        self.cycle_solves += 1
        marginal = its * self.iteration_cost
        self._add_ordering_excess(its * self.SOLVE_ENTRY_UNITS * (self.lnz - self.ordering_lnz))
        self.cycle_cost += marginal
        predicted = marginal
        if self.cycle_solves == 1 and self.first_lagged_its is not None:
            if self.short_cycles < self.explore_after:
                # in iterations, priced at the current factor (its size changes with the topology)
                predicted = max(marginal, self.first_lagged_its * self.iteration_cost)
        want = its > refresh_iterations or predicted > self.cycle_cost / self.cycle_solves
        if self.cycle_solves == 2:
            self._measured_first_lagged(its, paid=not want)
        if want and self.cycle_solves == 1:
            self.short_cycles += 1
        return want

    def lagged_solve_failed(self, its: int) -> None:
        """CG with the lagged factor broke down or hit its short cap after ``its`` iterations
        (the factor is rebuilt at once): if it was the first lagged solve of the cycle, it is the
        measurement the prediction needs, at least as costly as the iterations it spent."""
        if self.cycle_solves == 1:
            self._measured_first_lagged(its, paid=False)

    def _measured_first_lagged(self, its: int, paid: bool) -> None:
        """A first lagged solve took ``its`` iterations; ``paid``: keeping the factor for it
        was cheaper than refreshing (the cycle goes on). Sets the next measurement's interval."""
        if paid:
            self.explore_after = self.EXPLORE_AFTER
        elif self.first_lagged_its is not None:  # a re-measurement confirmed short cycles
            self.explore_after = min(2 * self.explore_after, self.EXPLORE_MAX)
        self.first_lagged_its = its
        self.short_cycles = 0


def fill_reducing_ordering_name(PETSc: Any = None) -> str:
    """The ordering :func:`_fill_reducing_ordering` uses here: ``"amd"`` if this PETSc has
    SuiteSparse's AMD, else ``"qmd"``; ``"rcm (scipy)"`` without petsc4py. Recorded in a
    run's provenance (``versions()``): two machines can differ in it, and then their runs
    agree to the solver tolerance, not bit for bit."""
    if PETSc is None:
        try:
            PETSc = import_petsc()
        except InputError:
            return "rcm (scipy)"
    probe = PETSc.Mat().createAIJ((1, 1), nnz=1, comm=PETSc.COMM_SELF)
    try:
        probe.setValue(0, 0, 1.0)
        probe.assemble()
        rperm, cperm = probe.getOrdering("amd")
        rperm.destroy()
        cperm.destroy()
        return "amd"
    except PETSc.Error:  # a PETSc built without SuiteSparse
        return "qmd"
    finally:
        probe.destroy()


class FillReducingOrdering:
    """A fill-reducing elimination order of the pore graph: approximate minimum degree
    (PETSc's ``amd``, from SuiteSparse) where PETSc has it, else PETSc's quotient minimum
    degree; scipy's reverse Cuthill–McKee if petsc4py is missing. On these planar graphs
    (3 120 pores, 40×40 grains) AMD gives 36.6 k factor entries and Σc² = 1.07 M against
    40.2 k and 1.39 M for QMD, 47.6 k and 1.92 M for nested dissection, 133 k and 6.2 M for
    reverse Cuthill–McKee (docs/flow.md).

    PETSc and the ordering's name are looked up once, when the object is made (a pressure
    solver keeps one): a failed optional import and the name's probe cost ≈ 0.5 ms, a third of
    an ordering, and the solver orders every ≈ 12 steps. The graph is built by a compiled pass
    (:func:`porenet._flow_kernels.pore_graph`, the same sorted pattern as scipy's COO → CSR)."""

    def __init__(self) -> None:
        try:
            self._petsc = import_petsc()
        except InputError:
            self._petsc = None
        self.name = (
            "rcm (scipy)" if self._petsc is None else fill_reducing_ordering_name(self._petsc)
        )

    def __call__(self, n: int, ia: np.ndarray, ib: np.ndarray) -> np.ndarray:
        """The order (int64, a permutation of the n pores) for the internal throats (ia, ib)."""
        a = np.ascontiguousarray(ia, dtype=np.int64)
        b = np.ascontiguousarray(ib, dtype=np.int64)
        indptr, indices = _k.pore_graph(int(n), a, b, a.size)
        PETSc = self._petsc
        if PETSc is None:
            from scipy.sparse.csgraph import reverse_cuthill_mckee

            graph = sp.csr_matrix((np.ones(indices.size), indices, indptr), shape=(n, n))
            return np.asarray(reverse_cuthill_mckee(graph, symmetric_mode=True), dtype=np.int64)
        it = PETSc.IntType
        mat = PETSc.Mat().createAIJWithArrays(
            (n, n),
            (indptr.astype(it), indices.astype(it), np.ones(indices.size, PETSc.ScalarType)),
            comm=PETSc.COMM_SELF,
        )
        mat.assemble()
        try:
            rperm, cperm = mat.getOrdering(self.name)
            perm = np.array(rperm.getIndices(), dtype=np.int64)
            rperm.destroy()
            cperm.destroy()
        finally:
            mat.destroy()
        return perm


def _fill_reducing_ordering(n: int, ia: np.ndarray, ib: np.ndarray) -> np.ndarray:
    """:class:`FillReducingOrdering` once (PETSc and the ordering's name looked up afresh)."""
    return FillReducingOrdering()(n, ia, ib)


# --------------------------------------------------------------------------------------------
# the solver


@dataclass
class _PetscMatrix:
    """A PETSc AIJ matrix and the CSR arrays it was created on (kept alive with it)."""

    mat: Any
    indptr: np.ndarray
    indices: np.ndarray
    vals: np.ndarray
    shared: bool  # PETSc reads ``vals`` in place (MatCreateSeqAIJWithArrays)

    def update(self, data: np.ndarray) -> None:
        """Overwrite the values (same pattern) and mark the matrix as changed."""
        self.vals[:] = data
        if self.shared:
            self.mat.stateIncrease()
        else:
            self.mat.setValuesCSR(self.indptr, self.indices, self.vals)
            self.mat.assemble()


class PressureSolver:
    """Solves the network pressure once per time step, reusing structure and preconditioner.

    One instance per run (it holds PETSc objects). ``backend``: ``"petsc"`` or ``"scipy"``;
    ``rtol``: relative residual tolerance of CG (``FlowParams.rtol``); ``pc``: ``"cholesky"``
    (compiled CG with a lagged exact factorisation, default), ``"petsc-cholesky"`` (PETSc KSP
    with PETSc's lagged factorisation, the previous default), ``"gamg"`` or ``"icc"``;
    ``refresh_iterations``: rebuild the lagged preconditioner after a solve that needed more
    iterations than this (for gamg/icc the threshold is at least 1.5× the count right after a
    rebuild; the default path also refreshes earlier when its work model says so);
    ``max_iterations``: CG cap (exceeding it after a rebuild is a :class:`SolverError`).
    """

    def __init__(
        self,
        backend: str = "petsc",
        rtol: float = 1e-12,
        pc: str = "cholesky",
        refresh_iterations: int = 25,
        max_iterations: int = 5000,
    ) -> None:
        require(
            backend in _BACKENDS, f"flow backend = {backend!r} is not allowed: choose {_BACKENDS}"
        )
        require(pc in _PCS, f"flow preconditioner pc = {pc!r} is not allowed: choose {_PCS}")
        require(
            isinstance(rtol, float | int) and 0.0 < rtol <= 1e-3,
            f"flow.rtol = {rtol!r} is out of range: allowed (0, 0.001]",
        )
        require(
            isinstance(refresh_iterations, int) and refresh_iterations >= 1,
            f"refresh_iterations = {refresh_iterations!r}: allowed integers >= 1",
        )
        self.backend = backend
        self.rtol = float(rtol)
        self.pc = pc
        self.refresh_iterations = refresh_iterations
        self.max_iterations = int(max_iterations)
        self._structure: _Structure | None = None
        self._compiled: _LaggedCholeskyCG | None = None
        self._pressure: np.ndarray | None = None
        self._petsc: Any = None
        self._A: _PetscMatrix | None = None
        self._P: _PetscMatrix | None = None
        self._ksp: Any = None
        self._P_pattern: _Structure | None = None
        self._refresh_next = True
        self._its_after_refresh = 0
        self._q_estimate = 0.0  # total flow of the previous solve, m³/s
        self._x: Any = None
        self._b: Any = None
        #: counters for diagnostics: solves, topology rebuilds, preconditioner rebuilds
        self.stats = {
            "solves": 0,
            "topology_builds": 0,
            "pc_builds": 0,
            "orderings": 0,
            "iterations": 0,
        }

    # ------------------------------------------------------------------------ public
    def solve(
        self,
        throats: ThroatsLike,
        conductance: np.ndarray,
        n_pores: int,
        p_in: float,
        p_out: float,
        lx: float,
        ly: float,
        d: float,
        mu: float,
    ) -> FlowSolution:
        """Pore pressures and throat flows for inlet pressure ``p_in`` and outlet ``p_out`` (Pa).

        ``conductance`` (E,) in m³/(Pa·s) (:func:`throat_conductance`), ``n_pores`` the number
        of pores T, ``lx`` the x period and ``ly`` the inlet–outlet distance (m), ``d`` the grain
        diameter (m), ``mu`` the viscosity (Pa·s). Raises :class:`SolverError` if the system is
        singular (pores cut off from both reservoirs) or CG does not converge, and
        :class:`InputError` for malformed input.
        """
        pores = np.asarray(throats.pores)
        g = np.asarray(conductance, dtype=float)
        dp = float(p_in) - float(p_out)
        if not dp > 0.0:
            raise InputError(f"p_in - p_out = {dp!r} Pa is out of range: allowed (0, inf)")
        for name, v in (("lx", lx), ("ly", ly), ("d", d), ("mu", mu)):
            if not float(v) > 0.0:  # (messages built on failure only: this runs every step)
                raise InputError(f"{name} = {v!r} is out of range: allowed (0, inf)")
        if self.backend == "petsc" and self.pc == "cholesky":
            return self._solve_compiled(throats, pores, g, n_pores, p_in, p_out, lx, ly, d, mu)
        topology_changed = self._structure is None or not self._structure.same(pores, n_pores)
        if topology_changed:
            self._structure = _Structure(pores, int(n_pores))
            self.stats["topology_builds"] += 1
        st = self._structure
        require(
            g.shape == (st.n_throats,),
            f"conductance has shape {g.shape}, expected ({st.n_throats},)",
        )
        if not (g.min() > 0.0 and np.isfinite(g).all()):
            i = int(np.flatnonzero(~(np.isfinite(g) & (g > 0.0)))[0])
            raise InputError(f"throat {i} has conductance {g[i]!r} m^3/(Pa s): allowed (0, inf)")
        # Scale L p = b by the largest conductance: the solution is unchanged, and the matrix
        # entries become O(1), far from PETSc's absolute zero-pivot threshold (~1e-14);
        # conductances of micrometre throats are ~1e-15 m³/(Pa·s).
        scale = 1.0 / float(g.max())
        gs = g * scale
        data = st.S @ gs
        c_in, c_out = st.reservoir_coefficients(gs)
        pi, po = float(p_in), float(p_out)
        if self.backend == "petsc":
            p, its, refreshed, relres = self._solve_petsc(
                st, data, c_in, c_out, pi, po, scale, topology_changed
            )
        else:
            p, its, refreshed, relres = self._solve_scipy(st, data, c_in, c_out, pi, po)
        self._pressure = p
        self.stats["solves"] += 1
        self.stats["iterations"] += its
        return self._postprocess(
            throats, st, g, p, p_in, p_out, lx, ly, d, mu, its, refreshed, relres
        )

    def close(self) -> None:
        """Free the PETSc objects (also done on garbage collection)."""
        for obj in (self._ksp, self._A, self._P, self._x, self._b):
            if isinstance(obj, _PetscMatrix):
                obj.mat.destroy()
            elif obj is not None:
                obj.destroy()
        self._ksp = self._A = self._P = self._x = self._b = None
        self._P_pattern = None
        self._structure = None  # the next solve rebuilds everything
        self._compiled = None
        self._refresh_next = True

    # ------------------------------------------------------------------------ compiled
    def _solve_compiled(
        self,
        throats: ThroatsLike,
        pores: np.ndarray,
        g: np.ndarray,
        n_pores: int,
        p_in: float,
        p_out: float,
        lx: float,
        ly: float,
        d: float,
        mu: float,
    ) -> FlowSolution:
        cs = self._compiled
        changed = None  # (unknown: load compares)
        if cs is None or pores.ndim != 2:
            _validate_pores(pores, n_pores)
            cs = self._compiled = _LaggedCholeskyCG(int(n_pores), int(pores.shape[0]))
            self._refresh_next = True
        elif cs.n != n_pores or cs.e != pores.shape[0]:
            _validate_pores(pores, n_pores)
            cs.resize(int(n_pores), int(pores.shape[0]))
        else:
            changed = not np.array_equal(pores, cs.pores)  # (compared once, used twice)
            if changed:
                _validate_pores(pores, n_pores)
        if pores.dtype != np.int64 or not pores.flags.c_contiguous:
            pores = np.ascontiguousarray(pores, dtype=np.int64)
        if g.shape != (cs.e,):
            raise InputError(f"conductance has shape {g.shape}, expected ({cs.e},)")
        gmax = float(g.max())
        if not (g.min() > 0.0 and np.isfinite(gmax)):
            i = int(np.flatnonzero(~(np.isfinite(g) & (g > 0.0)))[0])
            raise InputError(f"throat {i} has conductance {g[i]!r} m^3/(Pa s): allowed (0, inf)")
        scale = 1.0 / gmax  # O(1) entries, see solve()
        if cs.load(pores, g, scale, changed):
            self.stats["topology_builds"] += 1
        pi, po = float(p_in), float(p_out)
        _k.scale_rhs(cs.c_in, cs.c_out, pi, po, cs.rhs)
        bnorm = float(np.linalg.norm(cs.rhs))
        floor = _ROUNDOFF * bnorm
        atol = max(self.rtol * self._q_estimate * scale, floor)
        cs.x0[:] = cs.x
        refreshed = False
        total_its = 0
        its = 0
        for attempt in range(4):
            if self._refresh_next or not cs.factored:
                orderings = cs.orderings
                cs.refresh()
                self.stats["pc_builds"] += 1
                self.stats["orderings"] += cs.orderings - orderings
                self._refresh_next = False
                refreshed = True
                its = 0
            max_it = (
                self.max_iterations
                if refreshed
                else min(self.max_iterations, 4 * self.refresh_iterations)
            )
            k, rnorm, status = cs.cg(atol, max_it)
            its += k
            total_its += k
            if status <= 0:
                what = "hit the iteration cap" if status == 0 else "broke down"
                if refreshed or attempt == 3:
                    cs.x[:] = cs.x0
                    raise SolverError(
                        f"pressure solve did not converge: CG {what} after {k} iterations, "
                        f"residual {rnorm / max(bnorm, 1e-300):.3g}·|b| > target "
                        f"{atol / max(bnorm, 1e-300):.3g}·|b| (rtol {self.rtol:g} of the total "
                        f"flow; {cs.n} pores, pc={self.pc})"
                    )
                cs.x[:] = cs.x0  # the lagged factor failed: rebuild it and start again
                cs.lagged_solve_failed(k)
                self._refresh_next = True
                continue
            q = _total_flow(cs.x, cs.c_in, cs.c_out, pi, po)
            target = max(self.rtol * q, floor)
            if k:  # (with no iteration, CG's rnorm is the true residual of this x already)
                rnorm = cs.true_residual()
            if rnorm <= target:
                break
            # The true residual cannot be computed more accurately than ε·‖|b| + |L||p|‖ (≤ the
            # bound below, |L| having row sums ≤ 2·diag): at that level, with CG's recursive
            # residual below the target, the solve is done.
            if rnorm <= _ROUNDOFF * (
                bnorm + 2.0 * float(cs.diag.max()) * float(np.linalg.norm(cs.x))
            ):
                break
            atol = 0.5 * min(target, rnorm)  # Q_total was overestimated: continue from here
        else:
            self._refresh_next = True
            raise SolverError(
                f"pressure solve stagnated: residual {rnorm:.3g} above the target "
                f"{target:.3g} (rtol {self.rtol:g} of the total flow {q:.3g}, scaled units) "
                f"after {total_its} CG iterations ({cs.n} pores, pc={self.pc})"
            )
        self._refresh_next = cs.want_refresh(its, self.refresh_iterations)
        self._q_estimate = q / scale
        self.stats["solves"] += 1
        self.stats["iterations"] += total_its
        p = cs.x.copy()
        e = cs.e
        flow = np.empty(e)
        vel = np.empty((e, 2))
        width = np.asarray(throats.width, dtype=float)
        direction = np.asarray(throats.direction, dtype=float)
        q_in, q_out = _k.throat_flows(
            pores,
            g,
            p,
            pi,
            po,
            INLET,
            OUTLET,
            width,
            np.ascontiguousarray(direction),
            float(d),
            flow,
            vel,
        )
        q_total = 0.5 * (q_in + q_out)
        kappa = mu * q_total * ly / (lx * d * (pi - po))
        for arr in (p, flow, vel):
            arr.setflags(write=False)
        return FlowSolution(
            pressure=p,
            throat_flow=flow,
            throat_velocity=vel,
            inlet_flow=float(q_in),
            outlet_flow=float(q_out),
            kappa_macro=kappa,
            iterations=total_its,
            backend=self.backend,
            refreshed=refreshed,
            rel_residual=rnorm / max(q, 1e-300),
        )

    # ------------------------------------------------------------------------ petsc
    def _setup_ksp(self) -> None:
        PETSc = self._petsc
        ksp = PETSc.KSP().create(comm=PETSc.COMM_SELF)
        ksp.setType("cg")
        ksp.setNormType(PETSc.KSP.NormType.UNPRECONDITIONED)
        pc = ksp.getPC()
        pc.setType("cholesky" if self.pc == "petsc-cholesky" else self.pc)
        if self.pc == "petsc-cholesky":
            pc.setFactorSolverType("petsc")
            pc.setFactorOrdering("nd")
        ksp.setInitialGuessNonzero(True)
        self._ksp = ksp

    def _new_matrix(self, st: _Structure, data: np.ndarray) -> _PetscMatrix:
        """An AIJ matrix on (a copy of) ``data`` with the arrays it is built on."""
        PETSc = self._petsc
        it = PETSc.IntType
        indptr = st.indptr.astype(it)
        indices = st.indices.astype(it)
        vals = np.array(data, dtype=PETSc.ScalarType)
        mat = PETSc.Mat().createAIJWithArrays(
            (st.n, st.n), (indptr, indices, vals), comm=PETSc.COMM_SELF
        )
        mat.assemble()
        # Check that PETSc really works on our array (MatCreateSeqAIJWithArrays); if a
        # petsc4py version copies instead, fall back to setValuesCSR for every update.
        old = vals[0]
        vals[0] = old + 1.0
        mat.stateIncrease()
        shared = mat.getValue(0, int(st.indices[0])) == vals[0]
        vals[0] = old
        mat.stateIncrease()
        if not shared:
            mat.setValuesCSR(indptr, indices, vals)
            mat.assemble()
        return _PetscMatrix(mat, indptr, indices, vals, bool(shared))

    def _solve_petsc(
        self,
        st: _Structure,
        data: np.ndarray,
        c_in: np.ndarray,
        c_out: np.ndarray,
        p_in: float,
        p_out: float,
        scale: float,
        topology_changed: bool,
    ) -> tuple[np.ndarray, int, bool, float]:
        rhs = c_in * p_in + c_out * p_out
        if self._petsc is None:
            self._petsc = import_petsc()
        PETSc = self._petsc
        if self._ksp is None:
            self._setup_ksp()
        n = st.n
        if topology_changed:
            if self._A is not None:
                if self._A.mat.getSize()[0] != n:  # PETSc cannot resize a used KSP/PC
                    self._ksp.destroy()
                    self._setup_ksp()
                    if self._P is not None:
                        self._P.mat.destroy()
                    self._P = None
                    self._P_pattern = None
                self._A.mat.destroy()
            self._A = self._new_matrix(st, data)
            self._x = self._A.mat.createVecRight()
            self._b = self._A.mat.createVecLeft()
            if self._P is None or self._P.mat.getSize()[0] != n:
                self._refresh_next = True
            else:  # same size: keep the lagged preconditioner of the old pattern for now
                self._ksp.setOperators(self._A.mat, self._P.mat)
            if self._pressure is None or self._pressure.size != n:
                self._pressure = np.zeros(n)
        else:
            self._A.update(data)
        self._b.array[:] = rhs
        bnorm = float(np.linalg.norm(rhs))
        floor = _ROUNDOFF * bnorm
        # convergence: ‖r‖₂ ≤ max(rtol·Q_total, round-off floor); Q_total (scaled) is first
        # estimated from the previous solve, then checked against the new solution
        q_guess = self._q_estimate * scale
        atol = max(self.rtol * q_guess, floor)
        refreshed = False
        total_its = 0
        for attempt in range(4):
            if self._refresh_next:
                self._refresh_preconditioner(st, data)
                refreshed = True
            # a lagged preconditioner gets a short leash: once it needs several times the refresh
            # threshold (e.g. after the pores were renumbered) a rebuild is cheaper than CG
            max_it = (
                self.max_iterations
                if refreshed
                else min(self.max_iterations, 4 * self.refresh_iterations)
            )
            self._ksp.setTolerances(rtol=_ROUNDOFF, atol=atol, max_it=max_it)
            self._x.array[:] = self._pressure
            try:
                self._ksp.solve(self._b, self._x)
            except PETSc.Error as exc:
                self._refresh_next = True
                raise SolverError(
                    f"PETSc failed while solving the pressure ({n} pores, pc={self.pc}): "
                    f"{str(exc).splitlines()[-1] if str(exc) else exc!r}"
                ) from None
            reason = self._ksp.getConvergedReason()
            its = int(self._ksp.getIterationNumber())
            total_its += its
            rnorm = float(self._ksp.getResidualNorm())
            if reason <= 0:
                if refreshed or attempt == 3:
                    raise SolverError(
                        f"pressure solve did not converge: KSP reason "
                        f"{_reason_name(PETSc, reason)} ({reason}) after {its} CG iterations, "
                        f"residual {rnorm / max(bnorm, 1e-300):.3g}·|b| > target "
                        f"{atol / max(bnorm, 1e-300):.3g}·|b| (rtol {self.rtol:g} of the total "
                        f"flow; {n} pores, pc={self.pc})"
                    )
                self._refresh_next = True  # a lagged preconditioner failed: rebuild and retry
                continue
            p = self._x.array.copy()
            q = _total_flow(p, c_in, c_out, p_in, p_out)
            target = max(self.rtol * q, floor)
            if rnorm <= target:
                break
            self._pressure = p  # the guess of Q_total was too large: tighten and continue
            atol = 0.5 * target
        else:
            self._refresh_next = True
            raise SolverError(
                f"pressure solve stagnated: residual {rnorm:.3g} above the target "
                f"{target:.3g} (rtol {self.rtol:g} of the total flow {q:.3g}, scaled units) "
                f"after {total_its} CG iterations ({n} pores, pc={self.pc})"
            )
        if refreshed:
            self._its_after_refresh = its
        threshold = self.refresh_iterations
        if self.pc not in ("cholesky", "petsc-cholesky"):
            threshold = max(threshold, int(1.5 * self._its_after_refresh) + 2)
        self._refresh_next = its > threshold
        self._q_estimate = q / scale
        return p, total_its, refreshed, rnorm / max(q, 1e-300)

    def _refresh_preconditioner(self, st: _Structure, data: np.ndarray) -> None:
        if self._P is not None and self._P_pattern is st:
            self._P.update(data)
        else:
            if self._P is not None:
                self._P.mat.destroy()
            self._P = self._new_matrix(st, data)
            self._P_pattern = st
        self._ksp.setOperators(self._A.mat, self._P.mat)
        try:
            self._ksp.setUp()
        except self._petsc.Error as exc:
            self._refresh_next = True
            raise SolverError(
                f"PETSc could not build the preconditioner pc={self.pc} ({st.n} pores): "
                f"{str(exc).splitlines()[-1] if str(exc) else exc!r}"
            ) from None
        self._refresh_next = False
        self.stats["pc_builds"] += 1

    # ------------------------------------------------------------------------ scipy
    def _solve_scipy(
        self,
        st: _Structure,
        data: np.ndarray,
        c_in: np.ndarray,
        c_out: np.ndarray,
        p_in: float,
        p_out: float,
    ) -> tuple[np.ndarray, int, bool, float]:
        from scipy.sparse.linalg import splu

        rhs = c_in * p_in + c_out * p_out
        # L is symmetric, so its CSR arrays read as CSC describe the same matrix
        mat = sp.csc_matrix((data, st.indices, st.indptr), shape=(st.n, st.n))
        try:
            lu = splu(
                mat,
                permc_spec="MMD_AT_PLUS_A",
                diag_pivot_thresh=0.0,
                options={"SymmetricMode": True},
            )
        except RuntimeError as exc:
            raise SolverError(
                f"scipy could not factorise the conductance matrix ({st.n} pores): {exc}"
            ) from None
        p = lu.solve(rhs)
        rnorm = float(np.linalg.norm(rhs - mat @ p))
        q = _total_flow(p, c_in, c_out, p_in, p_out) if np.isfinite(p).all() else np.nan
        target = max(self.rtol * q, _ROUNDOFF * float(np.linalg.norm(rhs)))
        if not rnorm <= max(target, 1e-10 * q):
            raise SolverError(
                f"scipy direct solve is inaccurate: residual {rnorm:.3g} against total flow "
                f"{q:.3g} (scaled units; {st.n} pores): the conductance matrix is (nearly) singular"
            )
        relres = rnorm / max(q, 1e-300)
        return p, 0, True, relres

    # ------------------------------------------------------------------------ results
    def _postprocess(
        self,
        throats: ThroatsLike,
        st: _Structure,
        g: np.ndarray,
        p: np.ndarray,
        p_in: float,
        p_out: float,
        lx: float,
        ly: float,
        d: float,
        mu: float,
        its: int,
        refreshed: bool,
        relres: float,
    ) -> FlowSolution:
        # extended pressure: index -2 (OUTLET) → p_out, -1 (INLET) → p_in
        ext = np.empty(st.n + 2)
        ext[: st.n] = p
        ext[OUTLET] = p_out
        ext[INLET] = p_in
        pores = st.pores
        q = g * (ext[pores[:, 0]] - ext[pores[:, 1]])
        width = np.asarray(throats.width, dtype=float)
        direction = np.asarray(throats.direction, dtype=float)
        vel = (q / (width * d))[:, None] * direction
        q_in = float(q @ st.s_in)
        q_out = float(q @ st.s_out)
        q_total = 0.5 * (q_in + q_out)
        kappa = mu * q_total * ly / (lx * d * (float(p_in) - float(p_out)))
        for arr in (p, q, vel):
            arr.setflags(write=False)
        return FlowSolution(
            pressure=p,
            throat_flow=q,
            throat_velocity=vel,
            inlet_flow=q_in,
            outlet_flow=q_out,
            kappa_macro=kappa,
            iterations=its,
            backend=self.backend,
            refreshed=refreshed,
            rel_residual=relres,
        )

    def __del__(self) -> None:  # pragma: no cover - interpreter shutdown order varies
        try:
            self.close()
        except Exception:
            pass


#: round-off floor of the residual, relative to ‖b‖₂: below it CG cannot make progress
_ROUNDOFF = 64.0 * float(np.finfo(float).eps)


def _total_flow(
    p: np.ndarray, c_in: np.ndarray, c_out: np.ndarray, p_in: float, p_out: float
) -> float:
    """Mean of the flows out of the inlet and into the outlet through pore–reservoir throats
    (c = Σ g of each pore's reservoir throats; same units as the residual)."""
    q_in = p_in * c_in.sum() - float(c_in @ p)
    q_out = float(c_out @ p) - p_out * c_out.sum()
    return 0.5 * (q_in + q_out)


def _reason_name(PETSc: Any, reason: int) -> str:
    for name in dir(PETSc.KSP.ConvergedReason):
        if not name.startswith("_") and getattr(PETSc.KSP.ConvergedReason, name) == reason:
            return name
    return str(reason)


def solve_flow(
    throats: ThroatsLike,
    conductance: np.ndarray,
    n_pores: int,
    p_in: float,
    p_out: float,
    lx: float,
    ly: float,
    d: float,
    mu: float,
    backend: str = "petsc",
    rtol: float = 1e-12,
) -> FlowSolution:
    """One-off solve with a fresh :class:`PressureSolver` (convenience; no reuse)."""
    solver = PressureSolver(backend=backend, rtol=rtol)
    try:
        return solver.solve(throats, conductance, n_pores, p_in, p_out, lx, ly, d, mu)
    finally:
        solver.close()


__all__ = [
    "INLET",
    "OUTLET",
    "FlowSolution",
    "PressureSolver",
    "pore_mass_balance",
    "solve_flow",
    "throat_conductance",
]
