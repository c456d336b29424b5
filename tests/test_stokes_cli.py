"""The stokes-cell command line: JSON output, user errors (exit 2, no traceback, no file)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytest.importorskip("gmsh")
pytest.importorskip("stokes_cell._dolfinx")

from stokes_cell.cli import main  # noqa: E402


def _run(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "stokes_cell.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )


def test_solve_json(tmp_path):
    out = tmp_path / "cell.xdmf"
    p = _run("solve", "--w-over-d", "1.5", "--mesh-size", "0.5", "--json", "--xdmf", str(out))
    assert p.returncode == 0, p.stderr
    data = json.loads(p.stdout.strip().splitlines()[-1])
    for key in ("kappa_over_d2", "dofs", "iterations", "kappa", "U", "timings"):
        assert key in data
    assert 0.01 < data["kappa_over_d2"] < 0.05
    assert out.exists() and (tmp_path / "cell.h5").exists()
    assert not list(tmp_path.glob("*.tmp*"))


def test_array_text(capsys):
    assert main(["array", "--solid-fraction", "0.05", "--mesh-size", "0.6"]) == 0
    text = capsys.readouterr().out
    assert "K " in text and "kappa" in text


@pytest.mark.parametrize(
    "args, name",
    [
        (["solve", "--w-over-d", "1.0"], "w_over_d"),
        (["solve", "--w-over-d", "0.8"], "w_over_d"),
        (["solve", "--w-over-d", "1.5", "--gap", "0"], "gap"),
        (["solve", "--w-over-d", "1.5", "--gap", "0.25"], "gap"),
        (["solve", "--w-over-d", "1.5", "--mesh-size", "0"], "mesh_size"),
        (["solve", "--w-over-d", "1.5", "--mesh-size", "-0.1"], "mesh_size"),
        (["solve", "--w-over-d", "1.5", "--length-over-width", "-1"], "length_over_width"),
        (["array", "--solid-fraction", "0"], "solid_fraction"),
        (["array", "--solid-fraction", "0.6"], "solid_fraction"),
        (["array", "--solid-fraction", "0.01", "--mesh-size", "0"], "mesh_size"),
    ],
)
def test_bad_input_in_process(args, name, tmp_path, capsys):
    out = tmp_path / "f.xdmf"
    assert main([*args, "--xdmf", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and name in err and "allowed" in err
    assert list(tmp_path.iterdir()) == []


def test_bad_input_subprocess_exit_status(tmp_path):
    out = tmp_path / "f.xdmf"
    p = _run("solve", "--w-over-d", "0.9", "--xdmf", str(out), "--json", cwd=tmp_path)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr
    assert "error: w_over_d = 0.9 is out of range: allowed (1, inf)" in p.stderr
    assert p.stdout == ""
    assert list(tmp_path.iterdir()) == []
