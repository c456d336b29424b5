"""Run folders: start, checkpoint, resume, finish (the glue between Simulation and disk).

``start_run`` refuses a folder that already holds a run (use ``resume_run``).

Checkpoints are written every ``run.checkpoint_every`` steps (and at step 0), atomically, and
only there: the pressure solver is rebuilt at exactly those steps, so a run resumed from a
checkpoint repeats the uninterrupted run bit for bit. When a run stops elsewhere (the step cap,
the steady state, or Ctrl-C), its current state is saved in ``state_final.npz`` and
``summary.json`` (status ``step cap``, ``steady`` or ``interrupted``) and ``resume_run``
continues from the last checkpoint, recomputing at most ``checkpoint_every − 1`` steps, so
the result is still identical to an uninterrupted run. Snapshots (``run.snapshot_every``,
:mod:`porenet.snapshots`) after that checkpoint are removed on resume and written again.
"""

from __future__ import annotations

import contextlib
import csv
import io
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from porenet.errors import InputError, LayerTornError
from porenet.io import (
    check_output_dir,
    clean_orphans,
    provenance,
    read_csv_table,
    read_json,
    read_npz,
    run_lock,
    sha256_of,
    write_json_atomic,
    write_npz_atomic,
    write_text_atomic,
)
from porenet.params import SimulationConfig, check_resources, config_to_toml, load_config
from porenet.simulation import (
    SERIES,
    Simulation,
    interval_pairs,
    run_time_arrays,
    unrecorded_origin,
)
from porenet.snapshots import (
    drop_after,
    is_snapshot_step,
    remove_all,
    snapshot_files,
    write_snapshot,
)

CONFIG, CHECKPOINT, FINAL, SERIES_CSV, SUMMARY, PROVENANCE = (
    "config.toml",
    "checkpoint.npz",
    "state_final.npz",
    "timeseries.csv",
    "summary.json",
    "provenance.json",
)


@dataclass
class Progress:
    """One-line status on a stream every ``every`` seconds: steps, steps/s, steady measure."""

    stream: TextIO | None = sys.stderr
    every: float = 2.0
    _last: float = 0.0
    _t0: float = 0.0
    _s0: int = 0

    def __call__(self, sim: Simulation, diag: Any) -> None:
        if self.stream is None:
            return
        now = time.perf_counter()
        if self._t0 == 0.0:
            self._t0, self._last, self._s0 = now, now, sim.state.step
            return
        if now - self._last < self.every:
            return
        self._last = now
        rate = (sim.state.step - self._s0) / max(now - self._t0, 1e-9)
        cap = sim.config.run.max_steps
        frac = sim.state.step / cap if cap else 1.0
        bar = "#" * int(20 * frac) + "." * (20 - int(20 * frac))
        tol = sim.config.run.steady_tol
        print(
            f"\r[{bar}] step {sim.state.step}/{cap}  {rate:7.0f} steps/s  "
            f"steady measure {diag.measure / sim.diameter:.2e} d (tol {tol:g} d)  "
            f"κ/κ0 {diag.kappa_over_kappa0:.4g}",
            end="",
            file=self.stream,
            flush=True,
        )

    def close(self) -> None:
        if self.stream is not None and self._t0:
            print(file=self.stream, flush=True)


class RunStoppedError(InputError):
    """A run met an error of its parameters while stepping (e.g. a fixed dt so large that a
    step moves grains across the box); the folder keeps its checkpoint of ``checkpoint_step``."""

    def __init__(self, step: int, checkpoint_step: int, reason: str, out: Path) -> None:
        self.step, self.checkpoint_step, self.reason, self.out = step, checkpoint_step, reason, out
        super().__init__(
            f"the run stopped at step {step}: {reason} ({str(out)!r} keeps its checkpoint of "
            f"step {checkpoint_step}; change the parameters and start a new run)"
        )

    def __reduce__(self):  # picklable, for sweep worker processes
        return (type(self), (self.step, self.checkpoint_step, self.reason, self.out))


def curve_for(config: SimulationConfig, folder: str | Path | None = None):
    """The permeability curve of ``config``; a relative ``curve`` path is taken relative to the
    run folder ``folder`` when given (a run folder reproduces itself from any directory)."""
    from porenet.curve import PermeabilityCurve

    return PermeabilityCurve.load(_curve_path(config, folder) or None)


