"""The scan evaluation protocol: no evaluation input depends on the ground truth, RR counts the
non-consecutive pairs per scene, gt.info recall scores the pairs that were run."""

import ast
import json
import pathlib
import pickle
import shutil

import numpy as np
import pytest

from psreg_jax.checks import ConfigError
from psreg_jax.config import config_from_json, load_config_file, translate
from psreg_jax.data.benchmark_files import write_info, write_log
from psreg_jax.data.pth import read_pth_points
from psreg_jax.data.registry import make_source
from psreg_jax.eval.runner import summarize
from psreg_jax.eval.threedmatch_recall import score_logs
from psreg_jax.metrics import scored_pairs, threedmatch_recall

REPO = pathlib.Path(__file__).resolve().parents[2]
MINI = REPO / "tests" / "fixtures" / "threedmatch_mini"
POSES = {k: np.array(v) for k, v in json.loads((MINI / "poses.json").read_text()).items()}
PAIRS = [("7-scenes-mini", 0, 1), ("7-scenes-mini", 0, 2), ("sun3d-mini", 1, 2)]


def _config_files():
    out = []
    for path in sorted((REPO / "configs").glob("*.py")):
        text = path.read_text()
        if "def get_config" not in text:  # configs/common.py: the presets the files build on
            continue
        variants = [None]
        for node in ast.parse(text).body:
            if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "VARIANTS" for t in node.targets):
                variants += list(ast.literal_eval(node.value))
        out += [(path, v) for v in variants]
    return out


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """The mini 3DMatch tree with every split's metadata (train / val / 3DMatch / 3DLoMatch)."""
    root = tmp_path_factory.mktemp("mini")
    shutil.copytree(MINI / "data", root / "data")
    shutil.copytree(MINI / "data" / "test", root / "data" / "train")
    (root / "metadata").mkdir()
    gt = lambda s, i, j: np.linalg.inv(POSES[f"{s}/{i}"]) @ POSES[f"{s}/{j}"]  # noqa: E731
    meta = [{"scene_name": s, "frag_id0": i, "frag_id1": j, "pcd0": f"{s}/cloud_bin_{i}.pth",
             "pcd1": f"{s}/cloud_bin_{j}.pth", "rotation": gt(s, i, j)[:3, :3], "translation": gt(s, i, j)[:3, 3],
             "overlap": 0.5} for s, i, j in PAIRS]
    for split in ("train", "val", "3DMatch", "3DLoMatch"):
        with open(root / "metadata" / f"{split}.pkl", "wb") as f:
            pickle.dump(meta, f)
    return root


@pytest.mark.parametrize("path,variant", _config_files(), ids=lambda x: getattr(x, "name", str(x)))
def test_no_config_cuts_an_evaluation_pair_with_the_ground_truth(root, path, variant):
    cfg = translate(load_config_file(path, variant))
    if cfg.data.kind != "scans" or cfg.data.dataset == "synthetic":
        pytest.skip("not a 3DMatch-format config")
    c = load_config_file(path, variant)
    c.data.dataset, c.data.root, c.data.train_mix = "3dmatch", str(root), ()
    # the config's crop and point limit at the miniature's scale (its fragments are < 1 m, 1.3k points)
    c.data.crop_radius = None if c.data.crop_radius is None else 0.25
    c.data.point_limit = min(c.data.point_limit, 500)
    cfg = translate(c)
    for split in {cfg.data.val_split, *cfg.data.eval_splits} - {cfg.data.train_split}:
        source = make_source(cfg, split, train=False)
        other = make_source(cfg, split, train=False)
        for k, p in enumerate(other.pairs):  # another ground truth: the inputs must not change
            other.pairs[k] = p._replace(transform=np.linalg.inv(p.transform))
        for i in range(len(source)):
            a, b = source[i], other[i]
            whole = source.pairs[i]
            np.testing.assert_array_equal(a["ref_points"], read_pth_points(source.resolve(whole.ref_path)))
            np.testing.assert_array_equal(a["src_points"], read_pth_points(source.resolve(whole.src_path)))
            np.testing.assert_array_equal(a["ref_points"], b["ref_points"])
            np.testing.assert_array_equal(a["src_points"], b["src_points"])


def test_crop_eval_is_refused_in_a_config_and_dropped_from_a_stored_one():
    c = load_config_file(REPO / "configs" / "rooms.py", "first")
    c.data.crop_eval = True
    with pytest.raises(ConfigError, match="crop_eval was removed: evaluation and validation pairs are always whole"):
        translate(c)
    stored = load_config_file(REPO / "configs" / "rooms.py", "first").to_dict()
    stored["data"]["crop_eval"] = True  # what an export of an earlier version holds
    cfg = translate(config_from_json(json.dumps(stored, default=list)))
    assert not hasattr(cfg.data, "crop_eval") and cfg.data.crop_radius == 1.25


def test_recall_counts_non_consecutive_pairs_per_scene():
    assert scored_pairs([0, 0, 3, -1], [1, 2, 2, 7]).tolist() == [False, True, False, True]
    # scene a: (0,1) consecutive (ignored), (0,2) fails, (0,3) registers; scene b: (1,5) registers
    rr = threedmatch_recall([1, 0, 1, 1], ["a", "a", "a", "b"], [0, 0, 0, 1], [1, 2, 3, 5])
    assert rr["rr_scored"] == 3 and rr["rr"] == pytest.approx((0.5 + 1.0) / 2)
    assert rr["rr_pairs"] == pytest.approx(2 / 3) and rr["rr_with_consecutive"] == pytest.approx((2 / 3 + 1) / 2)
    rows = [{"rre": 1.0, "rte": 0.0, "success": s, "time_s": 1.0, "scene": sc, "ref_frame": i, "src_frame": j}
            for s, sc, i, j in [(True, "a", 0, 1), (False, "a", 0, 2), (True, "a", 0, 3), (True, "b", 1, 5)]]
    s = summarize(rows, "scans")
    assert s["rr"] == pytest.approx(0.75) and s["rr_scored"] == 3 and s["pairs"] == 4


def test_gt_info_recall_scores_only_the_pairs_that_were_run(tmp_path):
    bench, est = tmp_path / "bench" / "s", tmp_path / "est" / "s"
    bench.mkdir(parents=True), est.mkdir(parents=True)
    pairs = [(0, 2), (0, 3), (1, 3), (1, 4), (2, 4)]
    write_log(bench / "gt.log", [(i, j, 5, np.eye(4)) for i, j in pairs])
    write_info(bench / "gt.info", [(i, j, 5, np.eye(6)) for i, j in pairs])
    write_log(est / "est.log", [(0, 2, 5, np.eye(4)), (1, 3, 5, np.eye(4))])  # two pairs run, both right
    whole = score_logs(tmp_path / "est", tmp_path / "bench")
    assert whole["mean_recall"] == pytest.approx(2 / 5) and whole["pairs"] == 5  # the others count as failures
    run = score_logs(tmp_path / "est", tmp_path / "bench", only={"s": {(0, 2), (1, 3)}})
    assert run["mean_recall"] == pytest.approx(1.0) and run["pairs"] == 2
