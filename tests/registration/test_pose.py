"""Clouds in any pose: the default register's pose search."""

import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from psreg_jax.data.modelnet import ModelNetProtocol, make_pair
from psreg_jax.metrics import rotation_error_deg


def asymmetric_object(n=2048, seed=0):
    """A desk-like assembly of boxes (no symmetry), surface-sampled, in the unit sphere."""
    rng = np.random.default_rng(seed)
    boxes = [((0, 0, 0.7), (1.2, 0.6, 0.05)), ((-0.55, 0, 0.35), (0.05, 0.55, 0.7)),
             ((0.35, 0.0, 0.3), (0.45, 0.55, 0.6)), ((-0.3, 0.2, 0.95), (0.08, 0.08, 0.5)),
             ((-0.3, 0.2, 1.2), (0.3, 0.2, 0.04))]
    areas = [2 * (s[0] * s[1] + s[1] * s[2] + s[0] * s[2]) for _, s in boxes]
    pts = []
    for (c, s), a in zip(boxes, areas):
        m = int(n * 3 * a / sum(areas))
        p = rng.uniform(-0.5, 0.5, (m, 3))
        axis = rng.integers(0, 3, m)
        p[np.arange(m), axis] = np.sign(p[np.arange(m), axis]) * 0.5
        pts.append(np.asarray(c) + p * np.asarray(s))
    pts = np.concatenate(pts)
    pts = pts[rng.permutation(len(pts))[:n]]
    pts -= pts.mean(0)
    return (pts / np.linalg.norm(pts, axis=1).max()).astype(np.float32)


def _relative(result, turn):
    """The estimate for the unturned source, from one for the source turned by `turn`."""
    t = result.transform.copy()
    t[:3, :3] = t[:3, :3] @ turn
    return t


@pytest.mark.slow
def test_the_default_register_gives_the_same_result_in_any_pose():
    import psreg_jax

    pair = make_pair(asymmetric_object(), ModelNetProtocol(p_keep=(0.7, 0.7)), np.random.default_rng(1))
    ref, src, gt = pair["ref_points"], pair["src_points"], pair["transform"]
    estimates = []
    for seed in range(3):
        turn = Rotation.random(random_state=seed).as_matrix()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = psreg_jax.register(src @ turn.T, ref)
        assert r.setup.model == "objects" and r.valid, (r.chosen, r.fitness)
        # what the search decided on: the first answer's confidence, every estimate's inlier ratio
        assert set(r.first_answer) >= {"fitness", "margin", "inlier_ratio", "confidence"}
        if r.first_answer["confidence"] >= 0.65:
            assert not r.chosen.startswith("search") and r.transform is not None
        else:
            assert any(name.startswith("search") for name, *_ in r.candidates)
        assert all(0.0 <= c[3] <= 1.0 for c in r.candidates) and "inlier_ratio" in r.to_json()["candidates"][0]
        estimates.append(_relative(r, turn))
    for t in estimates:
        assert rotation_error_deg(t[:3, :3], gt[:3, :3]) < 5.0
        assert rotation_error_deg(t[:3, :3], estimates[0][:3, :3]) < 3.0


@pytest.mark.slow
def test_the_scan_model_registers_a_real_pair_in_any_pose(tmp_path_factory):
    """A real packaged scan pair (Kinect tabletop, test scene) that `register(..., model="scans")`
    registers in its own pose, turned about the source's centroid by random rotations: still
    registered (RRE < 15 deg, RTE < 0.3 m, the tables' success). Over 17 such test pairs the
    success rate was 9 / 17 in the pairs' own pose and 17 / 34 turned (experiments/scans_any_pose.py)."""
    import os
    import pathlib

    import psreg_jax
    from psreg_jax.data import fetch
    from psreg_jax.data.threedmatch import ThreeDMatchPairs

    root = pathlib.Path(os.environ["PSREG_CACHE"]) if os.environ.get("PSREG_CACHE") else None
    try:
        scans = fetch.fetch(root, only="scans")["scans"]
    except fetch.FetchError as e:
        pytest.skip(f"packaged scans not reachable (offline?): {e}")
    pair = ThreeDMatchPairs(scans, "3DMatch", point_limit=None, train=False)[10]
    ref, src, gt = pair["ref_points"], pair["src_points"], pair["transform"]
    centre = src.mean(0)
    for seed in (None, 1, 2):
        turn = np.eye(3) if seed is None else Rotation.random(random_state=seed).as_matrix()
        r = psreg_jax.register((src - centre) @ turn.T + centre, ref, model="scans")
        t = r.transform.copy()  # the estimate for the unturned source: undo the turn about the centre
        t[:3, 3] += t[:3, :3] @ (centre - turn @ centre)
        t[:3, :3] = t[:3, :3] @ turn
        assert rotation_error_deg(t[:3, :3], gt[:3, :3]) < 15.0, seed
        assert np.linalg.norm(t[:3, 3] - gt[:3, 3]) < 0.3, seed


