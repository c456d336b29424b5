"""Reuse of the projections' analysed Gram pattern (``porenet.cholesky.PatternCache``).

    .venv/bin/python benchmarks/pattern_reuse.py [--steps 200] [--chunk 25] [--out FILE.json]

Steps three stored 40×40 states with the contact rules that run the projection QPs: the
``project`` push-back of the stop rule from the late φ = 0.80 state and from the jammed
φ = 0.57 one, and the slide rule from its φ = 0.71 state. Each case runs twice in this
process, interleaved in chunks (so that a drift of the machine's speed hits both alike): with
the run's pattern cache (the default) and with a cache that never reuses (every pattern ordered
and analysed afresh: the code before the cache). The two must give the same positions bit for
bit. Printed and stored (default ``benchmarks/results/pattern_reuse.json``): ms per step of the
contact step and of the whole step, their ratios, the cache's hits and misses, and the cost of
one analysis of the last pattern (median of 21) times the hits per step: the saving the reuses
account for, which the timed ratios show only within the machine's noise (a few per cent).
"""

from __future__ import annotations

import argparse
import contextlib
import platform
import time
from pathlib import Path

import numpy as np
from network_step import jammed_simulation

from porenet.cholesky import PatternCache, PatternCholesky
from porenet.io import git_commit, versions, write_json_atomic
from porenet.simulation import Simulation

HERE = Path(__file__).resolve().parent
CASES = (
    ("late φ = 0.80, project", "late_40x40_phi080.npz", "stop", "project"),
    ("jammed φ = 0.57, project", "jammed_40x40_phi057.npz", "stop", "project"),
    ("slide φ = 0.71", "slide_40x40_phi071.npz", "slide", "along_flow"),
)


def simulation(state_file: str, rule: str, push: str, afresh: bool) -> Simulation:
    sim = jammed_simulation(rule, HERE / "data" / state_file, push=push)
    sim.step()  # step 0 resets the neighbour list (and its cache): replace it after
    if afresh:
        sim.neighbours.patterns = PatternCache(reuse=False)
    return sim


def step_interleaved(
    sims: dict[str, Simulation], steps: int, chunk: int, context=None
) -> tuple[dict[str, float], dict[str, float]]:
    """Five warm-up steps each (kernels loaded, caches warm), then ``steps`` steps of every
    simulation in turns of ``chunk``, so that a drift of the machine's speed hits all alike;
    ``context(name)``: a context manager around each turn of that simulation (None: none).
    Returns the wall time and the contact step's time of each, in seconds."""
    around = context or (lambda name: contextlib.nullcontext())
    wall = dict.fromkeys(sims, 0.0)
    contacts = dict.fromkeys(sims, 0.0)
    for name, sim in sims.items():
        with around(name):
            for _ in range(5):
                sim.step()
    done = 0
    while done < steps:
        n = min(chunk, steps - done)
        for name, sim in sims.items():
            with around(name):
                c0 = sim.timings["contacts"]
                t0 = time.perf_counter()
                for _ in range(n):
                    sim.step()
                wall[name] += time.perf_counter() - t0
                contacts[name] += sim.timings["contacts"] - c0
        done += n
    return wall, contacts


def timing_rows(wall: dict, contacts: dict, steps: int, before: str, after: str) -> dict:
    """ms per step of the whole step and of the contact step for each simulation, and the
    speed-ups of ``after`` over ``before``."""
    return {
        "steps": steps,
        "ms_per_step": {k: 1e3 * v / steps for k, v in wall.items()},
        "contacts_ms_per_step": {k: 1e3 * v / steps for k, v in contacts.items()},
        "step_speed_up": wall[before] / wall[after],
        "contacts_speed_up": contacts[before] / contacts[after],
    }


def same_state(a: Simulation, b: Simulation) -> bool:
    """Whether two simulations stand at the same positions and velocities, bit for bit."""
    return bool(
        np.array_equal(a.state.positions, b.state.positions)
        and np.array_equal(a.state.velocities, b.state.velocities)
    )


def run_case(state_file: str, rule: str, push: str, steps: int, chunk: int) -> dict:
    sims = {"reuse": simulation(state_file, rule, push, False)}
    sims["afresh"] = simulation(state_file, rule, push, True)
    wall, contacts = step_interleaved(sims, steps, chunk)
    cache = sims["reuse"].neighbours.patterns
    # what a reuse saves: one ordering and symbolic analysis of the last pattern (median)
    analysis_ms, last = None, cache.last_pattern
    if last is not None:
        times = []
        for _ in range(21):
            t0 = time.perf_counter()
            PatternCholesky(*last)
            times.append(time.perf_counter() - t0)
        analysis_ms = 1e3 * float(np.median(times))
    return timing_rows(wall, contacts, steps, "afresh", "reuse") | {
        "hits": cache.hits,
        "misses": cache.misses,
        "rows": None if last is None else int(last[0].size - 1),
        "analysis_ms": analysis_ms,
        # the saving the reuses account for, per step (free of the machine's noise)
        "expected_saving_ms_per_step": None
        if analysis_ms is None
        else analysis_ms * cache.hits / (steps + 5),
        "bit_identical": same_state(sims["reuse"], sims["afresh"]),
    }


def _num(value: float | None) -> str:
    return "—" if value is None else f"{value:.2f}"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--chunk", type=int, default=25)
    ap.add_argument("--out", default=str(HERE / "results" / "pattern_reuse.json"))
    args = ap.parse_args(argv)
    rows = []
    header = f"{'case':26s} {'ms/step afresh':>14s} {'reuse':>7s} {'×':>5s}"
    header += f" {'contacts afresh':>15s} {'reuse':>7s} {'×':>5s} {'hits/misses':>12s}"
    header += f" {'analysis ms':>11s} {'saved ms/step':>13s} bits"
    print(header)
    for label, state_file, rule, push in CASES:
        row = {"case": label, "state": state_file, "rule": rule, "line_push": push}
        row |= run_case(state_file, rule, push, args.steps, args.chunk)
        rows.append(row)
        ms, cm = row["ms_per_step"], row["contacts_ms_per_step"]
        print(
            f"{label:26s} {ms['afresh']:14.2f} {ms['reuse']:7.2f} {row['step_speed_up']:5.2f}"
            f" {cm['afresh']:15.2f} {cm['reuse']:7.2f} {row['contacts_speed_up']:5.2f}"
            f" {row['hits']:>5d}/{row['misses']:<6d}"
            f" {_num(row['analysis_ms']):>11s} {_num(row['expected_saving_ms_per_step']):>13s}"
            f" {'same' if row['bit_identical'] else 'DIFFER'}",
            flush=True,
        )
    write_json_atomic(
        args.out,
        {
            "benchmark": "pattern_reuse",
            "rows": rows,
            "commit": git_commit(),
            "versions": versions(),
            "machine": {"cpus": 2, "platform": platform.platform()},
            "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
        },
    )
    print(f"stored {args.out}")


if __name__ == "__main__":
    main()
