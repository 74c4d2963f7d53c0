"""How far bfloat16 compute moves each stage, on the shared GeoTransformer parity fixture.

    python experiments/bf16_report.py [--fixture ../shared/fixtures/geotransformer_parity/3dmatch_small] [--json]

Runs the converted official weights twice, model.dtype float32 and bfloat16 (weights float32;
routers, softmax normalisations, Sinkhorn, LGR in float32 either way), and prints every stage's
error against the official float32 outputs side by side. On XLA:CPU bf16 matmuls are emulated,
so this is an accuracy report, not a speed one (bench_train.py --dtype bfloat16 on a GPU for that).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]
DEFAULT_FIXTURE = REPO.parent / "shared" / "fixtures" / "geotransformer_parity" / "3dmatch_small"


def _value(stage: dict) -> tuple[str, float]:
    for key in ("max_rel", "max_abs", "fraction", "rotation_deg", "translation_m", "value"):
        if key in stage:
            return key, float(stage[key])
    key = next(k for k, v in stage.items() if isinstance(v, (int, float)) and k not in ("tolerance", "ok"))
    return key, float(stage[key])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fixture", default=str(DEFAULT_FIXTURE))
    parser.add_argument("--json", action="store_true", help="print a list of rows instead of a table")
    args = parser.parse_args(argv)
    if not pathlib.Path(args.fixture).is_dir():
        print(f"bf16_report: error: fixture folder not found: {args.fixture}", file=sys.stderr)
        return 2
    from psreg_jax.interop.parity import run_parity

    reports = {dt: run_parity(args.fixture, dtype=dt) for dt in ("float32", "bfloat16")}
    rows = []
    for name, s32 in reports["float32"]["stages"].items():
        s16 = reports["bfloat16"]["stages"].get(name)
        if s16 is None:
            continue
        key, v32 = _value(s32)
        _, v16 = _value(s16)
        rows.append({"stage": name, "measure": key, "float32": v32, "bfloat16": v16,
                     "tolerance": s32.get("tolerance"), "bf16_within_f32_tolerance": bool(s16["ok"])})
    if args.json:
        print(json.dumps(rows))
        return 0
    print("| stage | measure (vs official f32) | float32 | bfloat16 | f32 tolerance |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['stage']} | {r['measure']} | {r['float32']:.3g} | {r['bfloat16']:.3g} | {r['tolerance']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
