"""The benchmark evaluator: metric definitions on hand-made cases, and whole runs on tiny data."""

import json
import subprocess
import sys
import pathlib

import numpy as np
import pytest

from psreg_jax.config import load_config_file
from psreg_jax.eval.report import markdown_table
from psreg_jax.eval.runner import run_evaluation, summarize
from psreg_jax.metrics import chamfer_predator, inlier_ratio, per_scene_mean, rmse_under

REPO = pathlib.Path(__file__).resolve().parents[2]


def test_chamfer_is_zero_for_the_true_transform_and_matches_a_hand_computation():
    raw = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    t_gt = np.eye(4)
    t_gt[:3, 3] = [0.5, 0, 0]  # src -> ref
    src = raw - [0.5, 0, 0]
    ref = raw.copy()
    assert chamfer_predator(t_gt, t_gt, src, ref, raw) == pytest.approx(0.0)
    t_est = np.eye(4)
    t_est[:3, 3] = [0.6, 0, 0]  # 0.1 too far along x
    # src under t_est: raw + 0.1 x -> squared NN distances to raw: 0.01 each; the other direction
    # compares ref with raw moved by t_est t_gt^-1 (= +0.1 x): again 0.01 each
    assert chamfer_predator(t_est, t_gt, src, ref, raw) == pytest.approx(0.02)


def test_rmse_and_inlier_ratio():
    src = np.array([[0.0, 0, 0], [2, 0, 0]])
    t = np.eye(4)
    t[:3, 3] = [0.3, 0, 0]
    assert rmse_under(t, np.eye(4), src) == pytest.approx(0.3)
    ref_c = np.array([[0.0, 0, 0], [1, 0, 0]])
    src_c = np.array([[0.05, 0, 0], [1.2, 0, 0]])
    assert inlier_ratio(ref_c, src_c, np.eye(4)) == 0.5


def test_summaries():
    rows = [{"rre": 1.0, "rte": 0.01, "success": True, "time_s": 1.0, "cd": 0.1},
            {"rre": 9.0, "rte": 0.2, "success": False, "time_s": 3.0, "cd": 0.3}]
    s = summarize(rows, "objects")
    assert s["success_rate"] == 0.5 and s["rre_median"] == 5.0 and s["cd_mean"] == pytest.approx(0.2)
    rows = [{"rre": 1.0, "rte": 0.01, "success": True, "time_s": 1.0, "scene": "a", "ir": 0.5},
            {"rre": 9.0, "rte": 0.2, "success": False, "time_s": 3.0, "scene": "b", "ir": 0.01},
            {"rre": 9.0, "rte": 0.2, "success": True, "time_s": 3.0, "scene": "b", "ir": 0.2}]
    s = summarize(rows, "scans")
    # no fragment numbers: every pair counts; RR per scene, then over scenes (a: 1, b: 0.5)
    assert s["rr"] == pytest.approx(0.75) and s["rr_pairs"] == pytest.approx(2 / 3) and s["rr_scored"] == 3
    # FMR / IR per scene, then over scenes: scene a {0.5}, scene b {0.01, 0.2}
    assert s["ir"] == pytest.approx((0.5 + (0.01 + 0.2) / 2) / 2) and s["ir_pairs"] == pytest.approx(0.71 / 3)
    assert s["fmr"] == pytest.approx((1 + 0.5) / 2) and s["fmr_pairs"] == pytest.approx(2 / 3)
    strict = summarize(rows, "scans", fmr_inlier_ratio=0.3)
    assert strict["fmr"] == pytest.approx((1 + 0) / 2) and strict["fmr_pairs"] == pytest.approx(1 / 3)
    assert per_scene_mean([1, 0, 1, 1], ["a", "b", "b", "c"]) == pytest.approx((1 + 0.5 + 1) / 3)


@pytest.fixture(scope="module")
def modelnet_root(tmp_path_factory):
    import h5py

    root = tmp_path_factory.mktemp("mn")
    rng = np.random.default_rng(0)
    pts = rng.standard_normal((40, 2048, 3)) * [1.0, 0.6, 0.3]
    pts /= np.linalg.norm(pts, axis=2, keepdims=True).max(axis=1, keepdims=True)
    with h5py.File(root / "ply_data_test0.h5", "w") as h:
        h["data"], h["normal"] = pts.astype(np.float32), pts.astype(np.float32)
        h["label"] = np.arange(40).reshape(-1, 1).astype(np.uint8)
    (root / "test_files.txt").write_text("data/modelnet40_ply_hdf5_2048/ply_data_test0.h5\n")
    return root


