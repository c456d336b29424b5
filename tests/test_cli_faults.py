"""Faults a user can cause, for every ``porenet`` subcommand (issue 12).

Bad inputs end in one line on stderr and exit 2, with no traceback and no new or changed file;
damaged run folders are reported naming the file; a failed resume changes nothing; kill -9 of
``run`` and of ``resume`` at random moments, then resume, gives the uninterrupted result bit for
bit; SIGTERM stops like Ctrl-C; a run folder is locked while written, and the lock of a killed
process does not block the next start.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from porenet.cli import main as porenet_main
from porenet.sweep import run_folder

#: a tiny finished run: 8x8 grains, 10 steps, checkpoints every 4 steps
TINY = ["--grains", "8", "--max-steps", "10", "--set", "run.checkpoint_every=4"]
TINY_SWEEP = ["sweep", "--porosity", "0.71", "--realizations", "1", "--first-seed", "3", *TINY]


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    """Every path under ``root`` with its size and modification time."""
    out = {}
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        out[str(p.relative_to(root))] = (st.st_size if p.is_file() else -1, st.st_mtime_ns)
    return out


def one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("error: "), err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture(scope="module")
def finished_sweep(tmp_path_factory) -> Path:
    """A sweep folder holding one finished run (phi_0.710/seed_0003)."""
    out = tmp_path_factory.mktemp("sweep")
    assert porenet_main([*TINY_SWEEP, "--out", str(out)]) == 0
    return out


@pytest.fixture
def sweep_copy(finished_sweep, tmp_path) -> Path:
    dst = tmp_path / "sw"
    shutil.copytree(finished_sweep, dst)
    return dst


def run_dir(sweep: Path) -> Path:
    return run_folder(sweep, 0.71, 3)


# -- bad inputs, every subcommand ---------------------------------------------------------
BAD_INPUTS = [
    # (argv with {tmp} and {run} placeholders, text the one line must hold)
    (["network", "--grains", "8", "--porosity", "nan"], "network.porosity = nan"),
    (["network", "--grains", "8", "--pressure-drop", "inf"], "flow.pressure_drop = inf"),
    (["network", "--grains", "8", "--set", "grains.diameter=1e300"], "grains.diameter = 1e+300"),
    (["network", "--grains", "8", "--set", "dynamics.adaptive=2"], "dynamics.adaptive = 2"),
    (["network", "--grains", "8", "--set", "network.seed=true"], "network.seed = 'true'"),
    (["network", "--grains", "8", "--set", "run.max_steps=1.5"], "run.max_steps = 1.5"),
    (["network", "--grains", "8", "--set", "nonsense"], "--set 'nonsense'"),
    (["network", "--grains", "x"], "invalid int value"),
    (["network", "--grains", "100000"], "would need about"),
    (["network", "--config", "{tmp}/missing.toml"], "missing.toml"),
    (["run", *TINY, "--out", "{tmp}/afile"], "is an existing file"),
    (["run", *TINY, "--out", "{tmp}/afile/sub"], "lies under"),
    (["run", *TINY, "--out", "/proc/porenet-test/run"], "is not writable"),
    (["run", *TINY, "--set", "dynamics.dt=inf", "--out", "{tmp}/new"], "dynamics.dt = inf"),
    (["run", *TINY, "--set", "dynamics.dt=-inf", "--out", "{tmp}/new"], "dynamics.dt = -inf"),
    (["run", "--grains", "8", "--max-steps", "-1", "--out", "{tmp}/new"], "run.max_steps = -1"),
    (["run", *TINY, "--set", "run.max_steps=10000000000000", "--out", "{tmp}/new"], "memory"),
    (["run", *TINY, "--out", "{run}"], "already holds a run"),
    (
        [*["run", *TINY, "--set", "dynamics.adaptive=false", "--set", "dynamics.dt=1e6"], "--out"]
        + ["{tmp}/new/deeper"],
        "the run stopped at step 0",  # met while stepping; the folder is not kept
    ),
    (["sweep", *TINY, "--porosity", "0.6:0.8:1e-9", "--out", "{tmp}/sw2"], "200000001"),
    (["sweep", *TINY, "--porosity", "0.6,nan", "--out", "{tmp}/sw2"], "finite"),
    (["sweep", *TINY, "--porosity", "0.6:inf:0.1", "--out", "{tmp}/sw2"], "finite"),
    (["sweep", *TINY, "--realizations", "0", "--out", "{tmp}/sw2"], "--realizations = 0"),
    (["sweep", *TINY, "--jobs", "0", "--out", "{tmp}/sw2"], "--jobs = 0"),
    (["sweep", *TINY, "--out", "{tmp}/afile"], "is an existing file"),
    (
        [
            *["sweep", "--grains", "8", "--max-steps", "12", "--set", "run.checkpoint_every=4"],
            *["--porosity", "0.71", "--realizations", "1", "--first-seed", "3", "--out", "{sweep}"],
        ],
        "run.max_steps = 10 vs 12",
    ),
    (["resume", "{tmp}/nothere"], "is not a run folder"),
    (["resume", "{tmp}/afile"], "is not a run folder"),
    (["resume", "{run}", "--max-steps", "-5"], "run.max_steps = -5"),
    (["resume", "{run}", "--max-steps", "99999999999999"], "memory"),
    (["show", "{tmp}/nothere"], "does not exist"),
    (["show", "{tmp}/empty"], "is not a run folder"),
    (["export", "{tmp}/nothere"], "does not exist"),
    (["export", "{run}", "--output", "{tmp}/empty"], "is an existing folder"),
    (["export", "{run}", "--output", "{tmp}/afile/x.npz"], "lies under"),
]


@pytest.mark.parametrize(
    "argv, needle", BAD_INPUTS, ids=[" ".join(a[:1] + a[-2:]) for a, _ in BAD_INPUTS]
)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(argv, needle, sweep_copy, capsys):
    tmp = sweep_copy.parent
    (tmp / "afile").write_text("x")
    (tmp / "empty").mkdir()
    subs = {"{tmp}": str(tmp), "{run}": str(run_dir(sweep_copy)), "{sweep}": str(sweep_copy)}
    argv = [_sub(a, subs) for a in argv]
    before = snapshot(tmp)
    assert porenet_main(argv) == 2
    line = one_error_line(capsys.readouterr().err)
    assert needle in line
    assert snapshot(tmp) == before


def _sub(text: str, subs: dict[str, str]) -> str:
    for k, v in subs.items():
        text = text.replace(k, v)
    return text


@pytest.mark.parametrize(
    "argv",
    [
        ["network", "--grains", "8", "--set", "dynamics.dt=nan"],
        ["run", "--grains", "8", "--out", "/proc/porenet-test"],
        ["sweep", "--porosity", "0.6:0.8:1e-12", "--out", "x"],
        ["resume", "/nonexistent/run"],
        ["show", "/nonexistent/run"],
        ["export", "/nonexistent/run"],
        ["run", "--grains"],
    ],
    ids=lambda a: a[0],
)
def test_bad_input_from_the_real_command_line(argv, tmp_path):
    env = dict(os.environ)
    proc = subprocess.run(
        [sys.executable, "-m", "porenet", *argv],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=env,
        timeout=120,
    )
    assert proc.returncode == 2
    one_error_line(proc.stderr)
    assert not any(tmp_path.iterdir())


# -- damaged run folders ------------------------------------------------------------------
FILES = [
    "config.toml",
    "checkpoint.npz",
    "state_final.npz",
    "summary.json",
    "provenance.json",
    "timeseries.csv",
]


def _damage(path: Path, how: str) -> None:
    data = path.read_bytes()
    if how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    else:
        path.write_bytes(bytes(range(256)) * 4)


@pytest.mark.parametrize("how", ["truncated", "garbage"])
@pytest.mark.parametrize("name", FILES)
@pytest.mark.parametrize("command", ["resume", "show", "export", "sweep"])
def test_damaged_file_is_named_exit_2_and_nothing_changes(command, name, how, sweep_copy, capsys):
    folder = run_dir(sweep_copy)
    _damage(folder / name, how)
    argv = {
        "resume": ["resume", str(folder), "--max-steps", "20", "--quiet"],
        "show": ["show", str(folder)],
        "export": ["export", str(folder)],
        "sweep": [*TINY_SWEEP, "--out", str(sweep_copy)],
    }[command]
    before = snapshot(sweep_copy)
    assert porenet_main(argv) == 2
    line = one_error_line(capsys.readouterr().err)
    assert name in line
    assert snapshot(sweep_copy) == before  # e.g. resume --max-steps wrote nothing


def test_failed_resume_leaves_config_untouched(sweep_copy, capsys):
    folder = run_dir(sweep_copy)
    text = (folder / "config.toml").read_text()
    cfg = text.replace("pressure_drop = 1.0", "pressure_drop = 2.0")
    (folder / "config.toml").write_text(cfg)
    before = snapshot(sweep_copy)
    assert porenet_main(["resume", str(folder), "--max-steps", "30", "--quiet"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "flow.pressure_drop = 2.0 vs 1.0" in line
    assert snapshot(sweep_copy) == before
    assert "max_steps = 10" in (folder / "config.toml").read_text()


@pytest.mark.parametrize(
    "edit, key",
    [
        (("seed = 3", "seed = 4"), "network.seed"),
        (("nx = 8", "nx = 9"), "network.nx"),
        (("diameter = 3e-05", "diameter = 4e-05"), "grains.diameter"),
        (("steady_window = 200", "steady_window = 100"), "run.steady_window"),
    ],
)
def test_resume_refuses_a_config_that_no_longer_describes_the_checkpoint(
    edit, key, sweep_copy, capsys
):
    folder = run_dir(sweep_copy)
    text = (folder / "config.toml").read_text()
    assert edit[0] in text
    (folder / "config.toml").write_text(text.replace(edit[0], edit[1]))
    assert porenet_main(["resume", str(folder), "--quiet"]) == 2
    assert key in one_error_line(capsys.readouterr().err)


def test_stale_summary_is_not_trusted(sweep_copy, capsys):
    """A summary whose step cap config.toml has since raised (as the old resume left it)."""
    from porenet.sweep import is_finished

    folder = run_dir(sweep_copy)
    text = (folder / "config.toml").read_text()
    (folder / "config.toml").write_text(text.replace("max_steps = 10", "max_steps = 20"))
    assert not is_finished(folder)
    assert porenet_main(["show", str(folder)]) == 2
    assert "stale" in one_error_line(capsys.readouterr().err)
    assert porenet_main(["resume", str(folder), "--quiet", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == 20
    assert is_finished(folder)


# -- resume integrity: curve hash, relative paths -------------------------------------------
def _run_with_curve(tmp_path: Path, capsys) -> tuple[Path, Path]:
    from porenet.curve import default_curve_path

    curve = tmp_path / "curve.json"
    shutil.copy(default_curve_path(), curve)
    out = tmp_path / "r"
    assert porenet_main(["run", *TINY, "--curve", str(curve), "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    return out, curve


def test_changed_curve_is_refused_unless_allowed_and_then_recorded(tmp_path, capsys):
    out, curve = _run_with_curve(tmp_path, capsys)
    data = json.loads(curve.read_text())
    data["description"] = data["description"] + " (edited)"
    curve.write_text(json.dumps(data))
    before = snapshot(tmp_path)
    assert porenet_main(["resume", str(out), "--max-steps", "12", "--quiet"]) == 2
    assert "has changed" in one_error_line(capsys.readouterr().err)
    assert snapshot(tmp_path) == before
    argv = ["resume", str(out), "--max-steps", "12", "--quiet", "--allow-changed-curve"]
    assert porenet_main(argv) == 0
    prov = json.loads((out / "provenance.json").read_text())
    (change,) = prov["curve_changes"]
    assert change["previous_sha256"] == prov["curve_sha256"] != change["curve_sha256"]
    capsys.readouterr()
    # the changed curve is now the recorded one: a plain resume accepts it
    assert porenet_main(["resume", str(out), "--max-steps", "14", "--quiet"]) == 0


def test_relative_curve_path_is_resolved_against_the_run_folder(tmp_path, capsys, monkeypatch):
    out, curve = _run_with_curve(tmp_path, capsys)
    text = (out / "config.toml").read_text()
    assert f'curve = "{curve}"' in text  # recorded absolute
    shutil.move(curve, out / "curve.json")
    (out / "config.toml").write_text(text.replace(str(curve), "curve.json"))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert porenet_main(["resume", str(out), "--max-steps", "12", "--quiet", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == 12


# -- locks and orphans ----------------------------------------------------------------------
def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_a_locked_folder_is_refused_and_a_killed_holder_does_not_block(sweep_copy, capsys):
    folder = run_dir(sweep_copy)
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time\nfrom porenet.io import run_lock\n"
            f"with run_lock({str(folder)!r}):\n    print('held', flush=True)\n    time.sleep(600)\n",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        assert porenet_main(["resume", str(folder), "--quiet"]) == 2
        assert f"in use by process {holder.pid}" in one_error_line(capsys.readouterr().err)
    finally:
        holder.kill()  # kill -9: the lock file stays, the kernel drops the lock
        holder.wait()
    assert (folder / ".porenet.lock").exists()
    assert porenet_main(["resume", str(folder), "--max-steps", "12", "--quiet"]) == 0
    assert not (folder / ".porenet.lock").exists()


def test_orphaned_temporary_files_are_removed_on_the_next_start(sweep_copy, capsys):
    folder = run_dir(sweep_copy)
    dead = _dead_pid()
    orphans = [
        folder / f".checkpoint.npz.{dead}.0badcafe.tmp",
        folder / f".summary.json.{dead}.1234abcd.tmp",
    ]
    for f in orphans:
        f.write_bytes(b"half a file")
    alive = folder / f".summary.json.{os.getppid()}.feedf00d.tmp"  # a live writer's: kept
    alive.write_bytes(b"in progress")
    assert porenet_main(["resume", str(folder), "--max-steps", "12", "--quiet"]) == 0
    assert not any(f.exists() for f in orphans)
    assert alive.exists()


# -- signals ----------------------------------------------------------------------------------
def test_second_ctrl_c_while_the_final_files_are_written_is_held_back(tmp_path, monkeypatch):
    from porenet import runner

    real_finish = runner.finish

    def finish_with_ctrl_c(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGINT)  # a second Ctrl-C during the stop
        return real_finish(*args, **kwargs)

    class CtrlC:
        def __call__(self, sim, diag):
            if sim.state.step == 6:
                raise KeyboardInterrupt

        def close(self):
            pass

    monkeypatch.setattr(runner, "finish", finish_with_ctrl_c)
    from porenet.params import SimulationConfig

    cfg = SimulationConfig().with_overrides(
        {"network.nx": 8, "network.ny": 8, "run.max_steps": 10, "run.checkpoint_every": 4}
    )
    summary = runner.start_run(cfg, tmp_path / "r", progress=CtrlC())
    assert summary["status"] == "interrupted" and summary["steps"] == 6
    assert json.loads((tmp_path / "r" / "summary.json").read_text())["steps"] == 6


def test_a_stop_request_swallowed_where_it_landed_still_stops_the_run(tmp_path):
    """SIGTERM during a step stops the run at the step's end even where a KeyboardInterrupt
    raised by the signal handler would have been dropped (here: a callback that swallows it,
    as Python does in a numba/llvmlite ctypes callback or a ``__del__``)."""
    from porenet import runner
    from porenet.params import SimulationConfig

    class SwallowingCallback:
        def __call__(self, sim, diag):
            if sim.state.step == 6:
                try:
                    os.kill(os.getpid(), signal.SIGTERM)
                    time.sleep(0.05)  # the handler runs here
                except KeyboardInterrupt:
                    pass

        def close(self):
            pass

    cfg = SimulationConfig().with_overrides(
        {"network.nx": 8, "network.ny": 8, "run.max_steps": 10, "run.checkpoint_every": 4}
    )
    summary = runner.start_run(cfg, tmp_path / "r", progress=SwallowingCallback())
    assert summary["status"] == "interrupted" and summary["steps"] == 6


def test_stop_requests_flag_first_and_raise_on_a_later_repeat(monkeypatch):
    """The first Ctrl-C/SIGTERM only sets the flag, a duplicate at once too, a later repeat
    raises; the handler from before is put back. (Ctrl-C is set to the default action first:
    the suite may run with it ignored.)"""
    from porenet import runner

    old = signal.signal(signal.SIGINT, signal.SIG_DFL)  # a handler stop_requests replaces
    try:
        _flag_then_raise(runner, monkeypatch)
    finally:
        signal.signal(signal.SIGINT, old)


def _flag_then_raise(runner, monkeypatch) -> None:
    monkeypatch.setattr(runner, "REPEAT_STOPS_AT_ONCE", 1e9)  # every repeat is "at once"
    with runner.stop_requests() as request:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.01)
        assert request.pending
        os.kill(os.getpid(), signal.SIGINT)  # a duplicate at once: still only the flag
        time.sleep(0.01)
        monkeypatch.setattr(runner, "REPEAT_STOPS_AT_ONCE", 0.0)
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)  # a later repeat: at once
            time.sleep(0.05)
    assert signal.getsignal(signal.SIGINT) is signal.SIG_DFL  # restored


def test_stop_requests_leave_an_ignored_ctrl_c_ignored():
    from porenet import runner

    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with runner.stop_requests() as request:
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)
            assert not request.pending
    finally:
        signal.signal(signal.SIGINT, old)


def test_a_stop_request_after_the_last_steps_check_still_stops_the_run(tmp_path, monkeypatch):
    """SIGTERM that lands after the last step's check (here in the steady-state test that
    ends the loop) makes the run "interrupted", not a finished one: a sweep then stops."""
    from porenet import runner, simulation
    from porenet.params import SimulationConfig

    steady = simulation.Simulation.is_steady

    def is_steady_with_sigterm(self):
        if self.state.step == self.config.run.max_steps:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.01)
        return steady.fget(self)

    monkeypatch.setattr(simulation.Simulation, "is_steady", property(is_steady_with_sigterm))
    cfg = SimulationConfig().with_overrides(
        {"network.nx": 8, "network.ny": 8, "run.max_steps": 7, "run.checkpoint_every": 4}
    )
    summary = runner.start_run(cfg, tmp_path / "r")
    assert summary["status"] == "interrupted" and summary["steps"] == 7


def test_an_ignored_ctrl_c_does_not_stop_a_run_while_files_are_written(tmp_path):
    """With Ctrl-C ignored, a SIGINT during a checkpoint is ignored too (the held-back
    signals of file writes used to catch it and stop the run)."""
    from porenet import runner
    from porenet.params import SimulationConfig

    real = runner.write_checkpoint

    def checkpoint_with_ctrl_c(sim, out):
        os.kill(os.getpid(), signal.SIGINT)
        real(sim, out)

    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        runner.write_checkpoint = checkpoint_with_ctrl_c
        cfg = SimulationConfig().with_overrides(
            {"network.nx": 8, "network.ny": 8, "run.max_steps": 9, "run.checkpoint_every": 4}
        )
        summary = runner.start_run(cfg, tmp_path / "r")
    finally:
        runner.write_checkpoint = real
        signal.signal(signal.SIGINT, old)
    assert summary["status"] == "step cap" and summary["steps"] == 9


def test_sigterm_while_the_simulation_is_set_up_stops_before_anything_is_written(
    tmp_path, monkeypatch
):
    """SIGTERM while the network and the first flow solve are set up (kernels compiling, where
    a raised KeyboardInterrupt can be dropped; here swallowed on purpose): start_run stops
    once the set-up is done, and no folder is created."""
    from porenet import runner
    from porenet.params import SimulationConfig

    real = runner.Simulation

    def set_up_with_sigterm(*args, **kwargs):
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)
        except KeyboardInterrupt:
            pass
        return real(*args, **kwargs)

    monkeypatch.setattr(runner, "Simulation", set_up_with_sigterm)
    cfg = SimulationConfig().with_overrides({"network.nx": 8, "network.ny": 8})
    with pytest.raises(KeyboardInterrupt):
        runner.start_run(cfg, tmp_path / "r")
    assert not (tmp_path / "r").exists()


def test_ctrl_c_during_start_up_leaves_a_resumable_folder(tmp_path, monkeypatch, capsys):
    from porenet import runner

    real = runner.write_checkpoint

    def ctrl_c_then_write(sim, out):
        os.kill(os.getpid(), signal.SIGINT)
        real(sim, out)

    monkeypatch.setattr(runner, "write_checkpoint", ctrl_c_then_write)
    # Ctrl-C as in a terminal (the suite may run with it ignored, as from a script in the
    # background, and then it rightly does nothing)
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        out = tmp_path / "r"
        assert porenet_main(["run", *TINY, "--out", str(out), "--quiet"]) == 130
    finally:
        signal.signal(signal.SIGINT, old)
    err = capsys.readouterr().err
    assert err.strip() == "interrupted" and "Traceback" not in err
    assert {"config.toml", "provenance.json", "checkpoint.npz"} <= {p.name for p in out.iterdir()}
    monkeypatch.setattr(runner, "write_checkpoint", real)
    assert porenet_main(["resume", str(out), "--quiet", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == 10


def _cli(*argv: str, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "porenet", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ),
        **kw,
    )


LONG = [
    "--grains",
    "8",
    "--seed",
    "3",
    "--set",
    "run.checkpoint_every=5",
    "--set",
    "run.steady_tol=1e-12",
    "--quiet",
]


def _wait_for(path: Path, timeout: float = 60.0) -> None:
    t0 = time.monotonic()
    while not path.exists():
        assert time.monotonic() - t0 < timeout, f"{path} never appeared"
        time.sleep(0.02)


def test_sigterm_stops_like_ctrl_c(tmp_path):
    out = tmp_path / "r"
    proc = _cli("run", *LONG, "--max-steps", "100000", "--out", str(out))
    _wait_for(out / "checkpoint.npz")
    # wait for a later checkpoint, so the run is stepping (the first steps may compile kernels)
    first = (out / "checkpoint.npz").stat().st_mtime_ns
    t0 = time.monotonic()
    while (out / "checkpoint.npz").stat().st_mtime_ns == first:
        assert time.monotonic() - t0 < 120, "the run wrote no second checkpoint"
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and 0 < summary["steps"] < 100000


# -- kill -9 at random moments, then resume: bit for bit ---------------------------------------
def _same_result(a: Path, b: Path) -> None:
    fa, fb = np.load(a / "state_final.npz"), np.load(b / "state_final.npz")
    for key in ("positions", "velocities", "step", "time"):
        np.testing.assert_array_equal(fa[key], fb[key])
    assert (a / "timeseries.csv").read_bytes() == (b / "timeseries.csv").read_bytes()
    sa = json.loads((a / "summary.json").read_text())
    sb = json.loads((b / "summary.json").read_text())
    for key in ("status", "steps", "time", "kappa_macro", "touching_pairs"):
        assert sa[key] == sb[key], key


STEPS = "400"


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ref") / "r"
    proc = _cli("run", *LONG, "--max-steps", STEPS, "--out", str(out))
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    return out


def _kill_at_random(proc: subprocess.Popen, rng: random.Random, upto: float) -> None:
    time.sleep(rng.uniform(0.0, upto))
    proc.kill()  # SIGKILL, by its PID
    proc.communicate(timeout=60)


@pytest.mark.parametrize("trial", [0, 1, 2])
def test_kill_9_of_run_and_of_resume_then_resume_is_bit_identical(trial, reference_run, tmp_path):
    rng = random.Random(1234 + trial)
    out = tmp_path / "r"
    _kill_at_random(_cli("run", *LONG, "--max-steps", STEPS, "--out", str(out)), rng, 2.5)
    if not (out / "checkpoint.npz").exists():  # killed during start-up: start again
        proc = _cli("run", *LONG, "--max-steps", STEPS, "--out", str(out))
        _kill_at_random(proc, rng, 2.0)
    if (out / "checkpoint.npz").exists():
        _kill_at_random(_cli("resume", str(out), "--quiet"), rng, 2.0)
        # a killed resume leaves no summary that show or sweep would trust
        if (out / "summary.json").exists():
            from porenet.runner import load_summary

            assert load_summary(out)["steps"] == int(STEPS)
        proc = _cli("resume", str(out), "--quiet")
    else:
        proc = _cli("run", *LONG, "--max-steps", STEPS, "--out", str(out))
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    _same_result(reference_run, out)
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]  # no orphans, no lock


@pytest.mark.parametrize(
    "edit, key",
    [
        (("seed = 3", "seed = 4"), "network.seed"),
        (("porosity = 0.71", "porosity = 0.72"), "the box"),
        (("diameter = 3e-05", "diameter = 4e-05"), "grains.diameter"),
    ],
)
def test_checkpoints_without_a_stored_config_are_checked_by_geometry_and_seed(
    edit, key, sweep_copy, capsys
):
    """Folders written before checkpoints carried their configuration."""
    from porenet.io import read_npz, write_npz_atomic
    from porenet.runner import CHECKPOINT_CONFIG

    folder = run_dir(sweep_copy)
    arrays = read_npz(folder / "checkpoint.npz")
    del arrays[CHECKPOINT_CONFIG]
    write_npz_atomic(folder / "checkpoint.npz", **arrays)
    text = (folder / "config.toml").read_text()
    (folder / "config.toml").write_text(text.replace(*edit))
    assert porenet_main(["resume", str(folder), "--quiet"]) == 2
    assert key in one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize(
    "how",
    [
        pytest.param((signal.SIGINT, signal.SIG_DFL, True), id="ctrl-c to the group"),
        # a sweep started by a script in the background has Ctrl-C ignored: SIGTERM to the
        # parent alone must still stop the workers (it once killed only the parent, and the
        # workers, sent SIGINT, which they ignore, went on computing)
        pytest.param((signal.SIGTERM, signal.SIG_IGN, False), id="sigterm to the parent"),
    ],
)
def test_an_interrupted_parallel_sweep_starts_no_queued_run(tmp_path, how):
    """Ctrl-C (SIGINT to the whole process group) during `porenet sweep --jobs 2`: the two
    running runs end interrupted and the runs waiting in the workers' queue never start (they
    used to start after the interrupt and keep the workers computing).

    The runs must not end by themselves first: under the stop rule an 8×8 layer stops dead
    (steady-state measure exactly 0) after 1400–4300 steps, a few seconds, so a tiny
    ``steady_tol`` did not prevent it, and a queued run then started legitimately before the
    interrupt (the third folder this test once found in CI). A steady-state window longer
    than the step cap does: the measure stays undefined.

    The sweep starts with Ctrl-C set explicitly (a test suite launched in the background by
    a script inherits SIGINT ignored, and a process that starts so rightly keeps ignoring
    it)."""
    sig, sigint, to_group = how
    out = tmp_path / "s"
    proc = _cli(
        "sweep", "--grains", "8", "--set", "run.checkpoint_every=5", "--set",
        "run.steady_window=1000000", "--porosity", "0.6,0.65,0.7", "--realizations", "2",
        "--jobs", "2", "--max-steps", "100000", "--out", str(out), start_new_session=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, sigint),
    )  # fmt: skip
    try:
        t0 = time.monotonic()
        while len(list(out.glob("*/seed_*/checkpoint.npz"))) < 2:
            assert time.monotonic() - t0 < 120, "the two first runs never checkpointed"
            time.sleep(0.05)
        time.sleep(1.0)  # both are stepping
        if to_group:
            os.killpg(proc.pid, sig)
        else:
            proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # no sweep left computing if the test fails
    assert proc.returncode == 130, err
    folders = sorted(out.glob("*/seed_*"))
    assert len(folders) == 2, [str(f) for f in folders]
    for f in folders:
        assert json.loads((f / "summary.json").read_text())["status"] == "interrupted"


def test_an_interrupted_serial_sweep_starts_no_further_run(tmp_path):
    """Ctrl-C during `porenet sweep` (one job): the running run ends interrupted, the sweep
    stops with exit code 130 and the runs after it never start (they used to start one after
    the other, each needing its own Ctrl-C). The steady-state window longer than the step cap
    keeps the run from ending by itself (see the parallel test above)."""
    out = tmp_path / "s"
    proc = _cli(
        "sweep", "--grains", "8", "--set", "run.checkpoint_every=5", "--set",
        "run.steady_window=1000000", "--porosity", "0.6,0.65", "--realizations", "1",
        "--max-steps", "100000", "--out", str(out), start_new_session=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    checkpoint = out / "phi_0.600" / "seed_0001" / "checkpoint.npz"
    try:
        _wait_for(checkpoint, 120)
        first = checkpoint.stat().st_mtime_ns
        t0 = time.monotonic()
        while checkpoint.stat().st_mtime_ns == first:  # the run is stepping
            assert time.monotonic() - t0 < 120, "the run wrote no second checkpoint"
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # no sweep left computing if the test fails
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    folders = sorted(out.glob("*/seed_*"))
    assert [f.parent.name for f in folders] == ["phi_0.600"], [str(f) for f in folders]
    assert json.loads((folders[0] / "summary.json").read_text())["status"] == "interrupted"


def _sweep_of_two(tmp_path):
    from porenet.params import SimulationConfig
    from porenet.sweep import tasks_for

    cfg = SimulationConfig().with_overrides(
        {"network.nx": 8, "network.ny": 8, "run.max_steps": 7, "run.checkpoint_every": 4}
    )
    return cfg, tasks_for(tmp_path / "s", [0.6, 0.65], 1)


def test_nested_stop_requests_share_one_request():
    from porenet import runner

    with runner.stop_requests() as outer:
        handler = signal.getsignal(signal.SIGTERM)
        with runner.stop_requests() as inner:
            assert inner is outer
        assert signal.getsignal(signal.SIGTERM) is handler  # the inner block put nothing back
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.01)
        assert outer.pending


def test_a_stop_at_a_runs_set_up_in_a_serial_sweep_starts_no_further_run(tmp_path, monkeypatch):
    """SIGTERM while a sweep's first run is set up (swallowed where it landed, as in a kernel
    compiling): the run leaves nothing, the sweep stops, the second run never starts."""
    from porenet import runner, sweep

    real = runner.Simulation

    def set_up_with_sigterm(*args, **kwargs):
        with contextlib.suppress(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)
        return real(*args, **kwargs)

    monkeypatch.setattr(runner, "Simulation", set_up_with_sigterm)
    cfg, tasks = _sweep_of_two(tmp_path)
    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(cfg, tasks, jobs=1, stream=None)
    assert not list((tmp_path / "s").glob("*/seed_*"))


def test_a_stop_while_a_runs_final_files_are_written_stops_the_sweep(tmp_path, monkeypatch):
    """SIGTERM while the first run's final files are written is held back: that run is
    complete (step cap), and the sweep stops after it instead of starting the second."""
    from porenet import runner, sweep

    real = runner.finish

    def finish_with_sigterm(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        return real(*args, **kwargs)

    monkeypatch.setattr(runner, "finish", finish_with_sigterm)
    cfg, tasks = _sweep_of_two(tmp_path)
    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(cfg, tasks, jobs=1, stream=None)
    (folder,) = (tmp_path / "s").glob("*/seed_*")
    assert json.loads((folder / "summary.json").read_text())["status"] == "step cap"


class _TwoRanks:
    """A stand-in for a two-rank communicator: the other rank's part of the exchange given."""

    def __init__(self, other):
        self.other, self.gathered = other, 0

    def Get_rank(self):
        return 0

    def Get_size(self):
        return 2

    def allgather(self, mine):
        self.gathered += 1
        return [mine, self.other]


