"""Datasets built from real data that ships inside packages (spec/data_sources.md).

Objects (ModelNet-style): every mesh is sampled like ModelNet's HDF5 files (2048 area-weighted
surface points with face normals, seed = mesh index, centred and scaled into the unit sphere)
and written in the `modelnet40_ply_hdf5_2048` format, so the ModelNet protocols apply unchanged.
Splits, always by whole model:
  train / val / test       pybullet's procedural random_urdfs blobs 000-799 / 800-899 / 900-999;
  test_cgal                CGAL's real meshes (the out-of-distribution test);
  furniture_{train,val,test}  Sweet Home 3D's 820 real CAD furniture models (5 libraries) outside
                           FURNITURE_HELDOUT, 85 / 5 / 10 % by a hash of the model id; label = category;
  furniture_test_category  every model of the held-out categories (never seen in any other split);
  robots_{train,val,test}  pybullet's real robot-link meshes, whole robots per split (ROBOT_SPLITS).
Splits join with "+" (data.train_split = "furniture_train+robots_train+train").

Scans (3DMatch-like), the cutting protocol (version 3; versions up to 2 cut every fragment out of
one voxelised cloud, so the overlap of a pair held identical points):
  1. a PCL example cloud, non-finite points dropped;
  2. its two principal axes (PCA of the cloud voxelised at 2.5 cm; for the spinning-lidar room
     scan the sensor origin is the centre) define an azimuth around the centre; fragment k takes
     the raw points with azimuth in [30 k, 30 k + 150) degrees, k = 0..11;
  3. each fragment is a pass of its own: a random SCAN_KEEP of those raw points (drawn per
     fragment), isotropic Gaussian noise of SCAN_NOISE m, moved by a random rigid motion (rotation
     uniform on SO(3), translation U[-1, 1]^3 m, seed 1000 * scene + k) and only then voxelised at
     2.5 cm in that frame, so no two fragments share a point or a voxel grid; stored as
     cloud_bin_k.npy;
  4. overlap(i, j) = fraction of fragment j (source) points within 3.75 cm (1.5 voxels) of
     fragment i (reference) under the ground truth; pairs i < j with overlap > 0.3 form the
     3DMatch-like split, 0.1-0.3 the 3DLoMatch-like split; train scenes give train.pkl (> 0.1).
Train scenes: bun0 (room lidar), table_scene_lms400; test scenes: the Kinect and stereo tabletop
views (real sensors, kept as the real-sensor test). The validation split (val.pkl) cuts the train
scenes again, in four other ways (`scan_validation`); it never reads a test scene. Metadata is
GeoTransformer's .pkl layout, so `ThreeDMatchPairs` reads it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import pathlib
import pickle
import re
import shutil
import warnings
import zipfile

import h5py
import numpy as np
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from psreg_jax.data import scan_validation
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
# Sweet Home 3D furniture: categories held out whole (test_furniture_category), libraries in the .deb
FURNITURE_HELDOUT = ("Bathroom", "Lights", "Vehicles")
FURNITURE_LIBRARIES = ("BlendSwap-CC-0", "BlendSwap-CC-BY", "KatorLegaz", "Reallusion", "Scopia")
FURNITURE_SPLITS = ("furniture_train", "furniture_val", "furniture_test", "furniture_test_category")
# pybullet_data robots (folder -> split); visual meshes only (collision / VHACD / low-res copies left out)
ROBOT_SPLITS = {
    "laikago": "robots_train", "xarm": "robots_train", "kuka_iiwa": "robots_train", "racecar": "robots_train",
    "quadruped": "robots_train", "differential": "robots_train", "aliengo": "robots_train",
    "mini_cheetah": "robots_train", "gripper": "robots_train", "a1": "robots_val",
    "franka_panda": "robots_test", "husky": "robots_test", "bicycle": "robots_test",
}
OBJECT_SPLITS = ("train", "val", "test", "test_cgal", *FURNITURE_SPLITS, "robots_train", "robots_val", "robots_test")

# name -> (file under the PCL examples folder, split, centre: "origin" | "centroid")
SCAN_SCENES = {
    "room_lidar": ("official/Surface/bun0.pcd", "train", "origin"),
    "table_lms400": ("pcldata/tutorials/table_scene_lms400.pcd", "train", "centroid"),
    "kinect_tabletop": ("pcldata/tutorials/correspondence_grouping/milk_cartoon_all_small_clorox.pcd", "test", "centroid"),
    "stereo_mug": ("pcldata/tutorials/table_scene_mug_stereo_textured.pcd", "test", "centroid"),
}
SCAN_VOXEL = 0.025
SCANS_VERSION = 4  # 3: the cut of step 3 (each fragment sampled, noised and voxelised on its own); 4: val.pkl
SCAN_KEEP, SCAN_NOISE = 0.7, 0.003
SECTOR_WIDTH_DEG, SECTOR_STEP_DEG = 150.0, 30.0
OVERLAP_RADIUS = 1.5 * SCAN_VOXEL


def sample_mesh(path: str | pathlib.Path, num_points: int = 2048, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted surface samples [n, 3] and their face normals, in the unit sphere."""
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
    """Registration pairs over the packaged objects (`psreg-fetch --only objects`;
    the furniture_* and robots_* splits: `--only furniture`); "a+b" joins splits."""
    parts = split.split("+")
    for part in parts:
        if part not in OBJECT_SPLITS:
            raise ValueError(f"unknown packaged-objects split {part!r}; expected one of {OBJECT_SPLITS} "
                             f"(joined with '+')")
    points, labels, names = [], [], []
    for part in parts:
        path = pathlib.Path(root) / f"{part}.h5"
        if not path.is_file():
            which = "furniture" if part.startswith(("furniture", "robots")) else "objects"
            raise FileNotFoundError(f"{path} not found; run `psreg-fetch --only {which}` "
                                    f"(or point data.root at its objects/ folder)")
        data = read_modelnet_h5([path])
        with h5py.File(path, "r") as h:
            part_names = [n.decode() for n in h["name"][()]] if "name" in h else [""] * len(data["points"])
        points.append(data["points"]), labels.append(data["labels"]), names.extend(part_names)
    det = (not any(p.endswith("train") for p in parts)) if deterministic is None else deterministic
    return ShapePairs(np.concatenate(points), np.concatenate(labels), protocol, names, deterministic=det)


