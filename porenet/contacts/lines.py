"""The inlet and outlet lines: their motion with the grains and their push-back (DESIGN §3.8).

The lines stay ly apart and travel with the mean of the displacements the contact rule let the
grains make. Positions are kept in the lines' frame (outlet at ``y_bounds[0]``, inlet at
``y_bounds[1]``), so when the lines move by L (lab frame) every grain moves by −L in that
frame, and the grains within |L| of the line that leads the motion are overtaken by it. With
the flow along −y the lines normally move down (L_y < 0) and the inlet line overtakes grains.

``along_flow`` (default): an overtaken grain is pushed along y only (no sliding), just far
enough to touch the line (its centre at y_in − d/2), and pushes the grains beneath it in turn,
each just far enough to touch the grain that pushes it. Grains are taken from the line inwards
(:func:`push_from_line`, a compiled kernel; :func:`push_from_line_reference` is the
plain-numpy statement). A pair that was already closer than d by round-off keeps its
vertical offset instead: for a pair nearly side by side, restoring the full d along y would
turn an overlap of 1e-15 d into a push of 1e-8 d. No push exceeds |L|, and every grain moved away from the *other* line
by |L|, so a push chain never pushes a grain through it: a chain of touching grains from line
to line is carried rigidly by the lines.

The pushes are the lines' doing and are not fed back into L. (Counting them in the mean makes
L solve L = ⟨a⟩ + ⟨push(L)⟩, whose slope is the fraction of pushed grains: in a jammed layer
nearly every grain hangs in a chain from the inlet, and the measured fixed point moved the
lines 40 times farther than the mean grain displacement, faster than any grain's own drag.)
The centre of mass therefore moves relative to the lines by the mean push, towards the outlet.

``project``: the frictionless projection of the ``slide`` rule resolves the overtaken grains
(they slide), then a rigid re-centring keeps the centre of mass between the lines; a
comparison case.

Lengths in metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from porenet.contacts.stop import cell_grid, sort_order
from porenet.dynamics import mean_displacement
from porenet.errors import InputError

__all__ = ["LineMove", "move_lines", "push_from_line", "push_from_line_reference"]


@njit(cache=True)
def _push_kernel(x, y, order, d, lx, yhi, cell):
    """Push grains down from the line at centre height ``yhi``; ``order``: decreasing y."""
    n = x.shape[0]
    ynew = y.copy()
    if n == 0:
        return ynew, 0
    ncx, ncy, _, cxs, cys, start, members = cell_grid(x, y, lx, cell)
    pushed = np.zeros(n, dtype=np.bool_)
    # pushed grains per cell: most cells hold none (a grain is tested against pushed ones only)
    cell_pushed = np.zeros(ncx * ncy, dtype=np.int64)
    n_pushed = 0
    lowest = math.inf  # lowest pushed centre so far
    d2 = d * d
    ncol = 3 if ncx >= 3 else ncx  # with fewer than 3 columns every column is a neighbour
    for q in range(n):
        i = order[q]
        if y[i] <= yhi and (n_pushed == 0 or y[i] < lowest - d):
            break  # this grain and every lower one are out of reach of every pushed grain
        yi = min(y[i], yhi)
        if n_pushed:
            for dyc in range(-1, 2):
                cy = cys[i] + dyc
                if cy < 0 or cy >= ncy:
                    continue
                for k in range(ncol):
                    if ncx >= 3:  # the neighbour column, wrapped (no integer division)
                        cx = cxs[i] + k - 1
                        if cx < 0:
                            cx += ncx
                        elif cx >= ncx:
                            cx -= ncx
                    else:
                        cx = k
                    c = cy * ncx + cx
                    if cell_pushed[c] == 0:
                        continue
                    for r in range(start[c], start[c + 1]):
                        j = members[r]
                        if pushed[j]:
                            rx = x[i] - x[j]
                            rx -= lx * np.rint(rx / lx)
                            if rx * rx < d2:
                                # keep j's vertical lead: d's worth, or what it had if the
                                # pair was already a round-off closer (a push never amplifies)
                                lead = min(math.sqrt(d2 - rx * rx), y[j] - y[i])
                                lim = ynew[j] - lead
                                if lim < yi:
                                    yi = lim
        if yi < y[i]:
            ynew[i] = yi
            pushed[i] = True
            cell_pushed[cys[i] * ncx + cxs[i]] += 1
            n_pushed += 1
            if yi < lowest:
                lowest = yi
    return ynew, n_pushed


@njit(cache=True)
def _line_frame(p, a, mean, sign, ysum):
    """x and the (mirrored) y of the moved grains in the lines' new frame, and a − mean."""
    n = p.shape[0]
    x = np.empty(n)
    y = np.empty(n)
    frame = np.empty((n, 2))
    for i in range(n):
        x[i] = p[i, 0] + a[i, 0]
        yi = p[i, 1] + a[i, 1]
        y[i] = (yi if sign > 0.0 else ysum - yi) - sign * mean[1]
        frame[i, 0] = a[i, 0] - mean[0]
        frame[i, 1] = a[i, 1] - mean[1]
    return x, y, frame


def _mirror(y: np.ndarray, y_bounds: tuple[float, float], sign: float) -> np.ndarray:
    return y if sign > 0 else (y_bounds[0] + y_bounds[1]) - y


