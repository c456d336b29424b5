"""The reproducibility report: runs a preset, analyses it, writes Markdown + PNG into docs/.

    python -m verification report --preset quick   # a few minutes: docs/report/quick/
    python -m verification report --preset paper   # the paper's set-up: docs/report/paper/

The runs go to ``out/report/<preset>/`` (not committed; a rerun skips finished runs), the
report to ``docs/report/<preset>/``: ``index.md``, the figures ``conf_*.png`` (paper Fig. 6),
``grud.png`` (Fig. 7), ``kappa_p.png`` (Fig. 8), ``k2.png`` (Fig. 5) and ``numbers.json``.
Nothing in the report is typed in by hand: every number comes from the runs, the shipped
permeability curve, or the paper's text (quoted as such).
"""

from __future__ import annotations

import json
import re
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from porenet.analysis import (
    PAPER_FIT_A,
    PAPER_FIT_B,
    bootstrap_inverse_log,
    delta_sensitivity,
    fit_inverse_log,
    histogram_peaks,
    mean_histogram,
    pair_angles,
    peak_uncertainty,
    range_flatness,
    relative_drift,
    standard_error,
    touching_pairs,
)
from porenet.curve import PermeabilityCurve
from porenet.errors import InputError
from porenet.io import (
    provenance,
    read_json,
    read_npz,
    run_lock,
    write_json_atomic,
    write_text_atomic,
)
from porenet.params import SimulationConfig, load_config
from porenet.runner import (
    CHECKPOINT,
    CONFIG,
    FINAL,
    SUMMARY,
    _curve_path,
    restart_run_time,
    rewrite_config,
    run_time_of,
    sitting_intervals_of,
)
from porenet.sweep import (
    SweepTask,
    is_finished,
    run_folder,
    run_sweep,
    stored_differences,
    tasks_for,
)

ROOT = Path(__file__).resolve().parents[1]
#: the permeability curve of the cell of length l = 2w (a sensitivity case)
L2W_CURVE = ROOT / "porenet" / "data" / "permeability_curve_l2w.json"

#: what the paper says, quoted from its Section III (for the comparison table)
PAPER = {
    "peaks": {
        0.57: "most frequent ≈ 90°; secondary ≈ 25° and 155°",
        0.71: "≈ 60° and 120°",
        0.80: "no evident preferential direction: flat between 50° and 130°",
    },
    "steps": {0.57: 11000, 0.71: 30000, 0.80: 140000},
    #: the angles (degrees) the paper names, drawn on the histograms
    "peak_angles": {0.57: [25.0, 90.0, 155.0], 0.71: [60.0, 120.0]},
    #: "aligning themselves in angles between 50° and 130°, with approximately the same
    #: probability" (φ = 0.80)
    "flat_range": {0.80: (50.0, 130.0)},
    #: chevron angles of the experiments the paper cites (its Fig. 1 caption)
    "chevron_range": (30.0, 90.0),
    "a": PAPER_FIT_A,
    "b": PAPER_FIT_B,
}


@dataclass(frozen=True)
class Preset:
    name: str
    grains: int
    realizations: int
    porosities: tuple[float, ...]
    max_steps: int
    figure_porosities: tuple[float, ...] = (0.57, 0.71, 0.80)
    sensitivity_porosities: tuple[float, ...] = (0.71,)
    sensitivity_realizations: int = 2
    #: step cap of the slide rule's case: its grains keep sliding, so it does not become steady
    #: (docs/contact_rules.md); the ``project`` push-back runs to ``max_steps`` like the main
    #: runs (it settles late, docs/dynamics.md §3b)
    slide_max_steps: int = 20000
    deltas: tuple[float, ...] = (0.001, 0.01, 0.03, 0.1)
    #: snapshots for the animations (run.snapshot_every)
    snapshot_every: int = 0
    overrides: dict = field(default_factory=dict)
    #: the wall time the project aims at for the whole preset with two jobs (min), or None
    wall_target_min: float | None = None

    def config(self) -> SimulationConfig:
        base = {
            "network.nx": self.grains,
            "network.ny": self.grains,
            "run.max_steps": self.max_steps,
            "run.snapshot_every": self.snapshot_every,
        }
        base.update(self.overrides)
        return SimulationConfig().with_overrides(base)


#: a folded histogram peak this close to 90° (one bin of the 36) is taken as the single
#: direction along the flow, not as a chevron's pair of arms α, 180° − α
CHEVRON_AXIS_TOLERANCE = 5.0

PRESETS = {
    "quick": Preset(
        "quick",
        grains=16,
        realizations=2,
        porosities=(0.57, 0.64, 0.71, 0.76, 0.80),
        max_steps=4000,
        slide_max_steps=2000,
        snapshot_every=100,
        wall_target_min=3.0,
    ),
    # the paper's grid and realizations, nine porosities over its range, every run to its
    # steady state (issue 11); sensitivity at 0.71 and 0.80
    "paper": Preset(
        "paper",
        grains=40,
        realizations=5,
        porosities=(0.57, 0.60, 0.63, 0.66, 0.69, 0.71, 0.74, 0.77, 0.80),
        max_steps=300000,
        sensitivity_porosities=(0.71, 0.80),
        sensitivity_realizations=2,
        snapshot_every=1000,
        wall_target_min=30.0,
    ),
    # the smallest end-to-end run, for the test suite
    "tiny": Preset(
        "tiny",
        grains=6,
        realizations=2,
        porosities=(0.57, 0.71, 0.80),
        max_steps=30,
        sensitivity_realizations=1,
        slide_max_steps=30,
        snapshot_every=10,
        deltas=(0.01, 0.1),
    ),
}


def _final_positions(folder: Path) -> np.ndarray:
    return read_npz(folder / "state_final.npz")["positions"]


def _summary(folder: Path) -> dict:
    return json.loads((folder / "summary.json").read_text())


def _angles_for(
    folders: list[Path], d: float, lx: float, delta: float, interior_ly: float | None = None
) -> list[np.ndarray]:
    """Pair angles of the final states; with ``interior_ly`` only pairs whose two centres lie
    more than 2d from both lines (0 and interior_ly), to separate the rows held by the lines."""
    return [_touching_angles(_final_positions(f), d, lx, delta, interior_ly) for f in folders]


def _touching_angles(
    pos: np.ndarray, d: float, lx: float, delta: float, interior_ly: float | None = None
) -> np.ndarray:
    """Angles of the touching pairs of one state (``interior_ly``: see :func:`_angles_for`)."""
    pairs = touching_pairs(pos, d, lx, delta)
    if interior_ly is not None and len(pairs):
        y = pos[:, 1]
        inside = (y > 2 * d) & (y < interior_ly - 2 * d)
        pairs = pairs[inside[pairs[:, 0]] & inside[pairs[:, 1]]]
    return pair_angles(pos, pairs, lx)


#: stages of a run (fractions of its snapshots) at which the report shows the histograms forming
HISTORY_FRACTIONS = (0.1, 0.25, 0.5, 1.0)


def histogram_history(folders: list[Path], d: float, lx: float, flat_range) -> list[dict]:
    """How the angle histogram forms: at each of ``HISTORY_FRACTIONS`` of every run's
    snapshots (run.snapshot_every), the mean number of touching pairs, the folded peaks of the
    averaged N(α) and the share of pairs in ``flat_range`` (degrees). Empty without snapshots."""
    from porenet.analysis import DEFAULT_DELTA
    from porenet.snapshots import snapshot_files

    stages: dict[float, list[np.ndarray]] = {f: [] for f in HISTORY_FRACTIONS}
    steps: dict[float, list[int]] = {f: [] for f in HISTORY_FRACTIONS}
    for folder in folders:
        files = snapshot_files(folder)
        if len(files) < 2:
            return []
        for frac in HISTORY_FRACTIONS:
            step, path = files[round(frac * (len(files) - 1))]
            pos = np.asarray(read_npz(path)["positions"], dtype=float)
            stages[frac].append(_touching_angles(pos, d, lx, DEFAULT_DELTA))
            steps[frac].append(int(step))
    rows = []
    for frac, angles in stages.items():
        h = mean_histogram(angles, bins=36)
        rows.append(
            {
                "fraction": frac,
                "mean_step": float(np.mean(steps[frac])),
                "pairs": float(h.total_pairs.mean()),
                "peaks": [float(a) for a in histogram_peaks(h).angles],
                "in_flat_range": float(range_flatness(h, *flat_range).fraction)
                if h.total_pairs.sum() > 0
                else float("nan"),
            }
        )
    return rows


def _history_sentence(history: dict) -> str | None:
    """Whether each figure porosity's highest peak stays put while the pattern forms."""
    steady, moving = [], []
    for phi, rows in history.items():
        # stages with a quarter of the final pairs at least (the first snapshot of a short run
        # can be the initial lattice, with no contacts)
        final = rows[-1]["pairs"]
        mains = [r["peaks"][0] for r in rows if r["peaks"] and r["pairs"] >= 0.25 * final]
        if len(mains) < 2:
            continue
        if max(mains) - min(mains) <= 5.0:
            steady.append(f"{np.mean(mains):.0f}° at φ = {phi:.2f}")
        else:
            moving.append(f"at φ = {phi:.2f} from {mains[0]:.0f}° to {mains[-1]:.0f}°")
    text = []
    if steady:
        text.append(
            "While the pattern forms (from the first stage with a quarter of the final pairs "
            "to the end, table above) the highest peak stays at " + ", ".join(steady) + "."
        )
    if moving:
        text.append("It moves " + "; ".join(moving) + ".")
    return " ".join(text) or None


def _md_table(header: list[str], rows: list[list]) -> str:
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def _porosity_stats(config: SimulationConfig, out: Path, porosities, seeds) -> dict:
    """κ/κ0 mean ± standard error, steps and status per porosity."""
    stats = {}
    for phi in porosities:
        summaries = [_summary(run_folder(out, phi, s)) for s in seeds]
        k = np.array([s["kappa_over_kappa0"] for s in summaries])
        stats[phi] = {
            "kappa_ratio_mean": float(k.mean()),
            "kappa_ratios": [float(v) for v in k],
            "kappa_ratio_se": standard_error(k),
            "steps_mean": float(np.mean([s["steps"] for s in summaries])),
            "steady": int(sum(s["status"] == "steady" for s in summaries)),
            **_steady_steps(summaries),
            "runs": len(summaries),
            "run_time_s": float(sum(run_time_of(s).seconds for s in summaries)),
            "touching_pairs_mean": float(np.mean([s["touching_pairs"] for s in summaries])),
            "kappa_drift_last_quarter": float(
                np.mean([_kappa_drift(run_folder(out, phi, s)) for s in seeds])
            ),
            **_line_crowding(
                config.with_overrides({"network.porosity": phi}),
                [run_folder(out, phi, s) for s in seeds],
            ),
        }
    return stats


def _steady_steps(summaries: list[dict]) -> dict:
    """Steps to the steady state (mean ± s.e. and the range over the steady runs) and the
    capped runs. The range is reported beside the s.e. because five realizations of a
    heavy-tailed count (51876–159040 steps at φ = 0.80 in one computation) make the s.e. a poor
    measure of the spread."""
    steps = [int(s["steps"]) for s in summaries if s["status"] == "steady"]
    n = len(steps)
    return {
        "steady_steps": steps,
        "steady_steps_mean": float(np.mean(steps)) if n else float("nan"),
        "steady_steps_se": standard_error(steps),
        "steady_steps_range": [min(steps), max(steps)] if n else None,
        "capped": [
            {"status": s["status"], "steps": int(s["steps"])}
            for s in summaries
            if s["status"] != "steady"
        ],
    }


