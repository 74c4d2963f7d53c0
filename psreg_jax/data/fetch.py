"""Fetch the packaged real data and build its datasets: `psreg-fetch`.

  objects: CGAL's libcgal-demo meshes (Debian .deb, unpacked, not installed) and pybullet's
           random_urdfs (PyPI wheel, only the data is used) -> <cache>/objects/<split>.h5
  scans:   python3-pcl's example clouds (Debian .deb) -> <cache>/scans/{data,metadata}
  furniture: Sweet Home 3D's 820 CAD furniture models (Debian sweethome3d-furniture, 120 MB) and
           pybullet's robot-link meshes (the same wheel) -> <cache>/objects/{furniture,robots}_*.h5
  rooms:   rendered indoor scans in the 3DMatch layout, furnished with those models
           (psreg_jax/data/rooms.py, room_scenes.py) -> <cache>/rooms/{data,metadata}; resumes where it stopped

Package versions are pinned and every unpacked file is checked against a pinned digest, so an
update upstream cannot silently change the benchmark. Re-running is a no-op once a part is built.
Offline: put the package files in <cache>/downloads/ (names printed on failure) and re-run.
"""

from __future__ import annotations

import hashlib
import io
import json
import pathlib
import subprocess
import sys
import tarfile
import urllib.request
import zipfile

from tqdm.auto import tqdm

from psreg_jax.data import packaged, room_scenes, rooms
from psreg_jax.data.debian import DebianPackageError, FURNITURE_DIR, deb_data
from psreg_jax.runtime.cache_dir import default_cache_dir

DEBIAN = "http://deb.debian.org/debian/pool/main"
CGAL_DEB = ("libcgal-demo_5.5.1-2_all.deb", f"{DEBIAN}/c/cgal/libcgal-demo_5.5.1-2_all.deb",
            "78b09b23d4d6d1bf15552a1060b419ab3fc09918486462faed197e5fc6ac3735")
PCL_DEB = ("python3-pcl_0.3.0~rc1+dfsg-14+b2_amd64.deb",
           f"{DEBIAN}/p/python-pcl/python3-pcl_0.3.0~rc1+dfsg-14+b2_amd64.deb",
           "64de9bb742996e7c8a55c0cb22422dacbf69c003894cc98d33f601c4e486667e")
FURNITURE_DEB = ("sweethome3d-furniture_1.8-1_all.deb",
                 f"{DEBIAN}/s/sweethome3d-furniture/sweethome3d-furniture_1.8-1_all.deb",
                 "3ccb90c63f9525e887a767b9cd5c8b6933b8b6b2973a615a5359ee68a2118668")
PYBULLET = "pybullet==3.2.7"
PCL_EXAMPLES = "usr/share/doc/python3-pcl/examples/"
# digest over the sorted (name, sha256) of the files each source contributes (see `_tree_digest`)
PINNED = {
    "cgal": "384c0d32f3e473de4b02e4907addd0f7ce1cf94ee8b2919b88f8b2f130504a0f",
    "pybullet": "47c1ea601ee74e3c46bcb2ddeaa13d601141e30523c80ddfcfc99732c02790ee",
    "pcl": "2400190a906a43aa26af9c2efc130b808aed32fa5335d68d306eb67ec3ed33e5",
    "cgal_points": "ad703c91ca43d8c11c12e5cc971e2bc80c5ca2c3e03f4596ac5756aee4f1a310",
    "furniture": "03315875953c561f770acb9a51f910362619b17c275cd088b60e456d99076e6f",
    "robots": "e17dc2fe951381f02b337453d0532d7d8f2faaa13986704ff2007a371506eeba",
}
PARTS = ("objects", "scans", "furniture", "rooms")
BUILD_VERSION = 2  # bump when packaged.py's sampling or cutting protocol changes


class FetchError(RuntimeError):
    """A package that could not be obtained (message says how to provide it by hand)."""


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _tree_digest(folder: pathlib.Path) -> str:
    h = hashlib.sha256()
    for f in sorted(p for p in folder.rglob("*") if p.is_file() and not p.name.startswith(".")):
        h.update(f"{f.relative_to(folder).as_posix()}:{_sha256(f.read_bytes())}\n".encode())
    return h.hexdigest()


def _download(name: str, url: str, sha256: str, downloads: pathlib.Path) -> pathlib.Path:
    path = downloads / name
    if not path.is_file():
        downloads.mkdir(parents=True, exist_ok=True)
        try:
            with urllib.request.urlopen(url, timeout=60) as r, open(path.with_suffix(".part"), "wb") as f:
                total = int(r.headers.get("content-length") or 0)
                with tqdm(total=total, unit="B", unit_scale=True, desc=name, leave=False) as bar:
                    while chunk := r.read(1 << 20):
                        f.write(chunk)
                        bar.update(len(chunk))
            path.with_suffix(".part").rename(path)
        except OSError as e:
            path.with_suffix(".part").unlink(missing_ok=True)
            raise FetchError(f"cannot download {url} ({e}); download it by hand to {path} and re-run") from None
    if _sha256(path.read_bytes()) != sha256:
        raise FetchError(f"{path}: checksum mismatch (expected sha256 {sha256}); delete it and re-run")
    return path