def test_a_run_refused_on_another_mpi_rank_is_raised_on_every_rank(tmp_path, monkeypatch):
    from porenet import sweep
    from porenet.errors import InputError

    monkeypatch.setattr(sweep, "_until_interrupted", lambda config, tasks: ([{"ok": 1}], False))
    comm = _TwoRanks((([], False), ("InputError", "a refused run")))
    with pytest.raises(InputError, match="MPI rank 1: a refused run"):
        sweep._on_ranks(comm, *_sweep_of_two(tmp_path))
    comm = _TwoRanks((([{"ok": 2}], True), None))  # stopped on the other rank
    with pytest.raises(KeyboardInterrupt):
        sweep._on_ranks(comm, *_sweep_of_two(tmp_path))
    comm = _TwoRanks((([{"ok": 2}], False), None))
    assert sweep._on_ranks(comm, *_sweep_of_two(tmp_path)) == [{"ok": 1}, {"ok": 2}]


def test_a_run_refused_on_this_mpi_rank_still_reaches_the_exchange(tmp_path, monkeypatch):
    """A rank whose run is refused takes part in the exchange before it raises (it used to
    raise at once, and the other ranks waited there for ever)."""
    from porenet import sweep
    from porenet.errors import InputError

    def refuse(config, tasks):
        raise InputError("a refused run")

    monkeypatch.setattr(sweep, "_until_interrupted", refuse)
    comm = _TwoRanks((([], False), None))
    with pytest.raises(InputError, match="^a refused run$"):
        sweep._on_ranks(comm, *_sweep_of_two(tmp_path))
    assert comm.gathered == 1