def _curve_path(config: SimulationConfig, folder: str | Path | None) -> str:
    if not config.curve or folder is None or Path(config.curve).is_absolute():
        return config.curve
    return str(Path(folder) / config.curve)


def _absolute_curve(config: SimulationConfig) -> SimulationConfig:
    """``config`` with its curve path made absolute (relative to the working directory, as the
    user meant it), so the run folder finds it again from anywhere."""
    if not config.curve or Path(config.curve).is_absolute():
        return config
    return config.with_overrides({"curve": str(Path(config.curve).resolve())})


def holds_run(out: str | Path) -> bool:
    """Whether ``out`` holds a run (a checkpoint or a summary)."""
    out = Path(out)
    return (out / CHECKPOINT).exists() or (out / SUMMARY).exists()


def start_run(config: SimulationConfig, out: str | Path, progress: Progress | None = None) -> dict:
    """Start a run of ``config`` in the new folder ``out`` and drive it (see the module docstring).

    Everything is validated before anything is written or computed: the output path, the
    memory estimate, the curve, the initial network. A relative curve path is recorded as an
    absolute one.
    """
    out = Path(out)
    check_output_dir(out)
    if holds_run(out):
        raise InputError(
            f"output folder {str(out)!r} already holds a run; use 'porenet resume {out}' "
            "or choose another --out"
        )
    check_resources(config)
    config = _absolute_curve(config)
    curve = curve_for(config)
    # validates everything before anything is written
    sim = _honouring_stops(lambda: Simulation(config, curve=curve))
    created = [p for p in (out, *out.parents) if not p.exists()]
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--out {str(out)!r} cannot be created: {exc.strerror}") from None
    try:
        return _start_in(sim, out, curve, progress)
    except RunStoppedError as exc:
        if exc.checkpoint_step > 0:
            raise
        # nothing but the initial state was saved: leave no folder that holds a dead run
        for name in (CONFIG, PROVENANCE, CHECKPOINT):
            (out / name).unlink(missing_ok=True)
        remove_all(out)
        for folder in created:
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise InputError(
            f"the run stopped at step {exc.step}: {exc.reason} (nothing was kept in {str(out)!r})"
        ) from None


def _start_in(sim: Simulation, out: Path, curve, progress: Progress | None) -> dict:
    config = sim.config
    with run_lock(out):
        if holds_run(out):  # another process started it meanwhile
            raise InputError(f"output folder {str(out)!r} already holds a run")
        clean_orphans(out)
        remove_all(out)  # snapshots left by a run whose other files were removed
        curve_path = curve.source if getattr(curve, "source", None) else None
        with deferred_signals():  # the three files of a new run folder are written together
            write_text_atomic(out / CONFIG, config_to_toml(config))
            write_json_atomic(
                out / PROVENANCE,
                provenance(
                    {
                        "seed": config.network.seed,
                        "curve_file": str(curve_path) if curve_path else None,
                        "curve_sha256": sha256_of(curve_path) if curve_path else None,
                        "curve_provisional": bool(getattr(curve, "provisional", False)),
                    }
                ),
            )
            write_checkpoint(sim, out)
            if is_snapshot_step(0, config.run.snapshot_every):
                write_snapshot_of(sim, out)
        return _drive(sim, out, progress)


