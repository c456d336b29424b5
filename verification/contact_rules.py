"""The contact-rule study (docs/contact_rules.md): both rules and both push-backs, from stored runs.

    .venv/bin/python -m verification contact-rules [--jobs 2] [--max-steps 20000]

20×20 grains, φ = 0.57, 0.71, 0.80, seeds 1 and 2, each case run to its steady state or the
step cap: ``stop`` + ``along_flow`` (the defaults), ``stop`` + ``project`` and ``slide``. The
runs go to ``out/contact_rules/<case>/`` (finished runs are reused, so a rerun only redoes the
analysis); the document, its figures and ``numbers.json`` go to ``docs/contact_rules*``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from porenet.analysis import (
    DEFAULT_DELTA,
    histogram_peaks,
    mean_histogram,
    pair_angles,
    touching_pairs,
)
from porenet.io import provenance, read_npz, write_json_atomic, write_text_atomic
from porenet.params import SimulationConfig
from porenet.sweep import run_folder, run_sweep, tasks_for

ROOT = Path(__file__).resolve().parents[1]
POROSITIES = (0.57, 0.71, 0.80)
SEEDS = (1, 2)
GRAINS = 20
#: label → (contact_rule, line_push, description)
CASES = {
    "stop": ("stop", "along_flow", "stop rule, lines push along the flow (defaults)"),
    "stop_project": ("stop", "project", "stop rule, lines push by frictionless projection"),
    "slide": ("slide", "project", "frictionless sliding (projection), the former rule"),
}


def case_config(label: str, max_steps: int) -> SimulationConfig:
    rule, push, _ = CASES[label]
    return SimulationConfig().with_overrides(
        {
            "network.nx": GRAINS,
            "network.ny": GRAINS,
            "dynamics.contact_rule": rule,
            "dynamics.line_push": push,
            "run.max_steps": max_steps,
        }
    )


def _angles(folder: Path, d: float, lx: float, ly: float, interior: bool) -> np.ndarray:
    pos = read_npz(folder / "state_final.npz")["positions"]
    pairs = touching_pairs(pos, d, lx, DEFAULT_DELTA)
    if interior and len(pairs):
        y = pos[:, 1]
        inside = (y > 2 * d) & (y < ly - 2 * d)
        pairs = pairs[inside[pairs[:, 0]] & inside[pairs[:, 1]]]
    return pair_angles(pos, pairs, lx)


def _peaks_text(stats) -> str:
    pk = histogram_peaks(stats, fold=True)
    angles = [round(float(a)) for a in np.atleast_1d(pk.angles)]  # highest first
    return ", ".join(f"{a}°" for a in angles) if angles else "none"


def build(jobs: int = 2, max_steps: int = 20000, log=print) -> Path:
    """Run (or reuse) every case and write docs/contact_rules.md with its figures."""
    from porenet.network import render_run
    from porenet.plotting import plot_histograms

    t0 = time.perf_counter()
    runs = ROOT / "out" / "contact_rules"
    docs = ROOT / "docs"
    fig_dir = docs / "figures" / "contact_rules"
    fig_dir.mkdir(parents=True, exist_ok=True)
    rows, numbers = [], {}
    for label in CASES:
        cfg = case_config(label, max_steps)
        log(f"contact-rules: case {label} → {runs / label}")
        run_sweep(cfg, tasks_for(runs / label, list(POROSITIES), len(SEEDS)), jobs=jobs)
        d = cfg.grains.diameter
        hist_all, hist_in = {}, {}
        for phi in POROSITIES:
            c = cfg.with_overrides({"network.porosity": phi})
            lx, ly = c.box
            folders = [run_folder(runs / label, phi, s) for s in SEEDS]
            sums = [json.loads((f / "summary.json").read_text()) for f in folders]
            hist_all[phi] = mean_histogram([_angles(f, d, lx, ly, False) for f in folders], 36)
            hist_in[phi] = mean_histogram([_angles(f, d, lx, ly, True) for f in folders], 36)
            steady = [s for s in sums if s["status"] == "steady"]
            entry = {
                "statuses": [s["status"] for s in sums],
                "steps": [s["steps"] for s in sums],
                "steady_steps": [s.get("steady_step") for s in sums],
                "kappa_over_kappa0": [s["kappa_over_kappa0"] for s in sums],
                "touching_pairs": [s["touching_pairs"] for s in sums],
                "kappa_drift_last_10pct": [s.get("kappa_drift_last_10pct") for s in sums],
                "wall_time_s": [s["wall_time_s"] for s in sums],
                "peaks_all": _peaks_text(hist_all[phi]),
                "peaks_interior": _peaks_text(hist_in[phi]),
            }
            numbers[f"{label}/{phi:.2f}"] = entry
            steps = " / ".join(str(s["steady_step"]) for s in steady) if steady else "–"
            rows.append(
                [
                    label,
                    f"{phi:.2f}",
                    f"{len(steady)}/{len(sums)}",
                    steps,
                    f"{np.mean(entry['kappa_over_kappa0']):.2f}",
                    f"{np.mean(entry['touching_pairs']):.0f}",
                    entry["peaks_all"],
                    entry["peaks_interior"],
                ]
            )
            png = render_run(folders[0])
            (fig_dir / f"{label}_{phi:.2f}.png").write_bytes(png.read_bytes())
        plot_histograms(fig_dir / f"{label}_hist_all.png", hist_all)
        plot_histograms(fig_dir / f"{label}_hist_interior.png", hist_in)
    wall = time.perf_counter() - t0
    numbers["_provenance"] = provenance({"max_steps": max_steps, "analysis_wall_s": wall})
    write_json_atomic(fig_dir / "numbers.json", numbers)
    text = _markdown(rows, max_steps, _summary(numbers))
    path = docs / "contact_rules.md"
    write_text_atomic(path, text)
    log(f"contact-rules: wrote {path} ({wall:.0f} s)")
    return path


#: the paper's description of its histograms (Section III), for the summary
PAPER_PEAKS = {0.57: "≈ 90° (and 25°/155°)", 0.71: "≈ 60°/120°", 0.80: "flat between 50° and 130°"}


def _summary(numbers: dict) -> str:
    """What the table shows, in sentences built from the numbers."""
    parts = []
    for label in CASES:
        steady = sum(
            st == "steady" for phi in POROSITIES for st in numbers[f"{label}/{phi:.2f}"]["statuses"]
        )
        torn = sum(
            st == "layer torn"
            for phi in POROSITIES
            for st in numbers[f"{label}/{phi:.2f}"]["statuses"]
        )
        peaks = "; ".join(
            f"φ = {phi:.2f}: {numbers[f'{label}/{phi:.2f}']['peaks_interior']}"
            for phi in POROSITIES
        )
        parts.append(
            f"`{label}`: {steady} of {len(POROSITIES) * len(SEEDS)} runs steady, {torn} torn; "
            f"main peaks away from the lines {peaks}."
        )
    paper = "; ".join(f"φ = {p:.2f}: {t}" for p, t in PAPER_PEAKS.items())
    return (
        "\n".join(f"- {p}" for p in parts)
        + f"\n\nThe paper (40×40, five realizations, at its steady state): {paper}. A 0° peak "
        "is the signature of grains side by side in rows (hexagonal patches have 0° and 60°); "
        "capped runs describe the state at the cap, not a steady state."
    )


def _markdown(rows: list[list[str]], max_steps: int, summary: str) -> str:
    head = [
        "case",
        "φ",
        "steady",
        "steps to steady",
        "κ/κ0",
        "touching pairs",
        "peaks (all pairs)",
        "peaks (away from lines)",
    ]
    table = "| " + " | ".join(head) + " |\n|" + "---|" * len(head) + "\n"
    table += "".join("| " + " | ".join(r) + " |\n" for r in rows)
    cases = "\n".join(f"- `{k}`: {v[2]}." for k, v in CASES.items())
    pics = "\n".join(
        f"| `{k}` | "
        + " | ".join(f"![](figures/contact_rules/{k}_{p:.2f}.png)" for p in POROSITIES)
        + " |"
        for k in CASES
    )
    hists = "\n".join(
        f"- `{k}`: [all pairs](figures/contact_rules/{k}_hist_all.png), "
        f"[away from the lines](figures/contact_rules/{k}_hist_interior.png)"
        for k in CASES
    )
    return f"""# Contact rules: stop (the paper's) against slide

Generated by `python -m verification contact-rules` from the runs in `out/contact_rules/`
(numbers in [`figures/contact_rules/numbers.json`](figures/contact_rules/numbers.json), with
provenance). {GRAINS}×{GRAINS} grains, the paper's physical parameters, seeds {", ".join(map(str, SEEDS))}; each run goes
to its steady state (largest displacement relative to the centre of mass over 200 steps below
10⁻³ d) or the cap of {max_steps} steps. The rules are described in
[dynamics.md](dynamics.md#3-contact-rules) and DESIGN §3.7–3.8.

{cases}

{table}
{summary}

Touching pairs: centre distance ≤ d(1 + δ) with δ = {DEFAULT_DELTA}. Peaks: maxima of the angle
histogram folded onto [0°, 90°] (α and 180° − α together), averaged over the seeds; "away
from the lines" keeps the pairs whose two centres lie more than 2d from both lines.

## Final configurations (seed 1)

| case | φ = 0.57 | φ = 0.71 | φ = 0.80 |
|---|---|---|---|
{pics}

## Angle histograms

{hists}
"""


__all__ = ["CASES", "build", "case_config"]
