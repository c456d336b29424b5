"""Periodic-in-x Delaunay triangulation of the grain centres, full and incremental.

What is triangulated (see docs/network.md)
------------------------------------------
The grains live in a strip: x periodic with period lx, y between the outlet line y_out
(bottom) and the inlet line y_in (top). The convex hull of an x-periodic point set is a
horizontal band whose only boundary vertices are the topmost/bottommost grains, so its
"Delaunay triangulation" would bridge the top row with edges of length lx. Instead this module
triangulates the strip as the dual of the Voronoi tessellation *clipped to the strip*:

    the Delaunay triangulation of the grains, their x-periodic images and their mirror
    images across the inlet and outlet lines, restricted to the triangles whose three
    vertices are real grains (each periodic triangle kept exactly once).

Interior edges satisfy the usual empty-circumcircle test. The boundary ("hull") edges follow
the grains nearest to each line: (a, b) is a top hull edge iff the circle centred on the inlet
line through a and b contains no grain, i.e. iff the Voronoi edge between a and b reaches the
line. There are no x boundaries. The real triangles form an annulus: V − E + T = 0.

A torn layer (a void that reaches a line, so that the real triangles no longer form one
annulus: a boundary chain visits a grain twice, a grain belongs to no pore, or holes open
inside) is still triangulated: each boundary edge, wherever it lies, opens onto the line
whose mirror image lies across it (the Voronoi region of the void belongs to that line), and
grains in no pore have no throats (:func:`is_torn`). Such triangulations have no boundary
chains, so :func:`repair` re-triangulates them in full until the layer closes again.

Ties (cocircular grains, e.g. a perfect square lattice) are broken deterministically by
triangulating the sheared points (x + TIE_BREAK_SHEAR·y, y); every square of a perfect lattice
then gets the same diagonal (from its bottom-right to its top-left corner). The incremental
path uses the same sheared coordinates, and the mirror images of the sheared points, so both
paths define the same triangulation. The mirror construction makes (a, b, a', b') cocircular
for every hull edge (an isosceles trapezoid; grains resting on a wall at equal y make it a
rectangle): those ties only split band triangles, which have a mirror vertex and are dropped.

The incremental path (:func:`repair`) keeps the triangulation valid by local changes: edge
flips inside, and a grain entering or leaving a boundary chain (the chain is the lower
envelope, along the line, of the grains' squared distances), see docs/network.md.

Conventions
-----------
* ``triangles[t]`` is counter-clockwise; its vertex k sits at
  ``positions[triangles[t, k]] + shifts[t, k] * (lx, 0)``. Canonical form: vertex 0 is the
  smallest grain index of the triangle (rotation keeps counter-clockwise order) and
  ``shifts[t, 0] == 0``.
* ``edges[e] = (i, j)`` with i < j, each undirected periodic edge once; j's image as seen from
  i is ``positions[j] + edge_shift[e] * (lx, 0)``.
* ``edge_triangles[e] = (t0, t1)``; hull edges have ``t1 == -1``.
* Shifts refer to the positions the triangulation was built or repaired with; pass positions
  with any x wrapping you like, but the same ones to the geometry functions afterwards.

Units: metres throughout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np
from numba import njit
from scipy.spatial import Delaunay

from porenet.errors import InputError, SolverError

#: relative shear applied to x (x + ε·y) before all in-circle decisions (tie-break)
TIE_BREAK_SHEAR = 1e-7
#: relative tolerance of the in-circle test of the incremental path (det / |ab|⁴)
INCIRCLE_RTOL = 1e-10
#: value of the second return of :func:`repair` when it fell back to :func:`triangulate`
REPAIR_FALLBACK = -1
#: the incremental path is used only while every edge spans less than this fraction of lx in x:
#: it places each vertex of a test at the minimum image of a grain it shares an edge with,
#: which is the true image while edges span less than lx/2 (margin for the motion of a step)
MAX_EDGE_DX_FRACTION = 0.45

_SPARSE = "the grain layer is too sparse to form a periodic strip of pores between the lines"


@dataclass
class _IncState:
    """Cached index arrays of the vectorised test of :func:`repair` (internal).

    Columns: one quad per edge (by edge index; hull edges point at four fixed synthetic
    vertices that always pass), then three blocks of one quad per hull edge (in ``hull``
    order). Vertex indices: grains [0, N), the synthetic vertices [N, N + 4), the mirror images
    of the hull edges' vertex a [N + 4, N + 4 + H).
    """

    qidx: np.ndarray  # (4, E + 3H) quad vertices
    off: np.ndarray  # (3, E + 3H) x offsets (m) putting vertices 1..3 at their image near vertex 0
    n_edges: int
    n_hull: int
    msrc: np.ndarray  # (H,) grain mirrored for each hull edge (its vertex a)
    m2l: np.ndarray  # (H,) twice the y of that hull edge's line, m
    s4: float  # (mean spacing)^4, m^4, scale of the in-circle determinant
    ref_x: np.ndarray  # (N,) x the shifts refer to, m
    syn_x: np.ndarray  # (4,) synthetic vertices (a passing quad of size ~ the mean spacing), m
    syn_y: np.ndarray


@dataclass(frozen=True)
class PeriodicTriangulation:
    """An x-periodic triangulation of the grains between an inlet and an outlet line (m).

    The first six fields are the public description (see the module docstring); the rest is
    bookkeeping of the incremental path (:func:`repair`); treat every array as read-only.
    """

    lx: float
    triangles: np.ndarray  # (T,3) int64, counter-clockwise
    shifts: np.ndarray  # (T,3) int64, shifts[:,0] == 0
    edges: np.ndarray  # (E,2) int64, i < j
    edge_shift: np.ndarray  # (E,) int64
    edge_triangles: np.ndarray  # (E,2) int64, -1 in column 1 for hull edges
    #: inlet (top) and outlet (bottom) lines, m
    y_in: float = math.inf
    y_out: float = -math.inf
    #: (T,3) edge index opposite vertex k of triangle t
    tri_edges: np.ndarray | None = None
    #: (E,4) grains (a, b, c, d): (a, b, c) is edge_triangles[e,0] counter-clockwise with c
    #: opposite the edge, d the vertex of edge_triangles[e,1] opposite it (-1 on the hull)
    edge_quad: np.ndarray | None = None
    #: indices of the interior and of the hull edges
    interior: np.ndarray | None = None
    hull: np.ndarray | None = None
    #: (H,) whether each hull edge is on the top (inlet) line, and the previous / next grain
    #: along its boundary chain
    hull_top: np.ndarray | None = None
    hull_prev: np.ndarray | None = None
    hull_next: np.ndarray | None = None
    #: cache of the incremental path; deliberately not a dataclass field, so that
    #: ``dataclasses.fields`` (e.g. checkpoints) sees only plain arrays and floats. A
    #: triangulation rebuilt from its fields gets it back lazily in :func:`repair`.
    _inc: ClassVar[_IncState | None] = None

    @property
    def n_grains(self) -> int:
        return int(self.triangles.max()) + 1 if self._inc is None else self._inc.ref_x.shape[0]

    @property
    def hull_edges(self) -> np.ndarray:
        """Indices of the boundary (top and bottom) edges."""
        return np.flatnonzero(self.edge_triangles[:, 1] < 0)


# --------------------------------------------------------------------------------------------
# helpers


def _check_inputs(positions: np.ndarray, lx: float) -> np.ndarray:
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3:
        raise InputError(f"positions must have shape (N, 2) with N >= 3, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise InputError("positions contain non-finite values")
    if not (math.isfinite(lx) and lx > 0):
        raise InputError(f"lx = {lx!r} m is out of range: allowed (0, inf) m")
    return p


def _default_lines(p: np.ndarray, lx: float) -> tuple[float, float]:
    """Lines half a mean spacing beyond the extreme grains (used when none are given)."""
    ymin, ymax = float(p[:, 1].min()), float(p[:, 1].max())
    h = math.sqrt(lx * max(ymax - ymin, 1e-300) / p.shape[0])
    return ymax + 0.5 * h, ymin - 0.5 * h


def _sheared_x(p: np.ndarray) -> np.ndarray:
    return p[:, 0] + TIE_BREAK_SHEAR * p[:, 1]


def _min_image_shifts(x: np.ndarray, lx: float, tris: np.ndarray) -> np.ndarray:
    """Shifts putting vertices 1, 2 of each triangle at their image nearest to vertex 0."""
    xv = x[tris]
    s = np.rint((xv[:, :1] - xv) / lx).astype(np.int64)
    s[:, 0] = 0
    return s


def _edge_shift_from(x: np.ndarray, lx: float, edges: np.ndarray) -> np.ndarray:
    return np.rint((x[edges[:, 0]] - x[edges[:, 1]]) / lx).astype(np.int64)


def _canonical_rotation(
    tris: np.ndarray, shifts: np.ndarray, tri_edges: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Rotate each triangle so that vertex 0 has the smallest (grain, shift); shifts[:,0] = 0."""
    key = tris * 64 + (shifts + 32)
    r = np.argmin(key, axis=1)
    idx = (r[:, None] + np.arange(3)[None, :]) % 3
    rows = np.arange(tris.shape[0])[:, None]
    tris = tris[rows, idx]
    shifts = shifts[rows, idx]
    shifts = shifts - shifts[:, :1]
    if tri_edges is not None:
        tri_edges = tri_edges[rows, idx]
    return tris, shifts, tri_edges


@njit(cache=True)
def _widest_edge(x, edges, te, lx):  # pragma: no cover - compiled
    """max over the edges ``te`` of |x_j − x_i| at minimum image (NaN if one is NaN), as
    numpy's ``np.abs(dx - lx * np.rint(dx / lx)).max()``."""
    span = np.empty(te.shape[0])
    for r in range(te.shape[0]):
        dx = x[edges[te[r], 1]] - x[edges[te[r], 0]]
        span[r] = dx - lx * np.rint(dx / lx)
    return np.abs(span).max()  # (numba's max propagates NaN, as numpy's)


