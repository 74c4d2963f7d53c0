"""Measure the input domains of the shipped models (`psreg_jax.registration.shipped.Domain`) on their training data.

    python experiments/model_domains.py [--cache-dir DIR] [--json]

objects: 717-point ModelNet-protocol crops (p_keep 0.5 and 0.7) of every 5th shape of
furniture_train + robots_train; scans: 768 training draws of the `scans` model's training config
(configs/rooms.py:mix: 1.25 m crops of the rendered rooms and, 30 % of them, of the packaged real
scans), beside every whole packaged test fragment. Prints, per model, the 1st /
50th / 99th percentiles of the radius (farthest point from the centroid) and of the median
nearest-neighbour spacing, beside the ranges `psreg_jax.registration.shipped` uses.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np


def object_clouds(root: pathlib.Path, seed: int = 0):
    import h5py

    from psreg_jax.data.modelnet import ModelNetProtocol, make_pair

    rng = np.random.default_rng(seed)
    for split in ("furniture_train", "robots_train"):
        with h5py.File(root / f"{split}.h5") as f:
            shapes = f["data"][::5]
        for keep in (0.5, 0.7):
            for raw in shapes:
                pair = make_pair(raw, ModelNetProtocol(p_keep=(keep, keep)), rng)
                yield pair["src_points"]
                yield pair["ref_points"]


SCANS_CONFIG = pathlib.Path(__file__).parents[1] / "configs" / "rooms.py:mix"


def scan_clouds(draws: int = 384, seed: int = 0):
    """What the scans model trains on: draws of its training config (crops, point limit), both clouds."""
    from psreg_jax.config import load_config_file, translate
    from psreg_jax.data.registry import make_source

    source = make_source(translate(load_config_file(SCANS_CONFIG)), train=True)
    rng = np.random.default_rng(seed)
    for i in rng.choice(len(source), size=min(draws, len(source)), replace=False):
        s = source.sample(int(i), rng)
        yield s["ref_points"]
        yield s["src_points"]


def test_fragments(root: pathlib.Path):
    for path in sorted((root / "data").glob("*/*.npy")):
        if path.parent.name in ("kinect_tabletop", "stereo_mug"):  # the test scenes
            yield np.load(path)


def main(argv=None) -> int:
    from psreg_jax.data.fetch import fetch
    from psreg_jax.registration.shipped import SHIPPED_MODELS, cloud_statistics

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--json", action="store_true", help="print the rows as JSON")
    args = ap.parse_args(argv)
    paths = fetch(args.cache_dir, only="furniture") | fetch(args.cache_dir, only="scans") | \
        fetch(args.cache_dir, only="rooms")
    rows = []
    for name, what, clouds in (("objects", "training crops", object_clouds(paths["furniture"])),
                               ("scans", "training crops", scan_clouds()),
                               ("scans", "test fragments (whole)", test_fragments(paths["scans"]))):
        stats = np.array([cloud_statistics(c) for c in clouds])
        q = np.percentile(stats, [1, 50, 99], axis=0)
        dom = SHIPPED_MODELS[name].domain
        rows.append({"model": name, "clouds": what, "count": len(stats), "radius_p1_p50_p99": q[:, 0].round(4).tolist(),
                     "spacing_p1_p50_p99": q[:, 1].round(4).tolist(), "domain_radius": dom.radius,
                     "domain_spacing": dom.spacing})
    if args.json:
        print(json.dumps(rows))
    else:
        print("| model | clouds | count | radius p1 / p50 / p99 | spacing p1 / p50 / p99 | Domain radius | Domain spacing |")
        print("|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['model']} | {r['clouds']} | {r['count']} | {' / '.join(map(str, r['radius_p1_p50_p99']))} | "
                  f"{' / '.join(map(str, r['spacing_p1_p50_p99']))} | {r['domain_radius']} | {r['domain_spacing']} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
