# xsys_jax — everything runs inside the project's own virtual environment (.venv).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
OUT ?= results
RUNS ?= runs
GRID ?= experiments/sweep.toml
SWEEP_OUT ?= $(RUNS)/sweep

.PHONY: demo test test-all sweep ablation bench predictor install clean help

help:
	@echo "make demo      - set up, then run the main job at a CPU-sized scale (runs/demo, not tracked by git)"
	@echo "make test      - set up, then run the default test suite"
	@echo "make test-all  - the test suite including slow tests"
	@echo "make bench     - the learner's speed (results/bench/*-<cpu|gpu>.json): per-step floor, slots/s against"
	@echo "                 parallel episodes (baseline and policy scheduler), one C-PPO round split into rollout,"
	@echo "                 update and validation, and whole training runs (samples/s, compile and round times)"
	@echo "make sweep     - C-PPO hyperparameter grid (experiments/sweep.toml -> runs/sweep; on a GPU:"
	@echo "                 make sweep GRID=experiments/sweep-paper.toml SWEEP_OUT=runs/sweep-paper)"
	@echo "make ablation  - C-PPO, its ablations and peers at a CPU size (runs/ablation-cpu)"
	@echo "make predictor - retrain the shipped predictor checkpoint"

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(PY) -m xsys_jax demo --out $(RUNS)/demo

test: $(STAMP)
	@$(PY) -m pytest -q -n 2 --dist loadfile; rc=$$?; if [ $$rc -eq 5 ]; then echo 'no tests collected'; exit 0; fi; exit $$rc

test-all: $(STAMP)
	$(PY) -m pytest -q -m '' -n 2 --dist loadfile

bench: $(STAMP)
	$(PY) experiments/bench.py --out $(OUT)/bench

sweep: $(STAMP)
	$(PY) experiments/sweep.py $(GRID) --out $(SWEEP_OUT)

ablation: $(STAMP)
	$(PY) experiments/ablation.py --out $(RUNS)/ablation-cpu

predictor: $(STAMP)
	$(PY) -m xsys_jax train-predictor --scale cpu --out $(OUT)/predictor --checkpoint xsys_jax/data/predictor.npz

clean:
	rm -rf $(VENV) build *.egg-info
