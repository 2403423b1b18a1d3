# Two entry points for a newcomer: `make demo` (the simulated fleet) and `make test`.
# Both bootstrap .venv idempotently: it is rebuilt only when pyproject.toml changes.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv demo test test-all faults netns bench clean-venv

# Recipes are silent (@) and pip's output goes to stderr, so `make demo ARGS=--json` prints only JSON.
$(STAMP): pyproject.toml
	@echo "bootstrapping $(VENV) (once)" >&2
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	@$(BIN)/python -m pip install -q --upgrade pip >&2
	@# torch is pinned to the CPU build 2.13.0: an unpinned torch would pull a multi-GB CUDA build.
	@$(BIN)/python -m pip install -q "torch==2.13.0" >&2
	@$(BIN)/python -m pip install -q -e ".[test]" >&2
	@touch $(STAMP)

venv: $(STAMP)

# Bytecode caching on for the demo's dozen processes too (see PYTEST below): ~0.35 CPU-s each.
demo: $(STAMP)
	@env -u PYTHONDONTWRITEBYTECODE $(BIN)/fleet demo $(ARGS)

# Two pytest-xdist workers, a test file each at a time (module fixtures are not set up twice);
# tests/early_commands.py shares the long commands between them. ARGS="-n 0" runs in one process.
XDIST := -n 2 --dist loadfile
# Bytecode caching on, even where the environment turns it off (PYTHONDONTWRITEBYTECODE, common in
# containers): otherwise every worker and every child process the tests start compiles the
# project again, and pytest rewrites each test module's asserts anew (~6 s of CPU per worker).
PYTEST := env -u PYTHONDONTWRITEBYTECODE $(BIN)/python -m pytest

test: $(STAMP)
	$(PYTEST) -q $(XDIST) $(ARGS)

test-all: $(STAMP)
	$(PYTEST) -q $(XDIST) -m "slow or not slow" $(ARGS)

# Fault injection (tests/faults/): SIGKILL of workers, responder, router, orchestrator, agent.
faults: $(STAMP)
	$(BIN)/python -m pytest -q -m faults tests/faults $(ARGS)

# Multi-host over Linux network namespaces (tests/netns/): needs root and PostgreSQL; a few minutes.
netns: $(STAMP)
	$(BIN)/python -m pytest -q -s -m netns tests/netns $(ARGS)

bench: $(STAMP)
	for f in benchmarks/bench_*.py; do echo "== $$f"; $(BIN)/python $$f || exit 1; done

clean-venv:
	rm -rf $(VENV)
