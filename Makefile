# Two commands for a newcomer: `make reproduce` and `make test`.
# Both create .venv when it is missing. Override TORCH_SPEC for a GPU build, e.g.
#   make test TORCH_SPEC="torch==2.13.0 --index-url https://download.pytorch.org/whl/cu126"
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: reproduce test install clean-venv cycles

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet $(TORCH_SPEC)
	$(BIN)/python -m pip install --quiet -e ".[dev,ray,sb3,export,fastsim]"
	$(BIN)/python -m experiments.speed.warmup
	touch $(STAMP)

install: $(STAMP)

reproduce: $(STAMP)
	$(BIN)/ems reproduce --out runs/reproduce

# pytest-xdist workers, given whole test files (a module's trained fixtures are made once); 0: in one process
TEST_WORKERS ?= 2
test: $(STAMP)
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadfile

cycles: $(STAMP)
	$(BIN)/python -m ems.cycles.generate

clean-venv:
	rm -rf $(VENV)