@njit(cache=True)
def _edge_shifts_of(edge_shift, edges, te, x, lx):  # pragma: no cover - compiled
    """edge_shift[e] for the edges ``te``, in place (:func:`_edge_shift_from`)."""
    for e in te:
        edge_shift[e] = np.int64(np.rint((x[edges[e, 0]] - x[edges[e, 1]]) / lx))


@njit(cache=True)
def _rotate_changed(tris, shifts, tri_edges, tt, x, lx):  # pragma: no cover - compiled
    """For the triangles ``tt``, in place: the minimum-image shifts (:func:`_min_image_shifts`)
    and the canonical rotation (:func:`_canonical_rotation`, the first smallest key)."""
    s = np.empty(3, dtype=np.int64)
    v = np.empty(3, dtype=np.int64)
    e = np.empty(3, dtype=np.int64)
    for t in tt:
        for k in range(3):
            v[k] = tris[t, k]
            e[k] = tri_edges[t, k]
        s[0] = 0
        for k in range(1, 3):
            s[k] = np.int64(np.rint((x[v[0]] - x[v[k]]) / lx))
        r = 0
        best = v[0] * 64 + (s[0] + 32)
        for k in range(1, 3):
            key = v[k] * 64 + (s[k] + 32)
            if key < best:
                best, r = key, k
        s0 = s[r]
        for k in range(3):
            j = (r + k) % 3
            tris[t, k] = v[j]
            shifts[t, k] = s[j] - s0
            tri_edges[t, k] = e[j]


