"""End-to-end tests of the jitted GeoTransformer core on small generated pairs."""

import json
import subprocess
import sys

import jax
import numpy as np
import pytest

from psreg_jax.interop.convert import CheckpointMismatchError, convert_state_dict
from psreg_jax.data.synthetic import fragment_pair
from psreg_jax.geometry import BucketRule, PyramidConfig, build_pair_pyramid, collate_pairs
from psreg_jax.registration.inference import init_variables, register_batch, registration_fn, validate_batch
from psreg_jax.model.geotransformer import GeoTransformer, ModelConfig

from conftest import PARITY_DIR, REPO

PYRAMID = PyramidConfig(patch_size=32)
CONFIG = ModelConfig(
    geometry=PYRAMID, init_dim=16, backbone_output_dim=32, group_norm=8, transformer_hidden_dim=32,
    transformer_output_dim=32, num_correspondences=64, attention_block_rows=32,
)


@pytest.fixture(scope="module")
def pairs():
    out = []
    for seed in (0, 1):
        ref, src, t = fragment_pair(1500, seed=seed)
        out.append((ref, src, t))
    return out


@pytest.fixture(scope="module")
def variables(pairs):
    batch = collate_pairs([build_pair_pyramid(pairs[0][0], pairs[0][1], PYRAMID)], BucketRule(64))
    return init_variables(CONFIG, batch, seed=0)


def run(variables, pyramids, rule=BucketRule(64), sizes=None, config=CONFIG):
    batch = collate_pairs(pyramids, rule, sizes=sizes)
    return register_batch(variables, batch, config), batch


def corr_set(out, b=0):
    v = out.corr_valid[b]
    return {(tuple(np.round(r, 4)), tuple(np.round(s, 4)))
            for r, s in zip(out.ref_corr_points[b][v], out.src_corr_points[b][v])}


def test_padding_invariance(pairs, variables):
    pyr = build_pair_pyramid(pairs[0][0], pairs[0][1], PYRAMID)
    small, b1 = run(variables, [pyr], BucketRule(64))
    sizes = [s + 128 for s in (b1.pyramid.points[i].shape[2] for i in range(4))]
    large, b2 = run(variables, [pyr], sizes=sizes)
    assert b2.pyramid.points[0].shape[2] > b1.pyramid.points[0].shape[2]
    assert small.valid[0] and large.valid[0]
    np.testing.assert_allclose(small.transform, large.transform, atol=1e-5)
    assert corr_set(small) == corr_set(large)
    s_ok, l_ok = small.node_corr_valid[0], large.node_corr_valid[0]
    assert set(zip(small.ref_node_corr_indices[0][s_ok], small.src_node_corr_indices[0][s_ok])) == set(
        zip(large.ref_node_corr_indices[0][l_ok], large.src_node_corr_indices[0][l_ok]))


def test_batch_of_two_equals_two_single_runs(pairs, variables):
    pyrs = [build_pair_pyramid(r, s, PYRAMID) for r, s, _ in pairs]
    sizes = collate_pairs(pyrs, BucketRule(64)).pyramid.points
    sizes = [p.shape[2] for p in sizes]
    both, _ = run(variables, pyrs, sizes=sizes)
    for b in range(2):
        single, _ = run(variables, [pyrs[b]], sizes=sizes)
        np.testing.assert_allclose(both.transform[b], single.transform[0], atol=1e-5)
        assert corr_set(both, b) == corr_set(single)
        assert both.num_correspondences[b] == single.num_correspondences[0]


def test_rigid_motion_of_the_pair(pairs, variables):
    """Moving both clouds (or only src) by a translation on the voxel lattice leaves the pyramid
    unchanged up to that motion, so the estimate must follow it exactly: T' = G T G^-1."""
    ref, src, _ = pairs[0]
    base, _ = run(variables, [build_pair_pyramid(ref, src, PYRAMID)])
    shift = np.array([0.4, -0.6, 1.2])  # a multiple of every stage voxel (0.2 m coarsest)
    g = np.eye(4)
    g[:3, 3] = shift
    both, _ = run(variables, [build_pair_pyramid(ref + shift, src + shift, PYRAMID)])
    np.testing.assert_allclose(both.transform[0], g @ base.transform[0] @ np.linalg.inv(g), atol=2e-4)
    moved, _ = run(variables, [build_pair_pyramid(ref, src + shift, PYRAMID)])
    np.testing.assert_allclose(moved.transform[0], base.transform[0] @ np.linalg.inv(g), atol=2e-4)
    assert base.valid[0] and both.valid[0] and moved.valid[0]


