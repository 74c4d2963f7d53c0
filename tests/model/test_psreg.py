"""PSReg on top of the core: PCE, PSMoE in the transformer, priors, one-way attention, iterations."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psreg_jax.config import load_config_file, translate
from psreg_jax.data.synthetic import fragment_pair
from psreg_jax.geometry import build_pair_pyramid, collate_pairs
from psreg_jax.registration.inference import forward_pair, init_variables, iterative_registration, register_batch
from psreg_jax.model.geotransformer import GeoTransformer
from psreg_jax.model.pce import PriorCorrespondenceEncoding
from psreg_jax.model.transformer import GeometricTransformer
from psreg_jax.priors import prior_arrays
from psreg_jax.priors.sources import GroundTruthPrior, NpzPriorFile
from psreg_jax.registration.routing import moe_layer_metrics, plot_expert_assignment, routing_agreement

from conftest import REPO

CONFIGS = REPO / "configs"


def small(name="test"):
    return load_config_file(CONFIGS / f"{name}.py")


@pytest.fixture(scope="module")
def pair_and_gt():
    ref, src, t = fragment_pair(1500, seed=5)
    return ref, src, t


@pytest.fixture(scope="module")
def setup(pair_and_gt):
    """The tiny PSReg config with two PSMoE layers, one pair with its ground-truth prior, and random
    variables."""
    ref, src, t = pair_and_gt
    surface = small()
    surface.model.blocks = ("self", "cross", "self")
    c = translate(surface)
    mc = c.model
    pair = build_pair_pyramid(ref, src, c.pyramid)
    prior = prior_arrays(pair, t, c.prior)
    batch = collate_pairs([pair], c.bucket, priors=[prior])
    return c, mc, pair, prior, batch, init_variables(mc, batch)


def test_pce_matched_pairs_share_an_embedding():
    # prior entries (ref, src, overlap): 0-2, 1-0, 1-3 (ref 1 has two entries), 4-1
    ref_idx = jnp.array([0, 1, 1, 4, 0, 0])
    src_idx = jnp.array([2, 0, 3, 1, 0, 0])
    ov = jnp.array([0.5, 0.2, 0.6, 0.9, 0.0, 0.0])
    mask = jnp.array([True, True, True, True, False, False])
    pce = PriorCorrespondenceEncoding(16, "ordered")
    params = pce.init(jax.random.key(0), ref_idx, src_idx, ov, mask, 5)
    emb = np.asarray(pce.apply(params, ref_idx, src_idx, ov, mask, 5))
    ref_e, src_e = emb[0], emb[1]
    np.testing.assert_allclose(ref_e[0], src_e[2], atol=1e-6)  # single entry: shared exactly
    np.testing.assert_allclose(ref_e[4], src_e[1], atol=1e-6)
    assert not np.allclose(ref_e[0], ref_e[4])  # different codes, different embeddings
    # ref 1: softmax(0.2, 0.6)-weighted sum of the embeddings of codes 2 and 3 (= src 0 and src 3)
    w = np.exp([0.2, 0.6]) / np.exp([0.2, 0.6]).sum()
    np.testing.assert_allclose(ref_e[1], w[0] * src_e[0] + w[1] * src_e[3], atol=1e-5)
    # unmatched superpoints (ref 2, 3; src 4) share the code-0 embedding
    np.testing.assert_allclose(ref_e[2], ref_e[3], atol=1e-6)
    np.testing.assert_allclose(ref_e[2], src_e[4], atol=1e-6)
    # binary coding: every matched superpoint has the same embedding
    bc = PriorCorrespondenceEncoding(16, "binary")
    emb_b = np.asarray(bc.apply(params, ref_idx, src_idx, ov, mask, 5))
    np.testing.assert_allclose(emb_b[0, 0], emb_b[0, 4], atol=1e-6)
    assert not np.allclose(emb_b[0, 0], emb_b[0, 2])


def _ablation(name, pair_and_gt):
    ref, src, t = pair_and_gt
    c = small(name)
    tiny = small("test")
    c.pyramid = tiny.pyramid
    for k in ("init_dim", "group_norm", "backbone_output_dim", "transformer_hidden_dim",
              "transformer_output_dim", "num_correspondences", "attention_block_rows", "num_experts"):
        c.model[k] = tiny.model[k]
    c = translate(c)
    pair = build_pair_pyramid(ref, src, c.pyramid)
    prior = prior_arrays(pair, GroundTruthPrior()(ref, src, transform=t), c.prior)
    batch = collate_pairs([pair], c.bucket, priors=[prior])
    return c.model, batch


@pytest.mark.parametrize("name", ["peal_3dmatch", "psreg_vanilla_smoe", "psreg_bc", "psreg_oc"])
def test_ablation_configs_build(name, pair_and_gt):
    mc, batch = _ablation(name, pair_and_gt)
    single = batch.pair(0)
    shapes = jax.eval_shape(lambda: GeoTransformer(mc).init(jax.random.key(0), single.pyramid, single.prior))
    assert ("pce" in shapes["params"]["transformer"]) == (mc.moe.router.value == "prior")
    moe = [k for k, v in shapes["params"]["transformer"]["transformer"].items() if "moe" in v.get("output", {})]
    assert moe == ([] if not mc.moe.enabled else ["layers_0", "layers_2", "layers_4"])
    expected = {"peal_3dmatch": "none", "psreg_vanilla_smoe": "vanilla", "psreg_bc": "prior", "psreg_oc": "prior"}
    assert mc.moe.router.value == expected[name] and mc.one_way_attention
    assert mc.moe.coding == ("binary" if name == "psreg_bc" else "ordered")


# psreg_oc is the test config run by every test here, peal_3dmatch runs in the one-way test
def test_fpfh_spectral_prior_recovers_a_partial_overlap_deterministically():
    from psreg_jax.baselines import adaptive_voxel
    from psreg_jax.priors.sources import FPFHSpectralPrior, make_prior_source

    ref, src, t = fragment_pair(3000, seed=7)
    prior = FPFHSpectralPrior(voxel_size=0.05, orient="centroid")
    est = prior(ref, src)
    rel = np.linalg.inv(t) @ est
    assert np.degrees(np.arccos(np.clip((np.trace(rel[:3, :3]) - 1) / 2, -1, 1))) < 5.0
    assert np.linalg.norm(rel[:3, 3]) < 0.1
    np.testing.assert_array_equal(prior(ref, src), est)  # no random draws: the same answer every time
    assert isinstance(make_prior_source("fpfh_sc2"), FPFHSpectralPrior)
    # the adaptive voxel grows (x1.5, at most 3 times) until the larger cloud fits the cap
    dense = np.random.default_rng(0).uniform(0, 2, (20000, 3))
    assert adaptive_voxel((dense, src), 0.05) == 0.05
    assert adaptive_voxel((dense, src), 0.05, 10**9) == 0.05
    assert adaptive_voxel((dense, src), 0.05, 2000) == pytest.approx(0.05 * 1.5**3)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["psreg_vanilla_smoe", "psreg_bc"])
def test_ablation_configs_run(name, pair_and_gt):
    mc, batch = _ablation(name, pair_and_gt)
    variables = init_variables(mc, batch)
    out = jax.jit(lambda v, b: forward_pair(v, b, mc))(variables, batch.pair(0))
    assert np.isfinite(np.asarray(out["transform"])).all()
    assert sorted(out["moe"]["layers"]) == ["layers_0", "layers_2", "layers_4"]
    assert float(out["moe"]["load_balancing_loss"]) >= 3.0 - 1e-4  # >= 1 per layer, 1 only when uniform


def test_gradients_reach_router_experts_and_pce(setup):
    _, mc, _, prior, batch, _ = setup
    pts, mask = batch.pyramid.points[-1][0], batch.pyramid.masks[-1][0]
    feats = jax.random.normal(jax.random.key(1), pts.shape[:2] + (mc.coarse_dim,))
    tr = GeometricTransformer(mc)
    pri = jax.tree.map(lambda x: x[0], batch.prior)
    params = tr.init(jax.random.key(0), pts, feats, mask, pri, True)["params"]

    def loss(p):
        out, metrics = tr.apply({"params": p}, pts, feats, mask, pri, True)
        lb = sum(m["load_balancing_loss"] for m in metrics.values())
        return jnp.sum(out**2 * jnp.arange(out.shape[-1])) + 0.01 * lb

    g = jax.jit(jax.grad(loss))(params)
    for layer in ("layers_0", "layers_2"):
        moe = g["transformer"][layer]["output"]["moe"]
        for k in ("router", "w1", "w2"):
            assert float(jnp.abs(moe[k]).max()) > 0, (layer, k)
    assert float(jnp.abs(g["pce"]["fc1"]["kernel"]).max()) > 0


@pytest.mark.slow
def test_one_way_attention_is_a_no_op_when_everything_is_an_anchor(pair_and_gt):
    ref, src, t = pair_and_gt
    c = small("peal_3dmatch")
    tiny = small("test")
    c.pyramid = tiny.pyramid
    for k in ("init_dim", "group_norm", "backbone_output_dim", "transformer_hidden_dim",
              "transformer_output_dim", "num_correspondences", "attention_block_rows"):
        c.model[k] = tiny.model[k]
    c = translate(c)
    mc = c.model
    pair = build_pair_pyramid(ref, src, c.pyramid)
    prior = prior_arrays(pair, t, c.prior)
    full = collate_pairs([pair], c.bucket, priors=[prior])
    batch = full.pair(0)
    variables = init_variables(mc, full)
    apply = jax.jit(lambda v, b, cfg=mc: forward_pair(v, b, cfg)["feats_c"])
    all_anchor = batch.replace(prior=batch.prior.replace(anchor_masks=np.ones_like(batch.prior.anchor_masks)))
    off = jax.jit(lambda v, b: forward_pair(v, b, mc.replace(one_way_attention=False))["feats_c"])
    np.testing.assert_allclose(np.asarray(apply(variables, all_anchor)), np.asarray(off(variables, batch)), atol=1e-6)
    assert 0 < batch.prior.anchor_masks.sum() < batch.pyramid.node_masks.sum()
    assert not np.allclose(np.asarray(apply(variables, batch)), np.asarray(off(variables, batch)), atol=1e-4)


def test_iterative_inference_with_a_perfect_prior_is_a_fixed_point(setup, pair_and_gt):
    """src = ref moved by a voxel-lattice translation, so both pyramids agree up to the motion.
    From the perfect prior the (random-weight) model lands within a centimetre of it, most of its
    prior correspondences are the perfect prior's, and every further pass returns the same estimate: a fixed point."""
    c, mc, _, _, _, variables = setup
    ref = pair_and_gt[0]
    shift = np.array([0.4, 0.2, -0.6])
    t = np.eye(4)
    t[:3, 3] = shift
    pair = build_pair_pyramid(ref, ref - shift, c.pyramid)
    sizes = [p.shape[2] for p in setup[4].pyramid.points]
    passes = iterative_registration(variables, mc, pair, t, c.prior, c.bucket, iterations=4, sizes=sizes)
    assert all(p["valid"] for p in passes)
    np.testing.assert_allclose(passes[0]["transform"], t, atol=1e-2)
    first = prior_arrays(pair, t, c.prior)
    again = prior_arrays(pair, passes[0]["transform"], c.prior)

    def matches(p):
        return set(zip(p["prior_ref_idx"][p["prior_mask"]].tolist(), p["prior_src_idx"][p["prior_mask"]].tolist()))

    # a few millimetres off moves some patch overlaps across tau_o; most prior matches stay
    assert len(matches(first) & matches(again)) >= 0.8 * len(matches(first)) > 0
    for p in passes[1:]:
        np.testing.assert_allclose(p["transform"], passes[0]["transform"], atol=1e-6)
        np.testing.assert_allclose(p["prior_transform"], passes[0]["transform"], atol=1e-6)  # the previous estimate
    assert passes[-1]["corr_valid"].any() and passes[-1]["ref_corr_points"].shape[-1] == 3  # the full outputs


