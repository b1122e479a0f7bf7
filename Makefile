# `make demo` and `make test` work on a fresh clone: they create .venv, install the
# CPU build of torch first (a bare `torch` would pull several GB of CUDA wheels),
# then the package with its dev extra.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-all test-browser lint bench reproduce clean docs

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q "torch==2.13.0"   # the CPU build; the machine's pip config says where from
	$(BIN)/python -m pip install -q -e ".[dev]"
	touch $(STAMP)

DOCS_STAMP := $(VENV)/.installed-docs

$(DOCS_STAMP): $(STAMP) pyproject.toml
	$(BIN)/python -m pip install -q -e ".[docs]"
	touch $(DOCS_STAMP)

# The documentation site (mkdocs-material + mkdocstrings API reference) into site/; --strict: a broken link or
# a missing reference fails the build.
docs: $(DOCS_STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict -q -d site

demo: $(STAMP)
	MPLBACKEND=Agg $(BIN)/motorsim demo --out demo-out

test: $(STAMP)
	MPLBACKEND=Agg $(BIN)/python -m pytest -q

test-all: $(STAMP)
	MPLBACKEND=Agg $(BIN)/python -m pytest -q -m "not browser"
	$(MAKE) test-browser

# The live page in Debian's chromium (apt-get install -y chromium) driven by Playwright for Python; it never
# runs `playwright install`. Here a missing browser fails the run; `make test` skips the test with the reason.
test-browser: $(STAMP)
	$(BIN)/python -m pip install -q -e ".[browser]"
	MOTORSIM_REQUIRE_BROWSER=1 MPLBACKEND=Agg $(BIN)/python -m pytest -q -s -m browser tests/test_live_browser.py

lint: $(STAMP)
	$(BIN)/ruff check motorsim_ppl tests examples benchmarks

bench: $(STAMP)
	$(BIN)/python benchmarks/run.py --quick

clean:
	rm -rf $(VENV) demo-out .pytest_cache site browser-artifacts
