"""The projection QPs' set-up in compiled passes, against the numpy and scipy statements before.

    .venv/bin/python benchmarks/projection_step.py [--steps 200] [--chunk 25] [--out FILE.json]

Steps the three stored 40×40 states whose contact step runs the projection QPs (the cases of
``benchmarks/pattern_reuse.py``: the ``project`` push-back of the stop rule from the late
φ = 0.80 state and from the jammed φ = 0.57 one, the slide rule from its φ = 0.71 state) twice
in this process, interleaved in chunks so that a drift of the machine's speed hits both alike:
with the current ``porenet.contacts.slide`` and with that module as of ``BASELINE`` (loaded
from git; it uses the current kernels module, which still has every kernel it calls). The two
must give the same positions and velocities bit for bit. Printed and stored (default
``benchmarks/results/projection_step.json``): ms per step of the contact step and of the whole
step, and their ratios.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from contextlib import contextmanager
from pathlib import Path

from pattern_reuse import CASES, same_state, simulation, step_interleaved, timing_rows
from pressure_solve import load_baseline

import porenet.contacts
from porenet.io import git_commit, versions, write_json_atomic

HERE = Path(__file__).resolve().parent
#: the code before the Gram matrix, the grain numbering, the loaded-pair lookup, the masked
#: Gram values and the correctors' clip were compiled passes (issue 11, 2026-12-24)
BASELINE = "2f1160e"
#: the names under which the contact rules look the projections up (porenet.contacts)
PROJECTIONS = ("resolve_contacts", "remove_approach_velocity")


@contextmanager
def projections_of(module):
    """``porenet.contacts`` with the projections of ``module`` (None: unchanged)."""
    saved = {name: getattr(porenet.contacts, name) for name in PROJECTIONS}
    if module is not None:
        for name in PROJECTIONS:
            setattr(porenet.contacts, name, getattr(module, name))
    try:
        yield
    finally:
        for name, fn in saved.items():
            setattr(porenet.contacts, name, fn)


def run_case(baseline, state_file: str, rule: str, push: str, steps: int, chunk: int) -> dict:
    modules = {"current": None, "baseline": baseline}
    sims = {name: simulation(state_file, rule, push, False) for name in modules}
    wall, contacts = step_interleaved(
        sims, steps, chunk, lambda name: projections_of(modules[name])
    )
    return timing_rows(wall, contacts, steps, "baseline", "current") | {
        "bit_identical": same_state(sims["current"], sims["baseline"]),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--chunk", type=int, default=25)
    ap.add_argument("--out", default=str(HERE / "results" / "projection_step.json"))
    args = ap.parse_args(argv)
    baseline = load_baseline(BASELINE, "porenet/contacts/slide.py")
    rows = []
    print(
        f"{'case':26s} {'ms/step ' + BASELINE:>15s} {'now':>7s} {'×':>5s}"
        f" {'contacts ' + BASELINE:>16s} {'now':>7s} {'×':>5s} bits"
    )
    for label, state_file, rule, push in CASES:
        row = {"case": label, "state": state_file, "rule": rule, "line_push": push}
        row |= run_case(baseline, state_file, rule, push, args.steps, args.chunk)
        rows.append(row)
        ms, cm = row["ms_per_step"], row["contacts_ms_per_step"]
        print(
            f"{label:26s} {ms['baseline']:15.2f} {ms['current']:7.2f} {row['step_speed_up']:5.2f}"
            f" {cm['baseline']:16.2f} {cm['current']:7.2f} {row['contacts_speed_up']:5.2f}"
            f" {'same' if row['bit_identical'] else 'DIFFER'}",
            flush=True,
        )
    write_json_atomic(
        args.out,
        {
            "benchmark": "projection_step",
            "baseline": BASELINE,
            "rows": rows,
            "commit": git_commit(),
            "versions": versions(),
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
            "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
        },
    )
    print(f"stored {args.out}")


if __name__ == "__main__":
    main()
