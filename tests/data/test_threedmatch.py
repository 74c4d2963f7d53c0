"""3DMatch loaders on a miniature tree in the real format (fragments written by torch.save)."""

import json
import pathlib
import pickle
import shutil

import numpy as np
import pytest
from scipy.spatial import cKDTree

from psreg_jax.data.benchmark_files import read_info, read_log, read_overlap, write_log
from psreg_jax.data.pth import read_pth_points
from psreg_jax.data.threedmatch import ThreeDMatchPairs, load_metadata

MINI = pathlib.Path(__file__).resolve().parents[1] / "fixtures" / "threedmatch_mini"
POSES = {k: np.array(v) for k, v in json.loads((MINI / "poses.json").read_text()).items()}
PAIRS = [("7-scenes-mini", 0, 1), ("7-scenes-mini", 0, 2), ("sun3d-mini", 1, 2)]


def gt(scene, i, j):
    return np.linalg.inv(POSES[f"{scene}/{i}"]) @ POSES[f"{scene}/{j}"]  # fragment j -> fragment i


@pytest.fixture()
def root(tmp_path):
    shutil.copytree(MINI / "data", tmp_path / "data")
    (tmp_path / "metadata").mkdir()
    geo = [{"scene_name": s, "frag_id0": i, "frag_id1": j, "pcd0": f"test/{s}/cloud_bin_{i}.pth",
            "pcd1": f"test/{s}/cloud_bin_{j}.pth", "rotation": gt(s, i, j)[:3, :3],
            "translation": gt(s, i, j)[:3, 3], "overlap": 0.5} for s, i, j in PAIRS]
    with open(tmp_path / "metadata" / "3DMatch.pkl", "wb") as f:
        pickle.dump(geo, f)
    pred = {"src": [f"{s}/cloud_bin_{j}.pth" for s, i, j in PAIRS], "tgt": [f"{s}/cloud_bin_{i}.pth" for s, i, j in PAIRS],
            "rot": np.stack([gt(s, i, j)[:3, :3] for s, i, j in PAIRS]),
            "trans": np.stack([gt(s, i, j)[:3, 3:] for s, i, j in PAIRS]), "overlap": np.full(3, 0.5)}
    with open(tmp_path / "metadata" / "3DLoMatch.pkl", "wb") as f:
        pickle.dump(pred, f)
    return tmp_path


@pytest.mark.parametrize("split", ["3DMatch", "3DLoMatch"])  # GeoTransformer and Predator layouts
def test_pairs_load_and_transforms_align(root, split):
    ds = ThreeDMatchPairs(root, split)
    assert len(ds) == 3 and ds.missing_fragments() == []
    for k, (scene, i, j) in enumerate(PAIRS):
        item = ds[k]
        assert (item["scene"], item["ref_frame"], item["src_frame"]) == (scene, i, j)
        assert item["ref_points"].dtype == np.float64 and item["ref_points"].shape[1] == 3
        moved = item["src_points"] @ item["transform"][:3, :3].T + item["transform"][:3, 3]
        d, _ = cKDTree(item["ref_points"]).query(moved)
        assert np.mean(d < 0.01) > 0.15  # the overlapping part coincides


def test_point_limit_subsamples_in_training_only(root):
    test = ThreeDMatchPairs(root, "3DMatch", point_limit=500)
    train = ThreeDMatchPairs(root, "3DMatch", point_limit=500, train=True)
    full = test[0]["ref_points"]
    assert full.shape[0] > 500
    a = train.__getitem__(0, rng=np.random.default_rng(1))["ref_points"]
    b = train.__getitem__(0, rng=np.random.default_rng(1))["ref_points"]
    assert a.shape == (500, 3) and np.array_equal(a, b)
    assert {tuple(p) for p in a} <= {tuple(p) for p in full}


