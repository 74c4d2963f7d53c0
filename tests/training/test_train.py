"""Training entry point: config errors, incompatible workdirs, divergence, logging and validation,
schedules, old workdirs. SIGKILL-and-resume and the compile cache: tests/training/test_distributed.py."""

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psreg_jax.config import load_config_file
from psreg_jax.training import IncompatibleCheckpointError, train_and_evaluate

from conftest import REPO

CMD = [sys.executable, "-m", "psreg_jax.train", f"--config={REPO / 'configs' / 'test.py'}"]


@pytest.mark.parametrize("args, message", [
    (["--config.model.num_expertz=3"], "unknown config key model.num_expertz (did you mean model.num_experts?)"),
    (["--config.model.num_experts=-1"], "model.num_experts = -1: must be >= 1"),
    (["--config.optim.name=sgd"], "optim.name = 'sgd': must be one of 'adam', 'adamw'"),
    (["--config.train.num_steps=many"], "train.num_steps = 'many': expects int"),
    (["--config=/no/such/config.py"], "config file not found: /no/such/config.py"),
])
def test_bad_config_is_one_line_and_exit_2(tmp_path, args, message):
    config = [] if args[0].startswith("--config=") else [CMD[3]]  # CMD[3] = --config=configs/test.py
    proc = subprocess.run(CMD[:3] + config + [f"--workdir={tmp_path}", *args], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("train: error: ") and message in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr
    assert not (tmp_path / "checkpoints").exists()


def test_incompatible_workdir_is_refused(tmp_path):
    c = load_config_file(REPO / "configs" / "test.py")
    (tmp_path / "model_signature.json").write_text('{"model": "another"}')
    with pytest.raises(IncompatibleCheckpointError, match="another model/pyramid configuration"):
        train_and_evaluate(c, tmp_path, progress=False)




def test_a_diverging_step_stops_with_step_and_batch_and_keeps_the_last_good_checkpoint(tmp_path):
    """A real non-finite step: at lr 1e30 the first update blows the weights up, so step 2's loss is
    not finite. Metrics stay on the device between log points; the check runs before every save."""
    c = load_config_file(REPO / "configs" / "test.py")
    c.model.blocks = ("self", "cross")  # short compiles: the loop is what is tested
    c.train.num_steps, c.train.ckpt_every, c.train.log_every = 4, 1, 3
    c.optim.learning_rate = 1e30
    with pytest.raises(FloatingPointError, match="non-finite loss at step 2"):
        train_and_evaluate(c, tmp_path, progress=False)
    bad = json.loads((tmp_path / "nan_batch.json").read_text())
    assert bad["step"] == 2 and isinstance(bad["batch_index"], list) and len(bad["batch_index"]) == 1
    assert (tmp_path / "checkpoints" / "1").is_dir() and not (tmp_path / "checkpoints" / "2").exists()


def test_logging_validation_and_the_best_checkpoint(tmp_path, capsys):
    from psreg_jax.checkpoints import restore_workdir

    c = load_config_file(REPO / "configs" / "test.py")
    c.model.blocks = ("self", "cross")  # short compiles: the loop is what is tested
    c.train.num_steps, c.train.log_every, c.train.ckpt_every = 3, 2, 3
    c.train.eval_every, c.train.eval_pairs = 1, 2
    c.prior.safeguard_min_points = 10**6  # every (ground-truth) prior "fails" the safeguard: rate 1
    out = train_and_evaluate(c, tmp_path, progress=False)
    assert "resumed" not in capsys.readouterr().out
    # metrics.jsonl every log_every steps and at the end; all steps in the history
    rows = [json.loads(l) for l in open(tmp_path / "metrics.jsonl")]
    assert [r["step"] for r in rows] == [2, 3] and [r["step"] for r in out["history"]] == [1, 2, 3]
    assert {"lr", "grad_norm", "moe/layers_0/dropped_fraction"} <= set(rows[0])
    assert rows[1]["loss"] == out["history"][2]["loss"]
    assert all(r["prior_safeguard_rate"] == 1.0 for r in rows)
    events = b"".join(p.read_bytes() for p in (tmp_path / "tensorboard").glob("events.out.tfevents.*"))
    assert b"train/loss" in events and b"train/moe/layers_0/load_e0" in events and b"val/loss" in events
    assert json.loads((tmp_path / "config.json").read_text())["name"] == "test"
    # validation every step; the best checkpoint is the lowest validation loss so far
    val = [json.loads(l) for l in open(tmp_path / "metrics_val.jsonl")]
    assert [v["step"] for v in val] == [1, 2, 3] and all(v["pairs"] == 2 for v in val)
    best_step = min(val, key=lambda v: v["loss"])["step"]
    assert json.loads((tmp_path / "best.json").read_text())["step"] == best_step
    assert restore_workdir(tmp_path, best=True)[2] == best_step
    # an export of the best step, its stored config changed by --set (checked as a config)
    from psreg_jax.checkpoints import load_model
    from psreg_jax.cli.export import main as export_main

    out_file = tmp_path / "best.psreg"
    assert export_main(["--workdir", str(tmp_path), "--best", "--out", str(out_file),
                        "--set", "prior.model_checkpoint=objects_geotransformer", "--set", "prior.iterations=2"]) == 0
    stored = load_model(out_file)[1]
    assert stored.prior.model_checkpoint == "objects_geotransformer" and stored.prior.iterations == 2
    assert export_main(["--workdir", str(tmp_path), "--out", str(out_file), "--set", "prior.iterations=zero"]) == 2
    assert "prior.iterations" in capsys.readouterr().err
    # resuming (the message, no model init, the saved weights): the exported-step test below


@pytest.mark.slow  # one compile of the training step, then a resume that loads it
def test_max_seconds_stops_the_run_and_can_leave_compiles_out(tmp_path, monkeypatch):
    import time

    import psreg_jax.training.loop as loop
    from psreg_jax.runtime.compile_cache import CompileTimer

    class EverythingCompiles(CompileTimer):  # as if every second so far went to XLA compiles
        def __enter__(self):
            self.t0 = time.perf_counter()
            return super().__enter__()

        @property
        def seconds(self):
            return time.perf_counter() - self.t0

        @seconds.setter
        def seconds(self, value):
            pass

    c = load_config_file(REPO / "configs" / "test.py")
    c.model.blocks = ("self", "cross")
    c.train.num_steps, c.train.log_every, c.train.max_seconds = 3, 1, 1e-3
    out = train_and_evaluate(c, tmp_path, progress=False)  # wall time: out after one step
    assert [r["step"] for r in out["history"]] == [1] and out["stopped_early"] and out["compile_s"] is None
    c.train.max_seconds_excludes_compile = True  # the same step program (a resume loads it)
    with monkeypatch.context() as m:
        m.setattr(loop, "CompileTimer", EverythingCompiles)
        out = train_and_evaluate(c, tmp_path, progress=False)
    assert [r["step"] for r in out["history"]] == [2, 3] and not out["stopped_early"] and out["compile_s"] > 0


def test_compile_timer_counts_compiles_while_open():
    from psreg_jax.runtime.compile_cache import CompileTimer

    salt = float(np.random.default_rng().uniform())  # a program no cache holds
    with CompileTimer() as timer:
        jax.jit(lambda x: jnp.sin(x) * salt + jnp.cumsum(x))(jnp.arange(7.0)).block_until_ready()
    assert timer.seconds > 0.0
    seen = timer.seconds
    jax.jit(lambda x: jnp.cos(x) * salt)(jnp.arange(5.0)).block_until_ready()
    assert timer.seconds == seen  # closed: no longer listening


def test_the_best_checkpoint_follows_train_best_metric(tmp_path):
    """best_metric = rre_median keeps the lowest median RRE whatever the loss did; a best.json
    chosen by another figure (or written before best_metric) does not block the new one."""
    from psreg_jax.training import Checkpoints

    (tmp_path / "best.json").write_text(json.dumps({"step": 5, "val_loss": 0.1}))  # an old run's file
    state = {"w": np.zeros(3, np.float32)}
    ckpt = Checkpoints(tmp_path, 3, "rre_median")
    rows = [{"loss": 2.0, "rre_median": 9.0}, {"loss": 1.0, "rre_median": 12.0}, {"loss": 3.0, "rre_median": 4.5}]
    assert [ckpt.offer_best(s, state, {}, r) for s, r in zip((10, 20, 30), rows)] == [True, False, True]
    assert json.loads((tmp_path / "best.json").read_text()) == {"step": 30, "metric": "rre_median", "value": 4.5,
                                                                "val_loss": 3.0}
    ckpt.close()
    again = Checkpoints(tmp_path, 3, "rre_median")
    assert again.best_value == 4.5 and not again.offer_best(40, state, {}, {"loss": 0.5, "rre_median": 5.0})
    again.close()
    by_loss = Checkpoints(tmp_path, 3, "loss")  # the rre-chosen best's loss is the bar to beat
    assert by_loss.best_value == 3.0
    by_loss.close()
    with pytest.raises(ValueError, match="train.best_metric"):
        from psreg_jax.config import config_with, translate
        translate(config_with("train.best_metric=accuracy"))


def test_learning_rate_schedules():
    from psreg_jax.training import lr_schedule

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


def test_a_workdir_written_before_the_typed_configs_still_resumes(tmp_path):
    """model_signature.json of a demo run written by the earlier version (duplicate geometry names,
    explicit radius/sigma): the same network, so the workdir is accepted; another model's is not."""
    from psreg_jax.config import translate
    from psreg_jax.training import prepare_workdir

    old = (REPO / "tests" / "fixtures" / "model_signature_before_typed_configs_demo.json").read_text()
    (tmp_path / "model_signature.json").write_text(old)
    prepare_workdir(translate(load_config_file(REPO / "configs" / "demo.py")), tmp_path)
    (tmp_path / "model_signature.json").write_text(old)
    with pytest.raises(IncompatibleCheckpointError):
        prepare_workdir(translate(load_config_file(REPO / "configs" / "test.py")), tmp_path)


def test_a_resumed_run_loads_its_exported_step_trains_as_the_first_run_did_and_stops_on_sigterm(
        tmp_path, monkeypatch, capsys):
    """Cut back to checkpoint 1, the resumed run takes its step from the artifact and repeats the
    first run's steps; a real SIGTERM to this process at step 2's log point lets step 3 run, saves
    it and stops the run (not killed), restoring the signal handlers."""
    import os
    import shutil
    import signal

    import psreg_jax.training.loop as loop
    import psreg_jax.training.step as step_module
    from psreg_jax.training import Checkpoints, MetricLog

    c = load_config_file(REPO / "configs" / "test.py")
    c.model.blocks = ("self", "cross")  # one shape for every pair (configs/test.py), short compiles
    c.train.num_steps, c.train.ckpt_every, c.train.log_every, c.train.tensorboard = 4, 1, 2, False
    c.train.max_to_keep = 4
    first = train_and_evaluate(c, tmp_path, progress=False)
    assert len(list((tmp_path / "compiled").glob("*.jaxexport"))) == 1
    for step in (2, 3, 4):  # back to checkpoint 1, as if the run had been killed after it
        shutil.rmtree(tmp_path / "checkpoints" / str(step))
    # the resumed process takes the step from the artifact and the state's structure from the
    # checkpoint: tracing the loss or initialising the model would fail the test
    monkeypatch.setattr(step_module, "pair_losses", lambda *a, **k: pytest.fail("the resumed run traced the step"))
    monkeypatch.setattr(loop, "initial_state", lambda *a: pytest.fail("a resumed run initialised the model"))
    write = MetricLog.write

    def write_then_signal(self, rows, prefix="train"):
        write(self, rows, prefix)
        if rows and rows[-1]["step"] == 2:
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(MetricLog, "write", write_then_signal)
    before = signal.getsignal(signal.SIGTERM)
    capsys.readouterr()
    resumed = train_and_evaluate(c, tmp_path, progress=False)
    assert [r["step"] for r in resumed["history"]] == [2, 3] and resumed["stopped_early"]
    np.testing.assert_allclose([r["loss"] for r in resumed["history"]],
                               [r["loss"] for r in first["history"][1:3]], rtol=1e-6)
    np.testing.assert_allclose([r["grad_norm"] for r in resumed["history"]],
                               [r["grad_norm"] for r in first["history"][1:3]], rtol=1e-6)
    out = capsys.readouterr().out
    assert f"resumed from step 1 ({tmp_path.absolute()})" in out and "SIGTERM: saving a checkpoint" in out
    assert "step program loaded ahead" in out  # XLA loaded it while the run restored its state
    assert signal.getsignal(signal.SIGTERM) is before
    ckpt = Checkpoints(tmp_path, 3)
    assert ckpt.latest_step() == 3
    ckpt.close()


def test_the_exported_step_computes_what_the_jitted_step_does(tmp_path):
    from psreg_jax.training.exported_step import ExportedStep

    def step(state, batch):
        new = {"w": state["w"] - 0.1 * batch["x"].sum(0), "n": state["n"] + 1}
        return new, {"loss": jnp.sum(new["w"] ** 2), "mean": jnp.mean(batch["x"])}

    jitted = jax.jit(step, donate_argnums=0)
    state = {"w": jnp.arange(3.0), "n": jnp.zeros((), jnp.int32)}
    batch = {"x": jnp.ones((4, 3))}
    want_state, want = jitted(jax.tree.map(jnp.copy, state), batch)
    exported = ExportedStep(jitted, tmp_path, salt="a")
    got_state, got = exported(jax.tree.map(jnp.copy, state), batch)
    assert got.keys() == want.keys() and exported.loaded == 0
    for a, b in zip(jax.tree.leaves((got_state, got)), jax.tree.leaves((want_state, want))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # a second process (here: object) with the same salt and shapes loads the artifact
    again = ExportedStep(jitted, tmp_path, salt="a")
    np.testing.assert_array_equal(np.asarray(again(jax.tree.map(jnp.copy, state), batch)[1]["loss"]),
                                  np.asarray(want["loss"]))
    assert again.loaded == 1
    # another salt (config) or another shape is another program: a new artifact, not the old one
    other = ExportedStep(jitted, tmp_path, salt="b")
    other(jax.tree.map(jnp.copy, state), batch)
    other(jax.tree.map(jnp.copy, state), {"x": jnp.ones((5, 3))})
    assert other.loaded == 0 and len(list(tmp_path.glob("*.jaxexport"))) == 3


def test_the_prewarmer_loads_the_steps_of_its_config_ahead_and_they_compute_the_same(tmp_path):
    import json

    from psreg_jax.training.exported_step import ExportedStep, StepPrewarmer, artifact_prefix

    def step(state, batch):
        new = {"w": state["w"] * batch["x"].mean(), "n": state["n"] + 1}
        return new, {"loss": jnp.sum(new["w"])}

    jitted = jax.jit(step, donate_argnums=0)
    state = {"w": jnp.arange(3.0) + 1, "n": jnp.zeros((), jnp.int32)}
    batches = [{"x": jnp.full((4, 3), 2.0)}, {"x": jnp.full((6, 3), 3.0)}]
    first = ExportedStep(jitted, tmp_path, salt="a")
    want = [first(jax.tree.map(jnp.copy, state), b) for b in batches]
    ExportedStep(jitted, tmp_path, salt="b")(jax.tree.map(jnp.copy, state), batches[0])
    # an artifact written before the sidecar said its config: loaded when asked, never ahead
    old = ExportedStep(jitted, tmp_path, salt="c")
    old(jax.tree.map(jnp.copy, state), batches[0])
    old_key = next(p.stem for p in tmp_path.glob("*.json") if json.loads(p.read_text())["prefix"] == artifact_prefix("c"))
    (tmp_path / f"{old_key}.json").write_text(json.dumps(["loss"]))

    warm = StepPrewarmer(tmp_path, "a")
    assert len(warm.keys) == 2  # both shapes of config a, nothing of b or c
    warm.wait()  # (a step that comes before the thread starts on its key loads it itself)
    again = ExportedStep(jitted, tmp_path, salt="a", prewarmer=warm)
    for b, (want_state, want_metrics) in zip(batches, want):
        got_state, got_metrics = again(jax.tree.map(jnp.copy, state), b)
        for x, y in zip(jax.tree.leaves((got_state, got_metrics)), jax.tree.leaves((want_state, want_metrics))):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert again.loaded == again.prewarmed == 2
    warm.close()
    assert StepPrewarmer(tmp_path, "c").keys == []
    legacy = ExportedStep(jitted, tmp_path, salt="c", prewarmer=StepPrewarmer(tmp_path, "c"))
    legacy(jax.tree.map(jnp.copy, state), batches[0])
    assert legacy.loaded == 1 and legacy.prewarmed == 0
    assert StepPrewarmer(tmp_path / "missing", "a").keys == []


@pytest.mark.slow  # two training processes: one compiles, the other loads (~1 min here)
def test_a_second_process_on_the_same_workdir_hits_the_persistent_compile_cache(tmp_path):
    """The entry point's own cache (train.compile_cache "auto" -> $PSREG_COMPILE_CACHE), not the
    suite's: a fresh folder, so the first process finds nothing and the second loads its programs."""
    import os

    env = dict(os.environ, PSREG_COMPILE_CACHE=str(tmp_path / "xla"))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    cmd = [sys.executable, "-m", "psreg_jax.train", f"--config={REPO / 'configs' / 'test.py'}",
           f"--workdir={tmp_path / 'run'}", "--config.model.blocks=('self','cross')",
           "--config.train.ckpt_every=1", "--config.train.tensorboard=False"]

    def first_step_line(steps):
        proc = subprocess.run(cmd + [f"--config.train.num_steps={steps}"], capture_output=True, text=True,
                              env=env, timeout=600)
        assert proc.returncode == 0, proc.stderr[-3000:]
        return proc.stdout, next(l for l in proc.stdout.splitlines() if l.startswith("first step"))

    _, line = first_step_line(1)
    assert "(compile cache: 0 hits" in line, line
    assert any((tmp_path / "xla").iterdir())
    out, line = first_step_line(2)  # resumes from checkpoint 1 in a new process
    assert "resumed from step 1" in out, out[-2000:]
    assert int(line.split("compile cache: ")[1].split(" hits")[0]) > 0, line


@pytest.mark.heavy  # three training processes, each compiling (~2-4 min here; make test-heavy)
def test_a_resume_with_the_kernels_switched_off_or_on_recompiles_and_says_why(tmp_path):
    """The exported step is keyed by what model.cpu_kernels resolved to: a workdir trained with the
    CPU kernels resumes with PSREG_KERNELS=0 (and back), in another compile-cache folder too, by
    tracing the step again with one line, never by loading a program that calls unregistered kernels."""
    import os

    from psreg_jax import kernels

    if not kernels.kernels_available():
        pytest.skip(f"the CPU kernels do not build here: {kernels.unavailable_reason()}")
    work = tmp_path / "run"
    cmd = [sys.executable, "-m", "psreg_jax.train", f"--config={REPO / 'configs' / 'test.py'}", f"--workdir={work}",
           "--config.model.blocks=('self','cross')", "--config.train.ckpt_every=1", "--config.train.tensorboard=False",
           "--config.train.num_steps=6", "--config.train.max_seconds=1"]  # one step per process, one schedule

    def run(steps, kernels_on, cache):
        env = dict(os.environ, PSREG_KERNELS="1" if kernels_on else "0", PSREG_COMPILE_CACHE=str(tmp_path / cache))
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert (work / "checkpoints" / str(steps)).is_dir(), proc.stdout[-2000:]
        assert "Traceback" not in proc.stderr and "No FFI handler" not in proc.stderr
        return [line for line in proc.stdout.splitlines() if line.startswith("train: the ")]

    assert run(1, True, "xla_a") == []  # a fresh workdir: nothing to explain
    lines = run(2, False, "xla_b")  # kernels off, another cache folder
    assert len(lines) == 1 and "cpu_kernels kernel -> xla" in lines[0], lines
    lines = run(3, True, "xla_b")  # and back: the kernel build's artifact serves again
    assert lines == []
    metas = [json.loads(p.read_text()) for p in (work / "compiled").glob("*.json")]
    assert sorted(m["computation"]["cpu_kernels"] for m in metas) == ["kernel", "xla"]


def test_a_second_training_on_a_locked_workdir_exits_2_naming_the_holder_and_a_stale_lock_is_taken_over(tmp_path):
    import os

    from psreg_jax.training import WorkdirLock

    work = tmp_path / "run"
    work.mkdir()
    lock = WorkdirLock(work).acquire()  # this process plays the running training
    try:
        proc = subprocess.run(CMD + [f"--workdir={work}"], capture_output=True, text=True, timeout=300)
        assert proc.returncode == 2, proc.stderr[-2000:]
        err = proc.stderr.strip()
        assert err.startswith("train: error: ") and err.count("\n") == 0 and f"pid {os.getpid()}" in err
        assert not (work / "checkpoints").exists()
    finally:
        lock.release()
    # a lock file left by a killed run (nobody holds the flock): taken over
    (work / "train.lock").write_text("pid 999999 on elsewhere\n")
    again = WorkdirLock(work).acquire()
    assert f"pid {os.getpid()}" in (work / "train.lock").read_text()
    again.release()


@pytest.mark.slow  # two short trainings in this process (~1.5 min here)
def test_a_damaged_latest_checkpoint_resumes_from_the_one_before_with_one_line(tmp_path, capsys):
    c = load_config_file(REPO / "configs" / "test.py")
    c.model.blocks = ("self", "cross")
    c.train.num_steps, c.train.ckpt_every, c.train.log_every, c.train.tensorboard = 2, 1, 1, False
    train_and_evaluate(c, tmp_path, progress=False)
    latest = tmp_path / "checkpoints" / "2"
    files = sorted(p for p in latest.rglob("*") if p.is_file() and p.stat().st_size > 64)
    assert files
    for p in files:  # truncated to a few bytes, as by a full disk or a copy cut short
        p.write_bytes(p.read_bytes()[:16])
    capsys.readouterr()
    c.train.num_steps = 3
    out = train_and_evaluate(c, tmp_path, progress=False)
    text = capsys.readouterr().out
    lines = [l for l in text.splitlines() if "is unreadable" in l]
    assert len(lines) == 1 and lines[0].startswith("train: checkpoint 2 is unreadable"), text[-2000:]
    assert "resumed from step 1" in text
    assert (tmp_path / "checkpoints_damaged" / "2").is_dir() and (tmp_path / "checkpoints" / "3").is_dir()
    assert out is not None


@pytest.mark.slow  # three training processes (~3 min here)
def test_a_run_with_pipeline_workers_killed_mid_run_resumes_to_the_same_losses(tmp_path):
    """data.workers = 2 (grain worker processes, their iterator state in every checkpoint): SIGKILL
    after checkpoint 2, resume, and every step's loss equals an uninterrupted run's."""
    import os
    import signal
    import time

    args = ["--config.data.workers=2", "--config.model.blocks=('self','cross')", "--config.train.num_steps=6",
            "--config.train.ckpt_every=2", "--config.train.log_every=1", "--config.train.tensorboard=False"]

    def losses(work):
        rows = {}
        for line in (work / "metrics.jsonl").read_text().splitlines():
            row = json.loads(line)
            rows[row["step"]] = row["loss"]  # a resumed run rewrites the steps after its checkpoint
        return rows

    ref = tmp_path / "ref"
    proc = subprocess.run(CMD + [f"--workdir={ref}", *args], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    killed = tmp_path / "killed"
    p = subprocess.Popen(CMD + [f"--workdir={killed}", *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         start_new_session=True)
    deadline = time.time() + 600
    while not (killed / "checkpoints" / "2").is_dir() and time.time() < deadline and p.poll() is None:
        time.sleep(0.2)
    assert p.poll() is None, "the run ended before it could be killed"
    os.killpg(p.pid, signal.SIGKILL)  # the trainer and its grain workers
    p.wait(timeout=60)
    proc = subprocess.run(CMD + [f"--workdir={killed}", *args], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "resumed from step" in proc.stdout
    a, b = losses(ref), losses(killed)
    assert sorted(a) == sorted(b) == list(range(1, 7))
    assert all(a[s] == b[s] for s in a), (a, b)


@pytest.mark.heavy  # four training processes (~2 min here; make test-heavy)
def test_the_kill_loop_survives_its_kills_with_identical_losses(tmp_path):
    proc = subprocess.run([sys.executable, str(REPO / "experiments" / "kill_loop.py"), "--steps", "5", "--kills", "2",
                           "--workdir", str(tmp_path), "--json", "--config.model.blocks=('self','cross')"],
                          capture_output=True, text=True, timeout=1500)
    assert proc.returncode == 0, proc.stderr[-3000:]
    row = json.loads(proc.stdout)[0]
    assert row["kills"] == 2 and row["steps_compared"] == 5 and row["max_loss_difference"] == 0.0
