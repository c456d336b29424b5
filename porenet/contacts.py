"""Frictionless hard-disk contacts: no overlap after a step, free sliding (DESIGN §3.7).

All lengths are metres, velocities m/s. Grains are disks of one diameter d, centres ``positions``
(N, 2) with x periodic (period ``lx``, positions in [0, lx)) and y between two frictionless walls
(the outlet line at ``y_bounds[0]`` at the bottom, the inlet line at ``y_bounds[1]`` at the top):
a centre must stay within [y_out + d/2, y_in − d/2].

:func:`resolve_contacts` turns proposed displacements (from the drag integrator) into admissible
ones. It is a projection: the corrected end positions are (to the iteration tolerance) the
admissible configuration nearest to the proposed one, with corrections along the contact normals
only, split equally between the two grains of a pair (equal masses) and given to the grain alone
at a wall. A grain driven obliquely into another therefore keeps its tangential motion and loses
its normal one (frictionless sliding). Each round runs a few Jacobi sweeps over the violated pair
constraints (corrections averaged over each grain's active constraints), followed by the wall
constraints, and then, if pairs are still violated, one Newton step: the linearised problem
solved on its dual by a sparse primal–dual active-set method, or, when that cycles (redundant
contacts in jammed clusters make the multipliers non-unique), by MPRGP, a projected conjugate
gradient method for bound-constrained QPs; if neither converges the step is dropped and plain
Jacobi sweeps continue. Rounds repeat until every pair distance is
≥ d(1 − tol/2). Pair candidates come from a Verlet list (:class:`NeighbourList`, a periodic
:class:`scipy.spatial.cKDTree`) that contains every pair closer than d + 2·m, m ≥ the largest
final displacement (rebuilt if corrections push a grain further), so no pair that can touch is
missed. ``docs/dynamics.md`` has the details and the measured costs.

Guarantee. If the start configuration is admissible (every pair distance ≥ d(1 − tol), every
centre within the walls) the result is admissible: after ``max_iterations`` sweeps, every grain
of a pair that still overlaps has its displacement halved (after four halvings set to zero) and
the check is repeated; a pair of grains both at their start positions is admissible, so this
ends.
:attr:`ContactResult.n_scaled_back` counts such grains (zero in normal operation).

:func:`remove_approach_velocity` makes the velocities consistent with the contacts: the
approaching normal relative velocity of every contact is removed (perfectly inelastic,
frictionless, equal masses), and the component into a wall is removed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from porenet.errors import InputError, require_range

__all__ = [
    "ContactResult",
    "NeighbourList",
    "candidate_pairs",
    "overlaps",
    "remove_approach_velocity",
    "resolve_contacts",
]


@dataclass(frozen=True)
class ContactResult:
    """Outcome of :func:`resolve_contacts` (lengths in metres).

    ``dx`` (N, 2): corrected displacements. ``pairs`` (K, 2): grains i < j in contact after the
    step (distance ≤ d(1 + contact_gap)); ``normals`` (K, 2): unit vectors from j to i
    (minimum image in x) at the end positions. ``wall_low``/``wall_high``: indices of grains
    touching the outlet (bottom) / inlet (top) wall after the step. ``n_iterations``: projection
    sweeps; ``n_rebuilds``: candidate-list rebuilds; ``n_scaled_back``: grains whose
    displacement the fallback reduced; ``max_overlap``: largest remaining overlap / d (≥ 0);
    ``converged``: the projection met its tolerance without the fallback.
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


def _wrapped(positions: np.ndarray, lx: float) -> np.ndarray:
    x = np.mod(positions[:, 0], lx)
    x[x >= lx] = 0.0  # np.mod can round up to lx for tiny negative x
    return x


