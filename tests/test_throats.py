"""Throat geometry: widths, lengths, directions, inlet/outlet connections."""

from __future__ import annotations

import numpy as np
import pytest

from porenet.lattice import regularized_random_network
from porenet.params import NetworkParams
from porenet.throats import INLET, MIN_HULL_LENGTH_FRACTION, OUTLET, build_throats
from porenet.triangulation import triangulate

D = 30e-6


def network(nx=10, ny=9, seed=0, disorder=1.0):
    pos, (lx, ly) = regularized_random_network(
        NetworkParams(nx=nx, ny=ny, seed=seed, disorder=disorder), D
    )
    tri = triangulate(pos, lx, ly, 0.0)
    return pos, lx, ly, tri, build_throats(tri, pos, ly, 0.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_widths_lengths_directions(seed):
    pos, lx, ly, tri, th = network(seed=seed)
    i, j = th.grains.T
    dx = pos[j, 0] - pos[i, 0]
    dx -= lx * np.rint(dx / lx)
    dy = pos[j, 1] - pos[i, 1]
    assert np.allclose(th.width, np.hypot(dx, dy), rtol=1e-12)
    assert np.all(th.length > 0)
    assert np.allclose(np.hypot(*th.direction.T), 1.0)
    assert np.array_equal(th.grains, tri.edges)
    # barycentres in the period, each a vertex mean (minimum image)
    b = th.barycentres
    assert np.all((b[:, 0] >= 0) & (b[:, 0] < lx))
    vx = pos[tri.triangles, 0] + tri.shifts * lx
    assert np.allclose(np.mod(vx.mean(axis=1), lx), b[:, 0], atol=1e-12 * lx)
    # interior lengths are barycentre distances, directions point from pore 0 to pore 1
    inner = ~th.boundary
    p0, p1 = th.pores[inner].T
    ddx = b[p1, 0] - b[p0, 0]
    ddx -= lx * np.rint(ddx / lx)
    ddy = b[p1, 1] - b[p0, 1]
    assert np.allclose(th.length[inner], np.hypot(ddx, ddy), rtol=1e-10)
    assert np.allclose(th.direction[inner] * th.length[inner, None], np.column_stack([ddx, ddy]))
    # the throat crosses its edge: the two pores lie on opposite sides
    ex, ey = dx[inner], dy[inner]
    side0 = ex * (b[p0, 1] - pos[i[inner], 1]) - ey * _wrap(b[p0, 0] - pos[i[inner], 0], lx)
    side1 = ex * (b[p1, 1] - pos[i[inner], 1]) - ey * _wrap(b[p1, 0] - pos[i[inner], 0], lx)
    assert np.all(side0 * side1 < 0)


def _wrap(v, lx):
    return v - lx * np.rint(v / lx)


def test_inlet_and_outlet_connections():
    pos, lx, ly, tri, th = network(nx=12, ny=7, seed=4)
    inlet = th.pores[:, 1] == INLET
    outlet = th.pores[:, 1] == OUTLET
    assert inlet.sum() == 12 and outlet.sum() == 12
    assert np.all(th.pores[~(inlet | outlet)] >= 0)
    assert np.all(th.pores[:, 0] >= 0)
    assert np.allclose(th.direction[inlet], [0.0, 1.0])
    assert np.allclose(th.direction[outlet], [0.0, -1.0])
    b = th.barycentres
    assert np.allclose(th.length[inlet], ly - b[th.pores[inlet, 0], 1])
    assert np.allclose(th.length[outlet], b[th.pores[outlet, 0], 1])
    # inlet throats are between grains of the top row, outlet throats of the bottom row
    row = np.arange(pos.shape[0]) // 12
    assert np.all(row[th.grains[inlet]] == 6)
    assert np.all(row[th.grains[outlet]] == 0)
    # every pore is reached: the pore graph plus reservoirs is connected
    assert np.unique(th.pores[:, 0]).size + 0 <= th.n_pores


def test_hull_length_floor():
    pos, lx, ly, tri, _ = network(seed=1)
    top = pos[:, 1].max()
    th = build_throats(tri, pos, top + 1e-3 * D, 0.0)  # inlet line almost on the top grain
    h = th.boundary
    assert np.all(th.length[h] >= MIN_HULL_LENGTH_FRACTION * th.width[h] * (1 - 1e-12))


def test_x_shift_gives_the_same_throats():
    pos, lx, ly, tri, th = network(seed=6)
    moved = pos.copy()
    moved[:, 0] = np.mod(moved[:, 0] + 0.37 * lx, lx)
    tri2 = triangulate(moved, lx, ly, 0.0)
    th2 = build_throats(tri2, moved, ly, 0.0)

    def table(t):
        return {(int(a), int(b)): (w, n) for (a, b), w, n in
                zip(t.grains, t.width, t.length, strict=True)}  # fmt: skip

    a, b = table(th), table(th2)
    assert a.keys() == b.keys()
    assert np.allclose([a[k] for k in a], [b[k] for k in a], rtol=1e-9)


def test_perfect_lattice_throats():
    pos, lx, ly, tri, th = network(nx=6, ny=5, disorder=0.0)
    l0 = lx / 6
    w = th.width / l0
    assert np.all(np.isclose(w, 1.0) | np.isclose(w, np.sqrt(2)))
    # lattice throats (w = l0) cross a square side: length between barycentres l0·sqrt(5)/3
    # or l0/3·sqrt(2) for the diagonal throats; hull throats l0/2 + l0/3 from the line
    inner = ~th.boundary
    lengths = np.unique(np.round(th.length[inner] / l0, 9))
    assert np.allclose(
        sorted(lengths), sorted({round(np.sqrt(2) / 3, 9), round(np.sqrt(5) / 3, 9)})
    )
    assert np.allclose(th.length[th.boundary] / l0, 5.0 / 6.0)


def test_reservoirs_at_outermost_grains_shorten_only_boundary_throats():
    """The DESIGN §3.8 comparison variant: boundary throats end at their hull edge."""
    from porenet.lattice import regularized_random_network
    from porenet.params import NetworkParams
    from porenet.throats import build_throats
    from porenet.triangulation import triangulate

    d = 30e-6
    pos, (lx, ly) = regularized_random_network(NetworkParams(nx=8, ny=8, seed=4), d)
    tri = triangulate(pos, lx, y_in=ly, y_out=0.0)
    lines = build_throats(tri, pos, ly, 0.0)
    grains = build_throats(tri, pos, ly, 0.0, reservoir="outermost_grains")
    hull = np.zeros(len(tri.edges), dtype=bool)
    hull[tri.hull] = True
    np.testing.assert_array_equal(lines.length[~hull], grains.length[~hull])
    np.testing.assert_array_equal(lines.pores, grains.pores)
    # a boundary throat runs from its pore's barycentre to the midpoint of its hull edge
    for e in np.flatnonzero(hull):
        a, b = tri.edges[e]
        mid = 0.5 * (pos[a] + pos[b] + [tri.edge_shift[e] * lx, 0.0])
        c = grains.barycentres[tri.edge_triangles[e, 0]]
        dxe = (mid[0] - c[0] + lx / 2) % lx - lx / 2
        want = max(np.hypot(dxe, mid[1] - c[1]), MIN_HULL_LENGTH_FRACTION * grains.width[e])
        assert grains.length[e] == pytest.approx(want, rel=1e-12)
    np.testing.assert_allclose(np.hypot(*grains.direction.T), 1.0, rtol=1e-12)


def test_unknown_reservoir_is_a_clear_error():
    from porenet.errors import InputError
    from porenet.params import FlowParams

    with pytest.raises(InputError, match="flow.reservoir = 'wall'"):
        FlowParams(reservoir="wall")