def resume_run(
    out: str | Path,
    progress: Progress | None = None,
    max_steps: int | None = None,
    *,
    allow_changed_curve: bool = False,
) -> dict:
    """Continue the run in ``out`` from its last checkpoint (``max_steps`` raises the cap).

    The folder is verified before anything on disk changes: its files are readable, the
    configuration agrees with the checkpoint and the provenance (seed, geometry, Δp, ...), and
    the permeability curve is the one the run started with (its SHA-256), unless
    ``allow_changed_curve``, which the provenance then records. A failed resume changes
    nothing; a started one first removes the previous ``summary.json``, so a resume that is
    killed leaves no stale summary behind.
    """
    out = Path(out)
    if not (out / CONFIG).is_file() or not (out / CHECKPOINT).is_file():
        raise InputError(f"{str(out)!r} is not a run folder (needs {CONFIG} and {CHECKPOINT})")
    check_output_dir(out, what="run folder")
    with run_lock(out):
        stored = check_run_folder(out)  # also compares config.toml with the checkpoint
        config = stored
        if max_steps is not None:
            config = config.with_overrides({"run.max_steps": max_steps})
        check_resources(config)
        arrays = read_npz(out / CHECKPOINT)
        prov = read_json(out / PROVENANCE) if (out / PROVENANCE).is_file() else {}
        if not isinstance(prov, dict):
            raise InputError(f"file {str(out / PROVENANCE)!r} is damaged (not a JSON object)")
        loaded = (
            config.with_overrides({"curve": _curve_path(config, out)}) if config.curve else config
        )
        curve = curve_for(loaded)
        changed = _curve_change(out, prov, curve, allow_changed_curve)
        sim = _honouring_stops(lambda: Simulation.from_checkpoint(loaded, arrays, curve=curve))
        # verified: from here on the folder changes
        clean_orphans(out)
        with deferred_signals():
            (out / SUMMARY).unlink(missing_ok=True)
            if config != stored:
                rewrite_config(out, config)
            if changed is not None:
                prov.setdefault("curve_changes", []).append(changed)
                write_json_atomic(out / PROVENANCE, prov)
            # the steps after the checkpoint are recomputed: so are their snapshots
            drop_after(out, sim.state.step)
            step = sim.state.step
            if is_snapshot_step(step, config.run.snapshot_every) and not any(
                s == step for s, _ in snapshot_files(out)
            ):
                write_snapshot_of(sim, out)
        return _drive(sim, out, progress)


def recorded_curve_sha256(prov: dict) -> str | None:
    """The SHA-256 of the curve a run uses now: the provenance's, or its latest allowed change."""
    recorded = prov.get("curve_sha256")
    for change in prov.get("curve_changes", []) or []:
        if isinstance(change, dict) and change.get("curve_sha256"):
            recorded = change["curve_sha256"]
    return recorded


def curve_difference(out: str | Path, wanted: SimulationConfig) -> str:
    """Why ``wanted``'s curve file is not the run's, for a refusal message: its SHA-256 differs
    from the one the run recorded, or the run recorded none (or the file is missing)."""
    out = Path(out)
    prov = read_json(out / PROVENANCE) if (out / PROVENANCE).is_file() else None
    recorded = recorded_curve_sha256(prov) if isinstance(prov, dict) else None
    path = Path(_curve_path(wanted, out)) if wanted.curve else None
    if not recorded:
        return "the run folder records no SHA-256 of its curve to compare the file with"
    if path is None or not path.is_file():
        return "the requested curve file does not exist"
    return f"the requested file's SHA-256 {sha256_of(path)[:12]}… is not the run's {recorded[:12]}…"


def moved_curve(out: str | Path, stored: SimulationConfig, wanted: SimulationConfig) -> bool:
    """Whether ``wanted`` differs from the run's ``stored`` configuration in where its curve
    file is and not in what it holds: both name a curve, the paths differ, and the file at the
    wanted path has the SHA-256 the run's provenance records (a copied or moved run folder, a
    checkout elsewhere). Only the curve path is compared: call it for that key."""
    out = Path(out)
    if not stored.curve or not wanted.curve or stored.curve == wanted.curve:
        return False
    if not (out / PROVENANCE).is_file():
        return False
    prov = read_json(out / PROVENANCE)
    recorded = recorded_curve_sha256(prov) if isinstance(prov, dict) else None
    path = Path(_curve_path(wanted, out))
    return bool(recorded) and path.is_file() and sha256_of(path) == recorded


def rewrite_config(out: str | Path, config: SimulationConfig) -> None:
    """Write ``config`` to the run folder's ``config.toml`` (atomically), keeping the file's
    access and modification times: its modification time marks when the run started (the
    report's run times read it), which a raised cap or a moved curve does not change."""
    path = Path(out) / CONFIG
    times = path.stat()
    write_text_atomic(path, config_to_toml(config))
    os.utime(path, ns=(times.st_atime_ns, times.st_mtime_ns))


