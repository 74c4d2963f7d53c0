"""Shipped models by name: `register(model=...)`, `--model`, and the domain warning."""

import dataclasses
import subprocess
import sys
import warnings

import numpy as np
import pytest

from psreg_jax.registration import shipped
from psreg_jax.registration.api import Registrar
from psreg_jax.checkpoints import CheckpointError
from psreg_jax.data.synthetic import fragment_pair


def _object(seed=0, n=717):
    """A unit-sphere object crop like the objects model's training inputs (a noisy torus)."""
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(0, 2 * np.pi, (2, n))
    pts = np.stack([(0.7 + 0.25 * np.cos(v)) * np.cos(u), (0.7 + 0.25 * np.cos(v)) * np.sin(u), 0.25 * np.sin(v)], 1)
    return pts / np.linalg.norm(pts, axis=1).max()


def _room(n=6000):
    """A room-sized scan in metres at ~2.5 cm spacing (a synthetic corner, scaled up)."""
    ref, _, _ = fragment_pair(n, seed=3)
    r, s = shipped.cloud_statistics(ref)
    return ref * (6.0 / r)


def _sparse_scan():
    """A 2 m x 2 m piece of floor seen by a lidar far away: metres, 0.2 m between points (the
    scans model's training crops reach 0.13 m spacing, the objects model's 0.054)."""
    g = np.linspace(-1.0, 1.0, 11)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), 0.02 * np.sin(3 * x.ravel())], 1)


def test_every_shipped_model_is_described_and_the_default_loads():
    for m in shipped.SHIPPED_MODELS.values():
        if m.path.is_file():
            assert m.card.is_file(), f"{m.name} has weights but no card {m.card}"
            assert Registrar.load(model=m.name).info["model"] == m.name  # the weights fit their config
    assert shipped.SHIPPED_MODELS["scans"].path.is_file()
    weights = sum(f.stat().st_size for f in shipped.DATA_DIR.glob("*.psreg"))
    # ~26 MB: objects and scans (7.8 MB each) and their first models (5.3 MB each)
    assert weights < 27e6, f"{weights / 1e6:.1f} MB of shipped weights (budget ~26 MB)"
    reg = Registrar.load()
    assert reg.info["model"] == shipped.DEFAULT_MODEL == "objects"
    assert reg.info["source"].endswith("objects.psreg")


def test_the_object_model_takes_its_prior_from_the_shipped_first_model():
    """The paper's two stages at inference: 'objects' (PSReg) starts from the estimate of
    'objects_geotransformer' (no prior of its own), found by its shipped name."""
    from psreg_jax.registration.api import load_prior_model
    from psreg_jax.priors.sources import ModelPrior

    reg = Registrar.load(model="objects")
    assert reg.config.prior.eval_source == "model"
    assert reg.config.prior.model_checkpoint == "objects_geotransformer"
    prior = reg.prior_source(None)
    assert isinstance(prior, ModelPrior) and prior.registrar.info["model"] == "objects_geotransformer"
    assert not prior.registrar.config.model.needs_prior
    assert load_prior_model("objects_geotransformer").registrar.info["model"] == "objects_geotransformer"


def test_unknown_or_missing_models_are_one_line_errors(monkeypatch, tmp_path):
    with pytest.raises(CheckpointError, match="unknown model 'nope'.*objects, scans"):
        Registrar.load(model="nope")
    absent = dataclasses.replace(shipped.SHIPPED_MODELS["scans"], file="absent.psreg")
    monkeypatch.setitem(shipped.SHIPPED_MODELS, "scans", absent)
    with pytest.raises(CheckpointError, match="'scans' model's weights .* not available: .*configs/rooms.py"):
        Registrar.load(model="scans")
    with pytest.raises(ValueError, match="not both"):
        Registrar.load(tmp_path / "x.psreg", model="objects")