def test_a_prior_without_correspondences_is_valid_and_finite(setup):
    c, mc, pair, _, batch0, variables = setup
    far = np.eye(4)
    far[:3, 3] = [100.0, 0, 0]
    prior = prior_arrays(pair, far, c.prior)
    assert prior["prior_count"] == 0 and not prior["prior_mask"].any()
    batch = collate_pairs([pair], c.bucket, priors=[prior])
    out = register_batch(variables, batch, mc)
    assert all(np.isfinite(v).all() for v in jax.tree.leaves(out) if np.issubdtype(v.dtype, np.floating))


def test_prior_errors(tmp_path, pair_and_gt):
    ref, src, _ = pair_and_gt
    c = translate(small())
    pair = build_pair_pyramid(ref, src, c.pyramid)
    with pytest.raises(ValueError, match="not rigid"):
        prior_arrays(pair, np.diag([1.0, 1.0, 2.0, 1.0]), c.prior)
    with pytest.raises(ValueError, match="non-finite"):
        prior_arrays(pair, np.full((4, 4), np.nan), c.prior)
    batch = collate_pairs([pair], c.bucket)
    with pytest.raises(ValueError, match="needs a prior"):
        register_batch(None, batch, c.model)
    (tmp_path / "kitchen").mkdir()
    np.savez(tmp_path / "kitchen" / "0_3.npz", estimated_transform=np.eye(4), ref_corr_points=np.zeros((2, 3)))
    source = NpzPriorFile(tmp_path)
    np.testing.assert_array_equal(source(ref, src, scene="kitchen", ref_frame=0, src_frame=3), np.eye(4))
    with pytest.raises(FileNotFoundError, match="0_4.npz is missing"):
        source(ref, src, scene="kitchen", ref_frame=0, src_frame=4)
    np.savez(tmp_path / "kitchen" / "1_2.npz", something=np.eye(4))
    with pytest.raises(ValueError, match="no 'estimated_transform'"):
        source(ref, src, scene="kitchen", ref_frame=1, src_frame=2)


