"""Grain dynamics: Stokes drag from the throat flow, integrated exactly over a time step.

All quantities are SI: positions and displacements in metres, velocities in m/s, times in
seconds, the drag rate ``C`` in 1/s. Arrays of grains are ``(N, 2)`` float64, one row per grain.

The model (paper, Section II; DESIGN §3.6). A grain of mass m = ρπd³/6 feels the Stokes drag of
each of the ``n`` throats around it (the Delaunay edges incident to it):

    m dv/dt = 3πμd Σ_{i=1..n} (v_f^i − v) = 3πμd n (v̄ − v),     v̄ = Σ v_f^i / n,

i.e. dv/dt = nC (v̄ − v) with C = 18μ/(ρd²). With v̄ held constant over a step Δt (the flow is
recomputed between steps) the exact solution from v(0) = v0, x(0) = 0 is

    v(Δt)  = v̄ − (v̄ − v0) e^{−nCΔt},
    Δx(Δt) = v̄Δt − (v̄ − v0) (1 − e^{−nCΔt}) / (nC).

The paper prints the displacement as v̄Δt + (v̄ − v0) e^{−nCΔt}/(nC). That is an antiderivative
of v(t) with the constant of integration left out: it does not vanish at Δt = 0 (it gives
(v̄ − v0)/(nC) there). Fixing x(0) = 0 adds −(v̄ − v0)/(nC), which is the "1 −" above; the code
uses the corrected form.

Numerically the displacement is written as Δx = Δt [v̄ − (v̄ − v0) φ(nCΔt)] with
φ(a) = (1 − e^{−a})/a = −expm1(−a)/a, evaluated with ``expm1`` (and its Taylor series for
a < 1e-8, so φ(0) = 1 exactly and Δx → v0Δt); for a → ∞, φ → 1/a and Δx → v̄Δt − (v̄ − v0)/(nC).
A grain with no throats (n = 0) keeps its velocity: Δx = v0Δt.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np
from numba import njit

from porenet.errors import InputError, require, require_range

__all__ = [
    "SteadyStateMonitor",
    "adaptive_time_step",
    "drag_step",
    "integrate_drag",
    "mean_fluid_velocity",
    "relaxation_factor",
    "steady_state_measure",
    "to_centre_of_mass_frame",
]

_SERIES_BELOW = 1e-8


def _as_vectors(name: str, a: Any, n: int | None = None) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2 or (n is not None and arr.shape[0] != n):
        want = "(N, 2)" if n is None else f"({n}, 2)"
        raise InputError(f"{name} has shape {arr.shape}: expected {want}")
    return arr


def mean_fluid_velocity(
    throat_velocity: np.ndarray, grains: np.ndarray, n_grains: int
) -> tuple[np.ndarray, np.ndarray]:
    """Mean fluid velocity v̄_i (m/s) of the throats around each grain, and their number n_i.

    ``throat_velocity`` (E, 2) is the fluid velocity v_f of each throat (m/s); ``grains`` (E, 2)
    the two grains bounding it (one throat per Delaunay edge). A grain's throats are those of
    its incident edges, so each throat counts once for each of its two grains. Grains with no
    throat get v̄ = 0 and n = 0. Returns ``(v_bar (N, 2) float64, n (N,) int64)``.
    """
    vf = np.asarray(throat_velocity, dtype=np.float64)
    g = np.asarray(grains)
    if vf.ndim != 2 or vf.shape[1] != 2 or g.shape != vf.shape:
        raise InputError(
            f"throat_velocity {vf.shape} and grains {g.shape} must both have shape (E, 2)"
        )
    n_grains = int(n_grains)
    if g.size and (g.min() < 0 or g.max() >= n_grains):
        raise InputError(
            f"grain index out of range: allowed [0, {n_grains - 1}], got [{g.min()}, {g.max()}]"
        )
    a, b = g[:, 0], g[:, 1]
    n = np.bincount(a, minlength=n_grains) + np.bincount(b, minlength=n_grains)
    sx = np.bincount(a, vf[:, 0], n_grains) + np.bincount(b, vf[:, 0], n_grains)
    sy = np.bincount(a, vf[:, 1], n_grains) + np.bincount(b, vf[:, 1], n_grains)
    inv = 1.0 / np.maximum(n, 1)
    v_bar = np.empty((n_grains, 2))
    v_bar[:, 0] = sx * inv
    v_bar[:, 1] = sy * inv
    return v_bar, n.astype(np.int64, copy=False)


def relaxation_factor(a: np.ndarray) -> np.ndarray:
    """φ(a) = (1 − e^{−a})/a for a ≥ 0, stable for a → 0 (φ → 1 − a/2) and a → ∞ (φ → 1/a)."""
    a = np.asarray(a, dtype=np.float64)
    small = a < _SERIES_BELOW
    with np.errstate(divide="ignore", invalid="ignore"):
        phi = -np.expm1(-a) / a
    # Taylor series 1 − a/2 + a²/6 (error < a³/24 ≤ 4e-26 below the switch)
    s = np.minimum(a, _SERIES_BELOW)
    return np.where(small, 1.0 - s * (0.5 - s / 6.0), phi)


def _check_rates(n: np.ndarray, drag_rate: float, size: int) -> np.ndarray:
    require_range("drag_rate", float(drag_rate), 0.0, None, unit="1/s")
    n = np.asarray(n)
    if n.shape != (size,):
        raise InputError(f"n has shape {n.shape}: expected ({size},)")
    if size and n.min() < 0:
        raise InputError(f"n (throats per grain) must be >= 0, got {n.min()}")
    return n * float(drag_rate)


def integrate_drag(
    v0: np.ndarray, v_bar: np.ndarray, n: np.ndarray, drag_rate: float, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Exact displacement Δx (m) and velocity v (m/s) after ``dt`` (s) of Stokes drag.

    Solves dv/dt = nC (v̄ − v) with v̄ constant over the step (see the module docstring):
    v = v̄ − (v̄ − v0) e^{−nCΔt}, Δx = v̄Δt − (v̄ − v0)(1 − e^{−nCΔt})/(nC), with
    ``drag_rate`` C = 18μ/(ρd²) (1/s), ``n`` (N,) the throat count of each grain. Stable for
    nCΔt → 0 (Δx → v0Δt, exactly 0 at Δt = 0) and nCΔt → ∞ (v → v̄). Returns ``(dx, v)``.
    """
    v0 = _as_vectors("v0", v0)
    v_bar = _as_vectors("v_bar", v_bar, v0.shape[0])
    k = _check_rates(n, drag_rate, v0.shape[0])
    dt = require_range("dt", float(dt), 0.0, None, unit="s")
    a = k * dt
    du = v_bar - v0
    # v0 + (v̄ − v0)(1 − e^{−a}): exact v0 at a = 0; v̄ − (v̄ − v0)e^{−a}: exact v̄ as a → ∞
    v = np.where(
        (a < 1.0)[:, None], v0 - du * np.expm1(-a)[:, None], v_bar - du * np.exp(-a)[:, None]
    )
    phi = relaxation_factor(a)
    # Δx = Δt [φ v0 + (1 − φ) v̄]: exactly v0Δt when φ = 1; 1 − φ from its series when small
    s = np.minimum(a, 1e-4)
    omp = np.where(a < 1e-4, s * (0.5 - s * (1.0 / 6.0 - s / 24.0)), 1.0 - phi)
    dx = dt * (phi[:, None] * v0 + omp[:, None] * v_bar)
    return dx, v


