"""Parameters of a pore-network erosion run, as validated dataclasses (SI units).

Defaults are the paper's: 40×40 grains, d = 30 µm, ρ = 2750 kg/m³ (quartz-like), water
μ = 1e-3 Pa·s. Porosity is the void fraction of a slab of height d (DESIGN §3.1):

    φ = 1 − N·(π d³/6) / (Lx·Ly·d),   initial spacing l0 = d·sqrt(π / (6 (1 − φ))).

A configuration round-trips through TOML (:func:`load_config`, :meth:`SimulationConfig.to_dict`)
and accepts dotted command-line overrides (``dynamics.dt=1e-4``).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from porenet.errors import InputError, require, require_int, require_range

#: Bounds that keep a problem meaningful and representable in double precision. Outside them
#: the model either has no physical reading (a 1 km "grain", a fluid a million times more viscous
#: than pitch) or the arithmetic breaks (Qhull cannot scale 1e300 m coordinates, Δp = 1e300 Pa
#: overflows the throat flows). SI units.
DIAMETER_RANGE = (1e-9, 1.0)  # m: a nanometre to a metre
DENSITY_RANGE = (1e-3, 1e6)  # kg/m^3
VISCOSITY_RANGE = (1e-6, 1e6)  # Pa s
PRESSURE_DROP_RANGE = (1e-9, 1e9)  # Pa
MAX_DT = 1e6  # s
MAX_STEADY_TOL = 10.0  # in grain diameters
MAX_GRAINS_PER_SIDE = 100_000
#: largest ratio of the grid's sides: Qhull's Delaunay triangulation degenerates in extremely
#: elongated boxes (4 × 88064 and 4 × 88066 grains failed, 4 × 20000 and 3000 × 3 work)
MAX_ASPECT_RATIO = 1000
#: integers are written to TOML, whose integers are signed 64-bit
MAX_INT = 2**63 - 1


def spacing_for_porosity(porosity: float, diameter: float) -> float:
    """Initial lattice spacing l0 (m) of a square lattice of spheres with slab porosity φ."""
    require_range("porosity", porosity, 0.0, 1.0, low_open=True, high_open=True)
    return diameter * math.sqrt(math.pi / (6.0 * (1.0 - porosity)))


def porosity_for_spacing(spacing: float, diameter: float) -> float:
    """Slab porosity φ of a square lattice with spacing l0 (inverse of spacing_for_porosity)."""
    return 1.0 - math.pi * diameter**2 / (6.0 * spacing**2)


#: contact rules (DESIGN §3.7) and line push-backs (§3.8), defaults first
CONTACT_RULES = ("stop", "slide")
LINE_PUSHES = ("along_flow", "project")

#: smallest porosity whose square lattice has l0 ≥ d (grains just touch): 1 − π/6
MIN_POROSITY = 1.0 - math.pi / 6.0


def slab_porosity(n_grains: int, diameter: float, lx: float, ly: float) -> float:
    """Void fraction of a slab of height d holding ``n_grains`` spheres in an Lx×Ly box."""
    return 1.0 - n_grains * (math.pi * diameter**3 / 6.0) / (lx * ly * diameter)


def area_fraction(n_grains: int, diameter: float, lx: float, ly: float) -> float:
    """2D covered-area fraction of the disks (reported beside the slab porosity)."""
    return n_grains * math.pi * diameter**2 / 4.0 / (lx * ly)


@dataclass(frozen=True)
class GrainParams:
    """Grains: spheres of diameter ``diameter`` (m) and density ``density`` (kg/m³)."""

    diameter: float = 30e-6
    density: float = 2750.0

    def __post_init__(self) -> None:
        require_range("grains.diameter", self.diameter, *DIAMETER_RANGE, unit="m")
        require_range("grains.density", self.density, *DENSITY_RANGE, unit="kg/m^3")


@dataclass(frozen=True)
class FluidParams:
    """Newtonian fluid: dynamic viscosity (Pa·s) and density (kg/m³, for Reynolds numbers)."""

    viscosity: float = 1e-3
    density: float = 1000.0

    def __post_init__(self) -> None:
        require_range("fluid.viscosity", self.viscosity, *VISCOSITY_RANGE, unit="Pa s")
        require_range("fluid.density", self.density, *DENSITY_RANGE, unit="kg/m^3")


@dataclass(frozen=True)
class NetworkParams:
    """The regularized random network: nx × ny grains, slab porosity, seed.

    ``disorder`` scales the random displacement of each lattice site; 1 gives the paper's
    maximum modulus (l0 − d)/2 (no overlap possible), 0 a perfect square lattice.
    """

    nx: int = 40
    ny: int = 40
    porosity: float = 0.71
    seed: int = 0
    disorder: float = 1.0

    def __post_init__(self) -> None:
        require_int("network.nx", self.nx, 3, MAX_GRAINS_PER_SIDE)
        require_int("network.ny", self.ny, 3, MAX_GRAINS_PER_SIDE)
        ratio = self.ny / self.nx
        require(
            1.0 / MAX_ASPECT_RATIO <= ratio <= MAX_ASPECT_RATIO,
            f"network.ny / network.nx = {self.ny}/{self.nx} = {ratio:.6g} is out of range: "
            f"allowed [1/{MAX_ASPECT_RATIO}, {MAX_ASPECT_RATIO}] (Qhull's Delaunay triangulation "
            "degenerates in extremely elongated boxes)",
        )
        require_range("network.porosity", self.porosity, MIN_POROSITY, 1.0, high_open=True)
        require_range("network.disorder", self.disorder, 0.0, 1.0)
        require_int("network.seed", self.seed, 0, MAX_INT)


@dataclass(frozen=True)
class FlowParams:
    """Pressure drop Δp (Pa) between inlet (top) and outlet (bottom) and the linear solver.

    ``backend``: ``petsc`` (the default: compiled CG, warm-started and preconditioned by a
    lagged exact Cholesky factorisation in PETSc's fill-reducing ordering; see docs/flow.md
    for the PETSc-KSP alternatives) or ``scipy`` (sparse LU each solve, the independent
    cross-check). ``rtol`` is the relative mass-conservation tolerance: a solve
    stops when the pore residual is below rtol·Q_total (see docs/flow.md).
    """

    pressure_drop: float = 1.0
    backend: str = "petsc"
    rtol: float = 1e-12
    #: where the reservoir pressures act: at the inlet/outlet ``lines`` (default) or at the
    #: ``outermost_grains`` (the boundary-treatment comparison of DESIGN §3.8)
    reservoir: str = "lines"

    def __post_init__(self) -> None:
        require_range("flow.pressure_drop", self.pressure_drop, *PRESSURE_DROP_RANGE, unit="Pa")
        require(
            isinstance(self.backend, str) and self.backend in ("petsc", "scipy"),
            f"flow.backend = {self.backend!r} is not allowed: choose 'petsc' or 'scipy'",
        )
        require_range("flow.rtol", self.rtol, 0.0, 1e-3, low_open=True)
        require(
            isinstance(self.reservoir, str) and self.reservoir in ("lines", "outermost_grains"),
            f"flow.reservoir = {self.reservoir!r} is not allowed: choose 'lines' or 'outermost_grains'",
        )


@dataclass(frozen=True)
class DynamicsParams:
    """Time stepping of the grains.

    ``dt`` (s) is the fixed step, or the largest step when ``adaptive``; with ``adaptive`` the
    step is shrunk so that no grain moves more than ``max_step_fraction``·d in one step.
    ``triangulation``: ``incremental`` (edge flips, fast path) or ``full`` (reference).

    ``contact_rule`` (DESIGN §3.7): ``stop`` (the paper's rule, default: a grain moves along its
    drag displacement until it meets another grain or a line, and stops there) or ``slide``
    (frictionless hard-disk projection, kept for comparison). ``line_push`` (DESIGN §3.8): how
    the moving lines push the grains they overtake, ``along_flow`` (default: along y only,
    pushing the grains beneath in turn) or ``project`` (the frictionless projection). With
    ``slide`` the lines always push by projection.
    """

    dt: float = 1.0
    adaptive: bool = True
    max_step_fraction: float = 0.01
    triangulation: str = "incremental"
    contact_rule: str = "stop"
    line_push: str = "along_flow"

    def __post_init__(self) -> None:
        require_range("dynamics.dt", self.dt, 0.0, MAX_DT, low_open=True, unit="s")
        require(
            isinstance(self.adaptive, bool),
            f"dynamics.adaptive = {self.adaptive!r} is not allowed: choose true or false",
        )
        require_range("dynamics.max_step_fraction", self.max_step_fraction, 0.0, 0.5, low_open=True)
        require(
            isinstance(self.triangulation, str) and self.triangulation in ("incremental", "full"),
            f"dynamics.triangulation = {self.triangulation!r} is not allowed: choose 'incremental' or 'full'",
        )
        require(
            isinstance(self.contact_rule, str) and self.contact_rule in CONTACT_RULES,
            f"dynamics.contact_rule = {self.contact_rule!r} is not allowed: choose 'stop' or 'slide'",
        )
        require(
            isinstance(self.line_push, str) and self.line_push in LINE_PUSHES,
            f"dynamics.line_push = {self.line_push!r} is not allowed: choose 'along_flow' or 'project'",
        )


@dataclass(frozen=True)
class RunParams:
    """Stopping and checkpointing.

    Steady state: the largest displacement relative to the centre of mass over the last
    ``steady_window`` steps is below ``steady_tol``·d. ``max_steps`` always caps the run; its
    default leaves room for the paper's longest runs (140000 steps at φ = 0.80).
    ``snapshot_every`` > 0 records the grain positions every that many steps (and at step 0)
    in the run folder's ``snapshots/``, the frames of ``porenet animate``; 0 records none.
    """

    max_steps: int = 300000
    steady_window: int = 200
    steady_tol: float = 1e-3
    checkpoint_every: int = 1000
    snapshot_every: int = 0

    def __post_init__(self) -> None:
        require_int("run.max_steps", self.max_steps, 0, MAX_INT)
        require_int("run.steady_window", self.steady_window, 1, MAX_INT)
        require_range("run.steady_tol", self.steady_tol, 0.0, MAX_STEADY_TOL, low_open=True)
        require_int("run.checkpoint_every", self.checkpoint_every, 1, MAX_INT)
        require_int("run.snapshot_every", self.snapshot_every, 0, MAX_INT)


@dataclass(frozen=True)
class SimulationConfig:
    """Everything a run needs; written beside its outputs so a folder alone reproduces it."""

    grains: GrainParams = field(default_factory=GrainParams)
    fluid: FluidParams = field(default_factory=FluidParams)
    network: NetworkParams = field(default_factory=NetworkParams)
    flow: FlowParams = field(default_factory=FlowParams)
    dynamics: DynamicsParams = field(default_factory=DynamicsParams)
    run: RunParams = field(default_factory=RunParams)
    #: path of the permeability curve file; empty means the shipped one
    curve: str = ""

    @property
    def spacing(self) -> float:
        """Initial lattice spacing l0 (m)."""
        return spacing_for_porosity(self.network.porosity, self.grains.diameter)

    @property
    def box(self) -> tuple[float, float]:
        """(Lx, Ly) in metres: nx·l0 periodic in x, ny·l0 between the inlet and outlet lines."""
        l0 = self.spacing
        return (self.network.nx * l0, self.network.ny * l0)

    @property
    def drag_rate(self) -> float:
        """C = 18 μ / (ρ d²) (1/s), the Stokes relaxation rate of one grain per throat."""
        return 18.0 * self.fluid.viscosity / (self.grains.density * self.grains.diameter**2)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def with_overrides(self, overrides: dict[str, Any]) -> SimulationConfig:
        """Return a copy with dotted keys replaced, e.g. ``{"network.porosity": 0.8}``."""
        data = self.to_dict()
        for key, value in overrides.items():
            section, _, name = key.partition(".")
            if not name:
                if section not in data or isinstance(data[section], dict):
                    raise InputError(f"unknown configuration key {key!r}")
                data[section] = value
                continue
            if (
                section not in data
                or not isinstance(data[section], dict)
                or name not in data[section]
            ):
                raise InputError(f"unknown configuration key {key!r}")
            data[section][name] = value
        return config_from_dict(data)


#: memory model of one run (bytes), measured on this project's runs (16² to 320² grains: about
#: 2.8 kB per grain) with head room: a fixed interpreter and library base, a per-grain cost
#: (network, triangulation, throats, sparse factorisation, contact solver) and a per-step cost
#: (the time series kept in memory and in the checkpoint); the steady-state monitor caps itself.
MEMORY_BASE = 200e6
MEMORY_PER_GRAIN = 8e3
MEMORY_PER_STEP = 400.0
MEMORY_MONITOR = 64e6


def memory_estimate(config: SimulationConfig) -> float:
    """Estimated peak memory (bytes) of one run of ``config`` to its step cap."""
    n = config.network.nx * config.network.ny
    return (
        MEMORY_BASE + MEMORY_PER_GRAIN * n + MEMORY_MONITOR + MEMORY_PER_STEP * config.run.max_steps
    )


def available_memory() -> float:
    """Memory this machine can still give (bytes): MemAvailable, else the physical memory."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024.0
    except OSError:
        pass
    try:
        import os

        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return math.inf


