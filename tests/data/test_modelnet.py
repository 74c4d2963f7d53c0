"""ModelNet40 HDF5 loader and the two registration protocols, on a miniature file tree."""

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from psreg_jax.data.modelnet import (ModelNetProtocol, crop_rpmnet, make_pair, modelnet_pairs,
                                     read_modelnet_h5)
from psreg_jax.config import config_with
from psreg_jax.data.pipeline import make_dataset


def _sphere_shape(rng, n=2048):
    p = rng.standard_normal((n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return (p * [1.0, 0.6, 0.3]).astype(np.float32)  # an ellipsoid: no symmetry ambiguity for tests


@pytest.fixture(scope="module")
def modelnet_root(tmp_path_factory):
    """modelnet40_ply_hdf5_2048 in miniature: 2 shapes per category per file, the real listings."""
    root = tmp_path_factory.mktemp("modelnet40_ply_hdf5_2048")
    rng = np.random.default_rng(0)
    (root / "shape_names.txt").write_text("\n".join(f"class{c:02d}" for c in range(40)) + "\n")
    for split, files in (("train", 2), ("test", 1)):
        names = []
        for k in range(files):
            labels = np.repeat(np.arange(40), 2 if split == "train" else 1)
            with h5py.File(root / f"ply_data_{split}{k}.h5", "w") as h:
                h["data"] = np.stack([_sphere_shape(rng) for _ in labels])
                h["normal"] = h["data"][()]
                h["label"] = labels.reshape(-1, 1).astype(np.uint8)
            names.append(f"data/modelnet40_ply_hdf5_2048/ply_data_{split}{k}.h5")
        (root / f"{split}_files.txt").write_text("\n".join(names) + "\n")
    return root


def test_reader_and_rpmnet_splits(modelnet_root):
    data = read_modelnet_h5([modelnet_root / "ply_data_train0.h5"])
    assert data["points"].shape == (80, 2048, 3) and data["labels"].shape == (80,)
    train = modelnet_pairs(modelnet_root, "train")
    val = modelnet_pairs(modelnet_root, "val")
    test = modelnet_pairs(modelnet_root, "test")
    assert len(train) == 2 * 2 * 20 and len(val) == 20 and len(test) == 20
    assert train.labels.max() == 19 and val.labels.max() == 19 and test.labels.min() == 20
    assert test.names[0] == "class20"


def test_geotransformer_splits_drop_symmetric_classes(modelnet_root):
    proto = ModelNetProtocol(name="geotransformer")
    train, val = modelnet_pairs(modelnet_root, "train", proto), modelnet_pairs(modelnet_root, "val", proto)
    test = modelnet_pairs(modelnet_root, "test", proto)
    assert len(train) + len(val) == 4 * 32 and len(test) == 32 and len(val) == round(0.2 * 128)
    assert not np.isin(test.labels, (5, 6, 9, 10, 15, 19, 34, 37)).any()


@pytest.mark.parametrize("p_keep", [0.7, 0.5])
def test_crop_ratio(p_keep):
    rng = np.random.default_rng(1)
    ratios = [crop_rpmnet(_sphere_shape(rng), p_keep, rng).mean() for _ in range(20)]
    np.testing.assert_allclose(np.mean(ratios), p_keep, atol=0.02)


@pytest.mark.parametrize("name", ["rpmnet", "geotransformer"])
def test_protocol_sample(name):
    rng = np.random.default_rng(2)
    proto = ModelNetProtocol(name=name, noise_sigma=0.0)
    for _ in range(10):
        raw = _sphere_shape(rng)
        s = make_pair(raw, proto, rng)
        assert s["ref_points"].shape == (717, 3) and s["src_points"].shape == (717, 3)
        t = s["transform"]  # src -> ref; src mapped back must lie on the (normalised) raw shape
        back = s["src_points"] @ t[:3, :3].T + t[:3, 3]
        from scipy.spatial import cKDTree
        assert cKDTree(s["raw_points"]).query(back)[0].max() < 1e-6
        inv = np.linalg.inv(t) if name == "rpmnet" else t  # the drawn motion
        if name == "rpmnet":  # R = Rx Ry Rz with each angle in [0, 45 deg]
            ang = Rotation.from_matrix(inv[:3, :3]).as_euler("XYZ", degrees=True)
        else:
            ang = Rotation.from_matrix(inv[:3, :3]).as_euler("zyx", degrees=True)
        assert (ang > -1e-6).all() and (ang < 45 + 1e-6).all()
        assert np.abs(inv[:3, 3]).max() <= 0.5


def test_jitter_is_clipped():
    rng = np.random.default_rng(3)
    raw = _sphere_shape(rng)
    proto = ModelNetProtocol(p_keep=(1.0, 1.0), rotation_deg=0.0, translation=0.0, noise_sigma=0.5)
    s = make_pair(raw, proto, rng)
    from scipy.spatial import cKDTree
    d = cKDTree(raw).query(s["ref_points"])[0]
    assert d.max() <= 0.05 * np.sqrt(3) + 1e-9 and d.max() > 0.02


def test_test_samples_are_deterministic_and_training_samples_vary(modelnet_root):
    test = modelnet_pairs(modelnet_root, "test")
    a, b = test[3], test[3]
    np.testing.assert_array_equal(a["src_points"], b["src_points"])
    np.testing.assert_array_equal(a["transform"], b["transform"])
    assert not np.array_equal(test[3]["transform"], test[4]["transform"])
    train = modelnet_pairs(modelnet_root, "train")
    x = train.sample(0, np.random.default_rng(0))["transform"]
    y = train.sample(0, np.random.default_rng(1))["transform"]
    assert not np.array_equal(x, y)


def test_pipeline_over_modelnet_is_deterministic(modelnet_root):
    cfg = config_with("pyramid.num_stages=3", "pyramid.init_voxel_size=0.05", "pyramid.neighbor_limits=(24, 24, 24)",
                      "pyramid.fine_stage=0", "pyramid.patch_size=32", "pyramid.bucket_multiple=64", "seed=5",
                      "data.num_targets=8", "data.max_gt_correspondences=256", "data.augment=False")
    ds = modelnet_pairs(modelnet_root, "train")
    a = next(iter(make_dataset(ds, cfg))).batch.pyramid
    b = next(iter(make_dataset(ds, cfg))).batch.pyramid
    np.testing.assert_array_equal(a.points[0], b.points[0])
    assert a.lengths[0, :, 0].tolist() == [717, 717]


def test_bad_input(tmp_path, modelnet_root):
    with pytest.raises(FileNotFoundError, match="ModelNet root not found"):
        modelnet_pairs(tmp_path / "nope", "train")
    with pytest.raises(FileNotFoundError, match="train_files.txt"):
        modelnet_pairs(tmp_path, "train")
    with pytest.raises(ValueError, match="unknown ModelNet split"):
        modelnet_pairs(modelnet_root, "dev")
    (tmp_path / "bad.h5").write_bytes(b"not hdf5")
    with pytest.raises(ValueError, match="bad.h5"):
        read_modelnet_h5([tmp_path / "bad.h5"])


def test_training_keep_ratio_mix_draws_per_pair_and_leaves_evaluation_alone(modelnet_root):
    """data.train_p_keep_choices: each training pair is cropped at one of the ratios (both clouds
    alike: the same crop as that ratio's fixed protocol after the one extra draw); the val/test
    splits keep data.p_keep."""
    from psreg_jax.config import translate
    from psreg_jax.data.registry import make_source

    mixed = ModelNetProtocol(p_keep=(0.7, 0.7), p_keep_choices=(0.5, 0.7))
    raw = _sphere_shape(np.random.default_rng(3))
    drawn = set()
    for seed in range(12):
        k = mixed.draw_p_keep(np.random.default_rng(seed))
        drawn.add(k)
        rng = np.random.default_rng(seed)
        rng.integers(2)
        fixed = make_pair(raw, ModelNetProtocol(p_keep=k), rng)
        got = make_pair(raw, mixed, np.random.default_rng(seed))
        np.testing.assert_array_equal(got["src_points"], fixed["src_points"])
    assert drawn == {(0.5, 0.5), (0.7, 0.7)}
    cfg = translate(config_with("data.dataset=modelnet", f"data.root={modelnet_root}",
                                "data.train_p_keep_choices=(0.5, 0.7)"))
    assert make_source(cfg, "train", train=True).protocol.p_keep_choices == (0.5, 0.7)
    assert make_source(cfg, "test", train=False).protocol.p_keep_choices == ()
    with pytest.raises(ValueError, match="train_p_keep_choices"):
        translate(config_with("data.train_p_keep_choices=(0.0,)"))


@pytest.mark.parametrize("name", ["rpmnet", "geotransformer"])
def test_any_pose_draws_cover_so3_and_the_paper_pose_is_unchanged(name):
    from psreg_jax.metrics import rotation_error_deg

    raw = _sphere_shape(np.random.default_rng(0))
    # modelnet45 draws what the Euler-angle protocol always drew (same generator stream)
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    old = make_pair(raw, ModelNetProtocol(name=name), a)
    new = make_pair(raw, ModelNetProtocol(name=name, pose="modelnet45"), b)
    for k in ("ref_points", "src_points", "transform"):
        np.testing.assert_array_equal(old[k], new[k])
    rng = np.random.default_rng(3)
    proto = ModelNetProtocol(name=name, pose="so3", noise_sigma=0.0)
    angles, axes = [], []
    for _ in range(300):
        s = make_pair(raw, proto, rng)
        r = s["transform"][:3, :3]
        angles.append(rotation_error_deg(r, np.eye(3)))
        rv = Rotation.from_matrix(r).as_rotvec()
        axes.append(rv / np.linalg.norm(rv))
        back = s["src_points"] @ r.T + s["transform"][:3, 3]
        from scipy.spatial import cKDTree
        assert cKDTree(s["raw_points"]).query(back)[0].max() < 1e-6
    angles, axes = np.array(angles), np.array(axes)
    # uniform on SO(3): angle density (1 - cos a) / pi, mean pi / 2 + 2 / pi = 126.5 deg
    assert abs(angles.mean() - 126.5) < 5.0 and angles.max() > 170 and (angles > 90).mean() > 0.75
    assert np.abs(axes.mean(0)).max() < 0.15  # axes spread over the sphere
    with pytest.raises(ValueError, match="unknown pose 'any'"):
        ModelNetProtocol(pose="any")
