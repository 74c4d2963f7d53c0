"""The structure embedding computed once: for the passes on one pair, and for many sources against
one reference (the pose search); the batched passes give each pair's own."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from psreg_jax.config import load_config_file, translate
from psreg_jax.data.synthetic import fragment_pair
from psreg_jax.geometry import build_pair_pyramid, collate_pairs
from psreg_jax.geometry.pyramid import pair_bucket_sizes
from psreg_jax.priors import prior_arrays
from psreg_jax.registration.inference import (init_variables, iterative_registration_batch, ref_rows_fn,
                                              register_batch, registration_fn_given_ref_rows,
                                              registration_fn_given_rows, rows_fit, structure_rows_fn)
from psreg_jax.registration.pose_search import estimate_many

from conftest import REPO


def rigid(seed: int) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    t[:3, 3] = np.random.default_rng(seed).uniform(-0.5, 0.5, 3)
    return t


def moved(points, t):
    return points @ t[:3, :3].T + t[:3, 3]


@pytest.fixture(scope="module")
def setup():
    surface = load_config_file(REPO / "configs" / "test.py")
    surface.model.blocks = ("self", "cross", "self")
    c = translate(surface)
    ref, src, gt = fragment_pair(1500, seed=3)
    pair = build_pair_pyramid(ref, src, c.pyramid)
    batch = collate_pairs([pair], c.bucket, priors=[prior_arrays(pair, gt, c.prior)])
    return c, (ref, src, gt), init_variables(c.model, batch)


def _batch(c, ref, sources, priors):
    pairs = [build_pair_pyramid(ref, s, c.pyramid) for s in sources]
    return collate_pairs(pairs, c.bucket, priors=[prior_arrays(p, t, c.prior) for p, t in zip(pairs, priors)])


def test_given_rows_and_given_reference_rows_change_nothing(setup):
    c, (ref, src, gt), variables = setup
    moves = [rigid(s) for s in (1, 2, 3)]
    batch = _batch(c, ref, [moved(src, m) for m in moves], [gt @ np.linalg.inv(m) for m in moves])
    assert rows_fit(c.model, batch)
    n = batch.pyramid.points[-1].shape[2]
    per_pair_mb = 2 * n * n * c.model.transformer_hidden_dim * 4 / 2**20
    small = c.model.replace(embedding_memory_mb=2.5 * per_pair_mb)  # the budget counts every pair of the batch
    assert rows_fit(small, batch, pairs=1) and not rows_fit(small, batch)
    plain = register_batch(variables, batch, c.model)
    rows = structure_rows_fn(c.model)(variables, batch)
    assert rows.shape == (3, 2, n, n, c.model.transformer_hidden_dim)
    ref_rows = ref_rows_fn(c.model)(variables, batch)
    np.testing.assert_allclose(np.asarray(rows[1, 0]), np.asarray(ref_rows), atol=1e-6)  # one reference
    for out in (registration_fn_given_rows(c.model)(variables, batch, rows),
                registration_fn_given_ref_rows(c.model)(variables, batch, ref_rows)):
        np.testing.assert_allclose(np.asarray(out.transform), plain.transform, atol=1e-4)
        np.testing.assert_array_equal(np.asarray(out.valid), plain.valid)
        np.testing.assert_array_equal(np.asarray(out.corr_valid), plain.corr_valid)


def test_estimate_many_shares_the_reference_and_keeps_each_answer(setup):
    c, (ref, src, gt), variables = setup
    surface = load_config_file(REPO / "configs" / "test.py")  # a first model: no prior
    surface.model.moe, surface.model.one_way_attention = "none", False
    surface.prior.train_source = surface.prior.eval_source = "none"
    first = translate(surface)
    sources = [moved(src, rigid(s)) for s in (1, 2, 3)]
    assert not first.model.needs_prior
    pairs = [build_pair_pyramid(ref, s, first.pyramid) for s in sources]
    sizes = pair_bucket_sizes(pairs, first.bucket)
    v = init_variables(first.model, collate_pairs(pairs[:1], first.bucket))
    alone = register_batch(v, collate_pairs(pairs, first.bucket, sizes=sizes), first.model).transform
    np.testing.assert_allclose(np.stack(estimate_many(v, first, ref, sources, batch_size=3)), alone, atol=1e-4)


def test_batched_passes_are_the_passes_of_each_pair(setup):
    """Each pair's passes do not depend on its partners or its place in the batch (random weights
    make a model whose answer can flip between two compiled batch sizes, so B is fixed here), each
    pass starts from the previous valid estimate, and the last pass carries every output."""
    c, (ref, src, gt), variables = setup
    moves = [rigid(s) for s in (4, 5, 6)]
    pairs = [build_pair_pyramid(ref, moved(src, m), c.pyramid) for m in moves]
    priors = [gt @ np.linalg.inv(m) for m in moves]
    sizes = pair_bucket_sizes(pairs, c.bucket)

    def run(order):
        out = iterative_registration_batch(variables, c.model, [pairs[i] for i in order], [priors[i] for i in order],
                                           c.prior, c.bucket, 3, sizes, batch_size=4)
        assert len(out) == len(order)
        return dict(zip(order, out))

    a, b, alone = run([0, 1, 2]), run([2, 0]), run([1])  # filled up to 4 with repeats of the last
    for i, passes in a.items():
        for other in [r[i] for r in (b, alone) if i in r]:
            for x, y in zip(passes, other):
                np.testing.assert_allclose(x["transform"], y["transform"], atol=1e-5)
                assert x["valid"] == y["valid"] and x["prior_count"] == y["prior_count"]
        np.testing.assert_allclose(passes[0]["prior_transform"], priors[i])
        for prev, nxt in zip(passes, passes[1:]):
            expected = prev["transform"] if prev["valid"] else prev["prior_transform"]
            np.testing.assert_allclose(nxt["prior_transform"], expected, atol=1e-6)
        assert "ref_corr_points" in passes[-1] and "ref_corr_points" not in passes[0]


def test_batched_passes_need_one_prior_per_pair(setup):
    c, (ref, src, gt), variables = setup
    pair = build_pair_pyramid(ref, src, c.pyramid)
    with pytest.raises(ValueError, match="one prior transform per pair"):
        iterative_registration_batch(variables, c.model, [pair, pair], [gt], c.prior, c.bucket, 1)