def adopt_moved_curve(out: str | Path, wanted: SimulationConfig) -> bool:
    """Point the run folder's ``config.toml`` at ``wanted``'s curve path when
    :func:`moved_curve` holds (the provenance records the move under ``curve_moves``), so that
    its resumes find the file there; returns whether it did. Call it holding the run's lock."""
    out = Path(out)
    stored = load_config(out / CONFIG)
    if not moved_curve(out, stored, wanted):
        return False
    prov = read_json(out / PROVENANCE)
    move = {"from": stored.curve, "to": wanted.curve, "curve_sha256": recorded_curve_sha256(prov)}
    prov.setdefault("curve_moves", []).append(move)
    with deferred_signals():  # config.toml first: a provenance without the move is still true
        rewrite_config(out, stored.with_overrides({"curve": wanted.curve}))
        write_json_atomic(out / PROVENANCE, prov)
    return True


def _curve_change(out: Path, prov: dict, curve, allow: bool) -> dict | None:
    """Compare the curve file with the SHA-256 the provenance recorded; return the record of an
    allowed change (None when unchanged), raise :class:`InputError` for a refused one."""
    recorded = recorded_curve_sha256(prov)
    source = getattr(curve, "source", None)
    if not recorded or not source:
        return None
    now = sha256_of(source)
    if now == recorded:
        return None
    if not allow:
        raise InputError(
            f"the permeability curve {source!r} has changed since {str(out)!r} was started "
            f"(SHA-256 {now[:12]}…, the run used {recorded[:12]}…): restore it, or resume with "
            "--allow-changed-curve to continue with the new one (the provenance records it)"
        )
    return {"curve_file": source, "curve_sha256": now, "previous_sha256": recorded}


def write_checkpoint(sim: Simulation, out: Path) -> None:
    """The checkpoint: the simulation's arrays and the configuration it ran with (TOML text),
    which ``resume_run`` compares with ``config.toml``."""
    arrays = sim.checkpoint_arrays()
    arrays[CHECKPOINT_CONFIG] = np.array(config_to_toml(sim.config))
    # a Ctrl-C or SIGTERM inside numpy's zip writer would leave it half-closed (its __del__
    # then prints a traceback at exit): the signal waits until the file is complete
    with deferred_signals():
        write_npz_atomic(out / CHECKPOINT, **arrays)


def restart_run_time(out: str | Path) -> None:
    """Count the run time of the run in ``out`` from its checkpoint's step on (run time 0, the
    split cleared): for a copy of another run's folder, whose steps so far were computed, and
    timed, for that run. Physics unchanged: a resume is still bit-identical."""
    out = Path(out)
    arrays = read_npz(out / CHECKPOINT)
    arrays |= run_time_arrays(0.0, int(arrays["step"]), {}, 0, "copy", [])
    with deferred_signals():
        write_npz_atomic(out / CHECKPOINT, **arrays)


def write_snapshot_of(sim: Simulation, out: Path) -> None:
    """The snapshot of the current step (:mod:`porenet.snapshots`), Ctrl-C held back."""
    st = sim.state
    with deferred_signals():
        write_snapshot(out, st.step, st.time, st.positions, sim.diameter, (sim.lx, sim.ly))


def _with_snapshots(sim: Simulation, out: Path, progress: Progress | None):
    """The per-step callback: the snapshot when one is due, then the progress line."""
    every = sim.config.run.snapshot_every
    if every <= 0:
        return progress

    def on_step(s: Simulation, diag: Any) -> None:
        if is_snapshot_step(s.state.step, every):
            write_snapshot_of(s, out)
        if progress is not None:
            progress(s, diag)

    return on_step


#: configuration keys a resume may change (``--max-steps``); ``curve`` is checked by its hash
RESUMABLE_KEYS = ("run.max_steps", "curve")
CHECKPOINT_CONFIG = "run_config_toml"


def config_differences(a: SimulationConfig, b: SimulationConfig) -> list[str]:
    """The dotted keys whose values differ between two configurations."""
    da, db = a.to_dict(), b.to_dict()
    keys = []
    for section, values in da.items():
        if isinstance(values, dict):
            keys += [f"{section}.{k}" for k, v in values.items() if db[section].get(k) != v]
        elif db.get(section) != values:
            keys.append(section)
    return keys