def test_object_evaluation_of_the_baselines(modelnet_root, tmp_path):
    c = load_config_file(REPO / "configs" / "modelnet.py")
    c.data.root = str(modelnet_root)
    res = run_evaluation(c, None, tmp_path, splits=("test",), methods=("fpfh_ransac", "icp"), max_pairs=3,
                         progress=False)
    summ = res["splits"]["test"]["summary"]
    assert set(summ) == {"FPFH + RANSAC", "ICP (point-to-plane, from I)"}
    assert summ["FPFH + RANSAC"]["pairs"] == 3
    # rows are scored against the dataset's own ground truth
    from psreg_jax.config import translate
    from psreg_jax.data.registry import make_source
    from psreg_jax.metrics import rotation_error_deg

    source = make_source(translate(c), "test", train=False)
    icp = [r for r in res["splits"]["test"]["pairs"] if r["method_kind"] == "icp"]
    rre = [rotation_error_deg(np.asarray(r["transform"])[:3, :3], source[r["index"]]["transform"][:3, :3]) for r in icp]
    assert summ["ICP (point-to-plane, from I)"]["rre_median"] == pytest.approx(np.median(rre))
    saved = json.loads((tmp_path / "results.json").read_text())
    assert len(saved["splits"]["test"]["pairs"]) == 6
    assert "| FPFH + RANSAC |" in (tmp_path / "results.md").read_text()
    assert (tmp_path / "rre_hist_test.png").read_bytes()[:4] == b"\x89PNG"


def test_scan_evaluation_with_a_model_and_ransac_rows(tmp_path):
    import jax

    from tests.registration.test_surface import _real_init
    from psreg_jax.registration.api import Registrar

    c = load_config_file(REPO / "configs" / "test.py")
    c.prior.eval_source = "identity"
    c.prior.iterations = 1
    c.eval.ransac_samples = (64, 16)
    reg = Registrar(jax.tree.map(np.asarray, _real_init(c)), c)
    res = run_evaluation(c, reg, tmp_path, splits=("val",), methods=("model", "icp"), max_pairs=2, progress=False)
    summ = res["splits"]["val"]["summary"]
    assert set(summ) == {"ICP (point-to-plane, from I)", "test (LGR)", "test (RANSAC, 64)", "test (RANSAC, 16)"}
    assert {"fmr", "ir", "rr"} <= set(summ["test (LGR)"])
    assert (tmp_path / "rr_vs_samples_val.png").is_file()
    assert "test (RANSAC, 16)" in markdown_table(res)


def test_the_model_runs_under_the_evaluation_config_not_the_one_stored_with_it(tmp_path):
    """evaluate --config / --set decide the priors and passes: weights stored with a config whose
    prior model is not set evaluate with the prior model the evaluation config names (an error
    before), and another architecture is refused by name."""
    import dataclasses

    import jax

    from tests.registration.test_surface import _real_init
    from psreg_jax.registration.api import Registrar
    from psreg_jax.checkpoints import CheckpointError, export_params
    from psreg_jax.config import translate

    first = load_config_file(REPO / "configs" / "test.py")  # the prior model: no prior of its own
    first.model.moe, first.model.one_way_attention = "none", False
    first.prior.train_source, first.prior.eval_source, first.prior.iterations = "none", "none", 1
    export_params(tmp_path / "first.psreg", jax.tree.map(np.asarray, _real_init(first)), first)
    c = load_config_file(REPO / "configs" / "test.py")
    c.prior.eval_source, c.prior.model_checkpoint, c.prior.iterations = "model", str(tmp_path / "first.psreg"), 2
    stored = load_config_file(REPO / "configs" / "test.py")
    stored.prior.eval_source, stored.prior.model_checkpoint, stored.prior.iterations = "model", "", 1
    reg = Registrar(jax.tree.map(np.asarray, _real_init(c)), stored)
    with pytest.raises(ValueError, match="prior.model_checkpoint"):
        reg.prior_source(None)
    res = run_evaluation(c, reg, tmp_path / "eval", splits=("val",), methods=("model",), max_pairs=1, progress=False)
    assert res["splits"]["val"]["summary"]["test (LGR)"]["pairs"] == 1
    moved = reg.with_config(c)
    assert moved.config.prior.iterations == 2 and moved.variables is reg.variables and reg.config.prior.iterations == 1
    cfg = translate(c)
    other = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, num_heads=1))
    with pytest.raises(CheckpointError, match="another configuration"):
        reg.with_config(other)
    # how the model is computed is not another model: the same weights under the log-domain Sinkhorn
    computed = reg.with_config(dataclasses.replace(cfg, model=cfg.model.replace(sinkhorn_domain="log")))
    assert computed.config.model.sinkhorn_domain == "log" and computed.variables is reg.variables


