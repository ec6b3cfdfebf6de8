# Two entry points a fresh machine needs: `make train` and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

# The suite runs on TEST_WORKERS pytest-xdist workers: its tests mostly wait (for services,
# processes, a browser), so more workers than cores pays. The slow tests form four groups
# of about equal length (tests/conftest.py, from tests/durations.json: two take the modules
# that compute, and all four those that wait); `--dist loadgroup` runs each group on one
# worker, and the quick tests go to whichever worker is free. `make test TEST_WORKERS=0`
# runs the suite in one process.
TEST_WORKERS ?= 4

.PHONY: setup train test test-fast lint
setup: $(STAMP)

$(STAMP): pyproject.toml scripts/setup-venv.sh
	bash scripts/setup-venv.sh $(VENV)
	touch $(STAMP)

train: $(STAMP)
	$(VENV)/bin/sguide up --steps 100000

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/vulture
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict
	$(VENV)/bin/python -m pytest -n $(TEST_WORKERS) --dist loadgroup

# The quick loop: everything but the tests marked slow (the stacks, trainings, browsers).
test-fast: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/python -m pytest -m "not slow" -n $(TEST_WORKERS) --dist loadgroup

# vulture: dead code, configured in pyproject.toml [tool.vulture] (allow-list:
# scripts/vulture_allowlist.py)
lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/vulture
