# Every target sets up what it needs: a fresh clone needs only Python 3.11.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench lint clean

# the C walk is compiled by the install: a change to its source installs again
$(STAMP): pyproject.toml setup.py src/orchardmap/_walk.c
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	# compile the numba kernels once here (cached on disk), not in the first demo
	$(BIN)/python -c "from orchardmap.demo import warm_up; warm_up()"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/orchardmap demo out/demo

test: $(STAMP)
	bash scripts/system-deps.sh
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	bash scripts/system-deps.sh bench
	$(BIN)/python -m pip install --quiet -e ".[dev,bench]"
	$(BIN)/python benchmarks/run.py

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks

clean:
	rm -rf $(VENV) out .pytest_cache
