"""Porosity × realization sweeps: parallel processes (``--jobs``) or MPI ranks (``mpirun``).

Layout: ``OUT/phi_0.570/seed_0001/`` is one run folder (see :mod:`porenet.runner`). A rerun
skips every finished run (one whose ``summary.json`` says ``steady`` or ``step cap``) and
resumes interrupted ones from their checkpoints, so a sweep can be stopped and continued.
"""

from __future__ import annotations

import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

from porenet.errors import InputError
from porenet.params import SimulationConfig

#: terminal statuses: a rerun skips these runs ("layer torn": see porenet.errors.LayerTornError)
FINISHED = ("steady", "step cap", "layer torn")


@dataclass(frozen=True)
class SweepTask:
    porosity: float
    seed: int
    folder: Path


def run_folder(out: str | Path, porosity: float, seed: int) -> Path:
    return Path(out) / f"phi_{porosity:.3f}" / f"seed_{seed:04d}"


def parse_porosities(text: str) -> list[float]:
    """``0.57,0.60`` or ``0.57:0.80:0.03`` (start:stop:step, stop included when hit)."""
    values: list[float] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if ":" in part:
                a, b, c = (float(v) for v in part.split(":"))
                if c <= 0:
                    raise InputError(f"porosity step {c} must be > 0")
                n = int(round((b - a) / c))
                values.extend(round(a + k * c, 6) for k in range(n + 1) if a + k * c <= b + 1e-9)
            else:
                values.append(float(part))
        except ValueError:
            raise InputError(
                f"--porosity {text!r}: expected numbers like 0.57,0.71 or 0.57:0.80:0.03"
            ) from None
    if not values:
        raise InputError("--porosity needs at least one value")
    return values


def tasks_for(
    out: str | Path, porosities: list[float], realizations: int, first_seed: int = 1
) -> list[SweepTask]:
    if realizations < 1:
        raise InputError(f"--realizations = {realizations} is out of range: allowed integers >= 1")
    return [
        SweepTask(p, first_seed + r, run_folder(out, p, first_seed + r))
        for p in porosities
        for r in range(realizations)
    ]


def is_finished(folder: Path) -> bool:
    import json

    s = folder / "summary.json"
    if not s.is_file():
        return False
    try:
        return json.loads(s.read_text()).get("status") in FINISHED
    except ValueError:
        return False


def run_task(config: SimulationConfig, task: SweepTask) -> dict:
    """Run (or resume, or skip) one realization; returns its summary."""
    import json

    from porenet.runner import CHECKPOINT, resume_run, start_run

    if is_finished(task.folder):
        return json.loads((task.folder / "summary.json").read_text()) | {"skipped": True}
    if (task.folder / CHECKPOINT).is_file():
        return resume_run(task.folder, progress=None)
    cfg = config.with_overrides({"network.porosity": task.porosity, "network.seed": task.seed})
    return start_run(cfg, task.folder, progress=None)


def _run_task_args(args: tuple[SimulationConfig, SweepTask]) -> tuple[SweepTask, dict]:
    config, task = args
    return task, run_task(config, task)


def run_sweep(
    config: SimulationConfig, tasks: list[SweepTask], jobs: int = 1, stream=sys.stderr
) -> list[dict]:
    """Run all tasks; under MPI with more than one rank, rank r takes tasks r, r+size, …"""
    for t in tasks:  # validate every configuration before starting anything
        config.with_overrides({"network.porosity": t.porosity, "network.seed": t.seed})
    comm = mpi_comm()
    if comm is not None and comm.Get_size() > 1:
        mine = tasks[comm.Get_rank() :: comm.Get_size()]
        results = [run_task(config, t) for t in mine]
        gathered = comm.allgather(results)
        return [r for part in gathered for r in part]
    t0 = time.perf_counter()
    results: list[dict] = []
    done = 0
    if jobs <= 1:
        for t in tasks:
            results.append(run_task(config, t))
            done += 1
            _status(stream, done, len(tasks), t0, t)
        return results
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(_run_task_args, (config, t)) for t in tasks]
        for fut in as_completed(futures):
            task, summary = fut.result()
            results.append(summary)
            done += 1
            _status(stream, done, len(tasks), t0, task)
    return results


def _status(stream, done: int, total: int, t0: float, task: SweepTask) -> None:
    if stream is None:
        return
    el = time.perf_counter() - t0
    eta = el / done * (total - done)
    print(
        f"sweep: {done}/{total} runs done (last φ = {task.porosity:.3f}, seed {task.seed}); "
        f"{el:.0f} s elapsed, ~{eta:.0f} s left",
        file=stream,
        flush=True,
    )


def mpi_comm():
    """The MPI world communicator when launched by mpirun with more than one rank, else None."""
    launched = any(k in os.environ for k in ("OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_RANK"))
    if not launched:
        return None
    try:
        from mpi4py import MPI
    except ImportError:
        return None
    return MPI.COMM_WORLD
