"""register() without flags: the model, unit and voxel chosen from the clouds, and said."""

import subprocess
import sys
import warnings

import numpy as np
import pytest

from psreg_jax.registration import input_setup
from psreg_jax.data.synthetic import fragment_pair, room_scene
from psreg_jax.registration.input_setup import choose_input_setup, choose_model, guess_unit
from psreg_jax.io import PointCloudError
from psreg_jax.registration.shipped import SHIPPED_MODELS

SCANS_VOXEL = 0.025
HAS_SCANS = SHIPPED_MODELS["scans"].path.is_file()


def _setup(src, ref, **kw):
    model = kw.pop("model", None) or choose_model(src, ref, unit=kw.get("unit"), normalize=kw.get("normalize", False))
    return choose_input_setup(src, ref, model=model, model_voxel=SCANS_VOXEL if model != "objects" else 0.025, **kw)


def _fragment(voxel, seed=0, n=25000):
    """A 3DMatch-like fragment pair in metres, voxelised at `voxel` (2-3 m across)."""
    ref, src, t = fragment_pair(n, seed=seed, voxel_size=voxel)
    return ref, src, t


def _object(seed=0, n=717):
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(0, 2 * np.pi, (2, n))
    pts = np.stack([(0.7 + 0.25 * np.cos(v)) * np.cos(u), (0.7 + 0.25 * np.cos(v)) * np.sin(u), 0.25 * np.sin(v)], 1)
    return pts / np.linalg.norm(pts, axis=1).max()


@pytest.mark.parametrize("unit,factor", [("m", 1.0), ("cm", 100.0), ("mm", 1000.0)])
@pytest.mark.parametrize("voxel", [0.01, 0.025, 0.05])
def test_scans_in_m_cm_mm_at_several_densities(unit, factor, voxel):
    ref, src, _ = _fragment(voxel, n=int(25000 * (0.025 / voxel) ** 2))
    s = _setup(src * factor, ref * factor)
    assert (s.model, s.unit, s.unit_assumed, s.notes) == ("scans", unit, True, ())
    assert s.scale == pytest.approx(1.0 / factor)
    # denser than the model's 2.5 cm: voxelised at 2.5 cm; as dense or sparser: as given
    assert s.voxel_size == (SCANS_VOXEL if voxel < 0.02 else None)
    if s.voxel_size:
        assert max(s.model_points) < 0.3 * max(s.input_points)
    else:
        assert s.model_points == s.input_points
    line = s.summary()
    assert line.startswith("setup: model scans; unit " + unit + " (assumed from the extent)"), line
    assert ("voxel 2.5 cm" in line) == (voxel < 0.02), line


def test_objects_in_the_unit_sphere_go_to_the_object_model_unchanged():
    obj = _object()
    moved = obj @ np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]).T + 0.4  # ModelNet: the source moved
    s = _setup(moved, obj)
    assert (s.model, s.unit, s.voxel_size, s.scale, s.centre) == ("objects", "unit sphere", None, 1.0, (0, 0, 0))
    np.testing.assert_array_equal(s.to_model(obj), obj)
    t = np.eye(4)
    t[:3, 3] = [0.1, 0.2, 0.3]
    np.testing.assert_array_equal(s.transform_to_input(t), t)
    # the same object far from the origin or in millimetres is not in the unit sphere: a scan
    assert choose_model(moved + 5, obj + 5) == "scans"
    assert choose_model(moved * 1000, obj * 1000) == "scans"
    # --normalize: any unit, the object model
    n = _setup(moved * 1000, obj * 1000, normalize=True)
    assert (n.model, n.unit) == ("objects", "normalised")
    back = n.points_to_input(n.to_model(obj * 1000))
    np.testing.assert_allclose(back, obj * 1000, atol=1e-9)


def test_overrides_win():
    ref, src, _ = _fragment(0.025)
    s = _setup(src * 1000, ref * 1000, unit="cm")  # the caller says cm: taken as given
    assert (s.unit, s.unit_assumed, s.scale) == ("cm", False, 0.01)
    s = _setup(src, ref, voxel_size=0.05)
    assert s.voxel_size == 0.05 and max(s.model_points) < max(s.input_points)
    s = _setup(src, ref, model="objects")
    assert (s.model, s.unit, s.voxel_size) == ("objects", "unit sphere", None)
    with pytest.raises(ValueError, match="unit 'inch'"):
        _setup(src, ref, unit="inch")
    with pytest.raises(ValueError, match="normalize and unit"):
        _setup(src, ref, unit="m", normalize=True)


def test_a_room_sized_scan_is_voxelised_coarser_to_fit():
    room = room_scene(400_000, seed=2, voxel_size=0.01)  # a 3 m room corner at 1 cm
    assert len(room) > 300_000
    s = _setup(room[::2], room[1::2])
    assert s.model == "scans" and s.unit == "m"
    assert s.voxel_size > SCANS_VOXEL and max(s.model_points) <= input_setup.MAX_MODEL_POINTS
    assert any("voxelised at" in n for n in s.notes), s.notes
    assert len(s.to_model(room[::2])) == s.model_points[0]