def _all_finite(out):
    return all(np.all(np.isfinite(v)) for v in jax.tree.leaves(out) if np.issubdtype(np.asarray(v).dtype, np.floating))


def test_degenerate_inputs_give_flagged_identity(pairs, variables):
    pyr = build_pair_pyramid(pairs[0][0], pairs[0][1], PYRAMID)
    batch = collate_pairs([pyr], BucketRule(64))
    fn = registration_fn(CONFIG)
    # no superpoint correspondences: every node empty
    pyr_arrays = batch.pyramid
    no_nodes = batch.replace(pyramid=pyr_arrays.replace(node_masks=np.zeros_like(pyr_arrays.node_masks)))
    # all points masked
    nothing = batch.replace(pyramid=pyr_arrays.replace(masks=tuple(np.zeros_like(m) for m in pyr_arrays.masks),
                                                       node_masks=np.zeros_like(pyr_arrays.node_masks)))
    for b in (no_nodes, nothing):
        out = jax.tree.map(np.asarray, fn(variables, b))
        assert not out.valid[0]
        np.testing.assert_array_equal(out.transform[0], np.eye(4))
        assert _all_finite(out)
        assert out.num_correspondences[0] == 0
    # fewer than 3 correspondences in every patch: a threshold nothing passes
    strict = CONFIG.replace(confidence_threshold=1.0)  # probabilities never exceed 1
    out = jax.tree.map(np.asarray, registration_fn(strict)(variables, batch))
    assert not out.valid[0] and _all_finite(out)
    np.testing.assert_array_equal(out.transform[0], np.eye(4))


def test_validate_batch_names_the_problem(pairs):
    batch = collate_pairs([build_pair_pyramid(pairs[0][0], pairs[0][1], PYRAMID)], BucketRule(64))
    with pytest.raises(ValueError, match="expected a PairBatch, got dict"):
        validate_batch({"points": batch.pyramid.points}, CONFIG)
    points = [p.copy() for p in batch.pyramid.points]
    points[1][0, 0, 0, 0] = np.nan
    bad = batch.replace(pyramid=batch.pyramid.replace(points=tuple(points)))
    with pytest.raises(ValueError, match=r"pyramid.points\[1\] has non-finite"):
        validate_batch(bad, CONFIG)
    with pytest.raises(ValueError, match="patches have 32 points, the model expects 64"):
        validate_batch(batch, ModelConfig())
    with pytest.raises(ValueError, match="stages"):
        validate_batch(batch, CONFIG.replace(geometry=PyramidConfig(num_stages=3, neighbor_limits=(38, 36, 36),
                                                                    patch_size=32)))
    no_prior = CONFIG.replace(one_way_attention=True)
    with pytest.raises(ValueError, match="needs a prior"):
        validate_batch(batch, no_prior)


# ---------------------------------------------------------------- weight conversion


def _full_model_target():
    pyr = build_pair_pyramid(*fragment_pair(1500, seed=0)[:2], PyramidConfig())
    pair = collate_pairs([pyr], BucketRule(64)).pair(0)
    return jax.eval_shape(lambda: GeoTransformer(ModelConfig()).init(jax.random.key(0), pair.pyramid))


@pytest.fixture(scope="module")
def manifest():
    path = PARITY_DIR / "full_3dmatch_state_dict_manifest.json"
    if not path.is_file():
        pytest.skip(f"manifest not found at {path}")
    return json.loads(path.read_text())


def test_converter_covers_full_size_manifest(manifest):
    target = _full_model_target()
    state = {e["name"]: np.zeros(e["shape"], np.float32) for e in manifest["entries"]}
    variables = convert_state_dict(state, target)
    n = sum(np.size(x) for x in jax.tree.leaves(variables["params"]))
    assert n == manifest["num_parameters"] == 9_829_377


