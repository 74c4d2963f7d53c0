"""The GPU path without a GPU: the jitted registration function and the training step, exported on
this CPU for cuda and tpu (jax.export), in float32 and bfloat16, hold no CPU custom call. The same
export for the CPU does hold the kernels' calls, so the check can fail."""

import dataclasses
import re

import jax
import pytest

from psreg_jax import kernels
from psreg_jax.config import apply_overrides, load_config_file, translate
from psreg_jax.data.pipeline import make_dataset
from psreg_jax.data.registry import make_source
from psreg_jax.registration.inference import init_variables, registration_fn
from psreg_jax.runtime.distributed import training_mesh
from psreg_jax.training import initial_state, make_optimizer, make_train_step

from conftest import REPO

CPU_TARGETS = re.compile(r"custom_call @(psreg_[a-z_]+)")


@pytest.fixture(scope="module")
def setup():
    cfg = translate(apply_overrides(load_config_file(REPO / "configs" / "test.py"),
                                    ["model.blocks=('self','cross')"]))
    loaded = next(iter(make_dataset(make_source(cfg), cfg)))
    return cfg, loaded


def _custom_calls(exported) -> set[str]:
    return set(CPU_TARGETS.findall(exported.mlir_module()))


def _inference_export(cfg, loaded, platform, dtype):
    model_cfg = cfg.model.replace(dtype=dtype)
    variables = init_variables(model_cfg, loaded.batch, seed=0)
    with kernels.target_platforms((platform,)):
        return jax.export.export(registration_fn(model_cfg), platforms=[platform],
                                 disabled_checks=kernels.export_checks())(variables, loaded.batch)


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_the_registration_function_exports_for_gpu_and_tpu_without_cpu_kernels(setup, dtype):
    cfg, loaded = setup
    for platform in ("cuda", "tpu"):
        exported = _inference_export(cfg, loaded, platform, dtype)
        assert exported.platforms == (platform,) and not _custom_calls(exported), platform
    if dtype == "float32" and kernels.kernels_available():  # the control: a CPU export calls them
        assert _custom_calls(_inference_export(cfg, loaded, "cpu", dtype))


@pytest.mark.slow  # four training-step lowerings (~1-2 min here)
@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_the_train_step_exports_for_gpu_and_tpu_without_cpu_kernels(setup, dtype):
    cfg, loaded = setup
    cfg = dataclasses.replace(cfg, model=cfg.model.replace(dtype=dtype))
    tx = make_optimizer(cfg, 10)
    mesh = training_mesh(cfg.data.batch_size)
    state = initial_state(cfg, loaded, tx)
    for platform in ("cuda", "tpu"):
        with kernels.target_platforms((platform,)):
            step = make_train_step(cfg, tx, mesh, state)
            exported = jax.export.export(step, platforms=[platform],
                                         disabled_checks=kernels.export_checks())(state, loaded.batch)
        assert not _custom_calls(exported), platform
    if dtype == "float32" and kernels.kernels_available():
        step = make_train_step(cfg, tx, mesh, state)
        assert _custom_calls(jax.export.export(step, platforms=["cpu"],
                                               disabled_checks=kernels.export_checks())(state, loaded.batch))
