# busmap: one target per stage, files as targets; plus demo, test, bench.
# `make demo` and `make test` set up the virtual environment themselves (idempotent);
# `make test` also installs the system tools the tests need (tests/setup_tools.py).

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
BUSMAP := $(VENV)/bin/busmap
STAMP  := $(VENV)/.installed
# qemu, busybox-static, can-utils, iproute2, node/npm + tests/mcap_js, the VM's kernel
TOOLS  := .cache/tools.stamp
TOOLS_INPUTS := tests/setup_tools.py tests/vm/vm.py \
	$(wildcard tests/mcap_js/package.json tests/mcap_js/package-lock.json)
OUT    := out

SAMPLE := recordings/sample/recording.mcap
DEMO   := $(OUT)/demo

.PHONY: all demo test test-long test-nightly bench venv tools sample clean help

help:
	@echo "make demo   - run the pipeline on the sample recording"
	@echo "make test   - run all tests (installs qemu, can-utils, node, ... when missing)"
	@echo "make test-long - the long checks: the same claims on longer drives and more seeds"
	@echo "make test-nightly - the property tests of degenerate input, 10x the examples, new ones each run"
	@echo "make tools  - only check/install the system tools the tests need"
	@echo "make bench  - run the benchmarks (results in bench/results/)"
	@echo "make fastsim RECORDING=REC OUT=DIR - the identified bus as a FASTSim-3 vehicle, run in FASTSim-3"
	@echo "make sample - regenerate the sample recording (busmap synth)"
	@echo "make vm-run CMD='...' - run a command in the test VM (kernel with vcan0, vcan1)"

venv: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV) || { rm -rf $(VENV); \
	  echo "cannot create $(VENV) with $(PYTHON) -m venv: install python3-venv (Debian)"; exit 1; }
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[test]'
	@# FASTSim-3 (the fastsim extra, busmap fastsim) requires polars ~= 1.4 against busmap's
	@# pinned polars 2; it imports polars only for its dataframe helpers, which busmap fastsim
	@# does not call: itself and plotly pinned, without dependencies (the rest are busmap's)
	$(PY) -m pip install --quiet -c constraints.txt --no-deps fastsim plotly
	touch $@

# Only what is missing is installed (apt-get, through sudo when not root); rerun when the
# script, the VM tool or tests/mcap_js's package files change, or with `make tools`.
$(TOOLS): $(TOOLS_INPUTS)
	$(PYTHON) tests/setup_tools.py
	@mkdir -p $(@D) && touch $@

tools:
	$(PYTHON) tests/setup_tools.py
	@mkdir -p $(dir $(TOOLS)) && touch $(TOOLS)

# --- stages ------------------------------------------------------------------------------
# make maps RECORDING=path.mcap [OUT=dir]: the identification stages (docs/identification.md)
# into the run folder $(OUT), each a file target. A stage depends on its inputs and on the
# stamp of the pipeline.toml sections it reads ($(OUT)/.settings/<stage>.json, rewritten
# only when they change), so changing one setting reruns only what depends on it.
RECORDING ?= $(SAMPLE)
# DEM=dir: SRTM tiles for the road stage (without: the GPS altitude)
DEM ?=
SET := $(OUT)/.settings

.PHONY: maps decode FORCE
FORCE:

$(SET)/%.json: FORCE | $(STAMP)
	@$(PY) -m identification.run stamp $* $@

$(OUT)/decoded/summary.json: $(RECORDING) dbc/j1939.dbc $(SET)/decode.json | $(STAMP)
	$(BUSMAP) decode $(RECORDING) -o $(OUT)/decoded --quiet

$(OUT)/aligned.parquet: $(OUT)/decoded/summary.json $(SET)/align.json
	$(BUSMAP) align $(OUT)/decoded -o $@ --quiet

$(OUT)/points/points.json: $(OUT)/aligned.parquet $(SET)/points.json
	$(BUSMAP) points $(OUT)/aligned.parquet -o $(OUT)/points --quiet

$(OUT)/outliers/outliers.json: $(OUT)/points/points.json $(SET)/outliers.json
	$(BUSMAP) outliers $(OUT)/points -o $(OUT)/outliers

$(OUT)/torque/torque.json: $(OUT)/aligned.parquet $(SET)/torque.json
	$(BUSMAP) torque $(OUT)/aligned.parquet -o $(OUT)/torque

