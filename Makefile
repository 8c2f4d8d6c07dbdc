# Two commands do all the set-up on a fresh machine:
#   make demo   # venv + install + encode/decode a bundled CC0 mesh, print metrics, write a mesh and a picture
#   make test   # venv + install + the test suite (Warp CPU always, CUDA when present)
PYTHON ?= python3
VENV   ?= .venv
# torch as your index serves it; small CPU-only build: make demo TORCH_INDEX=https://download.pytorch.org/whl/cpu
TORCH  ?= torch==2.13.0
TORCH_INDEX ?=
BIN     = $(VENV)/bin
export WARP_CACHE_PATH ?= $(CURDIR)/.warp_cache

.PHONY: demo test bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q "$(TORCH)" $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(BIN)/pip install -q -e ".[test]"
	touch $@

demo: $(VENV)/.installed
	$(BIN)/bdf-warp demo

test: $(VENV)/.installed
	$(BIN)/python -m pytest

bench: $(VENV)/.installed
	$(BIN)/python -m benchmarks $(BENCH_ARGS)

clean:
	rm -rf $(VENV) .warp_cache out
