"""A 3DMatch-format corpus of rendered indoor scans: furnished rooms, hand-held depth cameras, fused
fragments (`psreg-fetch --only rooms`).

Per room (seeded by split and index, so every room rebuilds bit for bit on its own):
  1. a box room (3.5-7 x 3.5-6 x 2.4-3 m): floor, ceiling, walls with a door opening (a corridor
     behind it) and window openings (nothing behind them: no return);
  2. Sweet Home 3D models at their catalogue sizes: against the walls (some at their catalogue
     elevation, e.g. wall cabinets), free-standing in the middle of large rooms, small objects on
     tables and counters. Train rooms draw only furniture_train models, val rooms furniture_val,
     test rooms furniture_test + furniture_test_category (`ROOM_FURNITURE`);
  3. a hand-held trajectory: a loop around the room about 1 m from the walls at walking speed
     (covering the room ~1.25 times, so later fragments revisit earlier views), 1.4-1.65 m high,
     the view turning between the walls ahead, beside and behind, pitched down 5-35 degrees, with
     hand shake;
  4. depth frames from `depth_sensor.DepthSensor` (Kinect-class noise, quantisation, missing
     returns);
  5. fragments the way 3DMatch makes them: `frames_per_fragment` consecutive frames fused in the
     first frame's camera coordinates, then voxelised at 2.5 cm on its own;
  6. pairs: overlap(i, j) = fraction of fragment j's points within 3.75 cm of fragment i under the
     ground truth; train / val pairs above 0.1 (train.pkl, val.pkl); test pairs above 0.3 form
     3DMatch.pkl, 0.1-0.3 3DLoMatch.pkl, each with gt.log / gt.info / gt_overlap.log per room.
Layout (GeoTransformer's, read by `ThreeDMatchPairs` and the gt.info evaluator unchanged):
  data/{train,test}/<room>/cloud_bin_<k>.pth, metadata/{train,val,3DMatch,3DLoMatch}.pkl,
  metadata/benchmarks/{3DMatch,3DLoMatch}/<room>/{gt.log,gt.info,gt_overlap.log}.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import pickle
import shutil
import time
import zlib
from typing import Any, Iterable

import numpy as np
from scipy.spatial import cKDTree

from psreg_jax.data.benchmark_files import write_info, write_log
from psreg_jax.data.depth_sensor import DepthSensor, Renderer
from psreg_jax.data.pth import write_pth
from psreg_jax.data.room_scenes import MeshCache, furniture_pool, make_room
from psreg_jax.geometry.grid import grid_subsample

ROOMS_VERSION = 1  # bump when anything here changes what a room contains
VOXEL = 0.025
OVERLAP_RADIUS = 1.5 * VOXEL
MIN_FRAGMENT_POINTS = 2000


@dataclasses.dataclass(frozen=True)
class CorpusSpec:
    """How many rooms and how each is scanned (the defaults build in about 30 min on 2 cores)."""

    rooms: tuple[tuple[str, int], ...] = (("train", 72), ("val", 8), ("test", 16))
    fragments_per_room: int = 16
    frames_per_fragment: int = 10
    seconds_per_fragment: float = 2.5
    seed: int = 0
    min_fragment_points: int = MIN_FRAGMENT_POINTS
    sensor: DepthSensor = DepthSensor()

    def digest(self, sources: str) -> str:
        """What a room's content depends on (not the room counts: a larger corpus keeps the rooms
        of a smaller one)."""
        spec = {k: v for k, v in dataclasses.asdict(self).items() if k != "rooms"}
        text = json.dumps({"version": ROOMS_VERSION, "spec": spec, "sources": sources}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def room_names(self) -> list[tuple[str, str, int]]:
        return [(split, f"room_{split}_{k:03d}", k) for split, n in self.rooms for k in range(n)]


# ---- the hand-held trajectory

def _look_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Camera-to-world rotation: camera z forward, x right, y down; world z up."""
    f = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    down = np.cross(f, r)
    c, s = np.cos(roll), np.sin(roll)
    r, down = c * r + s * down, -s * r + c * down
    return np.stack([r, down, f], axis=1)


