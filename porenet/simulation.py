"""The erosion-deposition loop: flow → drag → contacts → re-triangulation, until steady.

One step (all SI units):

1. restore the periodic Delaunay triangulation of the grain centres (edge flips, or a full
   re-triangulation on the reference path);
2. build the throats (w, l, direction) and their conductances g = w·d·κ(w/d)/(μ·l);
3. solve the pore pressures with the reservoirs at p_in (top line) and p_out (bottom line);
4. average each grain's throat velocities, v̄ = Σ v_f / n, and integrate the drag law exactly
   over Δt (fixed, or adaptive so that no grain moves more than a set fraction of d);
5. contacts (``dynamics.contact_rule``, :mod:`porenet.contacts`): under the paper's ``stop``
   rule each grain, downstream first, moves along its displacement until it meets another grain
   or a line and stops there; the lines then move with the mean actual displacement, pushing
   the grains they overtake along the flow. (``slide``: overlaps are removed along the contact
   normals in the centre-of-mass frame, frictionless hard disks.) Positions are kept in the
   lines' frame, where the outlet line is y = 0 and the inlet line y = ly;
6. update the steady-state measure: the largest centre-of-mass-frame displacement over the
   last ``steady_window`` steps.

Resume identity: the linear solver is rebuilt, and the contact solver routes (which QP method a
jammed pile goes to first) are cleared, at every checkpoint step in every run, and the
checkpoint carries the triangulation and the warm-start pressure, so a resumed run repeats the
uninterrupted run bit for bit.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from porenet.contacts import NeighbourList, contact_step
from porenet.curve import PermeabilityCurve
from porenet.dynamics import SteadyStateMonitor, drag_step, mean_speed
from porenet.errors import InputError, LayerTornError
from porenet.flow import ConductanceCache, FlowSolution, PressureSolver
from porenet.lattice import regularized_random_network
from porenet.params import SimulationConfig
from porenet.throats import Throats, build_throats
from porenet.triangulation import REPAIR_FALLBACK, PeriodicTriangulation, repair, triangulate

#: the parts of a step that ``Simulation.timings`` splits the wall time into
TIMING_KEYS = ("triangulation", "throats", "pressure", "drag", "contacts", "bookkeeping")

#: where a run's ``run_time_s`` starts counting (``Simulation.run_time_origin``)
RUN_TIME_ORIGINS = ("start", "copy", "older checkpoint")


def run_time_arrays(
    run_time_s: float,
    from_step: int,
    timings: dict,
    sittings: int,
    origin: str,
    intervals: list | None = None,
) -> dict[str, np.ndarray]:
    """The checkpoint arrays of a run's run-time count (read by ``Simulation.from_checkpoint``);
    ``intervals``: the sittings' computing intervals (``Simulation.sittings_so_far``), left out
    when not recorded (None)."""
    arrays = {
        "run_time_s": np.array(float(run_time_s)),
        "run_time_from_step": np.array(int(from_step)),
        "timings_s": np.array([float(timings.get(k, 0.0)) for k in TIMING_KEYS]),
        "sittings": np.array(int(sittings)),
        "run_time_origin": np.array(origin),
    }
    if intervals is not None:
        arrays["sitting_intervals"] = np.asarray(intervals, dtype=float).reshape(-1, 2)
    return arrays


def unrecorded_origin(from_step: int) -> str:
    """The origin of a count that recorded none (the first code that carried the run time):
    from the start, or from the checkpoint of a copy."""
    return "start" if from_step == 0 else "copy"


#: names of the per-step time series, in the order of ``timeseries.csv``
SERIES = ("step", "time", "dt", "kappa_over_kappa0", "mean_speed", "contacts", "measure", "flips")


@dataclass
class NetworkState:
    """Grains in the centre-of-mass frame (positions, m; x in [0, Lx)) and their lab velocities (m/s)."""

    step: int
    time: float
    positions: np.ndarray
    velocities: np.ndarray
    com_displacement: np.ndarray = field(default_factory=lambda: np.zeros(2))


@dataclass(frozen=True)
class StepDiagnostics:
    dt: float
    kappa_over_kappa0: float
    mean_speed: float
    contacts: int
    measure: float
    flips: int


class Simulation:
    """One realization: owns the state, the triangulation, the pressure solver and the monitor."""

    def __init__(
        self,
        config: SimulationConfig,
        curve: PermeabilityCurve | None = None,
        state: NetworkState | None = None,
        triangulation: PeriodicTriangulation | None = None,
    ) -> None:
        self.config = config
        self.curve = curve if curve is not None else PermeabilityCurve.load(config.curve or None)
        self.lx, self.ly = config.box
        self.diameter = config.grains.diameter
        if state is None:
            positions, _ = regularized_random_network(config.network, self.diameter)
            state = NetworkState(
                step=0, time=0.0, positions=positions, velocities=np.zeros_like(positions)
            )
        self.state = state
        self.y_bounds = (0.0, self.ly)  # outlet (bottom) and inlet (top) lines, COM frame
        self.triangulation = (
            triangulation
            if triangulation is not None
            else triangulate(state.positions, self.lx, y_in=self.ly, y_out=0.0)
        )
        self.monitor = SteadyStateMonitor(
            config.run.steady_window, config.run.steady_tol * self.diameter
        )
        self.series: dict[str, list[float]] = {k: [] for k in SERIES}
        self._solver = self._new_solver()
        self._conductance = ConductanceCache(self.diameter, config.fluid.viscosity, self.curve)
        self.throats: Throats | None = None
        self.flow: FlowSolution | None = None
        self.neighbours = NeighbourList(self.diameter, self.lx)
        #: why the run stopped early, if it did (set by the runner)
        self.stop_reason: str | None = None
        #: steps on which the flip repair fell back to a full triangulation
        self.fallbacks = 0
        #: wall time (s) spent in each part of the step, summed over the steps since
        #: ``run_time_from_step`` (carried across sittings by the checkpoint)
        self.timings = dict.fromkeys(TIMING_KEYS, 0.0)
        #: wall time (s) of :meth:`run` over those steps, sittings summed: what one sitting
        #: from ``run_time_from_step`` would have taken
        self.run_time_s = 0.0
        self.run_time_from_step = self.state.step
        #: where the count starts (:data:`RUN_TIME_ORIGINS`): the run's ``start``; a
        #: ``copy`` of another run's folder (``porenet.runner.restart_run_time``); an
        #: ``older checkpoint``, written before runs carried their time
        self.run_time_origin = "start" if self.state.step == 0 else "older checkpoint"
        #: sittings (runner invocations) that computed those steps: 0 before the first; for an
        #: older checkpoint at a step > 0 unknown, so 1 (at least the one that wrote it)
        self.sittings = 0 if self.state.step == 0 else 1
        #: the earlier sittings' computing as wall-clock intervals [start, end] (epoch s), each
        #: up to its last checkpoint (the steps after it are computed again); None when not
        #: recorded (a checkpoint of older code)
        self.sitting_intervals: list[tuple[float, float]] | None = (
            [] if self.state.step == 0 else None
        )
        #: when this sitting began computing (epoch s) and the run time then (:meth:`begin_sitting`)
        self.sitting_start: float | None = None
        self._sitting_run_time = 0.0

    def begin_sitting(self) -> None:
        """A runner invocation starts computing this run (one more sitting)."""
        self.sittings += 1
        self.sitting_start = time.time()
        self._sitting_run_time = self.run_time_s

    def sittings_so_far(self, elapsed: float | None = None) -> list[tuple[float, float]] | None:
        """The computing intervals of all sittings so far, or None when the earlier ones were not
        recorded. This sitting's lasts ``elapsed`` seconds (default: the run time it has added,
        i.e. up to the last step), so that its length is the sitting's share of ``run_time_s``."""
        if self.sitting_intervals is None:
            return None
        if self.sitting_start is None:
            return list(self.sitting_intervals)
        if elapsed is None:
            elapsed = self.run_time_s - self._sitting_run_time
        return [*self.sitting_intervals, (self.sitting_start, self.sitting_start + elapsed)]

    def reset_solver(self) -> None:
        """Start the pressure solver afresh (its lagged factorisation and warm start)."""
        self._solver = self._new_solver()

    def _new_solver(self) -> PressureSolver:
        return PressureSolver(backend=self.config.flow.backend, rtol=self.config.flow.rtol)

    # -- the physics of one step -------------------------------------------------------------
    def solve_flow(self) -> FlowSolution:
        """Throats and pressure field of the current configuration."""
        cfg = self.config
        t0 = time.perf_counter()
        throats = build_throats(
            self.triangulation,
            self.state.positions,
            self.y_bounds[1],
            self.y_bounds[0],
            reservoir=cfg.flow.reservoir,
        )
        g = self._conductance(throats.width, throats.length)
        t1 = time.perf_counter()
        flow = self._solver.solve(
            throats,
            g,
            n_pores=len(self.triangulation.triangles),
            p_in=cfg.flow.pressure_drop,
            p_out=0.0,
            lx=self.lx,
            ly=self.ly,
            d=self.diameter,
            mu=cfg.fluid.viscosity,
        )
        t2 = time.perf_counter()
        self.timings["throats"] += t1 - t0
        self.timings["pressure"] += t2 - t1
        self.throats, self.flow = throats, flow
        return flow

    def kappa0(self) -> float:
        return self.curve.kappa0_over_d2 * self.diameter**2

    def step(self) -> StepDiagnostics:
        cfg, st = self.config, self.state
        if st.step % cfg.run.checkpoint_every == 0:
            self._solver = self._new_solver()  # resume identity, see module docstring
            self.neighbours.reset()  # its solver routes too
        t0 = time.perf_counter()
        try:
            flips = self._retriangulate()
        except InputError as exc:  # raised by the triangulation's strip checks
            raise LayerTornError(f"step {st.step}: {exc}") from None
        self.timings["triangulation"] += time.perf_counter() - t0

        flow = self.solve_flow()
        return self._move_grains(flow, flips)

    def _retriangulate(self) -> int:
        """Restore the triangulation for the current positions; return the number of flips."""
        cfg, st = self.config, self.state
        if cfg.dynamics.triangulation == "full":
            self.triangulation = triangulate(st.positions, self.lx, y_in=self.ly, y_out=0.0)
            flips = 0
        else:
            self.triangulation, flips = repair(
                self.triangulation, st.positions, y_in=self.ly, y_out=0.0
            )
            if flips == REPAIR_FALLBACK:
                self.fallbacks += 1
                flips = 0
        return flips

    def _move_grains(self, flow: FlowSolution, flips: int) -> StepDiagnostics:
        """The paper's grain step: drag from the throats, exact integration, contacts, lines."""
        cfg, st = self.config, self.state
        t3 = time.perf_counter()
        # v̄ and n per grain, the step (no grain moves more than max_step_fraction·d when
        # adaptive), and the exact drag integration: one compiled pass (porenet.dynamics)
        max_disp = cfg.dynamics.max_step_fraction * self.diameter if cfg.dynamics.adaptive else None
        dt, dx, v, _ = drag_step(
            flow.throat_velocity, self.throats.grains, st.velocities, cfg.drag_rate,
            cfg.dynamics.dt, max_disp,
        )  # fmt: skip
        t4 = time.perf_counter()
        move = contact_step(
            cfg.dynamics.contact_rule,
            cfg.dynamics.line_push,
            st.positions,
            dx,
            v,
            dt,
            self.diameter,
            self.lx,
            self.y_bounds,
            self.neighbours,
        )
        t5 = time.perf_counter()
        measure = self.monitor.update(move.frame_dx)
        st.positions, st.velocities = move.positions, move.velocities
        st.com_displacement = st.com_displacement + move.line_dx
        st.step += 1
        st.time += dt

        diag = StepDiagnostics(
            dt=dt,
            kappa_over_kappa0=flow.kappa_macro / self.kappa0(),
            mean_speed=mean_speed(move.velocities),
            contacts=move.contacts,
            measure=float(measure),
            flips=int(flips),
        )
        row = (st.step, st.time, dt, diag.kappa_over_kappa0, diag.mean_speed, diag.contacts)
        for key, value in zip(SERIES, (*row, diag.measure, diag.flips), strict=True):
            self.series[key].append(value)  # (dataclasses.astuple deep-copies: 30 µs a step)
        t6 = time.perf_counter()
        self.timings["drag"] += t4 - t3
        self.timings["contacts"] += t5 - t4
        self.timings["bookkeeping"] += t6 - t5
        return diag

    @property
    def is_steady(self) -> bool:
        return self.monitor.is_steady

    def run(
        self,
        on_step: Callable[[Simulation, StepDiagnostics], None] | None = None,
        should_checkpoint: Callable[[Simulation], None] | None = None,
    ) -> str:
        """Step until steady or ``max_steps``; returns ``'steady'`` or ``'step cap'``.

        ``run_time_s`` grows by the wall time of each step and its ``on_step`` (a checkpoint
        records the time up to its step, so a resumed run counts the steps it recomputes once)."""
        cfg = self.config
        earlier, t0 = self.run_time_s, time.perf_counter()
        while self.state.step < cfg.run.max_steps:
            diag = self.step()
            if on_step is not None:
                on_step(self, diag)
            self.run_time_s = earlier + (time.perf_counter() - t0)
            if should_checkpoint is not None and self.state.step % cfg.run.checkpoint_every == 0:
                should_checkpoint(self)
            if self.is_steady:
                return "steady"
        return "step cap"

    # -- checkpoints -------------------------------------------------------------------------
    def checkpoint_arrays(self) -> dict[str, np.ndarray]:
        st, tri = self.state, self.triangulation
        arrays = {
            "step": np.array(st.step),
            "time": np.array(st.time),
            "positions": st.positions,
            "velocities": st.velocities,
            "com_displacement": st.com_displacement,
            "diameter": np.array(self.diameter),
            "box": np.array([self.lx, self.ly]),
            "monitor": self.monitor.state_array(),
            **run_time_arrays(
                self.run_time_s,
                self.run_time_from_step,
                self.timings,
                self.sittings,
                self.run_time_origin,
                self.sittings_so_far(),
            ),
        }
        for f in dataclasses.fields(tri):
            arrays["tri_" + f.name] = np.asarray(getattr(tri, f.name))
        for key in SERIES:
            arrays["series_" + key] = np.asarray(self.series[key], dtype=float)
        return arrays

    @classmethod
    def from_checkpoint(
        cls,
        config: SimulationConfig,
        arrays: dict[str, np.ndarray],
        curve: PermeabilityCurve | None = None,
    ) -> Simulation:
        try:
            state = NetworkState(
                step=int(arrays["step"]),
                time=float(arrays["time"]),
                positions=arrays["positions"].copy(),
                velocities=arrays["velocities"].copy(),
                com_displacement=arrays["com_displacement"].copy(),
            )
            tri_kwargs = {}
            for f in dataclasses.fields(PeriodicTriangulation):
                value = arrays["tri_" + f.name]
                tri_kwargs[f.name] = float(value) if value.ndim == 0 else value.copy()
            tri = PeriodicTriangulation(**tri_kwargs)
        except KeyError as exc:
            raise InputError(f"checkpoint is missing the array {exc.args[0]!r}") from None
        sim = cls(config, curve=curve, state=state, triangulation=tri)
        sim.monitor.load_state_array(arrays["monitor"])
        if "run_time_s" in arrays:  # absent from checkpoints written before runs carried it
            sim._load_run_time(arrays)
        for key in SERIES:
            sim.series[key] = list(arrays["series_" + key])
        return sim

    def _load_run_time(self, arrays: dict[str, np.ndarray]) -> None:
        try:
            run_time, start = float(arrays["run_time_s"]), int(arrays["run_time_from_step"])
            timings = np.asarray(arrays["timings_s"], dtype=float)
            sittings = int(arrays["sittings"])
            # (absent from the checkpoints of the first code that carried the run time)
            origin = str(arrays.get("run_time_origin", unrecorded_origin(start)))
        except KeyError as exc:
            raise InputError(f"checkpoint is missing the array {exc.args[0]!r}") from None
        except (TypeError, ValueError):
            raise InputError("checkpoint's run time is damaged (not numbers)") from None
        bad = [
            f"{name} = {value} (allowed {allowed})"
            for name, value, allowed, ok in (
                ("run_time_s", run_time, "≥ 0", np.isfinite(run_time) and run_time >= 0),
                ("run_time_from_step", start, f"0 to {self.state.step}", 0 <= start <= self.state.step),
                ("sittings", sittings, "≥ 0", sittings >= 0),
                ("run_time_origin", origin, " or ".join(RUN_TIME_ORIGINS), origin in RUN_TIME_ORIGINS),
                ("timings_s shape", timings.shape, f"({len(TIMING_KEYS)},)", timings.shape == (len(TIMING_KEYS),)),
            )
            if not ok
        ]  # fmt: skip
        if bad:
            raise InputError("checkpoint's run time is damaged: " + ", ".join(bad))
        self.run_time_s, self.run_time_from_step, self.sittings = run_time, start, sittings
        self.run_time_origin = origin
        intervals = _sitting_intervals(arrays)
        if intervals is None and sittings == 0:
            intervals = []  # (a copy restarted by code that recorded no intervals: none yet)
        elif intervals is not None and len(intervals) != sittings:
            intervals = None  # (mixed code versions: which sittings they are is not known)
        self.sitting_intervals = intervals
        self.timings = dict(zip(TIMING_KEYS, timings.tolist(), strict=True))


