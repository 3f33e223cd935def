# The two user-facing targets: `make demo` (the main job) and `make test`.
# Both create the local virtual environment .venv on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test test-timing test-faults fault-study lint venv clean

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
	$(MAKE) --no-print-directory test-timing

# the live fault tests that assert realtime timing (marked timing_live, deselected above): on a
# shared 2-core host one of them fails in about one run in six for the host's sake (README,
# "Which run where"), so the failed ones run once more, in a new session on new graphs; a test
# must then pass. A session is stopped (SIGINT) after TIMING_LIMIT_S: it takes about 55 s, and
# a graph that hangs (Fast DDS after a kill -9, seen once) must not hang the suite
TIMING_LIMIT_S ?= 240
TIMING := timeout --signal=INT --kill-after=30 $(TIMING_LIMIT_S) $(BIN)/python -m pytest -q \
	-m timing_live
test-timing: $(STAMP)
	$(TIMING) tests/test_ros_faults_live.py || { \
		echo "test-timing: running the failed timing_live tests once more, on new graphs"; \
		$(TIMING) --last-failed tests/test_ros_faults_live.py; }

# every live fault test in one session, without a second chance
test-faults: $(STAMP)
	$(BIN)/python -m pytest -q -m faults_live tests/test_ros_faults_live.py

# every --inject case but disk-full in one realtime MPC run (about 30 s); the figures go to out/fault-study.txt
FAULT_STUDY := --inject kill-controller@1 --inject kill-observer@4.5 \
	--inject stop-controller-200ms@8 --inject garbage-commands@9.2 \
	--inject garbage-measurements@10.7 --inject garbage-references@12.2 \
	--inject sensor-nan@13.7 --inject solver-trouble@14.9 --inject bad-parameters@16.2 \
	--inject retune@17.2

fault-study: $(STAMP)
	mkdir -p out
	$(BIN)/flexmpc run --mode realtime --duration 19.5 --step 0.1 $(FAULT_STUDY) \
		--bag out/fault-study.mcap > out/fault-study.txt; s=$$?; cat out/fault-study.txt; exit $$s

lint: $(STAMP)
	$(BIN)/ruff check flexmpc_ros tests

clean:
	rm -rf $(VENV) out build *.egg-info