def test_a_cloud_in_no_plausible_unit_says_what_was_assumed():
    ref, src, _ = _fragment(0.025)
    s = _setup(src * 1e6, ref * 1e6)  # micrometres: no m / cm / mm scan is 2 km across
    assert s.unit == "mm" and "assumed mm; give the unit" in s.notes[0], s.notes
    assert guess_unit(2.0, 0.02) == ("m", True)
    assert guess_unit(2000.0, 20.0) == ("mm", True)
    assert guess_unit(250.0, 1.0) == ("cm", True)


def test_too_few_points_after_voxelising_is_a_one_line_error():
    ref, src, _ = _fragment(0.025)
    with pytest.raises(PointCloudError, match=r"^source: \d+ points after voxelising at 2 m; the model needs at "
                                              r"least 16"):
        _setup(src, ref, voxel_size=2.0)


@pytest.mark.skipif(not HAS_SCANS, reason="the scans model is not in this package")
def test_register_in_millimetres_matches_metres_and_reports_in_millimetres():
    import psreg_jax

    ref, src, _ = _fragment(0.025, seed=4, n=12000)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        in_m = psreg_jax.register(src, ref, model="scans", iterations=1)
        in_mm = psreg_jax.register(src * 1000, ref * 1000, iterations=1)
    assert in_mm.setup.model == "scans" and in_mm.setup.unit == "mm" and in_m.setup.unit == "m"
    np.testing.assert_allclose(in_mm.transform[:3, :3], in_m.transform[:3, :3], atol=1e-3)
    np.testing.assert_allclose(in_mm.transform[:3, 3], in_m.transform[:3, 3] * 1000, atol=5.0)
    np.testing.assert_allclose(in_mm.target_points, in_m.target_points * 1000, atol=5.0)
    assert in_mm.to_json()["setup"]["summary"].startswith("setup: model scans; unit mm")


@pytest.mark.skipif(not HAS_SCANS, reason="the scans model is not in this package")
def test_cli_says_what_it_chose(tmp_path):
    import json

    ref, src, _ = _fragment(0.025, seed=4, n=12000)
    np.save(tmp_path / "src.npy", src * 1000)
    np.save(tmp_path / "ref.npy", ref * 1000)
    res = subprocess.run([sys.executable, "-m", "psreg_jax.cli.register", str(tmp_path / "src.npy"),
                          str(tmp_path / "ref.npy"), "--iterations", "1", "--out", str(tmp_path / "r.json")],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    assert "setup: model scans; unit mm (assumed from the extent); points" in res.stdout
    out = json.loads((tmp_path / "r.json").read_text())
    assert out["setup"]["unit"] == "mm" and out["setup"]["model"] == "scans"


def _moved_scans(room, angle_deg=30.0):
    """Two 80 % subsets of one scan, the second moved by a known motion (t maps it back)."""
    from psreg_jax.transforms import apply_transform_np

    rng = np.random.default_rng(0)
    a, b = room[rng.random(len(room)) < 0.8], room[rng.random(len(room)) < 0.8]
    angle = np.radians(angle_deg)
    t = np.eye(4)
    t[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    t[:3, 3] = [0.5, -0.3, 0.1]
    return a, apply_transform_np(b, np.linalg.inv(t)), t


def _check_registered(r, t):
    assert r.setup.model == "scans" and r.setup.voxel_size > SCANS_VOXEL
    rre = np.degrees(np.arccos(np.clip((np.trace(r.transform[:3, :3].T @ t[:3, :3]) - 1) / 2, -1, 1)))
    assert rre < 5.0 and np.linalg.norm(r.transform[:3, 3] - t[:3, 3]) < 0.2, (rre, r.transform)


@pytest.mark.slow
@pytest.mark.skipif(not HAS_SCANS, reason="the scans model is not in this package")
def test_a_dense_scan_registers():
    """Two 1 cm scans of a 3 m room corner (280k points each), one moved: registered without
    flags, voxelised coarser than the model's 2.5 cm to fit."""
    import psreg_jax

    ref, src, t = _moved_scans(room_scene(400_000, seed=5, voxel_size=0.01))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _check_registered(psreg_jax.register(src, ref), t)


@pytest.mark.heavy
@pytest.mark.skipif(not HAS_SCANS, reason="the scans model is not in this package")
def test_a_room_sized_scan_registers():
    """Two 2 cm scans of a 6 m room corner (360k points each): ~5.5 min here (compiles of the
    large shapes)."""
    import psreg_jax

    room = room_scene(450_000, seed=5, voxel_size=0.02)
    assert np.ptp(room, axis=0).max() > 5.5
    ref, src, t = _moved_scans(room)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _check_registered(psreg_jax.register(src, ref), t)
