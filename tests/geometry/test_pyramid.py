import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial import cKDTree

from psreg_jax.geometry import (
    BucketRule,
    PyramidConfig,
    build_pair_pyramid,
    collate_pairs,
    pad_pair,
    point_to_node_partition,
)

FIXTURE_CONFIG = PyramidConfig(upsampling_width=None)  # the reference's full upsampling tables


# ---------------------------------------------------------------- parity with the reference collate


@pytest.fixture(scope="module")
def fixture_pair(parity_inputs):
    d = parity_inputs
    pair = build_pair_pyramid(d["ref_points_raw"], d["src_points_raw"], FIXTURE_CONFIG)
    # fixture row -> our row, per stage and cloud (points must coincide)
    maps = []
    for s in range(4):
        n_ref, n_src = d[f"lengths_{s}"]
        per_cloud = []
        for cloud, rows in ((pair.ref, slice(0, n_ref)), (pair.src, slice(n_ref, n_ref + n_src))):
            dist, f2m = cKDTree(cloud.points[s]).query(d[f"points_{s}"][rows])
            assert dist.max() < 1e-6, f"stage {s}: points differ from the fixture by {dist.max()}"
            assert len(np.unique(f2m)) == len(f2m)
            per_cloud.append(f2m)
        maps.append(per_cloud)
    return pair, maps


def test_fixture_stage_points_equal_up_to_order(parity_inputs, fixture_pair):
    pair, _ = fixture_pair
    for s in range(4):
        assert [pair.ref.lengths[s], pair.src.lengths[s]] == list(parity_inputs[f"lengths_{s}"])


@pytest.mark.parametrize(
    "table,query_stage,support_stage",
    [("neighbors", s, s) for s in range(4)]
    + [("subsampling", s + 1, s) for s in range(3)]
    + [("upsampling", s, s + 1) for s in range(3)],
)
def test_fixture_neighbour_sets_equal(parity_inputs, fixture_pair, table, query_stage, support_stage):
    pair, maps = fixture_pair
    d = parity_inputs
    index = support_stage if table != "upsampling" else query_stage
    fix = d[f"{table}_{index}"]
    n_q, n_s = d[f"lengths_{query_stage}"], d[f"lengths_{support_stage}"]
    q_off, s_off = [0, n_q[0]], [0, n_s[0]]
    limit = FIXTURE_CONFIG.neighbor_limits[index] if table != "upsampling" else (
        FIXTURE_CONFIG.neighbor_limits[index + 1])
    assert fix.shape[1] == limit  # the reference table width is the limit here
    for c, cloud in enumerate((pair.ref, pair.src)):
        ours = getattr(cloud, table)[index]
        assert ours.shape == (n_q[c], limit)
        for row in range(n_q[c]):
            f = fix[q_off[c] + row]
            f = maps[support_stage][c][f[f < n_s.sum()] - s_off[c]]
            o = ours[maps[query_stage][c][row]]
            o = o[o < n_s[c]]
            assert set(f.tolist()) == set(o.tolist()), (table, index, c, row)
            # both are sorted by distance: the nearest agrees (up to exact ties)
            if len(f):
                q = getattr(cloud, "points")[query_stage][maps[query_stage][c][row]]
                sup = cloud.points[support_stage]
                assert abs(np.linalg.norm(sup[f[0]] - q) - np.linalg.norm(sup[o[0]] - q)) < 1e-6


def test_fixture_partition_equal(parity_outputs, fixture_pair):
    pair, maps = fixture_pair
    out = parity_outputs
    for c, (name, cloud) in enumerate((("ref", pair.ref), ("src", pair.src))):
        f2m_fine, f2m_node = maps[1][c], maps[3][c]
        part = cloud.partition
        np.testing.assert_array_equal(part.point_to_node[f2m_fine], f2m_node[out[f"{name}_point_to_node"]])
        np.testing.assert_array_equal(part.node_masks[f2m_node], out[f"{name}_node_masks"])
        fix_knn, fix_mask = out[f"{name}_node_knn_indices"], out[f"{name}_node_knn_masks"]
        for j in range(fix_knn.shape[0]):
            want = set(f2m_fine[fix_knn[j][fix_mask[j]]].tolist())
            row = part.node_knn_indices[f2m_node[j]]
            got = set(row[part.node_knn_masks[f2m_node[j]]].tolist())
            assert got == want, (name, j)


