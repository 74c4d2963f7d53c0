"""data.train_mix: training epochs drawn from several 3DMatch-format datasets at set shares."""

import pathlib
import pickle

import numpy as np
import pytest

from psreg_jax.registration.api import load_prior_model
from psreg_jax.cli.dump_priors import dump_priors
from psreg_jax.config import ConfigError, apply_overrides, load_config_file, train_mix_shares, translate
from psreg_jax.data.mixed import MixedPairs
from psreg_jax.data.pipeline import make_dataset
from psreg_jax.data.registry import make_source
from psreg_jax.data.synthetic import SyntheticPairs
from psreg_jax.priors.sources import NpzPriorFile

REPO = pathlib.Path(__file__).resolve().parents[2]


def _write_root(root: pathlib.Path, scenes: list[str], pairs_per_scene: int, seed: int, splits=("train", "val")):
    """A 3DMatch-format root of generated pairs: data/train/<scene>/cloud_bin_k.npy, metadata/<split>.pkl."""
    gen = SyntheticPairs(len(scenes) * pairs_per_scene, 600, seed=seed)
    meta = []
    for k in range(len(gen)):
        scene, j = scenes[k // pairs_per_scene], k % pairs_per_scene
        s = gen[k]
        folder = root / "data" / "train" / scene
        folder.mkdir(parents=True, exist_ok=True)
        np.save(folder / f"cloud_bin_{2 * j}.npy", s["ref_points"].astype(np.float32))
        np.save(folder / f"cloud_bin_{2 * j + 1}.npy", s["src_points"].astype(np.float32))
        meta.append({"scene_name": scene, "frag_id0": 2 * j, "frag_id1": 2 * j + 1,
                     "pcd0": f"{scene}/cloud_bin_{2 * j}.npy", "pcd1": f"{scene}/cloud_bin_{2 * j + 1}.npy",
                     "rotation": s["transform"][:3, :3], "translation": s["transform"][:3, 3], "overlap": 0.5})
    (root / "metadata").mkdir(parents=True)
    for split in splits:
        with open(root / "metadata" / f"{split}.pkl", "wb") as f:
            pickle.dump(meta, f)


@pytest.fixture()
def roots(tmp_path, monkeypatch):
    """Rendered-rooms root (6 pairs, 2 scenes) given by data.root; packaged scans (2 pairs) in the cache."""
    _write_root(tmp_path / "rooms", ["room_a", "room_b"], 3, seed=1)
    _write_root(tmp_path / "cache" / "scans", ["table"], 2, seed=2, splits=("train",))
    monkeypatch.setenv("PSREG_CACHE", str(tmp_path / "cache"))
    return tmp_path


def mix_config(root, *overrides):
    c = load_config_file(REPO / "configs" / "test.py")
    return translate(apply_overrides(c, [f"data.root='{root / 'rooms'}'", "data.dataset='rooms'",
                                         "data.train_mix=('packaged_scans:0.4',)", *overrides]))


class _Listed:
    def __init__(self, n, tag):
        self.items = [{"tag": tag, "i": i} for i in range(n)]

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


def test_the_layout_gives_each_source_its_share_and_every_pair():
    mix = MixedPairs(_Listed(70, "main"), [(_Listed(4, "a"), 0.2), (_Listed(50, "b"), 0.1)])
    assert mix.counts == [70, 20, 10] and len(mix) == 100
    tags = [mix[i]["tag"] for i in range(len(mix))]
    assert tags.count("main") == 70 and tags.count("a") == 20 and tags.count("b") == 10
    # the small source is repeated cyclically, every pair of it as often to within one
    a = [mix[i]["i"] for i in range(len(mix)) if mix[i]["tag"] == "a"]
    assert sorted(set(a)) == [0, 1, 2, 3] and max(map(a.count, set(a))) - min(map(a.count, set(a))) <= 1
    assert len(mix.distinct()) == 70 + 4 + 50
    with pytest.raises(IndexError, match="out of range"):
        mix[100]
    with pytest.raises(ValueError, match="summing below 1"):
        MixedPairs(_Listed(3, "m"), [(_Listed(3, "a"), 0.6), (_Listed(3, "b"), 0.5)])
    with pytest.raises(ValueError, match="no pairs"):
        MixedPairs(_Listed(3, "m"), [(_Listed(0, "a"), 0.5)])


@pytest.mark.parametrize("mix, message", [
    (("packaged_scans",), "must be 'dataset:share'"),
    (("packaged_scans:1.5",), "must be 'dataset:share'"),
    (("packaged_scans:x",), "must be 'dataset:share'"),
    (("packaged_scans:0.6", "3dmatch:0.5"), "sum to 1.1"),
    (("rooms:0.3",), "cannot mix in 'rooms'"),
    (("modelnet:0.3",), "3DMatch-format"),
])
def test_bad_mixes_are_named(mix, message):
    c = load_config_file(REPO / "configs" / "test.py")
    c.data.dataset = "rooms"
    c.data.train_mix = mix
    with pytest.raises(ConfigError, match="data.train_mix") as e:
        translate(c)
    assert message in str(e.value)
    assert train_mix_shares(("rooms:0.25", "packaged_scans:0.5")) == [("rooms", 0.25), ("packaged_scans", 0.5)]


def test_the_training_split_mixes_and_the_others_do_not(roots):
    cfg = mix_config(roots)
    train = make_source(cfg)
    assert isinstance(train, MixedPairs) and train.counts == [6, 4]
    scenes = [train[i]["scene"] for i in range(len(train))]
    assert scenes.count("table") == 4 and scenes.count("room_a") == 3
    # a training draw of a repeated pair is a fresh random draw of it (crop, point limit)
    cfg_crop = mix_config(roots, "data.crop_radius=0.6", "data.point_limit=200")
    crops = make_source(cfg_crop)
    a = crops.sample(6, np.random.default_rng(0))["ref_points"]
    b = crops.sample(8, np.random.default_rng(1))["ref_points"]  # the same packaged pair, another draw
    assert crops.locate(6) == crops.locate(8) == (1, 0) and a.shape[0] <= 200 and not np.array_equal(a, b)
    val = make_source(cfg, "val", train=False)
    assert not isinstance(val, MixedPairs) and len(val) == 6


def test_a_dump_registers_each_pair_of_each_dataset_once_and_training_reads_them(roots, tmp_path):
    import jax

    from psreg_jax.registration.api import Registrar
    from tests.registration.test_surface import _real_init

    c = apply_overrides(load_config_file(REPO / "configs" / "test.py"),
                        ["model.moe='none'", "model.one_way_attention=False", "prior.eval_source='none'",
                         "prior.train_source='none'", "name='geotr_test'"])
    registrar = Registrar(jax.tree.map(np.asarray, _real_init(c)), c)  # a first model of the test widths
    cfg = mix_config(roots)
    out = tmp_path / "priors"
    summary = dump_priors(cfg, registrar, "train", out, progress=False)
    assert summary["pairs"] == summary["written"] == 6 + 2
    assert sorted(p.parent.name for p in out.rglob("*.npz")) == ["room_a"] * 3 + ["room_b"] * 3 + ["table"] * 2
    # training on the mix reads every draw's prior from the one folder
    reader = NpzPriorFile(out)
    train = make_source(cfg)
    for i in range(len(train)):
        s = train[i]
        assert reader(None, None, scene=s["scene"], ref_frame=s["ref_frame"], src_frame=s["src_frame"]).shape == (4, 4)
    fcfg = mix_config(roots, "prior.train_source='file'", f"prior.file_root='{out}'", "data.batch_size=2")
    batch = next(iter(make_dataset(make_source(fcfg), fcfg, train=True, load_prior_model=load_prior_model)))
    assert batch.batch.prior.mask.shape[0] == 2