def _loop_point(s: float, x0: float, x1: float, y0: float, y1: float) -> tuple[np.ndarray, float]:
    """Point and heading at arc length s along the rectangle (x0..x1, y0..y1), counter-clockwise."""
    a, b = x1 - x0, y1 - y0
    s = s % (2 * (a + b))
    if s < a:
        return np.array([x0 + s, y0]), 0.0
    if s < a + b:
        return np.array([x1, y0 + s - a]), np.pi / 2
    if s < 2 * a + b:
        return np.array([x1 - (s - a - b), y1]), np.pi
    return np.array([x0, y1 - (s - 2 * a - b)]), 1.5 * np.pi


def trajectory(rng: np.random.Generator, layout: dict, num_frames: int, frame_dt: float) -> np.ndarray:
    """[num_frames, 4, 4] camera-to-world poses of one hand-held pass around the room."""
    w, d, inset = layout["width"], layout["depth"], layout["inset"]
    x0, x1, y0, y1 = inset, w - inset, inset, d - inset
    perimeter = 2 * ((x1 - x0) + (y1 - y0))
    duration = num_frames * frame_dt
    speed = float(np.clip(1.25 * perimeter / duration, 0.15, 0.6))
    s0 = rng.uniform(0, perimeter)
    height = rng.uniform(1.4, 1.65)
    period, amp, phase = rng.uniform(5.0, 10.0), rng.uniform(0.8, 1.6), rng.uniform(0, 2 * np.pi)
    pitch_period, pitch_phase = rng.uniform(4.0, 8.0), rng.uniform(0, 2 * np.pi)
    shake = np.cumsum(rng.normal(0, 0.004, (num_frames, 3)), axis=0)
    shake -= np.linspace(0, 1, num_frames)[:, None] * shake[-1]  # a bounded random walk
    heading_prev = None
    poses = np.zeros((num_frames, 4, 4))
    for k in range(num_frames):
        t = k * frame_dt
        xy, heading = _loop_point(s0 + speed * t, x0, x1, y0, y1)
        # corners: turn smoothly rather than jump
        if heading_prev is not None:
            dh = (heading - heading_prev + np.pi) % (2 * np.pi) - np.pi
            heading = heading_prev + np.clip(dh, -0.35, 0.35)
        heading_prev = heading
        yaw = heading - np.pi / 2 + amp * np.sin(2 * np.pi * t / period + phase)  # walls on the right
        pitch = -np.radians(20.0) + np.radians(15.0) * np.sin(2 * np.pi * t / pitch_period + pitch_phase)
        poses[k, :3, :3] = _look_rotation(yaw + shake[k, 0] * 2, pitch + shake[k, 1] * 2, shake[k, 2] * 2)
        poses[k, :3, 3] = [xy[0], xy[1], height + 0.02 * np.sin(2 * np.pi * t / 0.9)]
        poses[k, 3, 3] = 1.0
    return poses


# ---- fragments and pairs

def fuse_fragment(frames: Iterable[np.ndarray], poses: np.ndarray, voxel: float = VOXEL) -> np.ndarray:
    """Camera-frame points of consecutive frames [N_k, 3] with their poses [K, 4, 4] -> the fragment
    in the first frame's camera coordinates, voxelised (grid barycentres) [M, 3]."""
    to_first = np.linalg.inv(poses[0])
    merged = [p @ (to_first @ pose)[:3, :3].T + (to_first @ pose)[:3, 3] for p, pose in zip(frames, poses) if len(p)]
    if not merged:
        return np.zeros((0, 3))
    return np.asarray(grid_subsample(np.concatenate(merged), voxel), np.float64)


def overlap(ref: np.ndarray, src_in_ref: np.ndarray, radius: float = OVERLAP_RADIUS) -> float:
    d, _ = cKDTree(ref).query(src_in_ref, k=1, distance_upper_bound=radius)
    return float(np.mean(np.isfinite(d)))


