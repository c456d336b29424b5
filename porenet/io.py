"""Run folders, states and checkpoints on disk.

A run folder holds everything needed to reproduce it from the folder alone:

``config.toml``       the resolved configuration (all defaults filled in)
``provenance.json``   versions, seed, command line, permeability-curve file and its SHA-256
``checkpoint.npz``    the last checkpoint (atomically replaced; ``porenet resume`` reads it)
``state_final.npz``   the final state: ``positions`` (N×2, m), ``diameter`` (m), ``box`` (Lx, Ly; m)
``timeseries.csv``    one row per step: time, dt, κ_macro/κ0, mean speed, contacts, measure
``summary.json``      the run's one-object summary (also what ``--json`` prints)
``snapshots/``        with ``run.snapshot_every`` > 0: the grains every K steps (:mod:`porenet.snapshots`)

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
    """Read every array of an NPZ file; a missing, truncated or corrupt file is an
    :class:`InputError` naming it (every member is decompressed, so a damaged one is found)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"file {str(p)!r} does not exist")
    try:
        with np.load(p, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except Exception as exc:  # BadZipFile, zlib.error, EOFError, ValueError, OSError, ...
        raise InputError(
            f"file {str(p)!r} is damaged (not a readable NPZ archive: {_why(exc)})"
        ) from None


def read_json(path: str | Path) -> Any:
    """Parse a JSON file; a missing, truncated or corrupt file is an :class:`InputError` naming it."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"file {str(p)!r} does not exist")
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except (ValueError, OSError) as exc:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise InputError(f"file {str(p)!r} is damaged (not valid JSON: {_why(exc)})") from None


def read_csv_table(path: str | Path, header: tuple[str, ...] | None = None) -> np.ndarray:
    """Read a numeric CSV table with one header line into an (rows, columns) float array.

    A missing, truncated or corrupt file (a wrong header, a short row, a field that is not a
    number) is an :class:`InputError` naming the file and the line.
    """
    import csv

    p = Path(path)
    if not p.is_file():
        raise InputError(f"file {str(p)!r} does not exist")
    try:
        with open(p, newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except (ValueError, OSError, csv.Error) as exc:
        raise InputError(
            f"file {str(p)!r} is damaged (not a readable CSV file: {_why(exc)})"
        ) from None
    if not rows or (header is not None and tuple(rows[0]) != tuple(header)):
        got = rows[0] if rows else "nothing"
        raise InputError(
            f"file {str(p)!r} is damaged: header is {got}, expected {list(header or [])}"
        )
    width = len(rows[0])
    out = np.empty((len(rows) - 1, width))
    for i, row in enumerate(rows[1:]):
        try:
            if len(row) != width:
                raise ValueError(f"{len(row)} fields, expected {width}")
            out[i] = [float(v) for v in row]
        except ValueError as exc:
            raise InputError(f"file {str(p)!r} is damaged at line {i + 2}: {_why(exc)}") from None
    return out


def _why(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 120 else text[:117] + "..."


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
            # no optional locks: a status run by every worker must not block a commit
            ["git", "--no-optional-locks", "-C", str(here), "status", "--porcelain", "-uno"],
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
        from porenet.cholesky import import_petsc  # the wheel route needs its MPI loaded first

        PETSc = import_petsc()
        out["petsc"] = ".".join(str(v) for v in PETSc.Sys.getVersion())
    except (ImportError, InputError):
        out["petsc"] = "not installed"
    from porenet import __version__
    from porenet.flow import fill_reducing_ordering_name

    out["porenet"] = __version__
    out["fill_reducing_ordering"] = fill_reducing_ordering_name()
    return out


#: the commit of the code this process loaded (at import: a run records the code it runs,
#: not the HEAD that a later checkout or commit made while a long sweep was going on)
LOADED_COMMIT = git_commit()


def provenance(extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """What a run folder records about the code and machine: ``commit`` is the code this
    process loaded (:data:`LOADED_COMMIT`, ``-dirty`` if uncommitted changes were in the tree
    then); ``head_at_start``, only when it differs, the checkout's HEAD when the run began."""
    head = git_commit()
    data = {
        "commit": LOADED_COMMIT,
        "versions": versions(),
        "argv": sys.argv,
        "platform": platform.platform(),
    }
    if head != LOADED_COMMIT:
        data["head_at_start"] = head
    if extra:
        data.update(extra)
    return data


# -- output paths -----------------------------------------------------------------------------
def _nearest_existing(p: Path) -> Path:
    """``p`` or its nearest existing ancestor; refuse a path that lies under a file."""
    q = p
    while not q.exists():
        if q.is_symlink():  # a dangling link: creating under it would fail late
            raise InputError(f"{str(q)!r} is a broken symbolic link")
        q = q.parent
    if q != p and not q.is_dir():
        raise InputError(f"{str(p)!r} lies under {str(q)!r}, which is a file, not a folder")
    return q


def _probe_writable(folder: Path, shown: Path, what: str) -> None:
    """Create and remove a probe file in ``folder`` (``os.access`` is blind to read-only mounts
    and answers yes to root everywhere); the folder's times are restored afterwards."""
    probe = folder / f".porenet-probe.{os.getpid()}.{secrets.token_hex(4)}"
    before = folder.stat()
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as exc:
        raise InputError(
            f"{what} {str(shown)!r} is not writable: cannot create files in {str(folder)!r} "
            f"({exc.strerror})"
        ) from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)
        # leave the folder as it was: the probe must not even touch its modification time
        os.utime(folder, ns=(before.st_atime_ns, before.st_mtime_ns))


