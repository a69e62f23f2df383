# Two commands a user needs:  make run  (set up + main job)   make test  (set up + tests)
PY      ?= python3
VENV    ?= .venv
VPY     := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
OUT     ?= out
# DDS stays on this host; every run gets its own domain unless the caller chose one.
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export ROS_DOMAIN_ID ?= $(shell echo $$(( $$$$ % 90 + 10 )))

.PHONY: setup run test bench clean

setup: $(STAMP)

$(STAMP): setup.py setup.cfg package.xml
	$(PY) -m venv $(VENV)
	$(VPY) -m pip install -q -U pip
	$(VPY) -m pip install -q -e '.[ros,test,fast]'
	touch $(STAMP)

run: $(STAMP)
	mkdir -p $(OUT)
	$(VENV)/bin/geonn-ros sim --config config/paper.yaml --controller nn --json > $(OUT)/paper_nn.json
	cat $(OUT)/paper_nn.json

test: $(STAMP)
	$(VPY) -m pytest -q test

bench: $(STAMP)
	$(VPY) bench/bench_core.py

clean:
	rm -rf $(VENV) $(OUT) build install log