def test_an_idle_pool_worker_notes_a_stop_and_starts_no_task(tmp_path, monkeypatch):
    """Between runs a worker's SIGTERM or Ctrl-C only sets its flag (a KeyboardInterrupt in
    the pool's worker loop killed the worker and broke the pool); its next task is refused."""
    from porenet import sweep

    monkeypatch.setattr(sweep._WorkerStop, "refusing", False)
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1)}
    try:
        sweep._worker_signals(sigint_ignored=True)
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN  # ignored stays ignored
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.01)
        assert sweep._WorkerStop.refusing
        cfg, (task, _) = _sweep_of_two(tmp_path)
        assert sweep._run_task_args((cfg, task))[1]["status"] == "not started"
        assert not task.folder.exists()
    finally:
        for s, h in before.items():
            signal.signal(s, h)


def test_nested_stop_requests_share_one_request_when_sigterm_is_ignored():
    from porenet import runner

    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with runner.stop_requests() as outer:
            with runner.stop_requests() as inner:
                assert inner is outer
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.01)
            assert outer.pending
    finally:
        for s, h in before.items():
            signal.signal(s, h)


def test_an_mpi_rank_waits_in_the_exchange_with_its_stop_handlers_in_place(tmp_path, monkeypatch):
    """A rank that has done its share waits in the exchange for the others; a SIGTERM to every
    rank then (a batch system's) must only set the flag, not kill it."""
    from porenet import sweep

    class Exchange(_TwoRanks):
        def allgather(self, mine):
            self.handler = signal.getsignal(signal.SIGTERM)
            return super().allgather(mine)

    monkeypatch.setattr(sweep, "_until_interrupted", lambda config, tasks: ([], False))
    comm = Exchange((([], False), None))
    assert sweep._on_ranks(comm, *_sweep_of_two(tmp_path)) == []
    assert hasattr(comm.handler, "stop_request")