def _deb_data(deb: pathlib.Path) -> tarfile.TarFile:
    """The data.tar.* member of a downloaded Debian package (FetchError if it is not one)."""
    try:
        return deb_data(deb)
    except DebianPackageError as e:
        raise FetchError(str(e)) from None


def _pybullet_wheel(downloads: pathlib.Path) -> pathlib.Path:
    found = sorted(downloads.glob("pybullet-3.2.7-*.whl"))
    if found:
        return found[0]
    downloads.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:", PYBULLET, "-d", str(downloads)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    found = sorted(downloads.glob("pybullet-3.2.7-*.whl"))
    if res.returncode != 0 or not found:
        raise FetchError(f"cannot download {PYBULLET} with pip ({res.stderr.strip().splitlines()[-1:] or 'no wheel'}); "
                         f"put a pybullet-3.2.7 wheel in {downloads} and re-run")
    return found[0]


def _check(name: str, folder: pathlib.Path) -> None:
    got = _tree_digest(folder)
    if PINNED[name] != got:
        raise FetchError(f"{name}: unpacked files differ from the pinned version (digest {got}); "
                         f"delete {folder} and re-run")


def fetch_objects(cache: pathlib.Path) -> pathlib.Path:
    raw = cache / "raw"
    downloads = cache / "downloads"
    cgal = raw / "cgal"
    if not (cgal / ".done").is_file():
        deb = _download(*CGAL_DEB, downloads)
        data_tgz = _deb_data(deb).extractfile("./usr/share/doc/libcgal-dev/data.tar.gz").read()
        cgal.mkdir(parents=True, exist_ok=True)
        with tarfile.open(fileobj=io.BytesIO(data_tgz), mode="r:gz") as tar:
            for name in packaged.CGAL_OBJECTS:
                (cgal / name).write_bytes(tar.extractfile(f"data/meshes/{name}").read())
        _check("cgal", cgal)
        (cgal / ".done").touch()
    points = raw / "cgal_points"  # two real partial scans of one figurine (no ground truth): examples
    if not (points / ".done").is_file():
        deb = _download(*CGAL_DEB, downloads)
        data_tgz = _deb_data(deb).extractfile("./usr/share/doc/libcgal-dev/data.tar.gz").read()
        points.mkdir(parents=True, exist_ok=True)
        with tarfile.open(fileobj=io.BytesIO(data_tgz), mode="r:gz") as tar:
            for name in ("hippo1.ply", "hippo2.ply"):
                (points / name).write_bytes(tar.extractfile(f"data/points_3/{name}").read())
        _check("cgal_points", points)
        (points / ".done").touch()
    pyb = raw / "pybullet"
    if not (pyb / ".done").is_file():
        wheel = _pybullet_wheel(downloads)
        pyb.mkdir(parents=True, exist_ok=True)
        with zipfile.ZipFile(wheel) as z:
            for i in range(1000):
                member = f"pybullet_data/random_urdfs/{i:03d}/{i:03d}.obj"
                (pyb / f"{i:03d}.obj").write_bytes(z.read(member))
        _check("pybullet", pyb)
        (pyb / ".done").touch()
    out = cache / "objects"
    stamp = out / "build.json"
    if not (stamp.is_file() and json.loads(stamp.read_text()).get("version") == BUILD_VERSION):
        total = 1000 + len(packaged.CGAL_OBJECTS)
        with tqdm(total=total, desc="sampling meshes", unit="mesh") as bar:
            counts = packaged.build_objects(raw, out, progress=bar)
        stamp.write_text(json.dumps({"version": BUILD_VERSION, "shapes": counts}, indent=1))
    return out


def fetch_scans(cache: pathlib.Path) -> pathlib.Path:
    pcl = cache / "raw" / "pcl"
    if not (pcl / ".done").is_file():
        deb = _download(*PCL_DEB, cache / "downloads")
        with _deb_data(deb) as tar:
            for m in tar.getmembers():
                name = m.name.removeprefix("./")
                if m.isfile() and name.startswith(PCL_EXAMPLES) and name.endswith(".pcd"):
                    dest = pcl / name[len(PCL_EXAMPLES):]
                    dest.parent.mkdir(parents=True, exist_ok=True)
                    dest.write_bytes(tar.extractfile(m).read())
        _check("pcl", pcl)
        (pcl / ".done").touch()
    out = cache / "scans"
    stamp = out / "build.json"
    if not (stamp.is_file() and json.loads(stamp.read_text()).get("version") == packaged.SCANS_VERSION):
        with tqdm(total=len(packaged.SCAN_SCENES), desc="cutting scans", unit="scene") as bar:
            counts = packaged.build_scans(pcl, out, progress=bar)
        stamp.write_text(json.dumps({"version": packaged.SCANS_VERSION, "pairs": counts}, indent=1))
    return out