$(OUT)/fuelmap/fuelmap.json: $(OUT)/outliers/outliers.json $(OUT)/torque/torque.json $(SET)/fuelmap.json
	$(BUSMAP) fuelmap $(OUT)/outliers --torque $(OUT)/torque -o $(OUT)/fuelmap

$(OUT)/driveline/driveline.json: $(OUT)/aligned.parquet $(SET)/driveline.json
	$(BUSMAP) driveline $(OUT)/aligned.parquet -o $(OUT)/driveline

# with DEM=dir the converter's force balance takes the DEM grade (else the VDS pitch, instrumented)
$(OUT)/converter/converter.json: $(OUT)/aligned.parquet $(OUT)/driveline/driveline.json $(SET)/converter.json
	$(BUSMAP) converter $(OUT)/aligned.parquet --driveline $(OUT)/driveline \
	  $(if $(DEM),--dem $(DEM) $(if $(filter %.mcap,$(RECORDING)),--recording $(RECORDING))) \
	  -o $(OUT)/converter

$(OUT)/maps/maps.json: $(OUT)/fuelmap/fuelmap.json $(OUT)/torque/torque.json \
		$(OUT)/converter/converter.json $(OUT)/driveline/driveline.json $(OUT)/aligned.parquet \
		$(SET)/maps.json
	$(BUSMAP) maps $(OUT)

# road writes $(OUT)/road.parquet beside its folder; roadload sets bus.toml's road load
$(OUT)/road/road.json: $(OUT)/aligned.parquet $(SET)/road.json
	$(BUSMAP) road $(OUT)/aligned.parquet $(if $(DEM),--dem $(DEM)) \
	  $(if $(filter %.mcap,$(RECORDING)),--recording $(RECORDING)) -o $(OUT)/road --quiet

$(OUT)/roadload/roadload.json: $(OUT)/maps/maps.json $(OUT)/road/road.json $(OUT)/aligned.parquet \
		$(SET)/roadload.json
	$(BUSMAP) roadload $(OUT)

$(OUT)/fuelmodel/fuelmodel.json: $(OUT)/aligned.parquet $(OUT)/road/road.json \
		$(OUT)/roadload/roadload.json $(SET)/fuelmodel.json
	$(BUSMAP) fuelmodel $(OUT)/aligned.parquet --road $(OUT)/road.parquet -o $(OUT)/fuelmodel --quiet

$(OUT)/report.html: $(OUT)/maps/maps.json $(OUT)/points/points.json $(OUT)/outliers/outliers.json \
		$(OUT)/road/road.json $(OUT)/roadload/roadload.json $(OUT)/fuelmodel/fuelmodel.json \
		$(SET)/report.json
	$(BUSMAP) report $(OUT)

decode: $(OUT)/decoded/summary.json

maps: $(OUT)/report.html
	@echo "maps:     $(OUT)/maps/ (engine.vmap, engine.vfld, converter.vtcc, CSV grids, maps.json, lookup.mat)"
	@echo "bus file: $(OUT)/bus.toml"
	@echo "report:   $(OUT)/report.html (figures: $(OUT)/run.json)"

# the recording's own trace (speed, grade, mass), driven by the identified bus (OUT/bus.toml)
$(DEMO)/trace.csv: $(DEMO)/decoded/summary.json $(DEMO)/road/road.json | $(STAMP)
	$(BUSMAP) cycle --from-recording $(DEMO)/decoded --road $(DEMO)/road.parquet -o $@

$(DEMO)/simulated.parquet: $(DEMO)/trace.csv $(wildcard $(DEMO)/bus.toml) pipeline.toml | $(STAMP)
	$(BUSMAP) simulate $(if $(wildcard $(DEMO)/bus.toml),--bus $(DEMO)/bus.toml) --cycle $(DEMO)/trace.csv -o $@

# make gap RECORDING=path.mcap [OUT=dir]: where the identified bus and the recording disagree,
# the missing effects named and added (OUT/gap_report.json, .html, OUT/bus_gap.toml)
.PHONY: gap
gap: $(OUT)/report.html
	$(BUSMAP) gap $(RECORDING) -o $(OUT)

# make fastsim RECORDING=path.mcap [OUT=dir]: the identified bus as a FASTSim-3 vehicle and the
# recorded drive as its cycle (OUT/fastsim/vehicle.yaml, cycle.csv, fastsim.json); FASTSim-3's
# fuel beside the measured and busmap simulate's (docs/fastsim.md)
.PHONY: fastsim
fastsim: $(OUT)/report.html
	$(BUSMAP) fastsim $(OUT) -o $(OUT)/fastsim

