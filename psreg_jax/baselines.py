"""The classical registration baselines (Open3D), used by the evaluator and the `fpfh` prior.

* fpfh_ransac: FPFH features + RANSAC feature matching (the papers' "RANSAC-50k" setting).
* ransac_on_correspondences: RANSAC over given correspondences (the model's, top-N).
* icp_point_to_plane: point-to-plane ICP from the identity.
Every function maps src onto ref and returns a [4, 4] float64 transform. Open3D is imported on
first use (`_open3d`): it takes about a second to import.
"""

from __future__ import annotations

import numpy as np


def _open3d():
    import open3d  # on first use: see the module docstring

    return open3d


def _cloud(points):
    o3d = _open3d()
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))


def _ransac_options(distance: float, iterations: int, confidence: float):
    reg = _open3d().pipelines.registration

    checkers = [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(distance)]
    return reg.TransformationEstimationPointToPoint(False), 3, checkers, \
        reg.RANSACConvergenceCriteria(iterations, confidence)


NORMAL_ORIENTATIONS = ("none", "centroid")


def fpfh_features(points, voxel_size: float, normal_factor: float = 2.0, feature_factor: float = 5.0,
                  orient: str = "none"):
    """Voxel-downsampled cloud and its FPFH features (normals within normal_factor voxels, features
    within feature_factor voxels). orient: "none" keeps Open3D's normal signs, which depend on the
    cloud's pose; "centroid" turns every normal towards the cloud's centroid, so the features do not
    depend on the pose (what clouds in any pose need)."""
    o3d = _open3d()
    if orient not in NORMAL_ORIENTATIONS:
        raise ValueError(f"orient must be one of {NORMAL_ORIENTATIONS}, got {orient!r}")
    pcd = _cloud(points).voxel_down_sample(voxel_size)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_factor * voxel_size, max_nn=30))
    if orient == "centroid":
        pcd.orient_normals_towards_camera_location(np.asarray(pcd.points).mean(0))
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=feature_factor * voxel_size, max_nn=100))
    return pcd, fpfh


def fpfh_ransac(ref, src, voxel_size: float = 0.05, iterations: int = 50000, confidence: float = 0.999,
                seed: int = 0, normal_factor: float = 2.0, feature_factor: float = 5.0,
                orient: str = "none") -> np.ndarray:
    """Open3D FPFH + RANSAC feature matching, distance 1.5 voxels."""
    o3d = _open3d()
    o3d.utility.random.seed(seed)
    ref_pcd, ref_f = fpfh_features(ref, voxel_size, normal_factor, feature_factor, orient)
    src_pcd, src_f = fpfh_features(src, voxel_size, normal_factor, feature_factor, orient)
    dist = 1.5 * voxel_size
    result = o3d.pipelines.registration.registration_ransac_based_on_feature_matching(
        src_pcd, ref_pcd, src_f, ref_f, True, dist, *_ransac_options(dist, iterations, confidence))
    return np.asarray(result.transformation)


def ransac_on_correspondences(ref_c, src_c, distance: float, iterations: int = 50000, confidence: float = 0.999,
                              seed: int = 0) -> np.ndarray:
    """Open3D RANSAC over given correspondences ref_c[i] <-> src_c[i]; identity with fewer than 3."""
    o3d = _open3d()
    if len(ref_c) < 3:
        return np.eye(4)
    o3d.utility.random.seed(seed)
    idx = np.repeat(np.arange(len(ref_c), dtype=np.int32)[:, None], 2, axis=1)
    res = o3d.pipelines.registration.registration_ransac_based_on_correspondence(
        _cloud(src_c), _cloud(ref_c), o3d.utility.Vector2iVector(idx), distance,
        *_ransac_options(distance, iterations, confidence))
    return np.asarray(res.transformation)


def icp_point_to_plane(ref, src, distance: float, voxel: float, max_iterations: int = 100) -> np.ndarray:
    """Point-to-plane ICP from the identity (ref normals within 2 voxels)."""
    o3d = _open3d()
    reg = o3d.pipelines.registration
    ref_pc = _cloud(ref)
    ref_pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    res = reg.registration_icp(_cloud(src), ref_pc, distance, np.eye(4), reg.TransformationEstimationPointToPlane(),
                               reg.ICPConvergenceCriteria(max_iteration=max_iterations))
    return np.asarray(res.transformation)
