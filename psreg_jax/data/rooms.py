"""A 3DMatch-format corpus of rendered indoor scans: furnished rooms, hand-held depth cameras, fused
fragments (`python -m psreg_jax.data.fetch --only rooms`).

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
import zlib
from typing import Any, Iterable

import numpy as np
from scipy.spatial import cKDTree

from psreg_jax.data.benchmark_files import write_info, write_log
from psreg_jax.data.depth_sensor import DepthSensor, Renderer
from psreg_jax.data.pth import write_pth
from psreg_jax.geometry.grid import grid_subsample

ROOMS_VERSION = 1  # bump when anything here changes what a room contains
ROOM_FURNITURE = {"train": ("furniture_train",), "val": ("furniture_val",),
                  "test": ("furniture_test", "furniture_test_category")}
NOT_PLACED = ("Doors and windows", "Exterior", "Staircases")
SURFACE_CATEGORIES = ("Kitchen", "Living room", "Office", "Bedroom", "Miscellaneous", "Bathroom")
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


# ---- the furniture pool

def furniture_pool(raw: pathlib.Path, split: str, extras: dict[str, dict] | None = None) -> list[dict]:
    """Catalogue entries usable in a room of `split` (sizes in metres, `rotation` 3x3, `elevation`)."""
    from psreg_jax.data.packaged import furniture_split

    catalog_file = raw / "furniture" / "catalog.json"
    if not catalog_file.is_file():
        raise FileNotFoundError(f"{catalog_file} not found: the rooms are furnished with the Sweet Home 3D "
                                f"models; run `python -m psreg_jax.data.fetch --only furniture` first")
    allowed = ROOM_FURNITURE[split]
    pool = []
    for e in json.loads(catalog_file.read_text()):
        size = np.array([e["width"], e["depth"], e["height"]], np.float64) / 100.0
        if e["category"] in NOT_PLACED or furniture_split(e) not in allowed or not np.all(np.isfinite(size)) \
                or size.min() <= 0:
            continue
        extra = (extras or {}).get(f"{e['library']}#{e['index']}", {})
        pool.append({**e, "size": size, "rotation": np.asarray(extra.get("rotation", np.eye(3)), np.float64),
                     "elevation": float(extra.get("elevation", 0.0)) / 100.0})
    if not pool:
        raise ValueError(f"no furniture of {allowed} in {catalog_file}")
    return pool


def catalog_extras(deb: pathlib.Path) -> dict[str, dict]:
    """modelRotation (row-major 3x3) and elevation (cm) of catalogue items, by "library#index", read
    from the sweethome3d-furniture package (catalog.json does not keep them)."""
    import io
    import re
    import zipfile

    from psreg_jax.data.debian import FURNITURE_DIR, deb_data

    out: dict[str, dict] = {}
    with deb_data(deb) as tar:
        for m in tar.getmembers():
            name = m.name.removeprefix("./")
            if not (m.isfile() and name.startswith(FURNITURE_DIR) and name.endswith(".sh3f")):
                continue
            library = pathlib.PurePosixPath(name).stem
            with zipfile.ZipFile(io.BytesIO(tar.extractfile(m).read())) as z:
                text = z.read("PluginFurnitureCatalog.properties").decode("latin-1")
            for line in text.splitlines():
                hit = re.fullmatch(r"\s*(modelRotation|elevation)#(\d+)\s*=\s*(.+)", line)
                if not hit:
                    continue
                entry = out.setdefault(f"{library}#{int(hit.group(2))}", {})
                values = [float(v) for v in hit.group(3).split()]
                if hit.group(1) == "modelRotation" and len(values) == 9:
                    entry["rotation"] = np.array(values).reshape(3, 3).tolist()
                elif hit.group(1) == "elevation" and values:
                    entry["elevation"] = values[0]
    return out


class MeshCache:
    """Furniture meshes in the room frame (z up), at their catalogue size, footprint centred on the
    origin, standing on z = 0: `get(item)` -> (vertices [V, 3], triangles [T, 3])."""

    def __init__(self, raw: pathlib.Path, max_items: int = 64):
        self.raw, self.max_items, self._cache = raw, max_items, {}

    def get(self, item: dict) -> tuple[np.ndarray, np.ndarray]:
        key = item["file"]
        if key not in self._cache:
            if len(self._cache) >= self.max_items:
                self._cache.pop(next(iter(self._cache)))
            self._cache[key] = self._load(item)
        return self._cache[key]

    def _load(self, item: dict) -> tuple[np.ndarray, np.ndarray]:
        import logging

        import trimesh

        logging.getLogger("trimesh").setLevel(logging.ERROR)
        path = self.raw / "furniture" / item["file"]
        try:
            mesh = trimesh.load(str(path), force="mesh", process=False)
        except Exception as e:  # noqa: BLE001 - trimesh raises many types for broken files
            raise ValueError(f"{path}: unreadable mesh ({e})") from None
        v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
        if len(f) == 0 or not np.isfinite(v).all():
            raise ValueError(f"{path}: empty or non-finite mesh")
        v = v @ item["rotation"].T  # Sweet Home 3D: x width, y up, z depth
        lo, hi = v.min(0), v.max(0)
        extent = np.maximum(hi - lo, 1e-9)
        width, depth, height = item["size"]
        v = (v - (lo + hi) / 2) / extent * np.array([width, height, depth])
        v = np.stack([v[:, 0], -v[:, 2], v[:, 1] + height / 2], axis=1)  # -> x width, y depth, z up
        return v, f


# ---- room geometry

def _quad(p0, u, v) -> tuple[np.ndarray, np.ndarray]:
    """A rectangle p0 + [0,1] u + [0,1] v as two triangles."""
    p0, u, v = (np.asarray(a, np.float64) for a in (p0, u, v))
    return np.stack([p0, p0 + u, p0 + u + v, p0 + v]), np.array([[0, 1, 2], [0, 2, 3]])


def _box(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return corners, faces


def _wall_with_openings(length: float, height: float, openings: list[tuple[float, float, float, float]]):
    """A wall in its own 2D frame (s along, h up) as rectangles [(s0, s1, h0, h1)] around openings
    (s0, s1, h0, h1)."""
    cuts = sorted({0.0, length, *[o[0] for o in openings], *[o[1] for o in openings]})
    rects = []
    for s0, s1 in zip(cuts[:-1], cuts[1:]):
        mid = (s0 + s1) / 2
        holes = sorted((o[2], o[3]) for o in openings if o[0] <= mid <= o[1])
        h = 0.0
        for h0, h1 in holes:
            if h0 > h:
                rects.append((s0, s1, h, h0))
            h = max(h, h1)
        if h < height:
            rects.append((s0, s1, h, height))
    return rects


class Room:
    """A furnished room: triangles with per-triangle albedo, the camera loop, the placed items."""

    def __init__(self):
        self.vertices: list[np.ndarray] = []
        self.triangles: list[np.ndarray] = []
        self.albedo: list[np.ndarray] = []
        self._count = 0
        self.items: list[dict] = []

    def add(self, v: np.ndarray, f: np.ndarray, albedo: float) -> None:
        self.vertices.append(np.asarray(v, np.float64))
        self.triangles.append(np.asarray(f, np.int64) + self._count)
        self.albedo.append(np.full(len(f), albedo))
        self._count += len(v)

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.concatenate(self.vertices), np.concatenate(self.triangles), np.concatenate(self.albedo)


def _shell(room: Room, rng: np.random.Generator, w: float, d: float, h: float) -> tuple[int, float]:
    """Floor, ceiling and walls with openings; returns (door wall, door centre along it)."""
    room.add(*_quad((0, 0, 0), (w, 0, 0), (0, d, 0)), albedo=rng.uniform(0.15, 0.7))
    room.add(*_quad((0, 0, h), (0, d, 0), (w, 0, 0)), albedo=rng.uniform(0.6, 0.9))
    wall_albedo = rng.uniform(0.35, 0.9)
    # walls: (origin, direction along, length); the room's interior is on their left
    walls = [((0, 0, 0), (1, 0, 0), w), ((w, 0, 0), (0, 1, 0), d), ((w, d, 0), (-1, 0, 0), w), ((0, d, 0), (0, -1, 0), d)]
    door_wall = int(rng.integers(4))
    length = walls[door_wall][2]
    door_s = float(rng.uniform(0.7, length - 0.7))
    window_walls = rng.choice([k for k in range(4) if k != door_wall], size=int(rng.integers(1, 3)), replace=False)
    for k, (o, u, length) in enumerate(walls):
        openings = []
        if k == door_wall:
            openings.append((door_s - 0.45, door_s + 0.45, 0.0, 2.1))
        if k in window_walls:
            for _ in range(int(rng.integers(1, 3))):
                s = float(rng.uniform(0.8, length - 0.8))
                ww = float(rng.uniform(0.6, 1.4)) / 2
                if all(s + ww < a - 0.1 or s - ww > b + 0.1 for a, b, *_ in openings):
                    openings.append((s - ww, s + ww, float(rng.uniform(0.8, 1.0)), float(min(h - 0.2, rng.uniform(1.9, 2.2)))))
        o, u = np.asarray(o, float), np.asarray(u, float)
        for s0, s1, h0, h1 in _wall_with_openings(length, h, openings):
            room.add(*_quad(o + u * s0 + (0, 0, h0), u * (s1 - s0), (0, 0, h1 - h0)), albedo=wall_albedo)
    # a corridor behind the door: its floor, far wall and side walls
    o, u, _ = walls[door_wall]
    o, u = np.asarray(o, float), np.asarray(u, float)
    out = np.array([u[1], -u[0], 0.0])  # the outward normal of this wall
    centre = o + u * door_s
    lo = np.minimum(centre - u * 1.5 + out * 0.05, centre + u * 1.5 + out * 1.6) + (0, 0, -0.01)
    hi = np.maximum(centre - u * 1.5 + out * 0.05, centre + u * 1.5 + out * 1.6) + (0, 0, h)
    v, f = _box(lo, hi)
    room.add(v, f[:, ::-1], albedo=rng.uniform(0.3, 0.8))  # seen from inside
    return door_wall, door_s


def _overlaps(box, boxes, margin=0.05) -> bool:
    x0, x1, y0, y1 = box
    return any(x0 < b[1] + margin and b[0] < x1 + margin and y0 < b[3] + margin and b[2] < y1 + margin for b in boxes)


def _place(room: Room, meshes: MeshCache, item: dict, centre_xy, yaw: float, z: float, albedo: float) -> None:
    v, f = meshes.get(item)
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    room.add(v @ rot.T + np.array([centre_xy[0], centre_xy[1], z]), f, albedo)
    room.items.append({"file": item["file"], "category": item["category"], "centre": [float(centre_xy[0]), float(centre_xy[1]), z],
                       "yaw": yaw, "size": item["size"].tolist()})


def _albedo(rng: np.random.Generator) -> float:
    return float(rng.uniform(0.05, 0.2) if rng.random() < 0.2 else rng.uniform(0.2, 0.9))


def make_room(rng: np.random.Generator, pool: list[dict], meshes: MeshCache) -> tuple[Room, dict]:
    """A furnished room and its layout (dimensions, the camera loop's inset)."""
    w, d, h = float(rng.uniform(3.5, 7.0)), float(rng.uniform(3.5, 6.0)), float(rng.uniform(2.4, 3.0))
    room = Room()
    door_wall, door_s = _shell(room, rng, w, d, h)
    inset = min(1.1, 0.3 * min(w, d))
    boxes: list[tuple] = []
    # keep the door passage clear
    door_xy = [(door_s, 0.0), (w, door_s), (w - door_s, d), (0.0, d - door_s)][door_wall]
    boxes.append((door_xy[0] - 0.6, door_xy[0] + 0.6, door_xy[1] - 0.9, door_xy[1] + 0.9))
    surfaces = []
    wall_target, placed, tries = int(rng.integers(6, 12)), 0, 0
    while placed < wall_target and tries < 200:
        tries += 1
        item = pool[int(rng.integers(len(pool)))]
        iw, idp, ih = item["size"]
        if ih > h - 0.05 or idp > inset - 0.3 or iw > 0.6 * min(w, d):
            continue
        k = int(rng.integers(4))
        length = (w, d, w, d)[k]
        s = float(rng.uniform(iw / 2 + 0.02, length - iw / 2 - 0.02)) if length > iw + 0.04 else None
        if s is None:
            continue
        off = idp / 2 + 0.02
        cx, cy = [(s, off), (w - off, s), (w - s, d - off), (off, d - s)][k]
        ex, ey = (iw / 2, idp / 2) if k % 2 == 0 else (idp / 2, iw / 2)
        box = (cx - ex, cx + ex, cy - ey, cy + ey)
        z = item["elevation"] if item["elevation"] + ih <= h else 0.0
        if z == 0.0 and _overlaps(box, boxes):
            continue
        yaw = (k * np.pi / 2) + np.pi  # the model's front (-y after the axis change) faces the room
        try:
            _place(room, meshes, item, (cx, cy), float(yaw), float(z), _albedo(rng))
        except ValueError:
            continue
        if z == 0.0:
            boxes.append(box)
            surfaces.append((item, (cx, cy), ex, ey, ih))
        placed += 1
    # free-standing items inside the camera loop, when the room leaves space there
    zone = (inset + 0.5, w - inset - 0.5, inset + 0.5, d - inset - 0.5)
    if zone[1] - zone[0] > 0.6 and zone[3] - zone[2] > 0.6:
        for _ in range(int(rng.integers(1, 4)) * 10):
            if sum(1 for it in room.items if it.get("free")) >= 3:
                break
            item = pool[int(rng.integers(len(pool)))]
            iw, idp, ih = item["size"]
            r = float(np.hypot(iw, idp)) / 2
            if ih > h - 0.05 or 2 * r > min(zone[1] - zone[0], zone[3] - zone[2]):
                continue
            cx, cy = rng.uniform(zone[0] + r, zone[1] - r), rng.uniform(zone[2] + r, zone[3] - r)
            box = (cx - r, cx + r, cy - r, cy + r)
            if _overlaps(box, boxes):
                continue
            try:
                _place(room, meshes, item, (cx, cy), float(rng.uniform(0, 2 * np.pi)), 0.0, _albedo(rng))
            except ValueError:
                continue
            room.items[-1]["free"] = True
            boxes.append(box)
            surfaces.append((item, (cx, cy), r / np.sqrt(2), r / np.sqrt(2), ih))
    # small objects on tables, counters, desks
    for item, (cx, cy), ex, ey, top in surfaces:
        if item["category"] not in SURFACE_CATEGORIES or not (0.4 <= top <= 1.2) or min(ex, ey) < 0.2:
            continue
        on_top = []
        for _ in range(int(rng.integers(0, 4)) * 6):
            if len(on_top) >= 3:
                break
            small = pool[int(rng.integers(len(pool)))]
            sw, sd, sh = small["size"]
            r = float(np.hypot(sw, sd)) / 2
            if sh > 0.45 or r > 0.8 * min(ex, ey) or top + sh > h - 0.05:
                continue
            px, py = rng.uniform(cx - ex + r, cx + ex - r), rng.uniform(cy - ey + r, cy + ey - r)
            box = (px - r, px + r, py - r, py + r)
            if _overlaps(box, on_top, margin=0.01):
                continue
            try:
                _place(room, meshes, small, (px, py), float(rng.uniform(0, 2 * np.pi)), float(top), _albedo(rng))
            except ValueError:
                continue
            on_top.append(box)
    layout = {"width": w, "depth": d, "height": h, "inset": inset, "door_wall": door_wall, "door_s": door_s}
    return room, layout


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
    import time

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
