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

# The tests that assert on wall-clock timing (marker realtime) run in one process at the
# normal priority; the rest run beside them on TEST_WORKERS processes at nice 19, on the CPU
# time the timing tests leave. The rest's output is printed live, the timing tests' after it.
TEST_WORKERS ?= 2
test: $(STAMP)
	@tmp=$$(mktemp -d); trap 'kill $$rt 2>/dev/null; rm -rf "$$tmp"' INT TERM; \
	$(BIN)/python -m pytest -q -p no:xdist -m realtime --basetemp "$$tmp/realtime" \
		> "$$tmp/realtime.log" 2>&1 & rt=$$!; \
	nice -n 19 $(BIN)/python -m pytest -q -n $(TEST_WORKERS) -m 'not realtime' \
		--basetemp "$$tmp/rest"; rest=$$?; \
	wait $$rt; realtime=$$?; \
	echo "--- the realtime tests (pytest -m realtime):"; cat "$$tmp/realtime.log"; \
	rm -rf "$$tmp"; test $$rest -eq 0 && test $$realtime -eq 0

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python -m benchmarks

results: $(STAMP)
	$(BIN)/python -m benchmarks --write docs/results.md

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache .hypothesis
