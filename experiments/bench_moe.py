"""Benchmark: Switch MoE dispatch, index-based vs one-hot einsum (forward and forward+backward).

    python experiments/bench_moe.py [--tokens 256 768 1536] [--json]

Tokens = superpoints of both clouds of a pair; D = 256, expert width 512, 8 experts, capacity
factor 1.25 (training). Rows: `points` = tokens, `median_ms` = forward of the index dispatcher.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp

from psreg_jax.model.config import Dispatcher, MoEConfig
from psreg_jax.model.moe import SwitchMoE


def timed(fn, *args, repeats=20):
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts) * 1e3


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tokens", type=int, nargs="+", default=[256, 768, 1536])
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    rows = []
    for s in args.tokens:
        x = jax.random.normal(jax.random.key(0), (s, 256))
        mask = jnp.ones(s, bool)
        row = {"points": s}
        for name in ("index", "einsum"):
            moe = SwitchMoE(MoEConfig(dispatcher=Dispatcher(name)), 512)
            params = moe.init(jax.random.key(1), x, mask, None, True)
            fwd = jax.jit(lambda p, x: moe.apply(p, x, mask, None, True)[0])
            grad = jax.jit(jax.grad(lambda p, x: jnp.sum(moe.apply(p, x, mask, None, True)[0] ** 2)))
            row[f"{name}_forward_ms"] = round(timed(fwd, params, x), 3)
            row[f"{name}_grad_ms"] = round(timed(grad, params, x), 3)
        row["median_ms"] = row["index_forward_ms"]
        rows.append(row)
    if args.json:
        print(json.dumps(rows))
        return
    print(f"{'tokens':>7} {'index fwd':>10} {'einsum fwd':>11} {'index grad':>11} {'einsum grad':>12}  (ms)")
    for r in rows:
        print(f"{r['points']:>7} {r['index_forward_ms']:>10.2f} {r['einsum_forward_ms']:>11.2f} "
              f"{r['index_grad_ms']:>11.2f} {r['einsum_grad_ms']:>12.2f}")


if __name__ == "__main__":
    main()
