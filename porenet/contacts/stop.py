"""The ``stop`` contact rule (the paper's, DESIGN §3.7): a grain stops where it meets another.

The paper: "one grain cannot overlap with another grain", and, for a 3D extension, "a particle
would not stop as it reaches another particle, but could jump over it": in its model a grain
*stops* when it reaches another. Per step, in the frame of the lines at the start of the step
(lengths in metres):

* each grain i moves along its own drag displacement Δx_i by the largest fraction
  t_i ∈ [0, 1] that keeps it from overlapping any grain *at that grain's position at that
  moment* and from crossing a line (a centre stays in [y_out + d/2, y_in − d/2]);
* grains are taken downstream first (increasing y, the flow runs along −y; ties by x), so a
  follower can take the room its leader left in the same step;
* moving away from, or tangentially to, a touching grain is free; pairs across the periodic
  x boundary count (minimum image).

For a pair with separation r = c_i − c_j (c_j fixed) the distance along the path,
|r + tΔx|² = |r|² + 2t r·Δx + t²|Δx|², decreases only if b = r·Δx < 0; then the first contact
is the smaller root of |Δx|² t² + 2bt + (|r|² − d²) = 0, written t = (|r|² − d²)/(−b + √(b² −
|Δx|²(|r|² − d²))) (no cancellation). A grain already touching (|r| ≤ d) and approaching gets
t = 0; a contact reached within 1e-10 of the end of the move counts as no stop (round-off of a
follower keeping pace with its leader). There is no sliding: a stopped grain stays where it stopped for this step.

:func:`stop_fractions` is a compiled kernel (numba; candidates from a Verlet list that
provably holds every pair that can meet during the step); :func:`stop_fractions_reference` is the
plain-numpy O(N²) statement of the same rule, the reference of the tests.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from porenet.contacts.geometry import candidate_pairs
from porenet.errors import InputError

__all__ = [
    "downstream_order",
    "sort_order",
    "stop_fractions",
    "stop_fractions_reference",
    "touching_count",
]


def downstream_order(positions: np.ndarray) -> np.ndarray:
    """Indices of the grains in the order the sweep takes them: increasing y, ties by x."""
    return np.lexsort((positions[:, 0], positions[:, 1])).astype(np.int64)


@njit(cache=True)
def sort_order(order, key, tie):
    """Sort the permutation ``order`` in place by (key, tie) ascending (insertion sort).

    The grains move little per step, so yesterday's order is nearly sorted and this costs
    O(N + swaps); the result is the exact sorted order whatever the starting permutation
    (keys of distinct grains never tie in both), so it equals :func:`downstream_order`.
    """
    n = order.shape[0]
    for q in range(1, n):
        i = order[q]
        k, t = key[i], tie[i]
        r = q - 1
        while r >= 0 and (key[order[r]] > k or (key[order[r]] == k and tie[order[r]] > t)):
            order[r + 1] = order[r]
            r -= 1
        order[r + 1] = i
    return order


@njit(cache=True)
def _largest_step_squared(p, u):  # pragma: no cover - compiled
    """(max_i |u_i|², whether every position is finite) in one pass over (N, 2) arrays."""
    big = 0.0
    finite = True
    for i in range(u.shape[0]):
        s = u[i, 0] * u[i, 0] + u[i, 1] * u[i, 1]
        if s > big or s != s:
            big = s if s == s else math.inf
        finite = finite and math.isfinite(p[i, 0]) and math.isfinite(p[i, 1])
    return big, finite


def _check(positions: np.ndarray, dx: np.ndarray, diameter: float, lx: float) -> tuple:
    p = np.ascontiguousarray(positions, dtype=np.float64)
    u = np.ascontiguousarray(dx, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or u.shape != p.shape:
        raise InputError(f"positions {p.shape} and dx {u.shape} must both have shape (N, 2)")
    big, finite = _largest_step_squared(p, u) if p.shape[0] else (0.0, True)
    reach = math.sqrt(big)
    if not (math.isfinite(reach) and finite):
        raise InputError("positions and displacements must be finite")
    if diameter + 2.0 * reach >= 0.5 * lx:
        raise InputError(
            f"the step's reach d + 2·max|Δx| = {diameter + 2.0 * reach:g} m must be < lx/2 = "
            f"{0.5 * lx:g} m: the periodic box is too narrow"
        )
    return p, u, reach


#: Verlet-list skin of the stop-rule sweep, relative to d
_SKIN = 0.3

#: fractions above this count as the whole move (see _pair_fraction)
_SNAP = 1.0 - 1e-10


@njit(cache=True)
def _pair_fraction(rx: float, ry: float, ux: float, uy: float, d2: float) -> float:
    """Largest t ∈ [0, 1] before a grain at separation r moving by u touches a fixed one."""
    b = rx * ux + ry * uy
    if b >= 0.0:
        return 1.0  # receding or tangential: free
    c = rx * rx + ry * ry - d2
    if c <= 0.0:
        return 0.0  # touching (or overlapping by round-off) and approaching
    a = ux * ux + uy * uy
    disc = b * b - a * c
    if disc <= 0.0:
        return 1.0  # the path passes by
    t = c / (-b + math.sqrt(disc))
    # a contact reached at the very end of the move (a follower keeping pace with its leader,
    # up to round-off) does not stop the grain: the overlap left is < 1e-10·|Δx|
    return t if t < _SNAP else 1.0


@njit(cache=True)
def _line_fraction(y: float, uy: float, ylo: float, yhi: float) -> float:
    if uy < 0.0:
        room = y - ylo
        if room <= 0.0:
            return 0.0
        return min(1.0, room / -uy)
    if uy > 0.0:
        room = yhi - y
        if room <= 0.0:
            return 0.0
        return min(1.0, room / uy)
    return 1.0


@njit(cache=True)
def cell_grid(x, y, lx, cell):
    """Grains binned into square cells of side ≥ ``cell``, x periodic (counting sort).

    Returns (ncx, ncy, y0, cx, cy, start, members): grain i lies in cell (cx[i], cy[i]); the
    grains of cell k = cy·ncx + cx are members[start[k]:start[k + 1]]. Shared by the kernels
    of both contact modules.
    """
    n = x.shape[0]
    y0 = y.min() if n else 0.0
    ncx = max(1, int(lx // cell))
    ncy = max(1, int((y.max() - y0) // cell) + 1) if n else 1
    wx = lx / ncx  # ≥ cell
    cx = np.empty(n, dtype=np.int64)
    cy = np.empty(n, dtype=np.int64)
    count = np.zeros(ncx * ncy + 1, dtype=np.int64)
    for i in range(n):
        xi = x[i] - lx * math.floor(x[i] / lx)
        a = min(int(xi / wx), ncx - 1)
        b = min(int((y[i] - y0) / cell), ncy - 1)
        cx[i] = a
        cy[i] = b
        count[b * ncx + a + 1] += 1
    for k in range(ncx * ncy):
        count[k + 1] += count[k]
    start = count.copy()
    members = np.empty(n, dtype=np.int64)
    for i in range(n):
        k = cy[i] * ncx + cx[i]
        members[count[k]] = i
        count[k] += 1
    return ncx, ncy, y0, cx, cy, start, members


@njit(cache=True)
def verlet_list(x, y, lx, radius):
    """Pairs closer than ``radius`` (x periodic), as a symmetric CSR adjacency (start, nbrs)."""
    n = x.shape[0]
    ncx, ncy, y0, cxs, cys, start, members = cell_grid(x, y, lx, radius)
    r2 = radius * radius
    deg = np.zeros(n + 1, dtype=np.int64)
    ncol = 3 if ncx >= 3 else ncx
    for phase in range(2):
        if phase == 1:
            for i in range(n):
                deg[i + 1] += deg[i]
            fill = deg[:n].copy()
            nbrs = np.empty(deg[n], dtype=np.int64)
        for i in range(n):
            for dyc in range(-1, 2):
                cy = cys[i] + dyc
                if cy < 0 or cy >= ncy:
                    continue
                for k in range(ncol):
                    cx = (cxs[i] + k - 1) % ncx if ncx >= 3 else k
                    c = cy * ncx + cx
                    for r in range(start[c], start[c + 1]):
                        j = members[r]
                        if j == i:
                            continue
                        rx = x[i] - x[j]
                        rx -= lx * np.rint(rx / lx)
                        ry = y[i] - y[j]
                        if rx * rx + ry * ry < r2:
                            if phase == 0:
                                deg[i + 1] += 1
                            else:
                                nbrs[fill[i]] = j
                                fill[i] += 1
    return deg, nbrs


@njit(cache=True)
def _max_drift(x, y, rx0, ry0, lx):
    m = 0.0
    for i in range(x.shape[0]):
        dx = x[i] - rx0[i]
        dx -= lx * np.rint(dx / lx)
        dy = y[i] - ry0[i]
        m = max(m, dx * dx + dy * dy)
    return math.sqrt(m)


@njit(cache=True)
def _sweep(x, y, ux, uy, order, d, lx, ylo, yhi, nb_start, nbrs):
    n = x.shape[0]
    d2 = d * d
    cur_x = x.copy()
    cur_y = y.copy()
    t = np.ones(n)
    touch2 = d2 * (1.0 + 1e-6) ** 2
    count = 0
    for q in range(n):
        i = order[q]
        a, b = nb_start[i], nb_start[i + 1]
        ti = _line_fraction(cur_y[i], uy[i], ylo, yhi)
        if ti > 0.0 and (ux[i] != 0.0 or uy[i] != 0.0):
            for r in range(a, b):
                j = nbrs[r]
                rx = cur_x[i] - cur_x[j]
                rx -= lx * np.rint(rx / lx)
                tj = _pair_fraction(rx, cur_y[i] - cur_y[j], ux[i], uy[i], d2)
                if tj < ti:
                    ti = tj
                    if ti == 0.0:
                        break
        t[i] = ti
        cur_x[i] = x[i] + ti * ux[i]
        cur_y[i] = y[i] + ti * uy[i]
        # contacts at the end of the step with the grains already final (those taken before
        # i); every pair is counted once, when its later grain is taken
        for r in range(a, b):
            j = nbrs[r]
            if _taken_before(j, i, x, y):
                rx = cur_x[i] - cur_x[j]
                rx -= lx * np.rint(rx / lx)
                ry = cur_y[i] - cur_y[j]
                if rx * rx + ry * ry <= touch2:
                    count += 1
    return t, count


@njit(cache=True)
def _taken_before(j, i, x, y):
    """Whether the sweep takes grain j before grain i (increasing y, ties by x)."""
    return y[j] < y[i] or (y[j] == y[i] and x[j] < x[i])


def stop_fractions(
    positions: np.ndarray,
    dx: np.ndarray,
    diameter: float,
    lx: float,
    y_bounds: tuple[float, float],
    order: np.ndarray | None = None,
    cache: dict | None = None,
) -> tuple[np.ndarray, int]:
    """Fractions t (N,) of their displacements ``dx`` (m) the grains move under the stop rule,
    and the number of touching pairs (closer than d(1 + 1e-6)) at the end of the step.

    ``positions`` (N, 2) m, x periodic with period ``lx`` (m), ``y_bounds`` = (outlet, inlet)
    lines (m); a centre stays within [y_out + d/2, y_in − d/2]. The grains move one after the
    other, downstream first (:func:`downstream_order`), each against the others' current
    positions; the actual displacements are ``t[:, None] * dx``. Compiled (numba).

    Candidates: a Verlet list of the pairs closer than d + skin (skin = 0.3 d), kept in
    ``cache`` (a dict owned by the run) and rebuilt when the grains drifted so far since its
    build that 2·(drift + max|Δx|) > skin, so it always holds every pair that can meet during
    the step. ``order`` (optional, int64, sorted in place): the sweep order of the previous
    step, a cheap start for the sort. The result depends on neither.
    """
    p, u, reach = _check(positions, dx, diameter, lx)
    d = float(diameter)
    x, y = np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1])
    if order is None or order.shape[0] != p.shape[0]:
        order = downstream_order(p)
    else:
        order = sort_order(order, y, x)
    cache = {} if cache is None else cache
    need = 2.0 * reach * (1.0 + 1e-9)  # the skin this step needs with a fresh list
    skin = max(need, min(max(_SKIN * d, 2.0 * need), 0.49 * lx - d))
    ref = cache.get("ref")
    ok = ref is not None and ref[0].shape[0] == x.shape[0]
    if ok:
        drift = _max_drift(x, y, ref[0], ref[1], float(lx))
        ok = 2.0 * (drift + reach) * (1.0 + 1e-9) <= cache["skin"]
    if not ok:
        if d + skin >= 0.5 * lx:
            raise InputError(
                f"the pair search radius {d + skin:g} m must be < lx/2 = {0.5 * lx:g} m: the "
                "periodic box is too narrow for this step"
            )
        cache["ref"] = (x.copy(), y.copy())
        cache["skin"] = skin
        cache["list"] = verlet_list(x, y, float(lx), d + skin)
    nb_start, nbrs = cache["list"]
    ylo, yhi = y_bounds[0] + 0.5 * d, y_bounds[1] - 0.5 * d
    return _sweep(
        x, y, np.ascontiguousarray(u[:, 0]), np.ascontiguousarray(u[:, 1]), order, d,
        float(lx), float(ylo), float(yhi), nb_start, nbrs,
    )  # fmt: skip


def stop_fractions_reference(
    positions: np.ndarray,
    dx: np.ndarray,
    diameter: float,
    lx: float,
    y_bounds: tuple[float, float],
) -> np.ndarray:
    """Plain-numpy statement of :func:`stop_fractions` (all pairs, one grain at a time)."""
    p, u, _ = _check(positions, dx, diameter, lx)
    d = float(diameter)
    ylo, yhi = y_bounds[0] + 0.5 * d, y_bounds[1] - 0.5 * d
    cur = p.copy()
    t = np.ones(p.shape[0])
    for i in downstream_order(p):
        ux, uy = u[i]
        if uy < 0:
            ti = 0.0 if cur[i, 1] <= ylo else min(1.0, (cur[i, 1] - ylo) / -uy)
        elif uy > 0:
            ti = 0.0 if cur[i, 1] >= yhi else min(1.0, (yhi - cur[i, 1]) / uy)
        else:
            ti = 1.0
        r = cur[i] - cur
        r[:, 0] -= lx * np.rint(r[:, 0] / lx)
        b = r @ u[i]
        c = (r * r).sum(axis=1) - d * d
        a = float(u[i] @ u[i])
        with np.errstate(invalid="ignore", divide="ignore"):
            disc = b * b - a * c
            tc = np.where(c <= 0.0, 0.0, c / (-b + np.sqrt(np.maximum(disc, 0.0))))
        tc = np.where(tc < _SNAP, tc, 1.0)
        hit = (b < 0.0) & ((c <= 0.0) | (disc > 0.0))
        hit[i] = False
        if hit.any():
            ti = min(ti, float(tc[hit].min()))
        t[i] = ti
        cur[i] = p[i] + ti * u[i]
    return t


def touching_count(positions: np.ndarray, diameter: float, lx: float, rtol: float = 1e-6) -> int:
    """Number of pairs closer than d(1 + rtol) (reference of the kernel's contact count)."""
    i, _, _ = candidate_pairs(positions, diameter * (1.0 + rtol), lx)
    return int(i.size)