def information_matrix(ref: np.ndarray, src: np.ndarray, transform: np.ndarray,
                       radius: float = OVERLAP_RADIUS) -> np.ndarray:
    """3DMatch's 6x6 gt.info matrix: sum over the source points (own frame) that have a reference
    point within `radius` under the transform of A^T A, A = [I | 2 [p]x^T], so that
    xi^T Sigma xi / Sigma_00 is the mean squared displacement for xi = [t; q_xyz]."""
    src_in_ref = src @ transform[:3, :3].T + transform[:3, 3]
    d, _ = cKDTree(ref).query(src_in_ref, k=1, distance_upper_bound=radius)
    x, y, z = src[np.isfinite(d)].T
    one, zero = np.ones_like(x), np.zeros_like(x)
    a = np.stack([np.stack([one, zero, zero, zero, 2 * z, -2 * y], -1),
                  np.stack([zero, one, zero, -2 * z, zero, 2 * x], -1),
                  np.stack([zero, zero, one, 2 * y, -2 * x, zero], -1)], axis=1)  # [N, 3, 6]
    return np.einsum("nki,nkj->ij", a, a)


def room_seed(spec: CorpusSpec, split: str, index: int) -> int:
    return zlib.crc32(f"{spec.seed}:{split}:{index}".encode())


def build_room(spec: CorpusSpec, raw: pathlib.Path, split: str, index: int, pool: list[dict],
               meshes: MeshCache) -> dict[str, Any]:
    """One room's fragments (in memory): {"fragments": [[M, 3]], "poses": [[4, 4]], "layout": ...}."""
    rng = np.random.default_rng(room_seed(spec, split, index))
    room, layout = make_room(rng, pool, meshes)
    v, f, albedo = room.mesh()
    renderer = Renderer(v, f, albedo, spec.sensor)
    frame_dt = spec.seconds_per_fragment / spec.frames_per_fragment
    poses = trajectory(rng, layout, spec.fragments_per_room * spec.frames_per_fragment, frame_dt)
    fragments, first_poses = [], []
    for k in range(spec.fragments_per_room):
        sl = slice(k * spec.frames_per_fragment, (k + 1) * spec.frames_per_fragment)
        frames = [renderer.render(p, rng) for p in poses[sl]]
        frag = fuse_fragment(frames, poses[sl])
        if len(frag) >= spec.min_fragment_points:  # a view of a bare wall from too close: dropped, as 3DMatch
            fragments.append(frag)
            first_poses.append(poses[sl][0])
    return {"fragments": fragments, "poses": first_poses, "layout": layout, "items": room.items}


def room_pairs(fragments: list[np.ndarray], poses: list[np.ndarray], min_overlap: float = 0.1) -> list[dict]:
    """Every pair i < j with overlap above min_overlap: {i, j, overlap, transform (j -> i)}."""
    pairs = []
    for i in range(len(fragments)):
        tree = cKDTree(fragments[i])
        for j in range(i + 1, len(fragments)):
            t = np.linalg.inv(poses[i]) @ poses[j]
            d, _ = tree.query(fragments[j] @ t[:3, :3].T + t[:3, 3], k=1, distance_upper_bound=OVERLAP_RADIUS)
            ov = float(np.mean(np.isfinite(d)))
            if ov > min_overlap:
                pairs.append({"i": i, "j": j, "overlap": ov, "transform": t})
    return pairs


