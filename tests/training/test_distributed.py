"""Several devices and processes: jax.distributed training equal to one process, kill and resume,
expert parallelism equal to the unsharded step, the per-process data shards, one-line errors."""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from psreg_jax.config import apply_overrides, load_config_file, translate
from psreg_jax.data.pipeline import make_dataset, preprocess
from psreg_jax.data.registry import make_source
from psreg_jax.geometry.pyramid import collate_pairs, pair_bucket_sizes, repad_batch
from psreg_jax.training import IncompatibleCheckpointError
from psreg_jax.training.state import _own_iterator_state

from conftest import REPO

TRAIN = [sys.executable, "-m", "psreg_jax.train", f"--config={REPO / 'configs' / 'test.py'}"]
# one PSMoE layer (short compiles), a global batch of 4, 6 steps with a checkpoint every 2
SMALL = ["--config.model.blocks=('self','cross')", "--config.data.batch_size=4", "--config.train.num_steps=6"]



def forced_devices(n: int) -> str:
    """$XLA_FLAGS (the suite's compile flags, tests/conftest.py) plus n forced host devices."""
    return f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={n}".strip()

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _losses(workdir):
    return {json.loads(l)["step"]: json.loads(l)["loss"] for l in open(workdir / "metrics.jsonl")}


def _config(*overrides):
    return translate(apply_overrides(load_config_file(REPO / "configs" / "test.py"), list(overrides)))


def test_repad_batch_is_the_collate_of_the_larger_shape():
    cfg = _config()
    source = make_source(cfg)
    elements = [preprocess(source[i], np.random.default_rng(i), cfg) for i in range(2)]
    pairs, priors = [e["pair"] for e in elements], [e["prior"] for e in elements]
    sizes = pair_bucket_sizes(pairs, cfg.bucket)
    larger = [s + 64 * (i + 1) for i, s in enumerate(sizes)]
    repadded = repad_batch(collate_pairs(pairs, cfg.bucket, priors=priors), larger, cfg.pyramid.fine_stage)
    direct = collate_pairs(pairs, cfg.bucket, sizes=larger, priors=priors)
    same = jax.tree.map(lambda a, b: a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b),
                        repadded, direct)
    assert all(jax.tree.leaves(same))
    with pytest.raises(ValueError, match="cannot repad"):
        repad_batch(direct, sizes, cfg.pyramid.fine_stage)


def test_process_shards_hold_the_pairs_of_the_one_process_batches():
    """Two shards of a global batch of 4 = the one-process batch: same pairs, same augmentation."""
    cfg = _config("data.batch_size=4")
    source = make_source(cfg)
    whole = iter(make_dataset(source, cfg))
    shards = [iter(make_dataset(source, cfg, shard=(i, 2))) for i in range(2)]
    for _ in range(2):
        one = next(whole)
        parts = [next(s) for s in shards]
        assert all(len(p.index) == 2 for p in parts)
        order = {int(k): j for j, k in enumerate(one.index)}
        for part in parts:
            for j, k in enumerate(part.index):
                a = one.batch.targets.transform[order[int(k)]]
                np.testing.assert_array_equal(a, part.batch.targets.transform[j])
                n = int(part.batch.pyramid.lengths[j, 0, 0])
                np.testing.assert_array_equal(one.batch.pyramid.points[0][order[int(k)], 0, :n],
                                              part.batch.pyramid.points[0][j, 0, :n])
        assert sorted(np.concatenate([p.index for p in parts]).tolist()) == sorted(one.index.tolist())
    with pytest.raises(ValueError, match="multiple of the process count"):
        make_dataset(source, _config("data.batch_size=3"), shard=(0, 2))


def test_iterator_states_are_per_process_and_checked():
    assert _own_iterator_state({"processes": [{"next_index": 3}]}, 5) == {"next_index": 3}
    assert _own_iterator_state({"next_index": 3}, 5) == {"next_index": 3}  # written before [scale]
    with pytest.raises(IncompatibleCheckpointError, match="written by 2 process"):
        _own_iterator_state({"processes": [{"next_index": 3}, {"next_index": 3}]}, 5)


