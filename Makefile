# Every target sets up its own .venv on a fresh machine: torch==2.13.0 (a CPU wheel) first, so that
# nothing pulls a multi-GB CUDA build, then the project with its test extras (which include the
# bring-your-own-env extra `envs`: pettingzoo, mpe2, vmas; and `experiments`: rliable).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: install test test-slow test-shipped lint demo benchmark clean

$(STAMP): setup.py
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

test: $(STAMP) lint
	$(PY) -m pytest -q

test-slow: $(STAMP)
	$(PY) -m pytest -q -m "slow or not slow"

# Every shipped attack run re-evaluated (the slow suite takes the malicious one of each defence).
test-shipped: $(STAMP)
	$(PY) -m pytest -q -m slow tests/test_shipped_models.py --all-shipped

demo: $(STAMP)
	$(PY) -m sb3_advcomm.demo --out demo --baselines

benchmark: $(STAMP)
	$(PY) benchmarks/env_throughput.py
	$(PY) benchmarks/train_throughput.py
	$(PY) benchmarks/vmas_throughput.py

clean:
	rm -rf $(VENV) demo .pytest_cache .ruff_cache build *.egg-info