def test_evaluate_cli_baselines_only(modelnet_root, tmp_path):
    res = subprocess.run([sys.executable, "-m", "psreg_jax.cli.evaluate", "--config", str(REPO / "configs" / "modelnet.py"),
                          "--set", f"data.root={modelnet_root}", "--methods", "fpfh_ransac", "--max-pairs", "2",
                          "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "FPFH + RANSAC" in res.stdout and (tmp_path / "results.json").is_file()
    bad = subprocess.run([sys.executable, "-m", "psreg_jax.cli.evaluate", "--config", str(REPO / "configs" / "modelnet.py"),
                          "--set", "data.root=/nonexistent", "--methods", "icp", "--out", str(tmp_path / "bad")],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "ModelNet root not found" in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "bad").exists()


def test_threedmatch_rows_become_est_logs_scored_with_gt_info(tmp_path):
    import pickle
    import shutil

    from psreg_jax.data.benchmark_files import read_log, write_log
    from psreg_jax.eval.threedmatch_recall import score_scene
    from tests.data.test_threedmatch import MINI, PAIRS, gt
    from tests.eval.test_evaluate import write_info

    root = tmp_path / "3dm"
    shutil.copytree(MINI / "data", root / "data")
    (root / "metadata").mkdir()
    meta = [{"scene_name": s, "frag_id0": i, "frag_id1": j, "pcd0": f"test/{s}/cloud_bin_{i}.pth",
             "pcd1": f"test/{s}/cloud_bin_{j}.pth", "rotation": gt(s, i, j)[:3, :3],
             "translation": gt(s, i, j)[:3, 3], "overlap": 0.5} for s, i, j in PAIRS]
    with open(root / "metadata" / "3DMatch.pkl", "wb") as f:
        pickle.dump(meta, f)
    bench = tmp_path / "bench" / "3DMatch"
    for scene in ("7-scenes-mini",):  # the scene with a non-consecutive (scored) pair
        (bench / scene).mkdir(parents=True)
        pairs = [(i, j) for s, i, j in PAIRS if s == scene]
        write_log(bench / scene / "gt.log", [(i, j, 3, gt(scene, i, j)) for i, j in pairs])
        write_info(bench / scene / "gt.info", pairs)
    c = load_config_file(REPO / "configs" / "geotransformer_3dmatch.py")
    c.data.root, c.eval.benchmark_dir = str(root), str(tmp_path / "bench")
    res = run_evaluation(c, None, tmp_path / "out", splits=("3DMatch",), methods=("icp",), progress=False)
    summ = res["splits"]["3DMatch"]["summary"]["ICP (point-to-plane, from I)"]
    logs = tmp_path / "out" / "est_logs" / "3DMatch" / "icp__point_to_plane__from_i"
    rows = {(r["scene"], r["ref_frame"], r["src_frame"]): r for r in res["splits"]["3DMatch"]["pairs"]}
    for scene in {s for s, _, _ in PAIRS}:
        for e in read_log(logs / scene / "est.log"):
            np.testing.assert_allclose(e.matrix, rows[(scene, e.i, e.j)]["transform"], atol=1e-9)
    expected = score_scene(bench / "7-scenes-mini", logs / "7-scenes-mini" / "est.log")
    assert expected["pairs"] == 1 and summ["rr_official"] == expected["recall"]
    assert "RR (gt.info)" in markdown_table(res)
    # the GeoTransformer layout's <root>/metadata/benchmarks is found without being asked for
    (root / "metadata" / "benchmarks").mkdir()
    (tmp_path / "bench" / "3DMatch").rename(root / "metadata" / "benchmarks" / "3DMatch")
    c.eval.benchmark_dir = ""
    found = run_evaluation(c, None, tmp_path / "out2", splits=("3DMatch",), methods=("icp",), progress=False)
    assert found["splits"]["3DMatch"]["summary"]["ICP (point-to-plane, from I)"]["rr_official"] == expected["recall"]
    # asked for and missing: an error naming the folder
    c.eval.benchmark_dir = str(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="eval.benchmark_dir.*nowhere"):
        run_evaluation(c, None, tmp_path / "out3", splits=("3DMatch",), methods=("icp",), progress=False)


def test_eval_scalars_go_to_tensorboard_and_jsonl(tmp_path):
    from psreg_jax.cli.evaluate import log_eval_scalars

    results = {"splits": {"test": {"summary": {"demo (LGR)": {"rre_median": 4.4, "success_rate": 0.5, "pairs": 10,
                                                              "rre_mean": float("nan")}}}}}
    log_eval_scalars(tmp_path, results, step=811)
    events = b"".join(p.read_bytes() for p in (tmp_path / "tensorboard").glob("events.out.tfevents.*"))
    assert b"eval/test/demo__LGR_/rre_median" in events and b"rre_mean" not in events  # tags sanitised
    row = json.loads((tmp_path / "metrics_eval.jsonl").read_text())
    assert row["step"] == 811 and row["test"]["demo (LGR)"]["success_rate"] == 0.5


def test_an_interrupted_evaluation_resumes_pair_by_pair_to_the_same_rows(modelnet_root, tmp_path, monkeypatch):
    from psreg_jax.eval import runner as eval_runner

    from psreg_jax import baselines

    def centroid_shift(ref, src, *a, **k):  # Open3D's RANSAC and ICP vary between calls (threads)
        t = np.eye(4)
        t[:3, 3] = np.mean(ref, 0) - np.mean(src, 0)
        return t

    monkeypatch.setattr(baselines, "fpfh_ransac", centroid_shift)
    monkeypatch.setattr(baselines, "icp_point_to_plane", centroid_shift)
    c = load_config_file(REPO / "configs" / "modelnet.py")
    c.data.root = str(modelnet_root)
    kw = dict(splits=("test",), methods=("fpfh_ransac", "icp"), max_pairs=5, progress=False)
    whole = run_evaluation(c, None, tmp_path / "whole", **kw)
    calls = {"n": 0}
    real = eval_runner.baseline_rows

    def interrupted(*a, **k):
        calls["n"] += 1
        if calls["n"] == 4:  # Ctrl-C during the fourth pair
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(eval_runner, "baseline_rows", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_evaluation(c, None, tmp_path / "resumed", **kw)
    assert len((tmp_path / "resumed" / "partial" / "test.jsonl").read_text().splitlines()) == 3
    calls["n"] = 10  # no more interruptions; count the pairs computed again
    resumed = run_evaluation(c, None, tmp_path / "resumed", **kw)
    assert calls["n"] == 12  # pairs 4 and 5 only
    strip = lambda rows: [{k: v for k, v in r.items() if k != "time_s"} for r in rows]  # noqa: E731
    assert strip(resumed["splits"]["test"]["pairs"]) == strip(whole["splits"]["test"]["pairs"])
    # another setting is another evaluation: nothing is reused
    c.eval.fpfh_voxel = 0.07
    calls["n"] = 10
    run_evaluation(c, None, tmp_path / "resumed", **kw)
    assert calls["n"] == 15


def test_fpfh_with_normals_towards_the_centroid_does_not_depend_on_the_pose():
    """orient='centroid': the same cloud turned anywhere gets the same FPFH features (the voxel is far
    below the spacing, so the grid keeps every point); Open3D's own normal signs change with the pose."""
    from scipy.spatial.transform import Rotation

    from psreg_jax import baselines

    rng = np.random.default_rng(0)
    u, v = rng.uniform(0, 2 * np.pi, (2, 1500))
    pts = np.stack([(0.7 + 0.25 * np.cos(v)) * np.cos(u), (0.7 + 0.25 * np.cos(v)) * np.sin(u), 0.25 * np.sin(v)], 1)
    pts = pts[pts[:, 0] < 0.4]  # a partial view
    r = Rotation.from_euler("xyz", [100, -40, 150], degrees=True).as_matrix()
    from scipy.spatial import cKDTree

    feats = {}
    for orient in ("none", "centroid"):
        pa, fa = baselines.fpfh_features(pts, 1e-4, 1000.0, 2000.0, orient)
        pb, fb = baselines.fpfh_features(pts @ r.T + 0.3, 1e-4, 1000.0, 2000.0, orient)
        back = (np.asarray(pb.points) - 0.3) @ r  # the voxel grid reorders the points: match them
        d, idx = cKDTree(back).query(np.asarray(pa.points))
        assert d.max() < 1e-9
        # per point, the largest bin difference (of histograms summing to 300): its median
        feats[orient] = np.median(np.abs(np.asarray(fa.data) - np.asarray(fb.data)[:, idx]).max(0))
    # centroid: equal but for the few points whose normal is perpendicular to the centroid's direction
    assert feats["centroid"] < 1.0 and feats["none"] > 10.0, feats
    with pytest.raises(ValueError, match="orient must be one of"):
        baselines.fpfh_features(pts, 0.05, orient="outward")


def test_confidence_calibration_chooses_on_validation_rows_only(tmp_path, capsys):
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "experiments"))
    import calibrate_confidence

    rng = np.random.default_rng(0)
    lines = []
    for i in range(200):
        ok = bool(i % 2)
        fit = float(np.clip(rng.normal(0.7 if ok else 0.4, 0.08), 0, 1))
        lines.append(json.dumps({"digest": "d", "pair": i, "rows": [
            {"method": "m (LGR)", "success": ok, "fitness": fit, "margin": float("nan")},
            {"method": "m (RANSAC 50k)", "success": ok}]}))
    val = tmp_path / "furniture_val.jsonl"
    val.write_text("\n".join(lines) + "\n")
    assert calibrate_confidence.main([str(val), "--json"]) == 0
    table = json.loads(capsys.readouterr().out)
    chosen = [r for r in table if r["chosen"]]
    assert len(chosen) == 1 and chosen[0]["false_accept"] <= 0.1 and 0.45 <= chosen[0]["min_fitness"] <= 0.65
    lower = [r for r in table if r["min_fitness"] < chosen[0]["min_fitness"]]
    assert all(r["false_accept"] > 0.1 for r in lower)  # the smallest threshold that meets the bound
    with pytest.raises(SystemExit, match="margin"):
        calibrate_confidence.main([str(val), "--score", "margin"])  # no pose search: no margins
    test = tmp_path / "furniture_test.jsonl"
    test.write_text(val.read_text())
    with pytest.raises(SystemExit, match="test split"):
        calibrate_confidence.main([str(test)])


def test_the_confidence_and_the_search_gain_are_chosen_on_validation_rows(tmp_path, capsys):
    """--score confidence fits the logistic weights and thresholds them; --search-gain replays
    each search's choice from its candidates and keeps the gain with the best success."""
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "experiments"))
    import calibrate_confidence

    rng = np.random.default_rng(1)

    def cand(name, fit, ok):
        return {"name": name, "fitness": fit, "success": ok, "rre": 1.0 if ok else 170.0, "rte": 0.0}

    lines = []
    for i in range(120):
        ok = bool(i % 2)
        ir = float(np.clip(rng.normal(0.7 if ok else 0.3, 0.1), 0, 1))
        if i % 4 < 2:  # within 45 degrees: the first answer is right, a flip fits 0.03 better
            cands = [cand("first prior", 0.5, True), cand("first pass 1", 0.55, True), cand("search", 0.58, False)]
            chosen_ok = False
        else:  # any pose: the first answer is wrong, the search finds the truth, far fitter
            cands = [cand("first prior", 0.2, False), cand("first pass 1", 0.25, False), cand("search", 0.6, True)]
            chosen_ok = True
        row = {"method": "m (LGR)", "success": chosen_ok, "fitness": 0.58 if chosen_ok else 0.6,
               "margin": float(rng.uniform(0.3, 0.6)), "model_inlier_ratio": ir if chosen_ok else 0.2,
               "candidates": cands, "search_gain": 0.0}
        lines.append(json.dumps({"digest": "d", "pair": i, "rows": [row]}))
    val = tmp_path / "so3" / "partial" / "furniture_val.jsonl"
    val.parent.mkdir(parents=True)
    val.write_text("\n".join(lines) + "\n")
    assert calibrate_confidence.main([str(val), "--search-gain", "--json"]) == 0
    table = json.loads(capsys.readouterr().out)
    chosen = next(r for r in table if r["chosen"])
    assert table[0]["search_gain"] == 0.0 and table[0]["mean"] == pytest.approx(0.5)  # what ran
    assert 0.03 < chosen["search_gain"] <= 0.35 and chosen["mean"] == pytest.approx(1.0)
    assert calibrate_confidence.main([str(val), "--score", "confidence", "--json"]) == 0
    table = json.loads(capsys.readouterr().out)
    chosen = next(r for r in table if r["chosen"])
    assert len(chosen["confidence_weights"]) == 4 and chosen["false_accept"] <= 0.1
    assert chosen["false_reject"] < 0.2  # the inlier ratio separates them
    no_search = tmp_path / "near" / "partial" / "furniture_val.jsonl"
    no_search.parent.mkdir(parents=True)
    no_search.write_text(json.dumps({"digest": "d", "pair": 0, "rows": [
        {"method": "m (LGR)", "success": True, "fitness": 0.5, "margin": 0.5, "model_inlier_ratio": 0.5,
         "candidates": [cand("prior", 0.5, True)]}]}) + "\n")
    with pytest.raises(SystemExit, match="no pose search"):
        calibrate_confidence.main([str(no_search), "--search-gain"])


