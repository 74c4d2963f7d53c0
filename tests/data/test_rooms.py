"""The rendered rooms corpus and the depth-sensor model, on a generated furniture catalogue."""

import json
import pathlib

import numpy as np
import pytest
from scipy.spatial import cKDTree

from psreg_jax.data import room_scenes, rooms
from psreg_jax.data.benchmark_files import read_info, read_log
from psreg_jax.data.depth_sensor import DepthSensor, depth_edges
from psreg_jax.data.packaged import furniture_split
from psreg_jax.data.threedmatch import ThreeDMatchPairs

CUBE = "".join(f"v {x} {y} {z}\n" for x in (0, 1) for y in (0, 1) for z in (0, 1)) + \
    "f 1 2 4 3\nf 5 7 8 6\nf 1 5 6 2\nf 3 4 8 7\nf 1 3 7 5\nf 2 6 8 4\n"
SMALL_SENSOR = DepthSensor(width=96, height=72, fx=87.75, fy=87.75)
TINY = rooms.CorpusSpec(rooms=(("train", 2), ("val", 1), ("test", 1)), fragments_per_room=5, frames_per_fragment=3,
                        min_fragment_points=200, sensor=SMALL_SENSOR)


def make_catalog(raw: pathlib.Path, per_split: int = 6) -> list[dict]:
    """raw/furniture/catalog.json + cube OBJs: at least `per_split` items of every furniture split."""
    folder = raw / "furniture" / "Lib"
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    entries, counts, k = [], {}, 0
    categories = ("Living room", "Kitchen", "Bedroom", "Office", "Bathroom", "Lights")
    while min(counts.get(s, 0) for s in room_scenes.ROOM_FURNITURE["train"] + room_scenes.ROOM_FURNITURE["val"]
              + room_scenes.ROOM_FURNITURE["test"]) < per_split:
        k += 1
        e = {"library": "Lib", "id": f"Lib#item{k}", "index": k, "category": categories[k % len(categories)],
             "name": f"item {k}", "file": f"Lib/{k:04d}.obj", "model": f"item{k}.obj",
             "width": float(rng.uniform(30, 120)), "depth": float(rng.uniform(20, 60)),
             "height": float(rng.uniform(20, 150)) if k % 3 else float(rng.uniform(10, 40))}
        split = furniture_split(e)
        if counts.get(split, 0) >= 3 * per_split:
            continue
        counts[split] = counts.get(split, 0) + 1
        (folder / f"{k:04d}.obj").write_text(CUBE)
        entries.append(e)
    (raw / "furniture" / "catalog.json").write_text(json.dumps(entries))
    return entries


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    base = tmp_path_factory.mktemp("rooms")
    make_catalog(base / "raw")
    summary = rooms.build_rooms(base / "raw", base / "out", TINY, sources="test")
    return base, summary


def test_the_corpus_is_read_by_threedmatch_pairs_and_its_transforms_align(corpus):
    base, summary = corpus
    assert summary["built_now"] == 4 and summary["pairs"]["train"] > 0
    for split in ("train", "val", "3DMatch", "3DLoMatch"):
        ds = ThreeDMatchPairs(base / "out", split, point_limit=None)
        assert not ds.missing_fragments()
        for p in ds.pairs:
            s = ds[ds.pairs.index(p)]
            moved = s["src_points"] @ s["transform"][:3, :3].T + s["transform"][:3, 3]
            d, _ = cKDTree(s["ref_points"]).query(moved, distance_upper_bound=rooms.OVERLAP_RADIUS)
            assert np.mean(np.isfinite(d)) == pytest.approx(p.overlap, abs=1e-6)
            lo, hi = {"3DMatch": (0.3, 1.0), "3DLoMatch": (0.1, 0.3)}.get(split, (0.1, 1.0))
            assert lo < p.overlap <= hi
    assert {p.scene for p in ThreeDMatchPairs(base / "out", "val").pairs} == {"room_val_000"}


