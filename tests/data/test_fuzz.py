"""Fuzzed inputs: the point-cloud readers on mutated bytes, and `register` on drawn clouds, give a
result or a one-line error, never another exception, a hang or an unbounded allocation.

CI runs a bounded number of examples (FUZZ_EXAMPLES, default 60 per format); a longer run:
    FUZZ_EXAMPLES=5000 HYPOTHESIS_PROFILE=explore python -m pytest tests/fixtures/test_fuzz.py
"""

import os
import time
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from psreg_jax.data.ply import read_ply_xyz
from psreg_jax.io import PointCloudError, load_points, save_points

EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "60"))
# a mutated header may announce any size; the readers allocate in proportion to the file, never to the header
MEMORY_BOUND_BYTES = 64 << 20
FORMATS = (".ply", ".pcd", ".xyz", ".npy")

mutation = st.lists(st.tuples(st.sampled_from(["flip", "cut", "insert", "digits"]), st.integers(0, 1 << 30),
                              st.binary(min_size=1, max_size=12)), min_size=1, max_size=6)


def mutate(data: bytes, ops) -> bytes:
    b = bytearray(data)
    for kind, where, junk in ops:
        i = where % (len(b) + 1)
        if kind == "flip" and b:
            b[i % len(b)] ^= junk[0] or 1
        elif kind == "cut":
            del b[i:]
        elif kind == "insert":
            b[i:i] = junk
        else:  # a number in a header grows: counts, sizes
            b[i:i] = b"99999999"
    return bytes(b)


@pytest.fixture(scope="module")
def originals(tmp_path_factory):
    folder = tmp_path_factory.mktemp("originals")
    pts = np.random.default_rng(0).random((120, 3))
    out = {}
    for ext in FORMATS:
        path = folder / f"cloud{ext}"
        save_points(path, pts) if ext != ".npy" else np.save(path, pts)
        out[ext] = path.read_bytes()
    return out


@pytest.mark.parametrize("ext", FORMATS)
def test_readers_on_mutated_bytes_give_points_or_one_line(originals, tmp_path_factory, ext):
    folder = tmp_path_factory.mktemp("mutated")

    @settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(ops=mutation)
    def check(ops):
        path = folder / f"m{ext}"
        path.write_bytes(mutate(originals[ext], ops))
        t0 = time.perf_counter()
        tracemalloc.start()  # NumPy's buffers are traced too
        try:
            pts = load_points(path)
        except PointCloudError as e:
            assert "\n" not in str(e) and str(path) in str(e)
        else:
            assert pts.ndim == 2 and pts.shape[1] == 3 and np.isfinite(pts).all() and len(pts) >= 16
        finally:
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
        assert time.perf_counter() - t0 < 5.0
        assert peak < MEMORY_BOUND_BYTES, peak

    check()


def test_a_ply_that_ends_early_is_refused_not_zero_filled(tmp_path):
    pts = np.random.default_rng(1).random((200, 3))
    path = tmp_path / "cloud.ply"
    save_points(path, pts)
    np.testing.assert_allclose(read_ply_xyz(path), pts)
    data = path.read_bytes()
    path.write_bytes(data[:len(data) - 100])
    with pytest.raises(PointCloudError, match="announces 200 vertices"):
        load_points(path)
    huge = data.replace(b"element vertex 200", b"element vertex 999999999999")
    path.write_bytes(huge)
    with pytest.raises(PointCloudError, match="announces 999999999999 vertices"):
        load_points(path)