def _describe(a: SimulationConfig, b: SimulationConfig, keys: list[str]) -> str:
    da, db = a.to_dict(), b.to_dict()

    def get(d, key):
        section, _, name = key.partition(".")
        return d[section][name] if name else d[section]

    return ", ".join(f"{k} = {get(da, k)!r} vs {get(db, k)!r}" for k in keys)


def check_checkpoint_matches(out: Path, config: SimulationConfig, arrays: dict) -> None:
    """Refuse a ``config.toml`` that no longer describes the checkpoint, naming the keys."""
    where = f"{str(out / CONFIG)!r} does not match {str(out / CHECKPOINT)!r}"
    if CHECKPOINT_CONFIG in arrays:
        try:
            import tomllib

            from porenet.params import config_from_dict

            ran = config_from_dict(tomllib.loads(str(arrays[CHECKPOINT_CONFIG])))
        except (InputError, ValueError) as exc:
            raise InputError(f"file {str(out / CHECKPOINT)!r} is damaged: {exc}") from None
        keys = [k for k in config_differences(config, ran) if k not in RESUMABLE_KEYS]
        if keys:
            raise InputError(
                f"{where}: {_describe(config, ran, keys)} (config.toml vs the checkpoint); "
                "restore config.toml or start a new run"
            )
    try:
        diameter = float(arrays["diameter"])
        box = [float(v) for v in np.asarray(arrays["box"]).ravel()]
        n = int(np.asarray(arrays["positions"]).shape[0])
    except (KeyError, TypeError, ValueError, IndexError):
        raise InputError(f"file {str(out / CHECKPOINT)!r} is damaged (no grain geometry)") from None
    lx, ly = config.box
    checks = [
        ("grains.diameter", diameter == config.grains.diameter, config.grains.diameter, diameter),
        (
            "network.nx, network.ny, network.porosity (the box)",
            len(box) == 2 and np.allclose(box, [lx, ly], rtol=1e-12, atol=0.0),
            [lx, ly],
            box,
        ),
        (
            "network.nx * network.ny",
            n == config.network.nx * config.network.ny,
            config.network.nx * config.network.ny,
            n,
        ),
    ]
    for key, ok, want, got in checks:
        if not ok:
            raise InputError(f"{where}: {key} gives {want!r}, the checkpoint holds {got!r}")


def check_run_folder(out: str | Path) -> SimulationConfig:
    """Verify that every file of the run folder ``out`` that exists is readable and whole;
    return its configuration. Raises :class:`InputError` naming the first damaged file."""
    out = Path(out)
    config = load_config(out / CONFIG)
    if (out / PROVENANCE).is_file():
        prov = read_json(out / PROVENANCE)
        if not isinstance(prov, dict):
            raise InputError(f"file {str(out / PROVENANCE)!r} is damaged (not a JSON object)")
        if isinstance(prov.get("seed"), int) and prov["seed"] != config.network.seed:
            raise InputError(
                f"{str(out / CONFIG)!r} does not match {str(out / PROVENANCE)!r}: network.seed "
                f"= {config.network.seed} vs {prov['seed']} (config.toml vs the provenance)"
            )
    summary = read_json(out / SUMMARY) if (out / SUMMARY).is_file() else None
    if summary is not None and not (isinstance(summary, dict) and "status" in summary):
        raise InputError(f"file {str(out / SUMMARY)!r} is damaged (no run status)")
    if (out / CHECKPOINT).is_file():
        check_checkpoint_matches(out, config, read_npz(out / CHECKPOINT))
    if (out / FINAL).is_file():
        final = read_npz(out / FINAL)
        if "positions" not in final or "step" not in final:
            raise InputError(f"file {str(out / FINAL)!r} is damaged (no positions or step)")
    if (out / SERIES_CSV).is_file():
        table = read_csv_table(out / SERIES_CSV, SERIES)
        if summary is not None and isinstance(summary.get("steps"), int):
            if len(table) != summary["steps"]:
                raise InputError(
                    f"file {str(out / SERIES_CSV)!r} is damaged: {len(table)} rows, "
                    f"{SUMMARY} says {summary['steps']} steps"
                )
    return config


