# Two entry points: `make demo` and `make test`. Both create the virtual environment and install
# everything on first use; later runs reinstall only when a source file changed, reusing the
# CMake build folder, so the C++ bridge is not recompiled unless bridge.cpp or CMakeLists.txt
# changed.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.oscarm-installed
SOURCES := pyproject.toml $(shell find core urdf symbolic runtime tuning -type f \
             -not -path '*/__pycache__/*' 2>/dev/null)
# The build requirements, read from pyproject.toml so they are pinned in one place.
BUILD_REQS = $(shell $(PY) -c "import tomllib; print(' '.join(repr(r) for r in tomllib.load(open('pyproject.toml','rb'))['build-system']['requires']))")

.PHONY: demo test install bench clean distclean

demo: $(STAMP)
	$(VENV)/bin/oscarm generate
	$(VENV)/bin/oscarm reproduce --out out
	$(VENV)/bin/oscarm sweep --axis x

test: $(STAMP)
	$(PY) -m pytest -q

install: $(STAMP)

bench: $(STAMP)
	$(PY) benchmarks/run.py

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

# --no-build-isolation with a persistent build folder: an unchanged bridge is not recompiled.
$(STAMP): $(SOURCES) | $(PY)
	$(PY) -m pip install --quiet $(BUILD_REQS) "cmake>=3.24" "ninja>=1.10"
	$(PY) -m pip install --quiet --no-build-isolation -Cbuild-dir=build ".[test]"
	touch $(STAMP)

clean:
	-$(VENV)/bin/oscarm clean

distclean:
	rm -rf $(VENV) build
	find generated -mindepth 1 -not -name README.md -exec rm -rf {} +
