"""Benchmark: the object model's pose search, its first model run one rotation at a time against
batched (`Registrar.estimate_many`), in one process.

    python experiments/bench_pose_search.py [--batch-sizes 1 8 24] [--rounds 3] [--json]

One packaged-style object pair (the asymmetric desk of tests/registration/test_pose.py, ModelNet protocol,
p_keep 0.7), the first model `objects_geotransformer` on the source turned by each of the cube
group's 24 rotations. Every variant runs once first (compiles), then the variants are timed
alternately for `--rounds` rounds, so a noisy machine slows all of them alike. "one at a time" is
`register_arrays` per rotation (what the search did before); batch size B is `estimate_many`.
"""

from __future__ import annotations

import pathlib
import sys

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests" / "registration"))

from psreg_jax.registration.api import Registrar  # noqa: E402
from psreg_jax.data.modelnet import ModelNetProtocol, make_pair  # noqa: E402
from test_pose import asymmetric_object  # noqa: E402

from harness import bench_parser, emit, time_alternating, timed  # noqa: E402


def main(argv=None) -> int:
    ap = bench_parser(__doc__, repeats=None)
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[8, 24])
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)
    first = Registrar.load(model="objects_geotransformer")
    pair = make_pair(asymmetric_object(2048, seed=1), ModelNetProtocol(), np.random.default_rng(2))
    ref, src = pair["ref_points"], pair["src_points"]
    sources = [src @ r.T for r in Rotation.create_group("O").as_matrix()]
    variants = {"one at a time": lambda: [first.register_arrays(ref, s).transform for s in sources]}
    for b in args.batch_sizes:
        variants[f"batch {b}"] = lambda b=b: first.estimate_many(ref, sources, batch_size=b)
    first_s = {name: timed(fn)[1] for name, fn in variants.items()}  # each compiles here
    times = time_alternating(variants, args.rounds, repeats=1, warmup=0)
    base = times["one at a time"].median_ms
    rows = [{"variant": name, "rotations": len(sources), "first_call_s": round(first_s[name], 3),
             "median_s": round(t.median_ms / 1e3, 3), "min_s": round(t.min_ms / 1e3, 3),
             "speedup": round(base / t.median_ms, 2)} for name, t in times.items()]
    emit(rows, args.json, [("variant", ""), ("rotations", ""), ("first_call_s", ".2f"), ("median_s", ".2f"),
                           ("min_s", ".2f"), ("speedup", ".2f")])
    return 0


if __name__ == "__main__":
    sys.exit(main())
