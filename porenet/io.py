"""Run folders, states and checkpoints on disk.

A run folder holds everything needed to reproduce it from the folder alone:

``config.toml``       the resolved configuration (all defaults filled in)
``provenance.json``   versions, seed, command line, permeability-curve file and its SHA-256
``checkpoint.npz``    the last checkpoint (atomically replaced; ``porenet resume`` reads it)
``state_final.npz``   the final state: ``positions`` (N×2, m), ``diameter`` (m), ``box`` (Lx, Ly; m)
``timeseries.csv``    one row per step: time, dt, κ_macro/κ0, mean speed, contacts, measure
``summary.json``      the run's one-object summary (also what ``--json`` prints)

Every file is written to a temporary name in the same folder and renamed, so an interrupted
write never leaves a half-written file behind.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import platform
import secrets
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

from porenet.errors import InputError


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w") -> Iterator[IO]:
    """Open a temporary file beside ``path`` for writing; on success fsync it and rename it
    onto ``path``; on any failure remove it, leaving a previous ``path`` untouched.

    The file is created with mode 0o666 so the umask decides its permissions (``mkstemp``
    would force 0600). This is the project's one implementation of atomic writes.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.parent / f".{target.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        text = {} if "b" in mode else {"encoding": "utf-8"}
        with os.fdopen(fd, mode, **text) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_text_atomic(path: str | Path, text: str) -> Path:
    with atomic_open(path, "w") as fh:
        fh.write(text)
    return Path(path)


def write_json_atomic(path: str | Path, data: Any) -> Path:
    return write_text_atomic(path, json.dumps(data, indent=2, default=_jsonable) + "\n")


def write_npz_atomic(path: str | Path, **arrays: Any) -> Path:
    with atomic_open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return Path(path)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def read_npz(path: str | Path) -> dict[str, np.ndarray]:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"file {str(p)!r} does not exist")
    try:
        with np.load(p, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise InputError(f"file {str(p)!r} is not a readable NPZ archive: {exc}") from None


def sha256_of(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def git_commit(start: str | Path | None = None) -> str:
    """The commit of the source tree (``unknown`` outside a git checkout)."""
    import subprocess

    here = Path(start or __file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
        return out + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def versions() -> dict[str, str]:
    """Versions of the interpreter and the numerical libraries this run used."""
    out = {"python": platform.python_version(), "numpy": np.__version__}
    import scipy

    out["scipy"] = scipy.__version__
    try:
        from petsc4py import PETSc

        out["petsc"] = ".".join(str(v) for v in PETSc.Sys.getVersion())
    except ImportError:
        out["petsc"] = "not installed"
    from porenet import __version__

    out["porenet"] = __version__
    return out


def provenance(extra: dict[str, Any] | None = None) -> dict[str, Any]:
    data = {
        "commit": git_commit(),
        "versions": versions(),
        "argv": sys.argv,
        "platform": platform.platform(),
    }
    if extra:
        data.update(extra)
    return data
