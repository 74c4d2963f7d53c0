"""The two-stage protocol: a first model's priors dumped per pair, read back in training, moved
with the augmentation, and replaced by the ground truth where PEAL's safeguard says so."""

import pathlib
import pickle

import numpy as np
import pytest

from psreg_jax.registration.api import load_prior_model
from psreg_jax.config import apply_overrides, load_config_file, translate
from psreg_jax.data.pipeline import augment, make_dataset
from psreg_jax.priors.first_model import ModelPriors
from psreg_jax.data.registry import make_source
from psreg_jax.data.synthetic import SyntheticPairs
from psreg_jax.geometry import build_pair_pyramid
from psreg_jax.cli.dump_priors import dump_priors, main as dump_main
from psreg_jax.priors.files import prior_path, write_prior
from psreg_jax.priors.encode import prior_arrays
from psreg_jax.priors.sources import NpzPriorFile

REPO = pathlib.Path(__file__).resolve().parents[2]
PAIRS = [("scene-a", 0, 1), ("scene-a", 2, 3), ("scene-b", 0, 1), ("scene-b", 2, 3)]


@pytest.fixture(scope="module")
def scan_root(tmp_path_factory):
    """A 3DMatch-format root (data/train/<scene>/cloud_bin_k.npy, metadata/train.pkl) of generated pairs."""
    root = tmp_path_factory.mktemp("scans")
    pairs = SyntheticPairs(len(PAIRS), 800, seed=5)
    meta = []
    for k, (scene, i, j) in enumerate(PAIRS):
        s = pairs[k]
        folder = root / "data" / "train" / scene
        folder.mkdir(parents=True, exist_ok=True)
        np.save(folder / f"cloud_bin_{i}.npy", s["ref_points"].astype(np.float32))
        np.save(folder / f"cloud_bin_{j}.npy", s["src_points"].astype(np.float32))
        meta.append({"scene_name": scene, "frag_id0": i, "frag_id1": j, "pcd0": f"{scene}/cloud_bin_{i}.npy",
                     "pcd1": f"{scene}/cloud_bin_{j}.npy", "rotation": s["transform"][:3, :3],
                     "translation": s["transform"][:3, 3], "overlap": 0.5})
    (root / "metadata").mkdir()
    with open(root / "metadata" / "train.pkl", "wb") as f:
        pickle.dump(meta, f)
    return root


def scan_config(root, *overrides):
    c = load_config_file(REPO / "configs" / "test.py")
    return translate(apply_overrides(c, [f"data.root='{root}'", "data.dataset='3dmatch'",
                                         "data.batch_size=2", *overrides]))


@pytest.fixture(scope="module")
def prior_model(tmp_path_factory):
    """A GeoTransformer-type model (no prior input) of the test widths, exported to a file."""
    import jax

    from tests.registration.test_surface import _real_init
    from psreg_jax.registration.api import Registrar
    from psreg_jax.checkpoints import export_params

    c = apply_overrides(load_config_file(REPO / "configs" / "test.py"),
                        ["model.moe='none'", "model.one_way_attention=False", "prior.eval_source='none'",
                         "prior.train_source='none'", "name='geotr_test'"])
    variables = jax.tree.map(np.asarray, _real_init(c))
    path = export_params(tmp_path_factory.mktemp("prior_model") / "geotr.psreg", variables, c, "test prior model")
    return path, Registrar(variables, c)


def _batches(cfg, n=2):
    it = iter(make_dataset(make_source(cfg, "train"), cfg, train=True, load_prior_model=load_prior_model))
    return [next(it) for _ in range(n)]


