# Everything a fresh machine needs: `make demo` and `make test` install first.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed

# torch's OpenMP threads spin while waiting; on a 2-core machine shared with a database and workers
# that makes training steps several times slower. Passive waiting costs nothing measurable alone.
export OMP_WAIT_POLICY ?= PASSIVE

.PHONY: install test demo bench bench-all clean

install: $(STAMP)

$(STAMP): pyproject.toml services/web/package-lock.json
	@bash scripts/system-deps.sh
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip wheel setuptools
	$(BIN)/pip install -q -e '.[dev]'
	npm ci --prefix services/web --no-audit --no-fund --loglevel=error
	@touch $(STAMP)

# Two pytest workers, one test file each at a time (its module fixtures, a running stack, stay in one process):
# most files wait on subprocesses, a database or a browser, so two fill two cores. TEST_JOBS=0 runs in one process.
TEST_JOBS ?= 2
test: install
	bash scripts/services.sh
	$(BIN)/python -m pytest -q -p no:cacheprovider -n $(TEST_JOBS) --dist loadfile --no-loadscope-reorder

demo: install
	$(BIN)/reeflift demo

# Quick benchmarks (minutes); each prints its figures next to a reference measured in the same run.
bench: install
	bash scripts/services.sh
	$(BIN)/python bench/raycast.py
	$(BIN)/python bench/synth.py
	$(BIN)/python bench/api.py

# The long ones: the standard synthetic survey (about 12 minutes to generate once) and CPU training budgets.
STANDARD ?= var/bench/standard
$(STANDARD)/mesh.ply:
	$(BIN)/reeflift synth --preset standard --seed 0 --out $(STANDARD)

bench-all: bench $(STANDARD)/mesh.ply
	$(BIN)/python bench/synth.py --skip-small --standard $(STANDARD)
	$(BIN)/python bench/accuracy.py --survey $(STANDARD)
	$(BIN)/python bench/lift.py $(STANDARD)
	$(BIN)/python bench/jobs.py --standard $(STANDARD)
	$(BIN)/python bench/detector.py
	$(BIN)/python bench/fpointnet.py

clean:
	rm -rf var build *.egg-info
