"""Sweep folders stay trustworthy: unique run names, stored options compared, one writer per
run (issue 12)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from porenet.cli import main as porenet_main
from porenet.errors import InputError
from porenet.params import load_config
from porenet.sweep import MAX_POROSITIES, parse_porosities, run_folder, tasks_for

SWEEP = ["sweep", "--grains", "6", "--realizations", "1", "--set", "run.checkpoint_every=2"]


def test_run_folder_names_are_unique_for_distinct_porosities():
    assert run_folder("o", 0.57, 1) == Path("o/phi_0.570/seed_0001")  # historical name kept
    names = {run_folder("o", p, 1) for p in (0.5701, 0.5702, 0.57, 0.570000001, 0.5704999)}
    assert len(names) == 5
    assert run_folder("o", 0.5701, 12) == Path("o/phi_0.5701/seed_0012")
    tasks = tasks_for("o", parse_porosities("0.6:0.601:0.0001"), 2)
    assert len({t.folder for t in tasks}) == len(tasks) == 22


def test_porosity_lists_refuse_non_finite_and_huge_ranges():
    for bad in ("nan", "0.6,inf", "0.6:nan:0.1", "-inf:0.8:0.1", "0.6:0.8:1e-300"):
        with pytest.raises(InputError):
            parse_porosities(bad)
    with pytest.raises(InputError, match=f"at most {MAX_POROSITIES}"):
        parse_porosities("0.6:0.8:1e-6")
    assert parse_porosities("0.6,0.6,0.7") == [0.6, 0.7]  # one folder, one run


def test_distinct_porosities_agreeing_to_three_decimals_each_run(tmp_path, capsys):
    argv = [*SWEEP, "--max-steps", "2", "--porosity", "0.7101,0.7102", "--out", str(tmp_path)]
    assert porenet_main([*argv, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["finished"] == 2
    for phi in (0.7101, 0.7102):
        assert load_config(run_folder(tmp_path, phi, 1) / "config.toml").network.porosity == phi


def test_rerun_with_other_options_is_refused_naming_the_keys(tmp_path, capsys):
    base = [*SWEEP, "--porosity", "0.6", "--out", str(tmp_path)]
    assert porenet_main([*base, "--max-steps", "2"]) == 0
    capsys.readouterr()
    folder = run_folder(tmp_path, 0.6, 1)
    stamp = (folder / "summary.json").stat().st_mtime_ns
    argv = [*base, "--max-steps", "3", "--set", "flow.pressure_drop=2"]
    assert porenet_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "run.max_steps = 2 vs 3" in err and "flow.pressure_drop = 1.0 vs 2.0" in err
    assert (folder / "summary.json").stat().st_mtime_ns == stamp
    assert porenet_main([*base, "--max-steps", "2"]) == 0  # the stored options: skipped


def test_two_concurrent_sweeps_with_different_options_never_mix_a_run(tmp_path):
    """Both start at once on one folder; every run folder ends up written by one of them only,
    its config, checkpoint and summary agreeing; a sweep that meets the other's runs stops
    with exit 2 and one line."""
    common = [
        *["sweep", "--grains", "6", "--porosity", "0.6,0.65,0.7", "--realizations", "2"],
        *[
            "--set",
            "run.checkpoint_every=2",
            "--set",
            "run.steady_tol=1e-12",
            "--out",
            str(tmp_path),
        ],
    ]
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "porenet", *common, "--max-steps", steps],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=dict(os.environ),
        )
        for steps in ("30", "31")
    ]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    for p in procs:
        p.stdout.close()
        p.stderr.close()
    for status, err in results:
        assert status in (0, 2), err
        assert "Traceback" not in err
        if status == 2:
            lines = [ln for ln in err.splitlines() if ln.startswith("error: ")]
            assert len(lines) == 1
            assert "in use by process" in lines[0] or "another configuration" in lines[0]
    assert any(status == 2 for status, _ in results)  # they cannot both write every run
    from porenet.io import read_npz
    from porenet.runner import CHECKPOINT_CONFIG, check_run_folder

    for folder in tmp_path.glob("phi_*/seed_*"):
        assert not (folder / ".porenet.lock").exists()
        if not (folder / "summary.json").exists():
            continue
        config = check_run_folder(folder)  # files whole, config agrees with the checkpoint
        summary = json.loads((folder / "summary.json").read_text())
        assert summary["steps"] == config.run.max_steps
        ran = str(read_npz(folder / "checkpoint.npz")[CHECKPOINT_CONFIG])
        assert f"max_steps = {config.run.max_steps}" in ran


def test_a_moved_curve_file_with_the_same_content_is_the_same_run(tmp_path, capsys):
    """A checkout elsewhere (the curve at another path, same SHA-256) reuses and resumes the
    runs; the new path is recorded. Another file at the new path is still refused."""
    import shutil

    from porenet.curve import default_curve_path

    old = tmp_path / "old" / "curve.json"
    old.parent.mkdir()
    shutil.copy(default_curve_path(), old)
    out = tmp_path / "runs"
    base = [*SWEEP, "--porosity", "0.6,0.7", "--out", str(out)]
    assert porenet_main([*base, "--max-steps", "2", "--curve", str(old)]) == 0
    finished = run_folder(out, 0.6, 1)
    unfinished = run_folder(out, 0.7, 1)
    (unfinished / "summary.json").unlink()  # a run stopped after its last checkpoint
    (unfinished / "state_final.npz").unlink()
    stamp = (finished / "summary.json").stat().st_mtime_ns
    started = (finished / "config.toml").stat().st_mtime_ns
    new = tmp_path / "new" / "curve.json"
    new.parent.mkdir()
    shutil.move(old, new)
    capsys.readouterr()

    assert porenet_main([*base, "--max-steps", "2", "--curve", str(new), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["finished"] == 2
    assert (finished / "summary.json").stat().st_mtime_ns == stamp  # reused, not recomputed
    assert (finished / "config.toml").stat().st_mtime_ns == started  # still the start time
    for folder in (finished, unfinished):
        assert load_config(folder / "config.toml").curve == str(new)
        prov = json.loads((folder / "provenance.json").read_text())
        (move,) = prov["curve_moves"]
        assert move == {"from": str(old), "to": str(new), "curve_sha256": prov["curve_sha256"]}
    assert json.loads((unfinished / "summary.json").read_text())["steps"] == 2

    other = tmp_path / "other.json"
    data = json.loads(new.read_text())
    data["description"] += " (edited)"
    other.write_text(json.dumps(data))
    assert porenet_main([*base, "--max-steps", "2", "--curve", str(other)]) == 2
    err = capsys.readouterr().err
    assert "another configuration" in err and f"curve = {str(new)!r} vs {str(other)!r}" in err
    assert "the requested file's SHA-256" in err and "is not the run's" in err
    # a run folder whose provenance records no curve hash cannot recognise a moved file
    prov = json.loads((finished / "provenance.json").read_text())
    prov["curve_sha256"] = None
    (finished / "provenance.json").write_text(json.dumps(prov))
    moved = tmp_path / "moved.json"
    shutil.copy(new, moved)
    assert porenet_main([*base, "--max-steps", "2", "--curve", str(moved)]) == 2
    assert "records no SHA-256 of its curve" in capsys.readouterr().err
