"""The reproducibility report and the porosity sweep, end to end on a tiny grid."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from porenet.cli import main as porenet_main
from porenet.errors import InputError
from porenet.sweep import parse_porosities, run_folder
from verification.report import build_report

#: a sweep small enough for the test suite (two porosities × two seeds, 6×6 grains, 5 steps)
TINY_SWEEP = [
    "sweep",
    "--porosity",
    "0.6,0.75",
    "--realizations",
    "2",
    "--grains",
    "6",
    "--max-steps",
    "5",
]


def test_parse_porosities():
    assert parse_porosities("0.57,0.71") == [0.57, 0.71]
    assert parse_porosities("0.57:0.63:0.03") == [0.57, 0.6, 0.63]
    for bad in ("", "a,b", "0.5:0.6:0"):
        with pytest.raises(InputError):
            parse_porosities(bad)


def test_sweep_skips_finished_runs(tmp_path, capsys):
    argv = [*TINY_SWEEP, "--out", str(tmp_path), "--json"]
    assert porenet_main(argv) == 0
    first = json.loads(capsys.readouterr().out)
    assert first == {"runs": 4, "out": str(tmp_path), "finished": 4}
    stamp = (run_folder(tmp_path, 0.6, 1) / "summary.json").stat().st_mtime_ns
    assert porenet_main(argv) == 0
    capsys.readouterr()
    assert (run_folder(tmp_path, 0.6, 1) / "summary.json").stat().st_mtime_ns == stamp


def test_sweep_bad_input(tmp_path, capsys):
    argv = ["sweep", "--porosity", "0.3", "--realizations", "1", "--out", str(tmp_path)]
    assert porenet_main(argv) == 2
    assert "network.porosity = 0.3" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_tiny_report_end_to_end(tmp_path):
    index = build_report(
        "tiny", jobs=1, runs_dir=tmp_path / "runs", docs_dir=tmp_path / "docs", log=lambda *a: None
    )
    text = index.read_text()
    # the project push-back runs to the main cap, and the page says how many settled
    assert re.search(r"to its steady state or the cap of 30 steps \([01] of 1 at φ = 0\.71 ", text)
    for fig in (
        "conf_0.57.png",
        "conf_0.71.png",
        "conf_0.80.png",
        "grud.png",
        "kappa_p.png",
        "k2.png",
    ):
        assert (tmp_path / "docs" / fig).stat().st_size > 1000, fig
        assert fig in text
    numbers = json.loads((tmp_path / "docs" / "numbers.json").read_text())
    assert set(numbers["peaks"]) == {"0.57", "0.71", "0.8"}
    assert {"a", "b", "a_err", "b_err", "phi_divergence"} <= set(numbers["fit"])
    boot = numbers["fit"]["bootstrap"]  # over the realizations (two per porosity here)
    assert boot["replicates"] == 2000 and boot["phi_divergence_std"] >= 0.0
    lo, hi = boot["phi_divergence_interval"]
    assert lo <= hi and "A bootstrap over realizations" in text
    assert all(len(v["kappa_ratios"]) == v["runs"] for v in numbers["kappa"].values())
    assert "## Comparison with the paper" in text and "## Provenance" in text
    # an animation per figure porosity, linked from the report, and the steady-state table
    from PIL import Image

    for phi in (0.57, 0.71, 0.80):
        gif = tmp_path / "docs" / f"anim_{phi:.2f}.gif"
        assert f"]({gif.name})" in text
        with Image.open(gif) as im:
            assert im.n_frames >= 3
    assert "## Steps to the steady state" in text
    # the wall time of computing the runs: main (3 porosities × 2) and 8 sensitivity cases × 1
    # (Δt, Δp ×2, reservoirs, step cap, l = 2w, slide, project)
    span = numbers["run_makespan"]
    assert span["runs"] == 3 * 2 + 8 and 0.0 < span["makespan_s"] < 600.0
    # (busy ≤ run time up to the rounding of file times: equal when no two runs overlap)
    slack = 1e-6 * span["runs"]
    assert 0.0 < span["busy_s"] <= span["makespan_s"] + 1.0
    assert span["busy_s"] <= span["run_s"] + slack
    assert span["main"]["runs"] == 3 * 2 and 0.0 < span["main"]["busy_s"] <= span["busy_s"]
    assert f"Computing its {span['runs']} runs" in text and "min wall time" in text
    # this invocation computed every run (the folders were empty)
    assert span["computed"] == span["runs"] and f"computed all {span['runs']} runs" in text
    parts = numbers["run_time_by_part"]  # main and the eight sensitivity cases
    assert len(parts) == 9 and sum(r["runs"] for r in parts) == span["runs"]
    assert abs(sum(r["run_s"] for r in parts) - span["run_s"]) <= slack
    assert abs(sum(r["share"] for r in parts) - 1.0) < 1e-9 and "## Computing time" in text
    # the comparison table: one row per statement of the paper, every row with a verdict
    quantities = [c["quantity"] for c in numbers["comparison"]]
    for q in ("most frequent angle, φ = 0.57", "preferred angle, φ = 0.71", "fit a", "fit b"):
        assert q in quantities
    assert sum(q.startswith("steps to the steady state") for q in quantities) == 3
    assert all(  # (this tiny preset's runs are capped: "no run steady")
        "range" in c["ours"] or "no run steady" in c["ours"]
        for c in numbers["comparison"]
        if "steps to the steady" in c["quantity"]
    )
    assert "| φ | runs steady | steps to steady (mean ± s.e.) | range |" in text
    # at 0.80 (the paper's statement) for all pairs and away from the lines; at 0.57 and 0.71
    # for comparison
    assert sum(q.startswith("flatness of N(α) over 50°–130°") for q in quantities) == 4
    assert all(c["verdict"] for c in numbers["comparison"])
    assert "| quantity | ours | paper | verdict |" in text
    assert set(numbers["flatness"]) == {"0.57", "0.71", "0.8"}
    # the touching-tolerance table at every sensitivity porosity, each δ of the preset
    deltas = numbers["delta_sensitivity"]
    assert set(deltas) == {"0.71"}
    assert [r["delta"] for r in deltas["0.71"]] == [0.01, 0.1]
    assert deltas["0.71"][0]["pairs_mean"] <= deltas["0.71"][1]["pairs_mean"]
    assert "Touching tolerance δ at φ = 0.71" in text
    assert "Time step (the paper: the pattern is invariant to a smaller Δt)" in text
    # every run folder's commit is listed (the runs may predate the page's commit)
    assert sum(numbers["run_commits"].values()) == span["runs"]
    assert "commits of the runs" in text
    assert numbers["sensitivity_not_run"] == []
    # how the histograms form, from the snapshots (tiny preset: every 10 steps)
    assert set(numbers["histogram_history"]) == {"0.57", "0.71", "0.8"}
    stages = numbers["histogram_history"]["0.57"]
    assert [r["fraction"] for r in stages] == [0.1, 0.25, 0.5, 1.0]
    assert stages[0]["mean_step"] < stages[-1]["mean_step"]
    assert "How the histograms form" in text
    # the page again from the finished runs alone: a missing sensitivity case is listed as
    # not computed and not rerun; a missing main run is an error naming it
    import shutil

    def from_existing_runs():
        return build_report(
            "tiny",
            jobs=1,
            runs_dir=tmp_path / "runs",
            docs_dir=tmp_path / "docs",
            log=lambda *a: None,
            existing_runs_only=True,
        )

    shutil.rmtree(tmp_path / "runs" / "sensitivity" / "pressure_x10")
    index = from_existing_runs()
    assert not (tmp_path / "runs" / "sensitivity" / "pressure_x10").exists()
    again = json.loads((tmp_path / "docs" / "numbers.json").read_text())
    assert again["sensitivity_not_run"] == ["`pressure_x10` at φ = 0.71"]
    assert "`pressure_x10` at φ = 0.71" in index.read_text()
    # and it computed none of them: the page says it reused them all
    assert again["run_makespan"]["computed"] == 0
    assert f"reusing all {again['run_makespan']['runs']} finished runs" in index.read_text()
    # from the folder it was given (not the default out/report/<preset>/)
    assert f"finished runs from `{tmp_path / 'runs'}/`" in index.read_text()
    assert again["fit"] == numbers["fit"] and again["kappa"] == numbers["kappa"]
    shutil.rmtree(tmp_path / "runs" / "main" / "phi_0.570" / "seed_0002")
    with pytest.raises(InputError, match="main runs are not finished"):
        from_existing_runs()


@pytest.mark.mpi
def test_sweep_under_mpirun_spreads_runs_over_ranks(tmp_path):
    import os
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    launcher = Path(sys.executable).with_name("mpiexec")
    launcher = str(launcher) if launcher.exists() else shutil.which("mpirun")
    if launcher is None:
        pytest.skip("no MPI launcher on this machine")
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
    cmd = [
        launcher,
        "-n",
        "2",
        sys.executable,
        "-m",
        "porenet.cli",
        *TINY_SWEEP,
        "--out",
        str(tmp_path),
        "--json",
    ]
    out = subprocess.run(
        cmd, capture_output=True, text=True, timeout=300, env=env, check=True
    ).stdout
    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
    assert len(lines) == 1  # rank 0 only
    assert json.loads(lines[0])["finished"] == 4
    provs = [
        json.loads((run_folder(tmp_path, p, s) / "provenance.json").read_text())
        for p in (0.6, 0.75)
        for s in (1, 2)
    ]
    assert len(provs) == 4


def test_extended_runs_equal_runs_started_with_the_longer_cap(tmp_path):
    from porenet.io import read_npz
    from porenet.params import SimulationConfig
    from porenet.runner import start_run
    from verification.report import extend_runs

    base = {"network.nx": 6, "network.ny": 6, "run.checkpoint_every": 4}
    short = SimulationConfig().with_overrides({**base, "run.max_steps": 8})
    long = SimulationConfig().with_overrides({**base, "run.max_steps": 14})
    start_run(short, tmp_path / "short")
    start_run(long, tmp_path / "long")
    before = (tmp_path / "short" / "summary.json").read_text()
    extend_runs([tmp_path / "short"], [tmp_path / "ext"], 14, jobs=1)
    assert (tmp_path / "short" / "summary.json").read_text() == before  # source untouched
    a = read_npz(tmp_path / "ext" / "state_final.npz")["positions"]
    b = read_npz(tmp_path / "long" / "state_final.npz")["positions"]
    assert np.array_equal(a, b)
    extended = json.loads((tmp_path / "ext" / "summary.json").read_text())
    assert extended["steps"] == 14 and not list(tmp_path.glob("*.partial"))
    # its run time is the extension's, from the copied checkpoint (step 8): the source's
    # steps were timed for the source
    assert extended["run_time_from_step"] == 8
    assert extended["run_time_s"] == extended["wall_time_s"] and extended["sittings"] == 1
    # the copy's config.toml keeps the source's start time (the report's run times read it)
    start = (tmp_path / "short" / "config.toml").stat().st_mtime_ns
    assert (tmp_path / "ext" / "config.toml").stat().st_mtime_ns == start
    # an extension stopped after a checkpoint is resumed from it, not copied again
    for name in ("summary.json", "state_final.npz"):
        (tmp_path / "ext" / name).unlink()
    assert int(read_npz(tmp_path / "ext" / "checkpoint.npz")["step"]) == 12
    (tmp_path / "ext" / "marker").write_text("")
    extend_runs([tmp_path / "short"], [tmp_path / "ext"], 14, jobs=1)
    assert (tmp_path / "ext" / "marker").exists()
    assert np.array_equal(read_npz(tmp_path / "ext" / "state_final.npz")["positions"], b)
    # an extension to another cap is refused, naming the key, and left as it is
    with pytest.raises(InputError, match="run.max_steps = 14 vs 16"):
        extend_runs([tmp_path / "short"], [tmp_path / "ext"], 16, jobs=1)
    assert json.loads((tmp_path / "ext" / "summary.json").read_text())["steps"] == 14
    # a half-written copy left by a killed invocation is made again, as is a target that is
    # no run folder (a copy an older invocation left half-made)
    for leftover in ("ext2.partial", "ext3"):
        (tmp_path / leftover).mkdir()
        (tmp_path / leftover / "junk").write_text("")
    targets = [tmp_path / "ext", tmp_path / "ext2", tmp_path / "ext3"]
    extend_runs([tmp_path / "short"] * 3, targets, 14, jobs=2)
    for target in targets[1:]:
        assert np.array_equal(read_npz(target / "state_final.npz")["positions"], b)
        assert not (target / "junk").exists()
    assert not list(tmp_path.glob("*.partial"))


def test_a_case_whose_cap_was_raised_resumes_its_capped_runs(tmp_path):
    from porenet.io import read_npz
    from porenet.params import SimulationConfig
    from porenet.runner import start_run
    from porenet.sweep import run_sweep, tasks_for
    from verification.report import is_current, raise_step_caps

    base = {"network.nx": 6, "network.ny": 6, "run.checkpoint_every": 4}
    short = SimulationConfig().with_overrides({**base, "run.max_steps": 8})
    long = SimulationConfig().with_overrides({**base, "run.max_steps": 14})
    (task,) = tasks_for(tmp_path / "case", [0.6], 1, config=short)
    run_sweep(short, [task])
    start_run(long.with_overrides({"network.porosity": 0.6, "network.seed": 1}), tmp_path / "l")
    (raised,) = tasks_for(tmp_path / "case", [0.6], 1, config=long)
    assert not is_current(long, raised) and is_current(short, task)  # a page would say so
    stamp = (task.folder / "config.toml").stat().st_mtime_ns
    raise_step_caps(long, [raised])
    assert (task.folder / "config.toml").stat().st_mtime_ns == stamp  # still the start time
    run_sweep(long, [raised])
    a = read_npz(task.folder / "state_final.npz")["positions"]
    assert np.array_equal(a, read_npz(tmp_path / "l" / "state_final.npz")["positions"])
    assert is_current(long, raised)
    # another difference is not a raised cap: left for the sweep to refuse
    other = long.with_overrides({"run.max_steps": 20, "flow.pressure_drop": 2.0})
    (refused,) = tasks_for(tmp_path / "case", [0.6], 1, config=other)
    raise_step_caps(other, [refused])
    assert "max_steps = 14" in (task.folder / "config.toml").read_text()


def test_the_paper_preset_is_the_papers_set_up_run_to_steady_state():
    from verification.report import PRESETS

    p = PRESETS["paper"]
    cfg = p.config()
    assert (p.grains, p.realizations) == (40, 5)
    assert p.porosities == (0.57, 0.60, 0.63, 0.66, 0.69, 0.71, 0.74, 0.77, 0.80)
    assert set(p.figure_porosities) <= set(p.porosities)
    assert cfg.dynamics.contact_rule == "stop" and cfg.dynamics.line_push == "along_flow"
    assert cfg.run.max_steps >= 140000  # the paper's longest run
    assert p.sensitivity_porosities == (0.71, 0.80) and p.sensitivity_realizations == 2
    assert (cfg.grains.diameter, cfg.grains.density, cfg.fluid.viscosity) == (30e-6, 2750.0, 1e-3)


def test_the_page_says_how_many_runs_the_invocation_computed_and_reused():
    from verification.report import ROOT, _invocation_sentence, _shown_folder

    assert _shown_folder(ROOT / "out" / "report" / "paper") == "out/report/paper/"
    assert _shown_folder(Path("/elsewhere/runs/")) == "/elsewhere/runs/"

    assert _invocation_sentence(5440.4, 73, 73, "out/") == (
        "this invocation took 5440 s wall time and computed all 73 runs"
    )
    assert _invocation_sentence(24.2, 0, 73, "out/") == (
        "this invocation took 24 s wall time, reusing all 73 finished runs from `out/`"
    )
    assert "computed 8 of the runs and reused the other 65 finished ones from `out/`" in (
        _invocation_sentence(600.0, 8, 73, "out/")
    )


def test_union_length_counts_overlaps_once():
    from verification.report import union_length

    assert union_length([]) == 0.0
    assert union_length([(0.0, 2.0), (1.0, 3.0), (5.0, 6.0), (5.5, 5.7)]) == 4.0
    assert union_length([(4.0, 5.0), (0.0, 10.0)]) == 10.0


def test_kappa_fit_scales_its_errors_when_the_model_misfits_the_means():
    """χ²/dof > 1: the errors of a, b and the divergence porosity grow by √(χ²/dof); data the
    model fits within their errors keep the errors of the weighted fit."""
    import numpy as np

    from porenet.analysis import fit_inverse_log, inverse_log_model
    from verification.report import kappa_fit

    phi = np.linspace(0.57, 0.80, 9)
    exact = inverse_log_model(phi, -0.1, -0.6)
    sigma = 0.01 * exact
    kick = np.where(np.arange(9) % 2, 1.0, -1.0) * 0.05 * exact  # 5× the errors
    raw = fit_inverse_log(phi, exact + kick, sigma=sigma)
    scaled = kappa_fit(phi, exact + kick, sigma)
    assert raw.chi2_reduced > 1.0 and not scaled.absolute_sigma
    ratio = np.sqrt(raw.chi2_reduced)
    assert scaled.a_err == pytest.approx(raw.a_err * ratio)
    assert scaled.phi_divergence_err == pytest.approx(raw.phi_divergence_err * ratio)
    good = kappa_fit(phi, exact + 0.1 * kick, sigma)
    assert good.absolute_sigma and good.chi2_reduced <= 1.0


def test_fit_discussion_compares_the_bootstrap_with_the_scaled_errors():
    """With χ²-scaled errors much larger than the bootstrap's spread, the page says that the
    rest of the error is the form's misfit; without a bootstrap it says nothing about it."""
    import numpy as np

    from porenet.analysis import bootstrap_inverse_log, inverse_log_model
    from verification.report import _fit_discussion, kappa_fit

    phi = np.linspace(0.57, 0.80, 9)
    exact = inverse_log_model(phi, -0.1, -0.6)
    rng = np.random.default_rng(2)
    kick = np.where(np.arange(9) % 2, 1.0, -1.0) * 0.05 * exact  # misfit: 5× the errors
    samples = [
        (e + k) * (1.0 + 0.02 * rng.standard_normal(5)) for e, k in zip(exact, kick, strict=True)
    ]
    means = np.array([x.mean() for x in samples])
    se = np.array([x.std(ddof=1) / np.sqrt(5) for x in samples])
    fit = kappa_fit(phi, means, se)
    boot = bootstrap_inverse_log(phi, samples, se, replicates=200)
    assert not fit.absolute_sigma and fit.phi_divergence_err > 1.5 * boot.phi_divergence_std
    text = _fit_discussion(fit, boot)
    assert "A bootstrap over realizations (200 replicates" in text
    assert "the rest is the form's misfit" in text
    assert "bootstrap" not in _fit_discussion(fit)