# ---------------------------------------------------------------- partition semantics


def test_partition_patches_are_nearest_assigned_points():
    rng = np.random.default_rng(0)
    pts, nodes = rng.uniform(size=(400, 3)), rng.uniform(size=(12, 3))
    part = point_to_node_partition(pts, nodes, patch_size=16)
    d = np.linalg.norm(pts[:, None] - nodes[None], axis=-1)
    np.testing.assert_array_equal(part.point_to_node, d.argmin(1))
    for j in range(len(nodes)):
        mine = np.flatnonzero(part.point_to_node == j)
        want = mine[np.argsort(d[mine, j])][:16]
        row = part.node_knn_indices[j]
        np.testing.assert_array_equal(row[part.node_knn_masks[j]], want)
        assert np.all(row[~part.node_knn_masks[j]] == len(pts))


# ---------------------------------------------------------------- padding and batching


def _check_padded_against_unpadded(pair, batch):
    cfg = pair.config
    batch = batch.pyramid
    for c, cloud in enumerate((pair.ref, pair.src)):
        n = cloud.lengths
        sizes = [batch.points[s].shape[1] for s in range(cfg.num_stages)]
        for s in range(cfg.num_stages):
            np.testing.assert_array_equal(batch.points[s][c, : n[s]], cloud.points[s])
            assert not batch.points[s][c, n[s]:].any()
            np.testing.assert_array_equal(batch.masks[s][c], np.arange(sizes[s]) < n[s])
            tables = [("neighbors", s, s, s)]
            if s + 1 < cfg.num_stages:
                tables += [("subsampling", s, s + 1, s), ("upsampling", s, s, s + 1)]
            for name, i, q, sup in tables:
                padded, raw = getattr(batch, name)[i][c], getattr(cloud, name)[i]
                real = raw < n[sup]
                np.testing.assert_array_equal(padded[: n[q]][real], raw[real])
                assert np.all(padded[: n[q]][~real] == sizes[sup])  # shadow stays the shadow
                assert np.all(padded[n[q]:] == sizes[sup])  # padded rows see only the shadow
                assert padded.max() <= sizes[sup] and np.all(padded[padded < sizes[sup]] < n[sup])
        f, k = cfg.fine_stage, cfg.num_stages - 1
        part = cloud.partition
        np.testing.assert_array_equal(batch.point_to_node[c, : n[f]], part.point_to_node)
        assert np.all(batch.point_to_node[c, n[f]:] == sizes[k])
        knn = batch.node_knn_indices[c]
        np.testing.assert_array_equal(knn[: n[k]][part.node_knn_masks], part.node_knn_indices[part.node_knn_masks])
        assert np.all(knn[~batch.node_knn_masks[c]] == sizes[f])
        np.testing.assert_array_equal(batch.node_masks[c, : n[k]], part.node_masks)
        assert not batch.node_masks[c, n[k]:].any()
        np.testing.assert_array_equal(batch.lengths[c], n)


@pytest.fixture(scope="module")
def small_pyramid(small_pair):
    ref, src, _ = small_pair
    return build_pair_pyramid(ref, src, PyramidConfig(upsampling_width=None))


@settings(max_examples=25, deadline=None)
@given(extra=st.lists(st.integers(0, 300), min_size=4, max_size=4))
def test_padding_never_changes_valid_entries(small_pyramid, extra):
    pair = small_pyramid
    tight = [max(a, b) for a, b in zip(pair.ref.lengths, pair.src.lengths)]
    batch = pad_pair(pair, sizes=[t + e for t, e in zip(tight, extra)])
    _check_padded_against_unpadded(pair, batch)


def test_bucket_rule_shapes_and_collate(small_pair):
    ref, src, _ = small_pair
    cfg = PyramidConfig()
    p1 = build_pair_pyramid(ref, src, cfg)
    p2 = build_pair_pyramid(src[:900], ref[:1100], cfg)
    full = collate_pairs([p1, p2], BucketRule(64))
    batch = full.pyramid
    sizes = [batch.points[s].shape[2] for s in range(4)]
    assert all(sz % 64 == 0 for sz in sizes)
    assert batch.neighbors[0].shape == (2, 2, sizes[0], 38)
    assert batch.upsampling[0].shape == (2, 2, sizes[0], 1)
    assert batch.node_knn_indices.shape == (2, 2, sizes[3], 64)
    for b, pair in enumerate((p1, p2)):
        _check_padded_against_unpadded(pair, full.pair(b))


