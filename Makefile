# The two commands of the README: `make run` and `make test`. Both set up .venv first.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
SAMPLE := sample_data/sample
SAMPLE_PROJECT := $(SAMPLE)/project.toml

.PHONY: setup run test test-fast bench sample clean browser

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test,dask]"
	touch $(STAMP)

# regenerated when its settings or the generator change (the project file carries the stages' settings)
$(SAMPLE_PROJECT): $(STAMP) sample_data/sample.toml $(wildcard sample_data/*.py)
	$(PY) -m sample_data.generate --config sample_data/sample.toml --out $(SAMPLE)

sample: $(SAMPLE_PROJECT)

run: $(SAMPLE_PROJECT)
	$(PY) -m pipeline run $(SAMPLE_PROJECT)

# the report test opens the HTML report in headless Chromium, as a user would (Debian's package); the workbench's
# browser test drives it through Selenium with Debian's chromedriver (chromium-driver, the same version)
browser:
	@command -v chromium >/dev/null 2>&1 || { echo "installing Debian's chromium for the report test"; \
	  export DEBIAN_FRONTEND=noninteractive; apt-get install -y -qq chromium >/dev/null 2>&1 || \
	  { apt-get update -qq && apt-get install -y -qq chromium >/dev/null; }; }
	@test -x /usr/bin/chromedriver || { echo "installing Debian's chromium-driver for the workbench test"; \
	  export DEBIAN_FRONTEND=noninteractive; apt-get install -y -qq chromium-driver >/dev/null 2>&1 || \
	  { apt-get update -qq && apt-get install -y -qq chromium-driver >/dev/null; }; }

# one BLAS thread per process: the suite and the executor's workers share 2 cores (7x faster than oversubscribed);
# two pytest workers, a test file per worker (the session fixtures, such as the rendered sample, stay shared
# by the tests of a file), the longest files first (tests/conftest.py LONGEST_FIRST)
test: $(STAMP) browser
	OPENBLAS_NUM_THREADS=1 $(PY) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder

# the tests not marked slow (about a minute on 2 cores): for the edit-test loop; `make test` runs them all
test-fast: $(STAMP) browser
	OPENBLAS_NUM_THREADS=1 $(PY) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder -m "not slow"

# orthority is a reference tool for the orthophoto benchmark only, in a venv of its own (it pulls opencv-python)
bench: $(STAMP)
	test -x .venv-orthority/bin/python || { $(PYTHON) -m venv .venv-orthority && \
	  .venv-orthority/bin/pip install --quiet orthority; } || echo "orthority not installed: its comparison is skipped"
	$(PY) -m benchmarks

clean:
	rm -rf work $(SAMPLE)