def _gb(nbytes: float) -> str:
    return f"{nbytes / 1e9:.3g} GB"


def check_resources(config: SimulationConfig, runs: int = 1) -> float:
    """Refuse a configuration whose ``runs`` simultaneous runs would not fit in memory.

    Raises :class:`InputError` with the estimate (see :func:`memory_estimate`) and what this
    machine has; returns the estimate (bytes) otherwise. Call it before any computing.
    """
    need = memory_estimate(config) * max(int(runs), 1)
    have = available_memory()
    if need > have:
        n = config.network.nx * config.network.ny
        what = f"{runs} simultaneous runs of " if runs > 1 else ""
        raise InputError(
            f"{what}{config.network.nx}x{config.network.ny} = {n} grains and run.max_steps = "
            f"{config.run.max_steps} would need about {_gb(need)} of memory; this machine has "
            f"{_gb(have)} available: use fewer grains, fewer steps or fewer parallel runs"
        )
    return need


_SECTIONS = {
    "grains": GrainParams,
    "fluid": FluidParams,
    "network": NetworkParams,
    "flow": FlowParams,
    "dynamics": DynamicsParams,
    "run": RunParams,
}


def _coerce(section: str, cls: type, name: str, value: Any) -> Any:
    """Convert a TOML or ``--set`` value to the field's type; leave the range to the dataclass.

    Integers accept integral floats (``1e3``) and digit strings, never booleans; floats accept
    numbers and numeric strings, never booleans; booleans accept ``true``/``false`` (and the
    strings ``1``/``0``, ``yes``/``no``, ``on``/``off`` and the integers 0 and 1, as
    ``--set dynamics.adaptive=0`` gives), nothing else.
    """
    kind = {f.name: f.type for f in fields(cls)}[name]
    try:
        if kind in ("int", int) and not isinstance(value, bool):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            return int(value) if isinstance(value, str) else value
        if kind in ("float", float) and not isinstance(value, bool):
            if isinstance(value, int | float | str):
                return float(value)
            return value
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{section}.{name} = {value!r} is not a valid {kind}") from None
    if kind in ("bool", bool) and not isinstance(value, bool):
        if isinstance(value, int) and value in (0, 1):
            return bool(value)
        if isinstance(value, str):
            if value.lower() in ("1", "true", "yes", "on"):
                return True
            if value.lower() in ("0", "false", "no", "off"):
                return False
        raise InputError(f"{section}.{name} = {value!r} is not a valid bool: choose true or false")
    return value


