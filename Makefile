# Two commands do all the set-up on a fresh machine:
#   make demo   # venv + install + encode/decode a bundled CC0 mesh, print metrics, write a mesh and a picture
#   make test   # venv + install + the test suite (Warp CPU always, CUDA when present)
PYTHON ?= python3
VENV   ?= .venv
# CPU build by default (small); on a GPU machine: make demo TORCH="torch==2.13.0" with your CUDA index
TORCH  ?= torch==2.13.0
BIN     = $(VENV)/bin
export WARP_CACHE_PATH ?= $(CURDIR)/.warp_cache

.PHONY: demo test bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q "$(TORCH)"
	$(BIN)/pip install -q -e ".[test]"
	touch $@

demo: $(VENV)/.installed
	$(BIN)/bdf-warp demo

test: $(VENV)/.installed
	$(BIN)/python -m pytest

bench: $(VENV)/.installed
	$(BIN)/python -m benchmarks.bench_encode

clean:
	rm -rf $(VENV) .warp_cache out
