"""The CPU kernels' fallback where it matters: no compiler, a compiler that fails, a cache that
cannot be written. Each runs in a fresh process (the build is tried once per process), on every
machine, compiler or not."""

import os
import subprocess
import sys
import textwrap

import pytest

PROBE = textwrap.dedent("""
    import warnings
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        from psreg_jax import kernels
        from psreg_jax.model.kpconv import resolve_impl
        first, second = kernels.kernels_available(), kernels.kernels_available()
        impl = resolve_impl("auto", "float32")
    ours = [str(w.message) for w in caught if "psreg_jax CPU kernels" in str(w.message)]
    print(first, second, impl, len(ours))
    print(ours[0] if ours else "")
""")


def probe(tmp_path, **env_changes):
    env = {k: v for k, v in os.environ.items() if k not in ("CXX", "PSREG_KERNELS")}
    env["PSREG_KERNEL_CACHE"] = str(tmp_path / "kernels")  # nothing built yet
    env.update(env_changes)
    proc = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    head, message = proc.stdout.strip().split("\n", 1) if "\n" in proc.stdout.strip() else (proc.stdout.strip(), "")
    return head.split(), message


@pytest.mark.parametrize("case", ["no compiler", "failing compiler", "unwritable cache"])
def test_the_kernels_fall_back_to_xla_with_one_warning_that_says_how_to_get_them(tmp_path, case):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    env = {}
    if case == "no compiler":
        env["PATH"] = str(bin_dir)  # no g++ / c++ on PATH, CXX unset
        expect = "no C++ compiler"
    elif case == "failing compiler":
        fake = bin_dir / "fake-g++"
        fake.write_text("#!/bin/sh\necho 'fake-g++: internal compiler error' >&2\nexit 1\n")
        fake.chmod(0o755)
        env["CXX"] = str(fake)
        expect = "internal compiler error"
    else:
        env["PSREG_KERNEL_CACHE"] = "/proc/psreg_jax_kernels"  # not creatable, even by root
        expect = "psreg_jax_kernels"
    (first, second, impl, count), message = probe(tmp_path, **env)
    assert (first, second, impl, count) == ("False", "False", "xla", "1")
    assert expect in message and "using the XLA formulation" in message and "PSREG_KERNELS=0" in message


def test_switching_the_kernels_off_is_silent(tmp_path):
    (first, second, impl, count), _ = probe(tmp_path, PSREG_KERNELS="0")
    assert (first, impl, count) == ("False", "xla", "0")


def test_the_kernels_march_is_a_setting_with_its_own_cached_library(tmp_path, monkeypatch):
    """PSREG_KERNEL_MARCH (e.g. x86-64-v3, AVX2 only) builds and caches a library of its own; an
    unusable value falls back to XLA with the warning that names it."""
    from psreg_jax import kernels

    monkeypatch.delenv("PSREG_KERNEL_MARCH", raising=False)
    native = kernels.library_path()
    assert "-march=native" in kernels.compile_flags()
    monkeypatch.setenv("PSREG_KERNEL_MARCH", "x86-64-v3")
    assert "-march=x86-64-v3" in kernels.compile_flags() and kernels.library_path() != native
    head, message = probe(tmp_path, PSREG_KERNEL_MARCH="x86-64-v3; rm")
    assert head[:3] == ["False", "False", "xla"] and "PSREG_KERNEL_MARCH" in message