def test_domain_warning_names_the_model_that_fits():
    obj = _object()
    assert shipped.domain_warning(obj, "objects") is None
    sparse = _sparse_scan()
    w = shipped.domain_warning(sparse, "objects", "source")
    assert w.startswith("source: point spacing") and "--model scans" in w, w
    assert shipped.domain_warning(sparse, "scans") is None
    # a whole room fits neither (both train on pieces about a metre across)
    w = shipped.domain_warning(_room(), "scans")
    assert "radius 6" in w and "--model" not in w and "pieces" in w, w
    # the same object in millimetres fits neither model: rescale it
    w = shipped.domain_warning(obj * 1000, "objects")
    assert "radius 1.03e+03" in w and "point spacing" in w and "--normalize" in w and "--model" not in w, w
    w = shipped.domain_warning(_room() * 1e-3, "scans")
    assert "--normalize" in w, w


def test_protocol_crops_of_unit_sphere_shapes_are_inside_the_objects_domain():
    """What the objects model trains on: ModelNet-protocol crops (p_keep 0.5 / 0.7, 717 points) of
    a 2048-point shape in the unit sphere."""
    from psreg_jax.data.modelnet import ModelNetProtocol, make_pair

    rng = np.random.default_rng(1)
    for keep in (0.5, 0.7):
        for seed in range(4):
            pair = make_pair(_object(seed, 2048).astype(np.float32), ModelNetProtocol(p_keep=(keep, keep)), rng)
            assert len(pair["src_points"]) == 717
            for pts in (pair["src_points"], pair["ref_points"]):
                assert shipped.domain_warning(pts, "objects") is None


def test_api_and_cli_warn_outside_the_domain(tmp_path):
    from psreg_jax.registration.api import _domain_warnings
    from psreg_jax.cli.register import build_parser, run

    reg = Registrar.load(model="objects")
    room = _sparse_scan()
    with pytest.warns(UserWarning, match="--model scans"):
        _domain_warnings(reg, room, _object())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _domain_warnings(reg, _object(1), _object(2))
    np.save(tmp_path / "a.npy", room)
    np.save(tmp_path / "b.npy", _object())
    args = build_parser().parse_args([str(tmp_path / "a.npy"), str(tmp_path / "b.npy"), "--model", "objects",
                                      "--iterations", "1"])
    import contextlib
    import io

    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        run(args)
    assert err.getvalue().count("warning: source") == 1 and "source: point spacing" in err.getvalue()
    assert "setup: model objects; unit unit sphere" in out.getvalue()


def test_cli_model_flag_errors(tmp_path):
    np.save(tmp_path / "a.npy", _object(1))
    np.save(tmp_path / "b.npy", _object(2))
    run = lambda *a: subprocess.run([sys.executable, "-m", "psreg_jax.cli.register", str(tmp_path / "a.npy"),
                                     str(tmp_path / "b.npy"), *a], capture_output=True, text=True, timeout=300)
    res = run("--model", "objects", "--checkpoint", str(tmp_path / "c.psreg"))
    assert res.returncode == 2 and "--model and --checkpoint" in res.stderr
    res = run("--model", "planets")
    assert res.returncode == 2 and "invalid choice: 'planets'" in res.stderr
    if not shipped.SHIPPED_MODELS["scans"].path.is_file():
        res = run("--model", "scans")
        assert res.returncode == 2 and "configs/scans.py" in res.stderr and "Traceback" not in res.stderr
        assert len(res.stderr.strip().splitlines()) == 1


def test_a_run_can_start_from_a_shipped_model_or_an_export(tmp_path):
    """train.init_from: the shipped weights become the initial params (by name or by file); another
    architecture or a missing file is a one-line CheckpointError."""
    import jax

    from psreg_jax.registration.api import expected_variables
    from psreg_jax.checkpoints import export_params, import_params
    from psreg_jax.config import load_config_file, translate
    from psreg_jax.training import pretrained_variables

    cfg = translate(load_config_file("configs/scans.py"))
    assert cfg.train.init_from == "objects"
    expected = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), expected_variables(cfg))
    shipped_vars, _ = import_params(shipped.shipped_model_path("objects"))
    got, report = pretrained_variables("objects", expected)
    assert not report["fresh"] and not report["ignored"] and report["copied_fraction"] == 1.0
    leaves = jax.tree.leaves(got["params"])
    assert all(isinstance(x, np.ndarray) and x.dtype == np.float32 for x in leaves)
    assert jax.tree.all(jax.tree.map(np.array_equal, got["params"], shipped_vars["params"]))
    assert any(np.abs(x).sum() > 0 for x in leaves)  # not the zeros it replaced
    export_params(tmp_path / "a.psreg", shipped_vars, load_config_file("configs/objects.py"))
    again, _ = pretrained_variables(str(tmp_path / "a.psreg"), expected)
    assert jax.tree.all(jax.tree.map(np.array_equal, again["params"], got["params"]))
    with pytest.raises(CheckpointError, match="not found"):
        pretrained_variables(str(tmp_path / "none.psreg"), expected)
    other = translate(load_config_file("configs/test.py"))
    with pytest.raises(CheckpointError, match="does not match"):
        pretrained_variables("objects", jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), expected_variables(other)))