def test_routing_diagnostic_and_picture(tmp_path, setup, pair_and_gt):
    t = pair_and_gt[2]
    c, mc, pair, prior, batch, variables = setup
    single = batch.pair(0)
    moe = jax.jit(lambda v, b: forward_pair(v, b, mc)["moe"])(variables, single)
    n = single.pyramid.points[-1].shape[1]
    m = prior["prior_mask"]
    report = routing_agreement(moe, n, prior_pairs=(prior["prior_ref_idx"][m], prior["prior_src_idx"][m]))
    assert set(report) == {"layers_0", "layers_2"}
    idx = moe_layer_metrics(moe)["layers_0"]["expert_index"]
    for name, row in report.items():
        e = moe_layer_metrics(moe)[name]["expert_index"]
        same = np.mean(e[prior["prior_ref_idx"][m]] == e[n + prior["prior_src_idx"][m]])
        assert row["prior_pairs_same_expert"] == pytest.approx(same)  # recomputed by hand
        load = np.bincount(e[e >= 0], minlength=mc.moe.num_experts) / np.sum(e >= 0)
        np.testing.assert_allclose(row["expert_load"], load, atol=1e-6)
        assert row["chance_same_expert"] == pytest.approx(np.sum(load**2))
    path = tmp_path / "experts.png"
    plot_expert_assignment(path, pair.ref.points[-1], pair.src.points[-1], idx, n, transform=t)
    assert path.stat().st_size > 5000 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_training_safeguard_replaces_a_useless_prior(setup, pair_and_gt):
    _, _, pair, _, _, _ = setup
    t = pair_and_gt[2]
    from psreg_jax.priors import training_prior

    far = np.eye(4)
    far[:3, 3] = [50.0, 0, 0]
    chosen, replaced = training_prior(pair, far, t)
    assert replaced and np.allclose(chosen, t)
    chosen, replaced = training_prior(pair, t, np.eye(4))
    assert not replaced and np.allclose(chosen, t)
    # the threshold is the config's: with more required matches than the pair has, even T_gt is replaced
    from psreg_jax.priors import PriorConfig

    chosen, replaced = training_prior(pair, t, np.eye(4), PriorConfig(safeguard_min_points=10**6))
    assert replaced and np.allclose(chosen, np.eye(4))


