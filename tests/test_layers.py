"""The import structure: no cycles, and the layer contracts of pyproject.toml ([tool.importlinter])."""

import shutil
import subprocess
import sys

import pytest

from conftest import REPO


def test_the_import_contracts_hold():
    exe = shutil.which("lint-imports", path=str(REPO / ".venv" / "bin")) or shutil.which("lint-imports")
    if exe is None:
        pytest.fail("lint-imports not found: install the dev extras (pip install -e '.[dev]')")
    res = subprocess.run([exe, "--no-cache"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-1000:]
    assert "0 broken" in res.stdout and "KEPT" in res.stdout


PUBLIC = ("register", "load_model", "prepare_batch", "registration_fn", "Registrar", "Registration")


def test_importing_a_submodule_never_replaces_a_public_name():
    """`import psreg_jax.X` binds X on the package: no submodule may be named like a public function
    (`psreg_jax.register` stays the function after every module of the package is imported)."""
    code = f"""
import importlib, pkgutil, psreg_jax
public = {PUBLIC!r}
before = {{n: getattr(psreg_jax, n) for n in public}}
for m in pkgutil.walk_packages(psreg_jax.__path__, "psreg_jax."):
    importlib.import_module(m.name)
bad = [n for n in public if getattr(psreg_jax, n) is not before[n]]
assert not bad, bad
assert callable(psreg_jax.register) and not isinstance(psreg_jax.register, type(psreg_jax))
print("ok", len(list(pkgutil.walk_packages(psreg_jax.__path__, "psreg_jax."))))
"""
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300,
                         env={"PSREG_ALLOCATOR": "system", "PATH": "/usr/bin:/bin", "JAX_PLATFORMS": "cpu"})
    assert res.returncode == 0 and res.stdout.startswith("ok"), res.stderr[-2000:]


def test_one_way_in_per_command():
    """The commands are the console scripts (and `python -m psreg_jax.train`, the documented entry
    point); no other module of the package is a `python -m` alias of a command."""
    import pkgutil

    import psreg_jax

    aliases = []
    for m in pkgutil.walk_packages(psreg_jax.__path__, "psreg_jax."):
        if m.name.startswith("psreg_jax.cli.") or m.ispkg or m.name == "psreg_jax.train":
            continue
        path = REPO / (m.name.replace(".", "/") + ".py")
        if "runpy.run_module" in path.read_text():
            aliases.append(m.name)
    assert not aliases, aliases


def test_the_console_scripts_are_the_python_m_entry_points():
    """pyproject's [project.scripts] names every command of psreg_jax.cli.scripts, each a function of
    the same name, whose module has a main()."""
    import importlib
    import tomllib

    from psreg_jax.cli import scripts

    declared = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert set(declared) == set(scripts.COMMANDS)
    for name, target in declared.items():
        module, _, attr = target.partition(":")
        fn = getattr(importlib.import_module(module), attr)
        assert callable(fn) and attr.replace("_", "-") == name.removeprefix("psreg-")
        assert hasattr(importlib.import_module(scripts.COMMANDS[name]), "main"), name
