# Entry points for a fresh machine. `make test` is what CI runs (.ci/run).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python

.PHONY: run batch test bench system-deps clean

SCENARIO ?= paper_4_circle
# tests/system/test_mavproxy.py's MAVProxy, without its dependencies (pyproject.toml's test extra says why).
MAVPROXY := MAVProxy>=1.8.75,<1.9

# `make run` needs only the product; `make test` adds the test extra and MAVProxy on top.
$(VENV)/.installed-run: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e .
	touch $@

$(VENV)/.installed: $(VENV)/.installed-run Makefile
	$(PY) -m pip install -q -e '.[test]'
	$(PY) -m pip install -q --no-deps '$(MAVPROXY)'
	touch $@

# tshark decodes the pcap files our recorder writes and dumpcap captures live flights on lo (tests
# assert on both). dumpcap comes with wireshark-common; the preseed keeps it non-setuid, no prompt.
system-deps:
	@command -v tshark >/dev/null 2>&1 && command -v dumpcap >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "installing tshark and dumpcap (Debian packages tshark, wireshark-common)"; \
	    echo "wireshark-common wireshark-common/install-setuid boolean false" | debconf-set-selections; \
	    DEBIAN_FRONTEND=noninteractive apt-get update -qq && \
	    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends tshark wireshark-common >/dev/null; \
	  else echo "tshark/dumpcap missing: run 'sudo make system-deps' (apt-get install tshark)"; exit 1; fi; }

# The main job: the paper's 4-UAV formation, simulated vehicles + ground station over real UDP.
run: $(VENV)/.installed-run
	$(VENV)/bin/formation run $(SCENARIO)

batch: $(VENV)/.installed-run
	$(VENV)/bin/formation batch $(SCENARIO)

test: $(VENV)/.installed system-deps
	$(PY) -m pytest -q

# Every benchmark against its baseline, ~4 minutes (tools/bench/suite.py; `formation bench --help`).
bench: $(VENV)/.installed-run
	$(VENV)/bin/formation bench

clean:
	rm -rf $(VENV) .pytest_cache
