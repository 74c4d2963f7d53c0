# Set-up and entry points. Every target (re)creates .venv at the repository root itself.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test test-slow test-heavy bench clean

$(STAMP): pyproject.toml
	@# open3d needs libusb-1.0 at import time; install it where we may (root + apt).
	@if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then \
	  if command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
	    (apt-get update -qq && apt-get install -y -qq libusb-1.0-0) >/dev/null 2>&1 || \
	      echo "warning: could not install libusb-1.0-0; open3d features may fail to import"; \
	  else echo "warning: libusb-1.0 not found; install it (e.g. apt-get install libusb-1.0-0) for open3d"; fi; \
	fi
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[dev]"
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/psreg-demo --workdir runs/demo

# two xdist workers: a test mostly waits on one XLA compile thread; files stay on one worker
# (module fixtures are built once), the slow tests are spread one by one
# the suite runs under mimalloc, as the entry points do (psreg_jax/runtime/allocator.py): XLA:CPU's per-step
# buffers are not faulted in again on every step (~1.5x faster training tests here)
ALLOC := eval "$$($(BIN)/python -m psreg_jax.runtime.allocator)";
test: $(STAMP)
	$(ALLOC) $(BIN)/python -m pytest -q -m "not slow and not heavy" -n 2 --dist loadfile
	$(ALLOC) timeout 900 $(BIN)/python -m pytest -q -m "slow and not heavy" -n 2 --dist load

test-slow: $(STAMP)
	$(ALLOC) $(BIN)/python -m pytest -q -m "slow and not heavy" -n 2 --dist load

# not in CI: the multi-process kill-and-resume runs, the kernel-switch resume, the expert-parallel
# gradients, the tiny ablation, PSReg on a first model's dumped priors on a tiny rendered corpus, a
# room-sized scan and two notebooks (~30 min here)
test-heavy: $(STAMP)
	$(ALLOC) $(BIN)/python -m pytest -q -m heavy -n 2 --dist load

bench: $(STAMP)
	$(BIN)/python experiments/bench_preprocess.py
	$(BIN)/python experiments/bench_pipeline.py

clean:
	rm -rf $(VENV) build *.egg-info
