"""Training entry point: resume after a real SIGKILL, config errors, incompatible workdirs."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from psreg_jax.config import load_config_file
from psreg_jax.trainer import IncompatibleCheckpointError, train_and_evaluate

from conftest import REPO

CMD = [sys.executable, "-m", "psreg_jax.train", f"--config={REPO / 'configs' / 'test.py'}"]


def _losses(workdir):
    return {json.loads(l)["step"]: json.loads(l)["loss"] for l in open(workdir / "metrics.jsonl")}


@pytest.mark.slow
def test_resume_after_sigkill_gives_identical_losses(tmp_path):
    ref_dir, kill_dir = tmp_path / "ref", tmp_path / "killed"
    subprocess.run(CMD + [f"--workdir={ref_dir}"], check=True, capture_output=True, timeout=900)
    reference = _losses(ref_dir)
    assert sorted(reference) == [1, 2, 3, 4, 5, 6]
    proc = subprocess.Popen(CMD + [f"--workdir={kill_dir}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 900
    while not (kill_dir / "checkpoints" / "4").is_dir():
        assert proc.poll() is None and time.time() < deadline, "the run ended before its step-4 checkpoint"
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (kill_dir / "checkpoints" / "6").exists()
    subprocess.run(CMD + [f"--workdir={kill_dir}"], check=True, capture_output=True, timeout=900)
    resumed = _losses(kill_dir)
    for step in (5, 6):
        assert resumed[step] == pytest.approx(reference[step], rel=1e-6, abs=1e-7)


def test_unknown_config_key_is_named(tmp_path):
    proc = subprocess.run(CMD + [f"--workdir={tmp_path}", "--config.model.num_expertz=3"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and "num_expertz" in proc.stderr


def test_incompatible_workdir_is_refused(tmp_path):
    c = load_config_file(REPO / "configs" / "test.py")
    (tmp_path / "model_signature.json").write_text('{"model": "another"}')
    with pytest.raises(IncompatibleCheckpointError, match="another model/pyramid configuration"):
        train_and_evaluate(c, tmp_path, progress=False)


@pytest.mark.slow
def test_four_host_devices_give_the_single_device_loss(tmp_path):
    losses = []
    for devices in (1, 4):
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
        work = tmp_path / f"d{devices}"
        subprocess.run(CMD + [f"--workdir={work}", "--config.data.batch_size=4", "--config.train.num_steps=1"],
                       check=True, capture_output=True, timeout=900, env=env)
        losses.append(_losses(work)[1])
    assert losses[0] == pytest.approx(losses[1], rel=1e-5)