@pytest.mark.parametrize("seed", range(6))  # both branches: ref rotated, src rotated
def test_augmentation_moves_the_prior_with_the_clouds(seed):
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    s = SyntheticPairs(1, 300, seed=seed)[0]
    delta = np.eye(4)
    delta[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    delta[:3, 3] = np.random.default_rng(seed).standard_normal(3) * 0.2
    prior = delta @ s["transform"]  # a wrong prior: its error must survive the augmentation unchanged
    out = augment({**s, "prior_transform": prior}, np.random.default_rng(seed), 1.0, 0.0)
    x, x_aug = s["src_points"], out["src_points"]

    def moved(t, p):
        return p @ t[:3, :3].T + t[:3, 3]

    before = np.linalg.norm(moved(prior, x) - moved(s["transform"], x), axis=1)
    after = np.linalg.norm(moved(out["prior_transform"], x_aug) - moved(out["transform"], x_aug), axis=1)
    np.testing.assert_allclose(after, before, atol=1e-9)
    assert np.abs(out["prior_transform"] - prior).max() > 1e-3  # it did move
    # and the ground truth still aligns the clouds as before
    d_before = cKDTree(s["ref_points"]).query(moved(s["transform"], x))[0]
    d_after = cKDTree(out["ref_points"]).query(moved(out["transform"], x_aug))[0]
    np.testing.assert_allclose(d_after, d_before, atol=1e-9)


def test_dump_writes_what_the_model_estimates_and_resumes(scan_root, prior_model, tmp_path):
    _, registrar = prior_model
    cfg = scan_config(scan_root)
    summary = dump_priors(cfg, registrar, "train", tmp_path / "priors", progress=False)
    assert summary["pairs"] == summary["written"] == len(PAIRS)
    reader = NpzPriorFile(tmp_path / "priors")
    source = make_source(cfg, "train", train=False)
    for k, (scene, i, j) in enumerate(PAIRS):
        with np.load(prior_path(tmp_path / "priors", scene, i, j)) as f:
            assert set(f.keys()) == {"estimated_transform", "transform", "valid"}
            np.testing.assert_allclose(f["transform"], source[k]["transform"])
        expected = registrar.register_arrays(source[k]["ref_points"], source[k]["src_points"]).transform
        np.testing.assert_allclose(reader(None, None, scene=scene, ref_frame=i, src_frame=j), expected, atol=1e-6)
    assert (tmp_path / "priors" / "train.json").is_file()
    again = dump_priors(cfg, registrar, "train", tmp_path / "priors", progress=False)
    assert again["written"] == 0 and again["rre_median_deg"] == pytest.approx(summary["rre_median_deg"])
    assert not list((tmp_path / "priors").rglob("*.tmp.npz"))


def test_dump_command_line(scan_root, prior_model, tmp_path, capsys):
    path, _ = prior_model
    args = ["--config", str(REPO / "configs" / "test.py"), f"--config.data.root={scan_root}",
            "--config.data.dataset=3dmatch", "--checkpoint", str(path), "--out", str(tmp_path / "p")]
    assert dump_main([*args, "--split", "train", "--max-pairs", "2"]) == 0
    assert "train: 2 pairs (2 new)" in capsys.readouterr().out
    assert len(list((tmp_path / "p").rglob("*.npz"))) == 2
    # a dataset of per-epoch crops has no fixed pairs to dump: one line, exit 2
    bad = ["--config", str(REPO / "configs" / "test.py"), "--checkpoint", str(path), "--out", str(tmp_path / "q"),
           "--split", "train"]
    assert dump_main(bad) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "prior.train_source = 'model'" in err[0]
    assert dump_main([*args[:-4], "--checkpoint", str(tmp_path / "none.psreg"), "--out", str(tmp_path / "r"),
                      "--split", "train"]) == 2
    assert "checkpoint not found" in capsys.readouterr().err


def _write_priors(root, out, cfg, shift):
    """Priors = ground truth moved by `shift[k]` metres along x (0: a perfect first model)."""
    source = make_source(cfg, "train", train=False)
    for k, (scene, i, j) in enumerate(PAIRS):
        prior = np.array(source[k]["transform"], np.float64)
        prior[0, 3] += shift[k]
        write_prior(prior_path(out, scene, i, j), prior, source[k]["transform"], True)


def test_training_reads_the_dumped_priors_moved_with_the_augmentation(scan_root, tmp_path):
    cfg = scan_config(scan_root, "prior.train_source='file'", f"prior.file_root='{tmp_path}'", "data.rotation=1.0")
    _write_priors(scan_root, tmp_path, cfg, [0.0] * len(PAIRS))
    gt_cfg = scan_config(scan_root, "prior.train_source='gt'", "data.rotation=1.0")
    for got, want in zip(_batches(cfg), _batches(gt_cfg)):  # same seed: same pairs and augmentation
        # a perfect prior, correctly rotated with the clouds: never replaced, equal to the truth's arrays
        assert not got.prior_replaced.any()
        for key in ("ref_idx", "src_idx", "mask", "anchor_masks"):
            np.testing.assert_array_equal(getattr(got.batch.prior, key), getattr(want.batch.prior, key), key)
        np.testing.assert_allclose(got.batch.prior.overlaps, want.batch.prior.overlaps, atol=1e-6)


def test_the_safeguard_replaces_only_priors_without_enough_matches(scan_root, tmp_path):
    cfg = scan_config(scan_root, "prior.train_source='file'", f"prior.file_root='{tmp_path}'",
                      "train.num_steps=2", "data.batch_size=4")
    _write_priors(scan_root, tmp_path, cfg, [0.0, 50.0, 0.01, 50.0])  # pairs 1 and 3: 50 m off
    batch = _batches(cfg, 1)[0]
    replaced = dict(zip(batch.index.tolist(), batch.prior_replaced.tolist()))
    assert replaced == {0: False, 1: True, 2: False, 3: True}
    # a replaced prior is the ground truth's
    gt = _batches(scan_config(scan_root, "prior.train_source='gt'", "data.batch_size=4"), 1)[0]
    for b in np.flatnonzero(batch.prior_replaced):
        for key in ("ref_idx", "mask", "anchor_masks"):
            np.testing.assert_array_equal(getattr(batch.batch.prior, key)[b], getattr(gt.batch.prior, key)[b], key)


def test_missing_prior_settings_and_files_are_named(scan_root, tmp_path):
    with pytest.raises(ValueError, match="prior.file_root: dump the first model's priors"):
        make_dataset(make_source(scan_config(scan_root, "prior.train_source='file'"), "train"),
                     scan_config(scan_root, "prior.train_source='file'"))
    with pytest.raises(ValueError, match="prior.model_checkpoint"):
        make_dataset(SyntheticPairs(2, 300), translate(apply_overrides(load_config_file(REPO / "configs" / "test.py"),
                                                                         ["prior.train_source='model'"])))
    cfg = scan_config(scan_root, "prior.train_source='file'", f"prior.file_root='{tmp_path}'")
    with pytest.raises(FileNotFoundError, match="no prior for scene-"):
        _batches(cfg, 1)
    synthetic = translate(apply_overrides(load_config_file(REPO / "configs" / "test.py"),
                                          ["prior.train_source='file'", f"prior.file_root='{tmp_path}'"]))
    with pytest.raises(ValueError, match="scene, ref_frame and src_frame"):
        next(iter(make_dataset(SyntheticPairs(2, 300), synthetic)))


def test_model_priors_run_the_first_model_on_the_augmented_pair(scan_root, prior_model):
    path, registrar = prior_model
    sample = make_source(scan_config(scan_root), "train", train=False)[0]
    sample = augment(sample, np.random.default_rng(0), 1.0, 0.005)
    priors = ModelPriors(str(path), load_prior_model)
    out = priors(sample)
    expected = registrar.register_arrays(sample["ref_points"], sample["src_points"]).transform
    np.testing.assert_allclose(out["prior_transform"], expected, atol=1e-6)
    assert pickle.loads(pickle.dumps(priors))._prior is None  # grain workers load their own copy
    cfg = scan_config(scan_root, "prior.train_source='model'", f"prior.model_checkpoint='{path}'")
    batch = _batches(cfg, 1)[0]
    assert batch.batch.prior is not None and batch.prior_replaced.dtype == bool
    # what the pipeline feeds for a kept prior is prior_arrays of the model's estimate
    pair = build_pair_pyramid(sample["ref_points"], sample["src_points"], cfg.pyramid)
    arrays = prior_arrays(pair, expected, cfg.prior)
    assert arrays["prior_mask"].shape == batch.batch.prior.mask.shape[1:]
