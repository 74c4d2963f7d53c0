"""Benchmark: Switch MoE dispatch, index-based vs one-hot einsum (forward and forward+backward).

    python experiments/bench_moe.py [--tokens 256 768 1536] [--json]

Tokens = superpoints of both clouds of a pair; D = 256, expert width 512, 8 experts, capacity
factor 1.25 (training). Rows: `points` = tokens, `median_ms` = forward of the index dispatcher.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from psreg_jax.model.config import Dispatcher, MoEConfig
from psreg_jax.model.moe import SwitchMoE

from harness import bench_parser, emit, time_calls


def main(argv=None):
    parser = bench_parser(__doc__, repeats=20)
    parser.add_argument("--tokens", type=int, nargs="+", default=[256, 768, 1536])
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
            row[f"{name}_forward_ms"] = round(time_calls(lambda: fwd(params, x), args.repeats).median_ms, 3)
            row[f"{name}_grad_ms"] = round(time_calls(lambda: grad(params, x), args.repeats).median_ms, 3)
        row["median_ms"] = row["index_forward_ms"]
        rows.append(row)
    emit(rows, args.json, [("points", ""), ("index_forward_ms", ".2f"), ("einsum_forward_ms", ".2f"),
                           ("index_grad_ms", ".2f"), ("einsum_grad_ms", ".2f")])

if __name__ == "__main__":
    main()