def interval_pairs(iv: np.ndarray) -> list[tuple[float, float]] | None:
    """A float array as [start, end] pairs: None unless its shape is (k, 2) and every pair is
    finite with end ≥ start."""
    if iv.ndim != 2 or iv.shape[1] != 2 or not np.isfinite(iv).all() or (iv[:, 1] < iv[:, 0]).any():
        return None
    return [(float(a), float(b)) for a, b in iv]


def _sitting_intervals(arrays: dict[str, np.ndarray]) -> list[tuple[float, float]] | None:
    """A checkpoint's sitting intervals (None: not recorded, by older code); damaged ones are
    an :class:`InputError`."""
    if "sitting_intervals" not in arrays:
        return None
    try:
        iv = np.asarray(arrays["sitting_intervals"], dtype=float)
    except (TypeError, ValueError):
        raise InputError("checkpoint's sitting intervals are damaged (not numbers)") from None
    pairs = interval_pairs(iv)
    if pairs is None:
        raise InputError(
            f"checkpoint's sitting intervals are damaged: shape {iv.shape}, allowed (k, 2) "
            "finite [start, end] pairs with end >= start"
        )
    return pairs


def grain_reynolds_number(config: SimulationConfig, speed: float) -> float:
    """Re = ρ_f·v·d/μ of a grain-scale flow speed ``speed`` (m/s)."""
    return config.fluid.density * speed * config.grains.diameter / config.fluid.viscosity


def darcy_speed_estimate(config: SimulationConfig, curve: PermeabilityCurve) -> float:
    """Superficial speed κ0·Δp/(μ·Ly) (m/s), an a-priori scale for the grain Reynolds number."""
    _, ly = config.box
    kappa0 = curve.kappa0_over_d2 * config.grains.diameter**2
    return kappa0 * config.flow.pressure_drop / (config.fluid.viscosity * ly)


def stokes_time(config: SimulationConfig) -> float:
    """1/C = ρ d²/(18 μ) (s): the drag relaxation time of one grain per throat."""
    return 1.0 / config.drag_rate