def test_gt_log_and_gt_info_round_trip_and_score_the_ground_truth_as_registered(corpus, tmp_path):
    from psreg_jax.data.benchmark_files import write_log
    from psreg_jax.eval.threedmatch_recall import score_logs

    base, _ = corpus
    record = json.loads((base / "out" / "data" / "test" / "room_test_000" / "room.json").read_text())
    for bench, lo, hi in (("3DMatch", 0.3, 1.01), ("3DLoMatch", 0.1, 0.3)):
        folder = base / "out" / "metadata" / "benchmarks" / bench / "room_test_000"
        log, info = read_log(folder / "gt.log"), read_info(folder / "gt.info")
        sel = [p for p in record["pairs"] if lo < p["overlap"] <= hi]
        assert [(e.i, e.j) for e in log] == [(p["i"], p["j"]) for p in sel] == [(e.i, e.j) for e in info]
        for e, p in zip(log, sel):
            np.testing.assert_allclose(e.matrix, p["transform"], atol=1e-10)
            assert e.n == record["num_fragments"]
        for e in info:  # symmetric, positive semi-definite, Sigma_00 = the overlap point count
            np.testing.assert_allclose(e.matrix, e.matrix.T)
            assert np.linalg.eigvalsh(e.matrix).min() > -1e-6 * e.matrix[0, 0] and e.matrix[0, 0] > 0
        # the ground truth as an estimate registers every pair; a 0.5 m shift registers none
        for shift, expect in ((0.0, 1.0), (0.5, 0.0)):
            est = tmp_path / f"{bench}{shift}" / "room_test_000"
            est.mkdir(parents=True)
            write_log(est / "est.log", [(e.i, e.j, e.n, e.matrix + np.outer(np.eye(4)[2], np.eye(4)[3]) * shift)
                                        for e in log])
            res = score_logs(est.parent, folder.parent)
            if res["scenes"]["room_test_000"]["pairs"]:
                assert res["mean_recall"] == expect


def test_information_matrix_gives_the_mean_squared_displacement():
    from scipy.spatial.transform import Rotation

    from psreg_jax.metrics import threedmatch_transform_error

    rng = np.random.default_rng(1)
    src = rng.uniform(-1, 1, (500, 3))
    info = rooms.information_matrix(src, src, np.eye(4))
    assert info[0, 0] == 500
    delta = np.eye(4)
    delta[:3, :3] = Rotation.from_rotvec([0.01, -0.02, 0.015]).as_matrix()
    delta[:3, 3] = [0.01, 0.02, -0.03]
    moved = src @ delta[:3, :3].T + delta[:3, 3]
    msd = np.mean(np.sum((moved - src) ** 2, axis=1))
    assert threedmatch_transform_error(np.eye(4), delta, info) == pytest.approx(msd, rel=2e-3)


def test_rooms_are_deterministic_and_an_interrupted_build_resumes(corpus, tmp_path):
    base, _ = corpus
    out = tmp_path / "out"
    # a build stopped after two rooms, with a third half written
    rooms.build_rooms(base / "raw", out, rooms.CorpusSpec(**{**TINY.__dict__, "rooms": (("train", 2),)}), sources="test")
    partial = out / "data" / "test" / ".room_test_000.partial"
    partial.mkdir(parents=True)
    (partial / "cloud_bin_0.pth").write_bytes(b"half")
    summary = rooms.build_rooms(base / "raw", out, TINY, sources="test")
    assert summary["built_now"] == 2  # the val and the test room; the two train rooms were kept
    assert not partial.exists()
    for sub, name in (("train", "room_train_001"), ("test", "room_test_000")):
        a = sorted((base / "out" / "data" / sub / name).glob("*.pth"))
        b = sorted((out / "data" / sub / name).glob("*.pth"))
        assert [p.name for p in a] == [p.name for p in b] and a
        assert all(x.read_bytes() == y.read_bytes() for x, y in zip(a, b))
    # another seed is another corpus, and it replaces this one's rooms
    other = rooms.build_rooms(base / "raw", out, rooms.CorpusSpec(**{**TINY.__dict__, "seed": 1}), sources="test")
    assert other["built_now"] == 4 and other["digest"] != summary["digest"]