def summary_is_current(out: str | Path, summary: dict) -> bool:
    """Whether ``summary.json`` describes the run's latest state (not one a later, killed
    resume went beyond, and not a step cap that ``config.toml`` has since raised)."""
    out = Path(out)
    steps = summary.get("steps")
    if not isinstance(steps, int):
        return False
    if (out / CHECKPOINT).is_file():
        try:
            with np.load(out / CHECKPOINT, allow_pickle=False) as data:
                if int(data["step"]) > steps:
                    return False
        except Exception:
            return False
    if summary.get("status") == "step cap":
        return steps >= load_config(out / CONFIG).run.max_steps
    return True


@dataclass
class StopRequest:
    """A Ctrl-C or SIGTERM seen inside ``stop_requests``."""

    pending: bool = False
    at: float = 0.0  # time.monotonic() of the first one
    closing: bool = False  # the handlers are being put back: a repeat no longer raises


REPEAT_STOPS_AT_ONCE = 1.0  # s: a repeat this much later raises at once (a person pressing again)


def _handled(sig: int) -> bool:
    """Whether to take ``sig`` over: not when it is ignored (a process started in the
    background with Ctrl-C ignored goes on ignoring it), nor, for Ctrl-C, when a handler
    Python cannot put back (one installed by C code) has it."""
    h = signal.getsignal(sig)
    return h is not signal.SIG_IGN and (h is not None or sig == signal.SIGTERM)


@contextlib.contextmanager
def stop_requests(start_petsc: bool = True) -> Iterator[StopRequest]:
    """Inside the block Ctrl-C and SIGTERM only ask to stop: the handler sets a flag that the
    step loop (or the sweep's loop) checks.

    A KeyboardInterrupt raised from a signal handler lands wherever Python happens to be:
    inside a numba/llvmlite ctypes callback, a ``__del__`` or a weakref callback (a kernel
    compiling on first use) Python prints "Exception ignored" and drops it, and the run went
    on to the end (CI saw this). A repeat at least ``REPEAT_STOPS_AT_ONCE`` later raises at
    once, for a step that takes long (kernels compiling); if that raise is lost too, the flag
    still stops the run at the step's end. Nested blocks share the outermost one's request
    (a stop seen between a sweep's runs, or at a run's start-up, stops the sweep). PETSc
    replaces the SIGTERM handler when it starts, so it is started first (``start_petsc``; a
    sweep's parent, which forks workers, must not), and the handler from before PETSc is put
    back at the end. Main thread only."""
    # nested (a sweep's loop around a run): one request for both; the outer block may have
    # taken only one of the two signals (the other ignored)
    handlers = (signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT))
    outer = next((h.stop_request for h in handlers if hasattr(h, "stop_request")), None)
    if outer is not None:
        yield outer
        return
    request = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield request
        return

    def handler(signum, frame):
        now = time.monotonic()
        if not request.pending:
            request.pending, request.at = True, now
        elif now - request.at >= REPEAT_STOPS_AT_ONCE and not request.closing:
            raise KeyboardInterrupt

    handler.stop_request = request
    signals = [s for s in (signal.SIGTERM, signal.SIGINT) if _handled(s)]
    before = {s: signal.getsignal(s) for s in signals}
    if start_petsc:
        _initialise_petsc()
    for s in signals:
        signal.signal(s, handler)
    try:
        yield request
    finally:
        request.closing = True
        for s, h in before.items():
            signal.signal(s, signal.SIG_DFL if h is None else h)


def _honouring_stops(make: Callable[[], Simulation]) -> Simulation:
    """``make()`` (a simulation set up: kernels compile or load here on first use) under
    :func:`stop_requests`; a request seen meanwhile raises KeyboardInterrupt once it is done."""
    with stop_requests() as request:
        sim = make()
    if request.pending:
        raise KeyboardInterrupt
    return sim


def _stopping_on_request(request: StopRequest, then: Callable[[Simulation, Any], None] | None):
    """The per-step callback ``then``, after which a pending stop request ends the run."""

    def on_step(s: Simulation, diag: Any) -> None:
        if then is not None:
            then(s, diag)
        if request.pending:
            raise KeyboardInterrupt

    return on_step


def _initialise_petsc() -> None:
    """Start PETSc now if it is installed (it replaces the SIGTERM handler when it starts)."""
    try:
        from porenet.cholesky import import_petsc

        import_petsc()
    except (ImportError, InputError):
        pass


