# Entry points. Every target that needs the environment runs scripts/setup.sh first
# (idempotent; a few seconds when nothing changed) and then runs inside scripts/in_env.sh.
SHELL := /bin/bash

IN_ENV := scripts/in_env.sh
# Every module of both Python packages is checked by mypy, the node layer included.
MYPY_PATHS := ros2_ws/src/intersection_sim/intersection_sim ros2_ws/src/tmaml_planner/tmaml_planner
MYPY_ARGS :=
DEMO_ARGS ?=

.PHONY: setup test lint demo bench clean distclean

setup:
	bash scripts/setup.sh

lint: setup
	$(IN_ENV) ruff check .
	$(IN_ENV) mypy $(MYPY_ARGS) $(MYPY_PATHS)

test: lint
	$(IN_ENV) python -m pytest

demo: setup
	$(IN_ENV) python scripts/demo.py $(DEMO_ARGS)

bench: setup
	$(IN_ENV) python scripts/bench.py
	$(IN_ENV) python scripts/bench_batched.py
	$(IN_ENV) python scripts/bench_bags.py
	$(IN_ENV) python scripts/bench_train.py

# Build outputs and caches; `distclean` also removes the virtual environment.
clean:
	rm -rf ros2_ws/build ros2_ws/install ros2_ws/log .pytest_cache .mypy_cache .ruff_cache
	find . -path ./.venv -prune -o -name __pycache__ -type d -prune -exec rm -rf {} +

distclean: clean
	rm -rf .venv