def config_from_dict(data: dict[str, Any]) -> SimulationConfig:
    """Build a validated config from nested dicts (as read from TOML or JSON)."""
    unknown = set(data) - set(_SECTIONS) - {"curve"}
    if unknown:
        raise InputError(
            f"unknown configuration section(s) {sorted(unknown)}; allowed {sorted([*_SECTIONS, 'curve'])}"
        )
    kwargs: dict[str, Any] = {}
    for section, cls in _SECTIONS.items():
        values = data.get(section, {})
        if not isinstance(values, dict):
            raise InputError(f"configuration section [{section}] must be a table")
        allowed = {f.name for f in fields(cls)}
        bad = set(values) - allowed
        if bad:
            raise InputError(
                f"unknown key(s) {sorted(bad)} in [{section}]; allowed {sorted(allowed)}"
            )
        kwargs[section] = cls(**{k: _coerce(section, cls, k, v) for k, v in values.items()})
    curve = data.get("curve", "")
    require(
        isinstance(curve, str) and "\0" not in curve,
        f"curve = {curve!r} is not allowed: give the path of a permeability curve file",
    )
    return SimulationConfig(**kwargs, curve=curve)


def load_config(path: str | Path) -> SimulationConfig:
    """Read a TOML configuration file (missing keys take the defaults)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"configuration file {str(p)!r} does not exist")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"configuration file {str(p)!r} is not valid TOML: {exc}") from None
    except OSError as exc:
        raise InputError(f"configuration file {str(p)!r} cannot be read: {exc.strerror}") from None
    try:
        return config_from_dict(data)
    except InputError as exc:
        raise InputError(f"configuration file {str(p)!r}: {exc}") from None


def config_to_toml(config: SimulationConfig) -> str:
    """Serialize a config as TOML (flat tables, no dependency on a TOML writer)."""
    lines: list[str] = []
    data = config.to_dict()
    if data.get("curve"):
        lines.append(f"curve = {_toml_value(data['curve'])}")
    for section in _SECTIONS:
        lines.append(f"\n[{section}]")
        for k, v in data[section].items():
            lines.append(f"{k} = {_toml_value(v)}")
    return "\n".join(lines).lstrip() + "\n"


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'


__all__ = [
    "CONTACT_RULES",
    "LINE_PUSHES",
    "MIN_POROSITY",
    "DynamicsParams",
    "FlowParams",
    "FluidParams",
    "GrainParams",
    "NetworkParams",
    "RunParams",
    "SimulationConfig",
    "area_fraction",
    "available_memory",
    "check_resources",
    "config_from_dict",
    "config_to_toml",
    "load_config",
    "memory_estimate",
    "porosity_for_spacing",
    "slab_porosity",
    "spacing_for_porosity",
]
