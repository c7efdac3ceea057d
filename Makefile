# Top-level entry points.  `make demo` and `make test` set up everything they need.
PY := .venv/bin/python
BUILD := build

.PHONY: setup firmware hil_sim pio demo test bench clean

setup:
	@bash scripts/setup.sh

firmware: setup
	@$(MAKE) --no-print-directory -C firmware BUILD=$(CURDIR)/$(BUILD)/firmware

hil_sim: setup
	@$(MAKE) --no-print-directory -C hil_sim BUILD=$(CURDIR)/$(BUILD)/hil_sim

# `pio run` on firmware/platformio.ini, offline (firmware/pio_offline/pio.sh): both boards.
pio: setup
	@PLATFORMIO_WORKSPACE_DIR=$(CURDIR)/$(BUILD)/pio firmware/pio_offline/pio.sh run -s -d firmware -e nano -e uno

demo: firmware hil_sim
	@$(PY) scripts/demo.py --out out/demo

test: firmware hil_sim pio
	@$(PY) -m pytest -q tests

# Stage and solver timings on fixed inputs -> reports/bench.json.  The full experiments
# (minutes to hours) are `vlp eval all --out reports/`.
bench: setup
	@$(PY) scripts/bench.py

clean:
	rm -rf $(BUILD) out