# ---- Sweet Home 3D furniture and pybullet robots

def read_catalog(text: str) -> list[dict]:
    """A Sweet Home 3D PluginFurnitureCatalog.properties (Java properties, latin-1 with \\uXXXX
    escapes) -> one dict per item: index, id, name, category, model (path in the .sh3f zip) and the
    real width / depth / height in cm."""
    props: dict[str, str] = {}
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i].strip()
        while line.endswith("\\") and i + 1 < len(lines):  # a continued value
            i += 1
            line = line[:-1] + lines[i].strip()
        i += 1
        if not line or line[0] in "#!" or "=" not in line:
            continue
        key, value = line.split("=", 1)
        props[key.strip()] = re.sub(r"\\u([0-9a-fA-F]{4})", lambda m: chr(int(m.group(1), 16)), value.strip())
    items = []
    for key in sorted((k for k in props if re.fullmatch(r"model#\d+", k)), key=lambda k: int(k.split("#")[1])):
        n = key.split("#")[1]
        try:
            size = [float(props[f"{d}#{n}"]) for d in ("width", "depth", "height")]
        except (KeyError, ValueError):
            size = [float("nan")] * 3
        items.append({"index": int(n), "id": props.get(f"id#{n}", f"item{n}"), "name": props.get(f"name#{n}", ""),
                      "category": props.get(f"category#{n}", ""), "model": props[key].lstrip("/"),
                      "width": size[0], "depth": size[1], "height": size[2]})
    return items


