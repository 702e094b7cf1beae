# The two commands of the README's Quickstart: `make run` and `make test`.
VENV := .venv/bin
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup run demo test lint typecheck pytest bench

setup:
	@bash scripts/setup.sh

run: setup
	@bash scripts/run.sh

demo: setup
	$(VENV)/python -m prefrl_nb.demo

lint: setup
	$(VENV)/ruff check prefrl_nb tests bench examples

typecheck: setup
	$(VENV)/mypy

# Two workers: most tests use one core at a time (the notebooks run in lockstep). The
# longest tests come first (tests/conftest.py) and each worker takes the next test when it
# is free, so the long ones are shared out between the workers.
PYTEST_WORKERS ?= 2

pytest: setup
	$(VENV)/python -m pytest tests -n $(PYTEST_WORKERS) --dist load --maxschedchunk 1 $(PYTEST_ARGS)

test: lint typecheck pytest

bench: setup
	$(VENV)/python -m bench.run_all
