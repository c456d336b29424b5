"""The paper's stop rule, the moving lines and their push-back (DESIGN §3.7–3.8).

Hand cases with known answers, the compiled kernels against their plain-numpy references,
and property tests: no rule and no push-back ever leaves an overlap or a line crossing.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from porenet.contacts import NeighbourList, contact_step, move_lines, overlaps
from porenet.contacts.lines import push_from_line, push_from_line_reference
from porenet.contacts.stop import stop_fractions, stop_fractions_reference, touching_count

D = 1.0
LX = 20.0
BOUNDS = (0.0, 20.0)


def fractions(pos, dx, lx=LX, bounds=BOUNDS):
    t, count = stop_fractions(np.asarray(pos, float), np.asarray(dx, float), D, lx, bounds)
    ref = stop_fractions_reference(np.asarray(pos, float), np.asarray(dx, float), D, lx, bounds)
    # equal up to round-off (the compiled code may fuse multiply-adds)
    np.testing.assert_allclose(t, ref, rtol=0, atol=1e-12)
    return t, count


# -- hand cases -------------------------------------------------------------------------------


def test_follower_catching_its_leader_stops_at_exactly_d():
    # leader at rest below, follower above moving down by 0.5: gap 0.2 → t = 0.4
    pos = [[5.0, 5.0], [5.0, 6.2]]
    dx = [[0.0, 0.0], [0.0, -0.5]]
    t, count = fractions(pos, dx)
    assert t[0] == 1.0
    assert t[1] == pytest.approx(0.4, rel=1e-12)
    end = np.asarray(pos) + t[:, None] * np.asarray(dx)
    assert np.linalg.norm(end[1] - end[0]) == pytest.approx(D, rel=1e-12)
    assert count == 1


def test_leader_and_follower_moving_together_both_move_fully():
    # touching, both moving down by the same amount: the leader (downstream) goes first
    pos = [[5.0, 5.0], [5.0, 6.0]]
    dx = [[0.0, -0.3], [0.0, -0.3]]
    t, _ = fractions(pos, dx)
    np.testing.assert_array_equal(t, [1.0, 1.0])


def test_an_oblique_push_into_a_touching_grain_does_not_slide():
    pos = [[5.0, 5.0], [5.0 + np.cos(1.0), 5.0 + np.sin(1.0)]]
    dx = [[0.0, 0.0], [0.2, -0.4]]  # into the contact, with a tangential part
    t, _ = fractions(pos, dx)
    assert t[1] <= 1e-12  # 0, up to the round-off of the touching distance


@pytest.mark.parametrize("move", [[0.4, 0.0], [0.0, 0.4], [-0.3, 0.0]])
def test_tangential_and_receding_moves_are_free(move):
    # grain 1 touches grain 0 from above: moving sideways (tangential) or up (receding) is free
    pos = [[5.0, 5.0], [5.0, 6.0]]
    dx = [[0.0, 0.0], move]
    t, _ = fractions(pos, dx)
    assert t[1] == 1.0


def test_a_pair_across_the_periodic_boundary_meets():
    lx = 10.0
    pos = [[0.2, 5.0], [8.7, 5.0]]  # 1.5 apart through x = 0
    dx = [[0.0, 0.0], [1.0, 0.0]]  # grain 1 moves right, through the boundary, into grain 0
    t, _ = fractions(pos, dx, lx=lx)
    assert t[1] == pytest.approx(0.5, rel=1e-12)


def test_a_grain_stops_at_a_line():
    pos = [[5.0, 0.8], [8.0, 19.2]]
    dx = [[0.0, -0.5], [0.0, 0.5]]  # towards the outlet and the inlet line
    t, _ = fractions(pos, dx)
    np.testing.assert_allclose(t, [0.6, 0.6], rtol=1e-12)


def test_the_inlet_line_pushes_a_column_along_the_flow():
    # a column of touching grains under the inlet; the line overtakes the top one by 0.1
    y = 19.6 - np.arange(4.0)
    pos = np.column_stack([np.full(4, 5.0), y])
    ynew, n = push_from_line(pos, D, LX, BOUNDS, "inlet")
    np.testing.assert_allclose(ynew, y - 0.1, rtol=0, atol=1e-12)
    assert n == 4
    ref, nref = push_from_line_reference(pos, D, LX, BOUNDS, "inlet")
    np.testing.assert_allclose(ynew, ref, rtol=0, atol=1e-12)
    assert nref == n


def test_a_push_is_along_y_only_and_just_far_enough():
    # the grain below sits obliquely: pushed down just to touch, never sideways
    pos = np.array([[5.0, 19.6], [5.6, 19.6 - 0.8]])
    ynew, n = push_from_line(pos, D, LX, BOUNDS, "inlet")
    assert n == 2 and ynew[0] == pytest.approx(19.5)
    assert np.hypot(0.6, ynew[0] - ynew[1]) == pytest.approx(D, rel=1e-12)


def test_the_lines_move_with_the_mean_actual_displacement():
    rng = np.random.default_rng(3)
    pos = _rsa(rng, 60, LX, BOUNDS)
    dx = rng.normal(scale=0.1, size=pos.shape) + [0.0, -0.2]
    t, _ = stop_fractions(pos, dx, D, LX, BOUNDS)
    actual = t[:, None] * dx
    lm = move_lines(pos, actual, D, LX, BOUNDS)
    np.testing.assert_allclose(lm.line_dx, actual.mean(axis=0), rtol=0, atol=1e-15)
    lab = lm.frame_dx + lm.line_dx  # every grain's lab displacement: its own, or pushed along y
    np.testing.assert_allclose(lab[:, 0], actual[:, 0], rtol=0, atol=1e-12)
    assert np.all(lab[:, 1] <= actual[:, 1] + 1e-12)
    _check(pos + lm.frame_dx, LX, BOUNDS)


def test_a_chain_from_line_to_line_is_carried_by_the_lines():
    # a column spanning the layer (20 grains in a layer of height 20) and one free grain: the
    # inlet pushes the whole column, which never crosses the outlet (it moved away from it by
    # the same amount) and so moves rigidly with the lines
    y = 0.5 + np.arange(20.0)
    pos = np.vstack([np.column_stack([np.full(20, 5.0), y]), [[12.0, 10.0]]])
    actual = np.zeros_like(pos)
    actual[20, 1] = -0.21
    lm = move_lines(pos, actual, D, LX, BOUNDS)
    assert lm.pushed == 20
    assert lm.line_dx[1] == pytest.approx(-0.01, rel=1e-12)
    np.testing.assert_allclose(lm.frame_dx[:20], 0.0, atol=1e-12)
    assert lm.frame_dx[20, 1] == pytest.approx(-0.2, rel=1e-12)
    _check(pos + lm.frame_dx, LX, BOUNDS)


# -- kernels against references, and properties -------------------------------------------------


def _rsa(rng, n, lx, bounds, tries=20000):
    pts = []
    lo, hi = bounds[0] + 0.5 * D, bounds[1] - 0.5 * D
    for _ in range(tries):
        if len(pts) == n:
            break
        p = np.array([rng.uniform(0.0, lx), rng.uniform(lo, hi)])
        if pts:
            q = np.asarray(pts)
            r = q - p
            r[:, 0] -= lx * np.rint(r[:, 0] / lx)
            if (r * r).sum(axis=1).min() < D * D:
                continue
        pts.append(p)
    return np.asarray(pts)


def _check(pos, lx, bounds):
    assert overlaps(pos, D, lx) <= 1e-9 * D
    assert pos[:, 1].min() >= bounds[0] + 0.5 * D - 1e-12
    assert pos[:, 1].max() <= bounds[1] - 0.5 * D + 1e-12


def test_kernels_match_their_references_on_dense_random_piles():
    rng = np.random.default_rng(0)
    for k in range(5):
        pos = _rsa(rng, 250, LX, BOUNDS)
        dx = rng.normal(scale=0.2, size=pos.shape) + [0.0, -0.3 * k / 4]
        t, count = stop_fractions(pos, dx, D, LX, BOUNDS)
        ref = stop_fractions_reference(pos, dx, D, LX, BOUNDS)
        np.testing.assert_allclose(t, ref, rtol=0, atol=1e-12)  # up to fused multiply-adds
        end = pos + t[:, None] * dx
        assert count == touching_count(end, D, LX)
        _check(end, LX, BOUNDS)
        up = end.copy()
        up[:, 1] += 0.3  # the inlet line overtakes the top grains
        for line in ("inlet", "outlet"):
            moved = up if line == "inlet" else end - [0.0, 0.3]
            a, na = push_from_line(moved, D, LX, BOUNDS, line)
            b, nb = push_from_line_reference(moved, D, LX, BOUNDS, line)
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
            assert na == nb


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(2, 60),
    scale=st.floats(0.01, 0.45),
    drift=st.floats(-0.3, 0.3),
    rule=st.sampled_from([("stop", "along_flow"), ("stop", "project"), ("slide", "along_flow")]),
)
def test_no_rule_leaves_an_overlap_or_a_line_crossing(seed, n, scale, drift, rule):
    rng = np.random.default_rng(seed)
    lx, bounds = 8.0, (0.0, 8.0)
    pos = _rsa(rng, n, lx, bounds)
    dx = rng.uniform(-scale, scale, size=pos.shape) + [0.0, drift]
    v = dx.copy()
    move = contact_step(rule[0], rule[1], pos, dx, v, 1.0, D, lx, bounds, NeighbourList(D, lx))
    _check(move.positions, lx, bounds)
    np.testing.assert_allclose(
        np.mod(pos + move.frame_dx, lx)[:, 1], move.positions[:, 1], rtol=0, atol=1e-12
    )


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 60), scale=st.floats(0.01, 0.45))
def test_the_stop_rule_does_not_depend_on_the_grains_index_order(seed, n, scale):
    rng = np.random.default_rng(seed)
    lx, bounds = 8.0, (0.0, 8.0)
    pos = _rsa(rng, n, lx, bounds)
    dx = rng.uniform(-scale, scale, size=pos.shape) + [0.0, -0.1]
    perm = rng.permutation(pos.shape[0])
    a = contact_step("stop", "along_flow", pos, dx, dx, 1.0, D, lx, bounds, NeighbourList(D, lx))
    b = contact_step(
        "stop", "along_flow", pos[perm], dx[perm], dx[perm], 1.0, D, lx, bounds,
        NeighbourList(D, lx),
    )  # fmt: skip
    # the same sweep; only the means (the line displacement) are summed in another order
    np.testing.assert_allclose(a.positions[perm], b.positions, rtol=0, atol=1e-12 * D)
    np.testing.assert_array_equal(a.velocities[perm], b.velocities)


def test_a_stopped_grain_leaves_with_the_velocity_of_its_actual_move():
    pos = np.array([[5.0, 5.0], [5.0, 6.2]])
    dx = np.array([[0.0, 0.0], [0.0, -0.5]])
    v = np.array([[0.0, 0.0], [0.0, -0.7]])
    move = contact_step("stop", "along_flow", pos, dx, v, 2.0, D, LX, BOUNDS, NeighbourList(D, LX))
    np.testing.assert_allclose(move.velocities[1], [0.0, -0.2 / 2.0], rtol=1e-12)
    assert move.stopped == 1


def test_a_layer_hanging_from_the_inlet_is_pushed_without_overlaps():
    """Regression: a 20×20, φ = 0.57 stop-rule state after 14500 steps, where most grains hang
    in chains from the inlet. Feeding the pushes back into the lines' motion once ran away
    (lines moved 1e11 d, overlaps of 3e-5 d); now the lines move with the mean and the pushed
    chains stay admissible."""
    from pathlib import Path

    z = np.load(Path(__file__).with_name("data") / "jammed_push_20x20.npz")
    pos, dx, d, lx = z["positions"], z["dx"], float(z["diameter"]), float(z["lx"])
    bounds = tuple(float(v) for v in z["y_bounds"])
    move = contact_step("stop", "along_flow", pos, dx, dx, 1.0, d, lx, bounds, NeighbourList(d, lx))
    assert move.pushed > len(pos) // 2
    assert overlaps(move.positions, d, lx) <= 1e-9 * d
    assert np.abs(move.line_dx).max() <= np.abs(dx).max()
    # (the stored state itself, from the run-away, has a grain 3e-10 d past the outlet line)
    assert move.positions[:, 1].max() <= bounds[1] - 0.5 * d + 1e-9 * d
    assert move.positions[:, 1].min() >= bounds[0] + 0.5 * d - 1e-9 * d


def test_the_push_kernel_is_its_reference_bit_for_bit_on_hanging_chains():
    """The compiled push skips cells without a pushed grain and wraps the neighbour columns
    without a division; neither may change a bit: on the 20×20 layer hanging from the inlet
    (most grains pushed, chains across the periodic edge) and on dense random piles, pushed
    by either line, the kernel equals the plain-numpy statement exactly."""
    from pathlib import Path

    z = np.load(Path(__file__).with_name("data") / "jammed_push_20x20.npz")
    pos, dx, d, lx = z["positions"], z["dx"], float(z["diameter"]), float(z["lx"])
    bounds = tuple(float(v) for v in z["y_bounds"])
    t, _ = stop_fractions(pos, dx, d, lx, bounds)
    end = pos + t[:, None] * dx
    cases = [(end + [0.0, s * d], d, lx, bounds, "inlet") for s in (0.05, 0.3)]
    cases += [(end - [0.0, 0.05 * d], d, lx, bounds, "outlet")]
    rng = np.random.default_rng(7)
    pile = _rsa(rng, 300, LX, BOUNDS)
    cases += [
        (pile + [0.0, 0.4], D, LX, BOUNDS, "inlet"),
        (pile - [0.0, 0.4], D, LX, BOUNDS, "outlet"),
    ]
    pushed = []
    for moved, diam, box, yb, line in cases:
        a, na = push_from_line(moved, diam, box, yb, line)
        b, nb = push_from_line_reference(moved, diam, box, yb, line)
        np.testing.assert_array_equal(a, b)
        assert na == nb
        pushed.append(na)
    assert pushed[0] > len(pos) // 2  # the chains: most of the layer is pushed
    assert min(pushed) > 0