def _pushing_frame(positions, diameter, y_bounds, line):
    """Positions, d, the mirror sign, y mirrored so that the pushing line is the top one, and
    the highest centre it allows."""
    if line not in ("inlet", "outlet"):
        raise InputError(f"line = {line!r} is not allowed: choose 'inlet' or 'outlet'")
    p = np.asarray(positions, dtype=np.float64)
    sign = 1.0 if line == "inlet" else -1.0
    return p, float(diameter), sign, _mirror(p[:, 1], y_bounds, sign), y_bounds[1] - 0.5 * diameter


def push_from_line(
    positions: np.ndarray,
    diameter: float,
    lx: float,
    y_bounds: tuple[float, float],
    line: str = "inlet",
) -> tuple[np.ndarray, int]:
    """New y (N,) after the ``inlet`` (top) or ``outlet`` (bottom) line pushed the grains beyond
    it back along y, chains included (see the module docstring), and the number pushed.

    ``positions`` (N, 2) m in the lines' frame, which must be free of overlaps; grains beyond
    the line (centre closer than d/2 or past it) are the ones overtaken. Compiled (numba).
    """
    p, d, sign, y, yhi = _pushing_frame(positions, diameter, y_bounds, line)
    reach = max(float(y.max()) - yhi, 0.0) if y.size else 0.0
    cell = d + 2.0 * reach * (1.0 + 1e-9) + 1e-12 * d
    if cell >= 0.5 * lx:
        raise InputError(f"push reach {reach:g} m is too large for the box (lx = {lx:g} m)")
    order = np.lexsort((p[:, 0], -y)).astype(np.int64)
    ynew, n = _push_kernel(
        np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(y), order, d, float(lx), yhi, cell
    )
    return _mirror(ynew, y_bounds, sign), int(n)


def push_from_line_reference(
    positions: np.ndarray,
    diameter: float,
    lx: float,
    y_bounds: tuple[float, float],
    line: str = "inlet",
) -> tuple[np.ndarray, int]:
    """Plain-numpy statement of :func:`push_from_line` (all pairs, one grain at a time)."""
    p, d, sign, y, yhi = _pushing_frame(positions, diameter, y_bounds, line)
    ynew = y.copy()
    pushed = np.zeros(y.size, dtype=bool)
    for i in np.lexsort((p[:, 0], -y)):
        rx = p[i, 0] - p[:, 0]
        rx -= lx * np.rint(rx / lx)
        near = pushed & (rx * rx < d * d)
        lead = np.minimum(np.sqrt(d * d - rx[near] ** 2), y[near] - y[i])
        lim = ynew[near] - lead
        yi = min(y[i], yhi, float(lim.min()) if lim.size else math.inf)
        if yi < y[i]:
            ynew[i], pushed[i] = yi, True
    return _mirror(ynew, y_bounds, sign), int(pushed.sum())


@dataclass(frozen=True)
class LineMove:
    """Outcome of :func:`move_lines` (m): ``frame_dx`` (N, 2) the grains' displacements in the
    lines' frame (new positions = start + frame_dx, x unwrapped), ``line_dx`` (2,) the lab
    displacement of the lines (the mean actual displacement), ``pushed`` the number of grains a
    line pushed."""

    frame_dx: np.ndarray
    line_dx: np.ndarray
    pushed: int


def move_lines(
    positions: np.ndarray,
    actual_dx: np.ndarray,
    diameter: float,
    lx: float,
    y_bounds: tuple[float, float],
    order: np.ndarray | None = None,
) -> LineMove:
    """Move the lines with the mean actual displacement, pushing along the flow (``along_flow``).

    ``positions`` (N, 2) m: the grains at the start of the step in the lines' frame;
    ``actual_dx`` (N, 2) m: their admissible lab displacements from the contact rule (the
    moved configuration must be free of overlaps and inside the lines). The lines move by
    L = ⟨actual_dx⟩; the line that leads the motion then pushes the grains it overtook
    (:func:`push_from_line`). ``order`` (optional, int64): the previous push order, sorted in
    place as a cheap start.
    """
    p = np.asarray(positions, dtype=np.float64)
    a = np.asarray(actual_dx, dtype=np.float64)
    d = float(diameter)
    mean = mean_displacement(a)
    # work in the frame where the pushing line is the top one (mirror y for the outlet)
    sign = 1.0 if mean[1] <= 0.0 else -1.0
    yhi = y_bounds[1] - 0.5 * d
    x, y, frame = _line_frame(p, a, mean, sign, y_bounds[0] + y_bounds[1])
    if y.size == 0 or y.max() <= yhi:  # the line overtook no grain (the common case)
        return LineMove(frame_dx=frame, line_dx=mean.copy(), pushed=0)
    # push order: from the pushing line inwards, ties by x; ``order`` is the previous step's,
    # sorted in place (the result does not depend on it)
    if order is None or order.shape[0] != x.shape[0]:
        order = np.lexsort((x, -y)).astype(np.int64)
    else:
        order = sort_order(order, -y, x)
    reach = max(float(y.max()) - yhi, 0.0)
    cell = d + 2.0 * reach * (1.0 + 1e-9) + 1e-12 * d
    ynew, n_pushed = _push_kernel(x, y, order, d, float(lx), yhi, cell)
    frame[:, 1] += sign * (ynew - y)
    return LineMove(frame_dx=frame, line_dx=mean.copy(), pushed=int(n_pushed))
