"""The front door: psreg_jax.register, the Registrar, exports, and the command line."""

import dataclasses
import json
import pathlib
import subprocess
import sys

import jax
import numpy as np
import pytest

import psreg_jax
from psreg_jax.registration.api import Registrar
from psreg_jax.checkpoints import CheckpointError, export_params, import_params
from psreg_jax.config import load_config_file, translate
from psreg_jax.data.synthetic import fragment_pair
from psreg_jax.registration.inference import registration_fn

REPO = pathlib.Path(__file__).resolve().parents[2]



@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """An export of the tiny test config (prior-guided, identity prior at inference)."""
    c = load_config_file(REPO / "configs" / "test.py")
    c.prior.eval_source = "identity"
    variables = jax.tree.map(np.asarray, _real_init(c))
    path = tmp_path_factory.mktemp("ckpt") / "tiny.psreg"
    export_params(path, variables, c)
    return path, variables, c


def _real_init(c):
    from psreg_jax.geometry import build_pair_pyramid, collate_pairs
    from psreg_jax.registration.inference import init_variables
    from psreg_jax.priors.encode import prior_arrays

    cfg = translate(c)
    ref, src, _ = fragment_pair(1200, seed=0)
    pair = build_pair_pyramid(ref, src, cfg.pyramid)
    priors = [prior_arrays(pair, np.eye(4), cfg.prior)] if cfg.model.needs_prior else None
    return init_variables(cfg.model, collate_pairs([pair], cfg.bucket, priors=priors), seed=1)


@pytest.fixture(scope="module")
def pair_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("clouds")
    ref, src, t = fragment_pair(1500, seed=5)
    np.save(d / "target.npy", ref)
    np.savetxt(d / "source.xyz", src)
    return d, ref, src, t


def test_export_roundtrip(tiny):
    path, variables, c = tiny
    v2, c2 = import_params(path)
    assert c2.model.to_dict() == c.model.to_dict() and c2.prior.eval_source == "identity"
    jax.tree.map(np.testing.assert_array_equal, v2["params"], variables["params"])


def test_api_register_arrays_and_cache(tiny):
    path, variables, c = tiny
    ref, src, _ = fragment_pair(1500, seed=5)
    a = psreg_jax.register(src, ref, params=variables, config=c, iterations=1)
    # the reported inlier ratio is that of the returned correspondences (target side first) under
    # the returned transform, at the model's acceptance radius
    moved = a.source_points @ a.transform[:3, :3].T + a.transform[:3, 3]
    radius = translate(c).model.acceptance_radius
    assert len(a.scores) > 0
    assert a.inlier_ratio == pytest.approx(np.mean(np.linalg.norm(moved - a.target_points, axis=1) < radius))
    assert a.iterations == 1 and set(a.timings) >= {"preprocess", "prior", "model", "total"}
    fn = registration_fn(translate(c).model)
    n = fn._cache_size()
    b = psreg_jax.register(src, ref, params=variables, config=c, iterations=1)
    assert fn._cache_size() == n  # same bucket: no recompilation
    np.testing.assert_allclose(a.transform, b.transform, atol=1e-6)
    json.dumps(a.to_json())
    r = Registrar.load(path)
    c_ = r.register_arrays(ref, src, iterations=1)
    np.testing.assert_allclose(c_.transform, a.transform, atol=1e-5)


def test_checkpoint_of_another_architecture(tiny, tmp_path):
    path, variables, c = tiny
    other = c.copy_and_resolve_references()
    other.model.transformer_hidden_dim = 48
    bad = tmp_path / "bad.psreg"
    export_params(bad, variables, other)  # weights of one model under another model's config
    with pytest.raises(CheckpointError, match="does not match this model configuration"):
        Registrar.load(bad)
    (tmp_path / "junk.psreg").write_bytes(b"\x00\x01junk")
    with pytest.raises(CheckpointError, match="not a psreg-jax export"):
        Registrar.load(tmp_path / "junk.psreg")


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "psreg_jax.cli.register", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, timeout=600)