@pytest.mark.parametrize("args, message", [
    (["--num_processes=2", "--process_id=2", "--coordinator_address=127.0.0.1:1"], "--process_id 2 is not in 0..1"),
    (["--num_processes=2"], "--coordinator_address, --num_processes and --process_id go together"),
    (["--num_processes=2", "--process_id=0", "--coordinator_address=nohost"], "expects HOST:PORT"),
    (["--config.mesh.expert_parallel=3"], "mesh.expert_parallel = 3: must divide model.num_experts = 4"),
    (["--config.mesh.expert_parallel=2"], "mesh.expert_parallel = 2 must divide the 1 devices"),
])
def test_bad_multi_device_setups_are_one_line_and_exit_2(tmp_path, capsys, args, message):
    from psreg_jax.cli.train import main

    assert jax.device_count() == 1
    assert main(TRAIN[3:] + [f"--workdir={tmp_path}", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("train: error: ") and message in err and len(err.strip().splitlines()) == 1, err


def test_a_global_batch_not_divisible_by_the_devices_is_one_line_and_exit_2(tmp_path):
    env = dict(os.environ, XLA_FLAGS=forced_devices(2))
    proc = subprocess.run(TRAIN + [f"--workdir={tmp_path}", "--config.data.batch_size=3"], capture_output=True,
                          text=True, timeout=300, env=env)
    assert proc.returncode == 2, proc.stderr[-2000:]
    message = "data.batch_size 3 (the global batch) must be a multiple of the 2 devices"
    assert proc.stderr.startswith("train: error: ") and message in proc.stderr, proc.stderr[-2000:]
    assert len(proc.stderr.strip().splitlines()) == 1


def test_an_unreachable_coordinator_is_a_timeout_with_a_message(tmp_path):
    t0 = time.time()
    proc = subprocess.run(TRAIN + [f"--workdir={tmp_path}", f"--coordinator_address=127.0.0.1:{_free_port()}",
                                   "--num_processes=2", "--process_id=1", "--distributed_timeout=5"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr[-2000:]
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("train: error: could not join the run at 127.0.0.1:") and "within 5 s" in last, last
    assert time.time() - t0 < 120


EXPERT_SCRIPT = """
import json, sys
import jax, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from psreg_jax.runtime import distributed
from psreg_jax.config import apply_overrides, load_config_file, translate
from psreg_jax.data.pipeline import make_dataset
from psreg_jax.data.registry import make_source
from psreg_jax.training import initial_state, make_grad_fn, make_optimizer, put_state
cfg = translate(apply_overrides(load_config_file(sys.argv[1]), ["data.batch_size=4", "mesh.expert_parallel=2",
                                                                  "model.blocks=('self','cross')"]))
loaded = next(iter(make_dataset(make_source(cfg), cfg)))
host = jax.tree.map(np.array, initial_state(cfg, loaded, make_optimizer(cfg, 10)))
meshes = {"data 4": distributed.training_mesh(4, 1), "data 2 x expert 2": distributed.training_mesh(4, 2, 4)}
out = {}
for name, mesh in meshes.items():
    shardings = distributed.state_shardings(host.params, mesh)
    fn = jax.jit(make_grad_fn(cfg, mesh), in_shardings=(shardings, None, distributed.batch_sharding(mesh)))
    (loss, metrics), grads = fn(put_state(host.params, shardings), host.constants, loaded.batch)
    w1 = next(g for p, g in jax.tree_util.tree_leaves_with_path(grads) if distributed.is_expert_leaf(p))
    out[name] = {"loss": float(loss), "metrics": {k: float(v) for k, v in metrics.items()},
                 "grads": [np.asarray(g).ravel().tolist() for g in jax.tree.leaves(grads)],
                 "experts_per_device": w1.addressable_shards[0].data.shape[0]}
print(json.dumps(out))
"""


@pytest.mark.heavy  # three 4-device compiles of the training step: ~6 min here (make test-heavy)
def test_expert_parallel_gradients_equal_the_unsharded_ones():
    env = dict(os.environ, XLA_FLAGS=forced_devices(4))
    proc = subprocess.run([sys.executable, "-c", EXPERT_SCRIPT, str(REPO / "configs" / "test.py")],
                          capture_output=True, text=True, timeout=900, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    meshes_order = ("data 4", "data 2 x expert 2")
    ref = out["data 4"]  # experts replicated on every device: the unsharded step
    scale = max(max(abs(x) for x in g) for g in ref["grads"] if g)
    for name in ("data 2 x expert 2",):
        got = out[name]
        assert got["loss"] == pytest.approx(ref["loss"], rel=1e-5), name
        for k, v in ref["metrics"].items():
            assert got["metrics"][k] == pytest.approx(v, rel=1e-5, abs=1e-6), (name, k)
        for a, b in zip(ref["grads"], got["grads"]):
            a, b = np.asarray(a), np.asarray(b)
            # leaves whose true gradient is 0 (biases before a norm or a softmax) hold float noise,
            # so the floor: 1e-6 of the largest gradient anywhere
            tol = max(1e-5 * np.max(np.abs(a)), 1e-6 * scale)
            assert np.max(np.abs(a - b)) <= tol, (name, np.max(np.abs(a - b)), np.max(np.abs(a)))
    assert [out[k]["experts_per_device"] for k in meshes_order] == [4, 2]  # 4 experts over expert = 2


def _train_two(workdir, port, env, extra=()):
    return [subprocess.Popen(TRAIN + SMALL + [f"--workdir={workdir}", f"--coordinator_address=127.0.0.1:{port}",
                                              "--num_processes=2", f"--process_id={i}", "--distributed_heartbeat=10",
                                              *extra],
                             env=env, stdout=open(f"{workdir}.p{i}.out", "a"), stderr=open(f"{workdir}.p{i}.log", "a"))
            for i in (0, 1)]


@pytest.mark.heavy  # five training processes, each compiling: ~15 min here (make test-heavy)
def test_two_processes_train_as_one_resume_after_a_kill_and_load_their_programs_from_the_cache(tmp_path):
    """2 processes x 2 CPU devices (gloo collectives over 127.0.0.1) = 1 process x 4 devices, same
    global batch; SIGKILL of process 1 after checkpoint 2 takes the run down (the coordination
    service stops process 0), and both restarted resume to the same losses, their programs loaded
    from the persistent compile cache the first run wrote."""
    ref_dir, run_dir = tmp_path / "one_process", tmp_path / "two_processes"
    env = dict(os.environ, XLA_FLAGS=forced_devices(4))
    subprocess.run(TRAIN + SMALL + [f"--workdir={ref_dir}"], check=True, capture_output=True, timeout=900, env=env)
    reference = _losses(ref_dir)
    assert sorted(reference) == list(range(1, 7))

    env = dict(os.environ, XLA_FLAGS=forced_devices(2),
               PSREG_COMPILE_CACHE=str(tmp_path / "xla"))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    procs = _train_two(run_dir, _free_port(), env)
    deadline = time.time() + 900
    while not (run_dir / "checkpoints" / "2" / "_CHECKPOINT_METADATA").exists():
        assert all(p.poll() is None for p in procs) and time.time() < deadline, \
            open(f"{run_dir}.p0.log").read()[-3000:]
        time.sleep(0.1)
    os.kill(procs[1].pid, signal.SIGKILL)
    try:  # the coordination service notices the lost process and stops the other one
        assert procs[0].wait(timeout=120) != 0
    except subprocess.TimeoutExpired:
        procs[0].kill()
        pytest.fail("process 0 kept running after process 1 was killed")
    assert not (run_dir / "checkpoints" / "6").exists()
    first = open(f"{run_dir}.p0.out").read()
    assert "(compile cache: 0 hits" in first, first[-2000:]
    steps = [json.loads(l)["step"] for l in open(run_dir / "metrics.jsonl")]
    assert len(steps) == len(set(steps)) >= 2  # one writer: process 0

    procs = _train_two(run_dir, _free_port(), env)
    assert [p.wait(timeout=900) for p in procs] == [0, 0], open(f"{run_dir}.p0.log").read()[-3000:]
    second = open(f"{run_dir}.p0.out").read()[len(first):]
    assert "resumed from step" in second and open(f"{run_dir}.p1.out").read().count("resumed") == 0
    line = next(l for l in second.splitlines() if l.startswith("first step"))
    assert int(line.split("compile cache: ")[1].split(" hits")[0]) > 0, line
    resumed = _losses(run_dir)
    assert sorted(resumed) == list(range(1, 7))
    # 2 x 2 devices reduce the gradients in another order than 1 x 4 (float noise ~1e-7), and Adam
    # turns noise-level gradients into +-lr steps, so the runs drift apart slowly after the first
    # steps (measured: equal to 6 digits through the first resumed step, then 2e-6, 1e-4, 2e-5
    # relative); another batch order or a wrong restore differs by several per cent
    for step in resumed:
        assert resumed[step] == pytest.approx(reference[step], rel=1e-3), step
    assert resumed[1] == pytest.approx(reference[1], rel=1e-6)
    assert len(json.load(open(run_dir / "checkpoints" / "6" / "data" / "metadata"))["processes"]) == 2


def test_fewer_processes_than_announced_is_a_timeout_with_a_message(tmp_path):
    port = _free_port()
    procs = [subprocess.Popen(TRAIN + [f"--workdir={tmp_path}", f"--coordinator_address=127.0.0.1:{port}",
                                       "--num_processes=3", f"--process_id={i}", "--distributed_timeout=6"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for i in (0, 1)]
    for i, proc in enumerate(procs):
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 2, err[-2000:]
        last = err.strip().splitlines()[-1]
        assert last.startswith(f"train: error: not all 3 processes joined the run at 127.0.0.1:{port} within 6 s "
                               f"(this is process {i})"), last