@contextlib.contextmanager
def deferred_signals() -> Iterator[list[int]]:
    """Hold back Ctrl-C and SIGTERM inside the block (files written there stay consistent);
    a signal that arrived is raised as KeyboardInterrupt when the block ends normally."""
    caught: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield caught
        return
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    old = {s: h for s, h in old.items() if h is not signal.SIG_IGN}  # ignored stays ignored

    def hold(signum, frame):
        caught.append(signum)

    for s in old:
        signal.signal(s, hold)
    try:
        yield caught
    finally:
        for s, h in old.items():
            signal.signal(s, signal.SIG_DFL if h is None else h)
    if caught:
        raise KeyboardInterrupt


def _drive(sim: Simulation, out: Path, progress: Progress | None) -> dict:
    t0 = time.perf_counter()
    start_step, earlier = sim.state.step, sim.run_time_s  # the checkpoint's run time
    sim.begin_sitting()
    status = "step cap"
    # the whole stop, final files included, inside stop_requests: a signal between the run
    # and the held-back writing of the final files does not kill the process
    with stop_requests() as request:
        closing = request.closing  # (a request shared with a sweep's loop goes on after)
        try:
            if request.pending:  # seen at start-up
                raise KeyboardInterrupt
            if sim.is_steady:
                status = "steady"
            else:
                status = sim.run(
                    on_step=_stopping_on_request(request, _with_snapshots(sim, out, progress)),
                    should_checkpoint=lambda s: write_checkpoint(s, out),
                )
            if request.pending:  # arrived after the last step's check
                raise KeyboardInterrupt
        except KeyboardInterrupt:
            status = "interrupted"
        except LayerTornError as exc:
            status = "layer torn"
            sim.stop_reason = str(exc)
        except InputError as exc:  # a consequence of the parameters, met during the run
            last = sim.state.step - sim.state.step % sim.config.run.checkpoint_every
            raise RunStoppedError(sim.state.step, last, str(exc), out) from None
        finally:
            request.closing = True  # from here a repeat only sets the flag: the stop is on
            if progress is not None:
                progress.close()
        wall = time.perf_counter() - t0
        # checkpoint.npz is only ever written at multiples of checkpoint_every (see the module
        # docstring); a Ctrl-C (or SIGTERM) while the final files are written is held back and
        # becomes the request
        try:
            with deferred_signals():
                summary = finish(
                    sim,
                    out,
                    status=status,
                    wall_time=wall,
                    steps_this_session=sim.state.step - start_step,
                    run_time=earlier + wall,
                )
        except KeyboardInterrupt:  # held back: the run is complete, but a sweep stops here
            if not request.pending:
                request.pending, request.at = True, time.monotonic()
        request.closing = closing
    return summary


