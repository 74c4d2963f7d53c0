"""Datasets built from real data that ships inside packages (spec/data_sources.md).

Objects (ModelNet-style): every mesh is sampled like ModelNet's HDF5 files (2048 area-weighted
surface points with face normals, seed = mesh index, centred and scaled into the unit sphere)
and written in the `modelnet40_ply_hdf5_2048` format, so the ModelNet protocols apply unchanged.
Split: pybullet random_urdfs 000-799 train, 800-899 val, 900-999 test; CGAL meshes test_cgal.

Scans (3DMatch-like), the cutting protocol:
  1. a PCL example cloud, non-finite points dropped, voxelised at 2.5 cm (grid centroids);
  2. its two principal axes (PCA of the voxelised cloud; for the spinning-lidar room scan the
     sensor origin is the centre) define an azimuth around the centre; fragment k keeps the points
     with azimuth in [30 k, 30 k + 150) degrees, k = 0..11;
  3. fragment k is moved by a random rigid motion (rotation uniform on SO(3), translation
     U[-1, 1]^3 m, seed 1000 * scene + k) and stored in that frame as cloud_bin_k.npy;
  4. overlap(i, j) = fraction of fragment j (source) points within 3.75 cm (1.5 voxels) of
     fragment i (reference) in the common frame; pairs i < j with overlap > 0.3 form the
     3DMatch-like split, 0.1-0.3 the 3DLoMatch-like split; train scenes give train.pkl (> 0.1).
Train scenes: bun0 (room lidar), table_scene_lms400; test scenes: the Kinect and stereo tabletop
views. Metadata is GeoTransformer's .pkl layout, so `ThreeDMatchPairs` reads it.
"""

from __future__ import annotations

import logging
import pathlib
import pickle
import warnings

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from psreg_jax.data.modelnet import ModelNetProtocol, ShapePairs, read_modelnet_h5
from psreg_jax.data.pcd import read_pcd
from psreg_jax.geometry.grid import grid_subsample
from psreg_jax.transforms import apply_transform_np

log = logging.getLogger(__name__)

# CGAL data/meshes with >= 1k vertices that are distinct objects (near-duplicates, terrains and
# primitive solids of data_sources.md left out).
CGAL_OBJECTS = (
    "ALSTOM_TEST4.off", "ChineseDragon-10kv.off", "anchor_dense.off", "armadillo.off", "bear.off",
    "blade.off", "blobby.off", "boeing.off", "bones.off", "bull.off", "bunny00.off", "camel.off",
    "cheese.off", "couplingdown.off", "cow.off", "dino.off", "diplodocus.off", "elephant.off",
    "elk.off", "fandisk.off", "femur.off", "hand.off", "handle.off", "head.off", "homer.off",
    "knot.off", "knot1.off", "knot2.off", "lion-head.off", "lion.off", "man.off",
    "mannequin-devil.off", "mech-holes-shark.off", "mushroom.off", "pig.stl", "rotor_small.off",
    "triceratops.off", "turbine.off",
)
PYBULLET_SPLITS = {"train": range(0, 800), "val": range(800, 900), "test": range(900, 1000)}
OBJECT_SPLITS = ("train", "val", "test", "test_cgal")

# name -> (file under the PCL examples folder, split, centre: "origin" | "centroid")
SCAN_SCENES = {
    "room_lidar": ("official/Surface/bun0.pcd", "train", "origin"),
    "table_lms400": ("pcldata/tutorials/table_scene_lms400.pcd", "train", "centroid"),
    "kinect_tabletop": ("pcldata/tutorials/correspondence_grouping/milk_cartoon_all_small_clorox.pcd", "test", "centroid"),
    "stereo_mug": ("pcldata/tutorials/table_scene_mug_stereo_textured.pcd", "test", "centroid"),
}
SCAN_VOXEL = 0.025
SECTOR_WIDTH_DEG, SECTOR_STEP_DEG = 150.0, 30.0
OVERLAP_RADIUS = 1.5 * SCAN_VOXEL