def check_output_dir(path: str | Path, what: str = "--out") -> Path:
    """Refuse, before any computing, an output folder that is an existing file, lies under a
    file, or cannot be written (its nearest existing ancestor when it does not exist yet).
    Creates nothing."""
    p = Path(path)
    if str(path) == "":
        raise InputError(f"{what} must not be empty")
    if p.exists() and not p.is_dir():
        raise InputError(f"{what} {str(p)!r} is an existing file, not a folder")
    base = _nearest_existing(p)
    _probe_writable(base, p, what)
    return p


def check_output_file(path: str | Path, what: str = "--output") -> Path:
    """Refuse, before any computing, an output file that is an existing folder, lies under a
    file, or whose folder cannot be written. Creates nothing."""
    p = Path(path)
    if str(path) == "":
        raise InputError(f"{what} must not be empty")
    if p.is_dir():
        raise InputError(f"{what} {str(p)!r} is an existing folder, not a file")
    base = _nearest_existing(p.parent)
    if base == p.parent and not base.is_dir():
        raise InputError(f"{what} {str(p)!r} lies under {str(base)!r}, which is a file")
    _probe_writable(base, p, what)
    return p


# -- orphaned temporary files -----------------------------------------------------------------
def pid_alive(pid: int) -> bool:
    """Whether a process with this PID exists on this machine."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, owned by someone else
    except OverflowError:
        return False
    return True


def clean_orphans(folder: str | Path) -> list[Path]:
    """Remove the temporary files that a killed writer left in ``folder`` (``atomic_open``'s
    ``.NAME.PID.HEX.tmp`` and the output-path probes) when their PID no longer runs; return
    them."""
    removed: list[Path] = []
    folder = Path(folder)
    if not folder.is_dir():
        return removed
    for f in folder.iterdir():
        name = f.name
        if not name.startswith("."):
            continue
        parts = name.split(".")
        # ".NAME.PID.HEX.tmp" -> ['', NAME..., PID, HEX, 'tmp']; ".porenet-probe.PID.HEX"
        if name.endswith(".tmp") and len(parts) >= 5:
            pid_text = parts[-3]
        elif name.startswith(".porenet-probe.") and len(parts) == 4:
            pid_text = parts[2]
        else:
            continue
        if not pid_text.isdigit() or int(pid_text) == os.getpid() or pid_alive(int(pid_text)):
            continue
        with contextlib.suppress(FileNotFoundError, IsADirectoryError, PermissionError):
            f.unlink()
            removed.append(f)
    return removed


# -- one writer per run folder ----------------------------------------------------------------
LOCK_NAME = ".porenet.lock"
_held_locks: dict[str, list[int]] = {}  # real path of the lock file -> [fd, depth]


@contextlib.contextmanager
def run_lock(folder: str | Path) -> Iterator[None]:
    """Hold the run folder ``folder`` for this process: only one ``run``, ``resume`` or sweep
    worker writes a run folder at a time.

    The lock is an ``flock`` on ``FOLDER/.porenet.lock`` (which holds the owner's PID, for the
    message): the kernel releases it when the process exits, however it dies, so a lock left
    by a killed process never blocks the next start. Re-entrant within one process. On normal
    release the lock file is removed, so a folder shows no trace of it. Raises
    :class:`InputError` naming the PID of the process that holds the folder.
    """
    import fcntl

    folder = Path(folder)
    path = folder / LOCK_NAME
    key = os.path.realpath(path)
    if key in _held_locks:
        _held_locks[key][1] += 1
        try:
            yield
        finally:
            _held_locks[key][1] -= 1
        return
    try:
        untouched = folder.stat()
    except OSError as exc:
        raise InputError(f"run folder {str(folder)!r} cannot be locked: {exc.strerror}") from None
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as exc:
            raise InputError(
                f"run folder {str(folder)!r} cannot be locked: {exc.strerror}"
            ) from None
        held = False
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                owner = os.read(fd, 64).decode("ascii", "replace").strip() or "unknown"
                raise InputError(
                    f"run folder {str(folder)!r} is in use by process {owner} (another porenet "
                    "run, resume or sweep); wait for it to finish or stop it"
                ) from None
            held = True
            try:
                same = os.stat(path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                os.ftruncate(fd, 0)
                os.write(fd, f"{os.getpid()}\n".encode("ascii"))
                _held_locks[key] = [fd, 1]
                break
        except BaseException:  # refused, or Ctrl-C while acquiring: leave no lock file behind
            if held:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(path)
            os.close(fd)
            raise
        os.close(fd)  # the previous holder removed the file between our open and flock: retry
    locked = folder.stat().st_mtime_ns
    try:
        yield
    finally:
        del _held_locks[key]
        unchanged = folder.stat().st_mtime_ns == locked  # nothing else created or removed
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        os.close(fd)
        if unchanged:  # e.g. a refused resume: leave the folder exactly as it was
            with contextlib.suppress(OSError):
                os.utime(folder, ns=(untouched.st_atime_ns, untouched.st_mtime_ns))
