import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psreg_jax.model.attention import AttentionOutput
from psreg_jax.model.config import Dispatcher, MoEConfig
from psreg_jax.model.moe import SwitchMoE, expert_capacity, load_balancing_loss, switch_route


def moe(num_experts, expert_dim, dispatcher="index", **kw):
    return SwitchMoE(MoEConfig(num_experts=num_experts, dispatcher=Dispatcher(dispatcher), **kw), expert_dim)


def _apply(layer, x, mask, prior=None, train=False, seed=0):
    params = layer.init(jax.random.key(seed), x, mask, prior, train)
    return layer.apply(params, x, mask, prior, train), params


def test_capacity_formula():
    assert expert_capacity(100, 8, 1.25) == 16
    assert expert_capacity(10, 8, 1.25) == 4  # min capacity
    assert int(expert_capacity(jnp.int32(100), 8, 2.0)) == 25
    assert expert_capacity(37, 8, None) == 37


def test_capacity_overflow_drops_exactly_the_later_tokens():
    # every token prefers expert 2: the first c valid tokens in order are kept, the rest dropped
    logits = jnp.tile(jnp.array([0.0, 0.0, 5.0, 0.0]), (12, 1))
    mask = jnp.array([True] * 3 + [False] * 2 + [True] * 7)  # 10 valid tokens
    dispatcher, metrics = switch_route(logits, mask, capacity=4, buffer_size=6)
    kept, slot = np.asarray(dispatcher.kept), np.asarray(dispatcher.slot)
    valid_order = np.flatnonzero(np.asarray(mask))
    np.testing.assert_array_equal(np.flatnonzero(kept), valid_order[:4])
    np.testing.assert_array_equal(slot[kept], 2 * 6 + np.arange(4))
    assert np.all(slot[~kept] == 4 * 6)
    assert float(metrics["dropped_fraction"]) == pytest.approx(0.6)  # 6 of the 10 valid tokens
    np.testing.assert_array_equal(np.asarray(metrics["expert_index"]), np.where(np.asarray(mask), 2, -1))


def test_padding_changes_neither_outputs_nor_losses():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(20, 16)), jnp.float32)
    prior = jnp.asarray(rng.normal(size=(20, 16)), jnp.float32)
    layer = moe(4, 32, capacity_factor_eval=1.0)
    (y, aux), params = _apply(layer, x, jnp.ones(20, bool), prior)
    pad = 13
    xp = jnp.concatenate([x[:7], jnp.asarray(rng.normal(size=(pad, 16)), jnp.float32), x[7:]])
    pp = jnp.concatenate([prior[:7], jnp.zeros((pad, 16)), prior[7:]])
    mp = jnp.concatenate([jnp.ones(7, bool), jnp.zeros(pad, bool), jnp.ones(13, bool)])
    yp, auxp = layer.apply(params, xp, mp, pp, False)
    keep = np.asarray(mp)
    np.testing.assert_allclose(np.asarray(yp)[keep], np.asarray(y), atol=1e-6)
    assert np.all(np.asarray(yp)[~keep] == 0)
    for k in ("load_balancing_loss", "router_z_loss", "dropped_fraction", "router_entropy", "expert_load"):
        np.testing.assert_allclose(np.asarray(auxp[k]), np.asarray(aux[k]), atol=1e-6, err_msg=k)
    assert int(auxp["capacity"]) == int(aux["capacity"])  # padding takes no capacity
    assert float(aux["dropped_fraction"]) > 0  # capacity factor 1.0 really drops something here


@pytest.mark.parametrize("dispatcher", ["index", "einsum"])
def test_single_expert_unlimited_capacity_is_the_dense_ffn(dispatcher):
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(9, 16)), jnp.float32)
    layer = moe(1, 32, dispatcher, capacity_factor_eval=None)
    (y, _), params = _apply(layer, x, jnp.ones(9, bool))
    p = params["params"]
    dense = jax.nn.relu(x @ p["w1"][0] + p["b1"][0]) @ p["w2"][0] + p["b2"][0]
    np.testing.assert_allclose(np.asarray(y), np.asarray(dense), atol=1e-5)
    # and inside the FFN block (residual + LayerNorm) it reproduces AttentionOutput
    ffn = AttentionOutput(16)
    fp = {"params": {"expand": {"kernel": p["w1"][0], "bias": p["b1"][0]},
                     "squeeze": {"kernel": p["w2"][0], "bias": p["b2"][0]},
                     "norm": {"scale": jnp.ones(16), "bias": jnp.zeros(16)}}}
    ln = jax.nn.standardize(x + y, axis=-1, epsilon=1e-5)
    np.testing.assert_allclose(np.asarray(ffn.apply(fp, x)), np.asarray(ln), atol=1e-4)


def test_einsum_and_index_dispatch_agree():
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(30, 8)), jnp.float32)
    mask = jnp.asarray(rng.random(30) > 0.2)
    a = moe(4, 16, capacity_factor_eval=0.8, dispatcher="index")
    b = moe(4, 16, capacity_factor_eval=0.8, dispatcher="einsum")
    (ya, _), params = _apply(a, x, mask)
    yb, _ = b.apply(params, x, mask, None, False)
    np.testing.assert_allclose(np.asarray(ya), np.asarray(yb), atol=1e-5)


def test_load_balancing_loss_minimum_for_uniform_routing():
    e = 4
    probs = jnp.full((8, e), 1.0 / e)
    expert = jnp.arange(8) % e
    loss, load = load_balancing_loss(probs, expert, jnp.ones(8, bool))
    assert float(loss) == pytest.approx(1.0)
    np.testing.assert_allclose(np.asarray(load), 0.25)
    skewed, _ = load_balancing_loss(jax.nn.one_hot(jnp.zeros(8, int), e), jnp.zeros(8, int), jnp.ones(8, bool))
    assert float(skewed) == pytest.approx(4.0)


def test_gradients_reach_router_and_experts():
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(size=(16, 8)), jnp.float32)
    prior = jnp.asarray(rng.normal(size=(16, 8)), jnp.float32)
    layer = moe(4, 16, capacity_factor_train=2.0)
    params = layer.init(jax.random.key(0), x, jnp.ones(16, bool), prior, True)

    def loss(p):
        y, aux = layer.apply(p, x, jnp.ones(16, bool), prior, True)
        return jnp.sum(y**2) + 0.01 * aux["load_balancing_loss"]

    g = jax.grad(loss)(params)["params"]
    for name in ("router", "w1", "b1", "w2", "b2"):
        assert float(jnp.abs(g[name]).max()) > 0, name
