# femseg — every target bootstraps the environment first (scripts/bootstrap.sh: a Python >= 3.12
# that really runs, a .venv, `pip install -e '.[test]'`); re-running is fast when nothing changed.
VENV    := .venv
PY      := $(VENV)/bin/python
MPIRUN  := $(VENV)/bin/mpirun
STAMP   := $(VENV)/.femseg-installed
NP      ?= 2
OUT     ?= runs
PYTEST_FLAGS ?= -q -p no:cacheprovider
export OMP_NUM_THREADS = 1
export OPENBLAS_NUM_THREADS = 1
export MPLBACKEND = Agg

.PHONY: all bootstrap test test-serial test-mpi demo demos bench clean

all: test

bootstrap: $(STAMP)

$(STAMP): pyproject.toml scripts/bootstrap.sh
	bash scripts/bootstrap.sh

## make test: the suite serially, then on $(NP) MPI ranks; prints both summaries, fails if either fails.
test: bootstrap
	@status=0; \
	echo "== femseg tests: serial =="; \
	$(PY) -m pytest $(PYTEST_FLAGS) tests || status=1; \
	echo "== femseg tests: $(NP) MPI ranks =="; \
	bash scripts/mpi_pytest.sh $(NP) $(PYTEST_FLAGS) tests || status=1; \
	exit $$status

test-serial: bootstrap
	$(PY) -m pytest $(PYTEST_FLAGS) tests

test-mpi: bootstrap
	bash scripts/mpi_pytest.sh $(NP) $(PYTEST_FLAGS) tests

## make demo: the main job — the 50-species log-normal bounded heap (fig. 3.3/3.4) on $(NP) ranks.
demo: bootstrap
	$(MPIRUN) -n $(NP) $(PY) -m femseg run demos/heap_lognormal.toml --out $(OUT)/heap_lognormal --overwrite
	@echo "outputs: $(OUT)/heap_lognormal (summary.json, *.csv, *.png, ParaView fields)"

## make bench: the benchmarks behind BENCHMARKS.md (slow; not part of the tests).
bench: bootstrap
	bash benchmarks/run_all.sh

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache
