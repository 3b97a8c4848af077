# Stillpoint developer entry points. Every target creates the virtualenv first.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
# optional groups installed with the package (CI adds eval,browser)
EXTRAS ?= dev
# test processes side by side (pytest-xdist): the e2e tests mostly wait on real processes
TEST_JOBS ?= 2
comma  := ,
STAMP  := $(VENV)/.installed-$(subst $(comma),-,$(EXTRAS))

.PHONY: install demo test check lint typecheck bench bench-engine bench-stress bench-e2e bench-reliability bench-cluster evaluate evaluate-full clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[$(EXTRAS)]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)  ## run the embedded demo: service + synthetic drone feed + API on 127.0.0.1:8000
	$(BIN)/stillpoint demo

test: $(STAMP)  ## run the whole test suite (TEST_JOBS pytest-xdist workers; 0: one process)
	$(BIN)/python -m pytest -n $(TEST_JOBS)

check: lint typecheck  ## what CI checks before the tests (also a pre-commit hook set)

lint: $(STAMP)  ## ruff lint and format check
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: $(STAMP)  ## mypy --strict over service, clients, bench and tests
	$(BIN)/mypy

bench: bench-engine bench-stress bench-e2e bench-reliability

bench-engine: $(STAMP)  ## engine accuracy tables + throughput (synthetic 1080p and real clip)
	$(BIN)/python -m bench.engine_bench

bench-stress: $(STAMP)  ## the seeded stress sweep (50 sky-hard 720p clips) + the real parking-lot lock share
	$(BIN)/python -m bench.stress_bench

bench-e2e: $(STAMP)  ## end-to-end over zenoh on loopback
	$(BIN)/python -m bench.e2e_bench

bench-cluster: $(STAMP)  ## worker processes: failover time and output jump over kills, capacity
	$(BIN)/python -m bench.cluster_bench

bench-reliability: $(STAMP)  ## overload, REST under load, schemathesis contract (soak: see README)
	$(BIN)/python -m bench.reliability_bench overload
	$(BIN)/python -m bench.reliability_bench rest
	$(BIN)/python -m bench.reliability_bench contract --examples 300

evaluate:  ## stillpoint evaluate --quick: Stillpoint vs vid.stab, deshake, vidstab (needs ffmpeg)
	$(MAKE) install EXTRAS=dev,eval
	$(BIN)/stillpoint evaluate --quick --out out/evaluation

evaluate-full:  ## the full evaluation (long clips, 1080p; an hour or more on 2 cores)
	$(MAKE) install EXTRAS=dev,eval
	$(BIN)/stillpoint evaluate --out out/evaluation-full

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
