# The two commands of the README: `make demo` and `make test`. Both set up first;
# the set-up is idempotent and takes about a second once done.
VENV ?= .venv
PY := $(VENV)/bin/python
# Open MPI refuses to start as root without --allow-run-as-root and, on 2 cores, more
# than 2 ranks without --oversubscribe; MPICH's mpirun knows neither flag. Set MPIRUN
# to use another launcher (the benchmarks read the same variable). Asked when a recipe
# runs, not when make reads this file: on a new machine the set-up installs mpirun.
OPEN_MPI = $(shell mpirun --version 2>/dev/null | grep -q "Open MPI" && echo yes)
MPIRUN ?= mpirun $(if $(OPEN_MPI),--allow-run-as-root --oversubscribe)
export OMP_NUM_THREADS ?= 1

.PHONY: setup demo test test-serial test-parallel bench clean

setup:
	@bash scripts/setup.sh

demo: setup
	$(MPIRUN) -n 2 $(PY) demos/dam_break.py

test: setup test-serial test-parallel

test-serial:
	$(PY) -m pytest -q tests

test-parallel:
	$(MPIRUN) -n 2 $(PY) -m pytest -q -p no:cacheprovider --color=no tests

bench: setup
	$(PY) bench/bench_remesh.py && $(PY) bench/bench_fluid.py

clean:
	rm -rf output bench/results .pytest_cache
