"""Porosity × realization sweeps: parallel processes (``--jobs``) or MPI ranks (``mpirun``).

Layout: ``OUT/phi_0.570/seed_0001/`` is one run folder (see :mod:`porenet.runner`; other
porosities than three-decimal ones get their exact decimal form, see :func:`run_folder`). A
rerun skips every finished run (one whose current ``summary.json`` says ``steady``, ``step cap``
or ``layer torn``) and resumes interrupted ones from their checkpoints, so a sweep can be
stopped and continued. A rerun with other options than the stored ones is refused, naming the
keys (the same curve file at another path is no other option: the run takes the new path); each
run folder is locked while a process writes it, so two sweeps on one folder never
write the same run.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import signal
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

from porenet.errors import InputError, SolverError, require_int
from porenet.io import check_output_dir, read_json, run_lock
from porenet.params import (
    MAX_INT,
    SimulationConfig,
    check_resources,
    load_config,
    memory_estimate,
)

#: most parallel processes ``--jobs`` accepts
MAX_JOBS = 256

#: terminal statuses: a rerun skips these runs ("layer torn": see porenet.errors.LayerTornError)
FINISHED = ("steady", "step cap", "layer torn")


@dataclass(frozen=True)
class SweepTask:
    """One run of a sweep. ``config``: this run's own base configuration, for a sweep that
    mixes cases in one pool (the report's sensitivity cases); None takes the sweep's."""

    porosity: float
    seed: int
    folder: Path
    config: SimulationConfig | None = None


#: largest sweep the command line accepts (porosities, and porosities × realizations)
MAX_POROSITIES = 10_000
MAX_RUNS = 10_000


def run_folder(out: str | Path, porosity: float, seed: int) -> Path:
    """``OUT/phi_0.570/seed_0001``: the folder of one run, distinct for distinct parameters.

    A porosity with at most three decimals keeps the historical three-decimal name; any other
    porosity is named by its shortest exact decimal form (``phi_0.5701``), so two porosities
    never share a folder.
    """
    short = f"{porosity:.3f}"
    name = short if float(short) == porosity else repr(float(porosity))
    return Path(out) / f"phi_{name}" / f"seed_{seed:04d}"


def parse_porosities(text: str) -> list[float]:
    """``0.57,0.60`` or ``0.57:0.80:0.03`` (start:stop:step, stop included when hit).

    Non-finite numbers and ranges of more than ``MAX_POROSITIES`` points are refused (with the
    count) before any list is built.
    """
    values: list[float] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if ":" in part:
                a, b, c = (float(v) for v in part.split(":"))
                if not all(math.isfinite(v) for v in (a, b, c)):
                    raise InputError(f"--porosity range {part!r} must hold finite numbers")
                if c <= 0:
                    raise InputError(f"porosity step {c} must be > 0")
                count = math.floor((b - a) / c + 1e-9) + 1 if b >= a else 0
                if count + len(values) > MAX_POROSITIES:
                    raise InputError(
                        f"--porosity range {part!r} gives {count} porosities; allowed at most "
                        f"{MAX_POROSITIES} in one sweep"
                    )
                n = int(round((b - a) / c))
                values.extend(round(a + k * c, 6) for k in range(n + 1) if a + k * c <= b + 1e-9)
            else:
                v = float(part)
                if not math.isfinite(v):
                    raise InputError(f"--porosity value {part!r} must be a finite number")
                values.append(v)
                if len(values) > MAX_POROSITIES:
                    raise InputError(
                        f"--porosity gives more than {MAX_POROSITIES} porosities; allowed at "
                        f"most {MAX_POROSITIES} in one sweep"
                    )
        except InputError:
            raise
        except (ValueError, OverflowError):
            raise InputError(
                f"--porosity {text!r}: expected numbers like 0.57,0.71 or 0.57:0.80:0.03"
            ) from None
    if not values:
        raise InputError("--porosity needs at least one value")
    return list(dict.fromkeys(values))  # a porosity given twice is one run, not two in one folder


def tasks_for(
    out: str | Path,
    porosities: list[float],
    realizations: int,
    first_seed: int = 1,
    config: SimulationConfig | None = None,
) -> list[SweepTask]:
    """The runs of ``porosities`` × ``realizations`` under ``out`` (see :class:`SweepTask` for
    ``config``)."""
    require_int("--realizations", realizations, 1, MAX_RUNS)
    require_int("--first-seed", first_seed, 0, MAX_INT - realizations)
    total = len(porosities) * realizations
    if total > MAX_RUNS:
        raise InputError(
            f"{len(porosities)} porosities x {realizations} realizations = {total} runs; "
            f"allowed at most {MAX_RUNS} in one sweep"
        )
    return [
        SweepTask(p, first_seed + r, run_folder(out, p, first_seed + r), config)
        for p in porosities
        for r in range(realizations)
    ]


def is_finished(folder: Path) -> bool:
    """Whether ``folder`` holds a finished run whose summary is current (a rerun skips it).

    A damaged file in the folder is an :class:`InputError` naming it; a summary that a later
    (stopped) resume or a raised step cap made stale is not finished.
    """
    from porenet.runner import SUMMARY, check_run_folder, summary_is_current

    s = folder / SUMMARY
    if not s.is_file():
        return False
    check_run_folder(folder)
    summary = read_json(s)
    return summary.get("status") in FINISHED and summary_is_current(folder, summary)


def task_config(config: SimulationConfig, task: SweepTask) -> SimulationConfig:
    """The configuration of one run of the sweep (curve path made absolute, as stored): the
    task's own base configuration if it has one, else the sweep's ``config``."""
    from porenet.runner import _absolute_curve

    if task.config is not None:
        config = task.config
    cfg = config.with_overrides({"network.porosity": task.porosity, "network.seed": task.seed})
    return _absolute_curve(cfg)


def stored_differences(
    config: SimulationConfig, task: SweepTask
) -> tuple[SimulationConfig, SimulationConfig, list[str]] | None:
    """The run folder's stored configuration, the requested one and the keys in which they
    differ (None when the folder holds no run). A curve path that differs only in where the
    same file is (same SHA-256) is no difference (:func:`porenet.runner.moved_curve`;
    :func:`run_task` then records the new path)."""
    from porenet.runner import CONFIG, config_differences, holds_run, moved_curve

    if not holds_run(task.folder):
        return None
    stored = load_config(task.folder / CONFIG)
    wanted = task_config(config, task)
    keys = config_differences(stored, wanted)
    if "curve" in keys and moved_curve(task.folder, stored, wanted):
        keys.remove("curve")
    return stored, wanted, keys


def check_stored_config(config: SimulationConfig, task: SweepTask) -> None:
    """Refuse a run folder that holds a run of another configuration, naming the keys (see
    :func:`stored_differences`)."""
    from porenet.runner import _describe, curve_difference

    found = stored_differences(config, task)
    if found is None:
        return
    stored, wanted, keys = found
    if keys:
        why = ""
        if "curve" in keys and stored.curve and wanted.curve:
            why = f" ({curve_difference(task.folder, wanted)})"
        raise InputError(
            f"{str(task.folder)!r} holds a run of another configuration: "
            f"{_describe(stored, wanted, keys)} (stored vs requested){why}; use another --out, "
            "or the stored options"
        )


def run_task(config: SimulationConfig, task: SweepTask) -> dict:
    """Run (or resume, or skip) one realization; returns its summary.

    The run folder is locked for the whole task (see :func:`porenet.io.run_lock`) and its
    stored configuration compared with the requested one under the lock.
    """
    from porenet.runner import (
        CHECKPOINT,
        SUMMARY,
        adopt_moved_curve,
        holds_run,
        resume_run,
        start_run,
    )

    created = [p for p in (task.folder, *task.folder.parents) if not p.exists()]
    task.folder.mkdir(parents=True, exist_ok=True)
    try:
        with run_lock(task.folder):
            check_stored_config(config, task)
            finished = is_finished(task.folder)  # also verifies the folder's files
            resumable = (task.folder / CHECKPOINT).is_file()
            if holds_run(task.folder):
                if not (finished or resumable):  # a summary without a checkpoint
                    raise InputError(
                        f"{str(task.folder)!r} holds a summary but no checkpoint; remove the folder"
                    )
                adopt_moved_curve(task.folder, task_config(config, task))
            if finished:
                return read_json(task.folder / SUMMARY) | {"skipped": True}
            if resumable:
                return resume_run(task.folder, progress=None)
            return start_run(task_config(config, task), task.folder, progress=None)
    except BaseException:
        for folder in created:  # a task that wrote nothing leaves no empty folders
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise


class _WorkerStop:
    """Whether this pool worker process must start no further task: it has seen an interrupt
    (Ctrl-C or SIGTERM) or had a run refused (``refusing``), or the parent has set ``halt``
    (the sweep was stopped or a run was refused elsewhere).

    The pool hands a worker its next task before the current one ends (tasks wait in its call
    queue, where the parent can no longer cancel them): a worker must refuse them ("not
    started"), or it keeps computing after the sweep ended. One flag per worker process, never
    set in the parent; ``halt`` is shared with the parent."""

    refusing = False
    # a shared flag without a lock (a worker killed while it held an Event's lock would
    # block every other worker and the parent), set by the parent
    halt = None


#: the parent's request to a pool worker to exit once it is idle (see _end_workers): its
#: default action (the process ends) between tasks, ignored during one. A handler could not
#: do it: the signal may be taken by another thread of the worker, and the main thread,
#: waiting for its next task in a read, would never run the handler.
EXIT_WHEN_IDLE = signal.SIGUSR1


def _note_stop(signum, frame) -> None:
    """A pool worker's handler between runs: only a flag (an exception raised in the pool's
    worker loop kills the worker, and the pool is then broken)."""
    _WorkerStop.refusing = True


def _worker_signals(sigint_ignored: bool, halt=None) -> None:
    """A pool worker notes Ctrl-C (unless the parent ignored it) and SIGTERM as a flag; a
    run's own stop_requests takes both over while the run steps. ``EXIT_WHEN_IDLE`` ends an
    idle worker at once."""
    signal.signal(signal.SIGINT, signal.SIG_IGN if sigint_ignored else _note_stop)
    signal.signal(signal.SIGTERM, _note_stop)
    signal.signal(EXIT_WHEN_IDLE, signal.SIG_DFL)
    _WorkerStop.halt = halt


def _halted() -> bool:
    return _WorkerStop.refusing or (_WorkerStop.halt is not None and bool(_WorkerStop.halt.value))


def _run_task_args(args: tuple[SimulationConfig, SweepTask]) -> tuple[SweepTask, dict]:
    signal.signal(EXIT_WHEN_IDLE, signal.SIG_IGN)
    try:
        return _run_in_worker(*args)
    finally:
        signal.signal(EXIT_WHEN_IDLE, signal.SIG_DFL)


def _run_in_worker(config: SimulationConfig, task: SweepTask) -> tuple[SweepTask, dict]:
    from porenet.runner import stop_requests

    summary = {"status": "not started", "folder": str(task.folder)}
    if _halted():
        return task, summary
    request = None
    try:
        with stop_requests() as request:
            if not _halted():  # (a stop before the block took the signals over is noted)
                summary = run_task(config, task)
    except KeyboardInterrupt:
        summary = {"status": "interrupted", "folder": str(task.folder)}
    except BaseException:  # a refused run: this worker starts nothing before the parent knows
        _WorkerStop.refusing = True
        raise
    # request read after the block: a stop until the handlers went back counts
    if summary.get("status") == "interrupted" or (request is not None and request.pending):
        _WorkerStop.refusing = True
    return task, summary


#: what a sweep's run reports when a stop (Ctrl-C, SIGTERM) ended or prevented it
STOPPED = ("interrupted", "not started")


def run_sweep(
    config: SimulationConfig,
    tasks: list[SweepTask],
    jobs: int = 1,
    stream=sys.stderr,
    out: str | Path | None = None,
) -> list[dict]:
    """Run all tasks; under MPI with more than one rank, rank r takes tasks r, r+size, …

    Before anything runs: every task's configuration is validated, the output folder is
    checked (``out``, default the folder of each case the tasks belong to), the memory of
    ``jobs`` simultaneous runs of the sweep's largest run is estimated, and every existing
    run folder is verified (readable files, the same configuration as requested). Tasks with
    their own configuration (:class:`SweepTask`) run in the same pool, in the order given.
    """
    require_int("--jobs", jobs, 1, MAX_JOBS)
    for t in tasks:  # validate every configuration before starting anything
        task_config(config, t)
    outs = [out] if out is not None else list(dict.fromkeys(t.folder.parent.parent for t in tasks))
    for folder in outs:
        check_output_dir(folder)
    comm = mpi_comm()
    parallel = comm.Get_size() if comm is not None and comm.Get_size() > 1 else jobs
    if tasks:
        # the largest run of the sweep (its cases may differ in grains and in step cap)
        check_resources(
            max((task_config(config, t) for t in tasks), key=memory_estimate),
            runs=min(parallel, len(tasks)),
        )
    for t in tasks:
        check_stored_config(config, t)
        is_finished(t.folder)  # a damaged folder is reported now, not after hours of runs
    if comm is not None and comm.Get_size() > 1:
        return _on_ranks(comm, config, tasks)
    t0 = time.perf_counter()
    results: list[dict] = []
    done = 0

    def report(task: SweepTask, summary: dict) -> None:
        nonlocal done
        results.append(summary)
        if summary.get("status") in FINISHED:
            done += 1
            _status(stream, done, len(tasks), t0, task)

    if jobs <= 1:
        stopped = _until_interrupted(config, tasks, report)[1]
    else:
        _in_pool(config, tasks, jobs, report)  # raises KeyboardInterrupt when stopped
        # a stop that only one worker saw (sent to it alone)
        stopped = any(r.get("status") in STOPPED for r in results)
    if stopped:
        raise KeyboardInterrupt  # the sweep ends as Ctrl-C ends a command (exit code 130)
    return results


#: the errors a refused run raises on every MPI rank as themselves (any other: RuntimeError)
_RANK_ERRORS = {c.__name__: c for c in (InputError, SolverError)}


def _on_ranks(comm, config: SimulationConfig, tasks: list[SweepTask]) -> list[dict]:
    """Rank r runs tasks r, r+size, …; every rank reaches the exchange of results, also when
    its runs were stopped or refused, so no rank waits there for ever. A refused run on any
    rank (an :class:`InputError` or another error) is raised on every rank, naming the rank;
    a stop on any rank stops the sweep on every rank. A rank that has done its share waits in
    the exchange with its stop handlers in place (a SIGTERM to every rank, as a batch system
    sends, would otherwise kill it, and mpirun the rest)."""
    from porenet.runner import StopRequest, stop_requests

    error: BaseException | None = None
    mine: tuple[list[dict], bool] = ([], False)
    with contextlib.ExitStack() as block:
        request = StopRequest()  # (in case the block's start fails: PETSc starts there)
        try:
            request = block.enter_context(stop_requests())
            mine = _until_interrupted(config, tasks[comm.Get_rank() :: comm.Get_size()])
        except KeyboardInterrupt:  # a repeated stop raised at once
            mine = ([], True)
        except Exception as exc:  # reported after the exchange
            error = exc
        finally:
            request.closing = True  # from here a repeat only sets the flag: the exchange runs
        # what a failed run says: (InputError, SolverError or another error, its message)
        kind = next((c for c in _RANK_ERRORS.values() if isinstance(error, c)), RuntimeError)
        refusal = None if error is None else (kind.__name__, str(error))
        parts = comm.allgather(((mine[0], mine[1] or request.pending), refusal))
    if error is not None:
        raise error
    for rank, (_, other) in enumerate(parts):
        if other is not None:
            name, msg = other
            kind = _RANK_ERRORS.get(name, RuntimeError)
            raise kind(f"MPI rank {rank}: {msg}")
    if request.pending or any(stopped for (_, stopped), _ in parts):
        raise KeyboardInterrupt
    return [r for (part, _), _ in parts for r in part]


def _until_interrupted(
    config: SimulationConfig, tasks: list[SweepTask], report=None
) -> tuple[list[dict], bool]:
    """Run the tasks one after the other until one ends interrupted (Ctrl-C, SIGTERM); one
    that arrives between runs also starts no further run. Returns the summaries and whether
    the sweep was stopped. Never raises KeyboardInterrupt (under MPI every rank must reach
    the exchange of results): an interrupted start counts as an interrupted run."""
    from porenet.runner import stop_requests

    results: list[dict] = []
    with stop_requests() as request:
        for t in tasks:
            if request.pending:
                break
            try:
                summary = run_task(config, t)
            except KeyboardInterrupt:
                summary = {"status": "interrupted", "folder": str(t.folder)}
            results.append(summary)
            if report is not None:
                report(t, summary)
            if summary.get("status") == "interrupted":
                return results, True
    return results, request.pending  # read after the block: a stop until then counts


def _in_pool(config: SimulationConfig, tasks: list[SweepTask], jobs: int, report) -> None:
    """The tasks in a pool of ``jobs`` worker processes, ``report`` called in the parent as
    each ends. On Ctrl-C or SIGTERM to the parent nothing new starts and the running workers
    get SIGTERM, which stops their runs cleanly ("interrupted", resumable). A refused run also
    starts nothing new; the runs under way then end by themselves, unless a stop arrives
    meanwhile. The parent only waits and polls the stop flag, from before the pool starts to
    after it has shut down (PETSc is not started here: the workers are forked from this
    process)."""
    import multiprocessing

    from porenet.runner import stop_requests

    sigint_ignored = signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    context = multiprocessing.get_context()
    halt = context.RawValue(ctypes.c_bool, False)
    with stop_requests(start_petsc=False) as request:
        with ProcessPoolExecutor(
            max_workers=min(jobs, max(len(tasks), 1)),
            mp_context=context,
            initializer=_worker_signals,
            initargs=(sigint_ignored, halt),
        ) as pool:
            futures = [pool.submit(_run_task_args, (config, t)) for t in tasks]
            try:
                waiting = set(futures)
                while waiting:
                    ended, waiting = wait(waiting, timeout=0.2, return_when=FIRST_COMPLETED)
                    stopped = False
                    for fut in sorted(ended, key=futures.index):
                        task, summary = fut.result()
                        report(task, summary)
                        stopped |= summary.get("status") in STOPPED  # a worker's own stop
                    if request.pending or stopped:
                        raise KeyboardInterrupt
            except BaseException as exc:
                halt.value = True  # the workers refuse the tasks queued to them
                for fut in futures:
                    fut.cancel()
                workers = list((getattr(pool, "_processes", None) or {}).values())
                stop = isinstance(exc, (KeyboardInterrupt, BrokenProcessPool))
                _wait_for_runs(workers, futures, request, stop=stop)
                if isinstance(exc, BrokenProcessPool) or getattr(pool, "_broken", False):
                    _end_workers(workers)
                raise
    if request.pending:  # while the pool shut down, after the last run had ended
        raise KeyboardInterrupt


def _signal_workers(workers, sig: int) -> None:
    for proc in workers:
        with contextlib.suppress(OSError, ValueError, AttributeError):
            if proc.exitcode is None:  # (not reaped yet: the pid is still this worker's)
                os.kill(proc.pid, sig)


def _wait_for_runs(workers, futures, request, stop: bool) -> None:
    """Wait until the runs under way have ended; send the workers SIGTERM (once) on a stop,
    or when one arrives while waiting."""
    sent = False
    waiting = {f for f in futures if not f.done()}
    while waiting:
        if (stop or request.pending) and not sent:
            _signal_workers(workers, signal.SIGTERM)
            sent = True
        _, waiting = wait(waiting, timeout=0.2)


def _end_workers(workers) -> None:
    """After a worker died (a crash, the out-of-memory killer) the pool is broken: it sends no
    more tasks or shutdown requests, and ends the other workers with SIGTERM, which here only
    stops their runs (the pool then waits for them for ever; Python 3.12). So: stop their runs,
    then ask each to exit once idle (``EXIT_WHEN_IDLE``), until all have."""
    from multiprocessing.connection import wait as wait_for_exit

    _signal_workers(workers, signal.SIGTERM)
    alive = list(workers)
    while alive:  # a worker has exited when its sentinel is ready (whoever reaped it)
        _signal_workers(alive, EXIT_WHEN_IDLE)
        ended = wait_for_exit([p.sentinel for p in alive], timeout=0.2)
        alive = [p for p in alive if p.sentinel not in ended]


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