def test_cli_registers_and_writes_outputs(tiny, pair_files, tmp_path):
    path, _, _ = tiny
    d, ref, src, t = pair_files
    res = _cli(d / "source.xyz", d / "target.npy", "--checkpoint", path, "--iterations", "1",
               "--out", tmp_path / "r.json", "--plot", tmp_path / "r.png", "--save-aligned", tmp_path / "a.ply",
               "--plot-experts", tmp_path / "e.png")
    assert res.returncode == 0, res.stderr
    out = json.loads((tmp_path / "r.json").read_text())
    assert np.asarray(out["transform"]).shape == (4, 4) and out["iterations"] == 1
    assert (tmp_path / "r.png").read_bytes()[:4] == b"\x89PNG" and (tmp_path / "e.png").read_bytes()[:4] == b"\x89PNG"
    import open3d as o3d
    moved = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "a.ply")).points)
    tr = np.asarray(out["transform"])
    np.testing.assert_allclose(moved, src @ tr[:3, :3].T + tr[:3, 3], atol=1e-4)
    assert "transform (source -> target)" in res.stdout


def _bad_inputs(d, tmp):
    (tmp / "empty.ply").write_bytes(b"")
    (tmp / "mesh.obj").write_text("v 0 0 0\n")
    nan = np.random.default_rng(0).random((100, 3))
    nan[3, 1] = np.nan
    np.save(tmp / "nan.npy", nan)
    np.save(tmp / "few.npy", np.random.default_rng(0).random((5, 3)))
    np.save(tmp / "flat.npy", np.zeros((10, 2)))
    (tmp / "junk.psreg").write_bytes(b"junk")
    t = d / "target.npy"
    return {
        "missing": ([tmp / "nope.ply", t], "source file not found"),
        "unsupported": ([tmp / "mesh.obj", t], "unsupported format '.obj'"),
        "empty": ([tmp / "empty.ply", t], "the file is empty"),
        "nan": ([tmp / "nan.npy", t], "NaN/Inf"),
        "few": ([tmp / "few.npy", t], "only 5 points"),
        "shape": ([tmp / "flat.npy", t], "expected shape [N, 3]"),
        "checkpoint": ([d / "source.xyz", t, "--checkpoint", tmp / "junk.psreg"], "not a psreg-jax export"),
        "outdir": ([d / "source.xyz", t, "--out", tmp / "no" / "r.json"], "does not exist"),
    }


@pytest.mark.parametrize("case", ["missing", "unsupported", "empty", "nan", "few", "shape", "checkpoint", "outdir"])
def test_cli_bad_input(case, pair_files, tmp_path):
    d = pair_files[0]
    args, message = _bad_inputs(d, tmp_path)[case]
    before = set(tmp_path.rglob("*"))
    res = _cli(*args, "--plot", tmp_path / "p.png")
    assert res.returncode == 2
    assert message in res.stderr and "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert set(tmp_path.rglob("*")) == before  # no partial output left behind


@pytest.mark.parametrize("args, message", [
    (["a.ply", "b.ply", "--no-such-flag"], "unrecognized arguments: --no-such-flag"),
    (["only-one-file.ply"], "the following arguments are required: target"),
    (["a.ply", "b.ply", "--iterations", "zero"], "argument --iterations: invalid int value: 'zero'"),
])
def test_cli_usage_errors_are_one_line(args, message):
    res = _cli(*args)
    assert res.returncode == 2 and message in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "usage:" not in res.stderr


def test_register_submodule_import_keeps_the_function(pair_files, tiny):
    import psreg_jax.cli.register  # noqa: F401 - shadows the attribute with the (callable) module
    d, ref, src, _ = pair_files
    _, variables, c = tiny
    out = psreg_jax.register(src, ref, params=variables, config=c, iterations=1)
    assert out.transform.shape == (4, 4)


