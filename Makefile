# Two commands on a fresh machine: `make run` and `make test`.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: run lint gl test test-slow docs mutate mutate-continue bench clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip==25.3
	$(PY) -m pip install -q -c constraints.txt -e '.[all,dev,docs]'
	touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/rewardrisk reproduce bandit --quick

# The formatter, the linter and the type checker (configured in pyproject.toml), then the suite.
lint: $(STAMP)
	$(VENV)/bin/ruff format --check --quiet .
	$(VENV)/bin/ruff check --quiet .
	$(VENV)/bin/mypy

# The robots' pictures render offscreen through EGL (MuJoCo; PyBullet needs none): Debian's mesa, installed if missing.
gl: $(STAMP)
	ldconfig -p | grep -q 'libEGL.so.1' || (apt-get update -qq && apt-get install -y -qq libegl1 libgl1-mesa-dri >/dev/null)

test: lint gl
	$(PY) -m pytest -n 2 -q

# The slow checks; the report's browser test needs Chromium (Debian's package), installed here if missing.
test-slow: $(STAMP)
	command -v chromium >/dev/null || (apt-get update -qq && apt-get install -y -qq chromium >/dev/null)
	$(PY) -m pytest -n 2 -q -m slow

# The API reference site (mkdocs.yml) into site/, built strictly: a warning is an error.
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --site-dir site

# Mutation testing of the mathematics and RL modules (docs/mutation.md). XLA programs are cached on
# disk across mutants, keyed by the program itself, so only programs a mutant changes compile again;
# they compile as the default suite's do (tests/conftest.py's FAST_COMPILE). `mutate` starts afresh;
# `mutate-continue` goes on with mutants/, or in a fresh clone with tests/mutation_record.json's
# verdicts (scripts/mutation_record.py). Both keep the verdicts in that record at the end.
MUTATE_CACHE := results/mutmut-jax-cache
MUTMUT := JAX_COMPILATION_CACHE_DIR=$(CURDIR)/$(MUTATE_CACHE) JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0 \
  JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES=0 \
  XLA_FLAGS="--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false" \
  $(VENV)/bin/mutmut run --max-children 2
MUTATE_AND_RECORD := $(MUTMUT) > results/mutmut-run.log 2>&1; code=$$?; $(PY) scripts/mutation_record.py save; \
  [ $$code = 0 ] && $(PY) scripts/mutation_score.py
mutate: $(STAMP)
	$(PY) -m pip install -q -c constraints.txt -e '.[all,dev,mutate]'
	rm -rf mutants $(MUTATE_CACHE) && mkdir -p results
	$(MUTATE_AND_RECORD)

mutate-continue: $(STAMP)
	$(PY) -m pip install -q -c constraints.txt -e '.[all,dev,mutate]'
	mkdir -p results && ([ -d mutants ] || $(PY) scripts/mutation_record.py restore)
	$(MUTATE_AND_RECORD)

# Benchmarks against SB3 / sb3-contrib and rejax (docs/benchmarks.md); installs the `bench` extra first.
bench: $(STAMP)
	$(PY) -m pip install -q -c constraints.txt -e '.[all,dev,bench]'
	cd benchmarks && ../$(PY) throughput.py --env bandit --out ../results/bench
	cd benchmarks && ../$(PY) sample_efficiency.py --jobs 2 --out ../results/bench
	cd benchmarks && ../$(PY) rejax_peer.py --one-core --out ../results/bench
	cd benchmarks && ../$(PY) rejax_peer.py --out ../results/bench
	cd benchmarks && ../$(PY) update_costs.py --out ../results/bench
	cd benchmarks && ../$(PY) quantile_cost.py --out ../results/bench
	cd benchmarks && ../$(PY) speedups.py --out ../results/bench
	cd benchmarks && ../$(PY) sb3_adapter.py --out ../results/bench
	cd benchmarks && ../$(PY) brax_robots.py --out ../results/bench
	cd benchmarks && ../$(PY) robot_learner.py --out ../results/bench
	cd benchmarks && ../$(PY) shuffle_robots.py --out ../results/bench
	cd benchmarks && ../$(PY) suites_peer.py --out ../results/bench
	cd benchmarks && ../$(PY) cluster_scaling.py nodes --out ../results/bench
	cd benchmarks && ../$(PY) cluster_scaling.py robots --out ../results/bench

clean:
	rm -rf $(VENV) build dist site src/*.egg-info .pytest_cache .hypothesis .mypy_cache .ruff_cache mutants
