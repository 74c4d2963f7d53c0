"""The packaged real data: fetch (network: skipped with the reason when offline), build, load."""

import os
import pathlib

import numpy as np
import pytest

from psreg_jax.cli.fetch import main as fetch_main
from psreg_jax.data import fetch as fetch_mod
from psreg_jax.data.packaged import OVERLAP_RADIUS, SCAN_VOXEL, packaged_objects
from psreg_jax.data.threedmatch import ThreeDMatchPairs


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = pathlib.Path(os.environ["PSREG_CACHE"]) if os.environ.get("PSREG_CACHE") else tmp_path_factory.mktemp("cache")
    try:  # the furniture part (a 120 MB package) is tested on generated files below
        fetch_mod.fetch(root, only="objects"), fetch_mod.fetch(root, only="scans")
    except fetch_mod.FetchError as e:
        if "cannot download" in str(e):
            pytest.skip(f"packaged data not reachable (offline?): {e}")
        raise
    return root


def test_fetch_is_idempotent_and_pinned(cache, capsys):
    stamp = (cache / "objects" / "build.json").stat().st_mtime_ns
    assert fetch_main(["--cache-dir", str(cache), "--only", "objects"]) == 0
    assert fetch_main(["--cache-dir", str(cache), "--only", "scans"]) == 0
    assert (cache / "objects" / "build.json").stat().st_mtime_ns == stamp  # nothing rebuilt
    assert '"train": 799' in capsys.readouterr().out  # one pybullet mesh has NaN vertices
    for name, folder in (("cgal", "raw/cgal"), ("cgal_points", "raw/cgal_points"), ("pybullet", "raw/pybullet"),
                         ("pcl", "raw/pcl")):
        fetch_mod._check(name, cache / folder)  # raises on any changed file


def test_objects_follow_the_split_and_protocol(cache):
    sizes = {s: len(packaged_objects(cache / "objects", s)) for s in ("train", "val", "test", "test_cgal")}
    assert sizes["val"] == 100 and sizes["test"] == 100 and sizes["train"] >= 799 and sizes["test_cgal"] == 38
    test = packaged_objects(cache / "objects", "test_cgal")
    a, b = test[0], test[0]
    np.testing.assert_array_equal(a["src_points"], b["src_points"])
    assert a["ref_points"].shape == (717, 3) and a["scene"] == "ALSTOM_TEST4"
    assert np.linalg.norm(test.points[0], axis=1).max() == pytest.approx(1.0, abs=1e-5)