def extract_furniture(sh3f, library: str, out: pathlib.Path) -> list[dict]:
    """The OBJ of every catalog item of one .sh3f zip (path or file object) -> out/<library>/<index>.obj;
    returns the catalog entries (plus library and file)."""
    with zipfile.ZipFile(sh3f) as z:
        items = read_catalog(z.read("PluginFurnitureCatalog.properties").decode("latin-1"))
        folder = out / library
        folder.mkdir(parents=True, exist_ok=True)
        entries = []
        for item in items:
            if not item["model"].lower().endswith(".obj"):
                continue
            dest = folder / f"{item['index']:04d}.obj"
            dest.write_bytes(z.read(item["model"]))
            entries.append({**item, "library": library, "file": f"{library}/{dest.name}"})
    return entries


def furniture_split(entry: dict) -> str:
    """Held-out categories -> furniture_test_category; else 85 / 5 / 10 % train / val / test by a
    hash of library and id (stable whatever else the catalog holds)."""
    if entry["category"] in FURNITURE_HELDOUT:
        return "furniture_test_category"
    u = int(hashlib.sha256(f"{entry['library']}/{entry['id']}".encode()).hexdigest()[:8], 16) / 2 ** 32
    return "furniture_train" if u < 0.85 else "furniture_val" if u < 0.90 else "furniture_test"


def robot_meshes(names) -> dict[str, str]:
    """pybullet_data member names -> {member: robot} for the visual meshes of ROBOT_SPLITS' robots:
    collision / VHACD / low-res copies dropped, one file per (robot, link) with .obj before .stl."""
    chosen: dict[tuple, str] = {}
    for name in sorted(names):
        parts = name.split("/")
        if len(parts) < 3 or parts[0] != "pybullet_data" or parts[1] not in ROBOT_SPLITS:
            continue
        low = name.lower()
        if not low.endswith((".obj", ".stl")) or any(w in low for w in ("collision", "vhacd", "lores")):
            continue
        key = (parts[1], pathlib.PurePosixPath(low).stem)
        if key not in chosen or (low.endswith(".obj") and not chosen[key].lower().endswith(".obj")):
            chosen[key] = name
    return {member: key[0] for key, member in chosen.items()}


def build_furniture(raw: pathlib.Path, out: pathlib.Path, progress=None) -> dict[str, int]:
    """Sample raw/furniture (catalog.json + OBJs) and raw/robots (robots.json + meshes) into
    out/<split>.h5 for FURNITURE_SPLITS and the robot splits; returns shapes per split."""
    out.mkdir(parents=True, exist_ok=True)
    catalog = json.loads((raw / "furniture" / "catalog.json").read_text())
    categories = sorted({e["category"] for e in catalog})
    sources: dict[str, list] = {s: [] for s in (*FURNITURE_SPLITS, "robots_train", "robots_val", "robots_test")}
    for e in catalog:
        sources[furniture_split(e)].append((raw / "furniture" / e["file"], categories.index(e["category"]),
                                            f"{e['library']}/{e['id']}"))
    robots = json.loads((raw / "robots" / "robots.json").read_text())
    names = sorted(ROBOT_SPLITS)
    for file, robot in sorted(robots.items()):
        sources[ROBOT_SPLITS[robot]].append((raw / "robots" / file, names.index(robot), file))
    counts = {}
    for split, files in sources.items():
        pts, nrm, labels, ids, skipped = [], [], [], [], []
        for k, (f, label, name) in enumerate(files):
            try:
                p, n = sample_mesh(f, seed=k)
            except (ValueError, FileNotFoundError) as e:
                skipped.append(str(e))
                continue
            pts.append(p), nrm.append(n), labels.append(label), ids.append(name)
            if progress is not None:
                progress.update(1)
        if skipped:
            warnings.warn(f"objects/{split}: skipped {len(skipped)} mesh(es): {'; '.join(skipped[:5])}", stacklevel=2)
        if not pts:
            raise ValueError(f"objects/{split}: no readable mesh")
        write_shapes_h5(out / f"{split}.h5", np.stack(pts), np.stack(nrm), np.asarray(labels), ids)
        counts[split] = len(pts)
    return counts


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    t[:3, 3] = rng.uniform(-1.0, 1.0, 3)
    return t


