"""Whole-network views of one configuration: the initial-network summary, pictures, exports.

These compose the geometry (triangulation, throats), the flow and the output modules; they
hold no physics of their own.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from porenet.io import read_npz
from porenet.params import SimulationConfig, area_fraction, load_config, slab_porosity


def initial_network_summary(config: SimulationConfig) -> dict:
    """Build the initial RRN, solve the flow once and summarise (what ``porenet network`` prints)."""
    from porenet.simulation import Simulation, darcy_speed_estimate, grain_reynolds_number

    sim = Simulation(config)
    flow = sim.solve_flow()
    lx, ly = config.box
    n = len(sim.state.positions)
    d = config.grains.diameter
    speed = float(np.abs(flow.throat_velocity).max()) if len(flow.throat_velocity) else 0.0
    return {
        "porosity": slab_porosity(n, d, lx, ly),
        "area_fraction": area_fraction(n, d, lx, ly),
        "grains": n,
        "pores": int(len(sim.triangulation.triangles)),
        "throats": int(len(sim.throats.width)),
        "box_m": [lx, ly],
        "spacing_m": config.spacing,
        "kappa_macro": flow.kappa_macro,
        "kappa_over_kappa0": flow.kappa_macro / sim.kappa0(),
        "mass_balance_rel": abs(flow.inlet_flow - flow.outlet_flow) / abs(flow.inlet_flow),
        "darcy_speed_m_s": darcy_speed_estimate(config, sim.curve),
        "max_throat_speed_m_s": speed,
        "grain_reynolds_max": grain_reynolds_number(config, speed),
        "solver_iterations": flow.iterations,
        "backend": flow.backend,
        "curve_provisional": bool(getattr(sim.curve, "provisional", False)),
        "seed": config.network.seed,
    }


def _final_simulation(folder: str | Path):
    from porenet.runner import CONFIG, FINAL
    from porenet.simulation import NetworkState, Simulation

    folder = Path(folder)
    config = load_config(folder / CONFIG)
    final = read_npz(folder / FINAL)
    state = NetworkState(
        step=int(final["step"]),
        time=float(final["time"]),
        positions=final["positions"],
        velocities=final["velocities"],
    )
    sim = Simulation(config, state=state)
    sim.solve_flow()
    return sim


def render_run(folder: str | Path) -> Path:
    """Write ``configuration.png`` and ``network.vtp`` of a run's final state; return the PNG."""
    from porenet.plotting import plot_configuration
    from porenet.vtk import write_network_vtp

    folder = Path(folder)
    sim = _final_simulation(folder)
    segments = throat_segments(sim)
    q = np.abs(sim.flow.throat_flow)
    png = plot_configuration(
        folder / "configuration.png",
        sim.state.positions,
        sim.diameter,
        sim.lx,
        sim.y_bounds,
        throat_segments=segments,
        throat_values=q,
        title=f"φ = {sim.config.network.porosity}, step {sim.state.step}",
    )
    write_network_vtp(
        folder / "network.vtp",
        sim.state.positions,
        sim.diameter,
        segments,
        throat_data={"Q": q, "width": sim.throats.width, "conductance": _conductance(sim)},
    )
    return Path(png)


def _conductance(sim) -> np.ndarray:
    from porenet.flow import throat_conductance

    t = sim.throats
    return throat_conductance(
        t.width, t.length, sim.diameter, sim.config.fluid.viscosity, sim.curve
    )


def throat_segments(sim) -> np.ndarray:
    """(E, 2, 2) end points of each throat's grain–grain line, the second end at the periodic image."""
    t, pos = sim.throats, sim.state.positions
    tri = sim.triangulation
    a = pos[tri.edges[:, 0]]
    b = pos[tri.edges[:, 1]] + np.outer(tri.edge_shift, [sim.lx, 0.0])
    _ = t
    return np.stack([a, b], axis=1)


def export_run(folder: str | Path, output: str | Path | None = None) -> Path:
    """Export a run's final network under OpenPNM's names (see :mod:`porenet.export`)."""
    from porenet.export import export_openpnm

    folder = Path(folder)
    sim = _final_simulation(folder)
    path = Path(output) if output else folder / "network_openpnm.npz"
    cfg = sim.config
    export_openpnm(
        path,
        sim.throats,
        sim.state.positions,
        _conductance(sim),
        sim.flow,
        p_in=cfg.flow.pressure_drop,
        p_out=0.0,
        lx=sim.lx,
        ly=sim.ly,
        d=sim.diameter,
        mu=cfg.fluid.viscosity,
    )
    return path