def test_scan_fragments_and_overlaps(cache):
    from scipy.spatial import cKDTree

    for split, lo, hi in (("train", 0.1, 1.0), ("3DMatch", 0.3, 1.0), ("3DLoMatch", 0.1, 0.3)):
        ds = ThreeDMatchPairs(cache / "scans", split)
        assert len(ds) > 0 and not ds.missing_fragments()
        ovs = np.array([p.overlap for p in ds.pairs])
        assert (ovs > lo).all() and (ovs <= hi).all()
        s = ds[len(ds) // 2]
        moved = s["src_points"] @ s["transform"][:3, :3].T + s["transform"][:3, 3]
        d, _ = cKDTree(s["ref_points"]).query(moved, distance_upper_bound=OVERLAP_RADIUS)
        assert np.mean(np.isfinite(d)) == pytest.approx(ds.pairs[len(ds) // 2].overlap, abs=1e-3)
        # voxelised at 2.5 cm: no two points closer than a small fraction of a voxel (the grid is the
        # fragment's own, in its random pose, so surfaces run obliquely through it: ~0.4 voxel)
        nn = cKDTree(s["ref_points"]).query(s["ref_points"], k=2)[0][:, 1]
        assert np.median(nn) > 0.3 * SCAN_VOXEL
        # each fragment is its own pass: no point of the source's overlap sits on a reference point
        # (the earlier cut of one voxelised cloud had ~98 % at distance 0)
        d = d[np.isfinite(d)]
        assert np.mean(d < 1e-4) < 0.01 and np.median(d) > 2e-3
    scenes = {p.scene for p in ThreeDMatchPairs(cache / "scans", "3DMatch").pairs}
    assert scenes == {"kinect_tabletop", "stereo_mug"}


def test_the_validation_split_cuts_the_training_scenes_otherwise(cache):
    from scipy.spatial import cKDTree

    from psreg_jax.data.packaged import SCAN_SCENES
    from psreg_jax.data.scan_validation import FAMILIES

    val = ThreeDMatchPairs(cache / "scans", "val")
    assert len(val) >= 100 and not val.missing_fragments()
    train_scenes = sorted(n for n, (_, split, _) in SCAN_SCENES.items() if split == "train")
    expected = {f"val_{n}_{f}" for n in train_scenes for f in FAMILIES}
    assert {p.scene for p in val.pairs} == expected  # every family of every training scene, no test scene
    test_scenes = {p.scene for split in ("3DMatch", "3DLoMatch") for p in ThreeDMatchPairs(cache / "scans", split).pairs}
    assert not any(t in p.scene for p in val.pairs for t in test_scenes)
    ovs = np.array([p.overlap for p in val.pairs])
    assert (ovs > 0.1).all() and (ovs < 0.3).sum() >= 10  # low-overlap pairs too (22 in the packaged build)
    for k in (0, len(val) // 3, len(val) - 1):
        s = val[k]
        moved = s["src_points"] @ s["transform"][:3, :3].T + s["transform"][:3, 3]
        d, _ = cKDTree(s["ref_points"]).query(moved, distance_upper_bound=OVERLAP_RADIUS)
        assert np.mean(np.isfinite(d)) == pytest.approx(val.pairs[k].overlap, abs=1e-3)
        d = d[np.isfinite(d)]
        assert np.mean(d < 1e-4) < 0.01  # each fragment its own pass: no shared points
    extents = [np.ptp(val[k]["ref_points"], axis=0).max() for k in range(0, len(val), 10)]
    assert 0.8 < np.median(extents) < 4.0  # windows of the size the scan model registers, not whole scenes


def test_the_validation_cut_refuses_a_scene_it_has_no_windows_for(tmp_path):
    from psreg_jax.data import packaged, scan_validation

    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="no validation windows for scene 'kinect_tabletop'"):
        scan_validation.build_validation({"kinect_tabletop": rng.random((2000, 3))}, tmp_path,
                                         packaged.cut_fragment, packaged._random_pose, OVERLAP_RADIUS)


def test_offline_message(tmp_path, monkeypatch):
    def refuse(*a, **k):
        raise OSError("network unreachable")

    monkeypatch.setattr(fetch_mod.urllib.request, "urlopen", refuse)
    with pytest.raises(fetch_mod.FetchError, match="download it by hand to .*downloads"):
        fetch_mod.fetch(tmp_path, only="scans")


# ---- Sweet Home 3D furniture and pybullet robots, on generated files of the real formats

CUBE = "".join(f"v {x} {y} {z}\n" for x in (0, 1) for y in (0, 1) for z in (0, 1)) + \
    "f 1 2 4 3\nf 5 7 8 6\nf 1 5 6 2\nf 3 4 8 7\nf 1 3 7 5\nf 2 6 8 4\n"


def _stl() -> str:
    """The cube as an ASCII STL."""
    v = [l.split()[1:] for l in CUBE.splitlines() if l.startswith("v ")]
    out = ["solid cube"]
    for l in CUBE.splitlines():
        if l.startswith("f "):
            a, b, c, d = (int(i) - 1 for i in l.split()[1:])
            for tri in ((a, b, c), (a, c, d)):
                out += ["facet normal 0 0 0", "outer loop", *(f"vertex {' '.join(v[i])}" for i in tri), "endloop",
                        "endfacet"]
    return "\n".join(out + ["endsolid cube"]) + "\n"


def _sh3f(items) -> bytes:
    """A .sh3f zip: PluginFurnitureCatalog.properties (latin-1, a \\u escape, a continued line) + OBJs."""
    import io
    import zipfile

    lines = ["# catalog", "id=Test#catalog"]
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for n, (ident, category, scale) in enumerate(items, start=1):
            lines += [f"id#{n}={ident}", f"name#{n}=Chaise \\u00e0 {n}", f"category#{n}={category}",
                      f"model#{n}=/lib/{ident}/{ident}.obj", f"width#{n}=4{n}.5", f"depth#{n}=\\", "  30",
                      f"height#{n}=80"]
            obj = "".join(f"v {float(a) * scale} {b} {c}\n" for a, b, c in
                          (l.split()[1:] for l in CUBE.splitlines() if l.startswith("v "))) + \
                "".join(l + "\n" for l in CUBE.splitlines() if l.startswith("f "))
            z.writestr(f"lib/{ident}/{ident}.obj", obj)
        z.writestr("PluginFurnitureCatalog.properties", "\n".join(lines).encode("latin-1"))
    return buf.getvalue()


def _deb(members: dict) -> bytes:
    """A Debian package (ar archive) whose data.tar.xz holds `members` (path -> bytes)."""
    import io
    import tarfile

    tar = io.BytesIO()
    with tarfile.open(fileobj=tar, mode="w:xz") as t:
        for name, data in members.items():
            info = tarfile.TarInfo("./" + name)
            info.size = len(data)
            t.addfile(info, io.BytesIO(data))
    out = b"!<arch>\n"
    for name, body in (("debian-binary", b"2.0\n"), ("data.tar.xz", tar.getvalue())):
        out += f"{name + '/':<16}{0:<12}{0:<6}{0:<6}{100644:<8}{len(body):<10}`\n".encode() + body
        out += b"\n" if len(body) % 2 else b""
    return out


def test_catalog_reader_keeps_categories_sizes_and_escapes():
    import io
    import zipfile

    from psreg_jax.data.packaged import read_catalog

    with zipfile.ZipFile(io.BytesIO(_sh3f([("chair", "Living room", 1.0), ("lamp", "Lights", 2.0)]))) as z:
        items = read_catalog(z.read("PluginFurnitureCatalog.properties").decode("latin-1"))
    assert [i["id"] for i in items] == ["chair", "lamp"]
    assert items[0] == {"index": 1, "id": "chair", "name": "Chaise à 1", "category": "Living room",
                        "model": "lib/chair/chair.obj", "width": 41.5, "depth": 30.0, "height": 80.0}


def test_furniture_and_robots_build_into_whole_model_splits(tmp_path):
    import json

    from psreg_jax.data import packaged

    ids = [(f"item{k}", ("Bedroom", "Kitchen", "Bathroom")[k % 3], 1.0 + k / 10) for k in range(30)]
    deb = tmp_path / "furniture.deb"
    deb.write_bytes(_deb({fetch_mod.FURNITURE_DIR + "LibA.sh3f": _sh3f(ids[:20]),
                          fetch_mod.FURNITURE_DIR + "LibB.sh3f": _sh3f(ids[20:]), "usr/share/doc/x": b"x"}))
    raw = tmp_path / "raw"
    assert fetch_mod.unpack_furniture(deb, raw / "furniture") == 30
    catalog = json.loads((raw / "furniture" / "catalog.json").read_text())
    assert {e["library"] for e in catalog} == {"LibA", "LibB"}
    # robots: visual meshes only, one per link, .obj before .stl
    import zipfile

    wheel = tmp_path / "pybullet.whl"
    with zipfile.ZipFile(wheel, "w") as z:
        for name in ("kuka_iiwa/meshes/link_0.obj", "kuka_iiwa/meshes/link_0.stl", "kuka_iiwa/meshes/link_1.stl",
                     "franka_panda/meshes/visual/hand.obj", "franka_panda/meshes/collision/hand.obj",
                     "laikago/chassis_vhacd.obj", "laikago/chassis_lores.obj", "a1/meshes/trunk.obj",
                     "random_urdfs/000/000.obj", "plane.obj"):
            z.writestr("pybullet_data/" + name, _stl() if name.endswith(".stl") else CUBE)
    assert fetch_mod.unpack_robots(wheel, raw / "robots") == 4
    robots = json.loads((raw / "robots" / "robots.json").read_text())
    assert sorted(robots) == ["a1/meshes_trunk.obj", "franka_panda/meshes_visual_hand.obj",
                              "kuka_iiwa/meshes_link_0.obj", "kuka_iiwa/meshes_link_1.stl"]
    counts = packaged.build_furniture(raw, tmp_path / "objects")
    held_out = [e for e in catalog if e["category"] == "Bathroom"]
    assert counts["furniture_test_category"] == len(held_out) == 10
    assert sum(counts[s] for s in packaged.FURNITURE_SPLITS) == 30
    assert (counts["robots_train"], counts["robots_val"], counts["robots_test"]) == (2, 1, 1)
    # every model in exactly one split, whole (its id), held-out categories nowhere else
    seen = {}
    for split in packaged.FURNITURE_SPLITS:
        ds = packaged.packaged_objects(tmp_path / "objects", split)
        for name in ds.names:
            assert name not in seen
            seen[name] = split
    assert all(seen[f"{e['library']}/{e['id']}"] == "furniture_test_category" for e in held_out)
    joined = packaged.packaged_objects(tmp_path / "objects", "furniture_train+robots_train")
    assert len(joined) == counts["furniture_train"] + 2
    with pytest.raises(FileNotFoundError, match="fetch --only objects"):
        packaged.packaged_objects(tmp_path / "objects", "furniture_train+train")
    with pytest.raises(ValueError, match="unknown packaged-objects split 'chairs'"):
        packaged.packaged_objects(tmp_path / "objects", "furniture_train+chairs")


def test_furniture_download_is_pinned_and_says_what_to_do_offline(tmp_path, monkeypatch):
    def refuse(*a, **k):
        raise OSError("network unreachable")

    monkeypatch.setattr(fetch_mod.urllib.request, "urlopen", refuse)
    with pytest.raises(fetch_mod.FetchError, match="download it by hand to .*downloads.*sweethome3d-furniture"):
        fetch_mod.fetch(tmp_path, only="furniture")
    (tmp_path / "downloads").mkdir(exist_ok=True)
    (tmp_path / "downloads" / fetch_mod.FURNITURE_DEB[0]).write_bytes(_deb({}))  # not the pinned package
    with pytest.raises(fetch_mod.FetchError, match="checksum mismatch"):
        fetch_mod.fetch(tmp_path, only="furniture")
    folder = tmp_path / "furniture"
    folder.mkdir()
    (folder / "catalog.json").write_text("[]")
    with pytest.raises(fetch_mod.FetchError, match="differ from the pinned version"):
        fetch_mod._check("furniture", folder)
