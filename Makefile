# vascsim: `make demo` runs the main job on built-in data, `make test` runs the tests.
# Both create .venv (Python 3.11+) and install the package with its test extras first, from the
# tested, pinned set in constraints.txt (transitive dependencies, pip and setuptools included).
#
#   make test-latest   the suite in a separate venv of the newest releases pyproject.toml allows
#   make lock          the same, then (only when it passes) constraints.txt := that venv's set
#   make test PYTHON=python3.12 VENV=.venv312   the same on another Python
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
LATEST := .venv-latest
LOCK := constraints.txt
STAMP := $(VENV)/.installed
PIP_QUIET := -q --disable-pip-version-check

.PHONY: demo test venv test-latest lock clean

# pip, setuptools and wheel first (from the lock), then the package without build isolation, so
# the build backend is the pinned one too.
$(STAMP): pyproject.toml $(LOCK)
	$(PYTHON) -c 'import sys; sys.exit("vascsim needs Python 3.11+, this is " + sys.version.split()[0]) if sys.version_info < (3, 11) else None'
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install $(PIP_QUIET) -c $(LOCK) pip setuptools wheel
	$(VENV)/bin/python -m pip install $(PIP_QUIET) -c $(LOCK) --no-build-isolation -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/vascsim demo --out demo_out --force

# pytest exit code 5 (no tests collected) is a failure here, never a silent pass.
test: $(STAMP)
	$(VENV)/bin/python -m pytest -q $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "error: pytest collected no tests"; exit 1; fi; exit $$rc

# Always a fresh venv: the newest releases the ranges allow today (bench extras too).
test-latest:
	rm -rf $(LATEST)
	$(PYTHON) -m venv $(LATEST)
	$(LATEST)/bin/python -m pip install $(PIP_QUIET) --upgrade pip setuptools wheel
	$(LATEST)/bin/python -m pip install $(PIP_QUIET) --upgrade --upgrade-strategy eager -e '.[test,bench]'
	$(LATEST)/bin/python -m pip freeze --all --exclude-editable > $(LATEST)/freeze.txt
	@echo "newest set: $$(grep -iE '^(numpy|scipy|mujoco|warp-lang|usd-core|trimesh|scikit-image|libigl|vtk|simpleitk)==' $(LATEST)/freeze.txt | tr '\n' ' ')"
	$(LATEST)/bin/python -m pytest -q -p no:cacheprovider $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "error: pytest collected no tests"; exit 1; fi; exit $$rc

lock: test-latest
	{ echo "# The tested set: the suite passed with exactly these ($$($(LATEST)/bin/python -c 'import platform; print(platform.python_version())'), $$(date -u +%Y-%m-%d))."; \
	  echo "# Regenerate with: make lock  (test-latest, then this file from its venv when the suite passes)"; \
	  cat $(LATEST)/freeze.txt; } > $(LOCK)
	@echo "wrote $(LOCK)"

clean:
	rm -rf $(VENV) $(LATEST) demo_out .pytest_cache
