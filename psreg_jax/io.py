"""Point-cloud files in and out (.ply .pcd .xyz .txt .npy .pth) and input checks with clear errors."""

from __future__ import annotations

import pathlib
import struct

import numpy as np
from numpy.lib import format as npy
from scipy.spatial import cKDTree

from psreg_jax.data.ply import read_ply_xyz
from psreg_jax.data.pth import read_pth_points

SUFFIXES = (".ply", ".pcd", ".xyz", ".xyzn", ".txt", ".npy", ".pth")


class PointCloudError(ValueError):
    """A point cloud that cannot be used (names the input and the problem)."""


def load_points(path: str | pathlib.Path, what: str = "cloud") -> np.ndarray:
    """[N, 3] float64 coordinates of a point-cloud file (mesh .ply files: their vertices)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise PointCloudError(f"{what} file not found: {path}")
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise PointCloudError(f"{what} {path}: unsupported format {suffix!r} (supported: {', '.join(SUFFIXES)})")
    if path.stat().st_size == 0:
        raise PointCloudError(f"{what} {path}: the file is empty")
    try:
        if suffix == ".npy":
            points = _read_npy(path, what)
        elif suffix == ".pth":
            points = read_pth_points(path)
        elif suffix == ".pcd":
            from psreg_jax.data.pcd import read_pcd  # numba (binary_compressed .pcd) loads only for a .pcd

            points = read_pcd(path).xyz
            points = points[np.isfinite(points).all(1)]  # organized clouds mark holes with NaN
        elif suffix in (".xyz", ".xyzn", ".txt"):
            points = np.loadtxt(path, ndmin=2, comments="#", delimiter=None)[:, :3]
        else:
            points = read_ply_xyz(path)
    except PointCloudError:
        raise
    except MemoryError:
        raise PointCloudError(f"{what} {path}: the file announces more data than fits in memory") from None
    except Exception as e:  # noqa: BLE001 - a damaged file fails inside its parser in many ways
        detail = " ".join(str(e).split())[:200]
        raise PointCloudError(f"{what} {path}: unreadable {suffix} file ({type(e).__name__}: {detail})") from None
    return check_points(points, f"{what} {path}")


def _read_npy(path: pathlib.Path, what: str) -> np.ndarray:
    """np.load, after checking that the file holds the data its header announces (a damaged header
    must not make NumPy reserve terabytes)."""

    size = path.stat().st_size
    with open(path, "rb") as f:
        major, _ = npy.read_magic(f)
        if major not in (1, 2, 3):
            raise PointCloudError(f"{what} {path}: unknown .npy format version {major}")
        width = 2 if major == 1 else 4
        (hlen,) = struct.unpack("<H" if width == 2 else "<I", f.read(width))
        if hlen > size:
            raise PointCloudError(f"{what} {path}: a header of {hlen} bytes in a file of {size}")
        f.seek(-width, 1)
        header = npy.read_array_header_1_0 if major == 1 else npy.read_array_header_2_0
        shape, _, dtype = header(f)
        need = int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
        have = size - f.tell()
    if dtype.hasobject:
        raise PointCloudError(f"{what} {path}: holds Python objects, not numbers")
    if need > have:
        raise PointCloudError(f"{what} {path}: the header announces {shape} {dtype} ({need} bytes), the file "
                              f"holds {have} bytes of data")
    return np.load(path, allow_pickle=False)


def check_points(points, what: str = "cloud", min_points: int = 16) -> np.ndarray:
    """Validate an [N, 3] array: finite, enough points; returns float64."""
    try:
        with np.errstate(invalid="ignore", over="ignore"):  # values beyond float64 become inf, refused below
            points = np.asarray(points, np.float64)
    except (TypeError, ValueError):
        raise PointCloudError(f"{what}: not a numeric array") from None
    if points.ndim != 2 or points.shape[1] != 3:
        raise PointCloudError(f"{what}: expected shape [N, 3], got {list(points.shape)}")
    if len(points) == 0:
        raise PointCloudError(f"{what}: the cloud is empty (0 points)")
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise PointCloudError(f"{what}: {int(bad.sum())} point(s) with NaN/Inf coordinates")
    if len(points) < min_points:
        raise PointCloudError(f"{what}: only {len(points)} points; the model needs at least {min_points}")
    return points


def median_spacing(points: np.ndarray, sample: int = 2000, seed: int = 0) -> float:
    """Median nearest-neighbour distance (on a random subset for large clouds)."""
    rng = np.random.default_rng(seed)
    q = points if len(points) <= sample else points[rng.choice(len(points), sample, replace=False)]
    d = cKDTree(points).query(q, k=2)[0][:, 1]
    return float(np.median(d))


def scale_warning(points: np.ndarray, voxel_size: float, what: str = "cloud") -> str | None:
    """A warning when the cloud's spacing is far from the model's voxel size (units or density off)."""
    s = median_spacing(points)
    if s <= 0:
        return f"{what}: duplicate points only (median spacing 0)"
    ratio = s / voxel_size
    if ratio < 0.1 or ratio > 10:
        return (f"{what}: median point spacing {s:.4g} is {ratio:.3g}x the model's voxel size {voxel_size:g}; "
                f"the model expects similar units and density (rescale the input, or voxelise it at ~{voxel_size:g})")
    return None


def save_points(path: str | pathlib.Path, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Write a cloud (.ply/.pcd through Open3D, .npy, .xyz)."""
    path = pathlib.Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        np.save(path, np.asarray(points, np.float32))
    elif suffix in (".xyz", ".txt"):
        np.savetxt(path, points, fmt="%.6f")
    elif suffix in (".ply", ".pcd"):
        import open3d as o3d  # Open3D (~1 s to import) only where it runs

        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
        if colors is not None:
            pc.colors = o3d.utility.Vector3dVector(np.broadcast_to(colors, points.shape).astype(np.float64))
        if not o3d.io.write_point_cloud(str(path), pc):
            raise PointCloudError(f"could not write {path}")
    else:
        raise PointCloudError(f"cannot write {suffix!r} files (use .ply, .pcd, .npy or .xyz)")
