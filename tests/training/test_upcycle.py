"""train.init_upcycle: a MoE model starts from a dense model's FFNs (sparse upcycling)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psreg_jax.checks import ConfigError
from psreg_jax.checkpoints import CheckpointError
from psreg_jax.model.config import MoEConfig, Router
from psreg_jax.model.moe import SwitchMoE
from psreg_jax.training.state import pretrained_variables, upcycled


def test_an_upcycled_switch_layer_with_a_fresh_router_computes_the_dense_ffn():
    """Experts tiled from the FFN, outputs scaled by E: with a router that has not learned yet
    (zero logits, the gate is exactly 1/E) and room for every token, y = FFN(x)."""
    rng = np.random.default_rng(0)
    d, f, e, s = 8, 16, 4, 12
    dense = {"['expand']['kernel']": rng.normal(size=(d, f)).astype(np.float32),
             "['expand']['bias']": rng.normal(size=f).astype(np.float32),
             "['squeeze']['kernel']": rng.normal(size=(f, d)).astype(np.float32),
             "['squeeze']['bias']": rng.normal(size=d).astype(np.float32)}
    got = {"['layer']" + k: v for k, v in dense.items()}
    shapes = {"w1": (e, d, f), "b1": (e, f), "w2": (e, f, d), "b2": (e, d)}
    params = {k: upcycled(f"['layer']['moe']['{k}']", np.zeros(shp, np.float32), got) for k, shp in shapes.items()}
    assert all(v is not None and v.shape == shapes[k] for k, v in params.items())
    np.testing.assert_array_equal(params["w1"][2], dense["['expand']['kernel']"])
    np.testing.assert_allclose(params["w2"][1], e * dense["['squeeze']['kernel']"])
    params["router"] = np.zeros((d, e), np.float32)
    moe = SwitchMoE(MoEConfig(router=Router.VANILLA, num_experts=e, capacity_factor_eval=None), f)
    x = rng.normal(size=(s, d)).astype(np.float32)
    y, _ = moe.apply({"params": params}, jnp.asarray(x), jnp.ones(s, bool))
    h = np.maximum(x @ dense["['expand']['kernel']"] + dense["['expand']['bias']"], 0)
    np.testing.assert_allclose(np.asarray(y), h @ dense["['squeeze']['kernel']"] + dense["['squeeze']['bias']"],
                               rtol=1e-5, atol=1e-4)
    assert upcycled("['layer']['moe']['router']", params["router"], got) is None  # the router stays fresh
    assert upcycled("['other']['moe']['w1']", np.zeros(shapes["w1"]), got) is None  # no FFN there


def test_the_shipped_psreg_architecture_upcycles_from_the_shipped_geotransformer():
    """Every expert of the object PSReg model from objects_geotransformer's FFN of its layer; the
    router and the prior embedding fresh; without init_from_partial the flag is refused."""
    from psreg_jax.registration.api import expected_variables
    from psreg_jax.config import apply_overrides, load_config_file, translate

    cfg = translate(load_config_file("configs/objects.py"))
    expected = jax.tree.map(lambda s: np.full(s.shape, 7.0, s.dtype), expected_variables(cfg))
    got, report = pretrained_variables("objects_geotransformer", expected, partial=True, upcycle=True)
    flat = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_flatten_with_path(got["params"])[0]}
    moe_layers = {k.split("['moe']")[0] for k in flat if "['moe']['w1']" in k}
    assert moe_layers and {k.split("['moe']")[0] for k in report["upcycled"]} == moe_layers
    assert all(k.endswith(("['w1']", "['b1']", "['w2']", "['b2']")) for k in report["upcycled"])
    assert any("router" in k for k in report["fresh"]) and any("pce" in k for k in report["fresh"])
    assert not any("expand" in k or "squeeze" in k for k in report["ignored"])  # the FFNs were used
    layer = sorted(moe_layers)[0]
    w1 = flat[layer + "['moe']['w1']"]
    assert np.array_equal(w1[0], w1[-1]) and not np.all(w1 == 7.0)
    _, plain = pretrained_variables("objects_geotransformer", expected, partial=True)
    assert not plain["upcycled"] and report["copied_fraction"] > plain["copied_fraction"]
    with pytest.raises(CheckpointError, match="init_from_partial"):
        pretrained_variables("objects_geotransformer", expected, upcycle=True)
    with pytest.raises(ConfigError, match="init_upcycle"):
        translate(apply_overrides(load_config_file("configs/objects.py"),
                                  ["train.init_from='objects_geotransformer'", "train.init_upcycle=True"]))
