"""The README's commands: the short ones run; every long one names a real entry point, and every flag it
uses is one that entry point takes (so the README cannot drift from the code)."""

import json
import os
import re
import shlex
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO

# the long ones, and why they do not run here
LONG = {
    "make setup": "creates .venv (CI's first step)",
    "make demo": "fetches data and trains ~15 min",
    "make test": "this suite",
    "psreg-register": "needs the fetched CGAL scans or your own clouds; a registration is tested in tests/registration",
    "psreg-fetch": "downloads from the package registries",
    "psreg_jax.train": "trains (3DMatch needs its data; configs/test.py is trained in test_train)",
    "psreg-dump-priors": "needs a trained first model and a 3DMatch-layout dataset (test_prior_protocol)",
    "psreg-evaluate --config": "needs a trained workdir (test_eval_runner)",
    "psreg-tune-baselines": "sweeps FPFH + RANSAC over a validation split (test_rooms)",
    "psreg-export": "needs a training workdir (test_train)",
    "experiments/ablation.py": "trains five rows (heavy tier)",
    "experiments/parity.py": "needs the reference fixture (test_model)",
}
SHORT = {"psreg-evaluate --score-logs"}


def readme_commands() -> list[str]:
    """Every command line of the README's bash blocks, continuations joined, comments dropped."""
    text = (REPO / "README.md").read_text()
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("  #")[0].split("   #")[0].strip()
            if line and not re.match(r"^[A-Z_]+=", line):
                commands.append(line)
    return commands


def script(command: str) -> str | None:
    """The console script a command runs (`psreg-evaluate`, `.venv/bin/psreg-register`), if any."""
    name = command.split()[0].rpartition("/")[2]
    return name if name.startswith("psreg-") else None


def key(command: str) -> str:
    words = command.split()
    if words[0] == "make":
        return " ".join(words[:2])
    name = script(command)
    if name == "psreg-evaluate":
        return f"{name} {'--score-logs' if '--score-logs' in command else '--config'}"
    if name:
        return name
    if "-m" in words:
        return words[words.index("-m") + 1]
    return next(w for w in words if w.endswith(".py"))


def entry(command: str) -> list[str]:
    """argv that runs a README command's entry point with this interpreter: a console script's module
    (pyproject's [project.scripts] -> psreg_jax.cli.scripts.COMMANDS), a -m module or a script file."""
    from psreg_jax.cli import scripts

    words = command.split()
    name = script(command)
    if name:
        assert name in scripts.COMMANDS, f"{command!r}: {name} is not one of the installed commands"
        return ["-m", scripts.COMMANDS[name]]
    if "-m" in words:
        return ["-m", words[words.index("-m") + 1]]
    return [next(w for w in words if w.endswith(".py"))]


def test_every_readme_command_is_short_or_listed_as_long():
    keys = {key(c) for c in readme_commands()}
    assert keys, "no commands found in the README"
    assert not keys - set(LONG) - SHORT, f"classify these README commands: {sorted(keys - set(LONG) - SHORT)}"


def _help(command: str) -> str:
    target = entry(command)
    env = {**os.environ, "PSREG_ALLOCATOR": "system"}
    res = subprocess.run([sys.executable, *target, "--help"], cwd=REPO, capture_output=True, text=True, timeout=180,
                         env=env)
    assert res.returncode == 0, (command, res.stderr[-1500:])
    return res.stdout


def test_the_long_commands_name_real_entry_points_and_flags():
    makefile = (REPO / "Makefile").read_text()
    helps: dict[str, str] = {}
    for command in readme_commands():
        if command.startswith("make "):
            assert re.search(rf"^{command.split()[1]}:", makefile, re.M), command
            continue
        k = key(command).split()[0]
        helps.setdefault(k, _help(command))
        flags = {f.split("=")[0] for f in re.findall(r"--[a-z][a-z0-9-]*(?:=\S+)?", command)}
        for flag in sorted(flags - {"--config"}):
            assert flag in helps[k], f"{command!r}: {flag} is not an option of {k}"
        if "--config=" in command:
            path = re.search(r"--config=(\S+)", command).group(1)
            assert (REPO / path).is_file(), f"{command!r}: {path} does not exist"


def test_the_short_commands_run(tmp_path):
    """`psreg-evaluate --score-logs=EST_DIR --benchmark-dir=GT_DIR` on a two-pair benchmark."""
    from psreg_jax.data.benchmark_files import write_log

    (command,) = [c for c in readme_commands() if key(c) in SHORT]
    gt, est = tmp_path / "gt" / "scene", tmp_path / "est" / "scene"
    gt.mkdir(parents=True)
    est.mkdir(parents=True)
    off = np.eye(4)
    off[0, 3] = 0.5
    write_log(gt / "gt.log", [(0, 2, 5, np.eye(4)), (0, 3, 5, np.eye(4))])
    (gt / "gt.info").write_text("".join(f"0\t{j}\t6\n" + "\n".join(" ".join(map(str, r)) for r in
                                                                 np.diag([100.0, 100, 100, 10, 10, 10])) + "\n"
                                        for j in (2, 3)))
    write_log(est / "est.log", [(0, 2, 5, np.eye(4)), (0, 3, 5, off)])
    words = shlex.split(command.replace("EST_DIR", str(est.parent)).replace("GT_DIR", str(gt.parent)))
    out = tmp_path / "report.json"
    res = subprocess.run([sys.executable, *entry(command), *words[1:], f"--out={out}"], cwd=REPO, capture_output=True, text=True,
                         timeout=180, env={**os.environ, "PSREG_ALLOCATOR": "system"})
    assert res.returncode == 0, res.stderr[-1500:]
    report = json.loads(out.read_text())
    assert report["mean_recall"] == pytest.approx(0.5)
