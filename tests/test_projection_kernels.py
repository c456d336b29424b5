"""The compiled helpers of the projection QPs against the numpy statements they replaced (kept
here as the reference): equal bit for bit, so the slide rule and the ``project`` push-back give
the same runs as before the kernels."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from porenet.contacts import _projection_kernels as pk
from porenet.contacts.slide import _Rows, resolve_contacts


def random_rows(seed: int, ng: int = 60, kp: int = 150, nw: int = 12) -> _Rows:
    """A constraint system with random pairs (repeats allowed), unit normals, some pinned
    grains and wall rows at both walls."""
    rng = np.random.default_rng(seed)
    pa = rng.integers(0, ng, kp)
    pb = (pa + rng.integers(1, ng, kp)) % ng
    angle = rng.uniform(0.0, 2.0 * np.pi, kp)
    nrm = np.column_stack((np.cos(angle), np.sin(angle)))
    mob = rng.random(ng) > 0.1
    walls = rng.choice(ng, nw, replace=False)
    return _Rows.with_walls(ng, pa, pb, nrm, mob, walls[: nw // 2], walls[nw // 2 :])


def active_subset(rows: _Rows, seed: int, share: float) -> tuple[np.ndarray, np.ndarray]:
    """Random pair rows and wall rows (indices), each kept with probability ``share``."""
    rng = np.random.default_rng(seed)
    rp = np.flatnonzero(rng.random(rows.kp) < share)
    return rp, np.flatnonzero(rng.random(rows.nc - rows.kp) < share)


def spread(rng: np.random.Generator, size: int) -> np.ndarray:
    """Values over many decades and both signs: sums whose order shows in the last bits."""
    return rng.standard_normal(size) * 10.0 ** rng.integers(-6, 7, size)


# the numpy statements the kernels replaced --------------------------------------------------


def at_reference(rows: _Rows, lam: np.ndarray) -> np.ndarray:
    kp, m = rows.kp, 2 * rows.ng
    c = np.bincount(rows.pcols.ravel(), (rows.pvals * lam[:kp, None]).ravel(), minlength=m)
    if rows.wcols.size:
        c += np.bincount(rows.wcols, rows.wvals * lam[kp:], minlength=m)
    return c


def a_reference(rows: _Rows, c: np.ndarray) -> np.ndarray:
    return np.concatenate(((rows.pvals * c[rows.pcols]).sum(axis=1), rows.wvals * c[rows.wcols]))


def gram_block_reference(rows: _Rows, sel: np.ndarray, shift: float) -> sp.csc_matrix:
    m = rows.gram()
    nr = sel.size
    local = np.full(rows.nc, -1, dtype=np.int64)
    local[sel] = np.arange(nr)
    start = m.indptr[sel]
    length = m.indptr[sel + 1] - start
    ends = np.cumsum(length)
    at = np.repeat(start - ends + length, length) + np.arange(ends[-1] if nr else 0)
    new = local[m.indices[at]]
    keep = new >= 0
    col = np.repeat(np.arange(nr), length)[keep]
    indices = new[keep]
    data = m.data[at][keep]
    data[indices == col] += shift
    indptr = np.zeros(nr + 1, dtype=np.int64)
    np.cumsum(np.bincount(col, minlength=nr), out=indptr[1:])
    return sp.csc_matrix((data, indices, indptr), shape=(nr, nr))


def dual_reference(pc, pv, wc, wv, y, b):
    n2 = b.size
    npr = pc.shape[0]
    x = b - np.bincount(pc.ravel(), (pv * y[:npr, None]).ravel(), minlength=n2)
    if wc.size:
        x -= np.bincount(wc, wv * y[npr:], minlength=n2)
    return x


def max_step_reference(x: np.ndarray, dx: np.ndarray) -> float:
    neg = dx < 0.0
    return min(1.0, float((-x[neg] / dx[neg]).min())) if neg.any() else 1.0


def gram_reference(rows: _Rows) -> sp.csc_matrix:
    """``_Rows.gram`` as scipy computed it: the rows in CSR times their transpose."""
    if rows._gram is None:
        kp, nc = rows.kp, rows.nc
        indptr = np.concatenate((np.arange(0, 4 * kp + 1, 4), 4 * kp + np.arange(1, nc - kp + 1)))
        a_mat = sp.csr_matrix(
            (
                np.concatenate((rows.pvals.ravel(), rows.wvals)),
                np.concatenate((rows.pcols.ravel(), rows.wcols)),
                indptr,
            ),
            shape=(nc, 2 * rows.ng),
        )
        m = (a_mat @ a_mat.T).tocsc()
        m.sort_indices()
        rows._gram = m
    return rows._gram


def masked_gram_values_reference(data, rows_e, cols_e, diag, on, shift):
    out = np.where(on[rows_e] & on[cols_e], data, 0.0)
    out[diag] += np.where(on, shift, 1.0)
    return out


def unique_inverse_reference(values, size):
    return np.unique(values, return_inverse=True)


def members_reference(values, table):
    return np.isin(values, table)


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


# tests ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(6))
def test_row_products_match_numpy_bit_for_bit(seed):
    rows = random_rows(seed)
    rng = np.random.default_rng(100 + seed)
    lam = spread(rng, rows.nc)
    c = spread(rng, 2 * rows.ng)
    assert same_bits(rows.at(lam), at_reference(rows, lam))
    assert same_bits(rows.a(c), a_reference(rows, c))


def test_row_products_without_wall_rows():
    rng = np.random.default_rng(7)
    ng, kp = 20, 30
    pa = rng.integers(0, ng, kp)
    pb = (pa + 1) % ng
    nrm = np.tile([1.0, 0.0], (kp, 1))
    empty = np.empty(0, np.int64)
    rows = _Rows.with_walls(ng, pa, pb, nrm, np.ones(ng, bool), empty, empty)
    lam = spread(rng, rows.nc)
    assert same_bits(rows.at(lam), at_reference(rows, lam))
    c = spread(rng, 2 * ng)
    assert same_bits(rows.a(c), a_reference(rows, c))


@pytest.mark.parametrize("seed", range(4))
def test_gram_block_matches_numpy_bit_for_bit(seed):
    rows = random_rows(seed)
    rng = np.random.default_rng(200 + seed)
    for size in (0, 1, rows.nc // 3, rows.nc):
        sel = np.sort(rng.choice(rows.nc, size, replace=False))
        shift = float(rng.uniform(1e-7, 1.0))
        got, ref = rows.gram_block(sel, shift), gram_block_reference(rows, sel, shift)
        assert got.shape == ref.shape
        for name in ("data", "indices", "indptr"):
            assert np.array_equal(getattr(got, name), getattr(ref, name)), name
        assert same_bits(got.data, ref.data)


@pytest.mark.parametrize("seed", range(4))
def test_dual_update_matches_numpy_bit_for_bit(seed):
    rows = random_rows(seed)
    rp, rw = active_subset(rows, 300 + seed, 0.6)
    rng = np.random.default_rng(350 + seed)
    pc, pv, wc, wv = rows.pcols[rp], rows.pvals[rp], rows.wcols[rw], rows.wvals[rw]
    b = spread(rng, 2 * rows.ng)
    y = spread(rng, rp.size + rw.size)
    assert same_bits(
        pk.subtract_rows_transposed(pc, pv, wc, wv, y, b), dual_reference(pc, pv, wc, wv, y, b)
    )
    ref = np.concatenate(((pv * b[pc]).sum(axis=1), wv * b[wc]))
    assert same_bits(pk.apply_rows(pc, pv, wc, wv, b), ref)


@pytest.mark.parametrize("seed", range(4))
def test_unique_and_count_match_numpy(seed):
    rows = random_rows(seed)
    rp, rw = active_subset(rows, 400 + seed, 0.4)
    values = np.concatenate((rows.pcols[rp].ravel(), rows.wcols[rw]))
    uniq, inverse = pk.unique_inverse(values, 2 * rows.ng)
    ref_uniq, ref_inverse = np.unique(values, return_inverse=True)
    assert same_bits(uniq, ref_uniq) and same_bits(inverse, ref_inverse)  # (int64 values)
    assert pk.count_distinct(rows.pcols, rp, rows.wcols, rw, 2 * rows.ng) == ref_uniq.size


def test_largest_step_matches_the_python_statement():
    rng = np.random.default_rng(5)
    for _ in range(200):
        x = rng.uniform(1e-9, 2.0, 40)
        dx = spread(rng, 40)
        assert pk.largest_step(x, dx) == max_step_reference(x, dx)
    x = np.ones(3)
    assert pk.largest_step(x, np.array([1.0, 2.0, 0.0])) == 1.0  # no decreasing entry
    assert pk.largest_step(x, np.array([-4.0, 1.0, -0.5])) == 0.25
    nan = np.array([np.nan, 1.0, 1.0])
    dx = np.array([-1.0, -4.0, 1.0])
    assert pk.largest_step(nan, dx) == max_step_reference(nan, dx) == 1.0


def test_jammed_projection_unchanged_by_the_kernels(monkeypatch):
    """A projection of a dense pile (many rounds of the active-set solver and its dual
    branch) gives the same displacements bit for bit with the numpy statements patched back."""
    rng = np.random.default_rng(11)
    d, n_side = 1.0, 12
    lx = n_side * d
    gx, gy = np.meshgrid(np.arange(n_side), np.arange(n_side))
    pos = np.column_stack(((gx.ravel() + 0.5 * (gy.ravel() % 2)) * d, gy.ravel() * 0.87 * d))
    pos[:, 0] %= lx
    pos[:, 1] += 1.0
    y_bounds = (0.45, pos[:, 1].max() + 0.55)
    dx = rng.normal(0.0, 0.08, pos.shape)
    dx[:, 1] -= 0.1
    fast = resolve_contacts(pos, dx, d, lx, y_bounds)
    monkeypatch.setattr(_Rows, "at", at_reference)
    monkeypatch.setattr(_Rows, "a", a_reference)
    monkeypatch.setattr(_Rows, "gram_block", gram_block_reference)
    monkeypatch.setattr(pk, "largest_step", max_step_reference)
    monkeypatch.setattr(pk, "subtract_rows_transposed", dual_reference)
    slow = resolve_contacts(pos, dx, d, lx, y_bounds)
    assert fast.n_newton > 0
    assert same_bits(fast.dx, slow.dx)


def axis_rows(seed: int, ng: int = 40, kp: int = 90, nw: int = 10) -> _Rows:
    """Rows with normals along the axes and pinned grains: Gram entries that are exact zeros
    (orthogonal normals, or a pinned grain's zero entries), which scipy's product drops."""
    rng = np.random.default_rng(seed)
    pa = rng.integers(0, ng, kp)
    pb = (pa + rng.integers(1, ng, kp)) % ng
    nrm = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])[rng.integers(0, 4, kp)]
    mob = rng.random(ng) > 0.3
    keep = mob[pa] | mob[pb]  # (the solvers never build a row of two pinned grains)
    walls = rng.choice(ng, nw, replace=False)
    return _Rows.with_walls(
        ng, pa[keep], pb[keep], nrm[keep], mob, walls[: nw // 2], walls[nw // 2 :]
    )


def dense_rows() -> _Rows:
    """Many pairs among few grains: more Gram entries per row than gram_csc first allocates."""
    rng = np.random.default_rng(31)
    ng, kp = 6, 200
    pa = rng.integers(0, ng, kp)
    pb = (pa + rng.integers(1, ng, kp)) % ng
    angle = rng.uniform(0.0, 2.0 * np.pi, kp)
    nrm = np.column_stack((np.cos(angle), np.sin(angle)))
    return _Rows.with_walls(ng, pa, pb, nrm, np.ones(ng, bool), np.array([0]), np.array([5]))


def gram_systems():
    empty = np.empty(0, np.int64)
    yield from (random_rows(seed) for seed in range(4))
    yield from (axis_rows(seed) for seed in range(4))
    yield dense_rows()
    yield _Rows.with_walls(
        5, np.array([0, 1]), np.array([1, 2]), np.eye(2), np.ones(5, bool), empty, empty
    )
    yield _Rows.with_walls(
        3, empty, empty, np.empty((0, 2)), np.ones(3, bool), np.array([0]), np.array([2])
    )
    yield _Rows.with_walls(3, empty, empty, np.empty((0, 2)), np.ones(3, bool), empty, empty)


def test_gram_matches_scipy_bit_for_bit():
    for rows in gram_systems():
        got, ref = rows.gram(), gram_reference(copy_rows(rows))
        assert got.shape == ref.shape and got.has_sorted_indices
        for name in ("data", "indices", "indptr"):
            assert same_bits(getattr(got, name), getattr(ref, name)), name
    # the axis-aligned rows do have entries whose sums are exact zeros (dropped by both)
    rows = axis_rows(0)
    ones = copy_rows(rows)
    ones.pvals = np.ones_like(rows.pvals)
    ones.wvals = np.ones_like(rows.wvals)
    assert rows.gram().nnz < gram_reference(ones).nnz
    assert dense_rows().gram().nnz > 16 * dense_rows().nc  # (the kernel grew its buffers)


def copy_rows(rows: _Rows) -> _Rows:
    """The same constraint rows, with nothing computed yet."""
    out = _Rows.__new__(_Rows)
    out.__dict__.update(rows.__dict__)
    out._gram = out._cholesky = out._layout = None
    return out


def test_masked_gram_values_match_numpy_bit_for_bit():
    rng = np.random.default_rng(21)
    tested = 0
    for rows in gram_systems():
        rows_e, cols_e, diag = rows.gram_layout()
        if diag.size != rows.nc:  # (a row of two pinned grains: never built by the solvers)
            continue
        tested += 1
        for share in (0.0, 0.5, 1.0):
            on = rng.random(rows.nc) < share
            shift = float(rng.uniform(1e-9, 1.0))
            data = rows.gram().data
            assert same_bits(
                pk.masked_gram_values(data, rows_e, cols_e, diag, on, shift),
                masked_gram_values_reference(data, rows_e, cols_e, diag, on, shift),
            )
    assert tested >= 3
    # a pattern without one diagonal entry per column (numpy's statement failed on it too)
    rows_e, cols_e = np.zeros(3, np.int32), np.zeros(3, np.int64)
    with pytest.raises(ValueError, match="one diagonal entry per column"):
        pk.masked_gram_values(
            np.ones(3), rows_e, cols_e, np.zeros(1, np.int64), np.ones(2, bool), 1.0
        )


def test_members_match_isin():
    rng = np.random.default_rng(22)
    for size, table_size in ((500, 300), (0, 10), (40, 0), (1, 1)):
        values = rng.integers(0, 900, size).astype(np.int64)
        table = rng.integers(0, 900, table_size).astype(np.int64)
        assert np.array_equal(pk.members(values, table), np.isin(values, table))


def test_clip_matches_numpy_bit_for_bit():
    """Bit for bit np.clip for the correctors' bounds (0 < lo ≤ hi); for their bounds of +0
    (σ = 0) what the call computes from it, target − v, then the floor max(·, −0)."""
    rng = np.random.default_rng(23)
    special = np.array([np.nan, np.inf, -np.inf, 0.0, -0.0, 0.1, 10.0, 1e-300])
    x = np.concatenate((spread(rng, 400), special))
    for lo, hi in ((0.1, 10.0), (2.0, 2.0), (1e-300, 1e300), (0.5, np.inf)):
        assert same_bits(pk.clip(x, lo, hi), np.clip(x, lo, hi)), (lo, hi)
    ours, numpys = pk.clip(x, 0.0, 0.0) - x, np.clip(x, 0.0, 0.0) - x
    assert same_bits(np.maximum(ours, -0.0), np.maximum(numpys, -0.0))


def _stepped(state_file: str, rule: str, push: str, steps: int):
    from stored_states import stored_state_simulation

    sim = stored_state_simulation(state_file, rule, push)
    for _ in range(steps):
        sim.step()
    return sim.state


@pytest.mark.parametrize(
    "state_file, rule, push, steps",
    [
        ("late_40x40_phi080.npz", "stop", "project", 4),  # interior point method and polish
        ("slide_40x40_phi071.npz", "slide", "along_flow", 2),  # both projections of a step
    ],
)
def test_projection_steps_unchanged_by_the_set_up_kernels(
    monkeypatch, state_file, rule, push, steps
):
    """Whole steps of the two rules that run the projection QPs on stored 40×40 states: the same
    positions and velocities bit for bit with the numpy and scipy statements patched back in
    place of the compiled Gram product, grain numbering, masked Gram values, loaded-pair
    lookup and clip."""
    fast = _stepped(state_file, rule, push, steps)
    monkeypatch.setattr(_Rows, "gram", gram_reference)
    monkeypatch.setattr(pk, "unique_inverse", unique_inverse_reference)
    monkeypatch.setattr(pk, "masked_gram_values", masked_gram_values_reference)
    monkeypatch.setattr(pk, "members", members_reference)
    monkeypatch.setattr(pk, "clip", np.clip)
    slow = _stepped(state_file, rule, push, steps)
    assert same_bits(fast.positions, slow.positions)
    assert same_bits(fast.velocities, slow.velocities)


def test_rows_of_is_fancy_indexing():
    from porenet.contacts.slide import _rows_of

    rng = np.random.default_rng(24)
    a = spread(rng, 2 * 300).reshape(300, 2)
    for index in (
        rng.integers(0, 300, 1000),
        rng.random(300) < 0.4,
        np.zeros(0, np.int64),
        np.zeros(300, bool),
        np.arange(300)[::-1],
    ):
        assert same_bits(_rows_of(a, index), a[index])
    with pytest.raises(IndexError, match="boolean index of shape"):
        _rows_of(a, np.ones(299, bool))