POOL_SCRIPT = """
import os, signal, sys, time
from pathlib import Path
from concurrent.futures.process import BrokenProcessPool
from porenet import sweep
from porenet.errors import InputError
from porenet.runner import stop_requests

log = Path(sys.argv[1])

def log_start(task):
    with log.open("a") as f:
        f.write(f"{task.seed} {os.getpid()}\\n")

def started():
    return [line.split() for line in log.read_text().splitlines()]

def run_until_stopped(each_tenth_of_a_second=lambda: None):  # 60 s, unless stopped
    with stop_requests() as request:
        for _ in range(600):
            each_tenth_of_a_second()
            time.sleep(0.1)
            if request.pending:
                return {"status": "interrupted"}
    return {"status": "step cap"}

RUN_TASK

sweep.run_task = run_task
tasks = [sweep.SweepTask(0.6, s, log.parent / f"t{s}") for s in range(1, 7)]
t0 = time.monotonic()
try:
    sweep._in_pool(None, tasks, 2, lambda task, summary: None)
except EXPECTED as exc:
    print(f"{time.monotonic() - t0:.1f} {exc}")
"""


def _pool_with_stand_in_runs(tmp_path, run_task: str, expected: str):
    """A pool of two workers (``_in_pool``) over six tasks whose run is the stand-in
    ``run_task`` (source text), in a process of its own: the seconds until ``expected`` was
    raised, its message, and the (seed, pid) of every task that started."""
    log = tmp_path / "starts.log"
    script = tmp_path / "pool.py"
    script.write_text(POOL_SCRIPT.replace("RUN_TASK", run_task).replace("EXPECTED", expected))
    done = subprocess.run(
        [sys.executable, str(script), str(log)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0 and done.stdout, done.stderr
    seconds, message = done.stdout.strip().split(" ", 1)
    return float(seconds), message, [line.split() for line in log.read_text().splitlines()]


REFUSED_ONCE_THE_OTHER_RUNS = """
def run_task(config, task):  # seed 1 is refused once seed 2 runs
    log_start(task)
    if task.seed == 1:
        while len(started()) < 2:
            time.sleep(0.01)
        (log.parent / "refused").touch()
        raise InputError("refused")
    seen = []

    def stop_the_parent_a_second_after_the_refusal():  # the parent then waits for this run
        if not seen and (log.parent / "refused").exists():
            seen.append(time.monotonic())
        if len(seen) == 1 and time.monotonic() - seen[0] > 1.0:
            os.kill(os.getppid(), signal.SIGTERM)
            seen.append(None)

    return run_until_stopped(stop_the_parent_a_second_after_the_refusal)
"""


def test_a_refused_run_in_a_pool_starts_no_queued_run_and_a_stop_still_reaches_the_workers(
    tmp_path,
):
    """A run refused in `sweep --jobs 2`: the runs queued to the workers never start (they
    used to, up to jobs + 1 of them), and a SIGTERM to the parent while the run under way
    ends is forwarded to the workers (it used to wait for that run's end, hours)."""
    seconds, message, starts = _pool_with_stand_in_runs(
        tmp_path, REFUSED_ONCE_THE_OTHER_RUNS, "InputError"
    )
    assert message == "refused" and seconds < 30
    assert sorted(seed for seed, _ in starts) == ["1", "2"]


CRASHES_ONCE_THE_OTHER_RUNS = """
def run_task(config, task):  # seed 1 crashes once seed 2 runs
    log_start(task)
    if task.seed == 1:
        while len(started()) < 2:
            time.sleep(0.01)
        os._exit(1)  # as a segmentation fault or the out-of-memory killer would
    return run_until_stopped()
"""


def test_a_crashed_pool_worker_ends_the_sweep_and_no_worker_is_left(tmp_path):
    """A worker that dies (a crash, the out-of-memory killer) breaks the pool: the sweep ends
    with that error, the other worker's run stops and the worker exits (with Python 3.12 the
    pool used to wait for it for ever: its SIGTERM only stops runs)."""
    seconds, _, starts = _pool_with_stand_in_runs(
        tmp_path, CRASHES_ONCE_THE_OTHER_RUNS, "BrokenProcessPool"
    )
    assert seconds < 30
    for pid in {int(pid) for _, pid in starts}:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