def test_the_search_policy_is_replayed_from_rows_that_searched_every_pair(tmp_path, capsys):
    """--search-policy: on rows whose first answer and every candidate (transform, fitness, inlier
    ratio) were recorded, the confidence trigger and choice keep a right, confident first answer
    that a flip out-fits, and still take the search's answer when the first one is wrong."""
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "experiments"))
    import calibrate_confidence
    from psreg_jax.registration.confidence import confidence_score

    w = (-2.1498, 0.1558, 2.0188, 2.4667)
    flip = np.diag([-1.0, -1.0, 1.0, 1.0]).tolist()
    eye = np.eye(4).tolist()

    def cand(name, t, fit, ir, ok):
        return {"name": name, "transform": t, "fitness": fit, "inlier_ratio": ir, "success": ok}

    lines = []
    for i in range(40):
        if i % 2:  # right and confident; a flip fits 0.05 better
            first = {"fitness": 0.58, "margin": 0.58, "inlier_ratio": 0.7, "success": True}
            cands = [cand("first prior", eye, 0.55, 0.6, True), cand("first pass 1", eye, 0.58, 0.7, True),
                     cand("search", flip, 0.65, 0.3, False)]
        else:  # wrong; the search finds the truth
            first = {"fitness": 0.3, "margin": 0.3, "inlier_ratio": 0.1, "success": False}
            cands = [cand("first prior", flip, 0.25, 0.1, False), cand("first pass 1", flip, 0.3, 0.1, False),
                     cand("search", eye, 0.7, 0.6, True)]
        first["confidence"] = confidence_score(w, first["fitness"], first["margin"], first["inlier_ratio"])
        row = {"method": "m (LGR)", "success": True, "fitness": 0.6, "first_answer": first, "candidates": cands}
        lines.append(json.dumps({"digest": "d", "pair": i, "rows": [row]}))
    val = tmp_path / "m45" / "partial" / "furniture_val.jsonl"
    val.parent.mkdir(parents=True)
    val.write_text("\n".join(lines) + "\n")
    assert calibrate_confidence.main([str(val), "--search-policy", "--weights=" + ",".join(map(str, w)), "--json"]) == 0
    table = json.loads(capsys.readouterr().out)
    by = {(r["trigger"], r["threshold"], r["search_gain"]): r for r in table}
    assert by[("fitness", 0.6, 0.0)]["mean"] == pytest.approx(0.5)  # the flip wins on fitness
    assert by[("fitness", 0.6, 0.12)]["mean"] == pytest.approx(1.0)
    assert by[("confidence", 1.01, 0.0)]["mean"] == pytest.approx(1.0)  # the first answer is more confident
    chosen = next(r for r in table if r["chosen"])
    assert chosen["mean"] == pytest.approx(1.0) and chosen["searched"] <= 1.0
    with pytest.raises(SystemExit, match="--weights"):
        calibrate_confidence.main([str(val), "--search-policy"])
    plain = tmp_path / "plain" / "partial" / "furniture_val.jsonl"
    plain.parent.mkdir(parents=True)
    plain.write_text(json.dumps({"digest": "d", "pair": 0, "rows": [{"method": "m (LGR)", "success": True, "fitness": 0.5,
                                                                     "candidates": []}]}) + "\n")
    with pytest.raises(SystemExit, match="first answer and a search"):
        calibrate_confidence.main([str(plain), "--search-policy", "--weights=1,1,1,1"])


