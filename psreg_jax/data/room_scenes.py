"""The furnished rooms of the rendered corpus (`psreg_jax.data.rooms`): a box room with a door and
windows, Sweet Home 3D models placed against the walls, in the middle and on tables, as triangle
meshes for the depth renderer. `make_room(rng, pool, meshes)` -> (Room, layout)."""

from __future__ import annotations

import io
import json
import logging
import pathlib
import re
import zipfile

import numpy as np
import trimesh

from psreg_jax.data.debian import FURNITURE_DIR, deb_data
from psreg_jax.data.packaged import furniture_split


ROOM_FURNITURE = {"train": ("furniture_train",), "val": ("furniture_val",),
                  "test": ("furniture_test", "furniture_test_category")}
NOT_PLACED = ("Doors and windows", "Exterior", "Staircases")
SURFACE_CATEGORIES = ("Kitchen", "Living room", "Office", "Bedroom", "Miscellaneous", "Bathroom")


# ---- the furniture pool

def furniture_pool(raw: pathlib.Path, split: str, extras: dict[str, dict] | None = None) -> list[dict]:
    """Catalogue entries usable in a room of `split` (sizes in metres, `rotation` 3x3, `elevation`)."""
    catalog_file = raw / "furniture" / "catalog.json"
    if not catalog_file.is_file():
        raise FileNotFoundError(f"{catalog_file} not found: the rooms are furnished with the Sweet Home 3D "
                                f"models; run `psreg-fetch --only furniture` first")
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