def test_a_geotransformer_model_can_start_from_the_psreg_weights_it_shares():
    """train.init_from_partial: a GeoTransformer (dense FFN, no prior embedding) from the shipped
    PSReg object model takes every parameter with the same path and shape and keeps its own FFNs;
    nothing shared is an error, and without the flag the mismatch is still refused."""
    import jax

    from psreg_jax.registration.api import expected_variables
    from psreg_jax.checkpoints import import_params
    from psreg_jax.config import apply_overrides, load_config_file, translate
    from psreg_jax.training import pretrained_variables

    surface = apply_overrides(load_config_file("configs/objects.py"),
                              ["model.moe='none'", "model.one_way_attention=False", "prior.train_source='none'",
                               "prior.eval_source='none'", "prior.iterations=1"])
    expected = jax.tree.map(lambda s: np.full(s.shape, 7.0, s.dtype), expected_variables(translate(surface)))
    with pytest.raises(CheckpointError, match="does not match"):
        pretrained_variables("objects", expected)
    got, report = pretrained_variables("objects", expected, partial=True)
    shipped_vars, _ = import_params(shipped.shipped_model_path("objects"))
    source = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_flatten_with_path(shipped_vars["params"])[0]}
    flat = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_flatten_with_path(got["params"])[0]}
    assert set(report["copied"]) | set(report["fresh"]) == set(flat)
    assert report["fresh"] and all("output" in k for k in report["fresh"])  # the dense FFNs
    assert any("backbone" in k for k in report["copied"]) and any("moe" in k for k in report["ignored"])
    assert any("pce" in k for k in report["ignored"])  # the prior embedding
    assert all(np.array_equal(flat[k], source[k]) for k in report["copied"])
    assert all(np.all(flat[k] == 7.0) for k in report["fresh"])
    assert 0.5 < report["copied_fraction"] < 1.0
    other = translate(load_config_file("configs/test.py"))
    unrelated = jax.tree.map(lambda s: np.zeros((3, 3, 3, 3, 3), s.dtype), expected_variables(other))
    with pytest.raises(CheckpointError, match="shares no parameter"):
        pretrained_variables("objects", unrelated, partial=True)


def test_how_the_package_runs_its_models_and_the_pose_switch():
    from psreg_jax.registration.api import with_pose

    objects = Registrar.load(model="objects")
    assert objects.config.prior.fallback == "search" and objects.info["inference"][0] == "prior.fallback=search"
    assert objects.config.prior.search_select == "agreement" and objects.config.prior.search_below_confidence == 0.65
    assert objects.config.prior.search_seeds == 8 and objects.config.prior.search_group == "I"
    assert len(objects.config.eval.confidence_weights) == 4
    assert objects.config.eval.min_confidence == 0.65
    near = with_pose(objects, "near")
    assert near.config.prior.fallback == "none" and near.variables is objects.variables
    assert with_pose(objects, "any") is objects and with_pose(objects, None) is objects
    with pytest.raises(ValueError, match="pose 'sideways'"):
        with_pose(objects, "sideways")
    # loaded from its file rather than by name: the config stored with the weights, unchanged
    stored = Registrar.load(shipped.SHIPPED_MODELS["objects"].path).config
    assert stored.prior.fallback == "none" and stored.eval.confidence_weights == ()
    if shipped.SHIPPED_MODELS["scans"].path.is_file():
        scans = Registrar.load(model="scans")
        assert scans.config.prior.select == "fitness" and scans.config.eval.fpfh_orient == "centroid"
        assert scans.config.prior.eval_source == "fpfh_sc2" and scans.config.prior.select_gain == 0.02
        assert scans.config.eval.fpfh_max_points == 2000