def test_missing_things_are_named(root, tmp_path):
    with pytest.raises(FileNotFoundError, match="3DMatch root not found"):
        ThreeDMatchPairs(tmp_path / "nowhere", "3DMatch")
    with pytest.raises(FileNotFoundError, match="metadata not found.*val.pkl"):
        ThreeDMatchPairs(root, "val")
    with pytest.raises(ValueError, match="unknown split"):
        ThreeDMatchPairs(root, "kitti")
    (root / "data" / "test" / "sun3d-mini" / "cloud_bin_2.pth").unlink()
    ds = ThreeDMatchPairs(root, "3DMatch")
    assert ds.missing_fragments() == ["test/sun3d-mini/cloud_bin_2.pth"]
    with pytest.raises(FileNotFoundError, match="cloud_bin_2.pth"):
        ds[2]
    (root / "data" / "test" / "sun3d-mini" / "cloud_bin_1.pth").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="cloud_bin_1.pth"):
        ds[2]
    with open(root / "metadata" / "bad.pkl", "wb") as f:
        pickle.dump({"something": 1}, f)
    with pytest.raises(ValueError, match="neither GeoTransformer"):
        load_metadata(root / "metadata" / "bad.pkl")


def test_benchmark_files_round_trip(tmp_path):
    entries = [(0, 2, 3, gt("7-scenes-mini", 0, 2)), (1, 2, 3, np.eye(4))]
    write_log(tmp_path / "gt.log", entries)
    back = read_log(tmp_path / "gt.log")
    assert [(e.i, e.j, e.n) for e in back] == [(0, 2, 3), (1, 2, 3)]
    np.testing.assert_allclose(back[0].matrix, entries[0][3], atol=1e-12)
    info = "0\t2\t3\n" + "\n".join(" ".join(str(float(i == j) * (k + 1)) for j in range(6)) for k, i in enumerate(range(6))) + "\n"
    (tmp_path / "gt.info").write_text(info)
    assert read_info(tmp_path / "gt.info")[0].matrix.shape == (6, 6)
    (tmp_path / "gt_overlap.log").write_text("0,2,0.41\n1,2,0.77\n")
    assert read_overlap(tmp_path / "gt_overlap.log") == {(0, 2): 0.41, (1, 2): 0.77}
    (tmp_path / "broken.log").write_text("0 1 3\n1 0 0 0\n")
    with pytest.raises(ValueError, match="not a multiple of 5"):
        read_log(tmp_path / "broken.log")


def test_corrupt_fragment_raises_naming_the_file_or_is_skipped(root):
    bad = root / "data" / "test" / "7-scenes-mini" / "cloud_bin_1.pth"
    bad.write_bytes(b"garbage, not a torch file")
    ds = ThreeDMatchPairs(root, "3DMatch")
    with pytest.raises(ValueError, match="cloud_bin_1.pth"):
        ds[0]
    ds = ThreeDMatchPairs(root, "3DMatch", skip_corrupt=True)
    with pytest.warns(UserWarning, match="skipping corrupt pair 0"):
        s = ds[0]
    assert (s["ref_frame"], s["src_frame"]) == (0, 2) and ds.skipped == 1


def test_point_limit_is_deterministic_per_generator(root):
    ds = ThreeDMatchPairs(root, "3DMatch", point_limit=50, train=True)
    a = ds.sample(0, np.random.default_rng(0))["ref_points"]
    b = ds.sample(0, np.random.default_rng(0))["ref_points"]
    c = ds.sample(0, np.random.default_rng(1))["ref_points"]
    assert a.shape == (50, 3) and np.array_equal(a, b) and not np.array_equal(a, c)
    np.testing.assert_array_equal(ds[0]["ref_points"], ds[0]["ref_points"])


def test_training_crops_are_balls_around_centres_of_their_own(root):
    from psreg_jax.data.threedmatch import crop_to_own_balls

    full = ThreeDMatchPairs(root, "3DMatch")[0]
    ref, src, t = full["ref_points"], full["src_points"], full["transform"]
    src_in_ref = src @ t[:3, :3].T + t[:3, 3]
    offsets = []
    for seed in range(12):
        ref_c, src_c = crop_to_own_balls(ref, src, t, 0.3, np.random.default_rng(seed), 0.05)
        assert 0 < len(ref_c) < len(ref) and 0 < len(src_c) < len(src)
        src_c_in_ref = src_c @ t[:3, :3].T + t[:3, 3]
        # each crop is every point of its cloud within 0.3 of one of its own points ...
        def centre_of(crop, cloud):
            for c in crop:
                inside = np.linalg.norm(cloud - c, axis=1) <= 0.3
                if inside.sum() == len(crop) and np.all(np.linalg.norm(crop - c, axis=1) <= 0.3):
                    return c
            return None
        c_ref, c_src = centre_of(ref_c, ref), centre_of(src_c_in_ref, src_in_ref)
        assert c_ref is not None and c_src is not None
        assert np.linalg.norm(c_ref - c_src) <= 0.3 + 1e-9  # ... near enough that the crops overlap
        assert np.isfinite(cKDTree(src_c_in_ref).query(ref_c, distance_upper_bound=0.05)[0]).any()
        offsets.append(np.linalg.norm(c_ref - c_src))
    assert np.median(offsets) > 0.05  # the two centres are not one shared point
    with pytest.raises(ValueError, match="no overlap"):
        crop_to_own_balls(ref, src + 100.0, t, 0.3, np.random.default_rng(0), 0.05)


