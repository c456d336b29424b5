"""The erosion loop end to end: invariants, resume identity, CLI behaviour."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from porenet.cli import main as porenet_main
from porenet.contacts import overlaps
from porenet.params import SimulationConfig
from porenet.runner import resume_run, start_run
from porenet.simulation import Simulation


def small_config(**overrides) -> SimulationConfig:
    base = {
        "network.nx": 8,
        "network.ny": 8,
        "network.porosity": 0.71,
        "network.seed": 3,
        "run.max_steps": 60,
        "run.checkpoint_every": 20,
        "run.steady_window": 10,
    }
    base.update(overrides)
    return SimulationConfig().with_overrides(base)


def test_steps_keep_grains_apart_and_inside_the_lines():
    sim = Simulation(small_config())
    d = sim.diameter
    for _ in range(40):
        sim.step()
        assert overlaps(sim.state.positions, d, sim.lx) <= 1e-9 * d
        y = sim.state.positions[:, 1]
        assert y.min() >= d / 2 * (1 - 1e-9) and y.max() <= sim.ly - d / 2 * (1 - 1e-9)
        assert np.all((sim.state.positions[:, 0] >= 0) & (sim.state.positions[:, 0] < sim.lx))


def test_flow_is_mass_conserving_each_step():
    sim = Simulation(small_config())
    for _ in range(5):
        sim.step()
        f = sim.flow
        assert abs(f.inlet_flow - f.outlet_flow) <= 1e-10 * abs(f.inlet_flow)


def test_perfect_lattice_stays_still_relative_to_its_centre_of_mass():
    """A lattice whose grains have equal surroundings along x does not deform.

    Centred rectangular lattice (every other row shifted by l0/2, so the Delaunay triangulation
    is unique), periodic in x. Translation by l0 and the mirror x -> -x about a grain column
    map the network onto itself, so every grain of a row feels the same drag and no grain moves
    in x. (The rows next to the inlet and outlet lines see other throats than the interior
    rows, so rows may still approach one another in y; there is no lattice whose grains all
    have equal surroundings once the lines are there.)
    """
    from porenet.simulation import NetworkState

    cfg = small_config(**{"network.nx": 8, "network.ny": 10, "network.disorder": 0.0})
    l0 = cfg.spacing
    j, i = np.divmod(np.arange(80), 8)
    pos = np.column_stack([(i + 0.25 + 0.5 * (j % 2)) * l0, (j + 0.5) * l0])
    state = NetworkState(step=0, time=0.0, positions=pos, velocities=np.zeros_like(pos))
    sim = Simulation(cfg, state=state)
    p0 = pos.copy()
    for _ in range(5):
        sim.step()
    disp = sim.state.positions - p0
    disp[:, 0] = (disp[:, 0] + sim.lx / 2) % sim.lx - sim.lx / 2
    tol = 1e-9 * sim.diameter
    assert np.abs(disp[:, 0]).max() <= tol
    for r in range(10):
        assert np.ptp(disp[j == r, 1]) <= tol
    assert np.abs(disp[:, 1]).max() > 1e3 * tol  # the test is not vacuous: grains did move


def test_resume_gives_the_uninterrupted_result(tmp_path):
    cfg = small_config()
    full = start_run(cfg, tmp_path / "full", progress=None)
    part_cfg = cfg.with_overrides({"run.max_steps": 40})
    start_run(part_cfg, tmp_path / "part", progress=None)
    resumed = resume_run(tmp_path / "part", progress=None, max_steps=60)
    a = np.load(tmp_path / "full" / "state_final.npz")
    b = np.load(tmp_path / "part" / "state_final.npz")
    assert full["steps"] == resumed["steps"]
    np.testing.assert_array_equal(a["positions"], b["positions"])
    np.testing.assert_array_equal(a["velocities"], b["velocities"])
    assert full["kappa_macro"] == resumed["kappa_macro"]


def test_run_folder_holds_what_reproduces_it(tmp_path):
    start_run(small_config(**{"run.max_steps": 5}), tmp_path / "r", progress=None)
    for name in (
        "config.toml",
        "provenance.json",
        "checkpoint.npz",
        "state_final.npz",
        "timeseries.csv",
        "summary.json",
    ):
        assert (tmp_path / "r" / name).is_file(), name
    final = np.load(tmp_path / "r" / "state_final.npz")
    assert final["positions"].shape == (64, 2)
    assert final["box"].shape == (2,)
    prov = json.loads((tmp_path / "r" / "provenance.json").read_text())
    assert prov["seed"] == 3 and "versions" in prov
    # runs on PETSc builds with and without SuiteSparse order the pores differently
    assert prov["versions"]["fill_reducing_ordering"] in {"amd", "qmd", "rcm (scipy)"}


def test_provenance_records_the_loaded_code_not_a_later_head(monkeypatch):
    """A commit made while a sweep runs does not change what its runs record as their code."""
    import porenet.io as io

    monkeypatch.setattr(io, "git_commit", lambda start=None: "0123abc-later")
    prov = io.provenance({"seed": 1})
    assert prov["commit"] == io.LOADED_COMMIT != "0123abc-later"
    assert prov["head_at_start"] == "0123abc-later" and prov["seed"] == 1


def test_cli_network_json(capsys):
    assert (
        porenet_main(["network", "--porosity", "0.71", "--grains", "8", "--seed", "1", "--json"])
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    for key in ("kappa_over_kappa0", "porosity", "pores", "throats"):
        assert key in out
    assert out["pores"] > 0 and out["throats"] > out["pores"]
    assert out["porosity"] == pytest.approx(0.71, rel=1e-12)


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["network", "--porosity", "0.3", "--grains", "8"], "network.porosity = 0.3"),
        (["network", "--porosity", "1.2", "--grains", "8"], "network.porosity = 1.2"),
        (["network", "--grains", "1"], "network.nx = 1"),
        (["network", "--grains", "8", "--pressure-drop", "-1"], "flow.pressure_drop = -1"),
        (["network", "--grains", "8", "--curve", "/nonexistent.json"], "/nonexistent.json"),
    ],
)
def test_cli_bad_input_exit_2(argv, needle, capsys):
    assert porenet_main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and needle in err
    assert "Traceback" not in err


def test_cli_run_bad_input_leaves_no_folder(tmp_path, capsys):
    out = tmp_path / "never"
    assert porenet_main(["run", "--porosity", "0.2", "--out", str(out), "--quiet"]) == 2
    assert not out.exists()


def test_cli_run_resume_show_export(tmp_path, capsys):
    out = tmp_path / "run"
    argv = [
        "run",
        "--grains",
        "8",
        "--seed",
        "2",
        "--max-steps",
        "10",
        "--out",
        str(out),
        "--quiet",
        "--json",
    ]
    assert porenet_main(argv) == 0
    first = json.loads(capsys.readouterr().out)
    assert first["steps"] == 10
    assert porenet_main(["run", "--grains", "8", "--out", str(out), "--quiet"]) == 2  # occupied
    capsys.readouterr()
    assert porenet_main(["resume", str(out), "--max-steps", "20", "--quiet", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == 20
    assert porenet_main(["show", str(out), "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert (out / "configuration.png").stat().st_size > 1000
    assert (out / "network.vtp").is_file() and shown["steps"] == 20
    assert porenet_main(["show", str(out)]) == 0  # the text form: both sittings' run time
    text = capsys.readouterr().out
    assert "run time: " in text and " s over all sittings, this sitting " in text
    assert porenet_main(["export", str(out)]) == 0
    assert (out / "network_openpnm.npz").is_file()


def test_interrupt_and_off_checkpoint_cap_still_resume_identically(tmp_path):
    """Ctrl-C at step 33 and a cap at 47 (neither a checkpoint step) then resume to 60."""
    cfg = small_config()
    start_run(cfg, tmp_path / "full", progress=None)

    class CtrlC:
        def __call__(self, sim, diag):
            if sim.state.step == 33:
                raise KeyboardInterrupt

        def close(self):
            pass

    interrupted = start_run(cfg, tmp_path / "part", progress=CtrlC())
    assert interrupted["status"] == "interrupted" and interrupted["steps"] == 33
    assert resume_run(tmp_path / "part", progress=None, max_steps=47)["steps"] == 47
    resumed = resume_run(tmp_path / "part", progress=None, max_steps=60)
    assert resumed["steps"] == 60
    a = np.load(tmp_path / "full" / "state_final.npz")
    b = np.load(tmp_path / "part" / "state_final.npz")
    np.testing.assert_array_equal(a["positions"], b["positions"])
    np.testing.assert_array_equal(a["velocities"], b["velocities"])


def test_run_time_is_carried_across_sittings_by_the_checkpoint(tmp_path):
    """A resumed run's ``run_time_s`` adds the time its checkpoint recorded to the new sitting;
    a checkpoint written before runs carried their time starts the count at its step."""
    import time

    from porenet.io import read_npz, write_npz_atomic
    from porenet.runner import run_time_of

    pause = 0.01

    class SlowThenCtrlC:  # a known minimum time per step, then Ctrl-C at step 33
        def __call__(self, sim, diag):
            time.sleep(pause)
            if sim.state.step == 33:
                raise KeyboardInterrupt

        def close(self):
            pass

    out = tmp_path / "r"
    first = start_run(small_config(), out, progress=SlowThenCtrlC())
    assert first["steps"] == 33 and first["run_time_s"] == first["wall_time_s"]
    assert first["run_time_from_step"] == 0 and first["sittings"] == 1
    at_20 = read_npz(out / "checkpoint.npz")
    assert int(at_20["step"]) == 20 and int(at_20["run_time_from_step"]) == 0
    assert 20 * pause <= float(at_20["run_time_s"]) < first["wall_time_s"]

    second = resume_run(out, progress=None)  # steps 20 to 60 again, without pauses
    assert second["steps"] == 60 and second["run_time_from_step"] == 0 and second["sittings"] == 2
    assert second["run_time_s"] == pytest.approx(float(at_20["run_time_s"]) + second["wall_time_s"])
    assert second["run_time_s"] < first["wall_time_s"] + second["wall_time_s"]  # 20–33 once
    from porenet.simulation import TIMING_KEYS

    for k, earlier in zip(TIMING_KEYS, at_20["timings_s"], strict=True):
        assert second["timings_s"][k] > earlier  # the split too is summed over the sittings
    took = run_time_of(second)
    assert took.complete and took.steps == 60 and took.seconds == second["run_time_s"]
    # the sittings' wall-clock intervals: the first up to its checkpoint at step 20 (its steps
    # 21–33 were computed again), then the second whole
    (a0, b0), (a1, b1) = first["sitting_intervals"][0], at_20["sitting_intervals"][0]
    assert len(first["sitting_intervals"]) == 1 and at_20["sitting_intervals"].shape == (1, 2)
    assert a0 == a1 and a1 < b1 < b0 and b1 - a1 >= 20 * pause
    assert [tuple(iv) for iv in second["sitting_intervals"][:1]] == [(a1, b1)]
    (a2, b2) = second["sitting_intervals"][1]
    assert len(second["sitting_intervals"]) == 2 and b1 < a2 < b2
    # each sitting's interval is its share of the run time (up to the rounding of epoch s)
    assert b1 - a1 == pytest.approx(float(at_20["run_time_s"]), abs=1e-5)
    lengths = sum(e - s for s, e in second["sitting_intervals"])
    assert lengths == pytest.approx(second["run_time_s"], abs=1e-5)

    # a checkpoint of the code before the intervals (run time, no intervals): not recorded
    arrays = read_npz(out / "checkpoint.npz")
    del arrays["sitting_intervals"]
    write_npz_atomic(out / "checkpoint.npz", **arrays)
    older = resume_run(out, progress=None, max_steps=70)
    assert older["sitting_intervals"] is None and older["sittings"] == 3
    from verification.report import run_makespan

    assert run_makespan(out.parent)["unrecorded"] == 1

    # a checkpoint of older code (no run time): only the steps since it are counted
    arrays = read_npz(out / "checkpoint.npz")
    assert int(arrays["step"]) == 60
    for key in ("run_time_s", "run_time_from_step", "timings_s", "sittings"):
        del arrays[key]
    write_npz_atomic(out / "checkpoint.npz", **arrays)
    third = resume_run(out, progress=None, max_steps=80)
    assert third["run_time_from_step"] == 60 and third["run_time_s"] == third["wall_time_s"]
    assert third["sittings"] == 2  # (at least) the one that wrote the checkpoint, and this one
    assert third["sitting_intervals"] is None  # the earlier sittings were not recorded
    took = run_time_of(third)
    assert not took.complete and took.steps == 20


def test_run_time_of_copies_steady_resumes_and_damaged_checkpoints(tmp_path):
    from porenet.errors import InputError
    from porenet.io import read_npz, write_npz_atomic
    from porenet.runner import restart_run_time, run_time_of

    out = tmp_path / "r"
    start_run(small_config(**{"run.max_steps": 40}), out, progress=None)
    # a copy of a folder written by older code (no run-time arrays) is counted from the copy
    arrays = read_npz(out / "checkpoint.npz")
    for key in ("run_time_s", "run_time_from_step", "timings_s", "sittings", "run_time_origin"):
        del arrays[key]
    write_npz_atomic(out / "checkpoint.npz", **arrays)
    restart_run_time(out)
    copy = resume_run(out, progress=None, max_steps=60)
    assert (copy["run_time_from_step"], copy["sittings"], copy["run_time_origin"]) == (
        40,
        1,
        "copy",
    )
    took = run_time_of(copy)
    assert took.steps == 20 and not took.complete and took.origin == "copy"
    assert len(copy["sitting_intervals"]) == 1  # the copy's own sitting (its count restarted)
    assert "run time: " in porenet_show_text(out) and "over the last 20 steps" in porenet_show_text(
        out
    )
    # a run capped at its checkpoint, resumed: nothing computed, one more sitting, the
    # checkpoint's run time (to its last step; the first sitting's final writing is not a step)
    at_60 = float(read_npz(out / "checkpoint.npz")["run_time_s"])
    assert 0.0 < at_60 <= copy["run_time_s"]
    again = resume_run(out, progress=None)
    assert again["steps"] == 60 and again["sittings"] == 2
    assert again["run_time_s"] == pytest.approx(at_60 + again["wall_time_s"])
    # damaged run-time arrays: a one-line InputError naming the value and the allowed range
    good = read_npz(out / "checkpoint.npz")
    for key, value, needle in (
        ("run_time_s", np.array(-1.0), "run_time_s = -1.0 (allowed ≥ 0)"),
        ("run_time_from_step", np.array(99), "run_time_from_step = 99 (allowed 0 to 60)"),
        ("run_time_origin", np.array("later"), "run_time_origin = later (allowed start or"),
        ("timings_s", np.zeros(2), "timings_s shape = (2,)"),
        ("run_time_s", np.array("x"), "damaged (not numbers)"),
        (
            "sitting_intervals",
            np.array([[2.0, 1.0]]),
            "sitting intervals are damaged: shape (1, 2)",
        ),
        ("sitting_intervals", np.zeros(3), "allowed (k, 2) finite [start, end] pairs"),
    ):
        write_npz_atomic(out / "checkpoint.npz", **(good | {key: value}))
        with pytest.raises(InputError, match=re.escape(needle)):
            resume_run(out, progress=None, max_steps=80)


def porenet_show_text(out) -> str:
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert porenet_main(["show", str(out)]) == 0
    return buf.getvalue()


def test_run_time_of_an_older_summary_is_its_last_sitting():
    from porenet.runner import run_time_of

    whole = run_time_of({"steps": 300, "wall_time_s": 3.0, "steps_per_s": 100.0})
    assert (whole.seconds, whole.steps, whole.complete) == (3.0, 300.0, True)
    resumed = run_time_of({"steps": 300, "wall_time_s": 1.0, "steps_per_s": 100.0})
    assert (resumed.seconds, resumed.steps, resumed.complete) == (1.0, 100.0, False)
    assert run_time_of({}).seconds == 0.0 and not run_time_of({}).complete


def test_a_run_whose_network_cannot_be_built_stops_cleanly(tmp_path, monkeypatch):
    """If the grains ever formed no pore network at all (the triangulation raises), the run
    ends with status 'layer torn' and keeps its state, instead of crashing. Torn layers
    themselves (a void reaching a line) are triangulated: see tests/test_torn_layer.py."""
    from porenet import simulation as simulation_module
    from porenet.errors import InputError

    calls = {"n": 0}
    real_repair = simulation_module.repair

    def failing_repair(tri, positions, **kw):
        calls["n"] += 1
        if calls["n"] == 4:
            raise InputError("the grain layer is too sparse (a boundary chain is not closed)")
        return real_repair(tri, positions, **kw)

    monkeypatch.setattr(simulation_module, "repair", failing_repair)
    summary = start_run(small_config(), tmp_path / "r", progress=None)
    assert summary["status"] == "layer torn" and summary["steps"] == 3
    assert "step 3" in summary["stop_reason"]
    assert (tmp_path / "r" / "state_final.npz").is_file()


@pytest.mark.parametrize("rule", ["stop", "slide"])
def test_the_fast_path_reproduces_the_reference_path(rule):
    """200 steps: incremental flips, lagged PETSc solver and compiled kernels against full
    re-triangulation with the scipy LU solve: positions agree to 1e-9·d."""
    common = {
        "network.nx": 12,
        "network.ny": 12,
        "dynamics.contact_rule": rule,
        "run.checkpoint_every": 10**6,
    }
    fast = Simulation(small_config(**common))
    ref = Simulation(
        small_config(**common, **{"dynamics.triangulation": "full", "flow.backend": "scipy"})
    )
    for _ in range(200):
        fast.step()
        ref.step()
    d = fast.diameter
    diff = fast.state.positions - ref.state.positions
    diff[:, 0] -= fast.lx * np.rint(diff[:, 0] / fast.lx)
    assert np.abs(diff).max() <= 1e-9 * d


def test_a_20x20_layer_at_phi_057_reaches_the_steady_state_under_the_defaults(tmp_path):
    """The paper's rule (grains stop where they meet) at the paper's physical parameters: the
    layer settles into a steady pattern (measured: 2647 and 3216 steps for seeds 2 and 1)."""
    cfg = SimulationConfig().with_overrides(
        {"network.nx": 20, "network.ny": 20, "network.porosity": 0.57, "network.seed": 2,
         "run.max_steps": 20000}
    )  # fmt: skip
    summary = start_run(cfg, tmp_path / "r", progress=None)
    assert summary["status"] == "steady"
    assert summary["steady_step"] == summary["steps"] < 20000
    assert summary["contact_rule"] == "stop"


@pytest.mark.slow
@pytest.mark.parametrize("rule", ["stop", "slide"])
def test_a_sparse_layer_runs_20000_steps_without_tearing(tmp_path, rule):
    """φ = 0.80, 20×20, seed 1: the case that once ended in 'layer torn' within 15000 steps."""
    cfg = SimulationConfig().with_overrides(
        {"network.nx": 20, "network.ny": 20, "network.porosity": 0.80, "network.seed": 1,
         "run.max_steps": 20000, "dynamics.contact_rule": rule}
    )  # fmt: skip
    summary = start_run(cfg, tmp_path / "r", progress=None)
    assert summary["status"] in ("steady", "step cap")