def _sens_row(label: str, folders: list[Path], d: float, lx: float) -> list:
    """[case, histogram peaks, κ/κ0, touching pairs, runs steady] of one sensitivity case."""
    from porenet.analysis import DEFAULT_DELTA

    pk = histogram_peaks(mean_histogram(_angles_for(folders, d, lx, DEFAULT_DELTA), bins=36))
    sums = [_summary(f) for f in folders]
    steady = sum(s["status"] == "steady" for s in sums)
    runs = f"{steady}/{len(sums)} (steps {', '.join(str(s['steps']) for s in sums)})"
    if steady < len(sums):
        # how far from steady the unsettled runs stopped (the steady-state measure, DESIGN §3.9)
        moved = [s.get("steady_measure_over_d") for s in sums if s["status"] != "steady"]
        if any(m is not None for m in moved):  # (None: the run was shorter than the window)
            runs += "; at the end a grain still moved " + ", ".join(
                "? (window not filled)" if m is None else f"{m:.2g} d" for m in moved
            )
            runs += " per window"
    return [
        label,
        ", ".join(f"{a:.0f}°" for a in pk.angles[:3]),
        float(np.mean([s["kappa_over_kappa0"] for s in sums])),
        float(np.mean([s["touching_pairs"] for s in sums])),
        runs,
    ]


def _case_row(rows: list, label: str) -> list | None:
    """The row of sensitivity case ``label`` (see :func:`_sens_row`), or None."""
    return next((r for r in rows if r[0] == label), None)


def _row_angles(row: list) -> list[float]:
    """The folded peak angles (degrees) of a sensitivity row."""
    return _peak_angles(row[1])


def _peak_angles(peaks: str) -> list[float]:
    """The angles (degrees) of a peak list as the pages show it ("90°, 31°")."""
    return [float(a) for a in re.findall(r"(\d+)°", str(peaks))]


def _mean_steady_steps(folders: list[Path]) -> float | None:
    """Mean steps of the runs, or None unless every one of them became steady."""
    sums = [_summary(f) for f in folders]
    if not sums or any(s["status"] != "steady" for s in sums):
        return None
    return float(np.mean([s["steps"] for s in sums]))


def _kappa_drift(folder: Path) -> float:
    """Relative change of κ_macro/κ0 over the last quarter of a run's steps (timeseries.csv)."""
    data = np.genfromtxt(folder / "timeseries.csv", delimiter=",", names=True)
    k = np.atleast_1d(data["kappa_over_kappa0"])
    return relative_drift(k, 0.25) if k.size >= 4 else float("nan")


def _line_crowding(config: SimulationConfig, folders: list[Path]) -> dict:
    """Fractions of grains whose centres lie within 2d of the inlet / outlet line (final state).

    For the initial lattice both are about 2d/Ly; a larger value shows grains piled on a line.
    """
    d = config.grains.diameter
    _, ly = config.box
    top, bottom = [], []
    for f in folders:
        y = _final_positions(f)[:, 1]
        top.append(float(np.mean(y > ly - 2 * d)))
        bottom.append(float(np.mean(y < 2 * d)))
    start = [float(np.mean(y0 > ly - 2 * d)) for y0 in [_initial_y(config)]]
    return {
        "near_inlet_fraction": float(np.mean(top)),
        "near_outlet_fraction": float(np.mean(bottom)),
        "near_line_fraction_initial": start[0],
    }


def run_commits(runs: Path) -> dict[str, int]:
    """How many run folders under ``runs`` were computed at each commit (their provenance)."""
    counts: dict[str, int] = {}
    for f in sorted(Path(runs).glob("**/provenance.json")):
        commit = str(json.loads(f.read_text()).get("commit", "unknown"))
        counts[commit] = counts.get(commit, 0) + 1
    return counts


#: the smallest error an angle is quoted with: half a bin of the 36-bin histograms (a bootstrap
#: spread below that, e.g. 0° for a peak that every resample puts in the same bin, or for the
#: extremum that a folded, symmetric profile always has at 90°, is resolution, not accuracy)
ANGLE_RESOLUTION = 2.5
#: an angle agrees with the paper's within this many degrees (two bins)
ANGLE_AGREEMENT = 10.0


def _angle_error(err: float) -> float:
    """A peak's quoted error: its bootstrap spread, at least :data:`ANGLE_RESOLUTION`."""
    return max(float(err), ANGLE_RESOLUTION) if np.isfinite(err) else float(err)


def _angle_with_error(angle: float, err: float) -> str:
    if not np.isfinite(err):
        return f"{angle:.0f}°"
    e = _angle_error(err)
    return f"{angle:.0f}° ± {e:.1f}°" if e < 10.0 else f"{angle:.0f}° ± {e:.0f}°"


def _peak_near(pk, err, target: float, window: float = 15.0) -> tuple[float, float] | None:
    """The folded peak nearest ``target`` (and its bootstrap error) if within ``window``."""
    if not len(pk.angles):
        return None
    i = int(np.argmin(np.abs(np.asarray(pk.angles) - target)))
    a = float(pk.angles[i])
    return (a, float(err[i])) if abs(a - target) <= window else None


def comparison_rows(
    peaks: dict,
    peak_err: dict,
    interior_peaks: dict,
    interior_peak_err: dict,
    flatness: dict,
    fit,
    kstats: dict,
) -> list[dict]:
    """The comparison with the paper, one row per statement of its text: quantity, ours,
    paper, verdict (and the numbers behind them). Peak errors are bootstrap spreads over the
    realizations (:func:`porenet.analysis.peak_uncertainty`), at least
    :data:`ANGLE_RESOLUTION`; "agrees" for an angle means within :data:`ANGLE_AGREEMENT` of the
    paper's."""
    rows: list[dict] = []

    def add(quantity: str, ours: str, paper: str, verdict: str, **values) -> None:
        rows.append({"quantity": quantity, "ours": ours, "paper": paper, "verdict": verdict,
                     **values})  # fmt: skip

    def angle_row(quantity, pk, err, target, paper, main_only):
        if main_only:
            hit = (float(pk.angles[0]), float(err[0])) if len(pk.angles) else None
        else:
            hit = _peak_near(pk, err, target)
        others = ", ".join(f"{a:.0f}°" for a in pk.angles) or "none"
        if hit is None:
            add(quantity, f"no peak near {target:.0f}° (peaks: {others})", paper, "differs")
            return
        verdict = "agrees" if abs(hit[0] - target) <= ANGLE_AGREEMENT else "differs"
        add(
            quantity, _angle_with_error(*hit), paper, verdict, angle=hit[0],
            error=_angle_error(hit[1]), bootstrap_error=hit[1],
        )  # fmt: skip

    if 0.57 in peaks:
        angle_row("most frequent angle, φ = 0.57", peaks[0.57], peak_err[0.57], 90.0,
                  "≈ 90°", True)  # fmt: skip
        angle_row("secondary angle, φ = 0.57", peaks[0.57], peak_err[0.57], 25.0,
                  "≈ 25° (and 155°)", False)  # fmt: skip
    if 0.71 in peaks:
        angle_row("preferred angle, φ = 0.71", peaks[0.71], peak_err[0.71], 60.0,
                  "≈ 60° (and 120°)", True)  # fmt: skip
        lo, hi = PAPER["chevron_range"]
        pk, err = interior_peaks[0.71], interior_peak_err[0.71]
        if len(pk.angles):
            a = float(pk.angles[0])
            # a folded peak at 90° is one direction (along the flow), not the pair α, 180° − α
            # of a chevron's arms, which the paper links to its 60°/120° (folded peaks always
            # lie in [0°, 90°], so the range test alone could only fail below 30°)
            if abs(a - 90.0) <= CHEVRON_AXIS_TOLERANCE:
                verdict = "no chevron pair (the main peak is along the flow)"
            else:
                verdict = "inside the range" if lo <= a <= hi else "outside the range"
            add(
                "chevron angle (main peak away from the lines, φ = 0.71)",
                _angle_with_error(a, float(err[0])),
                f"experiments (paper's Ref. Adrian 2003): {lo:.0f}°–{hi:.0f}°",
                verdict,
                angle=a,
                error=_angle_error(float(err[0])),
                bootstrap_error=float(err[0]),
            )
    for phi, which in flatness.items():
        stated = phi in PAPER["flat_range"]
        for key, label in (("all", "all pairs"), ("interior", "pairs away from the lines")):
            if key == "interior" and not stated:
                continue
            f = which[key]
            if not np.isfinite(f.spread):
                ours = "no test (no pairs in the range)"
                verdict = "—"
            elif not np.isfinite(f.p_value):
                ours = (
                    f"bins scatter by {100 * f.spread:.0f} % about their mean, largest/smallest "
                    f"{f.max_over_min:.2f}; {100 * f.fraction:.0f} % of the pairs (uniform: "
                    f"{100 * f.uniform_fraction:.0f} %); no χ² test (one realization, or a bin "
                    "with the same count in every realization, i.e. zero standard error)"
                )
                verdict = "—"
            else:
                ours = (
                    f"bins scatter by {100 * f.spread:.0f} % about their mean (realization "
                    f"scatter alone: {100 * f.noise:.0f} %), largest/smallest "
                    f"{f.max_over_min:.2f}, χ²/dof = {f.chi2_reduced:.2f} (p = {f.p_value:.2g}); "
                    f"{100 * f.fraction:.0f} % of the pairs (uniform: "
                    f"{100 * f.uniform_fraction:.0f} %)"
                )
                verdict = (
                    "flat within the scatter"
                    if f.p_value >= 0.01
                    else f"not flat within the scatter (p < 0.01; largest/smallest "
                    f"{f.max_over_min:.2f})"
                )
            add(
                f"flatness of N(α) over {f.lo:.0f}°–{f.hi:.0f}°, φ = {phi:.2f}, {label}",
                ours,
                "approximately the same probability" if stated else "— (for comparison)",
                verdict,
                porosity=phi,
                **asdict(f),
            )
    for name, ours, err, paper in (
        ("fit a", fit.a, fit.a_err, PAPER["a"]),
        ("fit b", fit.b, fit.b_err, PAPER["b"]),
        (
            "φ where κ diverges, exp(−a/b)",
            fit.phi_divergence,
            fit.phi_divergence_err,
            float(np.exp(-PAPER["a"] / PAPER["b"])),
        ),
    ):
        z = (ours - paper) / err if err > 0 else float("inf")
        derived = name.startswith("φ where")  # the paper gives a and b, not exp(−a/b)
        add(
            name,
            f"{ours:.3g} ± {err:.2g}",
            f"{paper:.3g} (from its a, b; text: close to 0.8)" if derived else f"{paper:.3g}",
            "agrees within 2 s.e." if abs(z) <= 2 else f"differs by {abs(z):.0f} s.e.",
            value=float(ours),
            error=float(err),
            paper_value=float(paper),
        )
    for phi, paper_steps in PAPER["steps"].items():
        if phi not in kstats:
            continue
        v = kstats[phi]
        if v["steady"]:
            mean = v["steady_steps_mean"]
            ours = f"{mean:.0f}" + (
                f" ± {v['steady_steps_se']:.0f}" if np.isfinite(v["steady_steps_se"]) else ""
            )
            lo, hi = v["steady_steps_range"]
            ours += f", range {lo}–{hi}"
            verdict = f"{mean / paper_steps:.2f} × the paper's" + _outside_range(
                paper_steps, lo, hi
            )
        else:
            mean, ours, verdict = float("nan"), "no run steady", "—"
        add(
            f"steps to the steady state, φ = {phi:.2f}",
            f"{ours} ({v['steady']}/{v['runs']} runs steady)",
            f"{paper_steps}",
            verdict,
            value=mean,
            paper_value=paper_steps,
        )
    return rows


def sensitivity_cases(
    preset: Preset, config: SimulationConfig, l2w_curve: bool
) -> list[tuple[float, str, dict]]:
    """The sensitivity cases as ``(porosity, label, overrides of the preset's config)``, per
    porosity in the order of the page's table: the parameters first, then the modelling
    choices (DESIGN §3.7–3.8), the slide rule (it does not settle: its own stated cap) and Δt
    halved (twice the steps, twice the steady-state window).
    ``l2w_curve``: whether the l = 2w permeability curve exists."""
    frac = config.dynamics.max_step_fraction
    dp = config.flow.pressure_drop
    slide_cap = min(preset.max_steps, preset.slide_max_steps)
    stop_rule = config.dynamics.contact_rule == "stop"
    per_phi: list[tuple[str, dict]] = [
        ("pressure_x10", {"flow.pressure_drop": 10 * dp}),
        ("pressure_x0.1", {"flow.pressure_drop": 0.1 * dp}),
        ("reservoirs_at_outermost_grains", {"flow.reservoir": "outermost_grains"}),
    ]
    if stop_rule and config.dynamics.line_push == "along_flow":
        per_phi.append(("line_push_project", {"dynamics.line_push": "project"}))
    if l2w_curve:
        per_phi.append(("cell_length_2w", {"curve": str(L2W_CURVE)}))
    if stop_rule:
        per_phi.append(
            (
                "contact_rule_slide",
                {"dynamics.contact_rule": "slide", "run.max_steps": slide_cap},
            )
        )
    per_phi.append(
        (
            "dt_halved",
            {
                "dynamics.max_step_fraction": frac / 2,
                "dynamics.dt": config.dynamics.dt / 2,
                "run.max_steps": 2 * preset.max_steps,
                "run.steady_window": 2 * config.run.steady_window,
            },
        )
    )
    return [(phi, label, ov) for phi in preset.sensitivity_porosities for label, ov in per_phi]


