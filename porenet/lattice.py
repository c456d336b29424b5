"""The regularized random network (RRN) of the paper: a jittered square lattice of grains.

Construction (paper, Section II): an ``nx × ny`` square lattice with spacing l0 (sites at
((i + 1/2) l0, (j + 1/2) l0), i < nx, j < ny), each site moved by a vector of uniformly random
direction and a modulus uniform in [0, disorder·(l0 − d)/2]. With the paper's maximum modulus
(l0 − d)/2 two grains can never overlap: neighbouring sites are l0 apart and each moves by at
most (l0 − d)/2. The spacing follows the slab porosity (DESIGN §3.1):
l0 = d·sqrt(π / (6 (1 − φ))).

Grain k = j·nx + i sits near site (i, j) (row-major, rows along x, j counts upwards in y).
The box is (lx, ly) = (nx·l0, ny·l0); x is periodic in [0, lx), the inlet and outlet lines are
y = ly (top) and y = 0 (bottom); every grain centre starts at least d/2 inside them.
"""

from __future__ import annotations

import math

import numpy as np

from porenet.errors import InputError
from porenet.params import MIN_POROSITY, NetworkParams, spacing_for_porosity


def regularized_random_network(
    params: NetworkParams, diameter: float
) -> tuple[np.ndarray, tuple[float, float]]:
    """Grain centres of a seeded regularized random network.

    Parameters
    ----------
    params:
        ``nx``, ``ny`` (grains per row / column), ``porosity`` (slab void fraction φ),
        ``seed`` (for ``numpy.random.default_rng``) and ``disorder`` ∈ [0, 1] (1: the paper's
        maximum displacement (l0 − d)/2; 0: a perfect square lattice).
    diameter:
        grain diameter d in metres.

    Returns
    -------
    positions:
        (nx·ny, 2) float64 grain centres in metres, x wrapped into [0, lx).
    box:
        (lx, ly) in metres.

    Random draws (reproducible for a seed): first the nx·ny directions θ ~ U[0, 2π), then the
    nx·ny moduli r ~ U[0, 1) scaled by disorder·(l0 − d)/2.
    """
    if not (isinstance(diameter, int | float) and math.isfinite(diameter) and diameter > 0):
        raise InputError(f"grain diameter = {diameter!r} m is out of range: allowed (0, inf) m")
    l0 = spacing_for_porosity(params.porosity, diameter)
    if l0 < diameter:
        # NetworkParams already rejects φ < 1 − π/6; re-checked here for direct callers.
        raise InputError(
            f"network.porosity = {params.porosity!r} gives a lattice spacing l0 = {l0:.6g} m "
            f"smaller than the grain diameter d = {diameter:.6g} m (grains would overlap): "
            f"allowed porosity [{MIN_POROSITY:.6g}, 1)"
        )
    nx, ny = params.nx, params.ny
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="xy")
    sites = np.column_stack([(i.ravel() + 0.5) * l0, (j.ravel() + 0.5) * l0])
    rng = np.random.default_rng(params.seed)
    theta = rng.uniform(0.0, 2.0 * np.pi, size=nx * ny)
    radius = rng.uniform(0.0, 1.0, size=nx * ny) * (params.disorder * 0.5 * (l0 - diameter))
    positions = sites + radius[:, None] * np.column_stack([np.cos(theta), np.sin(theta)])
    lx, ly = nx * l0, ny * l0
    positions[:, 0] = np.mod(positions[:, 0], lx)
    return positions, (lx, ly)


__all__ = ["regularized_random_network"]
