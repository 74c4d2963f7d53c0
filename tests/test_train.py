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


DEVICE_SCRIPT = """
import json, sys
import jax, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from psreg_jax.config import load_config_file, model_config, pyramid_config, bucket_rule, prior_config
from psreg_jax.data.pipeline import make_dataset
from psreg_jax.inference import init_variables
from psreg_jax.trainer import TrainState, device_batch, make_optimizer, make_source, make_train_step, pipeline_config
c = load_config_file(sys.argv[1]); c.data.batch_size = 4
mc = model_config(c)
batch = next(iter(make_dataset(make_source(c), pyramid_config(c), bucket_rule(c), pipeline_config(c), prior_config(c))))
v = jax.tree.map(np.array, init_variables(mc, batch))  # host copies: each run donates its own state
tx = make_optimizer(c, 10)
losses = []
for devices in (jax.devices()[:1], jax.devices()):
    mesh = Mesh(np.array(devices), ("data",))
    state = jax.device_put(TrainState(np.zeros((), np.int32), v["params"], v["constants"], tx.init(v["params"])),
                           NamedSharding(mesh, PartitionSpec()))
    _, metrics = make_train_step(mc, c, tx, mesh)(state, device_batch(batch))
    losses.append(float(metrics["loss"]))
print(json.dumps({"devices": len(jax.devices()), "losses": losses}))
"""


@pytest.mark.slow
def test_four_host_devices_give_the_single_device_loss():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    proc = subprocess.run([sys.executable, "-c", DEVICE_SCRIPT, str(REPO / "configs" / "test.py")],
                          capture_output=True, text=True, timeout=900, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["devices"] == 4
    one, four = out["losses"]
    assert one == pytest.approx(four, rel=1e-5)


def test_nan_loss_stops_with_step_and_batch_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    import math

    import psreg_jax.trainer as trainer

    real = trainer.make_train_step

    def poisoned(*args, **kwargs):
        step_fn = real(*args, **kwargs)

        def wrapped(state, batch):
            new_state, metrics = step_fn(state, batch)
            if int(new_state.step) == 3:
                metrics = {**metrics, "loss": math.nan}
            return new_state, metrics

        return wrapped

    monkeypatch.setattr(trainer, "make_train_step", poisoned)
    c = load_config_file(REPO / "configs" / "test.py")
    c.train.num_steps = 4
    with pytest.raises(FloatingPointError, match="non-finite loss at step 3"):
        train_and_evaluate(c, tmp_path, progress=False)
    bad = json.loads((tmp_path / "nan_batch.json").read_text())
    assert bad["step"] == 3 and isinstance(bad["batch_index"], list)
    assert (tmp_path / "checkpoints" / "2").is_dir() and not (tmp_path / "checkpoints" / "3").exists()
    # logging: JSON lines, TensorBoard events (with the expert-load scalars) and the resolved config
    rows = [json.loads(l) for l in open(tmp_path / "metrics.jsonl")]
    assert [r["step"] for r in rows] == [1, 2] and {"lr", "grad_norm", "moe0/dropped_fraction"} <= set(rows[0])
    events = b"".join(p.read_bytes() for p in (tmp_path / "tensorboard").glob("events.out.tfevents.*"))
    assert b"train/loss" in events and b"train/moe0/load_e0" in events
    assert json.loads((tmp_path / "config.json").read_text())["name"] == "test"


def test_learning_rate_schedules():
    from psreg_jax.trainer import lr_schedule

    c = load_config_file(REPO / "configs" / "test.py")
    c.optim.learning_rate, c.optim.decay_rate = 1e-4, 0.95
    s = lr_schedule(c, steps_per_epoch=10)
    assert float(s(9)) == pytest.approx(1e-4) and float(s(10)) == pytest.approx(0.95e-4)
    assert float(s(25)) == pytest.approx(1e-4 * 0.95**2)
    c = load_config_file(REPO / "configs" / "modelnet.py")
    c.train.num_steps, c.optim.warmup_steps = 1000, 100
    s = lr_schedule(c, steps_per_epoch=10)
    assert float(s(0)) == pytest.approx(1e-5) and float(s(100)) == pytest.approx(1e-4)
    assert float(s(50)) == pytest.approx(0.55e-4)  # linear warm-up from 0.1 lr
    assert float(s(550)) == pytest.approx(1e-5 + 0.5 * 9e-5, rel=1e-4)  # cosine half-way
    assert float(s(1000)) == pytest.approx(1e-5)