#: the sensitivity cases whose runs take longest, longest first: slower steps (the frictionless
#: projection's QPs, docs/dynamics.md) over more steps (the ``project`` push-back settles late),
#: or twice the steps (Δt halved)
SLOW_CASES = ("line_push_project", "contact_rule_slide", "dt_halved")


def pool_order(cases: list[tuple[float, str, dict]]) -> list[tuple[float, str, dict]]:
    """The cases in the order their runs enter the one pool: longest expected first (the
    :data:`SLOW_CASES`, then the rest; higher porosities, which take more steps to settle,
    first within each), so that no job is left alone with a long run at the end. The price:
    an invocation stopped part-way has computed the slow cases first, so a page made then
    from the finished runs (``--existing-runs-only``) lacks cheap rows rather than slow ones."""

    def key(case: tuple[float, str, dict]) -> tuple[int, float]:
        phi, label, _ = case
        slow = SLOW_CASES.index(label) if label in SLOW_CASES else len(SLOW_CASES)
        return slow, -phi

    return sorted(cases, key=key)


def extend_runs(sources: list[Path], targets: list[Path], max_steps: int, jobs: int) -> None:
    """Continue copies of the finished runs ``sources`` to ``max_steps`` in ``targets``
    (resumed from their last checkpoint: bit-identical to runs started with that cap). Targets
    that already hold a finished run of that cap are kept, one of another cap is refused
    (naming the key); the sources are never changed.

    A target is the source copied whole (into a ``.partial`` folder, then renamed) with the
    cap raised in its ``config.toml``; the copies then run in the sweep's pool
    (:func:`porenet.sweep.run_sweep`), so an interrupted invocation stops them at a
    checkpoint, and the next one resumes them where they stopped."""
    tasks = []
    for src, dst in zip(sources, targets, strict=True):
        cfg = load_config(src / CONFIG)
        # the curve path as the source's runs resolve it (a relative one is relative to src)
        cfg = cfg.with_overrides({"curve": _curve_path(cfg, src), "run.max_steps": max_steps})
        if dst.exists() and not ((dst / CONFIG).is_file() and (dst / CHECKPOINT).is_file()):
            shutil.rmtree(dst)  # not a run folder: a copy an older invocation left half-made
        if not dst.exists():
            partial = dst.with_name(dst.name + ".partial")
            if partial.exists():
                shutil.rmtree(partial)  # a copy that a killed invocation left half-written
            # no summary or final state: a copy is never a finished run
            ignore = shutil.ignore_patterns(".porenet.lock", SUMMARY, FINAL)
            shutil.copytree(src, partial, ignore=ignore)
            rewrite_config(partial, cfg)
            restart_run_time(partial)  # the copied steps are the source's run time
            partial.rename(dst)
        # a target that holds another extension (another cap) is refused, naming the key
        tasks.append(SweepTask(cfg.network.porosity, cfg.network.seed, dst, cfg))
    if tasks:
        run_sweep(tasks[0].config, tasks, jobs=jobs)


def raise_step_caps(config: SimulationConfig, tasks: list[SweepTask]) -> None:
    """Raise the step cap stored in the run folders of ``tasks`` that hold a run of the
    requested configuration but for a lower ``run.max_steps`` (a preset's cap raised, a case
    that now runs to the main cap): the sweep then resumes a capped run from its last
    checkpoint (bit-identical to one started with that cap) and reuses a steady one, which
    would have stopped at the same step. Any other difference is left for the sweep to refuse."""
    for task in tasks:
        found = stored_differences(config, task)
        if found is None:
            continue
        stored, wanted, keys = found
        if keys == ["run.max_steps"] and stored.run.max_steps < wanted.run.max_steps:
            with run_lock(task.folder):
                rewrite_config(
                    task.folder, stored.with_overrides({"run.max_steps": wanted.run.max_steps})
                )


def is_current(config: SimulationConfig, task: SweepTask) -> bool:
    """Whether the task's folder holds a finished run of the requested configuration."""
    found = stored_differences(config, task)
    return found is not None and not found[2] and is_finished(task.folder)


def run_makespan(runs: Path, since: float | None = None) -> dict:
    """Wall time over which the run folders under ``runs`` were computed.

    ``makespan_s``: from the first ``config.toml`` (written when a run starts) to the last
    ``summary.json`` (written when it ends), file times; it includes any pause between
    sittings. ``busy_s``: the length of the union of the runs' computing intervals, i.e. the
    wall time during which at least one run was computing: each sitting's, as the summary
    records them (``sitting_intervals``, each up to the sitting's last checkpoint), or, for a
    summary of older code, [end − wall_time_s, end], its last sitting only; ``run_s``: their
    sum; ``resumed``: the runs computed in more than one sitting (or whose sittings are
    unknown); ``unrecorded``: those of them whose earlier sittings are not recorded (then
    ``busy_s`` is a lower bound). With ``since`` (a file time, the start of this invocation):
    ``computed``, the number of runs that ended after it (computed or finished by this
    invocation; the others were reused)."""
    starts = [f.stat().st_mtime for f in runs.rglob("config.toml")]
    intervals, ends, resumed, unrecorded = [], [], 0, 0
    for f in runs.rglob("summary.json"):
        end = f.stat().st_mtime
        summary = read_json(f)
        summary = summary if isinstance(summary, dict) else {}
        several = summary.get("sittings") != 1  # (unknown in summaries of older code)
        recorded = sitting_intervals_of(summary)
        if recorded is None:
            recorded = [(end - float(summary.get("wall_time_s") or 0.0), end)]
            unrecorded += several
        intervals += recorded
        ends.append(end)
        resumed += several
    computed = {} if since is None else {"computed": sum(e >= since for e in ends)}
    if not starts or not intervals:
        return {
            "runs": 0, "makespan_s": 0.0, "busy_s": 0.0, "run_s": 0.0, "resumed": 0,
            "unrecorded": 0, **computed,
        }  # fmt: skip
    return {
        "runs": len(ends),
        "makespan_s": max(ends) - min(starts),
        "busy_s": union_length(intervals),
        "run_s": sum(e - b for b, e in intervals),
        "resumed": resumed,
        "unrecorded": unrecorded,
        **computed,
    }


def _shown_folder(folder: Path) -> str:
    """``folder`` as a page names it: relative to the repository when inside it (the default
    ``out/report/<preset>/``), else as given; with a trailing slash."""
    folder = Path(folder)
    try:
        shown = folder.resolve().relative_to(ROOT.resolve()).as_posix()
    except ValueError:
        shown = str(folder)
    return shown.rstrip("/") + "/"


def _invocation_sentence(wall: float, computed: int, runs: int, runs_dir: str) -> str:
    """What this invocation did: the runs it computed and the finished ones it reused."""
    took = f"this invocation took {wall:.0f} s wall time"
    if computed >= runs:
        return f"{took} and computed all {runs} runs"
    if computed == 0:
        return f"{took}, reusing all {runs} finished runs from `{runs_dir}`"
    return (
        f"{took}, computed {computed} of the runs and reused the other {runs - computed} "
        f"finished ones from `{runs_dir}`"
    )


def _contact_rule_study() -> dict:
    """The 20×20 contact-rule study's numbers (``docs/figures/contact_rules/numbers.json``,
    written by ``python -m verification contact-rules``), or {} if it is absent."""
    from verification.contact_rules import ROOT

    path = ROOT / "docs" / "figures" / "contact_rules" / "numbers.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _study_steady(numbers: dict, case: str) -> tuple[int, int]:
    """(steady runs, runs) of one case of the contact-rule study."""
    statuses = [s for k, v in numbers.items() if k.startswith(case + "/") for s in v["statuses"]]
    return sum(s == "steady" for s in statuses), len(statuses)


def _study_peaks(case: str, phi: float) -> str:
    """'peaks P (all pairs), Q away from the lines' of the study's case at ``phi``."""
    row = _contact_rule_study().get(f"{case}/{phi:.2f}")
    if not row:
        return "no run"
    return f"peaks {row['peaks_all']} (all pairs), {row['peaks_interior']} away from the lines"


def _study_comparison(phi: float, peaks_here: str) -> str:
    """The stop rule's peaks in the 20×20 contact-rule study at ``phi`` beside this page's
    (``peaks_here``, as a sensitivity row shows them): whether the highest peak moves with the
    grid. '' without the study."""
    from verification.contact_rules import GRAINS

    row = _contact_rule_study().get(f"stop/{phi:.2f}")
    if not row:
        return ""
    moved = _main_peak_moved(peaks_here, row["peaks_all"])
    lead = (
        "The stop rule's highest peak depends on the grid"
        if moved
        else "The grid does not move the stop rule's highest peak"
    )
    return (
        f" {lead}: the {GRAINS}×{GRAINS} contact-rule study (docs/contact_rules.md) found "
        f"{_study_peaks('stop', phi)} at this porosity."
    )


def _frictionless_study_sentence(project: bool = True) -> str:
    """What the 20×20 contact-rule study says about whether the slide rule (and, with
    ``project``, the project push-back) reach a steady state, from its stored numbers."""
    from verification.contact_rules import GRAINS

    numbers = _contact_rule_study()
    cap = numbers.get("_provenance", {}).get("max_steps")
    if not numbers or cap is None:
        return "Whether they settle: docs/contact_rules.md, docs/dynamics.md §3b."
    slide = _study_steady(numbers, "slide")
    text = (
        f"In the {GRAINS}×{GRAINS} contact-rule study (docs/contact_rules.md) {slide[0]} of "
        f"{slide[1]} slide-rule runs became steady within {cap} steps, and sliding packed the "
        "layer into hexagonal patches"
    )
    if not project:
        return text + "."
    stop_project = _study_steady(numbers, "stop_project")
    return text + f"; with the `project` push-back {stop_project[0]} of {stop_project[1]} did."


def _project_steady_sentence(sens_by_phi: dict) -> str:
    """How many of the page's ``line_push_project`` runs became steady, per porosity ('' when
    the case was not run)."""
    parts = []
    for phi, rows in sorted(sens_by_phi.items()):
        for row in rows:
            if row[0] == "line_push_project":
                steady, runs = _row_runs(row)
                parts.append(f"{steady} of {runs} at φ = {phi:.2f}")
    return f" ({', '.join(parts)} became steady, at the steps the table gives)" if parts else ""


def _duration(seconds: float) -> str:
    """A wall time in minutes below an hour, else in hours."""
    return f"{seconds / 60:.1f} min" if seconds < 3600 else f"{seconds / 3600:.1f} h"


def _unrecorded(makespan: dict) -> int:
    """The runs whose earlier sittings the busy time misses (:func:`run_makespan`; unknown,
    so taken as some, when it does not say)."""
    return int(makespan.get("unrecorded", 1))


def _lower_bound(makespan: dict) -> str:
    """What qualifies the busy time as a lower bound ('' when it covers every sitting)."""
    return " over the sittings they record, a lower bound" if _unrecorded(makespan) else ""


def _busy_text(makespan: dict) -> str:
    """The runs' busy time, "at least" when some run's earlier sittings are not recorded."""
    least = "at least " if _unrecorded(makespan) else ""
    return f"{least}{makespan['busy_s'] / 60:.1f} min"