def candidate_pairs(
    positions: np.ndarray, radius: float, lx: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs (i, j), i < j, with centre distance < ``radius`` (m), periodic in x with period lx.

    Returns ``(i, j, shift)``, sorted by (i, j), where ``shift`` (m) is the multiple of lx to
    subtract from x_i − x_j to get the minimum-image separation. Requires radius < lx/2 (one
    image per pair).
    """
    pos = np.asarray(positions, dtype=np.float64)
    n = pos.shape[0]
    if radius >= 0.5 * lx:
        raise InputError(
            f"contact search radius {radius:g} m must be < lx/2 = {0.5 * lx:g} m: "
            "the periodic box is too narrow for the displacement of this step"
        )
    if n < 2:
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty, np.zeros(0)
    x = _wrapped(pos, lx)
    y = pos[:, 1]
    ymin = float(y.min())
    span = float(y.max()) - ymin
    # y is not periodic: a box taller than the data plus the radius never links across
    ly = 2.0 * (span + radius) + 1.0 * max(radius, 1e-300)
    data = np.column_stack((x, y - ymin))
    tree = cKDTree(data, boxsize=(lx, ly), balanced_tree=False, compact_nodes=False)
    pairs = tree.query_pairs(radius, output_type="ndarray").astype(np.intp, copy=False)
    # canonical order (by i, then j): results never depend on the tree's traversal order, so a
    # reused NeighbourList and a fresh search give bit-identical corrections (resume identity)
    pairs = pairs[np.argsort(pairs[:, 0] * n + pairs[:, 1], kind="stable")]
    i = pairs[:, 0]
    j = pairs[:, 1]
    shift = lx * np.round((pos[i, 0] - pos[j, 0]) / lx)
    return i, j, shift


class NeighbourList:
    """Verlet list of candidate pairs, reused over steps while it stays valid (lengths in m).

    Built with radius d + ``skin``·d around reference positions; it still contains every pair
    closer than d + 2·reach as long as 2·(reach + drift) ≤ skin·d, where drift is the largest
    (minimum-image) move of any grain since the build. :meth:`candidates` checks this and
    rebuilds (with :func:`candidate_pairs`) only when needed, so the common step costs O(N)
    with no tree search. Pass one instance to every :func:`resolve_contacts` call of a run; the
    caller's positions may be x-wrapped between calls.
    """

    def __init__(self, diameter: float, lx: float, skin: float = 0.3) -> None:
        self.diameter = require_range("diameter", float(diameter), 0.0, None, low_open=True)
        self.lx = require_range("lx", float(lx), 0.0, None, low_open=True)
        self.skin = require_range("skin", float(skin), 0.0, None, low_open=True)
        self.n_builds = 0
        self._ref: np.ndarray | None = None
        self._radius = 0.0
        self._i = self._j = np.zeros(0, dtype=np.intp)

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


def _separation(q: np.ndarray, i: np.ndarray, j: np.ndarray, shift: np.ndarray) -> np.ndarray:
    sep = q[i] - q[j]
    sep[:, 0] -= shift
    return sep


def overlaps(positions: np.ndarray, diameter: float, lx: float) -> float:
    """Largest overlap (m) between any two disks, ``max(0, d − distance)``, periodic in x.

    ``positions`` need not be wrapped into [0, lx). Meant for tests and checks.
    """
    pos = np.asarray(positions, dtype=np.float64)
    if pos.shape[0] < 2:
        return 0.0
    i, j, shift = candidate_pairs(pos, diameter, lx)
    if i.size == 0:
        return 0.0
    sep = pos[i] - pos[j]
    sep[:, 0] -= shift
    dist = np.sqrt((sep * sep).sum(axis=1))
    return float(max(0.0, diameter - dist.min()))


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
    jacobi_sweeps: int = 4,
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
    ``max_iterations`` caps the projection sweeps before the fallback; the fallback also starts
    when the largest overlap has not halved over ``stall_window`` sweeps (a jammed cluster).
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
    near = d * 1.1  # pairs closer than this form the working set of the inner sweeps

    def magnitude(a: np.ndarray) -> float:
        return float(np.sqrt((a * a).sum(axis=1)).max()) if a.shape[0] else 0.0

    def pairs_for(reach: float):
        i, j, shift = neighbours.candidates(pos, reach)
        wsum = weight[i] + weight[j]
        keep = wsum > 0  # both pinned: nothing can change the pair
        i, j, shift, wsum = i[keep], j[keep], shift[keep], wsum[keep]
        sep0 = _separation(pos, i, j, shift)
        return i, j, shift, sep0, weight[i] / wsum, weight[j] / wsum

    builds0 = neighbours.n_builds
    proposal = step.copy()
    reach = max(magnitude(step), 1e-3 * d)
    reach_cap = max(reach, (0.49 * lx - d) / 2.0)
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
    try_newton = jacobi_sweeps >= 0
    converged = False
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
        # inner sweeps on the pairs near contact, with grain-local arrays
        w = dist2 < near * near
        wi, wj, wshift, wsep0 = i[w], j[w], shift[w], sep0[w]
        wsi, wsj = share_i[w], share_j[w]
        grains, inv = np.unique(np.concatenate((wi, wj)), return_inverse=True)
        li, lj = inv[: wi.size], inv[wi.size :]
        ng = grains.size
        p0 = pos[grains]
        st = step[grains]
        mob = mobile[grains]
        inner = jacobi_sweeps + 1 if try_newton else 200
        for sweep in range(inner):
            lq = p0 + st
            s_ = _separation(lq, li, lj, wshift)
            dd = (s_ * s_).sum(axis=1)
            if not (dd < dist_ok * dist_ok).any() or iterations >= max_iterations:
                break
            # stall detection: the largest overlap must halve every `stall_window` sweeps
            history.append(d - np.sqrt(dd.min()))
            if len(history) > 2 * stall_window and history[-1] > 0.5 * history[-1 - stall_window]:
                stalled = True
                break
            iterations += 1
            if try_newton and sweep == jacobi_sweeps:
                # Jacobi is slow on chains and piles: try a Newton (active-set) step instead
                newton_steps += 1
                if _active_set_projection(p0, st, li, lj, wshift, mob, d, target, ylo, yhi) > 0:
                    _clamp_walls(p0[:, 1], st, ylo, yhi, mob)
                    break
                try_newton = False  # it cycled: plain sweeps from here on
                continue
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
    normals = sep[touch] / dist[touch][:, None]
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
    )


def _active_set_projection(
    p0: np.ndarray,
    st: np.ndarray,
    li: np.ndarray,
    lj: np.ndarray,
    shift: np.ndarray,
    mob: np.ndarray,
    d: float,
    target: float,
    ylo: float,
    yhi: float,
    max_active_set: int = 20,
    reg: float = 1e-8,
    max_dual_size: int = 4000,
    max_direct_size: int = 20000,
) -> int:
    """One Newton step of the projection on a working set (grain-local arrays; ``st`` updated).

    Linearises every pair constraint at the current end positions q = p0 + st,
    n_k·(c_i − c_j) ≥ target − |q_i − q_j|, and the wall constraints of grains near a wall, and
    solves min ½Σ|c|² (equal masses, pinned grains fixed) under them by a primal–dual active
    set method on the dual: (A_S A_Sᵀ) λ_S = g_S, λ ≥ 0, A c ≥ g with c = Aᵀλ, and by
    :func:`_mprgp` on min ½|Aᵀλ|² − gᵀλ, λ ≥ 0 when the active set cycles. The outward
    normal constraint is a half-plane inside the admissible set |q_i − q_j| ≥ d, so a solution
    of the linearised problem is admissible for those pairs. Returns the iterations used, negated
    (and ``st`` left unchanged) when neither method converged.
    """
    ng = p0.shape[0]
    q = p0 + st
    sep = _separation(q, li, lj, shift)
    dist = np.sqrt((sep * sep).sum(axis=1))
    nrm = sep / np.maximum(dist, 1e-300)[:, None]
    g_pair = target - dist
    wl = np.flatnonzero((q[:, 1] < ylo + 0.1 * d) & mob)
    wh = np.flatnonzero((q[:, 1] > yhi - 0.1 * d) & mob)
    kp = li.size
    m = mob.astype(np.float64)
    # constraint matrix A (rows: pairs, low walls, high walls; columns: 2·grain + axis)
    rows = np.concatenate(
        (np.repeat(np.arange(kp), 4), kp + np.arange(wl.size), kp + wl.size + np.arange(wh.size))
    )
    cols = np.concatenate(
        (
            np.column_stack((2 * li, 2 * li + 1, 2 * lj, 2 * lj + 1)).ravel(),
            2 * wl + 1,
            2 * wh + 1,
        )
    )
    vals = np.concatenate(
        (
            np.column_stack(
                (nrm[:, 0] * m[li], nrm[:, 1] * m[li], -nrm[:, 0] * m[lj], -nrm[:, 1] * m[lj])
            ).ravel(),
            np.ones(wl.size),
            -np.ones(wh.size),
        )
    )
    nc = kp + wl.size + wh.size
    if nc > max_direct_size:
        return -1  # a cluster this large is left to the sweeps (and the fallback)
    a = sp.csr_matrix((vals, (rows, cols)), shape=(nc, 2 * ng))
    g = np.concatenate((g_pair, ylo - q[wl, 1], q[wh, 1] - yhi))
    gs = g / d  # dimensionless: λ and slacks in units of d
    active = gs > 0.0
    lam = np.zeros(nc)
    converged = False
    it = 0
    for it in range(1, max_active_set + 1):  # noqa: B007
        idx = np.flatnonzero(active)
        lam[:] = 0.0
        if idx.size:
            a_s = a[idx]
            mat = (a_s @ a_s.T).tocsc() + reg * sp.identity(idx.size, format="csc")
            lam[idx] = spla.spsolve(mat, gs[idx])
        slack = a @ (a.T @ lam) - gs
        # PDAS update: keep constraints with λ > 0, add those the step violates
        new_active = (lam > 1e-14) | (slack < -1e-12)
        if np.array_equal(new_active, active):
            converged = (lam >= 0.0).all()
            break
        active = new_active
    if not converged:
        # cycling: redundant contacts make the multipliers non-unique. The dual problem is
        # still a convex bound-constrained QP; solve it with MPRGP (robust to degeneracy)
        if nc > max_dual_size:
            return -it  # too large for the dual solver: leave it to the sweeps and fallback
        at = a.T.tocsr()
        lam, ok, n_it = _mprgp(lambda x: a @ (at @ x), gs, tol=1e-11, maxiter=20 * nc)
        it += n_it
        if not (ok and np.isfinite(lam).all()):
            return -it
    c = (a.T @ lam) * d
    st += c.reshape(ng, 2)
    return it


def _mprgp(
    matvec, b: np.ndarray, *, tol: float, maxiter: int, gamma: float = 1.0
) -> tuple[np.ndarray, bool, int]:
    """Minimise ½xᵀAx − bᵀx subject to x ≥ 0 (A symmetric positive definite, via ``matvec``).

    Dostál's MPRGP (modified proportioning with reduced gradient projections): conjugate
    gradients on the free set, expansion steps along the projected free gradient when a CG step
    would leave the feasible set, proportioning steps that release bound variables. Stops when
    the projected gradient is below ``tol`` (max norm). Returns ``(x, converged, iterations)``.
    """
    n = b.size
    x = np.zeros(n)
    g = -b.copy()
    # step length for the projections: 1.9/‖A‖, ‖A‖ estimated by a few power iterations
    v = np.ones(n) / np.sqrt(max(n, 1))
    norm_a = 1.0
    for _ in range(20):
        w = matvec(v)
        norm_a = float(np.linalg.norm(w))
        if norm_a == 0.0:
            return x, True, 0
        v = w / norm_a
    abar = 1.9 / (1.1 * norm_a)

    def split(x: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        free = x > 0.0
        phi = np.where(free, g, 0.0)
        beta = np.where(free, 0.0, np.minimum(g, 0.0))
        return phi, beta

    phi, beta = split(x, g)
    p = phi.copy()
    for it in range(1, maxiter + 1):
        if np.abs(phi + beta).max(initial=0.0) <= tol:
            return x, True, it - 1
        phit = np.where(x > 0.0, np.minimum(x / abar, phi), 0.0)
        if beta @ beta <= gamma**2 * (phit @ phi):
            ap = matvec(p)
            pap = float(p @ ap)
            if pap <= 0.0:
                return x, False, it
            a_cg = float(g @ p) / pap
            pos = p > 0.0
            a_f = float((x[pos] / p[pos]).min()) if pos.any() else np.inf
            if a_cg <= a_f:  # conjugate gradient step
                x = x - a_cg * p
                g = g - a_cg * ap
                phi, beta = split(x, g)
                p = phi - (float(phi @ ap) / pap) * p
            else:  # expansion step: to the boundary, then a projected free-gradient step
                x = np.maximum(x - a_f * p, 0.0)
                g = g - a_f * ap
                phi, _ = split(x, g)
                x = np.maximum(x - abar * phi, 0.0)
                g = matvec(x) - b
                phi, beta = split(x, g)
                p = phi.copy()
        else:  # proportioning step: release variables whose bound gradient pulls inwards
            ad = matvec(beta)
            a_p = float(g @ beta) / float(beta @ ad)
            x = x - a_p * beta
            g = g - a_p * ad
            phi, beta = split(x, g)
            p = phi.copy()
    return x, False, maxiter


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
) -> np.ndarray:
    """Remove the approaching normal velocity of every contact (m/s); returns new velocities.

    ``pairs`` (K, 2) and ``normals`` (K, 2, unit, from the second grain of a pair to the first)
    are the contacts after the step, e.g. from :class:`ContactResult`. A contact approaches when
    u = (v_i − v_j)·n < 0; the impulse removing u is split equally (equal masses; a ``pinned``
    grain takes none and keeps v = 0). Walls: when ``diameter`` and ``y_bounds = (y_out, y_in)``
    are given, grains whose centre (``positions``, m, after the step) is within ``wall_gap``·d of
    y_out + d/2 lose any velocity component below the wall's, those near y_in − d/2 any component
    above it; the walls move with ``frame_velocity`` (2,) m/s (the centre-of-mass velocity when
    the lines travel with it; default at rest). ``lx`` is accepted for symmetry with
    :func:`resolve_contacts` and unused (the normals already carry the periodic geometry).

    Several contacts of a grain interact, so the impulses are iterated (projected Jacobi with
    averaging, then the walls) until no contact approaches faster than ``rtol``·max|v|. If that
    is not reached in ``max_iterations`` sweeps, the grains of the contacts still approaching are
    stopped (v = 0) and the check repeated (it ends: stopped grains do not approach each other),
    so on return no contact approaches by more than that tolerance and no grain moves into a
    wall. Tangential (sliding) velocities are untouched except through this fallback.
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

    walls(vel)
    if pr.shape[0] == 0:
        return vel
    i, j = pr[:, 0], pr[:, 1]
    w = mobile.astype(np.float64)
    wsum = w[i] + w[j]
    keep = wsum > 0
    i, j, nm, wsum = i[keep], j[keep], nm[keep], wsum[keep]
    si, sj = w[i] / wsum, w[j] / wsum
    speed = float(np.sqrt((vel * vel).sum(axis=1)).max())
    vtol = rtol * speed
    for _ in range(max_iterations):
        u = ((vel[i] - vel[j]) * nm).sum(axis=1)
        app = u < -vtol
        if not app.any():
            return vel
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
        u = ((vel[i] - vel[j]) * nm).sum(axis=1)
        app = u < -vtol
        if not app.any():
            return vel
        vel[i[app]] = 0.0
        vel[j[app]] = 0.0