def test_crop_radius_crops_training_draws_only_and_before_the_point_limit(root):
    test = ThreeDMatchPairs(root, "3DMatch", crop_radius=0.3)
    np.testing.assert_array_equal(test[0]["ref_points"], ThreeDMatchPairs(root, "3DMatch")[0]["ref_points"])
    train = ThreeDMatchPairs(root, "3DMatch", crop_radius=0.3, train=True, point_limit=100)
    a, b = train.sample(0, np.random.default_rng(1)), train.sample(0, np.random.default_rng(1))
    np.testing.assert_array_equal(a["ref_points"], b["ref_points"])
    ref = a["ref_points"]
    assert 0 < len(ref) <= 100 and np.ptp(ref, axis=0).max() <= 0.6 + 1e-9  # inside one 0.3 m ball
    assert not np.array_equal(ref, train.sample(0, np.random.default_rng(2))["ref_points"])
    assert len(ThreeDMatchPairs(root, "3DMatch", train=True, point_limit=100).sample(0, np.random.default_rng(1))
               ["ref_points"]) == 100
    bad = ThreeDMatchPairs(root, "3DMatch", crop_radius=0.3, train=True)
    bad.pairs[0] = bad.pairs[0]._replace(transform=bad.pairs[0].transform @ np.diag([1.0, 1, 1, 1]) + np.array(
        [[0, 0, 0, 100.0], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]]))
    with pytest.raises(ValueError, match="pair 0 .*no overlap"):
        bad.sample(0, np.random.default_rng(0))


def test_the_bucket_ladder_can_measure_training_crops(root):
    import importlib

    from psreg_jax.cli.fit_buckets import dataset_counts
    from psreg_jax.config import translate
    from psreg_jax.config.files import config_package

    c = importlib.import_module(config_package(pathlib.Path(__file__).resolve().parents[2] / "configs") + ".common").psreg_config()
    c.data.root, c.data.crop_radius = str(root), 0.5
    cfg = translate(c)
    stored = dataset_counts(cfg, "3DMatch")
    crops = dataset_counts(cfg, "3DMatch", train_draws=3)
    assert stored.shape == (3, 4) and crops.shape == (9, 4)
    assert np.all(crops <= np.repeat(stored, 3, axis=0)) and np.any(crops[:, 0] < np.repeat(stored, 3, axis=0)[:, 0])
    assert len({tuple(r) for r in crops[:3]}) > 1  # three different crops of pair 0


def test_evaluation_pairs_are_whole_fragments_whatever_the_ground_truth(root):
    """No evaluation input depends on the ground truth: a crop radius and a point limit leave
    evaluation pairs whole, and another ground truth gives the same inputs."""
    plain = ThreeDMatchPairs(root, "3DMatch")
    for split in ("3DMatch", "3DLoMatch"):
        ev = ThreeDMatchPairs(root, split, crop_radius=0.3, point_limit=50)
        moved = ThreeDMatchPairs(root, split, crop_radius=0.3, point_limit=50)
        for k, p in enumerate(moved.pairs):
            moved.pairs[k] = p._replace(transform=p.transform @ np.diag([1.0, -1.0, -1.0, 1.0]))
        for i in range(len(ev)):
            a, b = ev[i], moved[i]
            np.testing.assert_array_equal(a["ref_points"], b["ref_points"])
            np.testing.assert_array_equal(a["src_points"], b["src_points"])
            p = ev.pairs[i]
            np.testing.assert_array_equal(a["ref_points"], read_pth_points(ev.resolve(p.ref_path)))
            np.testing.assert_array_equal(a["src_points"], read_pth_points(ev.resolve(p.src_path)))
    assert len(plain[0]["ref_points"]) > 50