def _sittings_counted(makespan: dict) -> str:
    """Which sittings the busy time covers (see :func:`run_makespan`)."""
    unrecorded = _unrecorded(makespan)
    if not unrecorded:
        return "over every sitting of every run, each up to its end or its last checkpoint"
    runs = "run" if unrecorded == 1 else "runs"
    return (
        f"counting only the last sitting of the {unrecorded} {runs} whose sittings are not "
        "recorded (made or resumed by older code)"
    )


def _wall_target_sentence(
    preset: Preset, makespan: dict, jobs: int, commits: int, wall: float | None = None
) -> str:
    """The preset's wall-time target against the time its runs took ('' without a target).

    One measurement when this invocation computed every run, each in one sitting, by one
    commit: then ``wall`` (the invocation's, analysis included) is compared with the target.
    Otherwise the runs' busy time, a sum over sittings, is (the caveat says why)."""
    if preset.wall_target_min is None:
        return ""
    target = preset.wall_target_min
    one_sitting = (
        wall is not None
        and commits == 1
        and makespan.get("computed") == makespan["runs"]
        and makespan.get("resumed", 1) == 0
    )
    took = (wall if one_sitting else makespan["busy_s"]) / 60.0
    ratio = took / target
    lower = not one_sitting and _unrecorded(makespan)  # (took is a lower bound)
    if ratio <= 1.0:
        verdict = "not known" if lower else "met"
    elif ratio < 1.1:
        verdict = "above it" if lower else "just above it"
    else:
        verdict = f"not met: {'at least ' if lower else ''}{ratio:.1f} times as long"
    if one_sitting:
        how = (
            "measured in one sitting: this invocation computed every run and took that wall "
            "time, analysis included"
        )
    elif commits > 1:
        how = (
            f"the runs were made by {commits} commits, in several sittings, so that time is "
            f"their busy time{_lower_bound(makespan)}, not one measurement"
        )
    else:
        how = (
            "the runs were computed in several sittings, by earlier invocations or resumed in "
            f"a later one, so that time is their busy time{_lower_bound(makespan)}, not one "
            "measurement"
        )
    sep = ", " if one_sitting else "; "
    return (
        f" The target for this preset is at most {target:g} min with {jobs} jobs: {verdict} "
        f"({took:.1f} min{sep}{how})."
    )


def run_time_by_part(runs: Path) -> list[dict]:
    """Where the computing time of the finished runs under ``runs`` went: one row per part of
    the report (``main``, each sensitivity case), largest run time first.

    Each row: ``runs``; ``run_s`` (the runs' run times summed, sittings included:
    :func:`porenet.runner.run_time_of`) and its ``share`` of all parts; ``steps`` those times
    cover and ``steps_per_s`` over the part; ``partial``, the runs whose time covers only
    their later steps, and ``partial_origins``, their count per reason
    (:class:`porenet.runner.RunTime`: ``copy`` for the copies :func:`extend_runs` continued,
    ``older checkpoint`` for runs resumed from checkpoints of older code);
    ``split_s``, the parts of the step (``timings_s``) summed over the runs, and ``largest``,
    the name of the largest of them."""
    parts: dict[str, dict] = {}
    for f in sorted(runs.rglob("summary.json")):
        rel = f.parent.relative_to(runs).parts or (".",)
        name = rel[1] if rel[0] == "sensitivity" and len(rel) > 1 else rel[0]
        summary = read_json(f)
        if not isinstance(summary, dict):
            summary = {}  # a damaged summary: a run of unknown time (run_makespan counts it too)
        took = run_time_of(summary)
        row = parts.setdefault(
            name, {"part": name, "runs": 0, "run_s": 0.0, "steps": 0.0, "partial": 0}
        )
        row["runs"] += 1
        row["run_s"] += took.seconds
        row["steps"] += took.steps
        if summary and not took.complete:
            row["partial"] += 1
            origins = row.setdefault("partial_origins", {})
            origins[took.origin] = origins.get(took.origin, 0) + 1
        split = row.setdefault("split_s", {})
        for key, value in (summary.get("timings_s") or {}).items():
            split[key] = split.get(key, 0.0) + float(value)
    total = sum(r["run_s"] for r in parts.values())
    for r in parts.values():
        r["steps"] = round(r["steps"])
        r["share"] = r["run_s"] / total if total > 0 else 0.0
        r["steps_per_s"] = r["steps"] / r["run_s"] if r["run_s"] > 0 else None
        split = r["split_s"]
        r["largest"] = max(split, key=split.get) if split else None
    return sorted(parts.values(), key=lambda r: -r["run_s"])


def _time_section(by_part: list[dict], jobs: int) -> list[str]:
    """The page's account of the computing time per part (:func:`run_time_by_part`)."""
    if not by_part:
        return []
    total = sum(r["run_s"] for r in by_part)
    rows = []
    for r in by_part:
        split = r["split_s"]
        largest = r["largest"]
        inside = sum(split.values())
        largest_text = (
            f"{largest} ({split[largest] / inside:.0%})" if largest and inside > 0 else "—"
        )
        rows.append(
            [
                r["part"],
                r["runs"],
                r["steps"],
                f"{r['run_s']:.0f}",
                f"{r['share']:.0%}",
                f"{r['steps_per_s']:.0f}" if r["steps_per_s"] else "—",
                largest_text,
            ]
        )
    origins: dict[str, int] = {}
    for r in by_part:
        for origin, n in r.get("partial_origins", {}).items():
            origins[origin] = origins.get(origin, 0) + n
    reasons = {
        "copy": "extended from a copy of another run (counting the extension)",
        "older checkpoint": "resumed from a checkpoint of older code, or timed by it "
        "(counting the steps since)",
    }
    sittings = "a run computed in several sittings counts each step it kept once"
    if origins:
        sittings += "; runs that count only their later steps (the column steps): " + ", ".join(
            f"{n} {reasons.get(origin, origin)}" for origin, n in sorted(origins.items())
        )
    return [
        "## Computing time",
        "",
        f"Run time per part of this page ({total:.0f} s summed over the runs, ≈ "
        f"{total / max(jobs, 1) / 60:.0f} min on {jobs} parallel jobs if they were perfectly "
        f"balanced; {sittings}), the steps per second over "
        "the part and the largest part of the step (`timings_s` of the runs' summaries):",
        "",
        _md_table(
            ["part", "runs", "steps", "run time (s)", "share", "steps/s", "largest part of a step"],
            rows,
        ),
        "",
    ]


def union_length(intervals: list[tuple[float, float]]) -> float:
    """Total length covered by the intervals [a, b] (overlaps counted once)."""
    total, reach = 0.0, -np.inf
    for a, b in sorted(intervals):
        if b > reach:
            total += b - max(a, reach)
            reach = b
    return total


def _initial_y(config: SimulationConfig) -> np.ndarray:
    from porenet.lattice import regularized_random_network

    return regularized_random_network(config.network, config.grains.diameter)[0][:, 1]


