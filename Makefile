# Two entry points on a fresh machine: `make demo` and `make test`. Both set up .venv first
# (idempotent: a stamp file records that pyproject.toml is installed).
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup demo test lint protos bench clean

$(STAMP): pyproject.toml
	bash scripts/system_deps.sh
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# The CPU build on local disk; a looser spec would pull a multi-GB CUDA build.
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[sim,dev]"
	# openpi's client, for the openpi adapter: without its numpy<2 pin (pyproject's adapters extra).
	$(PY) -m pip install --quiet --no-deps openpi-client==0.1.2
	$(PY) -m sim_worker.warmup
	touch $(STAMP)

setup: $(STAMP)

# The main job on a frozen policy with headroom: the scripted expert without its own recovery, pushed
# once per episode; the agentic policy learned by imitating the oracle in 4 DAgger rounds (about
# 4,200 decisions), then judged on 50 paired disturbance episodes against always-execute. 10-15
# minutes on 2 cores (docs/results/dagger.md); add "oracle" to --baselines for the diagnostic bound
# (about 2 minutes more).
DEMO_ARGS := --suite libero_spatial --task 1 --backend-options '{"recover": false}' \
	--train-setting disturbance --timeout failure \
	--warm-start oracle --warm-start-rounds 4 --warm-start-episodes 30 --decisions 0 \
	--eval-settings disturbance --eval-episodes 50 --baselines always-execute

demo: setup
	$(VENV)/bin/agentic-exec train $(DEMO_ARGS)

# One pytest worker per core of the 2-core target machine; a test file runs whole in one worker, so
# a module's shared fixtures (reference libraries, servers) are built once. TEST_WORKERS=0: serial.
TEST_WORKERS ?= 2

test: setup
	$(PY) scripts/gen_protos.py --check
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -ra -n $(TEST_WORKERS) --dist loadfile

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

protos: setup
	$(PY) scripts/gen_protos.py

bench: setup
	$(PY) benchmarks/bench_action_server.py
	$(PY) benchmarks/bench_steps_per_second.py
	$(PY) benchmarks/bench_supervisor.py
	$(PY) benchmarks/bench_trainer.py
	$(PY) benchmarks/bench_sim_speed.py
	$(PY) benchmarks/bench_adapters.py

clean:
	rm -rf $(VENV) runs .pytest_cache
