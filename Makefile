# fleshforge: one target per stage; the logic lives in Python (pipelines.cli).
SHELL := bash
.SHELLFLAGS := -eu -o pipefail -c
.DEFAULT_GOAL := help
MAKEFLAGS += --no-builtin-rules

PY      ?= python3
SCENE   ?= shoulder
WORKERS ?= 2
OUT     ?= out
SUDO    := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
FF      := $(PY) -m pipelines

.PHONY: help install test convergence demo charts mesh weights dataset dynamics validate bench clean

# Stage charts the report embeds: file targets, redrawn only when their producer changes.
CHARTS := out/fem/qs_time_vs_accuracy.png out/springs/error_vs_cost.png out/fem/stability_dynamics.png \
          out/qnn/error_vs_time.png out/fem/stability.json

help:  ## list targets
	@grep -E '^[a-z]+:.*## ' $(MAKEFILE_LIST) | sed 's/:.*## /\t/'

install:  ## Debian tetgen (and headless chromium, which checks the report's player) + the Python package and its dependencies
	{ command -v tetgen && command -v chromium; } >/dev/null || { $(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq tetgen chromium; }
	# torch first, pinned: 2.13.0 is the CPU wheel on disk; anny only for its CC0 data (its torch code is never imported)
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q --no-deps anny==0.6.2
	$(PY) -m pip install -q -e '.[test,bench,export]'

test:  ## unit tests, then the solver-convergence check
	$(PY) -m pytest -q -p no:cacheprovider
	$(MAKE) --no-print-directory convergence

convergence:  ## Newton convergence on reference problems against the budget in bench/convergence_budget.json
	$(PY) -m fem.convergence

mesh:  ## surface -> tetgen -> out/<scene>/mesh.{npz,vtu} + quality report
	$(FF) mesh --scene $(SCENE) --out $(OUT)

weights:  ## Laplace-propagated weights + bone pins
	$(FF) weights --scene $(SCENE) --out $(OUT)

dataset:  ## quasistatic training pairs (HDF5), regenerating only what is stale
	$(FF) dataset --scene $(SCENE) --out $(OUT) --workers $(WORKERS)

dynamics:  ## backward-Euler sequences with contact
	$(FF) dynamics --scene $(SCENE) --out $(OUT) --workers $(WORKERS)

validate:  ## check every dataset file: schema, shapes, finiteness, convergence flags
	$(FF) validate --scene $(SCENE) --out $(OUT)

demo: charts  ## the main job on the default scene, end to end
	$(FF) demo --scene $(SCENE) --out $(OUT) --workers $(WORKERS)

charts: $(CHARTS)  ## the stage charts (quick sweeps), redrawn when their code changes

out/fem/qs_time_vs_accuracy.png: bench/quasistatic_chart.py
	$(PY) bench/quasistatic_chart.py --quick

out/springs/error_vs_cost.png: bench/springs.py springs/plots.py
	$(PY) bench/springs.py --quick

out/fem/stability_dynamics.png: bench/dynamics.py
	$(PY) bench/dynamics.py --quick --stability

out/qnn/error_vs_time.png: bench/qnn.py
	$(PY) bench/qnn.py --quick

out/fem/stability.json: bench/stability.py
	$(PY) bench/stability.py

bench:  ## every benchmark, JSON last line each
	for b in bench/*.py; do echo "== $$b"; $(PY) $$b; done

clean:
	rm -rf $(OUT)
