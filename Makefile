# make demo: set up .venv, identify the arm's dynamics on the emulated drives, run the paper's comparison.
# make test: set up .venv, check the code (ruff lint + format, mypy), run the tests.
# make fuzz: the fuzz tests at their full count, 100 000 generated inputs per property (hours: 5-40
# inputs/s per property were measured on the shared 2-core machine; HIL_FUZZ_EXAMPLES=N for fewer).
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
MODEL := configs/arm6/identified.json

.PHONY: demo test lint fuzz clean

$(BIN)/hil: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
# compile the numba kernels once (later processes load them from __pycache__)
	$(BIN)/python -c "import controller.kernels, drive_emulator.emulator, transport.scaling"
	touch $(BIN)/hil

# The paper's order: identify the arm first (rewrites the shipped model file), then compare.
demo: $(BIN)/hil
	$(BIN)/hil identify --out $(MODEL)
	$(BIN)/hil compare

lint: $(BIN)/hil
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

test: lint
	$(BIN)/pytest -q

fuzz: $(BIN)/hil
	HIL_HYPOTHESIS_PROFILE=fuzz $(BIN)/pytest -q tests/test_fuzz_*.py --hypothesis-show-statistics

clean:
	rm -rf $(VENV) logs
