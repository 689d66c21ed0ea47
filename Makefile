# make demo: set up .venv, identify the arm's dynamics on the emulated drives, run the paper's comparison.
# make test: set up .venv and run the tests.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
MODEL := configs/arm6/identified.json

.PHONY: demo test identify clean

$(BIN)/hil: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(BIN)/hil

$(MODEL): $(BIN)/hil configs/arm6/arm6.urdf configs/arm6/drives.toml
	$(BIN)/hil identify --out $(MODEL)

identify: $(MODEL)

demo: $(MODEL)
	$(BIN)/hil compare

test: $(BIN)/hil
	$(BIN)/pytest -q

clean:
	rm -rf $(VENV) logs
