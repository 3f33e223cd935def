# The two user-facing targets: `make demo` (the main job) and `make test`.
# Both create the local virtual environment .venv on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test test-faults lint venv clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/flexmpc demo --out out/demo

test: $(STAMP)
	$(BIN)/ruff check flexmpc_ros tests
	$(BIN)/python -m pytest -q

test-faults: $(STAMP)
	$(BIN)/python -m pytest -q -m faults_live tests/test_ros_faults_live.py

lint: $(STAMP)
	$(BIN)/ruff check flexmpc_ros tests

clean:
	rm -rf $(VENV) out build *.egg-info
