"""The benchmarks' stored 40×40 states (``benchmarks/data/*.npz``) as simulations, for tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from porenet.params import SimulationConfig
from porenet.simulation import NetworkState, Simulation

DATA = Path(__file__).resolve().parents[1] / "benchmarks" / "data"


def stored_state_simulation(state_file: str, rule: str = "stop", push: str = "along_flow"):
    """A 40×40 simulation at step 0 from the stored state ``state_file`` (its positions,
    velocities and porosity), with contact rule ``rule`` and line push ``push``."""
    data = np.load(DATA / state_file)
    cfg = SimulationConfig().with_overrides(
        {
            "network.nx": 40,
            "network.ny": 40,
            "network.porosity": float(data["porosity"]),
            "run.checkpoint_every": 10**6,
            "dynamics.contact_rule": rule,
            "dynamics.line_push": push,
        }
    )
    state = NetworkState(0, 0.0, data["positions"].copy(), data["velocities"].copy())
    return Simulation(cfg, state=state)