def _bound(
    t: np.ndarray | float, k: np.ndarray, s0: np.ndarray, sb: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """B(t) = |v0| φ t + |v̄| (t − φ t) and B'(t); B ≥ |Δx(s)| for all s ≤ t, B increasing."""
    a = k * t
    phi_t = t * relaxation_factor(a)
    b = s0 * phi_t + sb * (t - phi_t)
    db = sb + (s0 - sb) * np.exp(-a)
    return b, db


def adaptive_time_step(
    v0: np.ndarray,
    v_bar: np.ndarray,
    n: np.ndarray,
    drag_rate: float,
    dt_max: float,
    max_disp: float,
    *,
    rtol: float = 1e-9,
) -> float:
    """Largest step dt ≤ ``dt_max`` (s) for which no grain moves more than ``max_disp`` (m).

    |Δx(t)| itself is not monotone in t (a grain whose v0 opposes v̄ first moves back, then
    forward), so the criterion is the monotone bound

        |Δx(s)| ≤ B(t) = |v0| t φ(nCt) + |v̄| t (1 − φ(nCt))   for every s ≤ t,

    which follows from Δx(t) = v0 tφ + v̄ (t − tφ) with both weights ≥ 0 and increasing in t. B
    equals |Δx| whenever v0 and v̄ point the same way (a grain relaxing towards its drift, the
    common case; in particular from rest), and is conservative otherwise, so the returned step
    always satisfies max |Δx| ≤ max_disp and is the largest such step up to ``rtol`` in that
    case. Each grain's root of B(t) = max_disp is found by a bracketed, vectorised Newton
    iteration; the minimum over grains is returned (from the safe side of its bracket).
    """
    v0 = _as_vectors("v0", v0)
    v_bar = _as_vectors("v_bar", v_bar, v0.shape[0])
    k = _check_rates(n, drag_rate, v0.shape[0])
    dt_max = require_range("dt_max", float(dt_max), 0.0, None, low_open=True, unit="s")
    max_disp = require_range("max_disp", float(max_disp), 0.0, None, low_open=True, unit="m")
    s0 = np.sqrt(np.einsum("ij,ij->i", v0, v0))
    sb = np.sqrt(np.einsum("ij,ij->i", v_bar, v_bar))
    b_max, _ = _bound(dt_max, k, s0, sb)
    over = b_max > max_disp
    if not over.any():
        return dt_max
    k, s0, sb = k[over], s0[over], sb[over]
    # bracket [lo, hi] with B(lo) ≤ max_disp < B(hi): B' lies between min and max of |v0|, |v̄|
    lo = np.minimum(max_disp / np.maximum(s0, sb), dt_max)
    with np.errstate(divide="ignore"):
        hi = np.minimum(max_disp / np.minimum(s0, sb), dt_max)
    # only grains whose root can be the smallest matter
    cand = lo <= hi.min()
    k, s0, sb, lo, hi = k[cand], s0[cand], sb[cand], lo[cand], hi[cand]
    # only grains that can hold the minimum matter: drop those whose lower end exceeds min(hi)
    t = lo.copy()
    for _ in range(100):
        b, db = _bound(t, k, s0, sb)
        ok = b <= max_disp
        lo = np.where(ok, np.maximum(lo, t), lo)
        hi = np.where(ok, hi, np.minimum(hi, t))
        # a grain is done when its bracket is tight or its safe end is within rtol of the root
        done = (hi - lo <= rtol * hi) | (ok & (max_disp - b <= rtol * max_disp))
        # only grains that can still hold the minimum matter
        if (done | (lo > hi.min())).all():
            break
        with np.errstate(divide="ignore", invalid="ignore"):
            t_new = t - (b - max_disp) / db
        inside = (t_new > lo) & (t_new < hi) & np.isfinite(t_new)
        # bisection when Newton leaves the bracket
        t = np.where(inside, t_new, 0.5 * (lo + hi))
    dt = float(lo.min())
    # guard against rounding: the returned step must satisfy the bound for every grain
    while True:
        b, _ = _bound(dt, k, s0, sb)
        if (b <= max_disp).all():
            return dt
        dt *= 1.0 - 4.0 * np.finfo(float).eps


@njit(cache=True)
def _column_means(a):  # pragma: no cover - compiled
    """Means of the two columns of an (N, 2) array, N ≥ 1, summed row by row: numpy's
    ``a.mean(axis=0)`` bit for bit (its reduction over the outer axis is sequential too)."""
    s0 = 0.0
    s1 = 0.0
    for i in range(a.shape[0]):
        s0 += a[i, 0]
        s1 += a[i, 1]
    out = np.empty(2)
    out[0] = s0 / a.shape[0]
    out[1] = s1 / a.shape[0]
    return out


def mean_displacement(dx: np.ndarray) -> np.ndarray:
    """The centre-of-mass displacement ⟨dx⟩ (2,) of equal-mass grains, m (zeros for none).

    Equal bit for bit to ``dx.mean(axis=0)``: for a C-ordered array (the simulation's) a
    compiled row-by-row sum, which is what numpy computes there, at a tenth of its cost (numpy
    reduces an (N, 2) array over its outer axis slowly: ≈ 25 µs for 1600 grains, run three
    times a step); any other layout goes to numpy itself."""
    a = _as_vectors("dx", dx)
    if a.shape[0] == 0:
        return np.zeros(2)
    if not a.flags.c_contiguous:  # (numpy sums a contiguous column pairwise instead)
        return a.mean(axis=0)
    return _column_means(a)


def to_centre_of_mass_frame(dx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Displacements (m) relative to the centre of mass (equal masses): ``(dx − mean, mean)``.

    ``dx`` must be unwrapped displacements (not differences of x-wrapped positions).
    """
    dx = _as_vectors("dx", dx)
    mean = mean_displacement(dx)
    return dx - mean, mean


def steady_state_measure(history: np.ndarray, window: int | None = None) -> float:
    """Largest net displacement (m) relative to the centre of mass over the last ``window`` steps.

    ``history`` (T, N, 2) holds the per-step unwrapped displacements of every grain; the
    centre-of-mass displacement of each step is subtracted here. ``window`` defaults to T.
    Returns max_i |Σ_{last window steps} (dx_i − dx_com)|.
    """
    h = np.asarray(history, dtype=np.float64)
    if h.ndim != 3 or h.shape[2] != 2:
        raise InputError(f"history has shape {h.shape}: expected (T, N, 2)")
    if window is None:
        window = h.shape[0]
    require(
        isinstance(window, int | np.integer) and 1 <= window <= h.shape[0],
        f"window = {window!r} is out of range: allowed integers in [1, {h.shape[0]}]",
    )
    if h.shape[1] == 0:
        return 0.0
    net = h[-window:].sum(axis=0)
    net -= net.mean(axis=0)
    return float(np.sqrt((net**2).sum(axis=1)).max())


@njit(cache=True)
def _accumulate(cum, dx, mean):  # pragma: no cover - compiled
    """cum += dx − mean, elementwise (numpy's ``cum += dx - mean``, the same two roundings)."""
    for i in range(cum.shape[0]):
        for c in range(2):
            cum[i, c] += dx[i, c] - mean[c]


@njit(cache=True)
def _largest_distance(a, b):  # pragma: no cover - compiled
    """max_i |a_i − b_i| over rows of two (N, 2) arrays (N ≥ 1), as numpy's
    ``np.sqrt(((a - b) ** 2).sum(axis=1)).max()`` (NaN if any distance is NaN)."""
    best = 0.0
    for i in range(a.shape[0]):
        d0 = a[i, 0] - b[i, 0]
        d1 = a[i, 1] - b[i, 1]
        v = math.sqrt(d0 * d0 + d1 * d1)
        if v != v:
            return v
        if v > best:
            best = v
    return best


@njit(cache=True)
def _row_norms(v, out):  # pragma: no cover - compiled
    """out_i = |v_i| for the rows of an (N, 2) array (numpy's ``np.sqrt((v**2).sum(axis=1))``)."""
    for i in range(v.shape[0]):
        out[i] = math.sqrt(v[i, 0] * v[i, 0] + v[i, 1] * v[i, 1])


def mean_speed(velocities: np.ndarray) -> float:
    """Mean grain speed ⟨|v_i|⟩ (m/s) of velocities (N, 2) in m/s; NaN for no grains.

    The speeds come from a compiled pass, their mean from numpy (pairwise summation): the
    value is bitwise ``float(np.sqrt((v**2).sum(axis=1)).mean())``, without its temporaries."""
    v = np.ascontiguousarray(_as_vectors("velocities", velocities))
    if v.shape[0] == 0:
        return math.nan  # (numpy's mean of nothing, without its warning)
    speeds = np.empty(v.shape[0])
    _row_norms(v, speeds)
    return float(speeds.mean())


class SteadyStateMonitor:
    """Running steady-state test (DESIGN §3.9), fed one step at a time.

    ``update(dx)`` takes the step's unwrapped displacements (N, 2) in metres (the centre-of-mass
    part is removed here, so raw or COM-frame displacements both work), accumulates each grain's
    unwrapped COM-frame displacement S_i, and returns the measure

        max_i |S_i(now) − S_i(now − window)|,

    the largest net displacement relative to the centre of mass over the last ``window`` steps
    (``inf`` until ``window`` steps have been seen). ``is_steady`` is ``measure < tol`` (tol in
    metres, e.g. ``steady_tol · d``). Because S is accumulated from displacements, x-wrapping of
    the positions never enters.

    Memory: the exact sliding window keeps ``window + 1`` snapshots of S (16·N bytes each). When
    that exceeds ``memory_limit`` bytes, snapshots are kept every ``stride`` steps and the
    measure compares with the newest snapshot at least ``window`` steps old, i.e. the window is
    between ``window`` and ``window + stride − 1`` steps long (``stride`` is an attribute).
    """

    def __init__(self, window: int, tol: float, *, memory_limit: float = 64e6) -> None:
        require(
            isinstance(window, int | np.integer) and window >= 1,
            f"window = {window!r} is out of range: allowed integers >= 1",
        )
        self.window = int(window)
        self.tol = require_range("tol", float(tol), 0.0, None, low_open=True, unit="m")
        self.memory_limit = float(memory_limit)
        self.steps = 0
        self.measure = math.inf
        self.stride = 1
        self._cum: np.ndarray | None = None
        self._snaps: deque[tuple[int, np.ndarray]] = deque()

    def _start(self, n_grains: int) -> None:
        per = 16.0 * max(n_grains, 1)
        max_snaps = max(2, int(self.memory_limit // per))
        self.stride = max(1, math.ceil(self.window / max(1, max_snaps - 1)))
        self._cum = np.zeros((n_grains, 2))
        self._snaps.append((0, self._cum.copy()))

    def update(self, dx: np.ndarray) -> float:
        """Record one step's displacements (m); return the current measure (m)."""
        dx = _as_vectors("dx", dx)
        if self._cum is None:
            self._start(dx.shape[0])
        assert self._cum is not None
        if dx.shape[0] != self._cum.shape[0]:
            raise InputError(
                f"dx has {dx.shape[0]} grains, the monitor was started with {self._cum.shape[0]}"
            )
        # S += dx − ⟨dx⟩ in one compiled pass (the arithmetic of `S += dx - mean`)
        mean = mean_displacement(dx)
        _accumulate(self._cum, np.ascontiguousarray(dx), mean)
        self.steps += 1
        if self.steps % self.stride == 0:
            self._snaps.append((self.steps, self._cum.copy()))
        # drop snapshots that are no longer the newest one at least `window` steps old
        while len(self._snaps) > 1 and self.steps - self._snaps[1][0] >= self.window:
            self._snaps.popleft()
        step0, ref = self._snaps[0]
        if self.steps - step0 < self.window:
            self.measure = math.inf
        else:
            n = self._cum.shape[0]
            self.measure = float(_largest_distance(self._cum, ref)) if n else 0.0
        return self.measure

    @property
    def is_steady(self) -> bool:
        """True when the measure over a full window is below ``tol``."""
        return self.measure < self.tol

    def state(self) -> dict[str, Any]:
        """Picklable state for checkpoints (restore with :meth:`from_state`)."""
        return {
            "window": self.window,
            "tol": self.tol,
            "memory_limit": self.memory_limit,
            "steps": self.steps,
            "measure": self.measure,
            "stride": self.stride,
            "cum": None if self._cum is None else self._cum.copy(),
            "snaps": [(s, a.copy()) for s, a in self._snaps],
        }

    def state_array(self) -> np.ndarray:
        """The whole state as one float64 array (for NPZ checkpoints; see load_state_array).

        Layout: [window, tol, memory_limit, steps, measure, stride, N (−1 before the first
        update), n_snapshots, snapshot steps…, S (N·2)…, snapshots (n_snapshots·N·2)…].
        """
        n = -1 if self._cum is None else self._cum.shape[0]
        head = [self.window, self.tol, self.memory_limit, self.steps, self.measure, self.stride]
        parts = [np.array([*head, n, len(self._snaps)], dtype=np.float64)]
        parts.append(np.array([s for s, _ in self._snaps], dtype=np.float64))
        if self._cum is not None:
            parts.append(self._cum.ravel())
            parts.extend(a.ravel() for _, a in self._snaps)
        return np.concatenate(parts)

    def load_state_array(self, arr: np.ndarray) -> None:
        """Restore the state written by :meth:`state_array` (in place)."""
        a = np.asarray(arr, dtype=np.float64).ravel()
        try:
            window, tol, memory_limit, steps, measure, stride, n, k = a[:8]
            n, k = int(n), int(k)
            snap_steps = a[8 : 8 + k].astype(np.int64)
            off = 8 + k
            if n >= 0:
                cum = a[off : off + 2 * n].reshape(n, 2).copy()
                off += 2 * n
                snaps = [
                    a[off + 2 * n * q : off + 2 * n * (q + 1)].reshape(n, 2).copy()
                    for q in range(k)
                ]
                off += 2 * n * k
            else:
                cum, snaps = None, []
            if off != a.size:
                raise ValueError
        except (ValueError, TypeError):
            raise InputError(
                f"steady-state monitor checkpoint is malformed ({a.size} values)"
            ) from None
        self.window, self.tol, self.memory_limit = int(window), float(tol), float(memory_limit)
        self.steps, self.measure, self.stride = int(steps), float(measure), int(stride)
        self._cum = cum
        self._snaps = deque(zip((int(s) for s in snap_steps), snaps, strict=True))

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> SteadyStateMonitor:
        m = cls(state["window"], state["tol"], memory_limit=state["memory_limit"])
        m.steps = int(state["steps"])
        m.measure = float(state["measure"])
        m.stride = int(state["stride"])
        m._cum = None if state["cum"] is None else np.array(state["cum"], dtype=np.float64)
        m._snaps = deque((int(s), np.array(a, dtype=np.float64)) for s, a in state["snaps"])
        return m


def centre_of_mass_shift(
    positions: np.ndarray, y_centre: float, y_bounds: tuple[float, float], diameter: float
) -> np.ndarray:
    """Rigid shift (m, shape (2,)) that brings the centre of mass back to ``(·, y_centre)``.

    The inlet and outlet lines travel with the centre of mass (DESIGN §3.8). After the contact
    step the grains' mean displacement need not vanish (grains held by a line or by others
    move less than the free ones), so the frame is re-centred by a rigid translation. x is
    periodic: the x shift is exactly −⟨x⟩ drift, handled by the caller through this y-only
    rule's companion (the x component returned here is 0). In y the shift is clipped so that
    no grain crosses a line; a rigid translation never creates an overlap.
    """
    y = positions[:, 1]
    want = y_centre - float(y.mean())
    low = (y_bounds[0] + diameter / 2) - float(y.min())  # most negative shift allowed
    high = (y_bounds[1] - diameter / 2) - float(y.max())  # most positive shift allowed
    shift = min(max(want, min(low, 0.0)), max(high, 0.0))
    return np.array([0.0, shift])


# --------------------------------------------------------------------------------------------
# compiled step: the three functions above in one pass (numba); they are its reference


@njit(cache=True)
def _phi_scalar(a: float) -> float:
    if a < _SERIES_BELOW:
        return 1.0 - a * (0.5 - a / 6.0)
    return -math.expm1(-a) / a


@njit(cache=True)
def _bound_scalar(t: float, k: float, s0: float, sb: float) -> tuple[float, float]:
    a = k * t
    phi_t = t * _phi_scalar(a)
    return s0 * phi_t + sb * (t - phi_t), sb + (s0 - sb) * math.exp(-a)


@njit(cache=True)
def _root_scalar(k: float, s0: float, sb: float, dt_max: float, max_disp: float, rtol: float):
    """Largest t ≤ dt_max with B(t) ≤ max_disp for one grain (bracketed Newton)."""
    lo = min(max_disp / max(s0, sb), dt_max)
    lo_den = min(s0, sb)
    hi = min(max_disp / lo_den, dt_max) if lo_den > 0.0 else dt_max
    t = lo
    for _ in range(100):
        b, db = _bound_scalar(t, k, s0, sb)
        ok = b <= max_disp
        if ok:
            lo = max(lo, t)
        else:
            hi = min(hi, t)
        if hi - lo <= rtol * hi or (ok and max_disp - b <= rtol * max_disp):
            break
        t_new = t - (b - max_disp) / db if db != 0.0 else math.nan
        t = t_new if (t_new > lo and t_new < hi and math.isfinite(t_new)) else 0.5 * (lo + hi)
    return lo


@njit(cache=True)
def _drag_kernel(vf, ga, gb, v0, rate, dt_max, max_disp, adaptive, rtol):
    n_grains = v0.shape[0]
    cnt = np.zeros(n_grains, dtype=np.int64)
    v_bar = np.zeros((n_grains, 2))
    for e in range(ga.shape[0]):
        i, j = ga[e], gb[e]
        cnt[i] += 1
        cnt[j] += 1
        v_bar[i, 0] += vf[e, 0]
        v_bar[i, 1] += vf[e, 1]
        v_bar[j, 0] += vf[e, 0]
        v_bar[j, 1] += vf[e, 1]
    for i in range(n_grains):
        if cnt[i] > 0:
            v_bar[i, 0] /= cnt[i]
            v_bar[i, 1] /= cnt[i]
    dt = dt_max
    if adaptive:
        over = np.empty(n_grains, dtype=np.int64)
        ks = np.empty(n_grains)
        s0s = np.empty(n_grains)
        sbs = np.empty(n_grains)
        m = 0
        for i in range(n_grains):
            k = cnt[i] * rate
            s0 = math.sqrt(v0[i, 0] * v0[i, 0] + v0[i, 1] * v0[i, 1])
            sb = math.sqrt(v_bar[i, 0] * v_bar[i, 0] + v_bar[i, 1] * v_bar[i, 1])
            if _bound_scalar(dt_max, k, s0, sb)[0] > max_disp:
                over[m], ks[m], s0s[m], sbs[m] = i, k, s0, sb
                m += 1
        for q in range(m):
            # a grain's root can only be the smallest if its lower bracket end is
            if min(max_disp / max(s0s[q], sbs[q]), dt_max) < dt:
                dt = min(dt, _root_scalar(ks[q], s0s[q], sbs[q], dt_max, max_disp, rtol))
        # the returned step must satisfy the bound for every grain (rounding guard)
        for _ in range(64):
            good = True
            for q in range(m):
                if _bound_scalar(dt, ks[q], s0s[q], sbs[q])[0] > max_disp:
                    good = False
                    break
            if good:
                break
            dt *= 1.0 - 4.0 * 2.220446049250313e-16
    dx = np.empty((n_grains, 2))
    v = np.empty((n_grains, 2))
    for i in range(n_grains):
        a = cnt[i] * rate * dt
        phi = _phi_scalar(a)
        if a < 1e-4:
            omp = a * (0.5 - a * (1.0 / 6.0 - a / 24.0))
        else:
            omp = 1.0 - phi
        e = -math.expm1(-a) if a < 1.0 else 1.0 - math.exp(-a)
        for c in range(2):
            du = v_bar[i, c] - v0[i, c]
            v[i, c] = v0[i, c] + du * e if a < 1.0 else v_bar[i, c] - du * math.exp(-a)
            dx[i, c] = dt * (phi * v0[i, c] + omp * v_bar[i, c])
    return dt, dx, v, cnt


def drag_step(
    throat_velocity: np.ndarray,
    grains: np.ndarray,
    v0: np.ndarray,
    drag_rate: float,
    dt_max: float,
    max_disp: float | None,
    *,
    rtol: float = 1e-9,
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """One step of drag, compiled: :func:`mean_fluid_velocity`, :func:`adaptive_time_step`
    (when ``max_disp`` (m) is given; else the fixed ``dt_max``) and :func:`integrate_drag`.

    Returns ``(dt (s), dx (N, 2) m, v (N, 2) m/s, n (N,))``; agrees with the three reference
    functions to round-off (the step to ``rtol``). Same units and meaning as they have.
    """
    vf = np.ascontiguousarray(throat_velocity, dtype=np.float64)
    g = np.asarray(grains, dtype=np.int64)
    v0 = _as_vectors("v0", v0)
    n_grains = v0.shape[0]
    if g.shape != vf.shape or (g.size and (g.min() < 0 or g.max() >= n_grains)):
        raise InputError(
            f"throat_velocity {vf.shape} and grains {g.shape} (indices in [0, {n_grains - 1}]) "
            "do not match"
        )
    require_range("drag_rate", float(drag_rate), 0.0, None, unit="1/s")
    dt_max = require_range("dt_max", float(dt_max), 0.0, None, low_open=True, unit="s")
    adaptive = max_disp is not None
    if adaptive:
        require_range("max_disp", float(max_disp), 0.0, None, low_open=True, unit="m")
    return _drag_kernel(
        vf, np.ascontiguousarray(g[:, 0]), np.ascontiguousarray(g[:, 1]),
        np.ascontiguousarray(v0), float(drag_rate), dt_max,
        float(max_disp) if adaptive else 0.0, adaptive, float(rtol),
    )  # fmt: skip
