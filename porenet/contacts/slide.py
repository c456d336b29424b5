"""The ``slide`` contact rule: frictionless hard disks, no overlap after a step, free sliding.

Kept for comparison with the paper's ``stop`` rule (:mod:`porenet.contacts.stop`, DESIGN §3.7).

All lengths are metres, velocities m/s. Grains are disks of one diameter d, centres ``positions``
(N, 2) with x periodic (period ``lx``, positions in [0, lx)) and y between two frictionless walls
(the outlet line at ``y_bounds[0]`` at the bottom, the inlet line at ``y_bounds[1]`` at the top):
a centre must stay within [y_out + d/2, y_in − d/2].

:func:`resolve_contacts` turns proposed displacements (from the drag integrator) into admissible
ones by projection rounds: the pair constraints of the working set (pairs closer than
d(1 + 0.05) at the current end positions q) are linearised at q, n_k·(c_i − c_j) ≥ t_k − |s_k|,
with the wall constraints of grains near a wall, and q is moved to the nearest point of that
polyhedron, min ½|c|² (equal masses; a pinned grain takes no correction): a convex QP. The
correction is along the contact normals only (frictionless sliding: a grain driven obliquely into
another keeps its tangential motion), and since the half-plane n·s ≥ t lies inside |s| ≥ t every
working-set pair is admissible after the round; one round is the rule, a second one only when a
pair outside the working set was pushed into contact. The QP is solved by an augmented
Lagrangian method with semismooth Newton inner steps (fast when the active set settles in a few
factorisations), and when that exceeds a small budget, by a primal–dual interior point method
(robust for near-degenerate jammed piles, where redundant contacts make the multipliers
non-unique) polished by the Newton solver; only if both fail do plain Jacobi sweeps take over.
The interior point matrices share one pattern per QP: it is ordered and analysed once
(:mod:`porenet.cholesky`, the pressure solve's compiled Cholesky). A run whose QPs keep
defeating the Newton solver (jammed piles) goes to the interior point method first (the solver
routes of :class:`NeighbourList`).
Rounds repeat until every pair distance is ≥ d(1 − tol/2). Pair candidates come from a Verlet
list (:class:`NeighbourList`, a periodic :class:`scipy.spatial.cKDTree`) that contains every
pair closer than d + 2·m + 0.05d, m ≥ the largest final displacement (rebuilt if corrections
push a grain further), so no pair that can touch is missed. ``docs/dynamics.md`` has the
details and the measured costs.

Guarantee. If the start configuration is admissible (every pair distance ≥ d(1 − tol), every
centre within the walls) the result is admissible: after ``max_iterations`` sweeps, every grain
of a pair that still overlaps has its displacement halved (after four halvings set to zero) and
the check is repeated; a pair of grains both at their start positions is admissible, so this
ends.
:attr:`ContactResult.n_scaled_back` counts such grains (zero in normal operation).

:func:`remove_approach_velocity` makes the velocities consistent with the contacts: the new
velocities are the projection of the old ones onto {no contact approaches, no grain moves into a
wall} (perfectly inelastic, frictionless, equal masses), the same QP and solver.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from porenet.cholesky import PatternCache, PatternCholesky
from porenet.contacts import _projection_kernels as _pk
from porenet.contacts.geometry import candidate_pairs, overlaps
from porenet.errors import InputError, require_range

__all__ = [
    "ContactResult",
    "NeighbourList",
    "candidate_pairs",
    "overlaps",
    "remove_approach_velocity",
    "resolve_contacts",
]

#: pairs closer than d(1 + _BAND) (and grains that close to a wall) enter a projection round
_BAND = 0.05
#: Newton (QP) rounds of one call before plain sweeps take over
_MAX_ROUNDS = 50
#: factorisation budget of the active-set (augmented Lagrangian) solver before the interior point
_BUDGET = 6
#: factorisation budget of the active-set polish after an interior point solve
_POLISH = 6
#: Newton matrices up to this size are factorised densely (Cholesky), larger ones by sparse LU
_DENSE_MAX = 200
#: the same for the interior point matrices (refactorised every iteration)
_DENSE_MAX_IPM = 50
#: while a run's projections of one kind go to the interior point method first, every this
#: many calls the active-set solver is tried again (it is the cheaper one when it succeeds)
_RETRY_EVERY = 25
#: the interior point method started from the previous call's multipliers (scaled units, see
#: ``_solve_qp_ipm``) shifts every λ and slack by this much into the interior
_IPM_WARM_SHIFT = 1e-3


@dataclass
class _Route:
    """Which QP solver a run tries first for one kind of projection (positions or velocities).

    Jammed piles defeat the active-set solver (it spends its budget, then the interior point
    method and a polish that fails as well run anyway); once that happened, the next calls go
    to the interior point method directly, with the polish only while it succeeds, and every
    ``_RETRY_EVERY`` calls the full path is tried again. Held by a :class:`NeighbourList` and
    cleared by its ``reset()``."""

    ipm_first: bool = False
    polish: bool = True
    calls: int = 0


@dataclass(frozen=True)
class ContactResult:
    """Outcome of :func:`resolve_contacts` (lengths in metres).

    ``dx`` (N, 2): corrected displacements. ``pairs`` (K, 2): grains i < j in contact after the
    step (distance ≤ d(1 + contact_gap)); ``normals`` (K, 2): unit vectors from j to i
    (minimum image in x) at the end positions. ``wall_low``/``wall_high``: indices of grains
    touching the outlet (bottom) / inlet (top) wall after the step. ``n_iterations``: projection
    sweeps; ``n_rebuilds``: candidate-list rebuilds; ``n_scaled_back``: grains whose
    displacement the fallback reduced; ``max_overlap``: largest remaining overlap / d (≥ 0);
    ``converged``: the projection met its tolerance without the fallback; ``loaded`` (K,) bool:
    the pairs that carried a correction (a positive multiplier) in the last projection round,
    the natural first guess of the contacts that :func:`remove_approach_velocity` must stop.
    """

    dx: np.ndarray
    pairs: np.ndarray
    normals: np.ndarray
    wall_low: np.ndarray
    wall_high: np.ndarray
    n_iterations: int
    n_newton: int
    n_rebuilds: int
    n_scaled_back: int
    max_overlap: float
    converged: bool
    loaded: np.ndarray | None = None


class NeighbourList:
    """Verlet list of candidate pairs, reused over steps while it stays valid (lengths in m).

    Built with radius d + ``skin``·d around reference positions; it still contains every pair
    closer than d + 2·reach as long as 2·(reach + drift) ≤ skin·d, where drift is the largest
    (minimum-image) move of any grain since the build. :meth:`candidates` checks this and
    rebuilds (with :func:`candidate_pairs`) only when needed, so the common step costs O(N)
    with no tree search. Pass one instance to every :func:`resolve_contacts` call of a run; the
    caller's positions may be x-wrapped between calls.

    With ``warm_start=True`` it also carries the contact multipliers (the normal "forces" of the
    projection QPs) of the last :func:`resolve_contacts` and :func:`remove_approach_velocity`
    calls that were given it, keyed by pair and wall, and the next calls start their QP from
    them. (Measured: no consistent gain yet, so it is off by default.) The results then depend
    on that state to within the solver tolerance, not bit for bit: a run that must resume
    bit-identically calls :meth:`reset` at the same steps in the resumed and the uninterrupted
    run (e.g. at every checkpoint step). The results never depend on which pairs beyond d(1 + 0.05) the list holds.

    It also carries the run's QP solver routes (:class:`_Route`: a jammed pile goes to the
    interior point method first) and, always, the multipliers of the last projections: the
    interior point method starts from them whatever ``warm_start`` (the active-set solver only
    with it); both change the results within the solver tolerance, so the same rule applies:
    :meth:`reset` at the steps where a resumed run restarts.
    """

    def __init__(
        self, diameter: float, lx: float, skin: float = 0.3, *, warm_start: bool = False
    ) -> None:
        self.diameter = require_range("diameter", float(diameter), 0.0, None, low_open=True)
        self.lx = require_range("lx", float(lx), 0.0, None, low_open=True)
        self.skin = require_range("skin", float(skin), 0.0, None, low_open=True)
        self.warm_start = bool(warm_start)
        self.n_builds = 0
        self._ref: np.ndarray | None = None
        self._radius = 0.0
        self._i = self._j = np.zeros(0, dtype=np.intp)
        self.reset()

    def reset(self) -> None:
        """Forget the warm-start multipliers, the solver routes and the Verlet list (the next
        call starts cold)."""
        self._ref = None
        self._warm: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._routes = {"x": _Route(), "v": _Route()}
        #: the stop rule's last sweep and push orders, kept as starts for the next sorts
        #: (results never depend on them)
        self.sweep_orders: dict[str, np.ndarray] = {}
        #: the stop rule's Verlet list (porenet.contacts.stop.stop_fractions)
        self.stop_cache: dict = {}
        #: the projections' last analysed Gram pattern (results never depend on it)
        self.patterns = PatternCache()

    def route(self, kind: str) -> _Route:
        """The QP solver route of the run's position (``"x"``) or velocity (``"v"``) projections."""
        return self._routes[kind]

    def _recall(self, kind: str, keys: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Stored multipliers of ``kind`` for the row ``keys`` (0 for unknown rows) as the
        starts ``(active-set solver, interior point method)``: the first only with
        ``warm_start``; None where there is nothing to start from."""
        lam = self._stored(kind, keys)
        return (lam if self.warm_start else None), lam

    def _stored(self, kind: str, keys: np.ndarray) -> np.ndarray | None:
        if kind not in self._warm:
            return None
        k, lam = self._warm[kind]
        if k.size == 0:
            return None
        pos = np.minimum(np.searchsorted(k, keys), k.size - 1)
        return np.where(k[pos] == keys, lam[pos], 0.0)

    def _store(self, kind: str, keys: np.ndarray, lam: np.ndarray) -> None:
        keep = lam > 0.0
        order = np.argsort(keys[keep], kind="stable")
        self._warm[kind] = (keys[keep][order], lam[keep][order])

    def candidates(
        self, positions: np.ndarray, reach: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(i, j, shift)`` containing every pair closer than d + 2·reach (see class doc)."""
        pos = np.asarray(positions, dtype=np.float64)
        d, lx = self.diameter, self.lx
        valid = self._ref is not None and self._ref.shape == pos.shape
        if valid:
            assert self._ref is not None
            mv = pos - self._ref
            mv[:, 0] -= lx * np.round(mv[:, 0] / lx)
            drift = float(np.sqrt((mv * mv).sum(axis=1)).max()) if pos.shape[0] else 0.0
            valid = 2.0 * (reach + drift) <= self._radius - d
        if not valid:
            need = d + 2.0 * reach * (1.0 + 1e-9)
            self._radius = max(need, min(d + max(self.skin * d, 4.0 * reach), 0.49 * self.lx))
            self._i, self._j, _ = candidate_pairs(pos, self._radius, lx)
            self._ref = pos.copy()
            self.n_builds += 1
        i, j = self._i, self._j
        shift = lx * np.round((pos[i, 0] - pos[j, 0]) / lx)
        return i, j, shift


def _rows_of(a: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``a[index]`` for a 2-D ``a`` and an integer or boolean ``index``: the same rows, by
    ``np.take``/``np.compress`` (numpy's fancy indexing of 2-D arrays costs ≈ 5× as much:
    216 against 35 µs for 2 × 5000 rows here, a tenth of a `project` step in all)."""
    if index.dtype == np.bool_:
        if index.shape != a.shape[:1]:  # (np.compress would cut the rows to a short mask)
            raise IndexError(f"boolean index of shape {index.shape} for {a.shape[0]} rows")
        return np.compress(index, a, axis=0)
    return np.take(a, index, axis=0)


def _separation(q: np.ndarray, i: np.ndarray, j: np.ndarray, shift: np.ndarray) -> np.ndarray:
    sep = _rows_of(q, i) - _rows_of(q, j)
    sep[:, 0] -= shift
    return sep


def _clamp_walls(pos_y: np.ndarray, dx: np.ndarray, ylo: float, yhi: float, mobile) -> None:
    y = pos_y + dx[:, 1]
    low = y < ylo
    high = y > yhi
    if low.any() or high.any():
        fix = (low | high) & mobile
        dx[fix, 1] = np.clip(y[fix], ylo, yhi) - pos_y[fix]


def resolve_contacts(
    positions: np.ndarray,
    dx: np.ndarray,
    diameter: float,
    lx: float,
    y_bounds: tuple[float, float],
    tol: float = 1e-9,
    *,
    pinned: np.ndarray | None = None,
    neighbours: NeighbourList | None = None,
    max_iterations: int = 2000,
    stall_window: int = 100,
    jacobi_sweeps: int = 0,
    relaxation: float = 1.0,
    contact_gap: float = 1e-6,
) -> ContactResult:
    """Correct proposed displacements ``dx`` (m) so that no disks overlap and none leaves the walls.

    ``positions`` (N, 2): admissible start centres (m; x in [0, lx), pair distances
    ≥ d(1 − tol), y within [y_out + d/2, y_in − d/2] with ``y_bounds = (y_out, y_in)``).
    ``diameter`` d, ``lx`` the x period (m). After the step every pair distance is ≥ d(1 − tol)
    and every centre within the walls (see the module docstring for the method and the
    guarantee). ``pinned`` (N,) bool marks grains that must not move (their dx is ignored and
    they take no correction: an infinite mass). ``neighbours``: a :class:`NeighbourList` kept
    across steps (strongly recommended in a run; without it a tree is built every call). When
    nothing touches, ``dx`` is returned unchanged (bit for bit) apart from wall clamping.
    ``contact_gap`` (relative to d) decides which pairs and walls are reported as in contact.
    ``max_iterations`` caps the projection rounds (QP solves and Jacobi sweeps) before the
    fallback; ``max_iterations = 0`` is the fallback alone. ``jacobi_sweeps`` Jacobi sweeps run
    before each QP (default none; negative: sweeps only, no QP). The sweeps, used when a QP
    fails, go to the fallback when the largest overlap has not halved over ``stall_window``
    sweeps (a jammed cluster); ``relaxation`` scales their averaged corrections.
    """
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise InputError(f"positions has shape {pos.shape}: expected (N, 2)")
    n = pos.shape[0]
    d = require_range("diameter", float(diameter), 0.0, None, low_open=True, unit="m")
    lx = require_range("lx", float(lx), 0.0, None, low_open=True, unit="m")
    tol = require_range("tol", float(tol), 0.0, 0.1, low_open=True)
    y_out, y_in = (float(b) for b in y_bounds)
    ylo, yhi = y_out + 0.5 * d, y_in - 0.5 * d
    if not ylo <= yhi:
        raise InputError(
            f"y_bounds = ({y_out:g}, {y_in:g}) m leave no room for a grain of diameter {d:g} m"
        )
    step = np.array(dx, dtype=np.float64)  # a copy: the caller's array is never changed
    if step.shape != pos.shape:
        raise InputError(f"dx has shape {step.shape}: expected {pos.shape}")
    if not (np.isfinite(pos).all() and np.isfinite(step).all()):
        raise InputError("positions and dx must be finite")
    slack = tol * d
    if n and (pos[:, 1].min() < ylo - slack or pos[:, 1].max() > yhi + slack):
        raise InputError(
            f"start y outside the walls: allowed [{ylo:g}, {yhi:g}] m, "
            f"got [{pos[:, 1].min():g}, {pos[:, 1].max():g}] m"
        )
    if pinned is None:
        mobile = np.ones(n, dtype=bool)
    else:
        mobile = ~np.asarray(pinned, dtype=bool)
        if mobile.shape != (n,):
            raise InputError(f"pinned has shape {mobile.shape}: expected ({n},)")
        step[~mobile] = 0.0
    weight = mobile.astype(np.float64)
    if neighbours is None:
        neighbours = NeighbourList(d, lx)
    elif neighbours.diameter != d or neighbours.lx != lx:
        raise InputError("neighbours was built for another diameter or box width")

    _clamp_walls(pos[:, 1], step, ylo, yhi, mobile)
    dist_ok = d * (1.0 - 0.5 * tol)  # internal target: half the allowed overlap
    target = d * (1.0 + tol)  # a violated pair is pushed a little beyond contact
    near = d * (1.0 + _BAND)  # pairs closer than this form the working set of a round

    def magnitude(a: np.ndarray) -> float:
        return float(np.sqrt((a * a).sum(axis=1)).max()) if a.shape[0] else 0.0

    def pairs_for(reach: float):
        # every pair closer than d + 2·reach + band·d at the start: with |dx| ≤ reach this is
        # every pair closer than `near` at the end, whatever list (fresh or reused) it comes from
        i, j, shift = neighbours.candidates(pos, reach + 0.5 * _BAND * d)
        wsum = weight[i] + weight[j]
        keep = wsum > 0  # both pinned: nothing can change the pair
        i, j, shift, wsum = i[keep], j[keep], shift[keep], wsum[keep]
        sep0 = _separation(pos, i, j, shift)
        return i, j, shift, sep0, weight[i] / wsum, weight[j] / wsum

    builds0 = neighbours.n_builds
    proposal = step.copy()
    reach = max(magnitude(step), 1e-3 * d)
    reach_cap = max(reach, (0.49 * lx - d) / 2.0 - 0.5 * _BAND * d)
    i, j, shift, sep0, share_i, share_j = pairs_for(reach)
    if sep0.shape[0]:
        d2 = (sep0 * sep0).sum(axis=1)
        k = int(np.argmin(d2))
        if d2[k] < (d * (1.0 - tol)) ** 2:
            raise InputError(
                f"start configuration overlaps: grains {i[k]} and {j[k]} are "
                f"{np.sqrt(d2[k]) / d:.12g} d apart, allowed >= 1 - tol = {1.0 - tol:.12g} d"
            )

    iterations = 0
    history: list[float] = []
    stalled = False
    newton_steps = 0
    try_qp = jacobi_sweeps >= 0
    qp_failures = 0
    converged = False
    loaded_keys = np.zeros(0, dtype=np.int64)
    while True:
        q = pos + step
        sep = _separation(q, i, j, shift)
        dist2 = (sep * sep).sum(axis=1)
        if not (dist2 < dist_ok * dist_ok).any():
            # the candidate list is complete only if no grain moved beyond `reach`
            m = magnitude(step)
            if m <= reach:
                converged = True
                break
            if m > reach_cap:
                # corrections pushed a grain further than the periodic box can search:
                # give up the projection and scale back the proposal instead
                step = proposal.copy()
                break
            reach = min(1.5 * m, reach_cap)
            i, j, shift, sep0, share_i, share_j = pairs_for(reach)
            continue
        if iterations >= max_iterations:
            break
        # the working set: pairs near contact, with grain-local arrays
        w = dist2 < near * near
        wi, wj, wshift, wsep0 = i[w], j[w], shift[w], _rows_of(sep0, w)
        wsi, wsj = share_i[w], share_j[w]
        grains, inv = _pk.unique_inverse(np.concatenate((wi, wj)), n)
        li, lj = inv[: wi.size], inv[wi.size :]
        ng = grains.size
        p0 = _rows_of(pos, grains)
        st = _rows_of(step, grains)
        mob = mobile[grains]
        inner = jacobi_sweeps + 1 if try_qp else 200
        for sweep in range(inner):
            lq = p0 + st
            s_ = _separation(lq, li, lj, wshift)
            dd = (s_ * s_).sum(axis=1)
            if not (dd < dist_ok * dist_ok).any() or iterations >= max_iterations:
                break
            iterations += 1
            if try_qp and sweep == jacobi_sweeps:
                # one Newton round: project onto the constraints linearised here (a QP)
                newton_steps += 1
                first = newton_steps == 1
                keys = (grains, wi.astype(np.int64) * n + wj, n)
                warm = neighbours if first else None
                round_keys = _project_linearised(
                    p0,
                    st,
                    li,
                    lj,
                    wshift,
                    wsep0,
                    mob,
                    d,
                    target,
                    dist_ok,
                    ylo,
                    yhi,
                    keys,
                    warm,
                    neighbours.route("x"),
                    neighbours.patterns,
                )
                if round_keys is not None:
                    loaded_keys = round_keys
                    _clamp_walls(p0[:, 1], st, ylo, yhi, mob)
                    break
                qp_failures += 1
                try_qp = False  # degenerate beyond the QP solver: sweeps from here on
                continue
            # stall detection: the largest overlap must halve every `stall_window` sweeps
            history.append(d - np.sqrt(dd.min()))
            if len(history) > 2 * stall_window and history[-1] > 0.5 * history[-1 - stall_window]:
                stalled = True
                break
            act = dd < d * d
            ia, ja = li[act], lj[act]
            sa = s_[act]
            dist = np.sqrt(dd[act])
            # coincident centres (only after a huge step): use the start direction
            tiny = dist < 1e-12 * d
            if tiny.any():
                sa[tiny] = wsep0[act][tiny]
                dist[tiny] = np.sqrt((sa[tiny] ** 2).sum(axis=1))
            corr = ((target - dist) / dist)[:, None] * sa  # full correction along the normal
            ci = corr * wsi[act][:, None]
            cj = corr * wsj[act][:, None]
            cnt = np.bincount(ia, minlength=ng) + np.bincount(ja, minlength=ng)
            scale = relaxation / np.maximum(cnt, 1)
            scale[cnt == 1] = 1.0  # a single constraint is met exactly
            st[:, 0] += scale * (np.bincount(ia, ci[:, 0], ng) - np.bincount(ja, cj[:, 0], ng))
            st[:, 1] += scale * (np.bincount(ia, ci[:, 1], ng) - np.bincount(ja, cj[:, 1], ng))
            _clamp_walls(p0[:, 1], st, ylo, yhi, mob)
        step[grains] = st
        if stalled:
            break
        if try_qp and newton_steps >= _MAX_ROUNDS:
            try_qp = False  # the rounds do not settle (pairs keep entering): sweeps

    scaled_back = 0
    if not converged:
        # guaranteed fallback: shrink the displacements of grains in still-violated pairs
        m = magnitude(step)
        if m > reach_cap:
            step = proposal.copy()  # its reach is covered by the first candidate list
        elif m > reach:
            reach = m
            i, j, shift, sep0, share_i, share_j = pairs_for(reach)
        floor2 = np.minimum(dist_ok * dist_ok, (sep0 * sep0).sum(axis=1))
        factor = np.ones(n)
        proposed = step
        touched = np.zeros(n, dtype=bool)
        while True:
            step = proposed * factor[:, None]
            sep = _separation(pos + step, i, j, shift)
            bad = (sep * sep).sum(axis=1) < floor2
            if not bad.any():
                break
            grains = np.unique(np.concatenate((i[bad], j[bad])))
            touched[grains] = True
            factor[grains] = np.where(factor[grains] > 1.0 / 16.0, 0.5 * factor[grains], 0.0)
        scaled_back = int(touched.sum())

    q = pos + step
    sep = _separation(q, i, j, shift)
    dist = np.sqrt((sep * sep).sum(axis=1))
    max_overlap = float(max(0.0, (d - dist.min()) / d)) if dist.size else 0.0
    touch = dist <= d * (1.0 + contact_gap)
    pairs = np.column_stack((i[touch], j[touch])).astype(np.intp)
    loaded = _pk.members(i[touch].astype(np.int64) * n + j[touch], loaded_keys)
    normals = _rows_of(sep, touch) / dist[touch][:, None]
    y = q[:, 1]
    gap = contact_gap * d
    wall_low = np.flatnonzero(y <= ylo + gap)
    wall_high = np.flatnonzero(y >= yhi - gap)
    return ContactResult(
        dx=step,
        pairs=pairs,
        normals=normals,
        wall_low=wall_low,
        wall_high=wall_high,
        n_iterations=iterations,
        n_newton=newton_steps,
        n_rebuilds=neighbours.n_builds - builds0,
        n_scaled_back=scaled_back,
        max_overlap=max_overlap,
        converged=converged,
        loaded=loaded,
    )


class _Rows:
    """A linear constraint system A c ≥ g on grain displacements (or velocity changes) c.

    c is flat, (x_0, y_0, x_1, y_1, ...) over ``ng`` grains. Pair rows k (grains a_k, b_k, unit
    normal n_k from b to a): m_a n_k·c_a − m_b n_k·c_b, with m = 1 for a mobile grain and 0 for a
    pinned one; wall rows: σ·c_y of a mobile grain (σ = +1 at the bottom wall, −1 at the top).
    A is kept as index arrays (4 entries a pair row, 1 a wall row), so Aᵀλ and A·c are bincounts
    and gathers; a scipy matrix is built only for the Newton matrix of an active set.
    """

    def __init__(
        self,
        ng: int,
        pa: np.ndarray,
        pb: np.ndarray,
        nrm: np.ndarray,
        mob: np.ndarray,
        wg: np.ndarray,
        wsign: np.ndarray,
        patterns: PatternCache | None = None,
    ) -> None:
        ma = mob[pa].astype(np.float64)
        mb = mob[pb].astype(np.float64)
        self.ng = ng
        self.kp = pa.size
        self.nc = pa.size + wg.size
        self.pcols = np.column_stack((2 * pa, 2 * pa + 1, 2 * pb, 2 * pb + 1))
        self.pvals = np.column_stack(
            (nrm[:, 0] * ma, nrm[:, 1] * ma, -nrm[:, 0] * mb, -nrm[:, 1] * mb)
        )
        self.wcols = 2 * wg + 1
        self.wvals = np.asarray(wsign, dtype=np.float64)
        self._gram: sp.csc_matrix | None = None
        self._cholesky: PatternCholesky | None = None
        self._patterns = patterns  # the run's analysed patterns (None: analyse afresh)
        self._layout: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def gram_layout(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(row, column) of every stored entry of :meth:`gram` and the positions of its
        diagonal entries."""
        if self._layout is None:
            m = self.gram()
            col = np.repeat(np.arange(self.nc), np.diff(m.indptr))
            self._layout = (m.indices, col, np.flatnonzero(m.indices == col))
        return self._layout

    def cholesky(self) -> PatternCholesky:
        """A :class:`~porenet.cholesky.PatternCholesky` on the pattern of :meth:`gram` (the
        interior point matrices M + diag(s/λ)): ordered and analysed once per system."""
        if self._cholesky is None:
            m = self.gram()
            make = PatternCholesky if self._patterns is None else self._patterns.get
            self._cholesky = make(m.indptr, m.indices)
        return self._cholesky

    @classmethod
    def with_walls(
        cls, ng, pa, pb, nrm, mob, low: np.ndarray, high: np.ndarray, patterns=None
    ) -> _Rows:
        """The pair rows and the wall rows of the grains ``low`` (bottom wall, σ = +1) and
        ``high`` (top wall, σ = −1), in that order."""
        return cls(
            ng,
            pa,
            pb,
            nrm,
            mob,
            np.concatenate((low, high)),
            np.concatenate((np.ones(low.size), -np.ones(high.size))),
            patterns,
        )

    def gram(self) -> sp.csc_matrix:
        """M = AAᵀ (nc × nc, symmetric, CSC with sorted indices), built once per system.

        Every diagonal entry is stored and ≥ 1 (a row has a unit normal on a mobile grain)."""
        if self._gram is None:
            # (a compiled pass with scipy's arithmetic for (A @ A.T).tocsc(), bit for bit:
            # the sparse product and its format conversions were ≈ 7 % of a `project` step)
            data, indices, indptr = _pk.gram_csc(
                self.pcols, self.pvals, self.wcols, self.wvals, 2 * self.ng
            )
            m = sp.csc_matrix((data, indices, indptr), shape=(self.nc, self.nc))
            m.has_sorted_indices = True
            self._gram = m
        return self._gram

    def gram_block(self, rows: np.ndarray, shift: float) -> sp.csc_matrix:
        """M[rows][:, rows] + ``shift``·I for sorted row indices, gathered from :meth:`gram`
        with index arithmetic (no sparse products: this is built once per active set)."""
        m = self.gram()
        data, indices, indptr = _pk.gram_block_csc(
            m.indptr, m.indices, m.data, np.ascontiguousarray(rows, dtype=np.int64), self.nc, shift
        )
        nr = rows.size
        return sp.csc_matrix((data, indices, indptr), shape=(nr, nr))

    def at(self, lam: np.ndarray) -> np.ndarray:
        """Aᵀλ, shape (2·ng,)."""
        return _pk.apply_rows_transposed(
            self.pcols, self.pvals, self.wcols, self.wvals, lam, 2 * self.ng
        )

    def a(self, c: np.ndarray) -> np.ndarray:
        """A·c, shape (nc,)."""
        return _pk.apply_rows(self.pcols, self.pvals, self.wcols, self.wvals, c)

    def _masked_gram_solver(self, sel: np.ndarray, shift: float):
        """A solver for M[sel][:, sel] + shift·I through the system's :class:`PatternCholesky`
        (already analysed by the interior point method): the full pattern with the rows and
        columns outside ``sel`` replaced by identity rows, a numeric refactorisation only. The
        factor object holds one factorisation; a solver whose values are no longer the current
        ones refactorises them first."""
        chol = self._cholesky
        assert chol is not None
        rows_e, cols_e, diag = self.gram_layout()
        on = np.zeros(self.nc, dtype=bool)
        on[sel] = True
        data = _pk.masked_gram_values(self.gram().data, rows_e, cols_e, diag, on, shift)
        version = [chol.factor(data)]
        full = np.zeros(self.nc)

        def solve(r: np.ndarray) -> np.ndarray:
            if chol.version != version[0]:
                version[0] = chol.factor(data)
            full[sel] = r
            return chol.solve(full)[sel]

        return solve

    def newton_solver(self, active: np.ndarray, rho: float):
        """A solver for (I + ρ A_SᵀA_S) x = b over the rows S = ``active`` (bool).

        Only the coordinates that appear in S are coupled (elsewhere the matrix is I). Small
        systems are assembled densely (one BLAS product) and Cholesky-factorised; large ones
        as the product BᵀB of one CSR matrix B = [√ρ A_S; I] built from raw arrays, factorised
        by SuperLU in symmetric mode (fill-reducing ordering of the symmetric pattern,
        diagonal pivots: the matrix is SPD).
        """
        kp = self.kp
        rp = np.flatnonzero(active[:kp])
        rw = np.flatnonzero(active[kp:])
        npr, nw = rp.size, rw.size
        m = _pk.count_distinct(self.pcols, rp, self.wcols, rw, 2 * self.ng)
        if m > _DENSE_MAX and npr + nw < m:
            cols = lc_p = lc_w = None  # (the dual solve needs no local coordinates)
        else:
            cols, inv = _pk.unique_inverse(
                np.concatenate((_rows_of(self.pcols, rp).ravel(), self.wcols[rw])), 2 * self.ng
            )
            lc_p = inv[: 4 * npr]
            lc_w = inv[4 * npr :]
        if m <= _DENSE_MAX:
            a = np.zeros((npr + nw, m))
            a[np.repeat(np.arange(npr), 4), lc_p] = _rows_of(self.pvals, rp).ravel()
            a[npr + np.arange(nw), lc_w] = self.wvals[rw]
            h = rho * (a.T @ a)
            h.flat[:: m + 1] += 1.0
            cf = sla.cho_factor(h, lower=True, check_finite=False)

            def solve_local(b: np.ndarray) -> np.ndarray:
                return sla.cho_solve(cf, b, check_finite=False)

        elif npr + nw < m:
            # fewer rows than coordinates: the same solve through the dual (Woodbury),
            # (I + ρAᵀA)⁻¹ = I − Aᵀ(AAᵀ + I/ρ)⁻¹A, a smaller sparse SPD factorisation whose
            # matrix is a principal block of the system's Gram matrix
            sel = np.concatenate((rp, kp + rw))
            if self._cholesky is not None:
                dual_solve = self._masked_gram_solver(sel, 1.0 / rho)
            else:
                dual_solve = spla.splu(
                    self.gram_block(sel, 1.0 / rho),
                    permc_spec="MMD_AT_PLUS_A",
                    diag_pivot_thresh=0.0,
                    options={"SymmetricMode": True},
                ).solve
            pc, pv = _rows_of(self.pcols, rp), _rows_of(self.pvals, rp)
            wc, wv = self.wcols[rw], self.wvals[rw]

            def solve_dual(b: np.ndarray) -> np.ndarray:
                y = dual_solve(_pk.apply_rows(pc, pv, wc, wv, b))
                return _pk.subtract_rows_transposed(pc, pv, wc, wv, y, b)

            return solve_dual

        else:
            r = np.sqrt(rho)
            indices = np.concatenate((lc_p, lc_w, np.arange(m)))
            data = np.concatenate(
                (r * _rows_of(self.pvals, rp).ravel(), r * self.wvals[rw], np.ones(m))
            )
            indptr = np.concatenate(
                (
                    np.arange(0, 4 * npr + 1, 4),
                    4 * npr + np.arange(1, nw + 1),
                    4 * npr + nw + np.arange(1, m + 1),
                )
            )
            b_mat = sp.csr_matrix((data, indices, indptr), shape=(npr + nw + m, m))
            h = (b_mat.T @ b_mat).tocsc()
            lu = spla.splu(
                h,
                permc_spec="MMD_AT_PLUS_A",
                diag_pivot_thresh=0.0,
                options={"SymmetricMode": True},
            )
            solve_local = lu.solve

        def solve(b: np.ndarray) -> np.ndarray:
            x = b.copy()
            x[cols] = solve_local(b[cols])
            return x

        return solve


def _solve_qp(
    rows: _Rows,
    g: np.ndarray,
    *,
    tol: float,
    lam0: np.ndarray | None = None,
    active0: np.ndarray | None = None,
    comp_tol: float = 1e-8,
    rho: float = 1e6,
    rho_growth: float = 10.0,
    rho_max: float = 1e8,
    max_outer: int = 60,
    max_newton: int = 40,
    max_factorisations: int | None = None,
) -> tuple[np.ndarray | None, np.ndarray, int]:
    """min ½|c|² subject to A c ≥ g (``rows``); returns ``(c, λ, factorisations)``.

    c is None when the solver failed. Augmented Lagrangian (the method of multipliers, i.e. the
    proximal point method on the dual, which does not care that redundant contacts in jammed
    clusters make the multipliers non-unique) with exact inner solves: for multipliers λ (start
    ``lam0`` or 0) minimise the convex, piecewise quadratic φ(c) = ½|c|² + ρ/2·|max(0, g + λ/ρ −
    A c)|² by semismooth Newton steps, (I + ρ A_SᵀA_S) δ = −∇φ over the rows S where the max is
    positive (always SPD), with an Armijo line search; a full step that keeps S is the exact
    minimiser of that piece. Then λ ← ρ·max(0, g + λ/ρ − A c). Stop when λ changes by at most
    ρ·``comp_tol`` and A c ≥ g − ``tol``. When the violation stagnates (nearly dependent
    constraints need large multipliers) ρ grows tenfold. Factorisations are cached per active set
    and ρ: in the final outer iterations S no longer changes and each costs one back-substitution.
    Fails when the problem is infeasible (a compressed closed ring: λ grows without bound) or an
    iteration cap is reached.
    """
    if max_factorisations is None:
        max_factorisations = _BUDGET
    n2 = 2 * rows.ng
    c = np.zeros(n2)
    lam = np.zeros(rows.nc) if lam0 is None else np.maximum(lam0, 0.0)
    if not (g > 0.0).any() and not lam.any():
        return c, lam, 0
    cache: dict[tuple[bytes, float], object] = {}
    ac = np.zeros(rows.nc)
    viol_prev = np.inf
    # the first Newton matrix: the rows violated at c = 0 and, warm, those that carried force
    # (or those the caller expects, ``active0``)
    guess = (g > 0.0) | (lam > 0.0) if lam0 is not None else None
    if active0 is not None:
        guess = (g > 0.0) | active0 if guess is None else guess | active0
    for _ in range(max_outer):
        base = g + lam / rho
        for _ in range(max_newton):
            r = base - ac
            if guess is not None:
                # a step to the minimiser of the quadratic piece of the guessed rows (taken in
                # full, as in a primal-dual active set step), then plain semismooth Newton
                act, guess = guess, None
                rp = np.where(act, r, 0.0)
                first = True
            else:
                act = r > 0.0
                rp = np.where(act, r, 0.0)
                first = False
            grad = c - rho * rows.at(rp)
            key = (np.packbits(act).tobytes(), rho)
            solve = cache.get(key)
            if solve is None:
                if len(cache) >= max_factorisations:
                    return None, lam, len(cache)
                try:
                    solve = rows.newton_solver(act, rho)
                except (np.linalg.LinAlgError, RuntimeError):
                    return None, lam, len(cache)
                cache[key] = solve
            try:  # (the dual solver refactorises inside its solve)
                delta = -solve(grad)
            except RuntimeError:
                return None, lam, len(cache)
            ad = rows.a(delta)
            r1 = r - ad
            if np.array_equal(r1 > 0.0, act) or float(np.abs(delta).max()) <= 1e-3 * tol:
                c += delta  # the exact minimiser of this quadratic piece (or converged)
                ac += ad
                break
            if first:
                c += delta
                ac += ad
                continue
            # Armijo backtracking on φ (convex, C¹): φ(t) = ½|c + tδ|² + ρ/2|max(0, r − t·ad)|²
            phi0 = 0.5 * (c @ c) + 0.5 * rho * (rp @ rp)
            slope = float(grad @ delta)
            if not slope < 0.0:
                break  # at the minimiser to rounding
            t = 1.0
            for _ in range(40):
                ct = c + t * delta
                rt = np.maximum(r - t * ad, 0.0)
                if 0.5 * (ct @ ct) + 0.5 * rho * (rt @ rt) <= phi0 + 1e-4 * t * slope:
                    break
                t *= 0.5
            c += t * delta
            ac += t * ad
            if t * float(np.abs(delta).max()) <= 1e-3 * tol:
                break  # zig-zag across a kink at the rounding level: the outer update goes on
        ac = rows.a(c)  # fresh product: no drift of the incremental updates
        lam_new = rho * np.maximum(base - ac, 0.0)
        change = float(np.abs(lam_new - lam).max())
        lam = lam_new
        if not np.isfinite(change):
            return None, lam, len(cache)
        viol = float((g - ac).max())
        if change <= rho * comp_tol and viol <= tol:
            return c, lam, len(cache)
        if viol > 0.25 * viol_prev and rho < rho_max:
            rho = min(rho_growth * rho, rho_max)  # continuation: a stiffer penalty
        viol_prev = viol
    return None, lam, len(cache)


def _max_step(x: np.ndarray, dx: np.ndarray) -> float:
    """Largest α ≤ 1 with x + α·dx ≥ 0 (x > 0)."""
    return _pk.largest_step(x, dx)


def _solve_qp_ipm(
    rows: _Rows,
    g: np.ndarray,
    *,
    tol: float,
    max_iter: int = 60,
    lam0: np.ndarray | None = None,
) -> tuple[np.ndarray | None, np.ndarray, int]:
    """min ½|c|² subject to A c ≥ g by a primal–dual interior point method on the dual.

    With c = Aᵀλ the KKT system is AAᵀλ − s = g, λ ≥ 0, s ≥ 0, λ∘s = 0. Mehrotra's
    predictor–corrector steps, with Gondzio's centrality correctors
    (:func:`_centrality_correctors`), solve (AAᵀ + diag(s/λ)) Δλ = rhs — SPD whatever the
    redundancy of the contacts, with a fixed sparsity pattern (one symbolic set-up, the
    diagonal refreshed per iteration). Robust where the active-set Newton zig-zags
    (near-degenerate jammed piles) at the price of one factorisation per iteration (typically
    15–30). Stops when the residual of AAᵀλ − s = g and the complementarity λ·s/nc are below
    ``tol``; returns ``(c, λ_S, iterations)`` with λ_S the multipliers of the rows with λ > s
    (zero elsewhere), c None when the iteration cap is reached (an infeasible problem: λ grows
    without bound).

    Start: λ = s = 1 (scaled by max|g|), or, with multipliers ``lam0`` of a similar problem
    (the previous step's, by row), λ = lam0 + δ and s = max(AAᵀλ − g, 0) + δ, δ =
    ``_IPM_WARM_SHIFT`` (scaled units): the piles change little from step to step, and this
    start skips most of the iterations that reduce the residual (19.2 → 13.6 per QP on the
    paper's φ = 0.71 slide trace; docs/dynamics.md §3c). A warm start that fails to converge
    is retried cold, so the warm start never loses a solution the cold start finds.
    """
    if lam0 is not None and lam0.any():
        c, lam, its = _interior_point(rows, g, tol, max_iter, lam0)
        if c is not None:
            return c, lam, its
    return _interior_point(rows, g, tol, max_iter, None)


def _interior_point(
    rows: _Rows, g: np.ndarray, tol: float, max_iter: int, lam0: np.ndarray | None
) -> tuple[np.ndarray | None, np.ndarray, int]:
    """The iterations of :func:`_solve_qp_ipm` from its cold or warm start."""
    nc = rows.nc
    scale = float(np.abs(g).max())
    if scale == 0.0:
        return np.zeros(2 * rows.ng), np.zeros(nc), 0
    b = g / scale
    t = tol / scale
    m_csc = rows.gram()
    dense = nc <= _DENSE_MAX_IPM
    if dense:
        m_dense = m_csc.toarray()
        diag0 = np.diag(m_dense).copy()
    else:
        diag_pos = rows.gram_layout()[2]  # every diagonal entry exists (≥ 1)
        diag0 = m_csc.data[diag_pos].copy()
        m_data = m_csc.data.copy()
        chol = rows.cholesky()  # one symbolic factorisation, numeric ones per iteration

    def mv(x: np.ndarray) -> np.ndarray:
        return rows.a(rows.at(x))

    if lam0 is None:
        lam = np.ones(nc)
        s = np.ones(nc)
    else:
        lam = lam0 / scale + _IPM_WARM_SHIFT
        s = np.maximum(mv(lam) - b, 0.0) + _IPM_WARM_SHIFT
    for it in range(1, max_iter + 1):
        rp = mv(lam) - s - b
        mu = float(lam @ s) / nc
        if np.abs(rp).max() <= t and mu <= 0.01 * t:
            return rows.at(lam) * scale, np.where(lam > s, lam, 0.0) * scale, it
        if not (np.isfinite(mu) and mu < 1e12):
            return None, lam, it
        dg = s / lam
        try:
            if dense:
                mat = m_dense.copy()
                mat.flat[:: nc + 1] = diag0 + dg
                cf = sla.cho_factor(mat, lower=True, check_finite=False)

                def solve(r: np.ndarray, cf=cf) -> np.ndarray:
                    return sla.cho_solve(cf, r, check_finite=False)

            else:
                m_data[diag_pos] = diag0 + dg
                chol.factor(m_data)
                solve = chol.solve
        except (np.linalg.LinAlgError, RuntimeError):
            return None, lam, it

        # M Δλ − Δs = −rp, s Δλ + λ Δs = −rc, for the affine and the corrected rc
        # (a factorisation that succeeded has nothing left to fail in its solves)
        rc = lam * s
        dl_a = solve(-rp - rc / lam)
        ds_a = (-rc - s * dl_a) / lam
        a_p = min(_max_step(lam, dl_a), _max_step(s, ds_a))
        mu_aff = float((lam + a_p * dl_a) @ (s + a_p * ds_a)) / nc
        sigma = (mu_aff / mu) ** 3 if mu > 0.0 else 0.0
        rc = lam * s + dl_a * ds_a - sigma * mu
        dl = solve(-rp - rc / lam)
        ds = (-rc - s * dl) / lam
        dl, ds, alpha = _centrality_correctors(lam, s, dl, ds, sigma * mu, solve)
        step = 0.99 * alpha
        lam = lam + step * dl
        s = s + step * ds
    return None, lam, max_iter


#: Gondzio's multiple centrality correctors per interior point iteration (at most)
_CORRECTORS = 2


def _centrality_correctors(
    lam: np.ndarray, s: np.ndarray, dl: np.ndarray, ds: np.ndarray, mu_target: float, solve
) -> tuple[np.ndarray, np.ndarray, float]:
    """Gondzio's multiple centrality correctors (Comput. Optim. Appl. 6, 137, 1996) on the
    predictor–corrector direction (dl, ds): each asks for the products λ_i s_i at a longer
    trial step α̃ = min(1, 1.5α + 0.1) to lie in [0.1, 10]·σμ (``mu_target``), the outliers
    pulled in, with the factorisation already made (one solve), and is kept only if it
    lengthens the step to the boundary by ≥ 1 %; at most :data:`_CORRECTORS`. In the
    degenerate piles of the slide rule (contacts with no force and no gap) a few products
    lag behind the others and cap the step: these iterations shrink μ by only ≈ 0.3–0.4 each
    without correctors. Returns the direction and its largest step α ≤ 1."""
    alpha = min(_max_step(lam, dl), _max_step(s, ds))
    for _ in range(_CORRECTORS):
        if 1.01 * alpha > 1.0:  # no step can be lengthened by 1 % (α ≤ 1): spare the solve
            break
        trial = min(1.0, 1.5 * alpha + 0.1)
        v = (lam + trial * dl) * (s + trial * ds)
        # (μ_target ≥ 0: bounds > 0, or both +0 when σ = 0, where numpy 2.x's clip may give −0
        # for v = −0 and target − v is +0 either way; NaN bounds, from a NaN step, give a NaN
        # correction, which the finiteness check below refuses whatever clip returned)
        target = _pk.clip(v, 0.1 * mu_target, 10.0 * mu_target)
        corr = np.maximum(target - v, -10.0 * mu_target)
        # M Δλ − Δs = 0, s Δλ + λ Δs = corr
        dl_c = solve(corr / lam)
        ds_c = (corr - s * dl_c) / lam
        dl_n, ds_n = dl + dl_c, ds + ds_c
        alpha_n = min(_max_step(lam, dl_n), _max_step(s, ds_n))
        # (the step length ignores NaN entries: a non-finite correction is refused here)
        if not (alpha_n >= 1.01 * alpha and np.isfinite(dl_n).all() and np.isfinite(ds_n).all()):
            break
        dl, ds, alpha = dl_n, ds_n, alpha_n
    return dl, ds, alpha


def _solve(
    rows: _Rows,
    g: np.ndarray,
    tol: float,
    lam0: np.ndarray | None,
    active0: np.ndarray | None = None,
    route: _Route | None = None,
    ipm_lam0: np.ndarray | None = None,
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The QP of a projection round: the active-set Newton solver with a small budget (it is
    fast when the active set settles quickly, and with a warm start); when that budget is spent,
    the interior point method, then a polish by the active-set solver started from the rows the
    interior point method found active (interior points leave degenerate rows — no force, no
    gap — open by √μ). With a ``route`` (:class:`_Route`) that says so, the interior point
    method alone (see there). Returns ``(c, λ)``, λ the interior point multipliers of its
    active rows after an unpolished interior point solve; ``(None, None)`` when all failed.
    ``lam0`` starts the active-set solver, ``ipm_lam0`` the interior point method (either
    may be None: a cold start)."""
    if route is not None and route.ipm_first:
        route.calls += 1
        if route.calls % _RETRY_EVERY:
            c, lam = _solve_ipm_polished(rows, g, tol, route, ipm_lam0)
            if c is not None:
                return c, lam
    c, lam, _ = _solve_qp(rows, g, tol=tol, lam0=lam0, active0=active0)
    if c is not None:
        if route is not None:
            route.ipm_first = False
        return c, lam
    if route is not None and not route.ipm_first:
        route.ipm_first, route.calls = True, 0
    if route is not None:
        route.polish = True
    return _solve_ipm_polished(rows, g, tol, route, ipm_lam0)


def _solve_ipm_polished(
    rows: _Rows,
    g: np.ndarray,
    tol: float,
    route: _Route | None,
    lam0: np.ndarray | None = None,
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The interior point method (started from ``lam0`` if given), then the polish by the
    active-set solver (cheap: its Newton matrices are numeric refactorisations of the
    interior point pattern), unless the ``route`` says the last polish failed."""
    c, lam_ipm, _ = _solve_qp_ipm(rows, g, tol=tol, lam0=lam0)
    if c is None:
        return None, None
    if route is None or route.polish:
        c2, lam2, _ = _solve_qp(rows, g, tol=tol, lam0=lam_ipm, max_factorisations=_POLISH)
        if route is not None:
            route.polish = c2 is not None
        if c2 is not None:
            return c2, lam2
    return c, lam_ipm  # admissible to tol; degenerate rows may stay open by √μ


def _project_linearised(
    p0: np.ndarray,
    st: np.ndarray,
    li: np.ndarray,
    lj: np.ndarray,
    shift: np.ndarray,
    sep0: np.ndarray,
    mob: np.ndarray,
    d: float,
    target: float,
    dist_ok: float,
    ylo: float,
    yhi: float,
    keys: tuple[np.ndarray, np.ndarray, int],
    warm: NeighbourList | None,
    route: _Route | None = None,
    patterns: PatternCache | None = None,
) -> np.ndarray | None:
    """One Newton round of the projection on a working set (grain-local arrays; ``st`` updated).

    Linearises every pair constraint at the current end positions q = p0 + st,
    n_k·(c_i − c_j) ≥ t_k − |q_i − q_j|, with t_k = ``target`` for a violated pair (distance
    < ``dist_ok``) and t_k = min(target, distance) for the others (they may not approach, but
    need not be pushed: a closed ring of exactly touching grains stays feasible), and the wall
    constraints of the mobile grains within band·d of a wall, and solves min ½Σ|c|² (equal
    masses, pinned grains fixed) under them with :func:`_solve`. The half-plane n·s ≥ t lies
    inside the set |s| ≥ t (|s| ≥ n·s for a unit n), so the result is admissible for every pair
    of the working set.
    ``keys`` = (global grain ids, pair keys i·N + j, N) name the rows for the warm starts kept
    in ``warm`` (the run's :class:`NeighbourList`, or None: cold starts). Returns the pair keys of
    the rows that carried a positive multiplier, or None (``st`` unchanged) when the QP solver failed.
    """
    ng = p0.shape[0]
    q = p0 + st
    sep = _separation(q, li, lj, shift)
    dist = np.sqrt((sep * sep).sum(axis=1))
    tiny = dist < 1e-12 * d
    if tiny.any():  # coincident centres (only after a huge step): the start direction
        sep[tiny] = sep0[tiny]
        dist[tiny] = 0.0
        norm = np.sqrt((sep * sep).sum(axis=1))
    else:
        norm = dist
    nrm = sep / norm[:, None]
    wl = np.flatnonzero(mob & (q[:, 1] < ylo + _BAND * d))
    wh = np.flatnonzero(mob & (q[:, 1] > yhi - _BAND * d))
    rows = _Rows.with_walls(ng, li, lj, nrm, mob, wl, wh, patterns)
    gp = target - dist
    ok = dist >= dist_ok
    gp[ok] = np.minimum(gp[ok], 0.0)
    g = np.concatenate((gp / d, (ylo - q[wl, 1]) / d, (q[wh, 1] - yhi) / d))
    grains, gi_gj, n = keys
    row_keys = np.concatenate((gi_gj, n * n + 2 * grains[wl], n * n + 2 * grains[wh] + 1))
    lam0 = ipm0 = None
    if warm is not None:
        lam0, ipm0 = warm._recall("x", row_keys)
    c, lam = _solve(rows, g, 1e-11, lam0, route=route, ipm_lam0=ipm0)
    if c is None:
        return None
    if warm is not None and lam is not None:
        warm._store("x", row_keys, lam)
    st += c.reshape(ng, 2) * d
    assert lam is not None  # _solve gives multipliers with every solution
    return gi_gj[lam[: li.size] > 0.0]


def remove_approach_velocity(
    v: np.ndarray,
    positions: np.ndarray,
    pairs: np.ndarray,
    normals: np.ndarray,
    *,
    diameter: float | None = None,
    lx: float | None = None,
    y_bounds: tuple[float, float] | None = None,
    frame_velocity: np.ndarray | None = None,
    wall_gap: float = 1e-6,
    pinned: np.ndarray | None = None,
    rtol: float = 1e-10,
    max_iterations: int = 1000,
    relaxation: float = 1.5,
    neighbours: NeighbourList | None = None,
    guess: np.ndarray | None = None,
) -> np.ndarray:
    """Remove the approaching normal velocity of every contact (m/s); returns new velocities.

    ``pairs`` (K, 2) and ``normals`` (K, 2, unit, from the second grain of a pair to the first)
    are the contacts after the step, e.g. from :class:`ContactResult`. A contact approaches when
    u = (v_i − v_j)·n < 0. Walls: when ``diameter`` and ``y_bounds = (y_out, y_in)`` are given,
    grains whose centre (``positions``, m, after the step) is within ``wall_gap``·d of
    y_out + d/2 may not move below the wall, those near y_in − d/2 not above it; the walls move
    with ``frame_velocity`` (2,) m/s (the centre-of-mass velocity when the lines travel with it;
    default at rest). ``lx`` is accepted for symmetry with :func:`resolve_contacts` and unused
    (the normals already carry the periodic geometry). A ``pinned`` grain keeps v = 0.

    The new velocities are the projection of ``v`` onto the admissible set {u ≥ 0 for every
    contact, no grain into a wall}: a perfectly inelastic, frictionless impulse along the
    normals, equal masses (the same QP as a round of :func:`resolve_contacts`, solved by
    :func:`_solve`). With no approaching contact the wall-clamped ``v`` is returned (a
    separating configuration comes back unchanged bit for bit). If the QP solver fails, projected
    Jacobi sweeps (``max_iterations``, ``relaxation``) take over, and after them the grains of
    contacts still approaching faster than ``rtol``·max|v| are stopped (v = 0) until none is,
    so on return no contact approaches by more than that tolerance and no grain moves into a
    wall. Tangential (sliding) velocities are untouched except through this fallback.
    ``neighbours``: the run's :class:`NeighbourList`, which carries the impulses from call to
    call as the interior point method's start (and, with ``warm_start``, the active-set
    solver's; see there); without it every call starts cold. ``guess`` (K,) bool: the contacts
    expected to carry an impulse (e.g. :attr:`ContactResult.loaded`); the QP's first Newton
    matrix includes them, which saves refactorisations. It changes the cost, not the answer
    (to the solver tolerance).
    """
    vel = np.array(v, dtype=np.float64)
    if vel.ndim != 2 or vel.shape[1] != 2:
        raise InputError(f"v has shape {vel.shape}: expected (N, 2)")
    n = vel.shape[0]
    pos = np.asarray(positions, dtype=np.float64)
    if pos.shape != vel.shape:
        raise InputError(f"positions has shape {pos.shape}: expected {vel.shape}")
    pr = np.asarray(pairs, dtype=np.intp).reshape(-1, 2)
    nm = np.asarray(normals, dtype=np.float64).reshape(-1, 2)
    if pr.shape != nm.shape:
        raise InputError(f"pairs {pr.shape} and normals {nm.shape} must have the same shape")
    if pr.size and (pr.min() < 0 or pr.max() >= n):
        raise InputError(
            f"pairs hold grain indices in [{pr.min()}, {pr.max()}]: allowed [0, {n - 1}]"
        )
    mobile = np.ones(n, dtype=bool) if pinned is None else ~np.asarray(pinned, dtype=bool)
    vel[~mobile] = 0.0
    low = high = np.zeros(0, dtype=np.intp)
    if diameter is not None and y_bounds is not None:
        d = float(diameter)
        gap = wall_gap * d
        low = np.flatnonzero(pos[:, 1] <= y_bounds[0] + 0.5 * d + gap)
        high = np.flatnonzero(pos[:, 1] >= y_bounds[1] - 0.5 * d - gap)

    # the walls travel with the frame (the centre of mass): "into a wall" is relative to it
    wall_vy = 0.0 if frame_velocity is None else float(np.asarray(frame_velocity)[1])

    def walls(u: np.ndarray) -> None:
        if low.size:
            u[low, 1] = np.maximum(u[low, 1], wall_vy)
        if high.size:
            u[high, 1] = np.minimum(u[high, 1], wall_vy)

    free = vel.copy()  # before the walls: the QP projects this one
    walls(vel)
    if pr.shape[0] == 0:
        return vel
    i, j = pr[:, 0], pr[:, 1]
    keep = mobile[i] | mobile[j]
    i, j, nm = i[keep], j[keep], _rows_of(nm, keep)
    if guess is not None:
        guess = np.asarray(guess, dtype=bool)
        if guess.shape != (pr.shape[0],):
            raise InputError(f"guess has shape {guess.shape}: expected ({pr.shape[0]},)")
        guess = guess[keep]
    speed = float(np.sqrt((vel * vel).sum(axis=1)).max())
    vtol = rtol * speed

    def approaching(u: np.ndarray) -> np.ndarray:
        return ((_rows_of(u, i) - _rows_of(u, j)) * nm).sum(axis=1) < -vtol

    if not approaching(vel).any():
        return vel
    # the QP on the grains of the contacts (the other wall grains are done: a clamp is their
    # projection); dimensionless with the largest speed
    grains, inv = _pk.unique_inverse(np.concatenate((i, j)), n)
    li, lj = inv[: i.size], inv[i.size :]
    mob = mobile[grains]
    on_low = np.zeros(n, dtype=bool)
    on_low[low] = True
    on_high = np.zeros(n, dtype=bool)
    on_high[high] = True
    wl = np.flatnonzero(on_low[grains] & mob)
    wh = np.flatnonzero(on_high[grains] & mob)
    patterns = neighbours.patterns if neighbours is not None else None
    rows = _Rows.with_walls(grains.size, li, lj, nm, mob, wl, wh, patterns)
    v0 = _rows_of(free, grains) / speed
    g = np.concatenate(
        (
            -((_rows_of(v0, li) - _rows_of(v0, lj)) * nm).sum(axis=1),
            wall_vy / speed - v0[wl, 1],
            v0[wh, 1] - wall_vy / speed,
        )
    )
    row_keys = np.concatenate(
        (i.astype(np.int64) * n + j, n * n + 2 * grains[wl], n * n + 2 * grains[wh] + 1)
    )
    warm = neighbours
    lam0 = ipm0 = None
    if warm is not None:
        lam0, ipm0 = warm._recall("v", row_keys)
        if ipm0 is not None:  # stored in m/s (each call's QP is in units of its own largest speed)
            ipm0 = ipm0 / speed
            lam0 = None if lam0 is None else ipm0  # (the same multipliers: one division)
    active0 = None
    if guess is not None:
        active0 = np.concatenate((guess, np.zeros(wl.size + wh.size, dtype=bool)))
    route = neighbours.route("v") if neighbours is not None else None
    c, lam = _solve(rows, g, 1e-12, lam0, active0, route, ipm0)
    if c is not None and lam is not None and warm is not None:
        warm._store("v", row_keys, lam * speed)
    if c is not None:
        vel[grains] = (v0 + c.reshape(-1, 2)) * speed
        walls(vel)
    else:  # projected Jacobi with averaging, then the walls
        w = mobile.astype(np.float64)
        wsum = w[i] + w[j]
        si, sj = w[i] / wsum, w[j] / wsum
        for _ in range(max_iterations):
            u = ((vel[i] - vel[j]) * nm).sum(axis=1)
            app = u < -vtol
            if not app.any():
                break
            ia, ja = i[app], j[app]
            imp = u[app][:, None] * nm[app]  # remove all of the approach
            cnt = np.bincount(ia, minlength=n) + np.bincount(ja, minlength=n)
            sc = relaxation / np.maximum(cnt, 1)
            sc[cnt == 1] = 1.0
            ci = imp * si[app][:, None]
            cj = imp * sj[app][:, None]
            vel[:, 0] += sc * (np.bincount(ja, cj[:, 0], n) - np.bincount(ia, ci[:, 0], n))
            vel[:, 1] += sc * (np.bincount(ja, cj[:, 1], n) - np.bincount(ia, ci[:, 1], n))
            walls(vel)
    while True:  # fallback: stop the grains of contacts that still approach
        app = approaching(vel)
        if not app.any():
            return vel
        vel[i[app]] = 0.0
        vel[j[app]] = 0.0