def test_ascii_and_big_endian_ply_with_faces(tmp_path):
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.5]] * 5, np.float64)
    head = "ply\nformat {fmt} 1.0\nelement vertex 20\nproperty float x\nproperty float y\nproperty float z\n" \
           "property uchar red\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
    ascii_path = tmp_path / "a.ply"
    ascii_path.write_text(head.format(fmt="ascii") + "".join(f"{x} {y} {z} 7\n" for x, y, z in pts) + "3 0 1 2\n")
    np.testing.assert_allclose(load_points(ascii_path), pts)
    rows = np.zeros(20, dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("red", "u1")])
    rows["x"], rows["y"], rows["z"] = pts.T
    big = tmp_path / "b.ply"
    big.write_bytes(head.format(fmt="binary_big_endian").encode() + rows.tobytes() + b"\x03" + b"\x00" * 12)
    np.testing.assert_allclose(load_points(big), pts)
    no_z = tmp_path / "c.ply"
    no_z.write_text(head.format(fmt="ascii").replace("property float z\n", "") + "0 0 7\n" * 20)
    with pytest.raises(PointCloudError, match="no z property"):
        load_points(no_z)


# ---- register on drawn clouds

KINDS = ("blob", "duplicates", "all_equal", "collinear", "planar", "tiny_scale", "huge_scale", "nan_row",
         "inf_row", "integers", "float32", "non_contiguous", "too_many")


def drawn_cloud(kind: str, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = rng.normal(0, 0.3, (n, 3))
    if kind == "duplicates":
        return np.repeat(base[: max(n // 8, 1)], 8, axis=0)[:n]
    if kind == "all_equal":
        return np.tile(base[:1], (n, 1))
    if kind == "collinear":
        return np.outer(rng.uniform(-1, 1, n), [0.3, -0.5, 0.8])
    if kind == "planar":
        return np.c_[base[:, :2], np.zeros(n)]
    if kind == "tiny_scale":
        return base * 1e-6
    if kind == "huge_scale":
        return base * 1e6
    if kind in ("nan_row", "inf_row"):
        base[n // 2, 1] = np.nan if kind == "nan_row" else np.inf
        return base
    if kind == "integers":
        return np.round(base * 10).astype(np.int64)
    if kind == "float32":
        return base.astype(np.float32)
    if kind == "non_contiguous":
        return np.asfortranarray(np.repeat(base, 2, axis=0))[::2]
    if kind == "too_many":
        return rng.normal(0, 0.3, (1_000_000, 3)).astype(np.float32)
    return base


@pytest.fixture(scope="module")
def tiny_registrar():
    from psreg_jax.registration.api import Registrar
    from psreg_jax.config import apply_overrides, load_config_file, translate
    from psreg_jax.data.pipeline import make_dataset
    from psreg_jax.data.registry import make_source
    from psreg_jax.registration.inference import init_variables

    from conftest import REPO

    cfg = translate(apply_overrides(load_config_file(REPO / "configs" / "test.py"), ["model.blocks=('self','cross')"]))
    loaded = next(iter(make_dataset(make_source(cfg), cfg)))
    return Registrar(init_variables(cfg.model, loaded.batch, seed=0), cfg)


@pytest.mark.slow  # the model compiles once per bucket shape (~1-2 min here)
def test_register_on_drawn_clouds_gives_a_rigid_transform_or_one_line(tiny_registrar):
    from psreg_jax.registration.api import MAX_INPUT_POINTS

    @settings(max_examples=max(EXAMPLES // 4, 12), deadline=None)
    @given(kind=st.sampled_from(KINDS), n=st.integers(16, 700), seed=st.integers(0, 2**16))
    def check(kind, n, seed):
        src, tgt = drawn_cloud(kind, n, seed), drawn_cloud(kind if kind != "too_many" else "blob", n, seed + 1)
        try:
            res = tiny_registrar.register_arrays(tgt, src, prior="identity")
        except ValueError as e:  # PointCloudError and the pyramid's named errors
            assert "\n" not in str(e), str(e)
            if kind == "too_many":
                assert f"{MAX_INPUT_POINTS:,}" in str(e)
            return
        assert kind not in ("nan_row", "inf_row", "too_many"), kind
        t = res.transform
        assert t.shape == (4, 4) and np.isfinite(t).all()
        np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-4)

    check()