def cut_sectors(points: np.ndarray, centre: np.ndarray, axes_of: np.ndarray | None = None) -> list[np.ndarray]:
    """Row masks of the azimuth sectors (protocol step 2); the axes are those of `axes_of`
    (default: the points themselves)."""
    ref = points if axes_of is None else axes_of
    axes = np.linalg.svd(ref - ref.mean(0), full_matrices=False)[2][:2]
    uv = (points - centre) @ axes.T
    az = np.degrees(np.arctan2(uv[:, 1], uv[:, 0])) % 360.0
    starts = np.arange(0.0, 360.0, SECTOR_STEP_DEG)
    return [((az - s) % 360.0) < SECTOR_WIDTH_DEG for s in starts]


def overlap_ratio(ref: np.ndarray, src_in_ref: np.ndarray, radius: float = OVERLAP_RADIUS) -> float:
    d, _ = cKDTree(ref).query(src_in_ref, k=1, distance_upper_bound=radius)
    return float(np.mean(np.isfinite(d)))


def cut_fragment(raw: np.ndarray, pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One fragment's own pass (protocol step 3): raw sector points [n, 3] in the common frame ->
    the voxelised fragment [m, 3] in the frame `pose` moves it to."""
    keep = rng.random(len(raw)) < SCAN_KEEP
    noisy = raw[keep] + rng.normal(0.0, SCAN_NOISE, (int(keep.sum()), 3))
    return np.asarray(grid_subsample(apply_transform_np(noisy, pose), SCAN_VOXEL), np.float64)


def build_scans(pcl_root: pathlib.Path, out: pathlib.Path, progress=None) -> dict[str, int]:
    """Cut the PCL scans into fragments and write data/<scene>/cloud_bin_k.npy + metadata/*.pkl."""
    shutil.rmtree(out / "data", ignore_errors=True)  # an earlier version's fragments
    meta: dict[str, list] = {"train": [], "val": [], "3DMatch": [], "3DLoMatch": []}
    train_scenes = {}
    for si, (scene, (rel, split, centre_mode)) in enumerate(SCAN_SCENES.items()):
        xyz = read_pcd(pcl_root / rel).xyz
        xyz = np.asarray(xyz[np.isfinite(xyz).all(1)], np.float64)
        if split == "train":
            train_scenes[scene] = xyz
        cloud = np.asarray(grid_subsample(xyz.astype(np.float32), SCAN_VOXEL), np.float64)
        centre = np.zeros(3) if centre_mode == "origin" else cloud.mean(0)
        folder = out / "data" / scene
        folder.mkdir(parents=True, exist_ok=True)
        frags, poses = [], []  # fragments in the common frame (for the overlaps), their poses
        for k, mask in enumerate(cut_sectors(xyz, centre, axes_of=cloud)):
            rng = np.random.default_rng(1000 * si + k)
            pose = _random_pose(rng)
            stored = cut_fragment(xyz[mask], pose, rng)
            np.save(folder / f"cloud_bin_{k}.npy", stored.astype(np.float32))
            frags.append(apply_transform_np(stored, np.linalg.inv(pose))), poses.append(pose)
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
    meta["val"] = scan_validation.build_validation(train_scenes, out, cut_fragment, _random_pose, OVERLAP_RADIUS)
    (out / "metadata").mkdir(parents=True, exist_ok=True)
    for name, entries in meta.items():
        with open(out / "metadata" / f"{name}.pkl", "wb") as f:
            pickle.dump(entries, f)
    return {k: len(v) for k, v in meta.items()}