def build_report(
    preset_name: str = "quick",
    jobs: int = 2,
    runs_dir: Path | None = None,
    docs_dir: Path | None = None,
    log=print,
    existing_runs_only: bool = False,
) -> Path:
    """Run the preset's runs (finished ones are reused), analyse them, write the page.

    ``existing_runs_only``: start no run; every main run must be finished, and sensitivity
    cases whose runs are not all finished are listed on the page as not computed (for a page
    made within a time budget, or a rerun of the analysis alone)."""
    t_start = time.perf_counter()
    t_files = time.time()  # file times of the runs this invocation ends come after it
    preset = PRESETS[preset_name]
    runs = Path(runs_dir or ROOT / "out" / "report" / preset.name)
    docs = Path(docs_dir or ROOT / "docs" / "report" / preset.name)
    config = preset.config()
    curve = PermeabilityCurve.load(config.curve or None)
    d = config.grains.diameter
    seeds = list(range(1, preset.realizations + 1))

    # 1. the main sweep -----------------------------------------------------------------------
    main_runs = runs / "main"
    log(
        f"report[{preset.name}]: {len(preset.porosities)} porosities × {preset.realizations} "
        f"realizations, {preset.grains}×{preset.grains} grains → {main_runs}"
    )
    # higher porosities take more steps to settle: start them first, so that no job is left
    # alone with a long run at the end
    main_tasks = tasks_for(main_runs, sorted(preset.porosities, reverse=True), preset.realizations)
    if existing_runs_only:
        missing = [t.folder for t in main_tasks if not is_current(config, t)]
        if missing:
            raise InputError(
                f"{len(missing)} of the {len(main_tasks)} main runs are not finished with the "
                f"preset's configuration (e.g. {str(missing[0])!r}); run the report without "
                "--existing-runs-only first"
            )
    else:
        raise_step_caps(config, main_tasks)
        run_sweep(config, main_tasks, jobs=jobs)

    # 2. analysis -----------------------------------------------------------------------------
    from porenet.analysis import DEFAULT_DELTA

    ((flat_lo, flat_hi),) = PAPER["flat_range"].values()  # the range the paper calls flat
    hist, peaks, interior_peaks, hist_in = {}, {}, {}, {}
    peak_err, interior_peak_err, flatness = {}, {}, {}
    lx_of = {}
    for phi in preset.porosities:
        lx_of[phi] = config.with_overrides({"network.porosity": phi}).box[0]
    for phi in preset.figure_porosities:
        folders = [run_folder(main_runs, phi, s) for s in seeds]
        hist[phi] = mean_histogram(_angles_for(folders, d, lx_of[phi], DEFAULT_DELTA), bins=36)
        peaks[phi] = histogram_peaks(hist[phi], fold=True)
        ly = config.with_overrides({"network.porosity": phi}).box[1]
        hist_in[phi] = mean_histogram(
            _angles_for(folders, d, lx_of[phi], DEFAULT_DELTA, interior_ly=ly), bins=36
        )
        interior_peaks[phi] = histogram_peaks(hist_in[phi], fold=True)
        peak_err[phi] = peak_uncertainty(hist[phi], fold=True).rms
        interior_peak_err[phi] = peak_uncertainty(hist_in[phi], fold=True).rms
        # over the range the paper calls flat at 0.80; at the other porosities for comparison
        flatness[phi] = {
            "all": range_flatness(hist[phi], flat_lo, flat_hi),
            "interior": range_flatness(hist_in[phi], flat_lo, flat_hi),
        }
    history = {
        phi: histogram_history(
            [run_folder(main_runs, phi, s) for s in seeds], d, lx_of[phi], (flat_lo, flat_hi)
        )
        for phi in preset.figure_porosities
    }
    history = {phi: rows for phi, rows in history.items() if rows}
    kstats = _porosity_stats(config, main_runs, preset.porosities, seeds)
    phis = np.array(preset.porosities)
    kmean = np.array([kstats[p]["kappa_ratio_mean"] for p in preset.porosities])
    kse = np.array([kstats[p]["kappa_ratio_se"] for p in preset.porosities])
    sigma = kse if np.all(np.isfinite(kse)) and np.all(kse > 0) else None
    fit = kappa_fit(phis, kmean, sigma)
    samples = [kstats[p]["kappa_ratios"] for p in preset.porosities]
    fit_bootstrap = (
        bootstrap_inverse_log(phis, samples, sigma)
        if sigma is not None and min(len(k) for k in samples) >= 2
        else None
    )

    # 3. figures --------------------------------------------------------------------------------
    from porenet.network import render_run
    from porenet.plotting import plot_histograms, plot_kappa_vs_porosity, plot_permeability_curve

    docs.mkdir(parents=True, exist_ok=True)
    conf_pngs = {}
    for phi in preset.figure_porosities:
        folder = run_folder(main_runs, phi, seeds[0])
        png = render_run(folder)
        target = docs / f"conf_{phi:.2f}.png"
        target.write_bytes(png.read_bytes())
        conf_pngs[phi] = target.name
    # pattern formation, one run per figure porosity (snapshots every run.snapshot_every steps)
    from porenet.animation import animate_run

    anim_gifs = {}
    for phi in preset.figure_porosities:
        folder = run_folder(main_runs, phi, seeds[0])
        n_snaps = len(list((folder / "snapshots").glob("step_*.npz")))
        if n_snaps:
            gif, _ = animate_run(
                folder, docs / f"anim_{phi:.2f}.gif", fps=8, every=max(1, -(-n_snaps // 60))
            )
            anim_gifs[phi] = gif.name
    plot_histograms(
        docs / "grud.png",
        hist,
        PAPER["peak_angles"],
        interior=hist_in,
        paper_ranges=PAPER["flat_range"],
    )
    plot_kappa_vs_porosity(docs / "kappa_p.png", phis, kmean, kse, fit)
    table = curve.table_arrays() if hasattr(curve, "table_arrays") else None
    w = np.array([r["w_over_d"] for r in curve.table])
    kap = np.array([r["kappa_over_d2"] for r in curve.table]) / curve.kappa0_over_d2
    rel = np.array([r["rel_error"] for r in curve.table])
    lo, hi = curve.polynomial_range
    plot_permeability_curve(
        docs / "k2.png",
        w,
        kap,
        rel,
        lambda x: np.polyval(np.asarray(curve.polynomial)[::-1], x),
        (lo, hi),
        interpolant=curve.kappa_ratio,
    )
    _ = table

    # 4. sensitivity ------------------------------------------------------------------------------
    sens_seeds = seeds[: preset.sensitivity_realizations]
    sens_not_run: list[str] = []
    cases = sensitivity_cases(preset, config, L2W_CURVE.is_file())

    def case_tasks(phi: float, label: str, overrides: dict) -> list[SweepTask]:
        case = config.with_overrides(overrides)
        return tasks_for(runs / "sensitivity" / label, [phi], len(sens_seeds), config=case)

    if not existing_runs_only:
        # every case of every porosity in one pool (a pool per case idles a job whenever its
        # runs differ in length), the slowest first
        tasks = [t for phi, label, ov in pool_order(cases) for t in case_tasks(phi, label, ov)]
        raise_step_caps(config, tasks)
        if tasks:
            run_sweep(config, tasks, jobs=jobs)

    sens_by_phi: dict[float, list] = {}
    sens_steps: dict[float, dict] = {}  # mean steps to steady per case (None: not all steady)
    for phi in preset.sensitivity_porosities:
        base_folders = [run_folder(main_runs, phi, s) for s in sens_seeds]
        sens_steps[phi] = {"reference": _mean_steady_steps(base_folders)}
        rows = [_sens_row("reference", base_folders, d, lx_of[phi])]
        labelled = [(label, ov) for p, label, ov in cases if p == phi]
        # whether the cap is late enough: the capped main runs continued to twice the cap
        if any(_summary(f)["status"] != "steady" for f in base_folders):
            labelled.append(("step_cap_x2", {"run.max_steps": 2 * preset.max_steps}))
        for label, overrides in labelled:
            tasks = case_tasks(phi, label, overrides)
            folders = [t.folder for t in tasks]
            if existing_runs_only and not all(is_current(config, t) for t in tasks):
                sens_not_run.append(f"`{label}` at φ = {phi:.2f}")
                continue
            if label == "step_cap_x2" and not existing_runs_only:
                extend_runs(base_folders, folders, 2 * preset.max_steps, jobs)
            sens_steps[phi][label] = _mean_steady_steps(folders)
            rows.append(_sens_row(label, folders, d, lx_of[phi]))
        sens_by_phi[phi] = rows
    delta_table = {
        phi: delta_sensitivity(
            [_final_positions(run_folder(main_runs, phi, s)) for s in sens_seeds],
            d,
            lx_of[phi],
            list(preset.deltas),
        )
        for phi in preset.sensitivity_porosities
    }

    # 5. the document -------------------------------------------------------------------------------
    wall = time.perf_counter() - t_start
    run_wall = sum(v["run_time_s"] for v in kstats.values())
    makespan = run_makespan(runs, since=t_files)
    makespan["main"] = run_makespan(main_runs)
    time_by_part = run_time_by_part(runs)
    comparison = comparison_rows(
        peaks, peak_err, interior_peaks, interior_peak_err, flatness, fit, kstats
    )
    numbers = {
        "preset": asdict(replace(preset, overrides=dict(preset.overrides))),
        "comparison": comparison,
        "peak_errors": {str(p): [float(e) for e in v] for p, v in peak_err.items()},
        "interior_peak_errors": {
            str(p): [float(e) for e in v] for p, v in interior_peak_err.items()
        },
        "flatness": {str(p): {k: asdict(f) for k, f in v.items()} for p, v in flatness.items()},
        "run_commits": run_commits(runs),
        "histogram_history": {str(p): rows for p, rows in history.items()},
        "sensitivity_steps": {str(p): v for p, v in sens_steps.items()},
        "delta_sensitivity": {
            str(p): [
                {
                    "delta": r.delta,
                    "pairs_mean": r.mean_pairs,
                    "pairs_std_error": r.std_error_pairs,
                    "contact_number": r.contact_number,
                    "peaks_deg": list(r.peak_angles),
                }
                for r in t.rows
            ]
            for p, t in delta_table.items()
        },
        "sensitivity_not_run": sens_not_run,
        "config": config.to_dict(),
        "peaks": {str(p): [float(a) for a in peaks[p].angles] for p in peaks},
        "interior_peaks": {str(p): [float(a) for a in v.angles] for p, v in interior_peaks.items()},
        "kappa": {str(p): v for p, v in kstats.items()},
        "fit": {
            "a": fit.a,
            "b": fit.b,
            "a_err": fit.a_err,
            "b_err": fit.b_err,
            "phi_divergence": fit.phi_divergence,
            "phi_divergence_err": fit.phi_divergence_err,
            "chi2_reduced": fit.chi2_reduced,
            "errors_scaled_by_chi2": not fit.absolute_sigma,
            "method": fit.method,
            "bootstrap": None if fit_bootstrap is None else asdict(fit_bootstrap),
        },
        "sensitivity": {str(p): rows for p, rows in sens_by_phi.items()},
        "wall_time_s": wall,
        "run_makespan": makespan,
        "run_time_by_part": time_by_part,
        "jobs": jobs,
        "curve_provisional": bool(curve.provisional),
        "provenance": provenance(),
    }
    write_json_atomic(docs / "numbers.json", numbers)
    write_text_atomic(
        docs / "index.md",
        _markdown(
            ReportData(
                preset=preset,
                config=config,
                curve=curve,
                kstats=kstats,
                peaks=peaks,
                interior_peaks=interior_peaks,
                fit=fit,
                fit_bootstrap=fit_bootstrap,
                conf_pngs=conf_pngs,
                anim_gifs=anim_gifs,
                sens_by_phi=sens_by_phi,
                delta_table=delta_table,
                wall=wall,
                run_wall=run_wall,
                makespan=makespan,
                time_by_part=time_by_part,
                jobs=jobs,
                prov=numbers["provenance"],
                comparison=comparison,
                run_commits=numbers["run_commits"],
                sens_steps=sens_steps,
                sens_not_run=sens_not_run,
                history=history,
                runs_shown=_shown_folder(runs),
            )
        ),
    )
    log(f"report[{preset.name}]: wrote {docs / 'index.md'} in {wall:.0f} s")
    return docs / "index.md"


@dataclass(frozen=True)
class ReportData:
    """Everything the Markdown page shows, computed by :func:`build_report`."""

    preset: Preset
    config: SimulationConfig
    curve: PermeabilityCurve
    kstats: dict
    peaks: dict
    interior_peaks: dict
    fit: object
    conf_pngs: dict
    anim_gifs: dict
    sens_by_phi: dict
    delta_table: object
    wall: float
    run_wall: float
    makespan: dict
    jobs: int
    prov: dict
    comparison: list
    run_commits: dict
    sens_steps: dict
    sens_not_run: list
    history: dict
    runs_shown: str  # the runs folder as the page names it (see _shown_folder)
    fit_bootstrap: object = None
    time_by_part: list = field(default_factory=list)


def _markdown(r: ReportData) -> str:
    preset, config, curve, kstats, peaks = r.preset, r.config, r.curve, r.kstats, r.peaks
    interior_peaks, fit, conf_pngs = r.interior_peaks, r.fit, r.conf_pngs
    delta_table, wall, run_wall, prov = r.delta_table, r.wall, r.run_wall, r.prov
    d = config.grains.diameter
    invocation = _invocation_sentence(
        wall, r.makespan["computed"], r.makespan["runs"], r.runs_shown
    )
    lines = [f"# Reproducibility report — preset `{preset.name}`", ""]
    lines += [
        f"Generated by `make report PRESET={preset.name}` (`python -m verification report --preset "
        f"{preset.name}`). Computing its {r.makespan['runs']} runs (main and sensitivity) took "
        f"{_busy_text(r.makespan)} wall time on this "
        f"machine with {r.jobs} parallel jobs (the time during which at least one run was "
        f"computing, {_sittings_counted(r.makespan)}; "
        f"{_duration(r.makespan['makespan_s'])} from the first start to the last "
        "finish, pauses between sittings included); the "
        f"main runs took {_busy_text(r.makespan['main'])} of that wall time "
        f"({run_wall:.0f} s of run time summed over runs)"
        f"; {invocation}. Every number below is computed from the runs, made by the code "
        "at the commits listed in the provenance section, and analysed by the code at the "
        "commit given there; the paper's values are quoted from its text (or derived from "
        "its fit's a and b, where the page says so)."
        + _wall_target_sentence(preset, r.makespan, r.jobs, len(r.run_commits), wall),
        "",
    ]
    if curve.provisional:
        lines += [
            "> **The permeability curve used here is PROVISIONAL** (`porenet/data/"
            "permeability_curve.json` says so): the throat conductances do not yet come from "
            "the computed Stokes cell. Treat every number as a test of the pipeline, not as a "
            "result.",
            "",
        ]
    lines += [
        "## Set-up",
        "",
        _md_table(
            ["quantity", "value"],
            [
                ["grains", f"{preset.grains}×{preset.grains}"],
                ["realizations per porosity", preset.realizations],
                ["porosities", ", ".join(f"{p:.2f}" for p in preset.porosities)],
                [
                    "d, ρ, μ",
                    f"{d:g} m, {config.grains.density:g} kg/m³, {config.fluid.viscosity:g} Pa·s",
                ],
                ["Δp", f"{config.flow.pressure_drop:g} Pa"],
                ["step cap", preset.max_steps],
                [
                    "steady state",
                    f"max COM-frame displacement over {config.run.steady_window} steps "
                    f"< {config.run.steady_tol:g}·d",
                ],
                [
                    "time step",
                    f"adaptive={config.dynamics.adaptive}, ≤ {config.dynamics.dt:g} s, "
                    f"≤ {config.dynamics.max_step_fraction:g}·d per step",
                ],
            ],
        ),
        "",
        "## Final configurations (paper Fig. 6, `conf`)",
        "",
    ]
    for phi, png in conf_pngs.items():
        s = kstats[phi]
        lines.append(f"![φ = {phi:.2f}]({png})")
        lines.append("")
        lines.append(
            f"φ = {phi:.2f}: mean {s['steps_mean']:.0f} steps, {s['steady']}/{s['runs']} "
            f"runs steady (paper: {PAPER['steps'].get(phi, '—')} steps)."
            + (
                f" [Animation of its formation]({r.anim_gifs[phi]}) (seed 1)."
                if phi in r.anim_gifs
                else ""
            )
        )
        lines.append("")
    lines += [
        "## Angle histograms of touching pairs (paper Fig. 7, `grud`)",
        "",
        "![histograms](grud.png)",
        "",
        "Bars: mean count per realization ± 1 s.e.; red dotted: our peaks of the table below, "
        "at α and 180° − α; grey dashed: the paper's peaks (grey band: the range it calls flat).",
        "",
        _md_table(
            [
                "φ",
                "our peaks (folded to [0°, 90°]; α and 180° − α)",
                "without the rows held by the lines (both grains > 2d from them)",
                "paper",
            ],
            [
                [
                    f"{p:.2f}",
                    _angles_text(peaks[p]),
                    _angles_text(interior_peaks[p]),
                    PAPER["peaks"].get(p, "—"),
                ]
                for p in peaks
            ],
        ),
        "",
        "Peaks are listed highest first. " + _peak_discussion(peaks, interior_peaks),
        "",
    ]
    if r.history:
        lo, hi = next(iter(PAPER["flat_range"].values()))
        lines += [
            "How the histograms form (from the runs' snapshots, every "
            f"{preset.snapshot_every} steps; a stage is a share of each run's snapshots):",
            "",
            _md_table(
                [
                    "φ",
                    "stage",
                    "mean step",
                    "touching pairs",
                    "peaks (folded)",
                    f"share of pairs in {lo:.0f}°–{hi:.0f}°",
                ],
                [
                    [
                        f"{phi:.2f}",
                        f"{100 * row['fraction']:.0f} %",
                        f"{row['mean_step']:.0f}",
                        f"{row['pairs']:.0f}",
                        ", ".join(f"{a:.0f}°" for a in row["peaks"]) or "none",
                        f"{100 * row['in_flat_range']:.0f} %",
                    ]
                    for phi, rows in r.history.items()
                    for row in rows
                ],
            ),
            "",
        ]
        sentence = _history_sentence(r.history)
        if sentence:
            lines += [sentence, ""]
    lines += [
        "## Macroscopic permeability vs porosity (paper Fig. 8, `kappa_p`)",
        "",
        "![kappa vs porosity](kappa_p.png)",
        "",
        _md_table(
            [
                "φ",
                "κ_macro/κ0",
                "± s.e.",
                "runs steady",
                "κ change over the last quarter of the steps",
                "grains ≤ 2d from inlet / outlet line (initial lattice, inlet)",
            ],
            [
                [
                    f"{p:.2f}",
                    v["kappa_ratio_mean"],
                    v["kappa_ratio_se"],
                    f"{v['steady']}/{v['runs']}",
                    f"{100 * v['kappa_drift_last_quarter']:+.1f} %",
                    f"{v['near_inlet_fraction']:.2f} / {v['near_outlet_fraction']:.2f} "
                    f"({v['near_line_fraction_initial']:.2f})",
                ]
                for p, v in kstats.items()
            ],
        ),
        "",
        _md_table(
            ["fit κ/κ0 = (a + b ln φ)⁻¹", "ours", "paper"],
            [
                ["a", f"{fit.a:.3g} ± {fit.a_err:.2g}", PAPER["a"]],
                ["b", f"{fit.b:.3g} ± {fit.b_err:.2g}", PAPER["b"]],
                [
                    "φ where κ diverges, exp(−a/b)",
                    f"{fit.phi_divergence:.3g} ± {fit.phi_divergence_err:.2g}",
                    f"{np.exp(-PAPER['a'] / PAPER['b']):.3g}",
                ],
            ],
        ),
        "",
    ]
    lines += [
        "## Steps to the steady state",
        "",
        "A run ends when the largest displacement relative to the centre of mass over "
        f"{config.run.steady_window} steps falls below {config.run.steady_tol:g}·d, or at the "
        f"cap of {preset.max_steps} steps. Capped runs are listed as such; every table above "
        "that averages over realizations includes them (their state at the cap).",
        "",
        _md_table(
            ["φ", "runs steady", "steps to steady (mean ± s.e.)", "range", "capped runs", "paper"],
            [
                [
                    f"{p:.2f}",
                    f"{v['steady']}/{v['runs']}",
                    (
                        f"{v['steady_steps_mean']:.0f} ± {v['steady_steps_se']:.0f}"
                        if v["steady"] > 1
                        else (f"{v['steady_steps_mean']:.0f}" if v["steady"] else "—")
                    ),
                    "–".join(map(str, v["steady_steps_range"])) if v["steady"] > 1 else "—",
                    ", ".join(f"{c['status']} at {c['steps']}" for c in v["capped"]) or "none",
                    PAPER["steps"].get(p, "—"),
                ]
                for p, v in kstats.items()
            ],
        ),
        "",
        "The paper's steps are those of its Fig. 6 runs (40×40 grains), one number per porosity.",
        "",
    ]
    lines += [
        "## The cell's permeability curve (paper Fig. 5, `k2`)",
        "",
        "![k2](k2.png)",
        "",
        f"κ0 = {curve.kappa0_over_d2:.5g}·d²; quartic fitted on w/d ∈ "
        f"[{curve.polynomial_range[0]}, {curve.polynomial_range[1]}]; the network uses the "
        "monotone interpolant of the table over the whole range (see docs/flow.md).",
        "",
    ]
    lines += [
        "## Sensitivity",
        "",
        f"{preset.sensitivity_realizations} realizations each (same seeds as the main runs), "
        f"at φ = {_phis(list(r.sens_by_phi))}:",
        "",
    ]
    for phi, rows in r.sens_by_phi.items():
        lines += [
            f"### φ = {phi:.2f}",
            "",
            _md_table(
                [
                    "case",
                    "histogram peaks (folded)",
                    "κ_macro/κ0",
                    "touching pairs",
                    "runs steady (steps)",
                ],
                rows,
            ),
            "",
        ]
    if r.sens_not_run:
        lines += [
            "Not computed for this page (it was made from the finished runs alone, "
            "`--existing-runs-only`, within the session's time): "
            + ", ".join(r.sens_not_run)
            + ".",
            "",
        ]
    lines += [
        "`contact_rule_slide` resolves every contact by the frictionless projection; "
        "`line_push_project` resolves so only the grains the inlet overtakes, instead of "
        "pushing them along the flow (in the jammed layers examined most grains hang in chains "
        "from the inlet, docs/dynamics.md §3b). Both let touching grains slide past each "
        "other. " + _frictionless_study_sentence() + " The slide rule therefore runs to at "
        f"most {min(preset.max_steps, preset.slide_max_steps)} steps here, before a steady "
        "state; `line_push_project` runs as the main runs do, to its steady state or the cap "
        f"of {preset.max_steps} steps" + _project_steady_sentence(r.sens_by_phi) + ". The last "
        "column gives "
        f"the largest net displacement of a grain over the last steady-state window "
        f"({config.run.steady_window} steps) when they stop (steady: below "
        f"{config.run.steady_tol:g} d).",
        "",
        "Cases: `dt_halved` halves the adaptive step bound (largest displacement per step) and "
        "doubles the step cap and the steady-state window, so the same physical time is covered; "
        "`pressure_x10`/`pressure_x0.1` scale Δp (the grain Stokes number v/(nC·d) with it, since "
        "the grains are overdamped); `reservoirs_at_outermost_grains` ties the reservoir "
        "pressures to the outermost grains instead of the inlet/outlet lines (DESIGN §3.8); "
        "`cell_length_2w` uses the permeability curve computed with l_cell = 2w "
        "(`porenet/data/permeability_curve_l2w.json`)"
        + (
            "; `step_cap_x2` continues the main runs of these realizations from their last "
            "checkpoint to twice the step cap (bit-identical to runs started with that cap), "
            "which shows how far the state at the cap is from a steady one"
            if any(row[0] == "step_cap_x2" for rows in r.sens_by_phi.values() for row in rows)
            else " (`step_cap_x2`, the capped main runs continued to twice the cap, is made "
            "only when a main run of these realizations was capped; none was)"
        )
        + ". κ_macro/κ0 of each case is relative to "
        "its own curve's κ0. Differences between cases are to be read against the spread "
        "between realizations (the ± s.e. of the main table).",
        "",
    ]
    for phi, table in delta_table.items():
        lines += [
            f"Touching tolerance δ at φ = {phi:.2f} (the final states of the main runs of these "
            "realizations, pairs with distance ≤ d(1 + δ)):",
            "",
            table.to_markdown(),
            "",
        ]
    lines += [
        "## Comparison with the paper",
        "",
        "Every statement the paper makes in numbers, beside ours (angle errors: bootstrap "
        "spread of the peak over the realizations, at least half a histogram bin, "
        f"{ANGLE_RESOLUTION:g}°; an angle 'agrees' within {ANGLE_AGREEMENT:g}° of the paper's; "
        "a, b: standard errors of the weighted fit, "
        "scaled by √(χ²/dof) when the model misfits the means beyond their errors; "
        "steps: mean ± s.e. over the steady runs):",
        "",
        _md_table(
            ["quantity", "ours", "paper", "verdict"],
            [[c["quantity"], c["ours"], c["paper"], c["verdict"]] for c in r.comparison],
        ),
        "",
        _discussion(
            preset, peaks, fit, kstats, r.sens_by_phi, r.comparison, r.sens_steps, r.fit_bootstrap
        ),
        "",
    ]
    lines += _time_section(r.time_by_part, r.jobs)
    lines += [
        "## Provenance",
        "",
        _md_table(
            ["item", "value"],
            [
                ["commit (analysis and this page)", prov["commit"]],
                [
                    "commits of the runs (run folders)",
                    ", ".join(
                        f"{c[:12]}{' (uncommitted changes)' if c.endswith('-dirty') else ''}: "
                        f"{n} runs"
                        for c, n in r.run_commits.items()
                    )
                    or "—",
                ],
                *[[k, v] for k, v in prov["versions"].items()],
                ["curve provisional", curve.provisional],
                ["seeds", f"1 … {preset.realizations} per porosity"],
            ],
        ),
        "",
        (
            "Each run folder's `provenance.json` records the commit of the code the computing "
            "process had loaded (with a flag for uncommitted changes); with several commits "
            "listed, `git diff` between them shows what changed. "
            if len(r.run_commits) > 1
            else ""
        )
        + "The resolved configuration of each run is `config.toml` in its run folder "
        f"(`out/report/{preset.name}/`); `numbers.json` beside this page holds every number shown.",
    ]
    return "\n".join(lines) + "\n"


def _angles_text(pk) -> str:
    return ", ".join(f"{a:.0f}°" for a in pk.angles) or "none"


def _peak_agreement(phi: float, pk) -> bool | None:
    """Does our folded-peak list agree with the paper's statement at ``phi`` (None: no statement)?"""
    angles = list(pk.angles)
    if abs(phi - 0.57) < 1e-6:  # "most frequent angle lies in the vicinity of 90°"
        return bool(angles) and abs(angles[0] - 90) <= ANGLE_AGREEMENT
    if abs(phi - 0.71) < 1e-6:  # "preferred angle ... around 60° (and 120°)"
        return any(abs(a - 60) <= ANGLE_AGREEMENT for a in angles)
    if abs(phi - 0.80) < 1e-6:  # "no evident preferential direction"
        return not angles
    return None


def _phis(porosities) -> str:
    """ "0.57, 0.71" for a list of porosities."""
    return ", ".join(f"{p:.2f}" for p in porosities)


def _peak_discussion(peaks, interior_peaks) -> str:
    """What the histograms show against the paper, generated from the peak positions."""
    text = []
    verdict = {p: _peak_agreement(p, pk) for p, pk in peaks.items()}
    agree = [p for p, v in verdict.items() if v is not None and bool(v)]
    differ = [p for p, v in verdict.items() if v is not None and not bool(v)]
    if agree:
        text.append("Our peaks agree with the paper's description at φ = " + _phis(agree) + ".")
    if differ:
        text.append("They differ at φ = " + _phis(differ) + ".")
    hexagonal = [
        p
        for p, pk in peaks.items()
        if len(pk.angles) and min(abs(pk.angles[0] - 0), abs(pk.angles[0] - 60)) < 5
    ]
    if hexagonal:
        text.append(
            "At φ = " + _phis(hexagonal) + " the highest peak sits at 0° "
            "or 60°, the directions of close-packed (hexagonal) rows; 0° is also the direction "
            "of grains resting side by side on the inlet or outlet line."
        )

    def main_peak(pk):
        return float(pk.angles[0]) if len(pk.angles) else None

    def moved_peak(p):
        a, b = main_peak(peaks[p]), main_peak(interior_peaks[p])
        return (a is None) != (b is None) or (a is not None and abs(a - b) > 5)

    moved = [p for p in peaks if moved_peak(p)]
    same = [p for p in peaks if not moved_peak(p)]
    if moved:
        text.append(
            "Leaving out the rows held by the lines moves the highest peak at φ = "
            + _phis(moved)
            + "."
        )
    if same:
        text.append(
            "Leaving them out keeps the highest peak in place at φ = "
            + _phis(same)
            + ", so there the pattern is not only the lines' doing."
        )
    mid, high = peaks.get(0.71), peaks.get(0.80)
    if mid is not None and high is not None and len(mid.angles) and len(high.angles):
        a, b = float(mid.angles[0]), float(high.angles[0])
        if abs(a - b) <= ANGLE_AGREEMENT:
            text.append(
                f"Our φ = 0.71 and 0.80 histograms have the same highest peak ({a:.0f}°, "
                f"{b:.0f}°): the change between them that the paper describes (from 60°/120° "
                "to a flat range) is absent here."
            )
    return " ".join(text)


def _sensitivity_discussion(sens_by_phi: dict, kstats: dict, sens_steps: dict) -> str | None:
    """Each sensitivity case against the main runs of the same seeds (its ``reference`` row):
    the change of κ_macro/κ0 in per cent and in standard errors of a difference of two means
    of n runs, σ√(2/n) with σ the main runs' standard deviation at that porosity; a move of
    the highest peak beyond :data:`ANGLE_AGREEMENT`; the steps to steady against the
    reference's. Capped cases (transients) are named as such."""
    sentences = []
    for phi, rows in sens_by_phi.items():
        ref = _case_row(rows, "reference")
        k = kstats.get(phi)
        if ref is None or not k or k["runs"] < 2 or not k["kappa_ratio_se"] > 0:
            continue
        sigma = k["kappa_ratio_se"] * np.sqrt(k["runs"])
        n = _row_runs(ref)[1]
        se_diff = sigma * np.sqrt(2.0 / n)
        parts = []
        for row in rows:
            label = row[0]
            if label in ("reference", "dt_halved", "contact_rule_slide"):
                continue  # (the time step and the contact rule have paragraphs of their own)
            z = (row[2] - ref[2]) / se_diff
            change = round(100 * (row[2] / ref[2] - 1)) + 0  # (+ 0: no "-0")
            part = f"`{label}` {change:+d} % in κ/κ0 ({z:+.1f} s.e.)"
            if _main_peak_moved(ref[1], row[1]):
                part += f", highest peak {row[1] or 'none'} against {ref[1] or 'none'}"
            steps, steps_ref = (
                sens_steps.get(phi, {}).get(label),
                sens_steps.get(phi, {}).get("reference"),
            )
            if _row_capped(row):
                part += " (capped: a transient)"
            elif steps and steps_ref:
                part += f", {steps / steps_ref:.2f}× the steps to steady"
            parts.append(part)
        if parts:
            sentences.append(f"at φ = {phi:.2f}: " + "; ".join(parts))
    if not sentences:
        return None
    return (
        "Sensitivity cases against the main runs of the same seeds (κ differences in standard "
        "errors of a difference of two means, from the main runs' scatter; beyond ± 2 is "
        "more than the realizations' scatter explains), " + "; ".join(sentences) + "."
    )


def _step_cap_effect(sens_rows: list) -> str | None:
    """One sentence on how much doubling the step cap moved κ and the contacts, or None."""
    rows = {r[0]: r for r in sens_rows}
    if "reference" not in rows or "step_cap_x2" not in rows:
        return None
    ref, ext = rows["reference"], rows["step_cap_x2"]
    dk = ext[2] / ref[2] - 1.0
    dc = ext[3] / ref[3] - 1.0
    return (
        f"Doubling the step cap (sensitivity case `step_cap_x2`) changes κ_macro/κ0 by "
        f"{100 * dk:+.1f} % and the number of touching pairs by {100 * dc:+.1f} %: "
        + (
            "the layer is still compacting at the cap, so every number here describes a "
            "transient at a fixed step count, not the paper's steady state."
            if abs(dk) > 0.05 or abs(dc) > 0.05
            else "within 5 %, so the states at the cap are close to steady in these measures."
        )
    )


def _discussion(
    preset, peaks, fit, kstats, sens_by_phi, comparison, sens_steps, fit_bootstrap=None
) -> str:
    sens_rows = sens_by_phi[preset.sensitivity_porosities[0]]
    parts = []
    if preset.grains < 40 or preset.realizations < 5:
        parts.append(
            f"This preset is smaller than the paper's ({preset.grains}×{preset.grains} "
            f"grains, {preset.realizations} realizations instead of 40×40 and 5): the "
            "histograms are noisier and finite-size effects of the inlet and outlet "
            "lines are larger. The paper preset (`make report PRESET=paper`) is the one "
            "to compare."
        )
    not_steady = [p for p, v in kstats.items() if v["steady"] < v["runs"]]
    if not_steady:
        parts.append(
            "Runs that hit the step cap before the steady-state criterion: φ = "
            + _phis(not_steady)
            + "; their statistics describe the state at the cap."
        )
    crowd = {
        p: v
        for p, v in kstats.items()
        if v["near_inlet_fraction"] > 1.5 * v["near_line_fraction_initial"] + 0.02
    }
    if crowd:
        parts.append(
            "Grains pile up against the inlet (upstream) line: the fraction of grains within 2d of it "
            "grows from its initial value to "
            + ", ".join(f"{v['near_inlet_fraction']:.2f} at φ = {p:.2f}" for p, v in crowd.items())
            + ". This follows from the boundary rule we adopted (DESIGN §3.8): the lines travel with "
            "the mean displacement, so grains slower than the average (held by other grains, or "
            "sheltered in dense clusters) fall behind until the inlet line reaches them and pushes "
            "them along; under the stop rule they pile up there in chains, under frictionless "
            "sliding in close-packed patches. Rows resting on a line weigh on the 0° bin. "
            "The paper does not describe its inlet and outlet rows in enough detail to tell whether its "
            "runs had the same pile-up; its Fig. 6 images are not in the source we have."
        )
    rule = _case_row(sens_rows, "contact_rule_slide")
    ref = _case_row(sens_rows, "reference")
    if rule is not None and ref is not None:
        parts.append(
            "Contact rule: the main runs use the paper's rule (a grain stops where it meets "
            "another, DESIGN §3.7). With frictionless sliding instead (`contact_rule_slide`) "
            f"κ/κ0 at φ = {preset.sensitivity_porosities[0]:.2f} is {rule[2]:.3g} against "
            f"{ref[2]:.3g}, with {rule[3]:.0f} touching pairs against {ref[3]:.0f} and histogram "
            f"peaks at {rule[1] or 'none'} against {ref[1] or 'none'}. "
            + _frictionless_study_sentence(project=False)
        )
        phi0 = preset.sensitivity_porosities[0]
        slide_angles = _row_angles(rule)
        if (
            abs(phi0 - 0.71) < 1e-6
            and _peak_agreement(phi0, peaks[phi0]) is False
            and any(abs(a - 60.0) <= 10.0 for a in slide_angles)
        ):
            project = _case_row(sens_rows, "line_push_project")
            project_angles = _row_angles(project) if project else []
            also = (
                " It appears too when only the grains the inlet overtakes slide "
                f"(`line_push_project`, peaks {project[1]}; {_settled(project)}): in the "
                "jammed layers we "
                "examined (docs/dynamics.md §3b) most grains hang in chains from the inlet, "
                "so that can be most of the layer."
                if any(abs(a - 60.0) <= 10.0 for a in project_angles)
                else ""
            )
            parts.append(
                "The paper's 60° at φ = 0.71 appears in these runs under frictionless sliding "
                f"(peaks {rule[1]}; {_settled(rule)}), not under the stop rule (peaks "
                f"{ref[1]}). A plausible mechanism, not shown by these runs: with the stop rule "
                "a grain halts where it meets the grain ahead of it, so contacts form along "
                "the direction of motion and chains line up with the flow (90°), while grains "
                "that slide off each other settle at 60°, the close-packed direction."
                + also
                + _study_comparison(phi0, ref[1])
                + " The paper states the stop rule but not how a contact "
                "that is not head-on resolves; one reading consistent with our data is that "
                "its grains partly slid."
            )
    parts.append(
        "Steady state: the displacement criterion (largest displacement relative to the "
        "centre of mass over the window below the tolerance) ends a run; the column 'κ change "
        "over the last quarter of the steps' shows how far κ_macro still moved before the end: "
        "where it exceeds the ± s.e. for a capped run, the numbers describe a transient."
    )
    effect = _step_cap_effect(sens_rows)
    if effect:
        parts.append(effect)
    parts.append(_fit_discussion(fit, fit_bootstrap, kstats))
    steps = _steps_discussion(kstats, sens_steps)
    if steps:
        parts.append(steps)
    time_step = _time_step_discussion(kstats, sens_by_phi, preset.sensitivity_realizations)
    if time_step:
        parts.append(time_step)
    cases = _sensitivity_discussion(sens_by_phi, kstats, sens_steps)
    if cases:
        parts.append(cases)
    shape = _shape_discussion(comparison)
    if shape:
        parts.append(shape)
    return "\n\n".join(parts)


def _shape_discussion(comparison: list[dict]) -> str | None:
    """The flat range at 0.80 against the same measure at the other porosities, and the
    chevron angle."""
    flat = [
        c
        for c in comparison
        if c["quantity"].startswith("flatness") and "all pairs" in c["quantity"]
    ]
    flat = [c for c in flat if np.isfinite(c.get("p_value", float("nan")))]
    text = []
    if flat:
        text.append(
            f"Shape: over {flat[0]['lo']:.0f}°–{flat[0]['hi']:.0f}° (all pairs) the largest bin "
            "is "
            + ", ".join(
                f"{c['max_over_min']:.2f}× the smallest at φ = {c['porosity']:.2f}" for c in flat
            )
            + "; the bins scatter by "
            + ", ".join(
                f"{100 * c['spread']:.0f} % ({100 * c['noise']:.0f} % from realization scatter)"
                for c in flat
            )
            + " about their mean, and the range holds "
            + ", ".join(f"{100 * c['fraction']:.0f} %" for c in flat)
            + f" of the pairs (uniform α: {100 * flat[0]['uniform_fraction']:.0f} %). The χ² "
            "test weighs each bin by its standard error over the realizations: p ≥ 0.01 means "
            "the bins are as level as that scatter allows one to tell (with a few realizations "
            "those standard errors are themselves uncertain, so p is indicative only)."
        )
    chevron = next((c for c in comparison if c["quantity"].startswith("chevron")), None)
    if chevron is not None:
        text.append(
            (
                f"Our main peak away from the lines at φ = 0.71 is at {chevron['ours']}, along "
                "the flow: one direction, not the pair α, 180° − α of a chevron's arms (the "
                "paper links its chevron to its 60°/120° pair), so the 30°–90° of the "
                "experiments the paper cites has nothing to compare with."
            )
            if chevron["verdict"].startswith("no chevron")
            else (
                f"The chevron angle, our main peak away from the lines at φ = 0.71 (a pair "
                f"α, 180° − α), is {chevron['ours']}: {chevron['verdict']} of 30°–90° found in "
                "the experiments the paper cites."
            )
        )
    return " ".join(text) or None


def _misfit_sentence(fit, kstats: dict | None) -> str:
    """Where the fitted form misses the per-porosity means, in their standard errors ('' when
    it does not, beyond 3 s.e. anywhere, or without the statistics): the largest residuals,
    and the highest porosity, where the form's divergence would show."""
    if kstats is None or fit.absolute_sigma:
        return ""
    phis = sorted(kstats)
    if len(phis) != fit.residuals.size:
        return ""
    se = np.array([kstats[p]["kappa_ratio_se"] for p in phis])
    if not (np.all(np.isfinite(se)) and np.all(se > 0)):
        return ""
    z = fit.residuals / se
    if np.abs(z).max() <= 3.0:
        return ""
    top = phis[-1]
    model = float(fit(top))
    mean = kstats[top]["kappa_ratio_mean"]
    worst = int(np.argmax(np.abs(z)))
    changes = int(np.count_nonzero(np.sign(z[1:]) != np.sign(z[:-1])))
    text = (
        f" The residuals run from {z.min():+.1f} to {z.max():+.1f} s.e. of the means "
        f"({', '.join(f'{v:+.1f}' for v in z)} at φ = {', '.join(f'{p:.2f}' for p in phis)})"
        + (
            f", changing sign {changes} times in {len(phis) - 1} steps: a systematic misfit, "
            "not scatter."
            if len(phis) >= 7 and changes <= (len(phis) - 1) // 2
            else ": beyond the errors."
        )
    )
    if worst == len(phis) - 1 or abs(z[-1]) > 3.0:
        text += (
            f" At φ = {top:.2f} the fit gives {model:.3g} against our {mean:.3g} ± "
            f"{kstats[top]['kappa_ratio_se']:.2g}"
            + (
                "; our κ(φ) grows more slowly there than the form's divergence would have it."
                if model > mean
                else "."
            )
        )
    return text


def kappa_fit(phis: np.ndarray, kmean: np.ndarray, sigma: np.ndarray | None):
    """The weighted fit of κ/κ0 = (a + b ln φ)⁻¹ to the per-porosity means. When the model
    misfits them beyond their standard errors (χ²/dof > 1) the errors of a, b and the
    divergence porosity are scaled by √(χ²/dof): the three sets of paper-preset main runs
    (five realizations each) gave divergence porosities 0.853, 0.856, 0.836 with unscaled
    errors of 0.0012–0.0016 at χ²/dof = 40–91."""
    fit = fit_inverse_log(phis, kmean, sigma=sigma)
    if sigma is not None and fit.chi2_reduced > 1.0:
        fit = fit_inverse_log(phis, kmean, sigma=sigma, absolute_sigma=False)
    return fit


def _fit_discussion(fit, bootstrap=None, kstats: dict | None = None) -> str:
    """a, b and the divergence porosity against the paper's, with what a κ0 factor explains,
    where the form misses our means (``kstats``: the per-porosity statistics, for the
    residuals in standard errors), and (``bootstrap``, an
    :class:`~porenet.analysis.InverseLogBootstrap`) how far the realizations' scatter alone
    moves the fit. The paper gives a and b; its divergence porosity exp(−a/b) is derived from
    them (its text says only "close to φ = 0.8")."""
    ca, cb = PAPER["a"] / fit.a, PAPER["b"] / fit.b
    phi_paper = float(np.exp(-PAPER["a"] / PAPER["b"]))
    text = (
        f"Fit: a = {fit.a:.3g} ± {fit.a_err:.2g} and b = {fit.b:.3g} ± {fit.b_err:.2g} against "
        f"the paper's {PAPER['a']} and {PAPER['b']} (χ²/dof = {fit.chi2_reduced:.3g} of the "
        "weighted fit to the per-porosity means"
        + (
            ": the form (a + b ln φ)⁻¹ misfits our κ(φ) beyond the means' errors, and the errors "
            "given are scaled by √(χ²/dof))."
            if not fit.absolute_sigma
            else ")."
        )
    )
    text += _misfit_sentence(fit, kstats)
    text += (
        " A different normalisation κ0 (the "
        "permeability of the empty cell, which sets every conductance's scale) multiplies a and "
        "b by one common factor and leaves the divergence porosity exp(−a/b) unchanged; the "
        f"paper's a and b are {ca:.2f} and {cb:.2f} times ours. The divergence porosity, free "
        f"of that factor, is {fit.phi_divergence:.3g} ± {fit.phi_divergence_err:.2g} against "
        f"{phi_paper:.3g} from the paper's a and b (its text: 'close to φ = 0.8')"
    )
    # the two factors are equal exactly when the divergence porosities are: one test, not two
    z = abs(fit.phi_divergence - phi_paper) / fit.phi_divergence_err
    text += (
        ", within 2 s.e.: up to the normalisation the fitted form has the paper's shape"
        if z <= 2
        else f", {z:.0f} s.e. apart: the fitted form differs from the paper's beyond a "
        "normalisation"
    ) + (
        ", but where the form misses our data (above) an extrapolated divergence porosity "
        "says little."
        if not fit.absolute_sigma
        else "."
    )
    if bootstrap is not None:
        lo, hi = bootstrap.phi_divergence_interval
        text += (
            f" A bootstrap over realizations ({bootstrap.replicates} replicates: at each "
            "porosity the realizations drawn again with replacement, the weights kept) moves "
            f"the divergence porosity by ± {bootstrap.phi_divergence_std:.2g} (68 %: "
            f"{lo:.3g}–{hi:.3g}), a by ± {bootstrap.a_std:.2g} and b by ± {bootstrap.b_std:.2g}"
        )
        spread = bootstrap.phi_divergence_std
        ratio = fit.phi_divergence_err / spread if spread > 0 else np.inf
        if not fit.absolute_sigma and ratio > 1.5:
            text += (
                f": the realizations' scatter alone gives an error {ratio:.1f}× smaller than "
                "the one stated; the rest is the form's misfit, which the scaling by "
                "√(χ²/dof) counts as noise (the conservative reading)."
            )
        else:
            text += "."
    return text


def _time_step_discussion(kstats: dict, sens_by_phi: dict, n_case: int) -> str | None:
    """The paper's claim that the pattern is invariant to a smaller Δt, against our
    ``dt_halved`` case (``n_case`` realizations): its κ against the main runs' mean, in
    standard errors of the difference σ·√(1/n_case + 1/N) (σ the main runs' standard
    deviation); its peaks and touching pairs beside the reference rows (same seeds)."""
    cases = {}
    for phi, rows in sens_by_phi.items():
        ref = _case_row(rows, "reference")
        half = _case_row(rows, "dt_halved")
        k = kstats.get(phi)
        if ref is None or half is None or not k or k["runs"] < 2 or not k["kappa_ratio_se"] > 0:
            continue
        sigma = k["kappa_ratio_se"] * np.sqrt(k["runs"])
        z = (half[2] - k["kappa_ratio_mean"]) / (sigma * np.sqrt(1 / n_case + 1 / k["runs"]))
        cases[phi] = {
            "kappa": half[2],
            "kappa_ref": ref[2],
            "capped": _row_capped(half) or _row_capped(ref),
            "kappa_main": k["kappa_ratio_mean"],
            "runs": k["runs"],
            "z": z,
            "peaks_ref": ref[1],
            "peaks": half[1],
            "pairs_ref": ref[3],
            "pairs": half[3],
        }
    if not cases:
        return None
    phis = list(cases)
    beyond = [p for p in phis if abs(cases[p]["z"]) >= 2.0]
    moved = [p for p in phis if _main_peak_moved(cases[p]["peaks_ref"], cases[p]["peaks"])]
    capped = [p for p in phis if cases[p]["capped"]]
    if capped:
        verdict = (
            f"runs capped at φ = {_phis(capped)}: transients, so no verdict on the paper's "
            "invariance"
        )
    elif not beyond:
        verdict = "κ within two standard errors everywhere"
        verdict += (
            f", but the main peak moves by more than {ANGLE_AGREEMENT:g}° at φ = {_phis(moved)}: "
            "the pattern is not shown invariant there"
            if moved
            else ", and the main peaks stay within "
            f"{ANGLE_AGREEMENT:g}°: consistent with the paper's invariance"
        )
    else:
        verdict = f"κ beyond two standard errors at φ = {_phis(beyond)}"
        signs = {np.sign(cases[p]["z"]) for p in beyond}
        if len(signs) > 1:
            verdict += (
                ", in opposite directions, which points to scatter (each standard deviation "
                "rests on a few runs) more than to a systematic effect of Δt; more "
                "realizations would decide"
            )
        else:
            verdict += ": Δt may matter there; more realizations would decide"
        if moved:
            verdict += (
                f"; the main peak moves by more than {ANGLE_AGREEMENT:g}° at φ = {_phis(moved)}"
            )
    return (
        "Time step (the paper: the pattern is invariant to a smaller Δt). With the step bound "
        f"halved (`dt_halved`, {n_case} realizations) "
        + "; ".join(
            f"at φ = {p:.2f} κ_macro/κ0 is {c['kappa']:.3g} against {c['kappa_main']:.3g} for "
            f"the {c['runs']} main runs ({100 * (c['kappa'] / c['kappa_main'] - 1):+.1f} %, "
            f"{c['z']:+.1f} standard errors of the difference) and {c['kappa_ref']:.3g} for the "
            f"main runs of the same seeds ({100 * (c['kappa'] / c['kappa_ref'] - 1):+.1f} %), "
            f"the folded peaks {c['peaks'] or 'none'} against {c['peaks_ref'] or 'none'} and the "
            f"touching pairs {c['pairs']:.0f} against {c['pairs_ref']:.0f} for the same seeds"
            for p, c in cases.items()
        )
        + f": {verdict}."
    )


def _main_peak_moved(ref_peaks: str, peaks: str) -> bool:
    """Whether the highest folded peak of a case lies more than :data:`ANGLE_AGREEMENT` from
    that of its reference rows (peak lists as the sensitivity rows show them)."""
    a = _peak_angles(ref_peaks)
    b = _peak_angles(peaks)
    if not a or not b:
        return bool(a) != bool(b)
    return abs(a[0] - b[0]) > ANGLE_AGREEMENT


def _row_capped(row: list) -> bool:
    """Whether any run of a sensitivity row stopped short of its steady state ("k/n (steps …)":
    k < n)."""
    steady, runs = _row_runs(row)
    return steady < runs


def _row_runs(row: list) -> tuple[int, int]:
    """(steady runs, runs) of a sensitivity row, from its "k/n (steps …)" column."""
    m = re.match(r"\s*(\d+)/(\d+)", str(row[4]))
    return (int(m.group(1)), int(m.group(2))) if m else (0, 0)


def _settled(row: list) -> str:
    """Whether a sensitivity row's runs became steady, in words."""
    steady, runs = _row_runs(row)
    if runs and steady == runs:
        return "every run steady" if runs > 2 else ("both runs steady" if runs == 2 else "steady")
    if steady == 0:
        return "capped, still moving"
    return f"{steady} of {runs} runs steady, the rest capped"


def _place_in_range(value: float, lo: float, hi: float) -> str:
    """'above', 'below' or 'within': where ``value`` lies against [lo, hi]."""
    return "above" if value > hi else ("below" if value < lo else "within")


def _range_sentence(kstats: dict, porosities) -> str:
    """Where the paper's step counts lie against the range of our realizations."""
    where: dict[str, list[str]] = {"above": [], "below": [], "within": []}
    for p in porosities:
        lo, hi = kstats[p]["steady_steps_range"]
        n = PAPER["steps"][p]
        where[_place_in_range(n, lo, hi)].append(f"{p:.2f} ({lo}–{hi} against {n})")
    parts = [
        f"{'within the range' if key == 'within' else key + ' every one'} of our "
        f"realizations at φ = {', '.join(items)}"
        for key, items in where.items()
        if items
    ]
    return ("; the paper's count lies " + "; ".join(parts)) if parts else ""


def _outside_range(value: float, lo: float, hi: float) -> str:
    """'' when ``value`` lies in [lo, hi]; else where it lies against every realization."""
    place = _place_in_range(value, lo, hi)
    return "" if place == "within" else f"; the paper's count lies {place} every realization"


def _steps_discussion(kstats: dict, sens_steps: dict) -> str | None:
    """Steps to steady against the paper's, and how step counts scale with Δt."""
    ratios = {
        p: kstats[p]["steady_steps_mean"] / n
        for p, n in PAPER["steps"].items()
        if p in kstats and kstats[p]["steady"]
    }
    if not ratios:
        return None
    text = (
        "Steps to the steady state: ours are "
        + ", ".join(f"{r:.2f}× the paper's at φ = {p:.2f}" for p, r in ratios.items())
        + _range_sentence(kstats, ratios)
        + ". A step count is not a property of the model alone: it scales with the time step "
        "and with the steady-state tolerance, and the paper gives neither (its Δt is "
        "'sufficiently small' for the pattern to be invariant, and a run stops 'when the "
        "geometry of the aggregate remains unchanged')."
    )
    dt = {
        p: v["dt_halved"] / v["reference"]
        for p, v in sens_steps.items()
        if v.get("reference") and v.get("dt_halved")
    }
    if dt:
        text += (
            " Halving our step bound multiplies the steps to steady by "
            + ", ".join(f"{r:.2f} at φ = {p:.2f}" for p, r in dt.items())
            + "."
        )
    lo, hi = min(ratios), max(ratios)
    if lo != hi:
        ours = kstats[hi]["steady_steps_mean"] / kstats[lo]["steady_steps_mean"]
        paper = PAPER["steps"][hi] / PAPER["steps"][lo]
        text += (
            f" The trend is the comparable part: from φ = {lo:.2f} to {hi:.2f} our step "
            f"count grows {ours:.1f}-fold, the paper's {paper:.1f}-fold."
        )
    return text
