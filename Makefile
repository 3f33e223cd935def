# The two user-facing targets: `make demo` (the main job) and `make test`.
# Both create the local virtual environment .venv on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test test-faults fault-study lint venv clean

# the editable install has no data files: `ament register` writes the ament index entry,
# share/flexmpc_ros and the lib/flexmpc_ros launchers into .venv (flexmpc_ros/ros/ament.py)
$(STAMP): pyproject.toml setup.py package.xml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	$(BIN)/python -m flexmpc_ros.ros.ament register $(VENV) > /dev/null
	grep -q AMENT_PREFIX_PATH $(BIN)/activate || printf '%s\n' \
		'# flexmpc_ros: the ROS 2 packages of this environment, for ros2 run / ros2 pkg' \
		'export AMENT_PREFIX_PATH="$$VIRTUAL_ENV$${AMENT_PREFIX_PATH:+:$$AMENT_PREFIX_PATH}"' \
		>> $(BIN)/activate
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/flexmpc demo --out out/demo --bags out/demo/bags

# every test once, in one session; the session is stopped (SIGINT, then SIGKILL) after
# TEST_LIMIT_S so that a graph that hangs cannot hang the suite
TEST_LIMIT_S ?= 540
test: $(STAMP)
	$(BIN)/ruff check flexmpc_ros tests
	timeout --signal=INT --kill-after=30 $(TEST_LIMIT_S) $(BIN)/python -m pytest -q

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
