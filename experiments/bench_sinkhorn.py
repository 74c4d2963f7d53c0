"""Benchmark: Sinkhorn's log and scaling domains, forward and forward + backward, in one process.

    python experiments/bench_sinkhorn.py [--patches 256 128] [--iterations 100] [--repeats 9] [--json]

Patches of 65 x 65 (64 points + dustbin, the 3DMatch configs), 90 % valid rows / columns,
scores N(0, 3^2). Every variant is compiled first, then the variants are timed alternately
(`--rounds` rounds of `--repeats` calls), so a noisy machine slows all of them alike. Forward:
`log_optimal_transport`; forward + backward: the gradient of a weighted sum of its output.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from psreg_jax.model.sinkhorn import DOMAINS, log_optimal_transport

from harness import bench_parser, emit, time_alternating


def _variants(patches: int, iterations: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    k = 64
    scores = jnp.asarray(rng.normal(size=(patches, k, k)).astype(np.float32) * 3.0)
    rows, cols = jnp.asarray(rng.random((patches, k)) < 0.9), jnp.asarray(rng.random((patches, k)) < 0.9)
    weights = jnp.asarray(rng.normal(size=(patches, k + 1, k + 1)).astype(np.float32))
    args = (scores, rows, cols, weights)
    for domain in DOMAINS:
        def forward(s, r, c, w, domain=domain):
            return log_optimal_transport(s, r, c, 1.0, iterations, domain=domain)

        def loss(s, r, c, w, domain=domain):
            return jnp.sum(log_optimal_transport(s, r, c, 1.0, iterations, domain=domain) * w)

        for mode, fn in (("forward", forward), ("forward+backward", jax.grad(loss))):
            yield {"patches": patches, "iterations": iterations, "domain": domain, "mode": mode}, \
                jax.jit(fn).lower(*args).compile(), args


def main(argv=None):
    parser = bench_parser(__doc__, repeats=9)
    parser.add_argument("--patches", type=int, nargs="+", default=[256, 128])
    parser.add_argument("--iterations", type=int, default=100)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args(argv)
    variants = [v for p in args.patches for v in _variants(p, args.iterations)]
    calls = {str(k): (lambda c=compiled, x=inputs: c(*x)) for k, (_, compiled, inputs) in enumerate(variants)}
    times = time_alternating(calls, args.rounds, args.repeats)
    rows = [{**row, **times[str(k)].row()} for k, (row, _, _) in enumerate(variants)]
    emit(rows, args.json, [("patches", ""), ("mode", ""), ("domain", ""), ("median_ms", ".1f"), ("min_ms", ".1f")])

if __name__ == "__main__":
    main()
