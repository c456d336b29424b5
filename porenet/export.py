"""Export a solved network under OpenPNM's names, and re-solve such an export independently.

:func:`export_openpnm` writes one NPZ file whose keys follow OpenPNM's dictionary convention
(``pore.*`` arrays of length P, ``throat.*`` arrays of length E'), so that
``openpnm.network.Network(conns=f["throat.conns"], coords=f["pore.coords"])`` or any other tool
can load it and re-solve the flow. SI units throughout.

Pores
    0 … T−1 are the project's pores (Delaunay triangles) at their barycentres (z = 0);
    T is the inlet reservoir and T+1 the outlet reservoir, as real pores placed on the inlet
    and outlet lines (y = y_c ± ly/2 with y_c the mean grain y, unless given; x at the mean
    barycentre x). ``pore.inlet``/``pore.outlet`` mark them, ``pore.pressure_bc`` holds p_in
    and p_out there and NaN elsewhere, ``pore.pressure`` the project's solution (with the
    reservoir pressures).
Throats
    ``throat.conns`` (E', 2) with ``conns[:, 0] < conns[:, 1]`` (OpenPNM's convention);
    ``throat.hydraulic_conductance`` g, m³/(Pa·s); ``throat.flow`` the project's Q, m³/s,
    from ``conns[:, 0]`` to ``conns[:, 1]``; ``throat.width``/``throat.length`` (m);
    ``throat.project_index`` the throat's index in the project's arrays. A throat with both
    ends on the same reservoir carries no flow and is left out (OpenPNM forbids self-loops).
    Several throats may join the same pair of pores (e.g. a pore and a reservoir); they are
    parallel conductances and are kept as they are.
Network scalars
    ``network.lx``, ``network.ly`` (m), ``network.d`` (m), ``network.mu`` (Pa·s),
    ``network.delta_p`` (Pa), ``network.kappa_macro`` (m², the project's value),
    ``network.grain_coords`` (N, 2) when grain positions are given,
    ``network.format`` = "porenet.openpnm_export", ``network.format_version`` = 1.

Periodicity in x is carried by the connectivity only: a throat across the periodic boundary
joins pores on opposite sides of the box (its drawn length is not its ``throat.length``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from porenet.errors import InputError, require
from porenet.io import write_npz_atomic

EXPORT_FORMAT = "porenet.openpnm_export"
EXPORT_VERSION = 1
_INLET = -1  # porenet.throats.INLET
_OUTLET = -2  # porenet.throats.OUTLET


def export_openpnm(
    path: str | os.PathLike[str],
    throats: Any,
    positions: np.ndarray | None,
    conductance: np.ndarray,
    flow: Any,
    p_in: float,
    p_out: float,
    *,
    lx: float,
    ly: float,
    d: float,
    mu: float,
    inlet_y: float | None = None,
    outlet_y: float | None = None,
) -> Path:
    """Write the network and its flow solution as an OpenPNM-style NPZ (atomically).

    ``throats``: a ``porenet.throats.Throats`` (``pores``, ``width``, ``length``,
    ``barycentres``); ``positions``: grain centres (N, 2), m, or None; ``conductance``: (E,)
    m³/(Pa·s); ``flow``: the :class:`~porenet.flow.FlowSolution`; ``p_in``/``p_out``: reservoir
    pressures, Pa; ``lx`` period, ``ly`` inlet–outlet distance, ``d`` grain diameter (m),
    ``mu`` viscosity (Pa·s); ``inlet_y``/``outlet_y``: where to draw the reservoir pores.
    Returns the path written.
    """
    pores = np.asarray(throats.pores)
    bary = np.asarray(throats.barycentres, dtype=float)
    g = np.asarray(conductance, dtype=float)
    t = bary.shape[0]
    e = pores.shape[0]
    require(
        pores.ndim == 2 and pores.shape[1] == 2,
        f"throats.pores has shape {pores.shape}, expected (E, 2)",
    )
    require(g.shape == (e,), f"conductance has shape {g.shape}, expected ({e},)")
    pressure = np.asarray(flow.pressure, dtype=float)
    require(
        pressure.shape == (t,),
        f"flow.pressure has shape {pressure.shape}, expected ({t},) (one per barycentre)",
    )
    require(
        pores.size == 0 or (pores.min() >= _OUTLET and pores.max() < t),
        f"throats.pores must hold pore indices [0, {t - 1}] or INLET/OUTLET",
    )
    q = np.asarray(flow.throat_flow, dtype=float)
    require(q.shape == (e,), f"flow.throat_flow has shape {q.shape}, expected ({e},)")

    inlet, outlet = t, t + 1
    conns = pores.astype(np.int64).copy()
    conns[conns == _INLET] = inlet
    conns[conns == _OUTLET] = outlet
    keep = conns[:, 0] != conns[:, 1]
    index = np.flatnonzero(keep)
    conns = conns[keep]
    qk = q[keep].copy()
    swap = conns[:, 0] > conns[:, 1]
    conns[swap] = conns[swap, ::-1]
    qk[swap] = -qk[swap]

    if positions is not None:
        pos = np.asarray(positions, dtype=float)
        require(
            pos.ndim == 2 and pos.shape[1] == 2, f"positions has shape {pos.shape}, expected (N, 2)"
        )
        y_c = float(pos[:, 1].mean())
    else:
        pos = None
        y_c = float(bary[:, 1].mean()) if t else 0.0
    y_in = y_c + 0.5 * ly if inlet_y is None else float(inlet_y)
    y_out = y_c - 0.5 * ly if outlet_y is None else float(outlet_y)
    x_c = float(bary[:, 0].mean()) if t else 0.5 * lx
    coords = np.zeros((t + 2, 3))
    coords[:t, :2] = bary
    coords[inlet, :2] = (x_c, y_in)
    coords[outlet, :2] = (x_c, y_out)
    is_in = np.zeros(t + 2, dtype=bool)
    is_in[inlet] = True
    is_out = np.zeros(t + 2, dtype=bool)
    is_out[outlet] = True
    bc = np.full(t + 2, np.nan)
    bc[inlet] = p_in
    bc[outlet] = p_out
    p_all = np.concatenate([pressure, [p_in, p_out]])

    arrays: dict[str, np.ndarray] = {
        "pore.coords": coords,
        "pore.inlet": is_in,
        "pore.outlet": is_out,
        "pore.pressure_bc": bc,
        "pore.pressure": p_all,
        "throat.conns": conns,
        "throat.hydraulic_conductance": g[keep],
        "throat.flow": qk,
        "throat.width": np.asarray(throats.width, dtype=float)[keep],
        "throat.length": np.asarray(throats.length, dtype=float)[keep],
        "throat.project_index": index,
        "network.lx": np.float64(lx),
        "network.ly": np.float64(ly),
        "network.d": np.float64(d),
        "network.mu": np.float64(mu),
        "network.delta_p": np.float64(float(p_in) - float(p_out)),
        "network.kappa_macro": np.float64(getattr(flow, "kappa_macro", np.nan)),
        "network.format": np.array(EXPORT_FORMAT),
        "network.format_version": np.int64(EXPORT_VERSION),
    }
    if pos is not None:
        arrays["network.grain_coords"] = pos
    return write_npz_atomic(path, **arrays)


def resolve_export(path: str | os.PathLike[str]) -> float:
    """Re-solve an export with scipy alone and return κ_macro = μ·Q·ly/(lx·d·Δp), m².

    Uses only the file: Dirichlet pressures where ``pore.pressure_bc`` is finite, mass
    conservation Σ g (p_i − p_j) = 0 elsewhere, Q the mean of the flows out of the
    ``pore.inlet`` pores and into the ``pore.outlet`` pores. Independent of porenet's flow code.
    """
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    p = Path(path)
    if not p.is_file():
        raise InputError(f"export file {str(p)!r} does not exist")
    try:
        f = np.load(p, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputError(f"export file {str(p)!r} is not a readable NPZ: {exc}") from None
    with f:
        try:
            conns = f["throat.conns"]
            g = f["throat.hydraulic_conductance"]
            bc = f["pore.pressure_bc"]
            inlet = f["pore.inlet"]
            outlet = f["pore.outlet"]
            lx, ly, d, mu = (float(f[f"network.{k}"]) for k in ("lx", "ly", "d", "mu"))
            dp = float(f["network.delta_p"])
        except KeyError as exc:
            raise InputError(f"export file {str(p)!r} lacks key {exc}") from None
    n = bc.size
    i, j = conns[:, 0], conns[:, 1]
    lap = sp.coo_matrix(
        (np.concatenate([g, g, -g, -g]), (np.r_[i, j, i, j], np.r_[i, j, j, i])), shape=(n, n)
    ).tocsr()
    fixed = np.isfinite(bc)
    free = ~fixed
    pressure = np.where(fixed, bc, 0.0)
    rhs = -lap[free][:, fixed] @ bc[fixed]
    pressure[free] = spsolve(lap[free][:, free].tocsc(), rhs)
    q = g * (pressure[i] - pressure[j])  # from conns[:, 0] to conns[:, 1]
    out_of = np.bincount(i, q, n) - np.bincount(j, q, n)  # net outflow of each pore
    q_in = float(out_of[inlet].sum())
    q_out = float(-out_of[outlet].sum())
    return mu * 0.5 * (q_in + q_out) * ly / (lx * d * dp)


__all__ = ["EXPORT_FORMAT", "EXPORT_VERSION", "export_openpnm", "resolve_export"]