def test_converted_official_checkpoint_registers_like_the_official_model(parity_fixture_dir, tmp_path):
    """The official state_dict of the parity fixture -> export -> the public API on the raw pair
    reproduces the official estimated transform."""
    inputs = np.load(parity_fixture_dir / "inputs.npz")
    outputs = np.load(parity_fixture_dir / "outputs.npz")
    out = tmp_path / "geotr.psreg"
    res = subprocess.run([sys.executable, "-m", "psreg_jax.cli.export", "--geotransformer",
                          str(parity_fixture_dir / "params.npz"), "--reference-config",
                          str(parity_fixture_dir / "config.json"), "--out", str(out)],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    reg = Registrar.load(out)
    assert "converted from params.npz" in reg.info["description"]
    result = reg.register_arrays(inputs["ref_points_raw"], inputs["src_points_raw"])
    np.testing.assert_allclose(result.transform, outputs["estimated_transform"], atol=1e-4)


def test_cli_normalize_reports_the_transform_in_input_units(tiny, pair_files, tmp_path):
    from psreg_jax.cli.register import main

    path = tiny[0]
    d, ref, src, _ = pair_files
    outs = []
    for k, unit in enumerate((1.0, 1000.0)):  # the same pair in metres and in millimetres
        np.save(tmp_path / f"s{k}.npy", src * unit)
        np.save(tmp_path / f"t{k}.npy", ref * unit)
        assert main([str(tmp_path / f"s{k}.npy"), str(tmp_path / f"t{k}.npy"), "--checkpoint", str(path),
                     "--iterations", "1", "--normalize", "--max-points", "1000", "--no-scale-check",
                     "--out", str(tmp_path / f"r{k}.json")]) == 0
        outs.append(np.asarray(json.loads((tmp_path / f"r{k}.json").read_text())["transform"]))
    np.testing.assert_allclose(outs[1][:3, :3], outs[0][:3, :3], atol=1e-5)
    np.testing.assert_allclose(outs[1][:3, 3], 1000.0 * outs[0][:3, 3], atol=1e-2)


def test_prior_sources_by_name(tiny):
    _, variables, c = tiny
    c = c.copy_and_resolve_references()
    reg = Registrar(variables, c)
    t = np.eye(4)
    t[:3, 3] = [0.1, 0.2, 0.3]
    assert np.array_equal(reg.prior_source(t)(None, None), t)
    assert np.array_equal(reg.prior_source("identity")(None, None), np.eye(4))
    with pytest.raises(ValueError, match="prior.model_checkpoint"):
        reg.prior_source("model")
    with pytest.raises(ValueError, match="prior.file_root"):
        reg.prior_source("file")
    with pytest.raises(ValueError, match="got 'bogus'"):
        reg.prior_source("bogus")


def _with_prior(c, **kw):
    c = c.copy_and_resolve_references()
    for k, v in kw.items():
        c.prior[k] = v
    return c


def test_fitness_selection_returns_the_candidate_that_fits_best(tiny):
    from psreg_jax.registration.confidence import AlignmentFitness

    _, variables, c = tiny
    ref, src, t = fragment_pair(1500, seed=5)
    fit = AlignmentFitness(ref, src)
    assert fit(t) > 0.3 and fit(np.eye(4)) < 0.5 * fit(t)
    last = psreg_jax.register(src, ref, params=variables, config=_with_prior(c), prior=t, iterations=2)
    best = psreg_jax.register(src, ref, params=variables, config=_with_prior(c, select="fitness"), prior=t,
                              iterations=2)
    assert last.chosen == "pass 2" and best.chosen in ("prior", "pass 1", "pass 2")
    assert best.fitness == pytest.approx(fit(best.transform))
    assert best.fitness >= max(fit(t), last.fitness) - 1e-9
    if best.chosen == "prior":
        np.testing.assert_array_equal(best.transform, t)
    assert json.loads(json.dumps(best.to_json()))["chosen"] == best.chosen


def test_a_pass_replaces_the_prior_only_when_it_fits_better_by_the_select_gain(tiny):
    from psreg_jax.registration.confidence import AlignmentFitness

    _, variables, c = tiny
    ref, src, t = fragment_pair(1500, seed=5)
    fit = AlignmentFitness(ref, src)
    prior = t.copy()
    prior[:3, 3] += [0.03, -0.02, 0.0]  # a slightly wrong prior the passes may improve on
    for gain in (0.0, 0.02, 1.0):
        r = psreg_jax.register(src, ref, params=variables, config=_with_prior(c, select="fitness", select_gain=gain),
                               prior=prior, iterations=2)
        if r.chosen != "prior":
            assert r.fitness >= fit(prior) + gain - 1e-9
        else:
            np.testing.assert_array_equal(r.transform, prior)
    assert r.chosen == "prior"  # gain 1: no pass can beat the prior by a whole fitness


def test_canonical_frame_makes_the_input_pose_irrelevant(tiny):
    """prior.canonical: the model sees the source moved by the prior, so the same pair in another
    pose with the prior moved along gives the same relative estimate."""
    from scipy.spatial.transform import Rotation

    _, variables, c = tiny
    ref, src, t = fragment_pair(1500, seed=5)
    noisy = t.copy()
    noisy[:3, :3] = Rotation.from_rotvec([0.05, -0.03, 0.02]).as_matrix() @ t[:3, :3]
    cfg = _with_prior(c, canonical=True)
    results = []
    for seed in range(3):
        pose = np.eye(4)
        pose[:3, :3] = Rotation.random(random_state=seed).as_matrix()
        pose[:3, 3] = [seed, -seed, 0.5]
        moved = src @ pose[:3, :3].T + pose[:3, 3]
        prior = noisy @ np.linalg.inv(pose)  # the same prior for the moved source
        r = psreg_jax.register(moved, ref, params=variables, config=cfg, prior=prior, iterations=2)
        results.append(r.transform @ pose)  # the estimate for the original source
        from scipy.spatial import cKDTree

        assert cKDTree(moved).query(r.source_points)[0].max() < 0.05  # correspondences in the input frame
    for other in results[1:]:
        np.testing.assert_allclose(other, results[0], atol=1e-3)


def test_a_wrong_pose_is_reported_invalid_below_the_calibrated_fitness(tiny):
    _, variables, c = tiny
    ref, src, t = fragment_pair(1500, seed=5)
    cfg = _with_prior(c, select="fitness")
    cfg.eval.min_fitness = 0.5
    wrong = np.eye(4)  # the source was moved by a random motion: identity is a wrong pose
    bad = psreg_jax.register(src, ref, params=variables, config=cfg, prior=wrong, iterations=1)
    good = psreg_jax.register(src, ref, params=variables, config=cfg, prior=t, iterations=1)
    assert bad.fitness < 0.5 and not bad.valid
    assert good.fitness >= 0.5 and good.valid and good.chosen == "prior"


def test_search_tie_prefers_the_smallest_motion_among_equal_fits():
    from scipy.spatial.transform import Rotation

    from psreg_jax.registration.confidence import fitness_margin, select_by_fitness

    def turn(deg):
        t = np.eye(4)
        t[:3, :3] = Rotation.from_euler("z", deg, degrees=True).as_matrix()
        return t

    cands = [("flip", turn(170)), ("near", turn(10)), ("quarter", turn(90))]
    fit = {170: 0.80, 10: 0.77, 90: 0.50}
    score = lambda t: fit[int(round(Rotation.from_matrix(t[:3, :3]).magnitude() * 180 / np.pi))]  # noqa: E731
    assert select_by_fitness(cands, score)[0] == 0
    assert select_by_fitness(cands, score, tie=0.05)[0] == 1  # within 0.05 of the best: the smaller turn
    assert select_by_fitness(cands, score, tie=0.01)[0] == 0
    best, scores = select_by_fitness(cands, score)
    assert fitness_margin(cands, scores, best) == pytest.approx(0.80 - 0.77)  # the flip vs the other pose


def test_a_search_estimate_replaces_the_first_answer_only_by_the_gain():
    """prior.search_gain: a flip that fits a little better than the first path's answer stays out;
    one that fits much better comes in; gain 0 is the plain fittest."""
    from psreg_jax.registration.confidence import select_after_search

    cands = [("first prior", 0), ("first pass 1", 1), ("search", 2), ("search pass 1", 3)]
    fit = {0: 0.50, 1: 0.62, 2: 0.60, 3: 0.66}
    score = lambda t: fit[t]  # noqa: E731
    assert select_after_search(cands, score, 2, 0.62)[0] == 3
    assert select_after_search(cands, score, 2, 0.62, gain=0.05)[0] == 1  # 0.66 < 0.62 + 0.05
    assert select_after_search(cands, score, 2, 0.62, gain=0.04)[0] == 3
    best, scores = select_after_search(cands, score, 2, 0.55, gain=0.2)
    assert best == 1 and scores == [0.50, 0.62, 0.60, 0.66]  # back to the fittest of the first ones
    fit[1] = 0.70
    assert select_after_search(cands, score, 2, 0.70, gain=0.0)[0] == 1  # a first estimate wins anyway


def test_after_a_search_the_most_confident_estimate_comes_back():
    """prior.search_select = confidence: a search estimate replaces the first answer only when it is
    more confident (its margin over every candidate: a flip that fits as well as another pose gets
    a low one); a config that asks for it without confidence weights is refused."""
    from scipy.spatial.transform import Rotation

    from psreg_jax.registration.confidence import confidence_score, select_after_search_by_confidence
    from psreg_jax.config import ConfigError

    def turn(deg):
        t = np.eye(4)
        t[:3, :3] = Rotation.from_euler("z", deg, degrees=True).as_matrix()
        return t

    w = (-2.1498, 0.1558, 2.0188, 2.4667)
    cands = [("first prior", turn(0)), ("first pass 1", turn(2)), ("search", turn(178)), ("search pass 1", turn(179))]
    fits, irs = [0.55, 0.60, 0.62, 0.63], [0.10, 0.60, 0.25, 0.30]
    first = confidence_score(w, 0.60, 0.60 - 0.0, 0.60)  # the first answer, before the search saw any flip
    best, confs = select_after_search_by_confidence(cands, fits, irs, 2, first, w)
    assert best is None and len(confs) == 2 and max(confs) < first  # a flip fitting a bit better stays out
    irs = [0.10, 0.20, 0.70, 0.75]  # the search found many agreeing correspondences
    best, confs = select_after_search_by_confidence(cands, fits, irs, 2, confidence_score(w, 0.6, 0.6, 0.2), w)
    assert best == 3 and confs[1] == max(confs)
    assert select_after_search_by_confidence(cands[:2], fits[:2], irs[:2], 2, 0.5, w) == (None, [])
    cfg = translate(load_config_file("configs/objects.py"))
    with pytest.raises(ConfigError, match="confidence_weights"):
        dataclasses.replace(cfg, prior=dataclasses.replace(cfg.prior, search_select="confidence"))
    with pytest.raises(ConfigError, match="search_below_confidence"):
        dataclasses.replace(cfg, prior=dataclasses.replace(cfg.prior, search_below_confidence=0.5))


def test_the_search_seeds_are_distinct_poses_and_the_most_agreed_with_estimate_comes_back():
    """prior.search_seeds: the fittest poses more than 30 degrees apart (a near-duplicate of a fitter
    seed is skipped); prior.search_select = agreement: the search estimate whose own path's
    correspondences agree with it most, only when it is more confident than the first answer (its
    margin over the first path's estimates and its own path's: another seed's flip does not count)."""
    from scipy.spatial.transform import Rotation

    from psreg_jax.registration.confidence import confidence_score, select_after_search_by_agreement
    from psreg_jax.config import ConfigError
    from psreg_jax.registration.pose_search import distinct_fittest

    def turn(deg):
        t = np.eye(4)
        t[:3, :3] = Rotation.from_euler("z", deg, degrees=True).as_matrix()
        return t

    poses = [turn(0), turn(10), turn(180), turn(90), turn(95), turn(-170)]
    scores = [0.50, 0.70, 0.69, 0.30, 0.31, 0.69]
    assert distinct_fittest(poses, scores, 3) == [1, 5, 4]  # ties: the later; 180 is 10 degrees from -170
    assert distinct_fittest(poses, scores, 10) == [1, 5, 4]
    assert distinct_fittest(poses, scores, 1) == [1]
    assert distinct_fittest(poses, scores, 10, distinct_deg=4.0) == [1, 5, 2, 0, 4, 3]

    w = (-2.1498, 0.1558, 2.0188, 2.4667)
    cands = [(n, turn(d)) for n, d in (("first prior", 90), ("first pass 1", 92), ("search", 178),
                                        ("search pass 1", 179), ("search seed 2", 1), ("search seed 2 pass 1", 0.5))]
    fits, irs, paths = [0.40, 0.45, 0.62, 0.63, 0.58, 0.61], [0.1, 0.2, 0.3, 0.35, 0.5, 0.75], [0, 0, 1, 1, 2, 2]
    best, conf = select_after_search_by_agreement(cands, fits, irs, paths, 0.2, w)
    # the second seed's last pass: its margin over the first path (90 degrees away), not over the flips
    assert best == 5 and conf == pytest.approx(confidence_score(w, 0.61, 0.61 - 0.45, 0.75))
    assert select_after_search_by_agreement(cands, fits, irs, paths, 0.99, w)[0] is None  # the first answer stays
    assert select_after_search_by_agreement(cands[:2], fits[:2], irs[:2], paths[:2], 0.2, w)[0] is None
    cfg = translate(load_config_file("configs/objects.py"))
    with pytest.raises(ConfigError, match="confidence_weights"):
        dataclasses.replace(cfg, prior=dataclasses.replace(cfg.prior, search_select="agreement"))
    assert dataclasses.replace(cfg.prior, search_select="agreement", search_seeds=4).search_seeds == 4
    with pytest.raises(ConfigError, match="search_seeds"):
        dataclasses.replace(cfg.prior, search_seeds=0)


def test_the_confidence_is_a_fitted_probability():
    """fit_confidence recovers which estimates are right from (fitness, margin, inlier ratio);
    confidence_score is NaN without weights or with a missing feature; bad shapes are named."""
    from psreg_jax.registration.confidence import confidence_score, fit_confidence

    rng = np.random.default_rng(0)
    feats = rng.uniform(size=(400, 3))
    right = feats[:, 1] + feats[:, 2] + 0.1 * rng.normal(size=400) > 1.0
    w = fit_confidence(feats, right)
    assert w.shape == (4,) and w[2] > 1 and w[3] > 1 and abs(w[1]) < abs(w[2])  # fitness carries nothing here
    p = np.array([confidence_score(w, *f) for f in feats])
    assert np.all((p > 0) & (p < 1)) and np.mean((p > 0.5) == right) > 0.9
    assert np.isnan(confidence_score((), 0.5, 0.5, 0.5)) and np.isnan(confidence_score(w, 0.5, float("nan"), 0.5))
    with pytest.raises(ValueError, match="features"):
        fit_confidence(feats[:, :2], right)
    with pytest.raises(ValueError, match="both right and wrong"):
        fit_confidence(feats, np.ones(400, bool))
