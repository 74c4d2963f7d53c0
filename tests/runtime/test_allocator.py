"""The caching malloc of the entry points (psreg_jax/runtime/allocator.py), in fresh processes."""

import json
import subprocess
import sys

import pytest

from psreg_jax.runtime import allocator

pytestmark = pytest.mark.skipif(allocator.library_path() is None, reason="cmeel-mimalloc not installed")

# A jitted program whose ~190 MB temporary buffer XLA:CPU allocates and frees on every call.
PROBE = """
import json, os, resource, sys
from psreg_jax.runtime.allocator import use_caching_malloc, active_allocator
use_caching_malloc()
import jax, jax.numpy as jnp
f = jax.jit(lambda x: jnp.sum(jnp.sin(x * 2.0 + 1.0)[::-1] * jnp.cos(x)[::-1]))
x = jnp.ones((16_000_000,), jnp.float32)
values = [float(f(x)) for _ in range(2)]
r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
values += [float(f(x)) for _ in range(4)]
faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0) / 4
print(json.dumps({"allocator": active_allocator(), "purge": os.environ.get("MIMALLOC_PURGE_DELAY"),
                  "faults_per_call": faults, "value": values[-1]}))
"""


def _clean_env():
    """This environment without mimalloc (the suite itself may run under it: make test)."""
    env = allocator.process_environment("system")
    for name in ("PSREG_ALLOCATOR", "MIMALLOC_PURGE_DELAY"):
        env.pop(name, None)
    return env


def _run(code, **env):
    base = _clean_env()
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          env={**base, "JAX_PLATFORMS": "cpu", **env})
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_entry_point_reexecutes_with_mimalloc_and_stops_refaulting_the_step_buffer():
    cached = _run(PROBE)
    system = _run(PROBE, PSREG_ALLOCATOR="system")
    assert cached["allocator"] == "mimalloc" and cached["purge"] == "-1"
    assert system["allocator"] == "system"
    assert cached["value"] == system["value"]  # the allocator changes no result
    # glibc mmaps and unmaps the ~190 MB buffer per call: 16k-31k faults measured here (some pages
    # come back huge); mimalloc keeps it mapped: ~20
    assert system["faults_per_call"] > 5_000, system
    assert cached["faults_per_call"] < 0.05 * system["faults_per_call"], (cached, system)


def test_environment_helpers():
    env = allocator.process_environment("mimalloc", {"LD_PRELOAD": "/x/libother.so", "PATH": "/bin"})
    assert env["LD_PRELOAD"].split(":") == [str(allocator.library_path()), "/x/libother.so"]
    assert env["MIMALLOC_PURGE_DELAY"] == "-1"
    system = allocator.process_environment("system", env)
    assert system["LD_PRELOAD"] == "/x/libother.so" and system["PSREG_ALLOCATOR"] == "system"
    assert allocator.preload_environment({"PSREG_ALLOCATOR": "off"}) is None
    lib = str(allocator.library_path())
    assert allocator.preload_environment({"LD_PRELOAD": lib, "MIMALLOC_PURGE_DELAY": "-1"}) == {}  # already there
    assert allocator.preload_environment({"LD_PRELOAD": lib}) == {"MIMALLOC_PURGE_DELAY": "-1"}
    assert allocator.preload_environment({"MIMALLOC_PURGE_DELAY": "10"}) == {"LD_PRELOAD": str(allocator.library_path())}
    with pytest.raises(ValueError, match="allocator must be"):
        allocator.process_environment("tcmalloc")
    out = subprocess.run([sys.executable, "-m", "psreg_jax.runtime.allocator"], capture_output=True, text=True,
                         env=_clean_env(), check=True).stdout
    assert f"export LD_PRELOAD={allocator.library_path()}" in out and "MIMALLOC_PURGE_DELAY=-1" in out


def test_a_missing_mimalloc_is_one_line_and_system_silences_it(monkeypatch, capsys):
    from psreg_jax.runtime import allocator

    monkeypatch.setattr(allocator, "library_path", lambda: None)
    monkeypatch.delenv(allocator.REEXEC_MARK, raising=False)
    monkeypatch.setattr(allocator.sys, "platform", "linux")
    monkeypatch.setenv("PSREG_ALLOCATOR", "mimalloc")
    allocator.use_caching_malloc()  # no library: no re-exec, one line
    err = capsys.readouterr().err
    assert err.strip() == allocator.MISSING and err.count("\n") == 1
    assert allocator.main() == 1 and capsys.readouterr().err.strip() == allocator.MISSING
    monkeypatch.setenv("PSREG_ALLOCATOR", "system")
    allocator.use_caching_malloc()
    assert allocator.main() == 0
    assert capsys.readouterr().err == ""