def write_room(out: pathlib.Path, spec: CorpusSpec, split: str, name: str, room: dict, digest: str) -> dict:
    """Fragments, room.json (pairs, poses) and, for test rooms, the benchmark files. The room folder
    appears whole (written beside it, then renamed), so an interrupted build never leaves half a room."""
    sub = "test" if split == "test" else "train"
    final = out / "data" / sub / name
    tmp = final.with_name(f".{name}.partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for k, frag in enumerate(room["fragments"]):
        write_pth(tmp / f"cloud_bin_{k}.pth", frag.astype(np.float32))
    pairs = room_pairs(room["fragments"], room["poses"])
    record = {"split": split, "name": name, "digest": digest, "num_fragments": len(room["fragments"]),
              "points": [len(f) for f in room["fragments"]], "layout": room["layout"], "items": room["items"],
              "poses": [p.tolist() for p in room["poses"]],
              "pairs": [{**p, "transform": p["transform"].tolist()} for p in pairs]}
    if split == "test":
        for bench, lo, hi in (("3DMatch", 0.3, 1.01), ("3DLoMatch", 0.1, 0.3)):
            sel = [p for p in pairs if lo < p["overlap"] <= hi]
            record[f"info_{bench}"] = [information_matrix(room["fragments"][p["i"]], room["fragments"][p["j"]],
                                                          p["transform"]).tolist() for p in sel]
    (tmp / "room.json").write_text(json.dumps(record))
    shutil.rmtree(final, ignore_errors=True)
    tmp.rename(final)
    return record


def read_room(out: pathlib.Path, split: str, name: str, digest: str) -> dict | None:
    """A finished room's record, or None when it is missing or was built under another digest."""
    path = out / "data" / ("test" if split == "test" else "train") / name / "room.json"
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except ValueError:
        return None
    return record if record.get("digest") == digest else None


def write_metadata(out: pathlib.Path, records: list[dict]) -> dict[str, int]:
    """metadata/*.pkl (GeoTransformer layout) and the test rooms' benchmark folders."""
    meta: dict[str, list] = {"train": [], "val": [], "3DMatch": [], "3DLoMatch": []}
    bench_root = out / "metadata" / "benchmarks"
    shutil.rmtree(bench_root, ignore_errors=True)
    for rec in records:
        name, split = rec["name"], rec["split"]
        for p in rec["pairs"]:
            t = np.asarray(p["transform"])
            entry = {"pcd0": f"{name}/cloud_bin_{p['i']}.pth", "pcd1": f"{name}/cloud_bin_{p['j']}.pth",
                     "frag_id0": p["i"], "frag_id1": p["j"], "scene_name": name, "overlap": p["overlap"],
                     "rotation": t[:3, :3], "translation": t[:3, 3]}
            if split != "test":
                meta[split].append(entry)
            elif p["overlap"] > 0.3:
                meta["3DMatch"].append(entry)
            else:
                meta["3DLoMatch"].append(entry)
        if split == "test":
            n = rec["num_fragments"]
            for bench, lo, hi in (("3DMatch", 0.3, 1.01), ("3DLoMatch", 0.1, 0.3)):
                sel = [p for p in rec["pairs"] if lo < p["overlap"] <= hi]
                folder = bench_root / bench / name
                folder.mkdir(parents=True, exist_ok=True)
                write_log(folder / "gt.log", [(p["i"], p["j"], n, np.asarray(p["transform"])) for p in sel])
                write_info(folder / "gt.info", [(p["i"], p["j"], n, np.asarray(m))
                                                for p, m in zip(sel, rec[f"info_{bench}"])])
                (folder / "gt_overlap.log").write_text("".join(f"{p['i']} {p['j']} {p['overlap']:.6f}\n" for p in sel))
    (out / "metadata").mkdir(parents=True, exist_ok=True)
    for split, entries in meta.items():
        with open(out / "metadata" / f"{split}.pkl", "wb") as f:
            pickle.dump(entries, f)
    return {k: len(v) for k, v in meta.items()}


def build_rooms(raw: pathlib.Path, out: pathlib.Path, spec: CorpusSpec = CorpusSpec(), sources: str = "",
                extras: dict[str, dict] | None = None, progress=None) -> dict[str, Any]:
    """Build (or finish building) the corpus under `out`; rooms already built under the same
    digest are kept. Returns the counts written to out/build.json."""
    digest = spec.digest(sources)
    pools = {s: furniture_pool(raw, s, extras) for s, _ in spec.rooms}
    meshes = MeshCache(raw)
    records, built, start = [], 0, time.time()
    names = spec.room_names()
    wanted = {n for _, n, _ in names}
    for sub in ("train", "test"):  # rooms of a previous, larger spec
        for stale in sorted((out / "data" / sub).glob("room_*")) if (out / "data" / sub).is_dir() else []:
            if stale.name not in wanted:
                shutil.rmtree(stale)
    for split, name, index in names:
        rec = read_room(out, split, name, digest)
        if rec is None:
            rec = write_room(out, spec, split, name, build_room(spec, raw, split, index, pools[split], meshes), digest)
            built += 1
        records.append(rec)
        if progress is not None:
            progress.update(1)
    counts = write_metadata(out, records)
    summary = {"version": ROOMS_VERSION, "digest": digest, "rooms": dict(spec.rooms),
               "fragments": sum(r["num_fragments"] for r in records), "pairs": counts,
               "points_median": float(np.median([p for r in records for p in r["points"]])),
               "built_now": built, "minutes_now": round((time.time() - start) / 60, 1)}
    (out / "build.json").write_text(json.dumps(summary, indent=1))
    return summary