def unpack_furniture(deb: pathlib.Path, folder: pathlib.Path) -> int:
    """Every catalog item's OBJ of the sweethome3d-furniture .deb -> folder/<library>/<index>.obj and
    folder/catalog.json (id, name, category, real size in cm, library, file); returns the count."""
    entries = []
    with _deb_data(deb) as tar:
        for m in tar.getmembers():
            name = m.name.removeprefix("./")
            if m.isfile() and name.startswith(FURNITURE_DIR) and name.endswith(".sh3f"):
                library = pathlib.PurePosixPath(name).stem
                entries += packaged.extract_furniture(io.BytesIO(tar.extractfile(m).read()), library, folder)
    if not entries:
        raise FetchError(f"{deb}: no furniture catalogs under {FURNITURE_DIR}")
    (folder / "catalog.json").write_text(json.dumps(entries, indent=0, sort_keys=True))
    return len(entries)


def unpack_robots(wheel: pathlib.Path, folder: pathlib.Path) -> int:
    """pybullet's robot visual meshes -> folder/<robot>/<file> and folder/robots.json (file -> robot)."""
    with zipfile.ZipFile(wheel) as z:
        chosen = packaged.robot_meshes(z.namelist())
        files = {}
        for member, robot in chosen.items():
            rel = f"{robot}/" + "_".join(member.split("/")[2:])
            dest = folder / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_bytes(z.read(member))
            files[rel] = robot
    (folder / "robots.json").write_text(json.dumps(files, indent=0, sort_keys=True))
    return len(files)


def _furniture_raw(cache: pathlib.Path) -> pathlib.Path:
    """The unpacked furniture models (raw/furniture/catalog.json + OBJs); returns the package file."""
    furniture = cache / "raw" / "furniture"
    deb = _download(*FURNITURE_DEB, cache / "downloads")
    if not (furniture / ".done").is_file():
        furniture.mkdir(parents=True, exist_ok=True)
        unpack_furniture(deb, furniture)
        _check("furniture", furniture)
        (furniture / ".done").touch()
    return deb


def fetch_furniture(cache: pathlib.Path) -> pathlib.Path:
    raw = cache / "raw"
    furniture, robots = raw / "furniture", raw / "robots"
    _furniture_raw(cache)
    if not (robots / ".done").is_file():
        robots.mkdir(parents=True, exist_ok=True)
        unpack_robots(_pybullet_wheel(cache / "downloads"), robots)
        _check("robots", robots)
        (robots / ".done").touch()
    out = cache / "objects"
    stamp = out / "furniture_build.json"
    if not (stamp.is_file() and json.loads(stamp.read_text()).get("version") == BUILD_VERSION):
        total = len(json.loads((furniture / "catalog.json").read_text())) + \
            len(json.loads((robots / "robots.json").read_text()))
        with tqdm(total=total, desc="sampling furniture and robots", unit="mesh") as bar:
            counts = packaged.build_furniture(raw, out, progress=bar)
        stamp.write_text(json.dumps({"version": BUILD_VERSION, "shapes": counts}, indent=1))
    return out


def fetch_rooms(cache: pathlib.Path, spec=None) -> pathlib.Path:
    """Render the rooms corpus (about 30 min for the default size on 2 cores); an interrupted build
    keeps its finished rooms and goes on from the next one."""
    spec = spec or rooms.CorpusSpec()
    deb = _furniture_raw(cache)
    out = cache / "rooms"
    out.mkdir(parents=True, exist_ok=True)
    sources = f"{PINNED['furniture']}:{FURNITURE_DEB[2]}"
    extras = room_scenes.catalog_extras(deb)
    total = sum(n for _, n in spec.rooms)
    with tqdm(total=total, desc="rendering rooms", unit="room") as bar:
        rooms.build_rooms(cache / "raw", out, spec, sources=sources, extras=extras, progress=bar)
    return out


def fetch(cache_dir: str | pathlib.Path | None = None, only: str | None = None) -> dict[str, pathlib.Path]:
    """Fetch and build; returns {part: folder} for what was asked (only: one of PARTS; None: all)."""
    cache = pathlib.Path(cache_dir) if cache_dir else default_cache_dir()
    cache.mkdir(parents=True, exist_ok=True)
    out = {}
    if only in (None, "objects"):
        out["objects"] = fetch_objects(cache)
    if only in (None, "scans"):
        out["scans"] = fetch_scans(cache)
    if only in (None, "furniture"):
        out["furniture"] = fetch_furniture(cache)
    if only == "rooms":  # not part of a plain fetch: it renders for about half an hour
        out["rooms"] = fetch_rooms(cache)
    return out