def test_fpfh_ransac_prior_recovers_a_clean_motion(pair_and_gt):
    from psreg_jax.priors.sources import FPFHRansacPrior

    ref = pair_and_gt[0]
    angle = 0.4
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = rot, [0.3, -0.2, 0.1]
    src = (ref - t[:3, 3]) @ rot  # ref = R src + t
    est = FPFHRansacPrior(voxel_size=0.05, max_iterations=50000)(ref, src)
    assert est.shape == (4, 4)
    rel = np.linalg.inv(t) @ est
    # Open3D's RANSAC is multi-threaded (not reproducible across runs) and stops at its
    # confidence: a coarse but right answer is what a prior needs (a wrong one is ~90+ deg off)
    assert np.degrees(np.arccos(np.clip((np.trace(rel[:3, :3]) - 1) / 2, -1, 1))) < 12.0
    assert np.linalg.norm(rel[:3, 3]) < 0.2


@pytest.mark.slow
def test_model_prior_feeds_the_prior_guided_model(setup, pair_and_gt, tmp_path):
    """prior.eval_source = 'model': the PSReg registrar loads the prior model's export, and its first
    pass runs under exactly the transform that model estimates on its own."""
    import dataclasses

    from psreg_jax.registration.api import Registrar, load_prior_model
    from psreg_jax.checkpoints import export_params
    from psreg_jax.model.config import MoEConfig
    from psreg_jax.priors.sources import ModelPrior

    c, mc, _, _, _, variables = setup
    with pytest.raises(ValueError, match="must not itself need a prior"):
        ModelPrior(Registrar(variables, c))
    base = dataclasses.replace(c, model=mc.replace(moe=MoEConfig(), one_way_attention=False))
    ref, src, _ = pair_and_gt
    pair = build_pair_pyramid(ref, src, c.pyramid)
    export_params(tmp_path / "prior.psreg", init_variables(base.model, collate_pairs([pair], c.bucket), seed=3), base)
    expected = load_prior_model(tmp_path / "prior.psreg")(ref, src)
    guided = dataclasses.replace(c, prior=dataclasses.replace(c.prior, eval_source="model",
                                                              model_checkpoint=str(tmp_path / "prior.psreg")))
    result = Registrar(variables, guided).register_arrays(ref, src, iterations=1)
    np.testing.assert_allclose(result.prior_transform, expected, atol=1e-6)
    assert not np.allclose(expected, np.eye(4), atol=1e-3)  # a real estimate, not the identity fallback
