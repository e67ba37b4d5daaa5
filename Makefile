# Every target creates the virtual environment when it is missing, so both README commands work on a fresh clone.
VENV ?= .venv
PY := $(VENV)/bin/python
BIN := $(VENV)/bin

.PHONY: demo test test-fast lint gate-ci bench sweep clean

$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

demo: $(VENV)/.installed
	$(BIN)/murso-edge quantize --recipe recipes/int8.yaml

# The whole suite on every core (pytest-xdist; tests/conftest.py schedules the slow ones first), then the CI gate.
PYTEST_PARALLEL ?= -n auto --dist loadgroup

test: $(VENV)/.installed
	$(PY) -m pytest $(PYTEST_PARALLEL)
	$(MAKE) gate-ci

# The edit loop: everything but the tests marked slow (torchrun, QAT, training, quantize end to end, SIGKILL loops).
test-fast: $(VENV)/.installed
	$(PY) -m pytest $(PYTEST_PARALLEL) -m "not slow"

# The budget gate on the shipped reference model's int8 artifacts, for one Cortex-A53 and one Cortex-A9 target.
# int8.yaml's candidate (uint8 asymmetric activations, onnxruntime's PTQ default) deploys on zu3eg through
# onnxruntime; no zynq-7000 backend runs it (ncnn's int8 layers take symmetric int8), so that gate must fail (exit 1).
# The same recipe with symmetric int8 activations is the candidate ncnn deploys on zynq-7020.
gate-ci: $(VENV)/.installed
	$(BIN)/murso-edge quantize --recipe recipes/int8.yaml --set output=out/ci-int8
	$(BIN)/murso-edge gate --report out/ci-int8/report.json --target zu3eg
	$(BIN)/murso-edge gate --report out/ci-int8/report.json --target zynq-7020; test $$? -eq 1
	$(BIN)/murso-edge quantize --recipe recipes/int8.yaml --set output=out/ci-int8-sym \
	    --set stages.1.activations.dtype=int8 --set stages.1.activations.symmetric=true
	$(BIN)/murso-edge gate --report out/ci-int8-sym/report.json --target zynq-7020

lint: $(VENV)/.installed
	$(BIN)/ruff check src tests benchmarks

bench: $(VENV)/.installed
	$(PY) benchmarks/ort_latency.py --model out/int8 --checkpoint models/reference-8bins.pt

sweep: $(VENV)/.installed
	$(PY) benchmarks/ptq_sweep.py --recipe recipes/int8.yaml

clean:
	rm -rf out .pytest_cache
