# aero-rt: two commands on a fresh machine.
#   make run   - set everything up, design the paper's bank, fly the simulated AERO
#   make test  - set everything up and run the test suite
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed

.PHONY: setup run test lint typecheck bench results clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,fast]'
	touch $(STAMP)

setup: $(STAMP)

run: $(STAMP)
	$(BIN)/aero-rt run

# The tests that assert on wall-clock timing (marker realtime) run one at a time at normal
# priority; the rest run beside them on TEST_WORKERS processes at nice 19, so they take only
# the CPU time the real-time tests leave (those hold beside a CPU hog). The rest's report is
# written to runs/test-rest.log and printed after the real-time one. The tests marked alone
# (real-time statistics) run last, on a machine the suite has left.
TEST_WORKERS ?= 2
test: $(STAMP)
	@mkdir -p runs; \
	nice -n 19 $(BIN)/python -m pytest -q -n $(TEST_WORKERS) -m 'not realtime' \
	  >runs/test-rest.log 2>&1 & rest=$$!; \
	$(BIN)/python -m pytest -q -p no:xdist -m 'realtime and not alone'; realtime=$$?; \
	wait $$rest; others=$$?; \
	echo "== the rest of the suite ($(TEST_WORKERS) processes at nice 19; runs/test-rest.log) =="; \
	cat runs/test-rest.log; \
	$(BIN)/python -m pytest -q -p no:xdist -m alone; alone=$$?; \
	test $$realtime = 0 && test $$others = 0 && test $$alone = 0

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python -m benchmarks

results: $(STAMP)
	$(BIN)/python -m benchmarks --write docs/results.md

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache .hypothesis