@pytest.mark.parametrize("corruption", ["rename", "reshape", "drop", "extra"])
def test_converter_rejects_a_wrong_manifest(manifest, corruption):
    target = _full_model_target()
    state = {e["name"]: np.zeros(e["shape"], np.float32) for e in manifest["entries"]}
    name = "transformer.transformer.layers.2.attention.attention.proj_p.weight"
    if corruption == "rename":
        state["transformer.transformer.layers.2.attention.attention.proj_x.weight"] = state.pop(name)
        match = "proj_x"
    elif corruption == "reshape":
        state[name] = np.zeros((256, 128), np.float32)
        match = r"proj_p.weight.*shape \(128, 256\)"
    elif corruption == "drop":
        del state[name]
        match = "layers_2/attention/attention/proj_p/kernel has no checkpoint entry"
    else:
        state["backbone.encoder9_1.KPConv.weights"] = np.zeros((15, 1, 1), np.float32)
        match = "encoder9_1"
    with pytest.raises(CheckpointMismatchError, match=match):
        convert_state_dict(state, target)


# ---------------------------------------------------------------- the parity tool


def _parity(fixture):
    proc = subprocess.run([sys.executable, str(REPO / "experiments" / "parity.py"), "--fixture", str(fixture)],
                          capture_output=True, text=True, timeout=600)
    return proc.returncode, proc.stdout, proc.stderr


def test_parity_tool_passes_on_shared_fixture(parity_fixture_dir):
    rc, out, err = _parity(parity_fixture_dir)
    assert rc == 0, err + out[-3000:]
    report = json.loads(out)
    assert report["ok"] and not report["failed"]
    assert report["stages"]["correspondences"]["fraction_identical"] == 1.0
    # measured from the chordal distance (acos of the trace bottomed out at ~0.015-0.02 deg, the
    # float32 resolution of the trace): float32 summation order in LGR, far inside the tool's 0.05
    assert report["stages"]["estimated_transform/rotation"]["error_deg"] < 0.002


@pytest.mark.slow
def test_parity_tool_fails_on_a_perturbed_fixture(parity_fixture_dir, tmp_path):
    for name in ("config.json", "inputs.npz", "outputs.npz"):
        (tmp_path / name).write_bytes((parity_fixture_dir / name).read_bytes())
    params = dict(np.load(parity_fixture_dir / "params.npz"))
    params["transformer.transformer.layers.4.output.squeeze.weight"] *= 1.01
    np.savez(tmp_path / "params.npz", **params)
    rc, out, _ = _parity(tmp_path)
    assert rc == 1
    failed = json.loads(out)["failed"]
    assert "transformer/layer4_ref" in failed and "backbone/ref_feats_c" not in failed


@pytest.mark.parametrize("last", [False, True])
def test_decoder_block_equals_a_linear_on_the_upsampled_concatenation(last):
    import jax.numpy as jnp

    from psreg_jax.model.kpconv import DecoderBlock, leaky_relu, nearest_upsample
    from psreg_jax.model.layers import group_norm

    rng = np.random.default_rng(3)
    coarse = jnp.asarray(rng.normal(size=(2, 20, 8)).astype(np.float32))
    upsampling = jnp.asarray(rng.integers(0, 21, size=(2, 30, 3)).astype(np.int32))  # 20: the shadow row
    skip = jnp.asarray(rng.normal(size=(2, 30, 6)).astype(np.float32))
    mask = jnp.asarray(np.arange(30)[None].repeat(2, 0) < np.array([[27], [30]]))
    block = DecoderBlock(8, 4, last=last, impl="xla")
    params = block.init(jax.random.key(0), coarse, upsampling, skip, mask)
    got = block.apply(params, coarse, upsampling, skip, mask)
    p = params["params"]
    x = jnp.concatenate([nearest_upsample(coarse, upsampling), skip], axis=-1) @ p["mlp"]["kernel"] + p["mlp"]["bias"]
    want = x * mask[..., None] if last else leaky_relu(group_norm(x, mask, 4, p["norm"]["scale"], p["norm"]["bias"]))
    assert p["mlp"]["kernel"].shape == (14, 8)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
