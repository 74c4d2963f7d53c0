"""Shared test helpers: locating ../shared fixtures, small generated clouds."""

from __future__ import annotations

import os
import pathlib

import numpy as np
import pytest
from hypothesis import settings

# property tests draw the same examples on every run (a suite that passes once passes again);
# HYPOTHESIS_PROFILE=explore draws fresh ones
settings.register_profile("deterministic", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "deterministic"))

REPO = pathlib.Path(__file__).resolve().parents[1]

# One persistent XLA compilation cache for the whole run, subprocesses and notebook kernels
# included (they inherit the environment): the tiny test model is compiled by many tests. One per
# pytest-xdist worker (make test runs two): JAX writes cache files in place, so two processes
# compiling the same program could read each other's half-written entry.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(REPO / ".pytest_cache" / "jax_compile" /
                                                       os.environ.get("PYTEST_XDIST_WORKER", "main")))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
# The suite is bound by XLA:CPU compiles: without LLVM's expensive passes the tiny test model's
# training step compiles in ~30 s instead of ~39 s here, and runs as fast. Subprocesses inherit it.
if "--xla_llvm_disable_expensive_passes" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_llvm_disable_expensive_passes=true").strip()
SHARED = pathlib.Path(os.environ.get("PSREG_SHARED", REPO.parent / "shared"))
PARITY_DIR = SHARED / "fixtures" / "geotransformer_parity"


@pytest.fixture(scope="session")
def parity_fixture_dir() -> pathlib.Path:
    path = PARITY_DIR / "3dmatch_small"
    if not path.is_dir():
        pytest.skip(f"parity fixture not found at {path} (set PSREG_SHARED to the shared/ folder)")
    return path


@pytest.fixture(scope="session")
def parity_inputs(parity_fixture_dir):
    return dict(np.load(parity_fixture_dir / "inputs.npz"))


@pytest.fixture(scope="session")
def parity_outputs(parity_fixture_dir):
    return dict(np.load(parity_fixture_dir / "outputs.npz"))


@pytest.fixture(scope="session")
def small_pair():
    from psreg_jax.data.synthetic import fragment_pair

    return fragment_pair(1500, seed=3)
