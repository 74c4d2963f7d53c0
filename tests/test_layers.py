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


def test_the_moved_commands_keep_their_old_names():
    for module in ("psreg_jax.priors.dump", "psreg_jax.geometry.buckets"):
        res = subprocess.run([sys.executable, "-m", module, "--help"], cwd=REPO, capture_output=True, text=True,
                             timeout=120, env={"PSREG_ALLOCATOR": "system", "PATH": "/usr/bin:/bin"})
        assert res.returncode == 0 and "--config" in res.stdout, (module, res.stderr[-1000:])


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