def test_estimate_many_gives_what_one_pair_at_a_time_gives():
    """The pose search's batched first model: the target's pyramid built once, the rotated
    sources in batches of one compiled shape (the last one filled up), same estimates."""
    from psreg_jax.registration.api import Registrar

    first = Registrar.load(model="objects_geotransformer")
    pair = make_pair(asymmetric_object(1500, seed=1), ModelNetProtocol(rotation_deg=30.0), np.random.default_rng(2))
    ref, src = pair["ref_points"], pair["src_points"]
    sources = [src @ Rotation.from_euler("z", a, degrees=True).as_matrix().T.astype(np.float32) for a in (0, 20, 40)]
    batched = first.estimate_many(ref, sources, batch_size=2)
    assert len(batched) == 3
    for s, t in zip(sources, batched):
        one = first.register_arrays(ref, s).transform
        assert rotation_error_deg(t[:3, :3], one[:3, :3]) < 0.5 and np.abs(t[:3, 3] - one[:3, 3]).max() < 0.01
    assert first.estimate_many(ref, []) == []
    with pytest.raises(ValueError, match="needs a prior"):
        Registrar.load(model="objects").estimate_many(ref, sources)


@pytest.mark.slow
def test_a_wrong_pose_comes_back_invalid_with_a_low_confidence():
    """The shipped object model's calibrated confidence: the same pair from a prior flipped by 180
    degrees (one pass, no search: the estimate stays wrong) against one from the truth."""
    import psreg_jax

    pair = make_pair(asymmetric_object(seed=3), ModelNetProtocol(p_keep=(0.7, 0.7)), np.random.default_rng(4))
    ref, src, gt = pair["ref_points"], pair["src_points"], np.asarray(pair["transform"], np.float64)
    flip = np.eye(4)
    flip[:3, :3] = Rotation.from_euler("x", 180, degrees=True).as_matrix()
    results = {}
    for name, prior in (("right", gt), ("flipped", gt @ flip)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            results[name] = psreg_jax.register(src, ref, prior=prior, iterations=1, pose="near")
    right, wrong = results["right"], results["flipped"]
    assert rotation_error_deg(right.transform[:3, :3], gt[:3, :3]) < 5.0
    # the fixture: a wrong estimate (a failure by the protocol's RRE < 5 degrees, off the surface)
    assert rotation_error_deg(wrong.transform[:3, :3], gt[:3, :3]) > 5.0 and wrong.fitness < 0.3
    assert 0.0 < wrong.confidence < 0.65 and not wrong.valid, (wrong.confidence, wrong.fitness, wrong.inlier_ratio)
    assert right.confidence > wrong.confidence
    assert right.to_json()["confidence"] == pytest.approx(right.confidence)


@pytest.mark.slow
def test_the_search_candidates_follow_search_fpfh_and_search_group():
    """prior.search_fpfh picks the classical candidates (FPFH + RANSAC, FPFH + spectral consistency,
    both, none) and prior.search_group the first model's rotations ('none': no rotations); a search
    with no candidate at all is refused in one line."""
    import dataclasses

    from psreg_jax.registration.api import Registrar
    from psreg_jax.registration.pose_search import search_candidates

    reg = Registrar.load(model="objects")
    pair = make_pair(asymmetric_object(1500, seed=1), ModelNetProtocol(), np.random.default_rng(2))
    ref, src = pair["ref_points"], pair["src_points"]

    def names(**prior):
        r = Registrar(reg.variables, dataclasses.replace(reg.config, prior=dataclasses.replace(reg.config.prior, **prior)),
                      reg.info)
        candidates, scores = search_candidates(r, ref, src)
        assert len(scores) == len(candidates) and all(0.0 <= s <= 1.0 for s in scores)
        return [n for n, _ in candidates]

    assert names(search_group="none", search_fpfh="ransac") == ["fpfh"]
    assert names(search_group="none", search_fpfh="sc2") == ["fpfh sc2"]
    assert names(search_group="none", search_fpfh="both") == ["fpfh", "fpfh sc2"]
    turned = names(search_group="T", search_fpfh="none")
    assert turned == [f"rotation {k}" for k in range(12)]
    with pytest.raises(ValueError, match="no candidates"):
        names(search_group="none", search_fpfh="none")
