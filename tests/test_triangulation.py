"""Periodic-strip Delaunay triangulation: full path, incremental repair, invariants."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from porenet.errors import InputError
from porenet.lattice import regularized_random_network
from porenet.params import NetworkParams
from porenet.triangulation import (
    FALLBACK_COUNTS,
    REPAIR_FALLBACK,
    PeriodicTriangulation,
    repair,
    topology_key,
    triangulate,
)

D = 30e-6


def rrn(nx=10, ny=10, seed=0, disorder=1.0, porosity=0.71):
    pos, (lx, ly) = regularized_random_network(
        NetworkParams(nx=nx, ny=ny, seed=seed, disorder=disorder, porosity=porosity), D
    )
    return pos, lx, ly


def vertex_coords(tri: PeriodicTriangulation, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return pos[tri.triangles, 0] + tri.shifts * tri.lx, pos[tri.triangles, 1]


def check_invariants(tri: PeriodicTriangulation, pos: np.ndarray) -> None:
    n = pos.shape[0]
    t, e = tri.triangles.shape[0], tri.edges.shape[0]
    # each periodic simplex once, canonical form
    assert len(topology_key(tri)) == t
    assert np.all(tri.shifts[:, 0] == 0)
    assert np.all(tri.triangles[:, 0] == tri.triangles.min(axis=1))
    # Euler on the periodic strip (annulus) and edge/face incidence
    assert n - e + t == 0
    hull = tri.edge_triangles[:, 1] < 0
    assert 3 * t == 2 * e - hull.sum()
    assert np.array_equal(np.flatnonzero(hull), tri.hull)
    # each boundary chain is a closed cycle through distinct grains
    for flag in (True, False):
        h = tri.hull[tri.hull_top == flag]
        assert h.size > 0
        ends = tri.edge_quad[h, :2]
        assert np.unique(ends[:, 0]).size == h.size == np.unique(ends[:, 1]).size
        assert set(ends[:, 0]) == set(ends[:, 1])
    # edges: i < j, unique, every grain has >= 2 neighbours
    assert np.all(tri.edges[:, 0] < tri.edges[:, 1])
    keys = set(map(tuple, np.column_stack([tri.edges, tri.edge_shift]).tolist()))
    assert len(keys) == e
    deg = np.bincount(tri.edges.ravel(), minlength=n)
    assert deg.min() >= 2
    # counter-clockwise with positive area
    vx, vy = vertex_coords(tri, pos)
    area = 0.5 * (
        (vx[:, 1] - vx[:, 0]) * (vy[:, 2] - vy[:, 0])
        - (vy[:, 1] - vy[:, 0]) * (vx[:, 2] - vx[:, 0])
    )
    assert area.min() > 0
    # the triangles tile one period of the strip between the boundary chains
    assert area.sum() < tri.lx * (tri.y_in - tri.y_out)
    # edge_triangles / tri_edges consistent
    for k in range(3):
        eid = tri.tri_edges[:, k]
        rows = np.arange(t)
        assert np.all((tri.edge_triangles[eid, 0] == rows) | (tri.edge_triangles[eid, 1] == rows))


def brute_force_empty_circles(tri: PeriodicTriangulation, pos: np.ndarray) -> None:
    """No grain, periodic image or mirror image (across the lines) inside any circumcircle."""
    lx = tri.lx
    xs = np.concatenate([pos[:, 0] + s * lx for s in (-1, 0, 1)])
    ys = np.tile(pos[:, 1], 3)
    cloud = np.column_stack(
        [
            np.concatenate([xs, xs, xs]),
            np.concatenate([ys, 2 * tri.y_in - ys, 2 * tri.y_out - ys]),
        ]
    )
    vx, vy = vertex_coords(tri, pos)
    for t in range(tri.triangles.shape[0]):
        a = np.array([vx[t, 0], vy[t, 0]])
        b = np.array([vx[t, 1], vy[t, 1]]) - a
        c = np.array([vx[t, 2], vy[t, 2]]) - a
        dd = 2 * (b[0] * c[1] - b[1] * c[0])
        u = np.array(
            [
                (c[1] * b @ b - b[1] * c @ c) / dd,
                (b[0] * c @ c - c[0] * b @ b) / dd,
            ]
        )
        r = np.hypot(*u)
        dist = np.hypot(*(cloud - (a + u)).T)
        assert dist.min() >= r * (1 - 1e-6), f"triangle {t} is not Delaunay"


def test_perfect_square_lattice():
    nx, ny = 6, 5
    pos, lx, ly = rrn(nx, ny, disorder=0.0)
    tri = triangulate(pos, lx, ly, 0.0)
    check_invariants(tri, pos)
    assert tri.triangles.shape[0] == 2 * nx * (ny - 1)
    assert tri.edges.shape[0] == nx * ny + 2 * nx * (ny - 1)
    assert tri.hull.size == 2 * nx
    assert tri.hull_top.sum() == nx
    # ties broken the same way everywhere: every diagonal runs bottom-right -> top-left
    l0 = lx / nx
    dx = pos[tri.edges[:, 1], 0] + tri.edge_shift * lx - pos[tri.edges[:, 0], 0]
    dy = pos[tri.edges[:, 1], 1] - pos[tri.edges[:, 0], 1]
    lengths = np.hypot(dx, dy) / l0
    diag = np.isclose(lengths, np.sqrt(2))
    assert np.allclose(lengths[~diag], 1.0)
    assert diag.sum() == nx * (ny - 1)
    assert np.all(np.sign(dx[diag]) == -np.sign(dy[diag]))
    brute_force_empty_circles(tri, pos)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("porosity", [0.57, 0.80])
def test_random_network_invariants_and_delaunay(seed, porosity):
    pos, lx, ly = rrn(9, 8, seed=seed, porosity=porosity)
    tri = triangulate(pos, lx, ly, 0.0)
    check_invariants(tri, pos)
    brute_force_empty_circles(tri, pos)


def test_hull_follows_the_grains_not_the_convex_hull():
    """Boundary edges join neighbouring grains of the outer rows (no lx-long bridges)."""
    pos, lx, ly = rrn(12, 6, seed=5)
    tri = triangulate(pos, lx, ly, 0.0)
    h = tri.hull
    dx = pos[tri.edges[h, 1], 0] + tri.edge_shift[h] * lx - pos[tri.edges[h, 0], 0]
    assert np.abs(dx).max() < 2.0 * lx / 12
    assert tri.hull_top.sum() == 12 and (~tri.hull_top).sum() == 12  # the top and bottom rows


@pytest.mark.parametrize("offset", [0.123, 0.5, 0.999])
def test_x_shift_gives_the_same_triangulation(offset):
    pos, lx, ly = rrn(8, 8, seed=7)
    tri = triangulate(pos, lx, ly, 0.0)
    moved = pos.copy()
    moved[:, 0] = np.mod(moved[:, 0] + offset * lx, lx)
    tri2 = triangulate(moved, lx, ly, 0.0)

    def pairs(t, p):
        dx = p[t.edges[:, 1], 0] + t.edge_shift * lx - p[t.edges[:, 0], 0]
        dy = p[t.edges[:, 1], 1] - p[t.edges[:, 0], 1]
        return {(int(i), int(j)): w for (i, j), w in zip(t.edges, np.hypot(dx, dy), strict=True)}

    a, b = pairs(tri, pos), pairs(tri2, moved)
    assert a.keys() == b.keys()
    assert np.allclose([a[k] for k in a], [b[k] for k in a], rtol=1e-12)


def test_unwrapped_positions_are_accepted():
    pos, lx, ly = rrn(6, 6, seed=1)
    moved = pos.copy()
    moved[::3, 0] += 2 * lx
    moved[1::3, 0] -= lx
    tri = triangulate(moved, lx, ly, 0.0)
    check_invariants(tri, moved)
    assert len(topology_key(tri)) == len(topology_key(triangulate(pos, lx, ly, 0.0)))


def test_topology_key_ignores_triangle_order():
    pos, lx, ly = rrn(6, 6, seed=4)
    tri = triangulate(pos, lx, ly, 0.0)
    perm = np.random.default_rng(0).permutation(tri.triangles.shape[0])
    rot = PeriodicTriangulation(
        lx=lx,
        triangles=np.roll(tri.triangles[perm], 1, axis=1),
        shifts=np.roll(tri.shifts[perm], 1, axis=1) + 3,
        edges=tri.edges,
        edge_shift=tri.edge_shift,
        edge_triangles=tri.edge_triangles,
    )
    assert topology_key(rot) == topology_key(tri)


def test_default_lines_and_bad_input():
    pos, lx, ly = rrn(5, 5, seed=2)
    tri = triangulate(pos, lx)
    assert tri.y_in > pos[:, 1].max() and tri.y_out < pos[:, 1].min()
    check_invariants(tri, pos)
    with pytest.raises(InputError, match="strictly between"):
        triangulate(pos, lx, y_in=pos[:, 1].max(), y_out=0.0)
    with pytest.raises(InputError, match="shape"):
        triangulate(pos[:, :1], lx)
    with pytest.raises(InputError, match="lx"):
        triangulate(pos, -1.0)
    with pytest.raises(InputError, match="non-finite"):
        triangulate(np.full((4, 2), np.nan), lx)


def test_repair_without_motion_is_a_no_op():
    pos, lx, ly = rrn(10, 10, seed=3)
    tri = triangulate(pos, lx, ly, 0.0)
    tri2, n = repair(tri, pos)
    assert n == 0 and topology_key(tri2) == topology_key(tri)


def test_repair_follows_x_wrapping():
    pos, lx, ly = rrn(8, 8, seed=3)
    tri = triangulate(pos, lx, ly, 0.0)
    moved = pos.copy()
    moved[:, 0] = np.mod(moved[:, 0] + 0.3 * lx, lx)  # many grains wrap
    tri2, n = repair(tri, moved)
    assert n == 0
    ref = triangulate(moved, lx, ly, 0.0)
    assert topology_key(tri2) == topology_key(ref)
    assert np.array_equal(tri2.edge_shift[np.lexsort(tri2.edges.T)],
                          ref.edge_shift[np.lexsort(ref.edges.T)])  # fmt: skip


def edge_key(tri: PeriodicTriangulation) -> set:
    return set(map(tuple, np.column_stack([tri.edges, tri.edge_shift]).tolist()))


def random_run(seed: int, steps: int, amplitude: float, nx: int = 10) -> tuple[int, int]:
    """Random small displacements; repair must equal triangulate at every step."""
    pos, lx, ly = rrn(nx, nx, seed=seed)
    l0 = lx / nx
    rng = np.random.default_rng(seed + 1000)
    lo, hi = 0.5 * D, ly - 0.5 * D
    tri = triangulate(pos, lx, ly, 0.0)
    flips = fallbacks = 0
    for _ in range(steps):
        pos = pos + rng.normal(0.0, amplitude * l0, pos.shape)
        pos[:, 0] = np.mod(pos[:, 0], lx)
        pos[:, 1] = np.where(pos[:, 1] < lo, 2 * lo - pos[:, 1], pos[:, 1])
        pos[:, 1] = np.where(pos[:, 1] > hi, 2 * hi - pos[:, 1], pos[:, 1])
        tri, n = repair(tri, pos)
        ref = triangulate(pos, lx, ly, 0.0)
        assert topology_key(tri) == topology_key(ref)
        assert edge_key(tri) == edge_key(ref)
        if n == REPAIR_FALLBACK:
            fallbacks += 1
        else:
            flips += n
    check_invariants(tri, pos)
    return flips, fallbacks


def test_repair_equals_full_over_a_long_run():
    flips, fallbacks = random_run(seed=1, steps=300, amplitude=0.01)
    assert flips > 100  # the run does exercise the flips
    assert fallbacks <= 5


def test_repair_with_a_tiny_stack_and_flip_log_gives_the_same_triangulation(monkeypatch):
    """The compiled Lawson loop hands back a full stack (grown) and a full flip log (drained)
    and is called again: with capacities 1 and 1 every step takes those paths, and the result
    is the same, array for array, as with the default capacities."""
    import porenet.triangulation as triangulation

    def run() -> list:
        pos, lx, ly = rrn(10, 10, seed=5)
        rng = np.random.default_rng(7)
        tri, out = triangulate(pos, lx, ly, 0.0), []
        for _ in range(40):
            pos = pos + rng.normal(0.0, 0.01 * lx / 10, pos.shape)
            pos[:, 0] = np.mod(pos[:, 0], lx)
            tri, n = repair(tri, pos)
            out.append((n, tri.triangles.copy(), tri.edges.copy(), tri.edge_quad.copy()))
        return out

    reference = run()
    monkeypatch.setattr(triangulation, "_LAWSON_STACK", 1)
    monkeypatch.setattr(triangulation, "_LAWSON_LOG", 1)
    small = run()
    assert sum(n for n, *_ in reference) > 40  # flips happen
    for a, b in zip(reference, small, strict=True):
        assert a[0] == b[0]
        for x, y in zip(a[1:], b[1:], strict=True):
            np.testing.assert_array_equal(x, y)


def test_repair_with_large_steps_falls_back_and_stays_correct():
    FALLBACK_COUNTS.clear()
    flips, fallbacks = random_run(seed=2, steps=60, amplitude=0.1)
    assert fallbacks > 0 and flips > 0
    assert sum(FALLBACK_COUNTS.values()) == fallbacks  # every fallback is counted, by reason


@settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000))
def test_repair_equals_full_random_seeds(seed):
    random_run(seed=seed, steps=60, amplitude=0.02, nx=8)


def from_fields(tri: PeriodicTriangulation) -> PeriodicTriangulation:
    """Rebuilt from its dataclass fields, as a checkpoint does (no incremental cache)."""
    import dataclasses

    return PeriodicTriangulation(
        **{f.name: np.array(getattr(tri, f.name)) for f in dataclasses.fields(tri)}
    )


def resting_run(
    seed: int, steps: int, nx: int = 10, porosity: float = 0.71, drift: float = 0.01
) -> dict:
    """Grains pushed onto the walls y = y_out + d/2 and y = y_in − d/2 (clamped there exactly,
    as the contact step does, so many are collinear on a wall) and sliding along them, with
    random jitter; repair must equal triangulate at every step."""
    pos, lx, ly = rrn(nx, nx, seed=seed, porosity=porosity)
    l0 = lx / nx
    rng = np.random.default_rng(seed + 2000)
    lo, hi = 0.5 * D, ly - 0.5 * D
    tri = triangulate(pos, lx, ly, 0.0)
    # the outer rows move to their wall (the lower 30 % sinks, the upper 30 % rises), each
    # grain at its own speed so that the rows mix there; every 80 steps they turn back
    y = pos[:, 1] / ly
    side = ((y > 0.7).astype(float) - (y < 0.3)) * rng.uniform(0.3, 2.0, pos.shape[0])
    stats = {"changes": 0, "fallbacks": 0, "hull_changes": 0, "on_walls": 0}
    hull_before = edge_key_hull(tri)
    for step in range(steps):
        dpos = rng.normal(0.0, 0.3 * drift * l0, pos.shape)
        dpos[:, 1] += side * drift * l0
        on_wall = (pos[:, 1] == lo) | (pos[:, 1] == hi)
        dpos[on_wall, 0] += drift * l0 * np.sign(np.sin(step / 25.0))  # slide along the wall
        pos = pos + dpos
        pos[:, 0] = np.mod(pos[:, 0], lx)
        pos[:, 1] = np.clip(pos[:, 1], lo, hi)
        if step % 80 == 79:
            side = -side  # and back, so that grains also leave the walls
        if step % 50 == 25:
            tri = from_fields(tri)  # checkpoint round trip
        tri, n = repair(tri, pos)
        ref = triangulate(pos, lx, ly, 0.0)
        assert topology_key(tri) == topology_key(ref), f"step {step}"
        assert edge_key(tri) == edge_key(ref), f"step {step}"
        hull_now = edge_key_hull(tri)
        assert hull_now == edge_key_hull(ref)
        stats["hull_changes"] += len(hull_now ^ hull_before)
        hull_before = hull_now
        if n == REPAIR_FALLBACK:
            stats["fallbacks"] += 1
        else:
            stats["changes"] += n
        stats["on_walls"] = max(
            stats["on_walls"], int(((pos[:, 1] == lo) | (pos[:, 1] == hi)).sum())
        )
    check_invariants(tri, pos)
    brute_force_empty_circles(tri, pos)
    return stats


def edge_key_hull(tri: PeriodicTriangulation) -> set:
    h = tri.hull
    return set(
        zip(tri.edges[h, 0].tolist(), tri.edges[h, 1].tolist(), tri.hull_top.tolist(), strict=True)
    )


@pytest.mark.parametrize("porosity", [0.57, 0.71])
def test_repair_with_grains_resting_on_the_walls(porosity):
    """Boundary chains change every few steps (grains reaching, sliding along and leaving the
    walls): handled locally, identical to the full triangulation, without fallbacks."""
    stats = resting_run(seed=4, steps=320, nx=12, porosity=porosity)
    assert stats["on_walls"] >= 20  # many grains exactly on a wall at once (collinear)
    assert stats["hull_changes"] >= 100  # the chains did change, often
    assert stats["fallbacks"] == 0


@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), drift=st.sampled_from([0.005, 0.02, 0.05]))
def test_repair_with_grains_on_the_walls_random_seeds(seed, drift):
    resting_run(seed=seed, steps=100, nx=8, drift=drift)


@pytest.mark.parametrize("top", [False, True])
def test_grain_jumping_across_a_boundary_edge_joins_the_chain(top):
    """A boundary pore inverted by its third vertex crossing the boundary edge (a large step):
    the grain joins the chain locally, without a fallback."""
    pos, lx, ly = rrn(12, 12, seed=6)
    tri = triangulate(pos, lx, ly, 0.0)
    fails = 0
    for h in tri.hull[tri.hull_top == top][:4]:
        a, b, k = tri.edge_quad[h, :3]
        moved = pos.copy()
        xb = pos[a, 0] + np.remainder(pos[b, 0] - pos[a, 0] + 0.5 * lx, lx) - 0.5 * lx
        ya, yb = pos[a, 1], pos[b, 1]
        y_edge = 0.5 * (ya + yb)
        wall = ly - 0.5 * D if top else 0.5 * D
        moved[k] = (np.mod(0.5 * (pos[a, 0] + xb), lx), 0.5 * (y_edge + wall))
        new, n = repair(tri, moved)
        ref = triangulate(moved, lx, ly, 0.0)
        assert topology_key(new) == topology_key(ref)
        assert edge_key_hull(new) == edge_key_hull(ref)
        fails += n == REPAIR_FALLBACK
        check_invariants(new, moved)
    assert fails == 0


def test_perfect_lattice_with_rows_sliding_on_the_walls():
    """Outer rows exactly on the walls (collinear), sliding along them across the lattice:
    rectangles of grains (cocircular) recur whenever a row is aligned, and every decision of
    the repair matches the full triangulation."""
    nx = 8
    pos, lx, ly = rrn(nx, 6, disorder=0.0)
    l0 = lx / nx
    bottom = pos[:, 1] == pos[:, 1].min()
    top = pos[:, 1] == pos[:, 1].max()
    pos[bottom, 1] = 0.5 * D
    pos[top, 1] = ly - 0.5 * D
    tri = triangulate(pos, lx, ly, 0.0)
    check_invariants(tri, pos)
    brute_force_empty_circles(tri, pos)
    for step in range(60):
        pos[bottom, 0] = np.mod(pos[bottom, 0] + 0.05 * l0, lx)
        pos[top, 0] = np.mod(pos[top, 0] - 0.03 * l0, lx)
        if step == 30:
            pos[bottom, 0] = np.mod(pos[~(bottom | top), 0][:nx], lx)  # exactly aligned again
        tri, n = repair(tri, pos)
        ref = triangulate(pos, lx, ly, 0.0)
        assert n != REPAIR_FALLBACK
        assert topology_key(tri) == topology_key(ref), f"step {step}"
    check_invariants(tri, pos)
    brute_force_empty_circles(tri, pos)


def test_repair_with_moved_lines_and_tiny_systems():
    pos, lx, ly = rrn(8, 8, seed=9)
    tri = triangulate(pos, lx, ly, 0.0)
    tri2, n = repair(tri, pos, y_in=ly + 0.2 * lx / 8, y_out=-0.1 * lx / 8)
    ref = triangulate(pos, lx, ly + 0.2 * lx / 8, -0.1 * lx / 8)
    assert topology_key(tri2) == topology_key(ref) and tri2.y_in == ref.y_in
    # nx = 3: edges span up to about lx/3, the incremental path still applies
    pos, lx, ly = rrn(3, 4, seed=1)
    tri = triangulate(pos, lx, ly, 0.0)
    check_invariants(tri, pos)
    tri2, n = repair(tri, pos)
    assert n == 0 and topology_key(tri2) == topology_key(tri)


@pytest.mark.parametrize("nx", [3, 4])
def test_repair_in_narrow_boxes_equals_full(nx):
    """Edges spanning more than lx/4 (a vertex two edges away can be beyond lx/2): every step
    still equals the full triangulation, and for nx = 4 most steps stay incremental."""
    flips, fallbacks = random_run(seed=2, steps=150, amplitude=0.02, nx=nx)
    assert flips > 10
    if nx == 4:
        assert fallbacks == 0
    stats = resting_run(seed=2, steps=200, nx=nx + 1)
    assert stats["fallbacks"] == 0 and stats["hull_changes"] > 10


def test_a_layer_too_sparse_for_one_strip_is_triangulated_as_torn():
    """Boundary chains that do not close (once an InputError): every boundary edge now opens
    onto the line it faces (tests/test_torn_layer.py has the flow through such layers)."""
    from porenet.triangulation import is_torn

    pos, lx, ly = rrn(3, 3, seed=4, porosity=0.99)
    tri = triangulate(pos, lx, ly, 0.0)
    assert is_torn(tri)
    assert tri.hull.size and set(np.unique(tri.hull_top)) <= {False, True}


def test_rebuilt_from_fields_repairs_like_the_original(tmp_path):
    """A triangulation saved field by field (as checkpoints do) repairs identically."""
    import dataclasses

    pos, lx, ly = rrn(10, 10, seed=8)
    tri = triangulate(pos, lx, ly, 0.0)
    names = [f.name for f in dataclasses.fields(tri)]
    assert all(not n.startswith("_") for n in names)
    np.savez(tmp_path / "tri.npz", **{n: np.asarray(getattr(tri, n)) for n in names})
    data = np.load(tmp_path / "tri.npz")
    back = PeriodicTriangulation(
        **{n: (float(data[n]) if data[n].ndim == 0 else data[n].copy()) for n in names}
    )
    rng = np.random.default_rng(3)
    moved = pos + rng.normal(0.0, 0.01 * lx / 10, pos.shape)
    moved[:, 0] = np.mod(moved[:, 0], lx)
    a, na = repair(tri, moved)
    b, nb = repair(back, moved)
    assert na == nb >= 0
    assert topology_key(a) == topology_key(b) == topology_key(triangulate(moved, lx, ly, 0.0))
    assert edge_key(a) == edge_key(b)


def test_voids_bridged_by_long_edges_keep_the_incremental_path():
    """A late φ = 0.80 layer (40×40 grains, 78000 steps of a paper-preset run): a void near
    the inlet is bridged by edges spanning up to 0.32·lx. Each vertex of a test is placed
    relative to a grain it shares an edge with, so the incremental path stays exact up to
    edges of 0.45·lx (it used to fall back on every step above lx/4)."""
    data = np.load(Path(__file__).parent / "data" / "long_edges_40x40_phi080.npz")
    pos, lx = data["positions"].copy(), float(data["lx"])
    y_in, y_out, d = float(data["y_in"]), float(data["y_out"]), float(data["diameter"])
    tri = triangulate(pos, lx, y_in, y_out)
    x = pos[:, 0]
    span = np.abs(x[tri.edges[:, 1]] + tri.edge_shift * lx - x[tri.edges[:, 0]]).max()
    assert 0.25 * lx < span < 0.45 * lx
    rng = np.random.default_rng(11)
    FALLBACK_COUNTS.clear()
    changes = 0
    for step in range(40):
        pos = pos + rng.normal(0.0, 0.01 * d, pos.shape)
        pos[:, 1] = np.clip(pos[:, 1], y_out + 0.5 * d, y_in - 0.5 * d)
        if step == 20:
            tri = from_fields(tri)  # a checkpoint round trip rebuilds the cache
        tri, n = repair(tri, pos)
        assert n != REPAIR_FALLBACK, dict(FALLBACK_COUNTS)
        changes += n
        ref = triangulate(pos, lx, y_in, y_out)
        assert topology_key(tri) == topology_key(ref), f"step {step}"
        assert edge_key(tri) == edge_key(ref), f"step {step}"
    assert changes > 20 and not FALLBACK_COUNTS
    check_invariants(tri, pos)


@pytest.mark.parametrize("case", ["lattice", "long_edges"])
def test_quad_kernel_equals_the_numpy_reference(case):
    """The compiled in-circle and orientation tests of every quad (interior, hull, mirror and
    synthetic vertices) against their plain-numpy statement, bit for bit."""
    from porenet.triangulation import _quad_tests, _quad_tests_reference

    if case == "lattice":
        pos, lx, ly = rrn(12, 12, seed=4)
        y_in, y_out = ly, 0.0
        tri = triangulate(pos, lx, y_in, y_out)
    else:
        data = np.load(Path(__file__).parent / "data" / "long_edges_40x40_phi080.npz")
        pos, lx = data["positions"].copy(), float(data["lx"])
        tri = triangulate(pos, lx, float(data["y_in"]), float(data["y_out"]))
    tri, _ = repair(tri, pos)  # the incremental cache exists
    inc = tri._inc
    assert inc is not None and inc.msrc.size > 0
    rng = np.random.default_rng(2)
    moved = pos + rng.normal(0.0, 0.05 * D, pos.shape)  # some quads fail, some invert
    for p in (pos, moved):
        got = _quad_tests(p[:, 0], p[:, 1], inc)
        ref = _quad_tests_reference(p[:, 0], p[:, 1], inc)
        for a, b in zip(got, ref, strict=True):
            np.testing.assert_array_equal(a, b)


def test_flip_patch_kernels_equal_their_numpy_statements():
    """The compiled pieces of the flips-only repair finish against the numpy they replaced,
    bit for bit: the incidence patch of changed edges (hull edges among them), the
    certification of chosen columns, and the shifts and canonical rotation of changed pores."""
    from porenet.triangulation import (
        INCIRCLE_RTOL,
        _canonical_rotation,
        _columns_pass,
        _edge_cols,
        _edge_shift_from,
        _edge_shifts_of,
        _min_image_shifts,
        _offsets,
        _patch_flip_columns,
        _quad_tests_reference,
        _rotate_changed,
        _widest_edge,
    )

    pos, lx, ly = rrn(12, 12, seed=5)
    tri = triangulate(pos, lx, ly, 0.0)
    tri, _ = repair(tri, pos)
    inc = tri._inc
    rng = np.random.default_rng(3)
    x = pos[:, 0] + rng.normal(0.0, 0.01 * D, pos.shape[0])
    n, quad, hull = x.shape[0], tri.edge_quad, tri.hull
    te = np.unique(np.r_[rng.choice(quad.shape[0], 30, replace=False), hull[:5]])
    # the numpy statement (the flips-only branch of _patch_inc before it was compiled)
    qidx, off = inc.qidx.copy(), inc.off.copy()
    th = te[quad[te, 3] < 0]
    cols_h = inc.n_edges + np.searchsorted(hull, th)
    qidx[:, te] = _edge_cols(n, quad[te])
    qidx[3, cols_h] = quad[th, 2]
    cols = np.concatenate([te, cols_h])
    off[:, cols] = _offsets(np.concatenate([x, inc.syn_x, x[inc.msrc]]), qidx[:, cols], lx)
    q2, o2 = inc.qidx.copy(), inc.off.copy()
    got = _patch_flip_columns(q2, o2, quad, te, x, inc.syn_x, inc.msrc, hull, inc.n_edges, lx)
    assert th.size >= 5 and np.array_equal(got, cols)
    assert np.array_equal(q2, qidx) and np.array_equal(o2, off)
    # certification of those columns, at positions where some fail and where all pass
    tol = -INCIRCLE_RTOL * inc.s4
    below = inc.n_edges + inc.n_hull
    outcomes = []
    for p in (pos, pos + rng.normal(0.0, 0.08 * D, pos.shape)):
        px, y = p[:, 0] + 0.0, p[:, 1]
        det, o0, o1 = _quad_tests_reference(px, y, inc)
        c = cols
        expected = bool(o0[c].min() > 0.0 and o1[c[c < below]].min() > 0.0 and det[c].min() >= tol)
        found = _columns_pass(
            px, y, inc.syn_x, inc.syn_y, inc.msrc, inc.m2l, inc.qidx, inc.off, c, below, tol
        )
        assert found == expected
        outcomes.append(found)
    assert outcomes == [True, False]  # all pass at the triangulation's own positions
    # shifts and rotation of some pores
    tt = rng.choice(tri.triangles.shape[0], 25, replace=False).astype(np.int64)
    tris, shifts, edges = tri.triangles.copy(), tri.shifts.copy(), tri.tri_edges.copy()
    ref_t, ref_s, ref_e = _canonical_rotation(
        tris[tt][:, [1, 2, 0]], _min_image_shifts(x, lx, tris[tt][:, [1, 2, 0]]),
        edges[tt][:, [1, 2, 0]],
    )  # fmt: skip
    tris[tt], edges[tt] = tris[tt][:, [1, 2, 0]], edges[tt][:, [1, 2, 0]]  # start rotated
    _rotate_changed(tris, shifts, edges, tt, x, lx)
    assert np.array_equal(tris[tt], ref_t) and np.array_equal(shifts[tt], ref_s)
    assert np.array_equal(edges[tt], ref_e)
    assert np.array_equal(np.delete(tris, tt, 0), np.delete(tri.triangles, tt, 0))
    # the changed edges' span (the minimum-image limit) and their shifts
    ee = tri.edges[te]
    span = x[ee[:, 1]] - x[ee[:, 0]]
    span -= lx * np.rint(span / lx)
    assert _widest_edge(x, tri.edges, te, lx) == np.abs(span).max()
    x_nan = x.copy()
    x_nan[tri.edges[te[3], 1]] = np.nan  # numpy's max propagates it, and so must the kernel
    assert np.isnan(_widest_edge(x_nan, tri.edges, te, lx))
    edge_shift = tri.edge_shift.copy()
    expected = edge_shift.copy()
    wrapped = x + lx * rng.integers(-1, 2, x.size)  # images: non-zero shifts
    expected[te] = _edge_shift_from(wrapped, lx, tri.edges[te])
    _edge_shifts_of(edge_shift, tri.edges, te, wrapped, lx)
    assert np.array_equal(edge_shift, expected) and np.abs(expected[te]).max() >= 1


def _classify_reference(det, o0, o1, ne, h, tol):
    """The numpy statement of the certification verdicts (porenet.triangulation._certify
    before its classification was compiled)."""
    empty = np.zeros(0, dtype=np.int64)
    bad_h = inv_h = empty
    if h:
        if o0[ne : ne + h].min() <= 0.0:
            return False, empty, empty, empty, empty
        ok = o1[ne : ne + h]
        if ok.min() <= 0.0:
            inv_h = np.flatnonzero(ok <= 0.0)
        dh = det[ne:]
        if dh.min() < tol:
            bad_h = np.unique(np.flatnonzero(dh < tol) % h)
    di = det[:ne]
    bad = np.flatnonzero(di < tol) if di.min() < tol else empty
    if o0[:ne].min() <= 0.0 or o1[:ne].min() <= 0.0:
        return True, bad, np.flatnonzero((o0[:ne] <= 0.0) | (o1[:ne] <= 0.0)), bad_h, inv_h
    return True, bad, empty, bad_h, inv_h


def test_quad_classification_equals_its_numpy_statement():
    """Failing, inverted and boundary verdicts from the quad tests: the compiled pass against
    the numpy it replaced, on random signs, exact zeros and NaNs in every block."""
    from porenet.triangulation import _classify_quads

    rng = np.random.default_rng(21)
    ne, h = 200, 20
    size = ne + 3 * h
    tol = -1e-3
    for trial in range(400):
        det = rng.normal(1.0, 0.3, size) + rng.choice([0.0, -2.0], size, p=[0.98, 0.02])
        o0 = rng.normal(1.0, 0.3, size) + rng.choice([0.0, -2.0], size, p=[0.995, 0.005])
        o1 = rng.normal(1.0, 0.3, size) + rng.choice([0.0, -2.0], size, p=[0.99, 0.01])
        if trial % 7 == 0:
            o1[rng.integers(0, size)] = 0.0
        if trial % 11 == 0:
            for a in (det, o0, o1):
                a[rng.integers(0, size)] = np.nan
        for hh in (h, 0):
            n_cols = ne + 3 * hh
            got = _classify_quads(det[:n_cols], o0[:n_cols], o1[:n_cols], ne, hh, tol)
            ref = _classify_reference(det[:n_cols], o0[:n_cols], o1[:n_cols], ne, hh, tol)
            assert bool(got[0]) == ref[0]
            for a, b in zip(got[1:], ref[1:], strict=True):
                np.testing.assert_array_equal(a, b)


def test_a_non_manifold_qhull_result_is_a_clear_solver_error():
    """Qhull can return an edge bounding three triangles for extremely elongated boxes
    (4 × 88066 grains, found by the random --set test; such grids are now refused up front);
    should it happen, it is a one-line SolverError (exit status 3 in the CLI), not a
    RuntimeError traceback."""
    from porenet.errors import SolverError
    from porenet.triangulation import _build_topology

    tris = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]], dtype=np.int64)
    with pytest.raises(SolverError, match=r"5 grain centres is degenerate: .* 1 edge\(s\)"):
        _build_topology(tris, np.zeros_like(tris), 5)


def test_compiled_lawson_loop_equals_its_python_reference():
    """_lawson_kernel against _lawson_reference (the Python loop it replaced, with Python's
    round) from the same failing edges after random moves: the same flips in the same order,
    the same arrays bit for bit, and the same boundary edge handed back."""
    from porenet.triangulation import (
        _LAWSON_DONE,
        INCIRCLE_RTOL,
        TIE_BREAK_SHEAR,
        _certify,
        _Flipper,
        _lawson_kernel,
        _lawson_reference,
    )

    checked = flips = hull = 0
    for seed in range(6):
        pos, lx, ly = rrn(12, 12, seed=seed)
        rng = np.random.default_rng(seed)
        tri = triangulate(pos, lx, ly, 0.0)
        for _ in range(25):
            new = pos + rng.normal(0.0, 0.02 * lx / 12, pos.shape)
            new[:, 0] = np.mod(new[:, 0], lx)
            new[:, 1] = np.clip(new[:, 1], 0.6 * D, ly - 0.6 * D)
            inc = tri._inc
            if inc is not None and np.abs(new[:, 0] - inc.ref_x).max() <= 0.5 * lx:
                px = new[:, 0] + TIE_BREAK_SHEAR * new[:, 1]
                y = np.ascontiguousarray(new[:, 1])
                ok, bad_q, inv_q, bad_h, _ = _certify(px, y, inc)
                if ok and inv_q.size == 0 and bad_q.size:
                    tol = -INCIRCLE_RTOL * inc.s4
                    start = np.concatenate((bad_q, tri.hull[bad_h])).astype(np.int64)
                    a, b = _Flipper(tri), _Flipper(tri)
                    stack = np.empty(4 * start.size + 4 * 4096, dtype=np.int64)
                    stack[: start.size] = start
                    log = np.empty((4096, 7), dtype=np.int64)
                    top, status, nlog = _lawson_kernel(
                        stack, start.size, px, y, lx, tol, a.tris, a.tri_edges, a.edges,
                        a.edge_tri, a.quad, np.zeros(a.edges.shape[0], np.bool_), 10**9, log,
                    )  # fmt: skip
                    arrays = (b.tris, b.tri_edges, b.edges, b.edge_tri, b.quad)
                    rstack, rstatus, rlog = _lawson_reference(
                        start.tolist(), px, y, lx, tol, arrays, set()
                    )
                    assert status == rstatus and stack[:top].tolist() == rstack
                    assert log[:nlog].tolist() == [list(r) for r in rlog]
                    for u, v in zip(
                        (a.tris, a.tri_edges, a.edges, a.edge_tri, a.quad), arrays, strict=True
                    ):
                        np.testing.assert_array_equal(u, v)
                    checked += 1
                    flips += nlog
                    hull += status != _LAWSON_DONE
            pos = new
            tri, _ = repair(tri, pos)
    assert checked > 50 and flips > 100 and hull > 0  # both exits are exercised
