"""The regularized random network (paper §II): lattice, seeded jitter, no overlap."""

from __future__ import annotations

import numpy as np
import pytest

from porenet.errors import InputError
from porenet.lattice import regularized_random_network
from porenet.params import NetworkParams, spacing_for_porosity

D = 30e-6


def _periodic_min_distance(p: np.ndarray, lx: float) -> float:
    dx = p[:, None, 0] - p[None, :, 0]
    dx -= lx * np.rint(dx / lx)
    dy = p[:, None, 1] - p[None, :, 1]
    r = np.hypot(dx, dy)
    np.fill_diagonal(r, np.inf)
    return float(r.min())


def test_shape_box_and_ranges():
    params = NetworkParams(nx=7, ny=5, porosity=0.71, seed=3)
    pos, (lx, ly) = regularized_random_network(params, D)
    l0 = spacing_for_porosity(0.71, D)
    assert pos.shape == (35, 2) and pos.dtype == np.float64
    assert lx == pytest.approx(7 * l0) and ly == pytest.approx(5 * l0)
    assert np.all((pos[:, 0] >= 0) & (pos[:, 0] < lx))
    assert pos[:, 1].min() >= 0.5 * D and pos[:, 1].max() <= ly - 0.5 * D


@pytest.mark.parametrize("porosity", [0.48, 0.57, 0.71, 0.80])
def test_displacement_bound_and_no_overlap(porosity):
    params = NetworkParams(nx=12, ny=10, porosity=porosity, seed=11)
    pos, (lx, _) = regularized_random_network(params, D)
    l0 = spacing_for_porosity(porosity, D)
    i, j = np.meshgrid(np.arange(12), np.arange(10), indexing="xy")
    sites = np.column_stack([(i.ravel() + 0.5) * l0, (j.ravel() + 0.5) * l0])
    disp = pos - sites
    disp[:, 0] -= lx * np.rint(disp[:, 0] / lx)
    assert np.hypot(disp[:, 0], disp[:, 1]).max() <= 0.5 * (l0 - D) * (1 + 1e-12)
    assert _periodic_min_distance(pos, lx) >= D * (1 - 1e-12)


def test_seeded_and_reproducible():
    a, _ = regularized_random_network(NetworkParams(nx=5, ny=5, seed=1), D)
    b, _ = regularized_random_network(NetworkParams(nx=5, ny=5, seed=1), D)
    c, _ = regularized_random_network(NetworkParams(nx=5, ny=5, seed=2), D)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_zero_disorder_is_a_perfect_lattice():
    pos, (lx, ly) = regularized_random_network(NetworkParams(nx=4, ny=3, disorder=0.0), D)
    l0 = lx / 4
    assert np.allclose(pos[:, 0] / l0 - 0.5, np.tile(np.arange(4), 3))
    assert np.allclose(pos[:, 1] / l0 - 0.5, np.repeat(np.arange(3), 4))


def test_infeasible_porosity_is_a_clear_error():
    with pytest.raises(InputError, match="porosity"):
        NetworkParams(porosity=0.4)
    params = NetworkParams()
    object.__setattr__(params, "porosity", 0.4)  # bypass the dataclass validation
    with pytest.raises(InputError, match=r"allowed porosity \[0\.476"):
        regularized_random_network(params, D)


def test_bad_diameter():
    with pytest.raises(InputError, match="diameter"):
        regularized_random_network(NetworkParams(), -1.0)
