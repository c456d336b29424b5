# Every target sets itself up first (idempotent, fast when nothing changed).
PY       := .venv/bin/python
PYW      := .venv-wheels/bin/python
PRESET   ?= quick
PYTEST_ARGS ?=
# Keep MPI quiet and usable as root inside containers.
export OMPI_ALLOW_RUN_AS_ROOT=1
export OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
export OMPI_MCA_rmaps_base_oversubscribe=1

.PHONY: setup setup-wheels test test-wheels test-slow lint format bench report verify curve clean

setup:
	@scripts/setup.sh debian

setup-wheels:
	@scripts/setup.sh wheels

test: setup
	$(PY) -m pytest -q $(PYTEST_ARGS)

test-wheels: setup-wheels
	$(PYW) -m pytest -q $(PYTEST_ARGS)

test-slow: setup
	$(PY) -m pytest -q -m slow $(PYTEST_ARGS)

lint: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

format: setup
	$(PY) -m ruff format .
	$(PY) -m ruff check --fix .

bench: setup
	mpirun -n 2 $(PY) benchmarks/cell_solver.py
	$(PY) benchmarks/network_step.py
	$(PY) benchmarks/network_step.py --profile
	$(PY) benchmarks/pressure_floor.py
	$(PY) benchmarks/cholesky_libraries.py
	$(PY) benchmarks/pattern_cholesky.py

# The main job: the reproducibility report (PRESET=quick by default, PRESET=paper for the paper's set-up).
report: setup
	$(PY) -m verification report --preset $(PRESET)

# The cell study behind porenet/data/permeability_curve.json (long: about 25 min on 2 cores).
curve: setup
	mpirun -n 2 .venv/bin/stokes-cell gap-study --out out/cell
	mpirun -n 2 .venv/bin/stokes-cell sweep --out out/cell --levels 4 --curve porenet/data/permeability_curve.json

verify: setup
	$(PY) -m verification cell

clean:
	rm -rf .pytest_cache .ruff_cache build *.egg-info
