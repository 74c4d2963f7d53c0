"""The public JAX surface: (config, variables) from a model, prepare_batch, and the registration
function inside the user's nested jit, vmap over pairs and grad with respect to the points."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import psreg_jax
from psreg_jax.config import Config, load_config_file, translate
from psreg_jax.data.synthetic import fragment_pair
from psreg_jax.registration.inference import init_variables

from conftest import REPO


@pytest.fixture(scope="module")
def tiny():
    """The tiny PSReg test config, two pairs with their ground truth as prior, random variables."""
    config = translate(load_config_file(REPO / "configs" / "test.py"))
    pairs = [fragment_pair(1200, seed=s) for s in (11, 12)]
    batch = psreg_jax.prepare_batch(config, [(r, s) for r, s, _ in pairs], prior_transforms=[t for *_, t in pairs])
    return config, batch, init_variables(config.model, batch)


def test_the_function_runs_inside_a_users_jit_and_vmap(tiny):
    config, batch, variables = tiny
    fn = psreg_jax.registration_fn(config)
    out = fn(variables, batch)
    assert out.transform.shape == (2, 4, 4) and out.valid.shape == (2,)

    # a user's jit around a vmap over pairs: [2, 1, ...] (two one-pair batches of one bucket). With
    # random weights LGR's hypotheses nearly tie, so float reordering may pick another one: the
    # correspondences and their scores are compared, and each transform is a rigid motion.
    single = [jax.tree.map(lambda a, i=i: a[i:i + 1], batch) for i in range(2)]
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *single)
    mapped = jax.jit(lambda v, s: jax.vmap(lambda b: fn(v, b))(s))(variables, stacked)
    for key in ("ref_corr_points", "src_corr_points", "corr_scores", "corr_valid", "node_corr_scores"):
        np.testing.assert_allclose(np.asarray(getattr(mapped, key))[:, 0], np.asarray(getattr(out, key)), atol=1e-4,
                                   err_msg=key)
    rot = np.asarray(mapped.transform)[:, 0, :3, :3]
    np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rot.shape), atol=1e-4)


def test_grad_with_respect_to_the_input_points_is_finite(tiny):
    config, batch, variables = tiny
    fn = psreg_jax.registration_fn(config)

    f = config.pyramid.fine_stage  # the points the correspondences (and so the transform) are made of

    def translation_norm(fine_points):
        points = (*batch.pyramid.points[:f], fine_points, *batch.pyramid.points[f + 1:])
        moved = batch.replace(pyramid=dataclasses.replace(batch.pyramid, points=points))
        return jnp.sum(fn(variables, moved).transform[:, :3, 3] ** 2)

    g = jax.jit(jax.grad(translation_norm))(batch.pyramid.points[f])
    assert g.shape == batch.pyramid.points[f].shape
    assert np.isfinite(np.asarray(g)).all() and np.abs(np.asarray(g)).max() > 0
    # padded rows do not reach the result
    pad = ~np.asarray(batch.pyramid.masks[f])
    assert pad.any() and np.all(np.asarray(g)[pad] == 0)


def test_load_model_gives_a_typed_config_and_its_variables():
    config, variables = psreg_jax.load_model("objects")
    assert isinstance(config, Config) and config.model.needs_prior
    assert "params" in variables
    ref, src, t = fragment_pair(600, seed=3)
    with pytest.raises(ValueError, match="prior_transforms"):
        psreg_jax.prepare_batch(config, [(ref, src)])
    with pytest.raises(ValueError, match="2 prior transforms for 1 pairs"):
        psreg_jax.prepare_batch(config, [(ref, src)], prior_transforms=[t, t])
    first, _ = psreg_jax.load_model("objects_geotransformer")
    assert not first.model.needs_prior


def test_prepare_batch_names_bad_input(tiny):
    config = tiny[0]
    ref, src, t = fragment_pair(600, seed=3)
    with pytest.raises(ValueError, match="at least one"):
        psreg_jax.prepare_batch(config, [])
    bad = src.copy()
    bad[5, 1] = np.nan
    with pytest.raises(ValueError, match="pair 0 src"):
        psreg_jax.prepare_batch(config, [(ref, bad)], prior_transforms=[t])