def _build_topology(
    tris: np.ndarray, shifts: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Edges (i<j), edge shifts, edge-triangle adjacency and tri_edges from triangles."""
    t = tris.shape[0]
    # edge opposite vertex k joins vertices k+1 and k+2
    ga = np.concatenate([tris[:, 1], tris[:, 2], tris[:, 0]])
    gb = np.concatenate([tris[:, 2], tris[:, 0], tris[:, 1]])
    sa = np.concatenate([shifts[:, 1], shifts[:, 2], shifts[:, 0]])
    sb = np.concatenate([shifts[:, 2], shifts[:, 0], shifts[:, 1]])
    swap = (ga > gb) | ((ga == gb) & (sa > sb))
    i = np.where(swap, gb, ga)
    j = np.where(swap, ga, gb)
    s = np.where(swap, sa - sb, sb - sa)
    key = (i * n + j) * 64 + (s + 32)
    uniq, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    if np.any(counts > 2):
        raise SolverError(
            f"the Delaunay triangulation of the {n} grain centres is degenerate: Qhull returned "
            f"{int(np.sum(counts > 2))} edge(s) bounding more than two pores (seen for extremely "
            "elongated boxes, e.g. 4 × 88066 grains; 4 × 20000 works): use a box closer to square"
        )
    e = uniq.shape[0]
    edges = np.empty((e, 2), dtype=np.int64)
    edge_shift = np.empty(e, dtype=np.int64)
    edges[inv, 0] = i
    edges[inv, 1] = j
    edge_shift[inv] = s
    tri_edges = inv.reshape(3, t).T.copy()
    owner = np.tile(np.arange(t, dtype=np.int64), 3)
    order = np.argsort(inv, kind="stable")
    edge_triangles = np.full((e, 2), -1, dtype=np.int64)
    first = np.ones(3 * t, dtype=bool)
    sinv = inv[order]
    first[1:] = sinv[1:] != sinv[:-1]
    edge_triangles[sinv[first], 0] = owner[order][first]
    edge_triangles[sinv[~first], 1] = owner[order][~first]
    return edges, edge_shift, edge_triangles, tri_edges


def _build_quads(tris: np.ndarray, tri_edges: np.ndarray, edge_triangles: np.ndarray) -> np.ndarray:
    e = edge_triangles.shape[0]
    quad = np.full((e, 4), -1, dtype=np.int64)
    t = tris.shape[0]
    rows = np.arange(t)
    for k in range(3):
        eid = tri_edges[:, k]
        a, b, c = tris[:, (k + 1) % 3], tris[:, (k + 2) % 3], tris[:, k]
        is0 = edge_triangles[eid, 0] == rows
        quad[eid[is0], 0] = a[is0]
        quad[eid[is0], 1] = b[is0]
        quad[eid[is0], 2] = c[is0]
        quad[eid[~is0], 3] = c[~is0]
    return quad


def _hull_chains(
    edges_quad: np.ndarray, hull: np.ndarray, px: np.ndarray, lx: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Top flag and previous / next chain grains of each hull edge.

    In its counter-clockwise triangle (a, b, c) the third vertex c is left of a→b; on the top
    boundary c lies below, so a→b runs towards −x; on the bottom boundary towards +x.
    """
    a = edges_quad[hull, 0]
    b = edges_quad[hull, 1]
    dx = px[b] - px[a]
    dx -= lx * np.rint(dx / lx)
    top = dx < 0
    return (top, *_chain_neighbours(a, b, top, px.shape[0]))


def _chain_neighbours(
    a: np.ndarray, b: np.ndarray, top: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray]:
    """Previous / next grain along the boundary chain of each hull edge a→b (vectorised)."""
    h = a.shape[0]
    ka = 2 * a + top
    kb = 2 * b + top
    if np.bincount(ka, minlength=2 * n).max(initial=0) > 1 or (
        np.bincount(kb, minlength=2 * n).max(initial=0) > 1
    ):
        raise InputError(_SPARSE + " (a boundary chain is not a simple cycle)")
    start = np.full(2 * n, -1, dtype=np.int64)
    end = np.full(2 * n, -1, dtype=np.int64)
    start[ka] = np.arange(h)
    end[kb] = np.arange(h)
    hn = start[kb]
    hp = end[ka]
    if h and (hn.min() < 0 or hp.min() < 0):
        raise InputError(_SPARSE + " (a boundary chain is not closed)")
    return a[hp], b[hn]


def _synthetic(s4: float) -> tuple[np.ndarray, np.ndarray]:
    """A quad that passes every test with margin (det = 1.5 h⁴, orientations h²)."""
    h = s4**0.25
    return np.array([0.0, h, 0.5 * h, 0.5 * h]), np.array([0.0, 0.0, h, -h])


def _hull_blocks(
    n: int, quad: np.ndarray, hull: np.ndarray, hull_prev: np.ndarray, hull_next: np.ndarray
) -> np.ndarray:
    """(4, 3H) boundary quads (b, a, a', v) for v = k, the previous and the next chain grain.

    For a hull edge (a, b) (counter-clockwise in its pore (a, b, k)) and a' the mirror image
    of a across its line, the circle through (b, a, a') is the circle centred on the line
    through a and b; it must not contain k, the previous grain of the chain nor the next one.
    """
    a, b, k = quad[hull, 0], quad[hull, 1], quad[hull, 2]
    m = n + 4 + np.arange(hull.shape[0], dtype=np.int64)
    return np.concatenate([np.stack([b, a, m, v]) for v in (k, hull_prev, hull_next)], axis=1)


def _edge_cols(n: int, quad: np.ndarray) -> np.ndarray:
    """(4, E') quads of the given edges; hull edges get the synthetic quad."""
    q = quad.T.copy()
    hull = q[3] < 0
    if hull.any():
        q[:, hull] = np.arange(n, n + 4)[:, None]
    return q


def _offsets(
    inc_x: np.ndarray, q: np.ndarray, lx: float, via1: np.ndarray | slice | None = None
) -> np.ndarray:
    """x offsets (3, Q) putting vertices 1..3 of each test quad at their image near vertex 0.

    Each vertex is placed relative to a vertex it shares an edge with (exact while edges span
    less than lx/2): vertices 1 and 2 relative to vertex 0; vertex 3 relative to vertex 0, or
    for the columns ``via1`` (the previous chain grain of a boundary test, a neighbour of
    vertex 1 only) relative to vertex 1's image."""
    xs = inc_x[q]
    off = lx * np.rint((xs[:1] - xs[1:]) / lx)
    if via1 is not None:
        off[2, via1] = off[0, via1] + lx * np.rint((xs[1, via1] - xs[3, via1]) / lx)
    return off


def _prev_block(h: int, start: int = 0) -> slice:
    """Columns of the previous-chain-grain tests among boundary blocks starting at ``start``."""
    return slice(start + h, start + 2 * h)


def _make_inc(
    lx: float,
    y_in: float,
    y_out: float,
    quad: np.ndarray,
    hull: np.ndarray,
    hull_top: np.ndarray,
    hull_prev: np.ndarray,
    hull_next: np.ndarray,
    x: np.ndarray,
    s4: float,
) -> _IncState:
    """The cache of the vectorised test (edge quads, then the boundary tests)."""
    n = x.shape[0]
    syn_x, syn_y = _synthetic(s4)
    a = quad[hull, 0]
    qidx = np.ascontiguousarray(
        np.concatenate([_edge_cols(n, quad), _hull_blocks(n, quad, hull, hull_prev, hull_next)], 1)
    )
    e = quad.shape[0]
    off = _offsets(np.concatenate([x, syn_x, x[a]]), qidx, lx, _prev_block(hull.shape[0], e))
    off = np.ascontiguousarray(off)
    return _IncState(
        qidx=qidx,
        off=off,
        n_edges=int(quad.shape[0]),
        n_hull=int(hull.shape[0]),
        msrc=a.copy(),
        m2l=2.0 * np.where(hull_top, y_in, y_out),
        s4=s4,
        ref_x=x.copy(),
        syn_x=syn_x,
        syn_y=syn_y,
    )


@njit(cache=True)
def _patch_flip_columns(qidx, off, quad, te, x, syn_x, msrc, hull, e_old, lx):  # pragma: no cover
    """The flips-only update of :func:`_patch_inc` on copies ``qidx``/``off``, in place: the
    quads of the edges ``te`` (:func:`_edge_cols`), the first test of each hull edge among them
    (its k), and the x offsets of those columns (:func:`_offsets`, the same arithmetic).
    Returns the changed columns: ``te``, then the hull columns."""
    n = x.shape[0]
    nh = 0
    for e in te:
        if quad[e, 3] < 0:
            nh += 1
    cols = np.empty(te.shape[0] + nh, dtype=np.int64)
    q = te.shape[0]
    for r in range(te.shape[0]):
        e = te[r]
        cols[r] = e
        if quad[e, 3] < 0:
            for k in range(4):
                qidx[k, e] = n + k
            c = e_old + np.searchsorted(hull, e)
            qidx[3, c] = quad[e, 2]  # k of the hull edge's first test
            cols[q] = c
            q += 1
        else:
            for k in range(4):
                qidx[k, e] = quad[e, k]
    for c in cols:
        x0 = _extended_x(qidx[0, c], x, syn_x, msrc)
        for k in range(3):
            off[k, c] = lx * np.rint((x0 - _extended_x(qidx[k + 1, c], x, syn_x, msrc)) / lx)
    return cols


@njit(cache=True, inline="always")
def _extended_x(i, x, syn_x, msrc):  # pragma: no cover - compiled
    """x of vertex i of the extended list [grains, synthetic vertices, mirrored hull grains]."""
    n = x.shape[0]
    if i < n:
        return x[i]
    if i < n + syn_x.shape[0]:
        return syn_x[i - n]
    return x[msrc[i - n - syn_x.shape[0]]]


def _patch_inc(
    inc: _IncState,
    quad: np.ndarray,
    te: np.ndarray,
    x: np.ndarray,
    lx: float,
    hull: np.ndarray,
    chains: tuple[np.ndarray, np.ndarray, np.ndarray, float, float] | None = None,
) -> tuple[_IncState, np.ndarray]:
    """Copy of ``inc`` with the quads of the edges ``te`` refreshed, and the columns to re-test.

    Without ``chains`` the hull is unchanged (only the pores of hull edges in ``te`` changed);
    with ``chains = (hull_top, hull_prev, hull_next, y_in, y_out)`` the boundary blocks are
    rebuilt for the new ``hull`` (the number of edges may have changed too).
    """
    n = x.shape[0]
    e_old, e_new = inc.n_edges, quad.shape[0]
    if chains is None and e_new == e_old:  # flips only: patch copies in place (common case)
        qidx, off = inc.qidx.copy(), inc.off.copy()
        cols = _patch_flip_columns(
            qidx, off, quad, np.ascontiguousarray(te, dtype=np.int64),
            np.ascontiguousarray(x, dtype=np.float64), inc.syn_x, inc.msrc,
            np.ascontiguousarray(hull, dtype=np.int64), e_old, float(lx),
        )  # fmt: skip
        return replace(inc, qidx=qidx, off=off, ref_x=x.copy()), cols
    qe = inc.qidx[:, :e_old]
    oe = inc.off[:, :e_old]
    if e_new != e_old:
        qe = np.concatenate([qe, np.zeros((4, max(e_new - e_old, 0)), np.int64)], 1)[:, :e_new]
        oe = np.concatenate([oe, np.zeros((3, max(e_new - e_old, 0)))], 1)[:, :e_new]
    else:
        qe, oe = qe.copy(), oe.copy()
    if chains is None:
        msrc, m2l = inc.msrc, inc.m2l
        qh = inc.qidx[:, e_old:].copy()
        oh = inc.off[:, e_old:]
        h = inc.n_hull
        ext_x = np.concatenate([x, inc.syn_x, x[msrc]])
        th = te[quad[te, 3] < 0]
        cols_h = e_new + np.searchsorted(hull, th)
        if th.size:
            qh[3, cols_h - e_new] = quad[th, 2]  # k of the hull edge's first test
            oh = oh.copy()
            oh[:, cols_h - e_new] = _offsets(ext_x, qh[:, cols_h - e_new], lx)
    else:
        top, prev, nxt, y_in, y_out = chains
        msrc = quad[hull, 0]
        m2l = 2.0 * np.where(top, y_in, y_out)
        h = int(hull.shape[0])
        ext_x = np.concatenate([x, inc.syn_x, x[msrc]])
        qh = _hull_blocks(n, quad, hull, prev, nxt)
        oh = _offsets(ext_x, qh, lx, _prev_block(h))
        cols_h = e_new + np.arange(3 * h)
    if te.size:
        qe[:, te] = _edge_cols(n, quad[te])
        oe[:, te] = _offsets(ext_x, qe[:, te], lx)
    new = replace(
        inc,
        qidx=np.ascontiguousarray(np.concatenate([qe, qh], 1)),
        off=np.ascontiguousarray(np.concatenate([oe, oh], 1)),
        n_edges=int(e_new),
        n_hull=h,
        msrc=msrc,
        m2l=m2l,
        ref_x=x.copy(),
    )
    return new, np.concatenate([te, cols_h])


def _certify_cols(px: np.ndarray, y: np.ndarray, inc: _IncState, cols: np.ndarray) -> bool:
    """All the quads ``cols`` positive and passing the in-circle test (the chain neighbours of
    the boundary tests may lie on either side: their orientation is not a condition)."""
    return bool(
        _columns_pass(
            np.ascontiguousarray(px, dtype=np.float64),
            np.ascontiguousarray(y, dtype=np.float64),
            inc.syn_x, inc.syn_y, inc.msrc, inc.m2l, inc.qidx, inc.off,
            np.ascontiguousarray(cols, dtype=np.int64), inc.n_edges + inc.n_hull,
            -INCIRCLE_RTOL * inc.s4,
        )
    )  # fmt: skip


def _with_inc(
    tri: PeriodicTriangulation, inc: _IncState | None, **changes
) -> PeriodicTriangulation:
    """``dataclasses.replace`` that also carries the (non-field) incremental cache."""
    new = replace(tri, **changes) if changes else replace(tri)
    object.__setattr__(new, "_inc", inc)
    return new


def _lazy_inc(tri: PeriodicTriangulation, x: np.ndarray) -> _IncState | None:
    """Rebuild the cache of a triangulation restored from its fields (e.g. a checkpoint)."""
    if tri.edge_quad is None or tri.hull is None or tri.hull_prev is None:
        return None
    if np.any(np.asarray(tri.hull_prev) < 0):  # a torn layer: no boundary chains to follow
        return None
    if x.shape[0] <= int(tri.triangles.max()):
        return None
    edge_dx = x[tri.edges[:, 1]] + tri.edge_shift * tri.lx - x[tri.edges[:, 0]]
    if edge_dx.size == 0 or np.abs(edge_dx).max() >= MAX_EDGE_DX_FRACTION * tri.lx:
        return None
    s4 = (tri.lx * (tri.y_in - tri.y_out) / x.shape[0]) ** 2
    return _make_inc(
        tri.lx, tri.y_in, tri.y_out, np.asarray(tri.edge_quad), np.asarray(tri.hull),
        np.asarray(tri.hull_top, dtype=bool), np.asarray(tri.hull_prev),
        np.asarray(tri.hull_next), x, s4,
    )  # fmt: skip


def _assemble(
    lx: float,
    y_in: float,
    y_out: float,
    tris: np.ndarray,
    shifts: np.ndarray,
    p: np.ndarray,
    side: np.ndarray | None = None,
) -> PeriodicTriangulation:
    """The triangulation's arrays from its triangles. With ``side`` (T, 3; see
    :func:`_opposite_kind`) the layer is torn: every boundary edge opens onto the line it
    faces, there are no boundary chains (``hull_prev``/``hull_next`` are −1) and so no
    incremental path until the layer closes again; grains in no pore have no throats."""
    n = p.shape[0]
    tris, shifts, side = _canonical_rotation(tris, shifts, side)
    edges, edge_shift, edge_triangles, tri_edges = _build_topology(tris, shifts, n)
    quad = _build_quads(tris, tri_edges, edge_triangles)
    interior = np.flatnonzero(edge_triangles[:, 1] >= 0)
    hull = np.flatnonzero(edge_triangles[:, 1] < 0)
    inc = None
    if side is None:
        top, prev, nxt = _hull_chains(quad, hull, _sheared_x(p), lx)
        s4 = (lx * (y_in - y_out) / n) ** 2
        x = p[:, 0]
        # the incremental path places the vertices of each test by minimum image along edges
        edge_dx = x[edges[:, 1]] + edge_shift * lx - x[edges[:, 0]]
        if edge_dx.size and np.abs(edge_dx).max() < MAX_EDGE_DX_FRACTION * lx:
            inc = _make_inc(lx, y_in, y_out, quad, hull, top, prev, nxt, x, s4)
    else:
        edge_side = np.zeros(edges.shape[0], dtype=np.int64)
        edge_side[tri_edges.ravel()] = side.ravel()
        hs = edge_side[hull]
        if np.any(hs == 0):  # cannot happen for a Delaunay triangulation of the mirrored set
            raise SolverError(
                f"the Delaunay triangulation of the {x.shape[0]} grain centres is degenerate: "
                "a boundary edge faces no line (Qhull's result is not a Delaunay triangulation "
                "of the mirrored set; seen for extremely elongated boxes)"
            )
        prev = np.full(hull.size, -1, dtype=np.int64)
        top, nxt = hs > 0, prev.copy()
    tri = PeriodicTriangulation(
        lx=float(lx),
        triangles=tris,
        shifts=shifts,
        edges=edges,
        edge_shift=edge_shift,
        edge_triangles=edge_triangles,
        y_in=float(y_in),
        y_out=float(y_out),
        tri_edges=tri_edges,
        edge_quad=quad,
        interior=interior,
        hull=hull,
        hull_top=top,
        hull_prev=prev,
        hull_next=nxt,
    )
    return _with_inc(tri, inc)


def _opposite_kind(
    simp: np.ndarray, nbrs: np.ndarray, all_simp: np.ndarray, kind: np.ndarray
) -> np.ndarray:
    """(T, 3) side of the edge opposite each vertex of the kept triangles: 0 between two pores,
    +1 / −1 when the triangle across it has a mirror image across the inlet / outlet line."""
    side = np.zeros(simp.shape, dtype=np.int64)
    for k in range(3):
        nb = nbrs[:, k]
        inside = nb >= 0
        verts = all_simp[np.where(inside, nb, 0)]
        kinds = kind[verts]  # (T, 3): the shared edge's two grains have kind 0
        mirror = np.where(kinds.min(axis=1) < 0, -1, np.where(kinds.max(axis=1) > 0, 1, 0))
        side[:, k] = np.where(inside, mirror, 0)
    return side


def is_torn(tri: PeriodicTriangulation) -> bool:
    """True when the layer is torn (a void reaches a line; see :func:`triangulate`)."""
    return tri.hull_prev is not None and bool(np.any(np.asarray(tri.hull_prev) < 0))


# --------------------------------------------------------------------------------------------
# full path


def triangulate(
    positions: np.ndarray,
    lx: float,
    y_in: float | None = None,
    y_out: float | None = None,
) -> PeriodicTriangulation:
    """Full (reference) periodic Delaunay triangulation of grain centres (m).

    ``positions`` (N, 2) in metres (x taken modulo ``lx``), ``lx`` the x period (m), ``y_in`` /
    ``y_out`` the inlet (top) and outlet (bottom) lines (m), which must lie strictly above /
    below every grain. When omitted they are put half a mean spacing beyond the extreme grains;
    pass them explicitly in simulations (the lines travel with the centre of mass).

    Qhull triangulates the grains, the x-images of grains near x = 0 and x = lx and the mirror
    images of grains near the lines; a triangle is kept when its three vertices are real grains
    and its smallest-index vertex is the original (not an image). Margins grow until every kept
    circumcircle lies inside the region where all images are present.
    """
    p = _check_inputs(positions, lx)
    lx = float(lx)
    if y_in is None or y_out is None:
        d_in, d_out = _default_lines(p, lx)
        y_in = d_in if y_in is None else y_in
        y_out = d_out if y_out is None else y_out
    y_in, y_out = float(y_in), float(y_out)
    if not (p[:, 1].max() < y_in and p[:, 1].min() > y_out):
        raise InputError(
            f"grains must lie strictly between the outlet line y_out = {y_out:.6g} m and the "
            f"inlet line y_in = {y_in:.6g} m; grain y range is "
            f"[{p[:, 1].min():.6g}, {p[:, 1].max():.6g}] m"
        )
    n = p.shape[0]
    ly = y_in - y_out
    q = np.floor(p[:, 0] / lx).astype(np.int64)  # given x = wrapped x + q·lx
    xw = p[:, 0] - q * lx
    xw[xw >= lx] -= lx  # rounding
    y = p[:, 1]
    xs = xw + TIE_BREAK_SHEAR * y  # sheared, the frame of every in-circle decision
    h = math.sqrt(lx * ly / n)
    margin = 4.0 * h
    while True:
        mx = min(margin, lx)
        my = min(margin, ly)
        full = margin >= max(lx, ly)
        # real grains with x-images
        g_list = [np.arange(n)]
        s_list = [np.zeros(n, dtype=np.int64)]
        left = np.flatnonzero(xs > lx - mx) if not full else np.arange(n)
        right = np.flatnonzero(xs < mx) if not full else np.arange(n)
        g_list += [left, right]
        s_list += [np.full(left.size, -1, dtype=np.int64), np.full(right.size, 1, dtype=np.int64)]
        g = np.concatenate(g_list)
        s = np.concatenate(s_list)
        X = xs[g] + s * lx
        Y = y[g]
        # mirrors across the lines of the x-extended set
        top = np.flatnonzero(Y > y_in - my)
        bot = np.flatnonzero(Y < y_out + my)
        PX = np.concatenate([X, X[top], X[bot]])
        PY = np.concatenate([Y, 2 * y_in - Y[top], 2 * y_out - Y[bot]])
        G = np.concatenate([g, g[top], g[bot]])
        S = np.concatenate([s, s[top], s[bot]])
        real = np.zeros(PX.size, dtype=bool)
        real[: g.size] = True
        # +1 for a mirror image across the inlet line, −1 across the outlet line, 0 for grains
        kind = np.zeros(PX.size, dtype=np.int64)
        kind[g.size : g.size + top.size] = 1
        kind[g.size + top.size :] = -1
        cx, cy = 0.5 * lx, 0.5 * (y_in + y_out)
        dt = Delaunay(np.column_stack([PX - cx, PY - cy]))
        simp = dt.simplices.astype(np.int64)
        keep = real[simp].all(axis=1)
        simp = simp[keep]
        nbrs = dt.neighbors[keep].astype(np.int64)
        tg = G[simp]
        ts = S[simp]
        # canonical copy: smallest (grain, shift) vertex must be an original
        key = tg * 64 + (ts + 32)
        r = np.argmin(key, axis=1)
        rows = np.arange(simp.shape[0])
        keep = ts[rows, r] == 0
        # a dropped copy's canonical translate must be among the images (else: wider margins)
        moved = ts[~keep] - ts[~keep][np.arange((~keep).sum()), r[~keep]][:, None]
        xm = xs[tg[~keep]]
        present = (moved == 0) | ((moved == -1) & (xm > lx - mx)) | ((moved == 1) & (xm < mx))
        simp, tg, ts, nbrs = simp[keep], tg[keep], ts[keep], nbrs[keep]
        if not full and not present.all():
            margin *= 2.0
            continue
        vx, vy = PX[simp], PY[simp]
        # orientation
        ax, ay = vx[:, 1] - vx[:, 0], vy[:, 1] - vy[:, 0]
        bx, by = vx[:, 2] - vx[:, 0], vy[:, 2] - vy[:, 0]
        cr = ax * by - ay * bx
        if np.any(cr == 0.0):
            raise SolverError(
                f"the Delaunay triangulation of the {n} grain centres is degenerate: Qhull "
                "returned a zero-area triangle (grain centres collinear or coincident)"
            )
        flip = cr < 0
        tg[flip, 1], tg[flip, 2] = tg[flip, 2].copy(), tg[flip, 1].copy()
        ts[flip, 1], ts[flip, 2] = ts[flip, 2].copy(), ts[flip, 1].copy()
        nbrs[flip, 1], nbrs[flip, 2] = nbrs[flip, 2].copy(), nbrs[flip, 1].copy()
        if full:
            break
        # circumcircles must lie inside the covered region
        d2 = 2.0 * cr
        a2, b2 = ax * ax + ay * ay, bx * bx + by * by
        ux = (by * a2 - ay * b2) / d2
        uy = (ax * b2 - bx * a2) / d2
        rad = np.sqrt(ux * ux + uy * uy)
        ccx, ccy = vx[:, 0] + ux, vy[:, 0] + uy
        ok = (
            (ccx - rad > -mx)
            & (ccx + rad < lx + mx)
            & (ccy + rad < y_in + my)
            & (ccy - rad > y_out - my)
        )
        if np.all(ok):
            break
        margin *= 2.0
    shifts = ts - q[tg]  # shifts relative to the given positions
    if tg.shape[0] == 0:
        raise InputError(
            f"the {n} grains form no pore between the lines y_out = {y_out:.6g} m and "
            f"y_in = {y_in:.6g} m"
        )
    try:
        tri = _assemble(lx, y_in, y_out, tg, shifts, p)
        strip = np.unique(tri.triangles).size == n
        strip = strip and n - tri.edges.shape[0] + tri.triangles.shape[0] == 0
    except InputError:  # a boundary chain is not a simple cycle
        strip = False
    if strip:
        return tri
    # A torn layer: a void reaches a line. Each boundary edge opens onto the line whose mirror
    # image lies across it (the Voronoi region of that void is the line's).
    side = _opposite_kind(simp, nbrs, dt.simplices, kind)
    return _assemble(lx, y_in, y_out, tg, shifts, p, side)


# --------------------------------------------------------------------------------------------
# incremental path


def _quad_tests(
    px: np.ndarray, y: np.ndarray, inc: _IncState
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """In-circle determinant (< 0: vertex 3 inside the circle of the counter-clockwise
    vertices 0, 1, 2) and the orientations of (0, 1, 2) and of (1, 0, 3), for every quad.
    Compiled (:func:`_quad_kernel`, one fused pass; run every step on every quad)."""
    e = inc.qidx.shape[1]
    det, o0, o1 = np.empty(e), np.empty(e), np.empty(e)
    _quad_kernel(
        np.ascontiguousarray(px, dtype=np.float64),
        np.ascontiguousarray(y, dtype=np.float64),
        inc.syn_x, inc.syn_y, inc.msrc, inc.m2l, inc.qidx, inc.off, det, o0, o1,
    )  # fmt: skip
    return det, o0, o1


@njit(cache=True, inline="always")  # (a call per column cost 3× the whole test pass)
def _quad_column(px, y, syn_x, syn_y, msrc, m2l, qidx, off, t, ve, vy):  # pragma: no cover
    """(in-circle determinant, orientation of (0, 1, 2), of (1, 0, 3)) of the quad in column t
    (``ve``/``vy``: 4-element workspace)."""
    n = px.shape[0]
    ns = syn_x.shape[0]
    for k in range(4):
        i = qidx[k, t]
        if i < n:
            ve[k] = px[i]
            vy[k] = y[i]
        elif i < n + ns:
            ve[k] = syn_x[i - n]
            vy[k] = syn_y[i - n]
        else:
            j = i - n - ns
            ve[k] = px[msrc[j]]
            vy[k] = m2l[j] - y[msrc[j]]
    bx = ve[1] - ve[0] + off[0, t]
    cx = ve[2] - ve[0] + off[1, t]
    dx = ve[3] - ve[0] + off[2, t]
    by = vy[1] - vy[0]
    cy = vy[2] - vy[0]
    dy = vy[3] - vy[0]
    a0 = bx * cy - by * cx
    a1 = dx * by - dy * bx
    e2 = cx * dy - cy * dx
    det = (bx * bx + by * by) * e2 + (cx * cx + cy * cy) * a1 + (dx * dx + dy * dy) * a0
    return det, a0, a1


@njit(cache=True)
def _quad_kernel(px, y, syn_x, syn_y, msrc, m2l, qidx, off, det, o0, o1):  # pragma: no cover
    """:func:`_quad_tests_reference` in one loop. Vertex ids index the extended vertex list
    [grains, synthetic vertices, mirror images of hull grains across their line]."""
    ve = np.empty(4)
    vy = np.empty(4)
    for t in range(qidx.shape[1]):
        det[t], o0[t], o1[t] = _quad_column(px, y, syn_x, syn_y, msrc, m2l, qidx, off, t, ve, vy)


@njit(cache=True)
def _columns_pass(
    px, y, syn_x, syn_y, msrc, m2l, qidx, off, cols, o1_below, tol
):  # pragma: no cover
    """Whether every quad of the columns ``cols`` is positive (o1 only for columns below
    ``o1_below``) and passes the in-circle test (det ≥ ``tol``): :func:`_certify_cols`."""
    ve = np.empty(4)
    vy = np.empty(4)
    for c in cols:
        det, a0, a1 = _quad_column(px, y, syn_x, syn_y, msrc, m2l, qidx, off, c, ve, vy)
        if not (a0 > 0.0 and det >= tol) or (c < o1_below and not a1 > 0.0):
            return False
    return True


def _quad_tests_reference(
    px: np.ndarray, y: np.ndarray, inc: _IncState
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plain-numpy statement of :func:`_quad_tests` (the reference of its kernel)."""
    pxe = np.concatenate((px, inc.syn_x, px[inc.msrc]))
    ye = np.concatenate((y, inc.syn_y, inc.m2l - y[inc.msrc]))
    qa, qb, qc, qd = inc.qidx
    ob, oc, od = inc.off
    xa = pxe[qa]
    ya = ye[qa]
    bx = pxe[qb] - xa + ob
    cx = pxe[qc] - xa + oc
    dx = pxe[qd] - xa + od
    by = ye[qb] - ya
    cy = ye[qc] - ya
    dy = ye[qd] - ya
    o0 = bx * cy - by * cx
    o1 = dx * by - dy * bx
    e2 = cx * dy - cy * dx
    det = (bx * bx + by * by) * e2 + (cx * cx + cy * cy) * o1 + (dx * dx + dy * dy) * o0
    return det, o0, o1


@njit(cache=True)
def _incircle_kernel(px, y, lx, a, b, c, d):  # pragma: no cover - compiled
    """In-circle determinant of one interior quad (a, b, c, d) (same sign convention as
    _quad_tests), the x offsets by minimum image."""
    x0, y0 = px[a], y[a]
    bx = px[b] - x0
    bx -= lx * np.rint(bx / lx)
    cx = px[c] - x0
    cx -= lx * np.rint(cx / lx)
    dx = px[d] - x0
    dx -= lx * np.rint(dx / lx)
    by, cy, dy = y[b] - y0, y[c] - y0, y[d] - y0
    o0 = bx * cy - by * cx
    o1 = dx * by - dy * bx
    e2 = cx * dy - cy * dx
    return (bx * bx + by * by) * e2 + (cx * cx + cy * cy) * o1 + (dx * dx + dy * dy) * o0


@njit(cache=True)
def _flip_kernel(e, tris, tri_edges, edges, edge_tri, quad, out):  # pragma: no cover - compiled
    """Flip interior edge e in place; ``out`` (6) receives the four edges around the new quad
    (e_ad, e_bc, e_ca, e_db) and the two pores (t0, t1). See :meth:`_Flipper.flip`."""
    t0, t1 = edge_tri[e, 0], edge_tri[e, 1]
    a, b, c, d = quad[e, 0], quad[e, 1], quad[e, 2], quad[e, 3]
    kc = 0
    while tris[t0, kc] != c:
        kc += 1
    kd = 0
    while tris[t1, kd] != d:
        kd += 1
    e_bc, e_ca = tri_edges[t0, (kc + 1) % 3], tri_edges[t0, (kc + 2) % 3]
    e_ad, e_db = tri_edges[t1, (kd + 1) % 3], tri_edges[t1, (kd + 2) % 3]
    # quad a, d, b, c (counter-clockwise): new t0 = (a, d, c), new t1 = (d, b, c)
    tris[t0, 0], tris[t0, 1], tris[t0, 2] = a, d, c
    tri_edges[t0, 0], tri_edges[t0, 1], tri_edges[t0, 2] = e, e_ca, e_ad
    tris[t1, 0], tris[t1, 1], tris[t1, 2] = d, b, c
    tri_edges[t1, 0], tri_edges[t1, 1], tri_edges[t1, 2] = e_bc, e, e_db
    edges[e, 0], edges[e, 1] = min(c, d), max(c, d)
    quad[e, 0], quad[e, 1], quad[e, 2], quad[e, 3] = d, c, a, b
    # e_ad moves from t1 to t0 (opposite vertex c), e_bc from t0 to t1 (opposite vertex d);
    # e_ca stays in t0 (opposite vertex now d), e_db stays in t1 (opposite vertex now c)
    _reattach(edge_tri, quad, e_ad, t1, t0, a, d, c)
    _reattach(edge_tri, quad, e_bc, t0, t1, b, c, d)
    _reattach(edge_tri, quad, e_ca, t0, t0, c, a, d)
    _reattach(edge_tri, quad, e_db, t1, t1, d, b, c)
    out[0], out[1], out[2], out[3], out[4], out[5] = e_ad, e_bc, e_ca, e_db, t0, t1


@njit(cache=True)
def _reattach(edge_tri, quad, g, t_old, t_new, u, v, w):  # pragma: no cover - compiled
    """Edge g bounds pore t_new instead of t_old (or still t_old = t_new), whose vertices are
    (u, v, w) with w opposite g: the pore and its quad entries, on g's side of t_old."""
    if edge_tri[g, 0] == t_old:
        edge_tri[g, 0] = t_new
        quad[g, 0], quad[g, 1], quad[g, 2] = u, v, w
    else:
        edge_tri[g, 1] = t_new
        quad[g, 3] = w


#: initial capacities of the compiled Lawson loop's stack and flip log (both grow or drain)
_LAWSON_STACK, _LAWSON_LOG = 1024, 256

#: status of :func:`_lawson_kernel`: stack empty, a boundary edge on top, flip budget spent,
#: stack or log full (drain / grow and call again)
_LAWSON_DONE, _LAWSON_HULL, _LAWSON_BUDGET, _LAWSON_FULL = 0, 1, 2, 3


@njit(cache=True)
def _lawson_kernel(
    stack, top, px, y, lx, tol, tris, tri_edges, edges, edge_tri, quad, free_e, budget, log
):  # pragma: no cover - compiled
    """Lawson's loop over the interior edges on ``stack[:top]`` (last in, first out, as the
    Python loop it replaces): an edge failing its in-circle test (det < tol) is flipped and
    the four edges around it pushed. Stops at a boundary edge on top (left on the stack for
    the caller, which owns the boundary changes), when more than ``budget`` flips were made,
    or when the stack or the flip log is full. Row k of ``log`` (K, 7) records the k-th flip:
    the edge and ``out`` of :func:`_flip_kernel`. Returns (top, status, flips logged)."""
    out = np.empty(6, np.int64)
    nlog = 0
    while top > 0:
        if top + 4 > stack.shape[0] or nlog == log.shape[0]:
            return top, _LAWSON_FULL, nlog
        e = stack[top - 1]
        if free_e[e]:
            top -= 1
            continue
        if edge_tri[e, 1] < 0:
            return top, _LAWSON_HULL, nlog
        top -= 1
        if _incircle_kernel(px, y, lx, quad[e, 0], quad[e, 1], quad[e, 2], quad[e, 3]) >= tol:
            continue
        _flip_kernel(e, tris, tri_edges, edges, edge_tri, quad, out)
        log[nlog, 0] = e
        for k in range(6):
            log[nlog, k + 1] = out[k]
        nlog += 1
        for k in range(4):
            stack[top] = out[k]
            top += 1
        if nlog > budget:
            return top, _LAWSON_BUDGET, nlog
    return top, _LAWSON_DONE, nlog


def _lawson_reference(
    stack: list, px: np.ndarray, y: np.ndarray, lx: float, tol: float, arrays: tuple, free_e: set
) -> tuple[list, int, list]:
    """Plain-Python statement of :func:`_lawson_kernel` (its reference; unbounded stack and
    log, no budget): ``arrays`` = (tris, tri_edges, edges, edge_tri, quad), changed in place.
    Returns (stack, status, log) with status _LAWSON_DONE or _LAWSON_HULL."""
    tris, tri_edges, edges, edge_tri, quad = arrays
    log = []
    while stack:
        e = stack[-1]
        if e in free_e:
            stack.pop()
            continue
        if edge_tri[e, 1] < 0:
            return stack, _LAWSON_HULL, log
        stack.pop()
        a, b, c, d = quad[e].tolist()
        x0, y0 = px.item(a), y.item(a)
        bx, cx, dx = (px.item(v) - x0 for v in (b, c, d))
        bx, cx, dx = (u - lx * round(u / lx) for u in (bx, cx, dx))
        by, cy, dy = y.item(b) - y0, y.item(c) - y0, y.item(d) - y0
        o0 = bx * cy - by * cx
        o1 = dx * by - dy * bx
        e2 = cx * dy - cy * dx
        if (bx * bx + by * by) * e2 + (cx * cx + cy * cy) * o1 + (dx * dx + dy * dy) * o0 >= tol:
            continue
        # the flip: quad a, d, b, c (counter-clockwise): new t0 = (a, d, c), new t1 = (d, b, c)
        t0, t1 = int(edge_tri[e, 0]), int(edge_tri[e, 1])
        kc, kd = tris[t0].tolist().index(c), tris[t1].tolist().index(d)
        te0, te1 = tri_edges[t0].tolist(), tri_edges[t1].tolist()
        e_bc, e_ca = te0[(kc + 1) % 3], te0[(kc + 2) % 3]
        e_ad, e_db = te1[(kd + 1) % 3], te1[(kd + 2) % 3]
        tris[t0], tri_edges[t0] = (a, d, c), (e, e_ca, e_ad)
        tris[t1], tri_edges[t1] = (d, b, c), (e_bc, e, e_db)
        edges[e], quad[e] = (min(c, d), max(c, d)), (d, c, a, b)
        for g, t_old, t_new, pore in (
            (e_ad, t1, t0, (a, d, c)),
            (e_bc, t0, t1, (b, c, d)),
            (e_ca, t0, t0, (c, a, d)),
            (e_db, t1, t1, (d, b, c)),
        ):
            if edge_tri[g, 0] == t_old:
                edge_tri[g, 0] = t_new
                quad[g, :3] = pore
            else:
                edge_tri[g, 1] = t_new
                quad[g, 3] = pore[2]
        log.append((e, e_ad, e_bc, e_ca, e_db, t0, t1))
        stack.extend((e_ad, e_bc, e_ca, e_db))
    return stack, _LAWSON_DONE, log


_EMPTY = np.zeros(0, dtype=np.int64)

#: number of :func:`repair` calls that fell back to :func:`triangulate`, by reason (process-wide
#: diagnostics; ``FALLBACK_COUNTS.clear()`` resets). Reasons: ``"line"`` (a grain on or beyond
#: a line), ``"no_cache"`` (minimum-image limit), ``"boundary_inverted"`` (a boundary pore
#: inverted other than by its third vertex crossing the boundary edge, or a chain stopped
#: being x-monotone), ``"inverted"`` (a pore stays inverted), ``"nonlocal"`` (a boundary
#: change that is not a single insertion/removal, e.g. a chain that would visit a grain
#: twice), ``"max_ops"``, ``"certify"`` (the result failed its final check), ``"edge_dx"`` (an
#: edge spans 0.45·lx or more in x).
FALLBACK_COUNTS: dict[str, int] = {}


def _fallback(
    p: np.ndarray, tri: PeriodicTriangulation, reason: str
) -> tuple[PeriodicTriangulation, int]:
    FALLBACK_COUNTS[reason] = FALLBACK_COUNTS.get(reason, 0) + 1
    return triangulate(p, tri.lx, tri.y_in, tri.y_out), REPAIR_FALLBACK


def _certify(
    px: np.ndarray, y: np.ndarray, inc: _IncState
) -> tuple[bool, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(chains x-monotone, failing interior edges, inverted interior quads' edges, failing
    hull edges, hull edges whose pore is inverted).

    Interior results are edge indices; hull results are positions in ``tri.hull`` (a hull
    edge fails when its pore's third vertex or a chain neighbour is inside the circle centred
    on its line).
    """
    det, o0, o1 = _quad_tests(px, y, inc)
    ok, bad, inv, bad_h, inv_h = _classify_quads(
        det, o0, o1, inc.n_edges, inc.n_hull, -INCIRCLE_RTOL * inc.s4
    )
    return bool(ok), bad, inv, bad_h, inv_h


@njit(cache=True)
def _holds_somewhere(v, lo, hi, below, strict):  # pragma: no cover - compiled
    """Whether ``v[lo:hi].min()`` is below ``below`` (< if ``strict``, else ≤), as numpy
    decides it: never when the block holds a NaN (its min is NaN) or is empty."""
    found = False
    for i in range(lo, hi):
        x = v[i]
        if x != x:
            return False
        if x < below or (not strict and x == below):
            found = True
    return found


@njit(cache=True)
def _classify_quads(det, o0, o1, ne, h, tol):  # pragma: no cover - compiled
    """The verdicts of :func:`_certify` from the quad tests, in one pass per block (numpy's
    min-then-flatnonzero logic, NaN included; see :func:`_holds_somewhere`)."""
    empty = np.zeros(0, dtype=np.int64)
    bad_h = empty
    inv_h = empty
    if h:
        if _holds_somewhere(o0, ne, ne + h, 0.0, False):
            return False, empty, empty, empty, empty
        if _holds_somewhere(o1, ne, ne + h, 0.0, False):
            inv_h = np.flatnonzero(o1[ne : ne + h] <= 0.0)
        if _holds_somewhere(det, ne, det.shape[0], tol, True):
            bad_h = np.unique(np.flatnonzero(det[ne:] < tol) % h)
    bad = empty
    if _holds_somewhere(det, 0, ne, tol, True):
        bad = np.flatnonzero(det[:ne] < tol)
    inv = empty
    if _holds_somewhere(o0, 0, ne, 0.0, False) or _holds_somewhere(o1, 0, ne, 0.0, False):
        inv = np.flatnonzero((o0[:ne] <= 0.0) | (o1[:ne] <= 0.0))
    return True, bad, inv, bad_h, inv_h


def _orient_one(px: np.ndarray, y: np.ndarray, lx: float, a: int, b: int, c: int) -> float:
    """Orientation of (a, b, c) (> 0: counter-clockwise); b and c must be neighbours of a."""
    xa, ya = px.item(a), y.item(a)
    bx = px.item(b) - xa
    bx -= lx * round(bx / lx)
    cx = px.item(c) - xa
    cx -= lx * round(cx / lx)
    return bx * (y.item(c) - ya) - (y.item(b) - ya) * cx


def _orient_around(
    px: np.ndarray, y: np.ndarray, lx: float, o: int, a: int, b: int, c: int
) -> float:
    """Orientation of (a, b, c) with every vertex placed relative to their common neighbour o
    (for triangles whose own edges are not edges yet: a flip's new pores, a chain removal)."""
    xo = px.item(o)
    xs = []
    for v in (a, b, c):
        dx = px.item(v) - xo
        xs.append(dx - lx * round(dx / lx))
    ax, bx, cx = xs
    ya = y.item(a)
    return (bx - ax) * (y.item(c) - ya) - (y.item(b) - ya) * (cx - ax)


def _hull_det(
    px: np.ndarray,
    y: np.ndarray,
    lx: float,
    a: int,
    b: int,
    y2: float,
    v: int,
    via_a: bool = False,
) -> float:
    """In-circle determinant of grain v against the circle through b, a and a's mirror image
    (y → y2 − y), i.e. the circle centred on the line through a and b (< 0: v inside).

    The same quad (b, a, a', v) and formula as the boundary columns of :func:`_quad_tests`.
    v is placed relative to b, or with ``via_a`` relative to a (the previous chain grain is a
    neighbour of a, not of b).
    """
    x0, y0 = px.item(b), y.item(b)
    bx = px.item(a) - x0
    bx -= lx * round(bx / lx)
    ya = y.item(a)
    by = ya - y0
    cx = bx
    cy = y2 - ya - y0
    if via_a:
        dx = px.item(v) - px.item(a)
        dx = bx + dx - lx * round(dx / lx)
    else:
        dx = px.item(v) - x0
        dx -= lx * round(dx / lx)
    dy = y.item(v) - y0
    o0 = bx * cy - by * cx
    o1 = dx * by - dy * bx
    e2 = cx * dy - cy * dx
    return (bx * bx + by * by) * e2 + (cx * cx + cy * cy) * o1 + (dx * dx + dy * dy) * o0


class _Flipper:
    """Local changes on copies of the triangulation arrays (the rare path of :func:`repair`):
    edge flips, and insertion / removal of a grain in a boundary chain.

    A boundary change frees or takes one pore and one edge; freed rows are reused by later
    changes, and :meth:`compact` finally moves the last rows into the remaining holes.
    """

    def __init__(self, tri: PeriodicTriangulation) -> None:
        self.tris = tri.triangles.copy()
        self.tri_edges = tri.tri_edges.copy()
        self.edges = tri.edges.copy()
        self.edge_tri = tri.edge_triangles.copy()
        self.quad = tri.edge_quad.copy()
        self.count = 0
        self.touched_edges: set[int] = set()
        self.touched_tris: set[int] = set()
        self._tri = tri
        self.chains_built = False
        self.boundary_ops = 0
        self.free_t: set[int] = set()
        self.free_e: set[int] = set()
        self._out = np.empty(6, dtype=np.int64)

    # -- interior edges ---------------------------------------------------------------------
    def flip(self, e: int) -> tuple[int, int, int, int]:
        """Flip interior edge e; return the four edges around the new quad."""
        out = self._out
        _flip_kernel(e, self.tris, self.tri_edges, self.edges, self.edge_tri, self.quad, out)
        self.record_flips(np.concatenate(([e], out))[None, :])
        return tuple(out[:4].tolist())

    def record_flips(self, log: np.ndarray) -> None:
        """Account the flips of ``log`` (rows as in :func:`_lawson_kernel`)."""
        if log.shape[0]:
            self.count += log.shape[0]
            self.touched_edges.update(log[:, :5].ravel().tolist())
            self.touched_tris.update(log[:, 5:].ravel().tolist())

    def free_edge_mask(self) -> np.ndarray:
        """Boolean mask of the free edge rows (for the compiled loop)."""
        mask = np.zeros(self.edges.shape[0], dtype=np.bool_)
        if self.free_e:
            mask[list(self.free_e)] = True
        return mask

    # -- boundary chains --------------------------------------------------------------------
    def build_chains(self) -> None:
        """Chain maps: ``start[(g, top)]`` / ``end[(g, top)]`` the hull edge leaving / entering
        grain g along the top (True) or bottom chain, ``top[e]`` the chain of hull edge e."""
        tri = self._tri
        a = self.quad[tri.hull, 0].tolist()
        b = self.quad[tri.hull, 1].tolist()
        flags = np.asarray(tri.hull_top, dtype=bool).tolist()
        hull = tri.hull.tolist()
        self.top = dict(zip(hull, flags, strict=True))
        self.start = {(g, f): e for g, f, e in zip(a, flags, hull, strict=True)}
        self.end = {(g, f): e for g, f, e in zip(b, flags, hull, strict=True)}
        self.chains_built = True

    def neighbours(self, e: int) -> tuple[int, int]:
        """Previous grain before a and next grain after b along the chain of hull edge (a, b)."""
        a, b = self.quad[e, :2].tolist()
        f = self.top[e]
        return int(self.quad[self.end[(a, f)], 0]), int(self.quad[self.start[(b, f)], 1])

    def insert(self, e: int) -> list[int] | None:
        """Hull edge e = (a, b) with pore (a, b, k): k joins the chain between a and b (the
        pore is deleted, its edges (a, k), (k, b) become hull edges). None if not local."""
        tris, tri_edges, edge_tri, quad = self.tris, self.tri_edges, self.edge_tri, self.quad
        a, b, k = quad[e, :3].tolist()
        f = self.top[e]
        if (k, f) in self.start or (k, f) in self.end:
            return None  # k is already on this chain: it would visit k twice
        t = int(edge_tri[e, 0])
        row = tris[t].tolist()
        te = tri_edges[t].tolist()
        e_bk = te[row.index(a)]
        e_ka = te[row.index(b)]
        if edge_tri[e_bk, 1] < 0 or edge_tri[e_ka, 1] < 0:
            return None  # the pore has two boundary edges: a spike, not a local change
        for g in (e_bk, e_ka):
            if edge_tri[g, 0] == t:
                q = quad[g].tolist()
                edge_tri[g] = (edge_tri[g, 1], -1)
                quad[g] = (q[1], q[0], q[3], -1)
            else:
                edge_tri[g, 1] = -1
                quad[g, 3] = -1
        # chain a -> k -> b: (a, k) is e_ka, (k, b) is e_bk
        del self.top[e]
        self.top[e_ka] = self.top[e_bk] = f
        self.start[(a, f)] = e_ka
        self.end[(k, f)] = e_ka
        self.start[(k, f)] = e_bk
        self.end[(b, f)] = e_bk
        self.free_t.add(t)
        self.free_e.add(e)
        self.touched_tris.discard(t)
        self.touched_edges.discard(e)
        self.touched_edges.update((e_bk, e_ka))
        self.boundary_ops += 1
        return [e_ka, e_bk, self.end[(a, f)], self.start[(b, f)]]

    def remove(self, e1: int, e2: int, px: np.ndarray, y: np.ndarray, lx: float) -> list | None:
        """Consecutive hull edges e1 = (p, a), e2 = (a, b): a leaves the chain (a new pore
        (p, b, a) and a new hull edge (p, b)). None if not local."""
        p, a = self.quad[e1, :2].tolist()
        b = int(self.quad[e2, 1])
        f = self.top[e1]
        if p == b or _orient_around(px, y, lx, a, p, b, a) <= 0.0:
            return None
        i, j = min(p, b), max(p, b)
        same = np.flatnonzero((self.edges[:, 0] == i) & (self.edges[:, 1] == j)).tolist()
        if not self.free_e.issuperset(same):
            return None  # p and b are already neighbours
        tn = self._take("t")
        en = self._take("e")
        self.tris[tn] = (p, b, a)
        self.tri_edges[tn] = (e2, e1, en)
        self.edges[en] = (i, j)
        self.edge_tri[en] = (tn, -1)
        self.quad[en] = (p, b, a, -1)
        self.edge_tri[e1, 1] = tn
        self.quad[e1, 3] = b
        self.edge_tri[e2, 1] = tn
        self.quad[e2, 3] = p
        del self.top[e1], self.top[e2], self.start[(a, f)], self.end[(a, f)]
        self.top[en] = f
        self.start[(p, f)] = en
        self.end[(b, f)] = en
        self.touched_tris.add(tn)
        self.touched_edges.update((en, e1, e2))
        self.boundary_ops += 1
        return [en, e1, e2, self.end[(p, f)], self.start[(b, f)]]

    def _take(self, kind: str) -> int:
        """A free row (triangle or edge), else a new one appended."""
        free = self.free_t if kind == "t" else self.free_e
        if free:
            return free.pop()
        if kind == "t":
            self.tris = np.vstack([self.tris, np.zeros((1, 3), np.int64)])
            self.tri_edges = np.vstack([self.tri_edges, np.zeros((1, 3), np.int64)])
            return self.tris.shape[0] - 1
        self.edges = np.vstack([self.edges, np.zeros((1, 2), np.int64)])
        self.edge_tri = np.vstack([self.edge_tri, np.zeros((1, 2), np.int64)])
        self.quad = np.vstack([self.quad, np.zeros((1, 4), np.int64)])
        return self.edges.shape[0] - 1

    def compact(self) -> None:
        """Move the last rows into the free ones (updating the references) and truncate."""
        nt = self.tris.shape[0] - len(self.free_t)
        holes = sorted(h for h in self.free_t if h < nt)
        movers = [t for t in range(nt, self.tris.shape[0]) if t not in self.free_t]
        for h, s in zip(holes, movers, strict=True):
            self.tris[h] = self.tris[s]
            self.tri_edges[h] = self.tri_edges[s]
            for e in self.tri_edges[h].tolist():
                self.edge_tri[e, self.edge_tri[e].tolist().index(s)] = h
            self.touched_tris.discard(s)
            self.touched_tris.add(h)
        self.tris = self.tris[:nt]
        self.tri_edges = self.tri_edges[:nt]
        self.touched_tris = {t for t in self.touched_tris if t < nt}
        ne = self.edges.shape[0] - len(self.free_e)
        holes = sorted(h for h in self.free_e if h < ne)
        movers = [e for e in range(ne, self.edges.shape[0]) if e not in self.free_e]
        for h, s in zip(holes, movers, strict=True):
            self.edges[h] = self.edges[s]
            self.edge_tri[h] = self.edge_tri[s]
            self.quad[h] = self.quad[s]
            for t in self.edge_tri[h].tolist():
                if t >= 0:
                    self.tri_edges[t, self.tri_edges[t].tolist().index(s)] = h
            if s in self.top:
                self.top[h] = self.top.pop(s)
            self.touched_edges.discard(s)
            self.touched_edges.add(h)
        self.edges = self.edges[:ne]
        self.edge_tri = self.edge_tri[:ne]
        self.quad = self.quad[:ne]
        self.touched_edges = {e for e in self.touched_edges if e < ne}
        self.free_t, self.free_e = set(), set()


def repair(
    tri: PeriodicTriangulation,
    positions: np.ndarray,
    y_in: float | None = None,
    y_out: float | None = None,
) -> tuple[PeriodicTriangulation, int]:
    """Restore the Delaunay property of ``tri`` after the grains moved to ``positions`` (m).

    Keeps the topology of ``tri``: first an inverted pore whose vertex crossed an edge is
    untangled by flipping that edge, then every edge failing its local Delaunay test is fixed
    locally (Lawson), updating the arrays and re-testing the changed neighbourhood:

    * an interior edge failing the in-circle test is flipped;
    * a boundary edge (a, b) whose pore's third vertex k is inside the circle centred on the
      line through a and b: k joins the boundary chain between a and b (the pore is removed);
    * a boundary edge whose chain neighbour is inside that circle: the grain between them
      leaves the chain (a pore is added under the new boundary edge);
    * a boundary pore (a, b, k) inverted because k crossed (a, b) towards the line: k joins
      the chain first (then everything is re-tested once more).

    Falls back to :func:`triangulate` (same lines) when a pore stays inverted, a boundary pore
    inverts otherwise or a chain stops being x-monotone, a grain reaches a line, a boundary change is not one of the local ones above, an
    edge spans 0.45·lx or more in x (minimum-image limit: very narrow boxes, or a void almost
    half the box wide), or the result fails the
    final check (every changed local Delaunay condition and orientation, see the module
    docstring). Every fallback result is the exact reference triangulation;
    ``FALLBACK_COUNTS`` counts them by reason.

    Returns ``(tri, n)``: ``n >= 0`` local changes (flips and boundary changes) were made, or
    ``n == REPAIR_FALLBACK`` (−1) when the full triangulation was used (count these to report
    fallbacks). When nothing needs changing the cost is one vectorised in-circle/orientation
    test over the interior and hull edges (no Python loop).

    ``y_in`` / ``y_out`` (m) move the inlet / outlet lines (default: keep ``tri``'s).
    """
    p = np.asarray(positions, dtype=np.float64)
    if (y_in is not None and y_in != tri.y_in) or (y_out is not None and y_out != tri.y_out):
        yi = tri.y_in if y_in is None else float(y_in)
        yo = tri.y_out if y_out is None else float(y_out)
        inc0 = tri._inc
        if inc0 is not None:
            inc0 = replace(inc0, m2l=2.0 * np.where(tri.hull_top, yi, yo))
        tri = _with_inc(tri, inc0, y_in=yi, y_out=yo)
    if p.ndim != 2 or p.shape[1] != 2:
        raise InputError(f"positions must have shape (N, 2), got {p.shape}")
    inc = tri._inc
    if inc is not None and p.shape[0] != inc.ref_x.shape[0]:
        raise InputError(
            f"positions have shape {p.shape}, the triangulation has {inc.ref_x.shape[0]} grains"
        )
    if p.shape[0] > 0 and (p[:, 1].max() >= tri.y_in or p[:, 1].min() <= tri.y_out):
        return _fallback(p, tri, "line")
    return _repair(tri, p, second_pass=False)


def _repair(
    tri: PeriodicTriangulation, p: np.ndarray, second_pass: bool
) -> tuple[PeriodicTriangulation, int]:
    """:func:`repair` after the input checks (``second_pass``: after boundary insertions)."""
    lx = tri.lx
    inc = tri._inc
    x = p[:, 0]
    y = p[:, 1]
    px = x + TIE_BREAK_SHEAR * y
    if inc is None:
        inc = _lazy_inc(tri, x)
        if inc is None:
            return _fallback(p, tri, "no_cache")
        wrapped = True  # the reference x is unknown: recompute the shifts by minimum image
    else:
        wrapped = bool(np.abs(x - inc.ref_x).max() > 0.5 * lx)
        if wrapped:
            inc = _make_inc(
                lx, tri.y_in, tri.y_out, tri.edge_quad, tri.hull, tri.hull_top,
                tri.hull_prev, tri.hull_next, x, inc.s4,
            )  # fmt: skip
    ok, bad_q, inv_q, bad_h, inv_h = _certify(px, y, inc)
    if not ok:
        return _fallback(p, tri, "boundary_inverted")
    tol = -INCIRCLE_RTOL * inc.s4
    y2 = (2.0 * tri.y_out, 2.0 * tri.y_in)  # indexed by the top flag
    if inv_h.size:
        # a boundary pore (a, b, k) inverted: k crossed its boundary edge towards the line, so
        # it joins the chain there (the pore goes); then everything is re-tested
        if second_pass:
            return _fallback(p, tri, "boundary_inverted")
        fl = _Flipper(tri)
        fl.build_chains()
        for e in tri.hull[inv_h].tolist():
            a, b, k = fl.quad[e, :3].tolist()
            if e in fl.free_e or _hull_det(px, y, lx, a, b, y2[fl.top[e]], k) >= tol:
                return _fallback(p, tri, "boundary_inverted")
            if fl.insert(e) is None:
                return _fallback(p, tri, "nonlocal")
        res = _finish(tri, fl, inc, p, px, wrapped, certify=False)
        if isinstance(res, str):
            return _fallback(p, tri, res)
        new, n = _repair(res, p, second_pass=True)
        return new, (n if n == REPAIR_FALLBACK else n + fl.boundary_ops)
    if bad_q.size == 0 and inv_q.size == 0 and bad_h.size == 0:
        if wrapped:
            shifts = _min_image_shifts(x, lx, tri.triangles)
            tris, shifts, tri_edges = _canonical_rotation(tri.triangles, shifts, tri.tri_edges)
            new = _with_inc(
                tri,
                inc,
                triangles=tris,
                shifts=shifts,
                tri_edges=tri_edges,
                edge_shift=_edge_shift_from(x, lx, tri.edges),
            )
            return new, 0
        return _with_inc(tri, replace(inc, ref_x=x.copy())), 0

    # ---- rare path: local changes on copies of the arrays
    fl = _Flipper(tri)
    max_ops = 10 * fl.edges.shape[0] + 100
    # 1. untangle: an inverted pore whose vertex crossed an edge into the neighbouring pore is
    #    fixed by flipping that edge (both new pores positive)
    queue = inv_q.tolist()
    while queue:
        e = queue.pop()
        if fl.edge_tri[e, 1] < 0:
            continue
        a, b, c, d = fl.quad[e].tolist()
        bad_now = _orient_one(px, y, lx, a, b, c) <= 0 or _orient_one(px, y, lx, b, a, d) <= 0
        if not bad_now:
            continue
        if _orient_one(px, y, lx, a, d, c) > 0 and _orient_around(px, y, lx, b, d, b, c) > 0:
            queue.extend(fl.flip(e))
            if fl.count > max_ops:
                return _fallback(p, tri, "max_ops")
    if inv_q.size:
        inc = _make_inc(
            lx, tri.y_in, tri.y_out, fl.quad, tri.hull, tri.hull_top,
            tri.hull_prev, tri.hull_next, x, inc.s4,
        )  # fmt: skip
        ok, bad_q, inv_q, bad_h, inv_h = _certify(px, y, inc)
        if not ok or inv_h.size:
            return _fallback(p, tri, "boundary_inverted")
        if inv_q.size:
            return _fallback(p, tri, "inverted")
    # 2. Lawson: fix every edge failing its local Delaunay test, re-test the neighbourhood
    #    (interior edges in a compiled loop; it hands boundary edges back to this one)
    initial = np.concatenate((bad_q, tri.hull[bad_h])).astype(np.int64)
    stack = np.empty(max(_LAWSON_STACK, 2 * initial.size), dtype=np.int64)
    stack[: initial.size] = initial
    top = initial.size
    log = np.empty((_LAWSON_LOG, 7), dtype=np.int64)
    free = fl.free_edge_mask()
    while True:
        top, status, nlog = _lawson_kernel(
            stack, top, px, y, lx, tol, fl.tris, fl.tri_edges, fl.edges, fl.edge_tri, fl.quad,
            free, max_ops - fl.count - fl.boundary_ops, log,
        )  # fmt: skip
        fl.record_flips(log[:nlog])
        if status == _LAWSON_DONE:
            break
        if status == _LAWSON_BUDGET:
            return _fallback(p, tri, "max_ops")
        if status == _LAWSON_FULL:
            if top + 4 > stack.size:
                stack = np.concatenate((stack, np.empty_like(stack)))
            continue
        top -= 1  # _LAWSON_HULL: a boundary edge on top
        e = int(stack[top])
        if not fl.chains_built:
            fl.build_chains()
        a, b, k = fl.quad[e, :3].tolist()
        f = fl.top[e]
        if _hull_det(px, y, lx, a, b, y2[f], k) < tol:
            todo = fl.insert(e)
        else:
            pv, nx = fl.neighbours(e)
            if _hull_det(px, y, lx, a, b, y2[f], pv, via_a=True) < tol:
                todo = fl.remove(fl.end[(a, f)], e, px, y, lx)
            elif _hull_det(px, y, lx, a, b, y2[f], nx) < tol:
                todo = fl.remove(e, fl.start[(b, f)], px, y, lx)
            else:
                continue
        if todo is None:
            return _fallback(p, tri, "nonlocal")
        if top + len(todo) > stack.size:
            stack = np.concatenate((stack, np.empty_like(stack)))
        stack[top : top + len(todo)] = todo
        top += len(todo)
        free = fl.free_edge_mask()  # a boundary change frees or takes edge rows
        if fl.count + fl.boundary_ops > max_ops:
            return _fallback(p, tri, "max_ops")
    n_changes = fl.count + fl.boundary_ops

    res = _finish(tri, fl, inc, p, px, wrapped, certify=True)
    if isinstance(res, str):
        return _fallback(p, tri, res)
    return res, n_changes


def _finish(
    tri: PeriodicTriangulation,
    fl: _Flipper,
    inc: _IncState,
    p: np.ndarray,
    px: np.ndarray,
    wrapped: bool,
    certify: bool,
) -> PeriodicTriangulation | str:
    """The triangulation after the local changes of ``fl`` (or the reason to fall back).

    Compacts the arrays after boundary changes, recomputes the chains, the shifts of the
    changed pores and edges and the test cache, and (``certify``) re-tests only the quads that
    changed: the others passed before, at the same positions.
    """
    lx = tri.lx
    x, y = p[:, 0], p[:, 1]
    changes = {}
    if fl.boundary_ops:
        fl.compact()
        nt, ne = fl.tris.shape[0], fl.edges.shape[0]
        if x.shape[0] - ne + nt != 0:
            return "certify"
        hull = np.flatnonzero(fl.edge_tri[:, 1] < 0)
        top = np.array([fl.top[e] for e in hull.tolist()], dtype=bool)
        try:
            prev, nxt = _chain_neighbours(fl.quad[hull, 0], fl.quad[hull, 1], top, x.shape[0])
        except InputError:
            return "nonlocal"
        chains = (top, prev, nxt, tri.y_in, tri.y_out)
        changes.update(
            interior=np.flatnonzero(fl.edge_tri[:, 1] >= 0),
            hull=hull,
            hull_top=top,
            hull_prev=prev,
            hull_next=nxt,
        )
    else:
        hull, chains = tri.hull, None
    te = np.fromiter(fl.touched_edges, dtype=np.int64)
    tt = np.fromiter(fl.touched_tris, dtype=np.int64)
    inc, cols = _patch_inc(inc, fl.quad, te, x, lx, hull, chains)
    if certify and cols.size and not _certify_cols(px, y, inc, cols):
        return "certify"
    xc = np.ascontiguousarray(x)
    if te.size and _widest_edge(xc, fl.edges, te, float(lx)) >= MAX_EDGE_DX_FRACTION * lx:
        return "edge_dx"
    tris, tri_edges = fl.tris, fl.tri_edges
    if wrapped:
        shifts = _min_image_shifts(x, lx, tris)
        tris, shifts, tri_edges = _canonical_rotation(tris, shifts, tri_edges)
        edge_shift = _edge_shift_from(x, lx, fl.edges)
    else:
        shifts = _resized(tri.shifts, tris.shape[0])
        _rotate_changed(tris, shifts, tri_edges, tt, xc, float(lx))
        edge_shift = _resized(tri.edge_shift, fl.edges.shape[0])
        _edge_shifts_of(edge_shift, fl.edges, te, xc, float(lx))
    return _with_inc(
        tri,
        inc,
        triangles=tris,
        shifts=shifts,
        tri_edges=tri_edges,
        edges=fl.edges,
        edge_shift=edge_shift,
        edge_triangles=fl.edge_tri,
        edge_quad=fl.quad,
        **changes,
    )


def _resized(a: np.ndarray, n: int) -> np.ndarray:
    """Copy of ``a`` with n rows (truncated, or padded with zeros; the caller fills them)."""
    if a.shape[0] >= n:
        return a[:n].copy()
    return np.concatenate([a, np.zeros((n - a.shape[0],) + a.shape[1:], dtype=a.dtype)])


def topology_key(tri: PeriodicTriangulation) -> frozenset:
    """Canonical, order-independent description of the triangles (grains and shifts).

    Two triangulations of the same positions have equal keys iff they have the same periodic
    triangles (hence the same edges and shifts).
    """
    tris, shifts, _ = _canonical_rotation(tri.triangles, tri.shifts)
    arr = np.column_stack([tris, shifts[:, 1:]])
    return frozenset(map(tuple, arr.tolist()))


__all__ = [
    "INCIRCLE_RTOL",
    "MAX_EDGE_DX_FRACTION",
    "FALLBACK_COUNTS",
    "REPAIR_FALLBACK",
    "TIE_BREAK_SHEAR",
    "PeriodicTriangulation",
    "repair",
    "topology_key",
    "triangulate",
]