def test_fit_discussion_with_a_bootstrap_of_no_spread():
    """A bootstrap whose replicates all agree (zero spread, e.g. identical realizations whose
    means are exact): the page reports it instead of dividing by the zero spread."""
    import numpy as np

    from porenet.analysis import InverseLogBootstrap, inverse_log_model
    from verification.report import _fit_discussion, kappa_fit

    phi = np.linspace(0.57, 0.80, 9)
    exact = inverse_log_model(phi, -0.1, -0.6)
    kick = np.where(np.arange(9) % 2, 1.0, -1.0) * 0.05 * exact  # misfit: χ²-scaled errors
    fit = kappa_fit(phi, exact + kick, 0.01 * exact)
    assert not fit.absolute_sigma
    p = fit.phi_divergence
    boot = InverseLogBootstrap(20, 0.0, 0.0, 0.0, (fit.a, fit.a), (fit.b, fit.b), (p, p), 0)
    text = _fit_discussion(fit, boot)
    assert "A bootstrap over realizations (20 replicates" in text
    assert "the rest is the form's misfit" in text


def test_steps_to_steady_carry_their_range_and_the_papers_place_in_it():
    """The steps table and the comparison give the range over realizations beside mean ± s.e.
    (five heavy-tailed counts make the s.e. a poor measure of spread), and the discussion says
    where the paper's count lies against it."""
    from verification.report import PAPER, _range_sentence, _steady_steps

    sums = [{"status": "steady", "steps": n} for n in (5000, 9000, 6000)]
    sums.append({"status": "step cap", "steps": 300000})
    st = _steady_steps(sums)
    assert st["steady_steps_range"] == [5000, 9000] and st["steady_steps"] == [5000, 9000, 6000]
    assert [c["steps"] for c in st["capped"]] == [300000]
    assert _steady_steps([{"status": "step cap", "steps": 10}])["steady_steps_range"] is None
    lo_phi, hi_phi = min(PAPER["steps"]), max(PAPER["steps"])
    n_lo, n_hi = PAPER["steps"][lo_phi], PAPER["steps"][hi_phi]
    kstats = {
        lo_phi: {"steady_steps_range": [n_lo - 10, n_lo + 10]},
        hi_phi: {"steady_steps_range": [n_hi // 4, n_hi // 2]},
    }
    text = _range_sentence(kstats, [lo_phi, hi_phi])
    assert f"within the range of our realizations at φ = {lo_phi:.2f}" in text
    assert f"above every one of our realizations at φ = {hi_phi:.2f}" in text
    assert "below" not in text


def test_run_time_by_part_groups_the_summaries_by_main_run_and_sensitivity_case(tmp_path):
    from verification.report import _time_section, run_time_by_part

    def run(rel, wall, steps_done, steps, run_time=None, **timings):
        folder = tmp_path / rel
        folder.mkdir(parents=True)
        summary = {"steps": steps, "wall_time_s": wall, "steps_per_s": steps_done / wall}
        if run_time is not None:  # a summary that carries the run time over sittings
            summary |= {"run_time_s": run_time[0], "run_time_from_step": run_time[1]}
        (folder / "summary.json").write_text(json.dumps(summary | {"timings_s": timings}))

    # older summaries: one sitting
    run("main/phi_0.570/seed_0001", 10.0, 1000, 1000, pressure=6.0, contacts=3.0)
    run("sensitivity/contact_rule_slide/phi_0.710/seed_0001", 60.0, 500, 500, pressure=5.0,
        contacts=54.0)  # fmt: skip
    # a run in two sittings (18 s, then 12 s) that carried its run time: all 2000 steps count
    run("main/phi_0.570/seed_0002", 12.0, 800, 2000, (30.0, 0), pressure=20.0, contacts=9.0)
    # an older resumed run: its steps are the ones of its last sitting (steps_per_s × wall time)
    run("sensitivity/step_cap_x2/phi_0.710/seed_0001", 20.0, 400, 1000, pressure=15.0,
        contacts=4.0)  # fmt: skip
    # resumed by this code from an older checkpoint at step 600: the 400 steps since count
    run("sensitivity/step_cap_x2/phi_0.800/seed_0001", 5.0, 100, 1000, (16.0, 600))
    (tmp_path / "main" / "phi_0.600" / "seed_0001").mkdir(parents=True)  # unfinished: no summary
    parts = run_time_by_part(tmp_path)
    assert [r["part"] for r in parts] == ["contact_rule_slide", "main", "step_cap_x2"]
    slide, main, cap = parts
    assert main["runs"] == 2 and main["run_s"] == 40.0 and main["steps"] == 3000
    assert main["steps_per_s"] == 75.0 and main["split_s"] == {"pressure": 26.0, "contacts": 12.0}
    assert main["largest"] == "pressure" and slide["largest"] == "contacts"
    assert main["partial"] == 0 and slide["partial"] == 0
    assert cap["steps"] == 800 and cap["run_s"] == 36.0 and cap["partial"] == 2
    assert slide["share"] == 60.0 / 136.0
    text = "\n".join(_time_section(parts, 2))
    assert cap["partial_origins"] == {"older checkpoint": 1, "copy": 1}
    assert (
        "; runs that count only their later steps (the column steps): 1 extended from a copy"
        in text
    )
    assert "1 resumed from a checkpoint of older code" in text
    alone = "\n".join(_time_section([main], 2))
    assert "counts each step it kept once)" in alone and "later steps" not in alone
    assert run_time_by_part(tmp_path / "nothing") == []
    # a damaged summary is a run of unknown time (as run_makespan counts it), not an error
    damaged = tmp_path / "sensitivity" / "contact_rule_slide" / "phi_0.800" / "seed_0001"
    damaged.mkdir(parents=True)
    (damaged / "summary.json").write_text("[1, 2]")
    slide = next(r for r in run_time_by_part(tmp_path) if r["part"] == "contact_rule_slide")
    assert slide["runs"] == 2 and slide["run_s"] == 60.0


def test_the_sensitivity_cases_are_the_tables_rows_and_the_pool_starts_the_slowest():
    from verification.report import PRESETS, SLOW_CASES, pool_order, sensitivity_cases

    preset = PRESETS["paper"]
    cfg = preset.config()
    cases = sensitivity_cases(preset, cfg, l2w_curve=True)
    labels = [label for phi, label, _ in cases if phi == 0.71]
    assert labels == [
        "pressure_x10",
        "pressure_x0.1",
        "reservoirs_at_outermost_grains",
        "line_push_project",
        "cell_length_2w",
        "contact_rule_slide",
        "dt_halved",
    ]
    assert [label for phi, label, _ in cases if phi == 0.80] == labels
    over = {(phi, label): ov for phi, label, ov in cases}
    assert over[(0.71, "dt_halved")]["dynamics.dt"] == cfg.dynamics.dt / 2
    assert over[(0.71, "dt_halved")]["run.max_steps"] == 2 * preset.max_steps
    assert over[(0.80, "contact_rule_slide")]["run.max_steps"] == preset.slide_max_steps
    # the project push-back settles late: it runs to the main runs' steady state or cap
    assert over[(0.80, "line_push_project")] == {"dynamics.line_push": "project"}
    assert over[(0.71, "pressure_x0.1")]["flow.pressure_drop"] == 0.1 * cfg.flow.pressure_drop
    assert "cell_length_2w" not in [c[1] for c in sensitivity_cases(preset, cfg, False)]
    # under the slide rule neither the slide case nor the project push-back is a comparison
    slide = cfg.with_overrides({"dynamics.contact_rule": "slide"})
    assert {c[1] for c in sensitivity_cases(preset, slide, True)} == {
        "pressure_x10",
        "pressure_x0.1",
        "reservoirs_at_outermost_grains",
        "cell_length_2w",
        "dt_halved",
    }
    order = [(phi, label) for phi, label, _ in pool_order(cases)]
    assert sorted(order) == sorted((phi, label) for phi, label, _ in cases)
    assert order[:6] == [(p, c) for c in SLOW_CASES for p in (0.80, 0.71)]
    assert order[0] == (0.80, "line_push_project")  # the longest runs (they settle late)
    assert [p for p, _ in order[6:]] == [0.80] * 4 + [0.71] * 4


def test_a_sweep_runs_tasks_of_several_configurations_in_one_pool(tmp_path):
    """Each task with its own configuration (the report's sensitivity cases) runs with it,
    sequentially and in a pool of two, and a rerun finds every run finished."""
    from porenet.params import SimulationConfig, load_config
    from porenet.sweep import run_sweep, tasks_for

    cfg = SimulationConfig().with_overrides(
        {"network.nx": 6, "network.ny": 6, "run.max_steps": 4, "run.checkpoint_every": 2}
    )
    dp = cfg.flow.pressure_drop
    for jobs in (1, 2):
        out = tmp_path / f"jobs{jobs}"
        tasks = [
            *tasks_for(
                out / "x10", [0.7], 1, config=cfg.with_overrides({"flow.pressure_drop": 10 * dp})
            ),
            *tasks_for(out / "base", [0.6, 0.7], 1),
        ]
        results = run_sweep(cfg, tasks, jobs=jobs, stream=None)
        assert sorted(r["status"] for r in results) == ["step cap"] * 3
        stored = {
            f.parent.relative_to(out).as_posix(): load_config(f).flow.pressure_drop
            for f in out.glob("*/*/*/config.toml")
        }
        assert stored == {
            "x10/phi_0.700/seed_0001": 10 * dp,
            "base/phi_0.600/seed_0001": dp,
            "base/phi_0.700/seed_0001": dp,
        }
        again = run_sweep(cfg, tasks, jobs=jobs, stream=None)
        assert all(r.get("skipped") for r in again)


def test_a_mixed_sweep_checks_the_memory_of_its_largest_run(tmp_path, monkeypatch):
    """The memory check of a sweep whose cases differ in step cap takes the largest run,
    whatever the order of the tasks, and refuses before anything is written."""
    from porenet import params
    from porenet.params import SimulationConfig
    from porenet.sweep import run_sweep, tasks_for

    cfg = SimulationConfig().with_overrides({"network.nx": 6, "network.ny": 6, "run.max_steps": 4})
    long = cfg.with_overrides({"run.max_steps": 10**6})
    need_long = params.memory_estimate(long)
    # this machine has room for one short run's estimate but not for a long one's
    monkeypatch.setattr(
        params, "available_memory", lambda: 0.5 * (need_long + params.memory_estimate(cfg))
    )
    tasks = [
        *tasks_for(tmp_path / "short", [0.6], 1),
        *tasks_for(tmp_path / "long", [0.6], 1, config=long),
    ]
    for order in (tasks, tasks[::-1]):
        with pytest.raises(InputError, match="run.max_steps = 1000000 would need about"):
            run_sweep(cfg, order, jobs=1, stream=None)
    assert not any(tmp_path.iterdir())


def test_the_page_states_the_presets_wall_time_target():
    """The first paragraph compares the time the runs took with the preset's target: the
    invocation's wall time when it computed every run in one sitting, else the runs' busy time
    with the reason it is a sum over sittings (several commits, or reused or resumed runs)."""
    from verification.report import PRESETS, _wall_target_sentence

    paper, tiny = PRESETS["paper"], PRESETS["tiny"]
    assert paper.wall_target_min == 30.0 and tiny.wall_target_min is None
    assert _wall_target_sentence(tiny, {"busy_s": 1e6, "runs": 3}, 2, 1, 1e6) == ""
    # this invocation computed all 73 runs, none resumed: its own wall time is the measurement
    fresh = {"busy_s": 1500.0, "runs": 73, "computed": 73, "resumed": 0}
    met = _wall_target_sentence(paper, fresh, 2, 1, 1700.0)
    assert met.startswith(" The target for this preset is at most 30 min with 2 jobs: met (28.3")
    assert "measured in one sitting" in met
    over = _wall_target_sentence(paper, fresh, 2, 1, 5400.0)
    assert "not met: 3.0 times as long (90.0 min, measured in one sitting" in over
    near = _wall_target_sentence(paper, fresh | {"busy_s": 1800.0}, 2, 1, 1890.0)
    assert near.startswith(" The target") and "just above it (31.5 min, measured" in near
    # runs of two commits: the busy time over their sittings
    missed = _wall_target_sentence(paper, fresh | {"busy_s": 5400.0, "unrecorded": 0}, 2, 2, 100.0)
    assert "not met: 3.0 times as long (90.0 min; the runs were made by 2 commits" in missed
    assert missed.endswith("so that time is their busy time, not one measurement).")
    # ... of which some do not record their earlier sittings: a lower bound
    older = fresh | {"busy_s": 5400.0, "unrecorded": 3}
    lower = _wall_target_sentence(paper, older, 2, 2, 100.0)
    assert "not met: at least 3.0 times as long (90.0 min;" in lower and "a lower bound" in lower
    unknown = _wall_target_sentence(paper, older | {"busy_s": 1200.0}, 2, 2, 100.0)
    assert "not known (20.0 min;" in unknown and "a lower bound" in unknown
    above = _wall_target_sentence(paper, older | {"busy_s": 1860.0}, 2, 2, 100.0)
    assert ": above it (31.0 min;" in above
    # one commit, but the runs were reused, or some resumed: not one measurement either
    for other in ({"computed": 0}, {"resumed": 4}):
        text = _wall_target_sentence(paper, fresh | other, 2, 1, 60.0)
        assert "one sitting" not in text and "computed in several sittings" in text, other
    assert "several sittings" in _wall_target_sentence(paper, {"busy_s": 60.0, "runs": 3}, 2, 1)


def test_durations_read_in_minutes_below_an_hour():
    from verification.report import _duration

    assert _duration(95.0) == "1.6 min" and _duration(5400.0) == "1.5 h"


def test_a_sensitivity_rows_settling_in_words():
    from verification.report import _settled

    row = ["case", "60°", 10.0, 100, "2/2 (steps 62706, 63380)"]
    assert _settled(row) == "both runs steady"
    assert _settled(row[:4] + ["0/2 (steps 20000, 20000); at the end …"]) == "capped, still moving"
    assert _settled(row[:4] + ["1/2 (steps 900, 20000)"]) == "1 of 2 runs steady, the rest capped"
    assert _settled(row[:4] + ["5/5 (steps …)"]) == "every run steady"


def _peaks(*angles):
    from types import SimpleNamespace

    return SimpleNamespace(angles=np.array(angles, dtype=float))


def test_a_main_peak_along_the_flow_is_no_chevron():
    """Folded peaks always lie in [0°, 90°]: a peak at 90° is one direction along the flow,
    not a chevron's pair of arms, so the chevron row must not call it 'inside the range';
    a peak pair α, 180° − α is compared with the experiments' 30°–90°; quoted angle errors are
    at least half a bin."""
    from verification.report import comparison_rows, kappa_fit

    phi = np.linspace(0.57, 0.80, 9)
    fit = kappa_fit(phi, 1.0 / (-0.2 - 1.0 * np.log(phi)), None)

    def chevron(angle):
        rows = comparison_rows(
            {0.71: _peaks(angle)}, {0.71: [0.0]}, {0.71: _peaks(angle)}, {0.71: [0.0]}, {},
            fit, {},
        )  # fmt: skip
        return next(r for r in rows if r["quantity"].startswith("chevron"))

    along = chevron(89.0)
    assert along["verdict"].startswith("no chevron pair")
    assert along["ours"] == "89° ± 2.5°" and along["error"] == 2.5
    assert along["bootstrap_error"] == 0.0
    assert chevron(62.0)["verdict"] == "inside the range"
    assert chevron(20.0)["verdict"] == "outside the range"


def test_the_fit_discussion_says_where_the_form_misses_the_means():
    """A form that misfits beyond the errors: the residuals in standard errors, and at the
    highest porosity the fitted value against ours; a form that fits says nothing of it."""
    from porenet.analysis import inverse_log_model
    from verification.report import _misfit_sentence, kappa_fit

    phi = np.round(np.linspace(0.57, 0.80, 9), 2)
    exact = inverse_log_model(phi, -0.1, -0.6)
    bent = exact * (1.0 + 0.2 * (phi - 0.57) / 0.23) ** np.where(phi > 0.78, -3.0, 1.0)
    se = 0.01 * bent
    kstats = {
        float(p): {"kappa_ratio_mean": float(k), "kappa_ratio_se": float(s)}
        for p, k, s in zip(phi, bent, se, strict=True)
    }
    fit = kappa_fit(phi, bent, se)
    text = _misfit_sentence(fit, kstats)
    assert not fit.absolute_sigma and "The residuals run from" in text
    assert "At φ = 0.80 the fit gives" in text
    good = {
        p: dict(v, kappa_ratio_mean=float(e))
        for (p, v), e in zip(kstats.items(), exact, strict=True)
    }
    assert _misfit_sentence(kappa_fit(phi, exact, se), good) == ""


def test_sensitivity_cases_are_discussed_against_the_same_seeds():
    """One clause per case: κ change in per cent and in standard errors of a difference of
    two means, a moved highest peak, steps to steady or 'capped'; the time step and the
    contact rule are left to their own paragraphs; the Δt verdict is withheld for capped runs
    and names a moved peak."""
    from verification.report import _sensitivity_discussion, _time_step_discussion

    kstats = {0.71: {"runs": 5, "kappa_ratio_se": 0.1, "kappa_ratio_mean": 10.0}}
    rows = {
        0.71: [
            ["reference", "90°", 10.0, 1600, "2/2 (steps 20000, 21000)"],
            ["pressure_x10", "90°", 10.2, 1610, "2/2 (steps 18000, 19000)"],
            ["reservoirs_at_outermost_grains", "75°, 30°", 11.0, 1650, "2/2 (steps 1, 2)"],
            ["line_push_project", "60°", 8.0, 2000, "0/2 (steps 20000, 20000)"],
            ["dt_halved", "79°", 10.3, 1600, "2/2 (steps 40000, 41000)"],
            ["contact_rule_slide", "0°, 60°", 6.0, 2500, "0/2 (steps 20000, 20000)"],
        ]
    }
    steps = {0.71: {"reference": 20500.0, "pressure_x10": 18500.0}}
    text = _sensitivity_discussion(rows, kstats, steps)
    se = 0.1 * np.sqrt(5) * np.sqrt(2 / 2)
    assert f"`pressure_x10` +2 % in κ/κ0 ({0.2 / se:+.1f} s.e.), 0.90× the steps" in text
    assert "highest peak 75°, 30° against 90°" in text
    assert "`line_push_project` -20 % in κ/κ0" in text and "(capped: a transient)" in text
    assert "dt_halved" not in text and "contact_rule_slide" not in text
    dt = _time_step_discussion(kstats, rows, 2)
    assert "the main peak moves by more than 10° at φ = 0.71" in dt
    capped = {0.71: [rows[0.71][0], ["dt_halved", "90°", 10.3, 1600, "1/2 (steps 40000, 40000)"]]}
    assert "no verdict on the paper's invariance" in _time_step_discussion(kstats, capped, 2)


def test_an_interrupted_report_exits_130_with_one_line(monkeypatch, capsys):
    """Ctrl-C or SIGTERM during the runs: no traceback, exit 130, and how to go on."""
    import verification.report
    from verification.__main__ import main

    def stopped(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(verification.report, "build_report", stopped)
    assert main(["report", "--preset", "tiny"]) == 130
    err = capsys.readouterr().err
    assert err.startswith("report: interrupted;") and "Traceback" not in err
    assert "the same command resumes" in err


def test_the_busy_time_covers_every_recorded_sitting(tmp_path):
    """run_makespan's busy time is the union of the sittings' computing intervals when the
    summaries record them, and the last sitting of older summaries (then a lower bound, and the
    page says "at least")."""
    import os

    from verification.report import _busy_text, _sittings_counted, run_makespan

    def run(rel, end, **summary):
        folder = tmp_path / rel
        folder.mkdir(parents=True)
        (folder / "config.toml").write_text("")
        os.utime(folder / "config.toml", (1000.0, 1000.0))
        (folder / "summary.json").write_text(json.dumps(summary))
        os.utime(folder / "summary.json", (end, end))

    # two sittings (1000–1100, then 5000–5050): 150 s of computing, not 50
    run("a", 5050.0, wall_time_s=50.0, sittings=2, sitting_intervals=[[1000, 1100], [5000, 5050]])
    # one sitting, overlapping the first: 1050–1200
    run("b", 1200.0, wall_time_s=150.0, sittings=1, sitting_intervals=[[1050, 1200]])
    span = run_makespan(tmp_path)
    assert span["busy_s"] == 250.0 and span["run_s"] == 300.0
    assert (span["runs"], span["resumed"], span["unrecorded"]) == (2, 1, 0)
    assert span["makespan_s"] == 4050.0
    assert _busy_text(span) == "4.2 min"
    assert _sittings_counted(span).startswith("over every sitting of every run")
    # an older summary of one sitting is complete without intervals
    run("e", 1300.0, wall_time_s=20.0, sittings=1)
    assert run_makespan(tmp_path)["unrecorded"] == 0
    (tmp_path / "e" / "summary.json").unlink()
    # a resumed run of older code: only its last sitting (5400–5500) is known
    run("c", 5500.0, wall_time_s=100.0, sittings=2)
    # damaged intervals, or not as many as the sittings, count as unrecorded
    run("d", 5600.0, wall_time_s=10.0, sittings=3, sitting_intervals=[[5, 1]])
    run("f", 5700.0, wall_time_s=10.0, sittings=3, sitting_intervals=[[5690, 5700]])
    span = run_makespan(tmp_path)
    assert span["busy_s"] == 250.0 + 100.0 + 10.0 + 10.0 and span["unrecorded"] == 3
    assert _busy_text(span).startswith("at least ")
    assert "of the 3 runs whose sittings are not recorded" in _sittings_counted(span)
    empty = run_makespan(tmp_path / "nothing")
    assert empty["unrecorded"] == 0 and empty["resumed"] == 0