def finish(
    sim: Simulation,
    out: Path,
    *,
    status: str,
    wall_time: float,
    steps_this_session: int,
    run_time: float,
) -> dict:
    """Write the final state, time series and summary (also after an interruption).

    ``wall_time``: this sitting's; ``run_time``: the run's over its sittings (the run time the
    checkpoint it resumed from recorded, plus ``wall_time``), i.e. what one sitting from
    ``sim.run_time_from_step`` would have taken."""
    from porenet.analysis import relative_drift, touching_pairs

    st = sim.state
    timings = dict(sim.timings)  # the steps' split, without the final solve below
    if status == "layer torn":
        flow = sim.flow  # the last configuration that still had a pore network
    else:
        # the flow of the final configuration, from a fresh solver: a run resumed at its last
        # checkpoint and one that never stopped then report the same κ to the last bit
        sim.reset_solver()
        flow = sim.solve_flow()
    write_npz_atomic(
        out / FINAL,
        positions=st.positions,
        velocities=st.velocities,
        diameter=np.array(sim.diameter),
        box=np.array([sim.lx, sim.ly]),
        step=np.array(st.step),
        time=np.array(st.time),
    )
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(SERIES)
    for row in zip(*(sim.series[k] for k in SERIES), strict=True):
        writer.writerow([f"{v:.10g}" for v in row])
    write_text_atomic(out / SERIES_CSV, buf.getvalue())
    cfg = sim.config
    pairs = touching_pairs(st.positions, sim.diameter, sim.lx, delta=0.01)
    summary = {
        "status": status,
        "stop_reason": getattr(sim, "stop_reason", None),
        "steps": st.step,
        "time": st.time,
        "porosity": cfg.network.porosity,
        "grains": len(st.positions),
        "seed": cfg.network.seed,
        "kappa_macro": flow.kappa_macro,
        "kappa_over_kappa0": flow.kappa_macro / sim.kappa0(),
        "touching_pairs": int(len(pairs)),
        "steady_measure_over_d": (sim.series["measure"][-1] / sim.diameter)
        if sim.series["measure"]
        else None,
        # the step at which the steady-state criterion was first met (None: not steady)
        "steady_step": st.step if status == "steady" else None,
        "kappa_drift_last_10pct": _finite_or_none(
            relative_drift(sim.series["kappa_over_kappa0"], 0.10)
        ),
        "contact_rule": cfg.dynamics.contact_rule,
        "line_push": cfg.dynamics.line_push,
        # this sitting's wall time and speed, and the run's computing time over its sittings
        "wall_time_s": wall_time,
        "steps_per_s": steps_this_session / wall_time if wall_time > 0 else None,
        "run_time_s": run_time,
        "run_time_from_step": sim.run_time_from_step,
        "run_time_origin": sim.run_time_origin,
        "sittings": sim.sittings,
        # the sittings' computing, [start, end] in epoch s (None: earlier ones not recorded)
        "sitting_intervals": sim.sittings_so_far(wall_time),
        "timings_s": timings,
    }
    write_json_atomic(out / SUMMARY, summary)
    return summary


@dataclass(frozen=True)
class RunTime:
    """A finished run's computing time (s) over ``steps`` of its steps, each kept step counted
    once over all its sittings; ``complete``: those are all its steps; else ``origin`` says
    why the count starts later (``copy``: a copy of another run's folder, continued, see
    :func:`restart_run_time`; ``older checkpoint``: resumed from a checkpoint written before
    runs carried their time, or a summary of that older code, which timed its last sitting)."""

    seconds: float
    steps: float
    complete: bool
    origin: str = "start"


def sitting_intervals_of(summary: dict) -> list[tuple[float, float]] | None:
    """The computing intervals of every sitting a ``summary.json`` records, as (start, end)
    pairs; None when it records none (older code), damaged ones, or not one per sitting
    (mixed code versions): then only its last sitting's time is known."""
    try:
        iv = np.asarray(summary.get("sitting_intervals"), dtype=float)
    except (TypeError, ValueError):
        return None
    pairs = interval_pairs(iv)
    if not pairs or len(pairs) != summary.get("sittings"):
        return None
    return pairs


def run_time_of(summary: dict) -> RunTime:
    """The run time a ``summary.json`` records: ``run_time_s`` over the steps since
    ``run_time_from_step``, or, in a summary written before runs carried their time, the last
    sitting's ``wall_time_s`` over ``steps_per_s`` × ``wall_time_s`` steps (complete only if
    that sitting made all the steps)."""
    steps = int(summary.get("steps") or 0)
    if summary.get("run_time_s") is not None:
        start = int(summary.get("run_time_from_step") or 0)
        origin = summary.get("run_time_origin") or unrecorded_origin(start)
        return RunTime(float(summary["run_time_s"]), steps - start, start == 0, origin)
    wall = float(summary.get("wall_time_s") or 0.0)
    made = float(summary.get("steps_per_s") or 0.0) * wall
    complete = round(made) >= steps > 0
    return RunTime(wall, made, complete, "start" if complete else "older checkpoint")


def _finite_or_none(value: float) -> float | None:
    return value if np.isfinite(value) else None


def load_summary(out: str | Path) -> dict:
    """The summary of a finished run; a damaged folder or a stale summary is an
    :class:`InputError` naming the file."""
    p = Path(out) / SUMMARY
    if not p.is_file():
        raise InputError(f"{str(out)!r} holds no finished run ({SUMMARY} missing)")
    check_run_folder(out)
    summary = read_json(p)
    if not summary_is_current(out, summary):
        raise InputError(
            f"file {str(p)!r} is stale: the run went on after it was written (a resume was "
            f"stopped or config.toml raised the step cap); run 'porenet resume {out}'"
        )
    return summary
