# Two commands from a fresh clone, each setting up what it needs first:
#   make demo    every stage on generated data and the tiny model (minutes on a CPU) -> demo/
#   make test    the test suite on two worker processes, a test file per worker at a time
#                (PYTEST_ARGS='-q -m "not slow"' for the fast tier; PYTEST_WORKERS= for one process)
# Both run scripts/setup.sh once (.venv with every extra and the probes' simulators); it runs
# again when pyproject.toml or a setup script changes, or when an earlier setup did not finish.
VENV := .venv
SETUP_DONE := $(VENV)/.scr-ft-setup-done
PYTEST_ARGS ?= -q
# pytest-xdist: most tests keep one core busy, so two workers fill a 2-core machine; --dist loadfile
# keeps a file's tests (and its module fixtures) on one worker, in their order
PYTEST_WORKERS ?= -n 2 --dist loadfile

.PHONY: demo test setup
demo: $(SETUP_DONE)
	$(VENV)/bin/scr-ft demo --out demo

test: $(SETUP_DONE)
	$(VENV)/bin/python -m pytest $(PYTEST_WORKERS) $(PYTEST_ARGS)

setup: $(SETUP_DONE)

# written by setup.sh as its last step: a killed setup leaves none, so the next make finishes it
$(SETUP_DONE): pyproject.toml scripts/setup.sh scripts/setup_probe.sh scripts/constraints.txt
	bash scripts/setup.sh
