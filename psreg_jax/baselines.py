"""The classical registration baselines (Open3D), used by the evaluator and the `fpfh` prior.

* fpfh_ransac: FPFH features + RANSAC feature matching (the papers' "RANSAC-50k" setting).
* fpfh_sc2: the same FPFH correspondences solved by second-order spectral consistency (SC2-PCR's
  estimator, `geometry.consistency`) instead of RANSAC.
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


def adaptive_voxel(clouds, voxel_size: float, max_points: int = 0, growth: float = 1.5, steps: int = 3) -> float:
    """The FPFH voxel for these clouds: voxel_size, grown by `growth` (at most `steps` times) until the
    larger cloud has at most max_points points on that grid (0: voxel_size as given). Large, dense
    fragments (whole room scans) get coarser features than a tabletop view, from the clouds alone."""
    if max_points <= 0:
        return voxel_size
    from psreg_jax.geometry.grid import grid_subsample

    v = voxel_size
    for _ in range(steps):
        if max(len(grid_subsample(np.asarray(c, np.float32), v)) for c in clouds) <= max_points:
            break
        v *= growth
    return v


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
                orient: str = "none", max_points: int = 0) -> np.ndarray:
    """Open3D FPFH + RANSAC feature matching, distance 1.5 voxels (the voxel: `adaptive_voxel`)."""
    o3d = _open3d()
    voxel_size = adaptive_voxel((ref, src), voxel_size, max_points)
    o3d.utility.random.seed(seed)
    ref_pcd, ref_f = fpfh_features(ref, voxel_size, normal_factor, feature_factor, orient)
    src_pcd, src_f = fpfh_features(src, voxel_size, normal_factor, feature_factor, orient)
    dist = 1.5 * voxel_size
    result = o3d.pipelines.registration.registration_ransac_based_on_feature_matching(
        src_pcd, ref_pcd, src_f, ref_f, True, dist, *_ransac_options(dist, iterations, confidence))
    return np.asarray(result.transformation)


def fpfh_correspondences(ref, src, voxel_size: float, normal_factor: float = 2.0, feature_factor: float = 5.0,
                         orient: str = "none", max_correspondences: int = 3000) -> tuple[np.ndarray, np.ndarray]:
    """Putative correspondences (ref_c [M, 3], src_c [M, 3]) of the voxelised clouds: every point's
    nearest FPFH neighbour in the other cloud, both ways (duplicates once); above
    max_correspondences, those whose nearest neighbour stands out most (Lowe's ratio) are kept."""
    from scipy.spatial import cKDTree

    ref_pcd, ref_f = fpfh_features(ref, voxel_size, normal_factor, feature_factor, orient)
    src_pcd, src_f = fpfh_features(src, voxel_size, normal_factor, feature_factor, orient)
    ref_p, src_p = np.asarray(ref_pcd.points), np.asarray(src_pcd.points)
    rf, sf = np.asarray(ref_f.data).T, np.asarray(src_f.data).T
    if len(ref_p) < 2 or len(src_p) < 2:
        return np.zeros((0, 3)), np.zeros((0, 3))
    d_sr, j_sr = cKDTree(rf).query(sf, k=2)  # source -> reference
    d_rs, j_rs = cKDTree(sf).query(rf, k=2)  # reference -> source
    pairs = np.concatenate([np.stack([j_sr[:, 0], np.arange(len(sf))], 1), np.stack([np.arange(len(rf)), j_rs[:, 0]], 1)])
    ratio = np.concatenate([d_sr[:, 0] / np.maximum(d_sr[:, 1], 1e-12), d_rs[:, 0] / np.maximum(d_rs[:, 1], 1e-12)])
    pairs, first = np.unique(pairs, axis=0, return_index=True)
    ratio = ratio[first]
    if len(pairs) > max_correspondences:
        keep = np.argsort(ratio, kind="stable")[:max_correspondences]
        pairs = pairs[np.sort(keep)]
    return ref_p[pairs[:, 0]], src_p[pairs[:, 1]]


def fpfh_sc2(ref, src, voxel_size: float = 0.05, normal_factor: float = 2.0, feature_factor: float = 5.0,
             orient: str = "none", max_correspondences: int = 3000, max_points: int = 0) -> np.ndarray:
    """FPFH correspondences (`fpfh_correspondences`) solved by spectral consistency, inlier threshold
    1.5 voxels (as fpfh_ransac's distance; the voxel: `adaptive_voxel`); deterministic."""
    from psreg_jax.geometry.consistency import spectral_consistency_registration

    voxel_size = adaptive_voxel((ref, src), voxel_size, max_points)
    ref_c, src_c = fpfh_correspondences(ref, src, voxel_size, normal_factor, feature_factor, orient,
                                        max_correspondences)
    return spectral_consistency_registration(src_c, ref_c, 1.5 * voxel_size)[0]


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
