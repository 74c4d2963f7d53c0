"""The .pcd reader against files written by Open3D (including binary_compressed)."""

import numpy as np
import open3d as o3d
import pytest

from psreg_jax.data.pcd import PCDError, lzf_decompress, read_pcd, write_pcd


@pytest.fixture
def cloud():
    return np.random.default_rng(0).uniform(-2, 2, (500, 3)).astype(np.float32)


@pytest.mark.parametrize("ascii_, compressed", [(True, False), (False, False), (False, True)])
def test_reads_open3d_files(tmp_path, cloud, ascii_, compressed):
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.astype(np.float64)))
    pc.colors = o3d.utility.Vector3dVector(np.random.default_rng(1).random((500, 3)))
    path = tmp_path / "c.pcd"
    assert o3d.io.write_point_cloud(str(path), pc, write_ascii=ascii_, compressed=compressed)
    if compressed:
        assert b"binary_compressed" in path.read_bytes()[:400]
    got = read_pcd(path)
    np.testing.assert_allclose(got.xyz, cloud, atol=1e-5)
    assert got.height == 1 and "rgb" in got.fields


@pytest.mark.parametrize("mode", ["ascii", "binary"])
def test_write_read_roundtrip(tmp_path, cloud, mode):
    write_pcd(tmp_path / "c.pcd", cloud, mode)
    np.testing.assert_allclose(read_pcd(tmp_path / "c.pcd").xyz, cloud, atol=1e-5)
    o3d_points = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "c.pcd")).points)
    np.testing.assert_allclose(o3d_points, cloud, atol=1e-5)


def test_lzf_literal_and_backreference():
    # "abcabcabc": literal run of 3, then a back-reference of length 6 at distance 3
    data = bytes([2]) + b"abc" + bytes([(4 << 5) | 0, 2])
    assert lzf_decompress(data, 9) == b"abcabcabc"
    with pytest.raises(ValueError, match="corrupt LZF"):
        lzf_decompress(data, 12)


def test_bad_files(tmp_path, cloud):
    with pytest.raises(FileNotFoundError, match="nope.pcd"):
        read_pcd(tmp_path / "nope.pcd")
    (tmp_path / "h.pcd").write_text("VERSION 0.7\nFIELDS x y z\n")
    with pytest.raises(PCDError, match="no DATA line"):
        read_pcd(tmp_path / "h.pcd")
    write_pcd(tmp_path / "t.pcd", cloud, "binary")
    (tmp_path / "t.pcd").write_bytes((tmp_path / "t.pcd").read_bytes()[:-100])
    with pytest.raises(PCDError, match="t.pcd"):
        read_pcd(tmp_path / "t.pcd")
