"""model.dtype = "bfloat16": bf16 matmuls and activations, float32 weights, gradients, routers,
Sinkhorn, LGR and losses; close to the float32 model on the same weights."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psreg_jax.config import apply_overrides, load_config_file, translate
from psreg_jax.data.pipeline import make_dataset
from psreg_jax.data.registry import make_source
from psreg_jax.registration.inference import init_variables
from psreg_jax.losses import registration_losses
from psreg_jax.model.geotransformer import GeoTransformer

from conftest import REPO


@pytest.fixture(scope="module")
def setup():
    cfg = translate(apply_overrides(load_config_file(REPO / "configs" / "test.py"),
                                    ["model.blocks=('self','cross')"]))
    loaded = next(iter(make_dataset(make_source(cfg), cfg)))
    variables = init_variables(cfg.model, loaded.batch, seed=0)
    return cfg, loaded.batch.pair(0), variables


def _run(cfg, pair, variables, dtype, grads=True):
    model_cfg = cfg.model.replace(dtype=dtype)
    t = pair.targets

    def loss(params):
        out, inter = GeoTransformer(model_cfg).apply(
            {**variables, "params": params}, pair.pyramid, pair.prior,
            (t.target_ref_idx, t.target_src_idx, t.target_mask), train=True, mutable=["intermediates"])
        total, metrics = registration_losses(out, pair.pyramid, t, dataclasses.replace(cfg.loss))
        return total, (out, inter["intermediates"], metrics)

    if not grads:
        total, (out, inter, metrics) = jax.jit(loss)(variables["params"])
        return float(total), out, inter, metrics, None
    (total, (out, inter, metrics)), g = jax.jit(jax.value_and_grad(loss, has_aux=True))(variables["params"])
    return float(total), out, inter, metrics, g


@pytest.mark.slow  # a bf16 training-step compile: ~65 s here
def test_bfloat16_computes_in_bf16_and_keeps_float32_where_it_must(setup):
    cfg, pair, variables = setup
    f32 = _run(cfg, pair, variables, "float32", grads=False)
    bf16 = _run(cfg, pair, variables, "bfloat16")
    _, out, inter, metrics, grads = bf16
    assert inter["backbone"]["out:encoder1_1"][0].dtype == jnp.bfloat16
    assert inter["transformer"]["transformer"]["out:layer0"][0].dtype == jnp.bfloat16
    for key in ("feats_c", "feats_f", "matching_scores", "transform", "corr_scores"):
        assert out[key].dtype == jnp.float32, key
    assert all(g.dtype == jnp.float32 for g in jax.tree.leaves(grads))
    assert np.isfinite(bf16[0]) and all(np.isfinite(float(v)) for v in jax.tree.leaves(metrics))
    # same weights, same batch: bf16 moves the loss and its terms by well under a few per cent
    assert bf16[0] == pytest.approx(f32[0], rel=0.03)
    for key in ("coarse_loss", "fine_loss"):
        assert float(metrics[key]) == pytest.approx(float(f32[3][key]), rel=0.05), key
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grads))


def test_a_bad_dtype_is_refused():
    from psreg_jax.checks import ConfigError

    with pytest.raises(ConfigError, match="model.dtype = 'float16'"):
        translate(apply_overrides(load_config_file(REPO / "configs" / "test.py"), ["model.dtype=float16"]))
