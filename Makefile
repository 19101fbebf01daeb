# Two commands on a fresh machine: `make run` and `make test`.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: run test test-slow bench clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip==25.3
	$(PY) -m pip install -q -c constraints.txt -e '.[dev]'
	touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/rewardrisk reproduce bandit --quick --jobs 2

test: $(STAMP)
	$(PY) -m pytest -n 2 -q

test-slow: $(STAMP)
	$(PY) -m pytest -n 2 -q -m slow

# Benchmarks against SB3 / sb3-contrib (docs/benchmarks.md); installs the `bench` extra first.
bench: $(STAMP)
	$(PY) -m pip install -q -c constraints.txt -e '.[dev,bench]'
	cd benchmarks && ../$(PY) throughput.py --env bandit --out ../results/bench
	cd benchmarks && ../$(PY) sample_efficiency.py --jobs 2 --out ../results/bench
	cd benchmarks && ../$(PY) rejax_peer.py

clean:
	rm -rf $(VENV) build src/*.egg-info .pytest_cache .hypothesis