def test_bucket_rule_ladder():
    rule = BucketRule(multiple=128, growth=2.0)
    assert [rule.size(n) for n in (1, 128, 129, 300, 600)] == [128, 128, 256, 512, 1024]
    assert BucketRule(multiple=(512, 128)).size(130, stage=1) == 256
    with pytest.raises(ValueError, match="more than its padded size"):
        pad_pair(build_pair_pyramid(np.random.default_rng(0).uniform(size=(500, 3)),
                                    np.random.default_rng(1).uniform(size=(500, 3)),
                                    PyramidConfig(init_voxel_size=0.05)), sizes=[10, 10, 10, 10])


# ---------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "ref,match",
    [
        (np.zeros((0, 3)), "empty"),
        (np.array([[0.0, np.nan, 0.0]] * 10), "non-finite"),
        (np.array([[0.0, np.inf, 0.0]] * 10), "non-finite"),
        (np.zeros((10, 2)), r"shape \(N, 3\)"),
        (np.zeros((10, 3, 1)), r"shape \(N, 3\)"),
        (np.zeros((10, 3), dtype=np.int64), "floating dtype"),
        (np.array([["a", "b", "c"]]), "floating dtype"),
    ],
)
def test_bad_clouds_are_rejected_by_name(small_pair, ref, match):
    with pytest.raises(ValueError, match="ref: .*" + match):
        build_pair_pyramid(ref, small_pair[1])


def test_too_small_cloud_names_stage_and_a_voxel_size(small_pair):
    tiny = np.random.default_rng(0).uniform(0.01, 0.09, size=(200, 3))
    with pytest.raises(ValueError, match=r"src: stage 3 \(voxel 0.2 m\) keeps \d point.*init_voxel_size of"):
        build_pair_pyramid(small_pair[0], tiny)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"init_voxel_size": 0.0}, "init_voxel_size"),
        ({"init_voxel_size": -0.1}, "init_voxel_size"),
        ({"init_radius": 0.0}, "init_radius"),
        ({"neighbor_limits": (38, 36)}, "neighbor_limits"),
        ({"neighbor_limits": (38, 0, 36, 38)}, "neighbor_limits"),
        ({"fine_stage": 4}, "fine_stage"),
    ],
)
def test_bad_config_is_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PyramidConfig(**kwargs)


def test_stacked_layout_round_trips_to_our_padded_batch(parity_inputs):
    """stacked_from_pair (our pyramid -> the reference's stack-mode arrays, as bench_official feeds
    the official model) and batch_from_stacked are inverse: the same padded arrays come back."""
    from psreg_jax.interop.convert import batch_from_stacked, stacked_from_pair

    d = parity_inputs
    pair = build_pair_pyramid(d["ref_points_raw"], d["src_points_raw"], FIXTURE_CONFIG)
    stacked = stacked_from_pair(pair, d["transform"])
    for s in range(4):  # the reference's own collate has these sizes and table widths
        assert list(stacked[f"lengths_{s}"]) == list(d[f"lengths_{s}"])
        assert stacked[f"points_{s}"].shape == d[f"points_{s}"].shape
        assert stacked[f"neighbors_{s}"].shape == d[f"neighbors_{s}"].shape
        assert stacked[f"neighbors_{s}"].max() == d[f"neighbors_{s}"].max()  # the same shadow index
    for s in range(3):
        assert stacked[f"subsampling_{s}"].shape == d[f"subsampling_{s}"].shape
        assert stacked[f"upsampling_{s}"].shape == d[f"upsampling_{s}"].shape
    sizes = [max(pair.ref.lengths[s], pair.src.lengths[s]) + 3 for s in range(4)]  # some padding too
    back = batch_from_stacked(stacked, 4, FIXTURE_CONFIG.fine_stage, FIXTURE_CONFIG.patch_size, sizes=sizes)
    ours = pad_pair(pair, sizes=sizes).pyramid
    for name in ("points", "masks", "neighbors", "subsampling", "upsampling"):
        for s, (a, b) in enumerate(zip(getattr(back, name), getattr(ours, name))):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=f"{name}[{s}]")
    np.testing.assert_array_equal(back.lengths, ours.lengths)
    for name in ("node_masks", "node_knn_indices", "node_knn_masks"):
        np.testing.assert_array_equal(getattr(back, name), np.asarray(getattr(ours, name)), err_msg=name)
