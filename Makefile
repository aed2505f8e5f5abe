# Everything sets itself up from nothing: a fresh clone needs only python3 (>= 3.11) and make.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# MUMPS on two cores runs far faster single-threaded (no OpenMP spin in system time).
export OMP_NUM_THREADS ?= 1

.PHONY: test test-fast test-portable lint demo bench reproduce clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[dev,cluster]'
	touch $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .

# Test files in TEST_WORKERS processes (pytest-xdist); each file stays in one process, so a module's NLP
# is built once.  TEST_WORKERS=0 runs them in this process.
TEST_WORKERS ?= 2

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile

# The fast tests alone (no real optimal-control solve): a minute or two.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile -m "not slow"

# The real-solver tests on another floating-point path: CasADi's VM instead of the compiled NLP functions.
# Run it before a submission that changes a numerical test or a solved number (docs/testing.md).
test-portable: $(STAMP)
	FE_STRATEGY_CODEGEN=0 $(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile -m slow

demo: $(STAMP)
	$(BIN)/fe-strategy track summary --plot-dir results/tracks
	$(BIN)/fe-strategy solve studies/reference.toml --workers 2
	$(BIN)/fe-strategy show results/reference.h5
	$(BIN)/fe-strategy plot results/reference.h5 -o results/figures

# The paper's sec. 4 in one run: every study of studies/paper/, then results/paper/report.md and figures/.
reproduce: $(STAMP)
	$(BIN)/fe-strategy batch studies/paper/ --workers 2

bench: $(STAMP)
	$(BIN)/python benchmarks/lap.py

clean:
	rm -rf $(VENV) build *.egg-info

# The 10-point energy sweep of issue 6 (Marrakesh, Gen2, 200 kW), serial and with 2 workers; JSON out.
.PHONY: bench-sweep
bench-sweep: $(STAMP)
	$(BIN)/python benchmarks/sweep.py

# Mutation check (issue 16): deliberate breakages of a scratch copy of the package, one at a time; each must
# make a fast test fail (docs/testing.md, "Mutation check").  MUTANTS_ARGS=--full runs the whole fast suite.
.PHONY: mutants
mutants: $(STAMP)
	$(BIN)/python tools/mutants.py $(MUTANTS_ARGS)