# --- demo, tests, benchmarks ------------------------------------------------------------
demo: $(STAMP)
	@$(MAKE) --no-print-directory maps RECORDING=$(SAMPLE) OUT=$(DEMO) DEM=$(dir $(SAMPLE))
	@$(MAKE) --no-print-directory $(DEMO)/simulated.parquet
	@$(PY) -c "import json,sys; from identification.decode import format_summary; print(format_summary(json.load(open(sys.argv[1]))))" $(DEMO)/decoded/summary.json
	@echo
	@echo "decoded signal tables (parquet): $(DEMO)/decoded/"
	@echo "maps (VECTO, CSV, JSON, .mat):   $(DEMO)/maps/"
	@echo "identified bus:                  $(DEMO)/bus.toml"
	@echo "report:                          $(DEMO)/report.html (figures: $(DEMO)/run.json)"
	@echo "recorded trace (speed, grade, mass): $(DEMO)/trace.csv"
	@echo "identified bus on that trace:    $(DEMO)/simulated.parquet, $(DEMO)/simulated.summary.json"
	@echo
	@$(BUSMAP) fastsim $(DEMO) -o $(DEMO)/fastsim
	@echo "the bus in FASTSim-3:            $(DEMO)/fastsim/vehicle.yaml, cycle.csv, fastsim.json"
	@echo
	@$(BUSMAP) gap $(SAMPLE) -o $(DEMO) --quiet
	@echo "gap report:                      $(DEMO)/gap_report.html, $(DEMO)/gap_report.json, $(DEMO)/bus_gap.toml"

# The suite on every core (pytest-xdist, one test file per worker at a time: tests/conftest.py),
# with the 25 slowest tests reported; then the timing tests (the VM's, replay's) alone.
# Synthetic drives several tests read are built once per code version in .cache/test-runs
# (tests/runcache.py).
PYTEST_WORKERS ?= auto
test: $(STAMP) $(TOOLS)
	$(PY) -m pytest -q -n $(PYTEST_WORKERS) --dist loadgroup --durations=25 -m "not serial"
	$(PY) -m pytest -q --durations=10 -m serial

# The long checks beside `make test`: the same claims on longer drives and more seeds
# (tests marked `long`, which `make test` leaves out).
test-long: $(STAMP) $(TOOLS)
	$(PY) -m pytest -q -n $(PYTEST_WORKERS) --dist loadgroup --durations=25 -m long --run-long

# The property tests of every stage on degenerate input (tests/test_properties.py) with the
# nightly Hypothesis profile (tests/conftest.py): ten times the examples of `make test`, new
# ones every run (not derandomized), the figures rendered.
test-nightly: $(STAMP)
	HYPOTHESIS_PROFILE=nightly $(PY) -m pytest -q --durations=10 tests/test_properties.py

bench: $(STAMP)
	$(PY) bench/run.py

sample: $(STAMP)
	$(BUSMAP) synth --no-log -o recordings/sample

# the hybrid study (pipeline.toml [simulation.study.hybrid]): DP sweep + ECMS into $(OUT)/hybrid
.PHONY: study-hybrid
study-hybrid: $(STAMP)
	$(BUSMAP) study hybrid -o $(OUT)/hybrid

# --- the test VM: a kernel with vcan under qemu (tests/vm/vm.py, docs/vm.md) --------------
# make vm-run CMD='ip -d link show vcan0'   runs CMD in the repository inside the VM, with
# vcan0 and vcan1 up; prints its output and exits with its exit code.
# (CMD goes through the environment, so any quoting inside it survives.)
.PHONY: vm-run vm-build

vm-build: $(TOOLS)
	$(PYTHON) tests/vm/vm.py build

vm-run: export VM_CMD := $(CMD)
vm-run: $(STAMP) $(TOOLS)
	@test -n "$$VM_CMD" || { echo "usage: make vm-run CMD='ip -d link show vcan0'"; exit 2; }
	@$(PYTHON) tests/vm/vm.py run -- "$$VM_CMD"

clean:
	chmod -R u+w .cache/test-runs 2>/dev/null || true
	rm -rf $(OUT) .pytest_cache .cache/test-runs
