"""Benchmark: the object model's pose search, its first model run one rotation at a time against
batched (`Registrar.estimate_many`), in one process.

    python experiments/bench_pose_search.py [--batch-sizes 1 8 24] [--rounds 3] [--json]

One packaged-style object pair (the asymmetric desk of tests/test_pose.py, ModelNet protocol,
p_keep 0.7), the first model `objects_geotransformer` on the source turned by each of the cube
group's 24 rotations. Every variant runs once first (compiles), then the variants are timed
alternately for `--rounds` rounds, so a noisy machine slows all of them alike. "one at a time" is
`register_arrays` per rotation (what the search did before); batch size B is `estimate_many`.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys
import time

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))

from psreg_jax.api import Registrar  # noqa: E402
from psreg_jax.data.modelnet import ModelNetProtocol, make_pair  # noqa: E402
from test_pose import asymmetric_object  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[8, 24])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    first = Registrar.load(model="objects_geotransformer")
    pair = make_pair(asymmetric_object(2048, seed=1), ModelNetProtocol(), np.random.default_rng(2))
    ref, src = pair["ref_points"], pair["src_points"]
    sources = [src @ r.T for r in Rotation.create_group("O").as_matrix()]
    variants = {"one at a time": lambda: [first.register_arrays(ref, s).transform for s in sources]}
    for b in args.batch_sizes:
        variants[f"batch {b}"] = lambda b=b: first.estimate_many(ref, sources, batch_size=b)
    first_s = {}
    for name, fn in variants.items():
        t = time.perf_counter()
        fn()
        first_s[name] = time.perf_counter() - t
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(args.rounds):
        for name, fn in variants.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    base = statistics.median(times["one at a time"])
    rows = [{"variant": name, "rotations": len(sources), "first_call_s": round(first_s[name], 3),
             "median_s": round(statistics.median(v), 3), "min_s": round(min(v), 3),
             "speedup": round(base / statistics.median(v), 2)} for name, v in times.items()]
    if args.json:
        print(json.dumps(rows))
    else:
        for r in rows:
            print(f"{r['variant']:>14}: first call {r['first_call_s']:.2f} s, then median {r['median_s']:.2f} s "
                  f"(min {r['min_s']:.2f}) for {r['rotations']} rotations, {r['speedup']:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