def sample_mesh(path: str | pathlib.Path, num_points: int = 2048, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted surface samples [n, 3] and their face normals, in the unit sphere."""
    import trimesh

    logging.getLogger("trimesh").setLevel(logging.ERROR)
    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:  # noqa: BLE001 - trimesh raises many types for broken files
        raise ValueError(f"{path}: unreadable mesh ({e})") from None
    if not hasattr(mesh, "faces") or len(mesh.faces) == 0 or mesh.area <= 0:
        raise ValueError(f"{path}: empty mesh (no faces with area)")
    if not np.isfinite(mesh.vertices).all():
        raise ValueError(f"{path}: mesh has non-finite vertices")
    points, faces = trimesh.sample.sample_surface(mesh, num_points, seed=seed)
    normals = mesh.face_normals[faces]
    points = points - points.mean(0)
    radius = np.linalg.norm(points, axis=1).max()
    if not np.isfinite(radius) or radius <= 0:
        raise ValueError(f"{path}: degenerate mesh (zero extent)")
    points = points / radius
    return points.astype(np.float32), normals.astype(np.float32)


def write_shapes_h5(path: pathlib.Path, points: np.ndarray, normals: np.ndarray, labels: np.ndarray,
                    names: list[str]) -> None:
    import h5py

    with h5py.File(path, "w") as h:
        h["data"], h["normal"] = points, normals
        h["label"] = labels.reshape(-1, 1).astype(np.uint8)
        h["name"] = np.array(names, dtype="S")


def build_objects(raw: pathlib.Path, out: pathlib.Path, progress=None) -> dict[str, int]:
    """Sample every mesh once into out/<split>.h5; returns shapes per split (empty meshes skipped)."""
    out.mkdir(parents=True, exist_ok=True)
    sources = {s: [raw / "pybullet" / f"{i:03d}.obj" for i in r] for s, r in PYBULLET_SPLITS.items()}
    sources["test_cgal"] = [raw / "cgal" / n for n in CGAL_OBJECTS]
    counts = {}
    for split, files in sources.items():
        pts, nrm, names, skipped = [], [], [], []
        for k, f in enumerate(files):
            try:
                p, n = sample_mesh(f, seed=k)
            except (ValueError, FileNotFoundError) as e:
                skipped.append(str(e))
                continue
            pts.append(p), nrm.append(n), names.append(f.stem)
            if progress is not None:
                progress.update(1)
        if skipped:
            warnings.warn(f"objects/{split}: skipped {len(skipped)} mesh(es): {'; '.join(skipped)}", stacklevel=2)
        label = 0 if split != "test_cgal" else 1
        write_shapes_h5(out / f"{split}.h5", np.stack(pts), np.stack(nrm), np.full(len(pts), label), names)
        counts[split] = len(pts)
    return counts


def packaged_objects(root: str | pathlib.Path, split: str, protocol: ModelNetProtocol = ModelNetProtocol(),
                     deterministic: bool | None = None) -> ShapePairs:
    """Registration pairs over the packaged objects (`python -m psreg_jax.data.fetch --only objects`)."""
    import h5py

    if split not in OBJECT_SPLITS:
        raise ValueError(f"unknown packaged-objects split {split!r}; expected one of {OBJECT_SPLITS}")
    path = pathlib.Path(root) / f"{split}.h5"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found; run `python -m psreg_jax.data.fetch --only objects` "
                                f"(or point data.root at its objects/ folder)")
    data = read_modelnet_h5([path])
    with h5py.File(path, "r") as h:
        names = [n.decode() for n in h["name"][()]] if "name" in h else None
    det = (split != "train") if deterministic is None else deterministic
    return ShapePairs(data["points"], data["labels"], protocol, names, deterministic=det)


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    t[:3, 3] = rng.uniform(-1.0, 1.0, 3)
    return t


def cut_sectors(points: np.ndarray, centre: np.ndarray) -> list[np.ndarray]:
    """Row masks of the azimuth sectors (protocol step 2)."""
    axes = np.linalg.svd(points - points.mean(0), full_matrices=False)[2][:2]
    uv = (points - centre) @ axes.T
    az = np.degrees(np.arctan2(uv[:, 1], uv[:, 0])) % 360.0
    starts = np.arange(0.0, 360.0, SECTOR_STEP_DEG)
    return [((az - s) % 360.0) < SECTOR_WIDTH_DEG for s in starts]


def overlap_ratio(ref: np.ndarray, src_in_ref: np.ndarray, radius: float = OVERLAP_RADIUS) -> float:
    d, _ = cKDTree(ref).query(src_in_ref, k=1, distance_upper_bound=radius)
    return float(np.mean(np.isfinite(d)))


def build_scans(pcl_root: pathlib.Path, out: pathlib.Path, progress=None) -> dict[str, int]:
    """Cut the PCL scans into fragments and write data/<scene>/cloud_bin_k.npy + metadata/*.pkl."""
    meta: dict[str, list] = {"train": [], "3DMatch": [], "3DLoMatch": []}
    for si, (scene, (rel, split, centre_mode)) in enumerate(SCAN_SCENES.items()):
        xyz = read_pcd(pcl_root / rel).xyz
        xyz = xyz[np.isfinite(xyz).all(1)]
        cloud = np.asarray(grid_subsample(xyz.astype(np.float32), SCAN_VOXEL), np.float64)
        centre = np.zeros(3) if centre_mode == "origin" else cloud.mean(0)
        folder = out / "data" / scene
        folder.mkdir(parents=True, exist_ok=True)
        frags, poses = [], []
        for k, mask in enumerate(cut_sectors(cloud, centre)):
            pose = _random_pose(np.random.default_rng(1000 * si + k))
            frag = cloud[mask]
            np.save(folder / f"cloud_bin_{k}.npy", apply_transform_np(frag, pose).astype(np.float32))
            frags.append(frag), poses.append(pose)
        for i in range(len(frags)):
            tree = cKDTree(frags[i])
            for j in range(i + 1, len(frags)):
                d, _ = tree.query(frags[j], k=1, distance_upper_bound=OVERLAP_RADIUS)
                ov = float(np.mean(np.isfinite(d)))
                if ov <= 0.1:
                    continue
                gt = poses[i] @ np.linalg.inv(poses[j])  # stored src frame -> stored ref frame
                entry = {"pcd0": f"{scene}/cloud_bin_{i}.npy", "pcd1": f"{scene}/cloud_bin_{j}.npy",
                         "frag_id0": i, "frag_id1": j, "scene_name": scene, "overlap": ov,
                         "rotation": gt[:3, :3], "translation": gt[:3, 3]}
                if split == "train":
                    meta["train"].append(entry)
                else:
                    meta["3DMatch" if ov > 0.3 else "3DLoMatch"].append(entry)
        if progress is not None:
            progress.update(1)
    (out / "metadata").mkdir(parents=True, exist_ok=True)
    for name, entries in meta.items():
        with open(out / "metadata" / f"{name}.pkl", "wb") as f:
            pickle.dump(entries, f)
    return {k: len(v) for k, v in meta.items()}
