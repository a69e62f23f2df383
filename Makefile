# Two commands a user needs:  make run  (set up + main job)   make test  (set up + tests)
PY      ?= python3
VENV    ?= .venv
VPY     := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
OUT     ?= out
# DDS stays on this host. ROS_DOMAIN_ID: the caller's if set; else `geonn-ros run` and the test
# session each lease a free one (domain_coordinator) and hold it while they run.
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST

.PHONY: setup run test test-unit bench bench-robust clean

setup: $(STAMP)

$(STAMP): setup.py setup.cfg package.xml
	$(PY) -m venv $(VENV)
	$(VPY) -m pip install -q -U pip
	$(VPY) -m pip install -q -e '.[ros,test,fast,live]'
	$(VPY) -m compileall -q geonn_ros msg_adapters   # bytecode, as pip writes it for a non-editable install
	$(VENV)/bin/geonn-ros compile     # every kernel into numba's cache, once: node processes only load them
	touch $(STAMP)

# The main job: the paper scenario as a ROS graph (leader, plant, 3 agents, recorder; lockstep),
# checked by re-running the controllers on the recording, and the paper's figures drawn from it.
# bench/main_job.py runs these steps, each timed, and checks every output (run = sim = report):
#   geonn-ros run --config config/paper.yaml --duration 30 --record out/paper.mcap --overwrite --json \
#                 --log-dir out/logs > out/run.json   (it compiles first if the kernel cache went cold)
#   geonn-ros verify out/paper.mcap
#   geonn-ros report out/paper.mcap --out out/report --json > out/report.json
#   geonn-ros sim --config config/paper.yaml --duration 30 --json --quiet > out/sim.json
#   geonn-ros sim --config config/robust.yaml --duration 30 --json --quiet > out/sim_robust.json
DURATION ?= 30
run: $(STAMP)
	$(VPY) bench/main_job.py --out $(OUT) --duration $(DURATION) --venv $(VENV)
	@echo "metrics: $(OUT)/run.json (graph), $(OUT)/sim.json (in-process), $(OUT)/sim_robust.json (nn.variant robust); figures: $(OUT)/report/; timings: $(OUT)/timings.json"
	@cat $(OUT)/run.json

# The tests that start no graph run on two workers (pytest-xdist, one per core of this machine;
# XDIST= runs them in one process), then the graph tests on two workers too, a module per worker
# (--dist loadfile), each worker in a ROS domain it leases for itself (test/conftest.py): about 9 min
# instead of about 16 one at a time (GRAPH_XDIST= runs them one at a time; docs/DESIGN.md section 10).
# A ROS_DOMAIN_ID of the caller's is one domain for every graph: they then run one at a time in it.
# Both parts run whatever the first one's outcome; --durations=15: each part's slowest tests.
# PYTHONDONTWRITEBYTECODE (set on some machines, this one among them): unset for the tests, so each
# pytest worker reads the test modules' rewritten bytecode from test/__pycache__ rather than
# rewriting their asserts again (~5 s per worker and session here), and no process recompiles a module.
XDIST ?= -n 2 --dist loadgroup
GRAPH_XDIST ?= $(if $(ROS_DOMAIN_ID),,-n 2 --dist loadfile)
PYTEST := PYTHONDONTWRITEBYTECODE= $(VPY) -m pytest
test: $(STAMP)
	$(PYTEST) -q $(XDIST) --durations=15 -m "not graph" test; unit=$$?; \
	$(PYTEST) -q $(GRAPH_XDIST) --durations=15 -m graph test; graph=$$?; \
	echo "make test: tests without a graph exit $$unit, graph tests exit $$graph"; \
	[ $$unit -eq 0 ] && [ $$graph -eq 0 ]

# The fast subset (604 tests, 69 s on two workers here on 2026-12-18 at c999758; 600 in 71-75 s at bdd5a83):
# no node processes, no DDS, no paper-length runs (markers: pytest.ini).
test-unit: $(STAMP)
	$(PYTEST) -q $(XDIST) -m "not graph and not slow" test

bench: $(STAMP)
	$(VPY) bench/bench_core.py
	$(VPY) bench/paper_table.py

# The full stress table: every config/stress case (the dt_* files once) x adaptive, robust, paper, pd, oracle
# x dt 1, 5, 10 ms x seeds 0-4, 30 s = 1200 runs, batched (geonn_ros.batch; --no-batch: one simulate() each).
# Measured here on 2026-12-17 (2 vCPUs, load about 1): ROBUST_JOBS=2, 5 min 51 s wall, 689 s CPU
# (bench/results/robust_full.md). ROBUST_JOBS=1 on a busy machine: one core, about the 689 s CPU (not timed).
ROBUST_JOBS ?= 2
bench-robust: $(STAMP)
	mkdir -p $(OUT)
	$(VPY) bench/bench_robust.py --seeds 0 1 2 3 4 --dt 0.001 0.005 0.01 --jobs $(ROBUST_JOBS) \
		--json $(OUT)/bench_robust.json --plot $(OUT)/bench_robust.png

clean:
	rm -rf $(VENV) $(OUT) build install log
