import jax
import jax.numpy as jnp
import numpy as np

from psreg_jax.config import LossConfig
from psreg_jax.losses import overlap_circle_loss, point_matching_nll

LC = LossConfig()
CIRCLE = (LC.positive_margin, LC.negative_margin, LC.positive_optimal, LC.negative_optimal, LC.log_scale,
          LC.positive_overlap)


def reference_circle_loss(ref, src, corr, ov, pm=0.1, nm=1.4, po=0.1, no=1.4, s=24.0, thr=0.1):
    """GeoTransformer's CoarseMatchingLoss + weighted_circle_loss, transcribed to NumPy (float64)."""
    d = np.sqrt(np.maximum(2 - 2 * ref @ src.T, 0))
    o = np.zeros_like(d)
    o[corr[:, 0], corr[:, 1]] = ov
    pos, neg = o > thr, o == 0
    pos_w = np.maximum(0, d - 1e5 * (~pos) - po) * np.sqrt(o * pos)
    neg_w = np.maximum(0, no - (d + 1e5 * (~neg)))
    lse = lambda x, ax: np.log(np.sum(np.exp(x), axis=ax))
    sp = lambda x: np.log1p(np.exp(x))
    lr = sp(lse(s * (d - pm) * pos_w, 1) + lse(s * (nm - d) * neg_w, 1)) / s
    lc = sp(lse(s * (d - pm) * pos_w, 0) + lse(s * (nm - d) * neg_w, 0)) / s
    rm = pos.any(1) & neg.any(1)
    cm = pos.any(0) & neg.any(0)
    return (lr[rm].mean() + lc[cm].mean()) / 2


def _feats(rng, n, dim=8):
    f = rng.normal(size=(n, dim))
    return f / np.linalg.norm(f, axis=1, keepdims=True)


def test_circle_loss_matches_reference_and_ignores_padding():
    rng = np.random.default_rng(0)
    ref, src = _feats(rng, 7), _feats(rng, 5)
    corr = np.array([[0, 0], [1, 2], [2, 2], [4, 1], [6, 4], [3, 3]])
    ov = np.array([0.5, 0.3, 0.05, 0.9, 0.2, 0.12])  # (2, 2) is neither positive nor negative
    want = reference_circle_loss(ref, src, corr, ov)
    pad_r = np.concatenate([ref, _feats(rng, 3)])
    pad_s = np.concatenate([src, _feats(rng, 4)])
    g = 10
    gi = np.zeros((g, 2), int)
    gi[: len(corr)] = corr
    go = np.zeros(g)
    go[: len(ov)] = ov
    got = overlap_circle_loss(jnp.asarray(pad_r, jnp.float32), jnp.asarray(pad_s, jnp.float32),
                              jnp.arange(10) < 7, jnp.arange(9) < 5, gi[:, 0], gi[:, 1],
                              jnp.asarray(go, jnp.float32), jnp.arange(g) < len(corr), *CIRCLE)
    np.testing.assert_allclose(float(got), want, rtol=1e-5)
    # the margins are the config's: other values give the reference's loss with those values
    other = reference_circle_loss(ref, src, corr, ov, pm=0.2, nm=1.2, s=16.0)
    got = overlap_circle_loss(jnp.asarray(pad_r, jnp.float32), jnp.asarray(pad_s, jnp.float32),
                              jnp.arange(10) < 7, jnp.arange(9) < 5, gi[:, 0], gi[:, 1],
                              jnp.asarray(go, jnp.float32), jnp.arange(g) < len(corr), 0.2, 1.2, 0.1, 1.4, 16.0, 0.1)
    np.testing.assert_allclose(float(got), other, rtol=1e-5)


def test_circle_loss_gradient_is_finite_and_nonzero():
    rng = np.random.default_rng(1)
    ref, src = jnp.asarray(_feats(rng, 6), jnp.float32), jnp.asarray(_feats(rng, 6), jnp.float32)
    src = src.at[0].set(ref[0])  # a positive at distance 0
    args = (jnp.ones(6, bool), jnp.ones(6, bool), jnp.array([0, 1]), jnp.array([0, 1]),
            jnp.array([0.8, 0.4]), jnp.ones(2, bool), *CIRCLE)
    g = jax.grad(lambda r: overlap_circle_loss(r, src, *args))(ref)
    assert np.isfinite(np.asarray(g)).all() and float(jnp.abs(g).max()) > 0


def test_point_matching_nll_by_hand():
    # one patch pair, K = 2: ref slot 0 matches src slot 1; ref slot 1 and src slot 0 are unmatched
    ref = jnp.array([[[0.0, 0, 0], [1.0, 0, 0]]])
    src = jnp.array([[[5.0, 5, 5], [0.01, 0, 0]]])
    la = jnp.log(jnp.array([[[0.1, 0.6, 0.3], [0.2, 0.2, 0.6], [0.5, 0.1, 0.4]]]))
    masks = jnp.ones((1, 2), bool)
    loss = point_matching_nll(la, ref, src, masks, masks, jnp.eye(4), 0.05)
    want = -np.mean(np.log([0.6, 0.6, 0.5]))  # (0,1), (1,dustbin), (dustbin,0)
    np.testing.assert_allclose(float(loss), want, rtol=1e-6)
    # a masked src slot is never labelled
    loss2 = point_matching_nll(la, ref, src, masks, jnp.array([[False, True]]), jnp.eye(4), 0.05)
    np.testing.assert_allclose(float(loss2), -np.mean(np.log([0.6, 0.6])), rtol=1e-6)
    # a radius below 0.01 m leaves (0, 1) unmatched: every valid slot goes to a dustbin
    loss3 = point_matching_nll(la, ref, src, masks, masks, jnp.eye(4), 0.005)
    np.testing.assert_allclose(float(loss3), -np.mean(np.log([0.3, 0.6, 0.5, 0.1])), rtol=1e-6)