def test_a_room_split_never_mixes_furniture_splits(corpus):
    base, _ = corpus
    catalog = {e["file"]: e for e in json.loads((base / "raw" / "furniture" / "catalog.json").read_text())}
    for folder in sorted((base / "out" / "data").glob("*/room_*")):
        record = json.loads((folder / "room.json").read_text())
        used = {furniture_split(catalog[it["file"]]) for it in record["items"]}
        assert used and used <= set(room_scenes.ROOM_FURNITURE[record["split"]]), (record["name"], used)


def test_fragments_of_a_pair_share_no_point(corpus):
    """Two fragments of one room are separate sensor passes: the nearest neighbour of a source point
    in its overlap lies millimetres away, where a cut of one shared cloud gives exactly 0."""
    base, _ = corpus
    ds = ThreeDMatchPairs(base / "out", "train", point_limit=None)
    for k in range(len(ds)):
        s = ds[k]
        moved = s["src_points"] @ s["transform"][:3, :3].T + s["transform"][:3, 3]
        d, _ = cKDTree(s["ref_points"]).query(moved, distance_upper_bound=rooms.OVERLAP_RADIUS)
        d = d[np.isfinite(d)]
        assert np.mean(d < 1e-4) < 0.01 and np.median(d) > 1e-3
        # the same statistic on a shared-point cut: the overlap half of one cloud in two fragments
        shared = s["ref_points"][: len(s["ref_points"]) // 2]
        d_shared, _ = cKDTree(s["ref_points"]).query(shared)
        assert np.median(d_shared) == 0.0


def test_missing_furniture_names_the_fetch_command(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"psreg-fetch --only furniture"):
        rooms.build_rooms(tmp_path / "raw", tmp_path / "out", TINY)


def test_fetch_cli_reports_missing_furniture_in_one_line(tmp_path, capsys):
    from psreg_jax.cli.fetch import main as fetch_main
    from psreg_jax.data import fetch

    def no_package(*a, **k):
        raise fetch.FetchError("cannot download sweethome3d-furniture (offline); download it by hand")

    mp = pytest.MonkeyPatch()
    mp.setattr(fetch, "_download", no_package)
    try:
        assert fetch_main(["--cache-dir", str(tmp_path), "--only", "rooms"]) == 2
    finally:
        mp.undo()
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "sweethome3d-furniture" in err


# ---- the depth-sensor model against its formulas

def wall_depth(sensor: DepthSensor, z0: float) -> np.ndarray:
    return np.full((sensor.height, sensor.width), z0)


@pytest.mark.parametrize("z0", [0.8, 1.5, 2.5, 3.5])
def test_axial_noise_matches_its_formula(z0):
    sensor = DepthSensor(width=200, height=150, disparity_subpixel=1e6, far_dropout=0.0, dark_dropout=0.0)
    rng = np.random.default_rng(0)
    depth, valid = sensor.measure(wall_depth(sensor, z0), np.ones((150, 200)), np.ones((150, 200)), rng)
    err = depth[valid] - z0
    sigma = sensor.axial_sigma(z0)
    assert sigma == pytest.approx(0.0012 + 0.0019 * (z0 - 0.4) ** 2)
    assert abs(err.mean()) < 4 * sigma / np.sqrt(err.size) + 1e-6
    assert err.std() == pytest.approx(sigma, rel=0.03)


def test_disparity_quantisation_steps_grow_with_the_square_of_depth():
    sensor = DepthSensor()
    fb = sensor.disparity_focal * sensor.baseline
    for z in (1.0, 2.0, 3.0):
        levels = np.unique(sensor.quantize(np.linspace(z - 0.1, z + 0.1, 20001)))
        step = np.median(np.diff(levels))
        assert step == pytest.approx(z ** 2 / (fb * sensor.disparity_subpixel), rel=0.1)
        d = fb / levels * sensor.disparity_subpixel  # every level is a whole sub-pixel disparity
        np.testing.assert_allclose(d, np.round(d), atol=1e-6)


def test_missing_returns_at_grazing_angles_far_dark_and_at_depth_edges():
    sensor = DepthSensor()
    angles = np.radians([0.0, 60.0, 77.5, 86.0])
    keep = sensor.keep_probability(np.full(4, 1.0), np.cos(angles), np.ones(4))
    np.testing.assert_allclose(keep, [1.0, 1.0, 0.5, 0.0], atol=1e-9)
    far = sensor.keep_probability(np.array([1.0, sensor.max_range]), np.ones(2), np.ones(2))
    assert far[0] == 1.0 and far[1] == pytest.approx(1 - sensor.far_dropout)
    dark = sensor.keep_probability(np.ones(2), np.ones(2), np.array([0.5, 0.0]))
    assert dark[0] == 1.0 and dark[1] == pytest.approx(1 - sensor.dark_dropout * 0.5)
    # measured rates follow the probabilities
    rng = np.random.default_rng(0)
    z = np.full((200, 200), 1.5)
    _, valid = sensor.measure(z, np.full(z.shape, np.cos(np.radians(77.5))), np.ones(z.shape), rng)
    assert valid[1:-1, 1:-1].mean() == pytest.approx(0.5, abs=0.02)
    # a step in depth: both sides of the edge are lost, flat parts are kept
    z = np.where(np.arange(50)[None, :] < 25, 1.0, 2.0) * np.ones((40, 1))
    edge = depth_edges(z, np.isfinite(z), sensor.edge_jump)
    assert edge[:, 24].all() and edge[:, 25].all() and not edge[:, 10].any()
    # beyond the range and no hit: no return
    depth, valid = sensor.measure(np.array([[np.inf, 9.0, 0.2]]), np.ones((1, 3)), np.ones((1, 3)), rng)
    assert not valid.any() and np.isinf(depth).all()


def test_a_rendered_wall_lies_where_the_camera_sees_it():
    """A plane 2 m in front of the camera, rendered and back-projected: its points lie on it within
    the noise, and the lateral noise has the stated spread."""
    from psreg_jax.data.depth_sensor import Renderer

    sensor = DepthSensor(width=120, height=90, fx=110.0, fy=110.0, disparity_subpixel=1e6)
    verts = np.array([[-5, -5, 2.0], [5, -5, 2.0], [5, 5, 2.0], [-5, 5, 2.0]])
    renderer = Renderer(verts, np.array([[0, 1, 2], [0, 2, 3]]), np.ones(2), sensor)
    z, cos, _ = renderer.true_depth(np.eye(4))
    np.testing.assert_allclose(z, 2.0, atol=1e-5)
    pts = renderer.render(np.eye(4), np.random.default_rng(0))
    assert len(pts) > 0.95 * 120 * 90 * 0.97
    assert np.std(pts[:, 2] - 2.0) == pytest.approx(sensor.axial_sigma(2.0), rel=0.1)
    offsets = sensor.lateral_offsets((300, 300), np.random.default_rng(1))
    assert offsets.std() == pytest.approx(sensor.lateral_px * sensor.fx / sensor.disparity_focal, rel=0.02)


# ---- the baselines are tuned on the validation split only

def test_the_baseline_sweep_reads_only_the_validation_split(corpus, monkeypatch, capsys):
    from psreg_jax.cli import tune_baselines
    from psreg_jax.cli import load_config
    from psreg_jax.data import registry

    base, _ = corpus
    seen = []
    real = registry.make_source

    def recording(cfg, split=None, train=True):
        seen.append(split)
        return real(cfg, split, train)

    monkeypatch.setattr(registry, "make_source", recording)
    _, cfg = load_config("configs/geotransformer_3dmatch.py", [f"data.root={base / 'out'}"])
    assert cfg.data.val_split == "val" and "val" not in cfg.data.eval_splits
    res = tune_baselines.run_sweep(cfg, max_pairs=2, voxels=(0.05, 0.075), progress=False)
    assert seen == ["val"] and res["split"] == "val" and len(res["fpfh"]) == 2 * 2 * 2
    assert res["chosen"]["fpfh_voxel"] in (0.05, 0.075)
    assert tune_baselines.score(tune_baselines.best(res["fpfh"])["summary"]) == \
        max(tune_baselines.score(r["summary"]) for r in res["fpfh"])
    assert res["overrides"].startswith("--config.eval.fpfh_voxel=")
    # a test split is refused, in one line from the command line
    with pytest.raises(ValueError, match="a test split never chooses anything"):
        tune_baselines.run_sweep(cfg, split="3DMatch", max_pairs=1, voxels=(0.05,), progress=False)
    code = tune_baselines.main(["--config", "configs/geotransformer_3dmatch.py", f"--config.data.root={base / 'out'}",
                                "--config.data.val_split=3DMatch"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.count("\n") == 0 and "eval_splits" in err


def _run(*args, timeout=900):
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-m", *map(str, args)], capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, res.stderr[-2000:]
    return res


@pytest.fixture(scope="module")
def first_model(corpus, tmp_path_factory):
    """configs/geotransformer_3dmatch.py (the 3DMatch first model) as users run it, pointed at the
    tiny corpus: two training steps, exported."""
    base, _ = corpus
    work = tmp_path_factory.mktemp("geotr") / "run"
    _run("psreg_jax.train", "--config=configs/geotransformer_3dmatch.py", f"--config.data.root={base / 'out'}",
         f"--workdir={work}", "--config.train.num_steps=2", "--config.train.ckpt_every=2", "--config.train.log_every=1")
    assert (work / "checkpoints" / "2").is_dir()
    export = work.parent / "geotr.psreg"
    _run("psreg_jax.cli.export", f"--workdir={work}", f"--out={export}")
    return work, export


@pytest.mark.slow
def test_the_3dmatch_config_trains_and_the_gt_info_evaluator_scores_on_the_corpus(corpus, first_model, tmp_path):
    """The first model's two steps, then the evaluation with the official gt.info recall."""
    base, _ = corpus
    work, _ = first_model
    out = tmp_path / "eval"
    _run("psreg_jax.cli.evaluate", "--config=configs/geotransformer_3dmatch.py", f"--config.data.root={base / 'out'}",
         f"--workdir={work}", f"--out={out}", "--splits=3DMatch", "--max-pairs=2", "--methods=model,fpfh_ransac")
    res = json.loads((out / "results.json").read_text())
    summary = res["splits"]["3DMatch"]["summary"]
    assert {"FPFH + RANSAC", "geotransformer_3dmatch (LGR)"} <= set(summary)
    assert all(s["pairs"] == 2 and "rr_official" in s for s in summary.values())
    assert "FPFH + RANSAC: voxel" in (out / "results.md").read_text()


@pytest.mark.heavy  # the full 3DMatch PSReg training step compiles (~5-10 min here; make test-heavy)
def test_psreg_trains_on_the_dumped_priors_of_its_first_model(corpus, first_model, tmp_path):
    """The paper's two stages with configs/3dmatch.py on the tiny corpus: the first model's
    estimates dumped for every split, PSReg trained two steps on them, evaluated with gt.info."""
    base, _ = corpus
    _, export = first_model
    root = f"--config.data.root={base / 'out'}"
    priors = tmp_path / "priors"
    _run("psreg_jax.cli.dump_priors", "--config=configs/3dmatch.py", root, f"--checkpoint={export}",
         "--split=train,val,3DMatch", f"--out={priors}")
    dumped = json.loads((priors / "train.json").read_text())
    assert dumped and len(list(priors.rglob("*.npz"))) > 0
    work = tmp_path / "psreg"
    prior_flags = [f"--config.prior.file_root={priors}", f"--config.prior.model_checkpoint={export}"]
    _run("psreg_jax.train", "--config=configs/3dmatch.py", root, f"--workdir={work}", *prior_flags,
         "--config.train.num_steps=2", "--config.train.ckpt_every=2", "--config.train.log_every=1")
    assert (work / "checkpoints" / "2").is_dir()
    out = tmp_path / "eval"
    _run("psreg_jax.cli.evaluate", "--config=configs/3dmatch.py", root, *prior_flags, f"--workdir={work}",
         f"--out={out}", "--splits=3DMatch", "--max-pairs=2", "--methods=model")
    summary = json.loads((out / "results.json").read_text())["splits"]["3DMatch"]["summary"]
    (label,) = [k for k in summary if k.endswith("(LGR)")]
    assert summary[label]["pairs"] == 2 and "rr_official" in summary[label]