def test_more_seeds_and_the_agreement_choice_are_replayed_from_the_rows(tmp_path, capsys):
    """--search-policy on rows whose search ran the passes from two seeds: with one seed (the
    fittest, a flip) the pair fails; with two, the agreement choice (prior.search_select =
    agreement) takes the second seed's estimate, which its correspondences agree with."""
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "experiments"))
    import calibrate_confidence
    from psreg_jax.registration.confidence import confidence_score

    w = (-2.1498, 0.1558, 2.0188, 2.4667)
    flip, eye = np.diag([-1.0, -1.0, 1.0, 1.0]).tolist(), np.eye(4).tolist()
    quarter = [[0.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]

    def cand(name, t, fit, ir, ok):
        return {"name": name, "transform": t, "fitness": fit, "inlier_ratio": ir, "success": ok}

    first = {"fitness": 0.3, "margin": 0.3, "inlier_ratio": 0.1, "success": False}
    first["confidence"] = confidence_score(w, 0.3, 0.3, 0.1)
    cands = [cand("first prior", quarter, 0.25, 0.1, False), cand("first pass 1", quarter, 0.3, 0.1, False),
             cand("search", flip, 0.72, 0.2, False), cand("search pass 1", flip, 0.74, 0.25, False),
             cand("search seed 2", eye, 0.6, 0.5, True), cand("search seed 2 pass 1", eye, 0.7, 0.8, True)]
    row = {"method": "m (LGR)", "success": False, "fitness": 0.74, "first_answer": first, "candidates": cands}
    lost = {**row, "candidates": [{**c, "success": False} for c in cands]}  # no seed is right
    val = tmp_path / "so3" / "partial" / "furniture_val.jsonl"
    val.parent.mkdir(parents=True)
    val.write_text("".join(json.dumps({"digest": "d", "pair": i, "rows": [r]}) + "\n" for i, r in enumerate([row, lost])))
    assert calibrate_confidence.main([str(val), "--search-policy", "--weights=" + ",".join(map(str, w)), "--json",
                                      "--refit"]) == 0
    table = json.loads(capsys.readouterr().out)
    by = {(r["select"], r["seeds"], r["threshold"]): r["mean"] for r in table}
    assert by[("confidence", 1, 1.01)] == 0.0 and by[("agreement", 1, 1.01)] == 0.0
    assert by[("agreement", 2, 1.01)] == 0.5
    chosen = next(r for r in table if r["chosen"])
    assert chosen["mean"] == 0.5 and chosen["seeds"] == 2 and chosen["wrong_valid"][1] == 1
    # the confidence refitted on what that setting returns: the right answer scores above the wrong one
    refit = chosen["refit"]
    assert len(refit["confidence_weights"]) == 4 and refit["estimates"] == 2
    assert refit["chosen"]["false_accept"] <= 0.1
    assert calibrate_confidence.search_seed("search seed 12 pass 3") == 12
    assert calibrate_confidence.search_seed("search pass 1") == 1 and calibrate_confidence.search_seed("first prior") == 0
