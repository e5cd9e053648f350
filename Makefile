# Two entry points: `make demo` and `make test`. Both create the virtual environment and install
# everything on first use. The package is installed in editable mode, so an edit to any Python
# file takes effect at once (a plain `pytest` tests it, tracebacks point at the checkout); only
# a change to the C++ bridge or the build configuration reinstalls, reusing the CMake build
# folder, so the bridge is not recompiled unless bridge.cpp or CMakeLists.txt changed.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.oscarm-installed
# The editable install maps each module to its file: adding, removing or renaming a module
# reinstalls too. The list is rewritten only when it changes, so its date says when it did.
MODULE_LIST := $(VENV)/.oscarm-modules
$(shell mkdir -p $(VENV) && find core urdf symbolic runtime tuning -name '*.py' -not -path '*/__pycache__/*' 2>/dev/null \
    | sort > $(MODULE_LIST).new && (cmp -s $(MODULE_LIST).new $(MODULE_LIST) || mv $(MODULE_LIST).new $(MODULE_LIST)); \
    rm -f $(MODULE_LIST).new)
BUILD_INPUTS := pyproject.toml symbolic/bridge.cpp symbolic/CMakeLists.txt $(MODULE_LIST)
# The build requirements, read from pyproject.toml so they are pinned in one place.
BUILD_REQS = $(shell $(PY) -c "import tomllib; print(' '.join(repr(r) for r in tomllib.load(open('pyproject.toml','rb'))['build-system']['requires']))")

# The tests' real robots (a 131 MB wheel of URDFs and meshes), pinned in pyproject.toml's extras.
ROBOTS := $(VENV)/.oscarm-robots
ROBOTS_REQS = $(shell $(PY) -c "import tomllib; print(' '.join(repr(r) for r in tomllib.load(open('pyproject.toml','rb'))['project']['optional-dependencies']['robots']))")

.PHONY: demo test lint install bench clean distclean

demo: $(STAMP)
	$(VENV)/bin/oscarm generate
	$(VENV)/bin/oscarm reproduce --out out
	$(VENV)/bin/oscarm sweep --axis x

test: $(STAMP) $(ROBOTS)
	$(PY) -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check .

install: $(STAMP)

bench: $(STAMP) $(ROBOTS)
	$(PY) benchmarks/run.py

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

$(ROBOTS): pyproject.toml | $(STAMP)
	$(PY) -m pip install --quiet $(ROBOTS_REQS)
	touch $(ROBOTS)

# --no-build-isolation with a persistent build folder: an unchanged bridge is not recompiled.
$(STAMP): $(BUILD_INPUTS) | $(PY)
	$(PY) -m pip install --quiet $(BUILD_REQS) "cmake>=3.24" "ninja>=1.10"
	$(PY) -m pip install --quiet --no-build-isolation -Cbuild-dir=build --editable ".[test,lint,cluster]"
	touch $(STAMP)

clean:
	-$(VENV)/bin/oscarm clean

distclean:
	rm -rf $(VENV) build
	find generated -mindepth 1 -not -name README.md -exec rm -rf {} +
