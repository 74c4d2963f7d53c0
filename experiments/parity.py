"""Parity of psreg-jax with the official GeoTransformer on a fixture folder.

    python experiments/parity.py --fixture ../shared/fixtures/geotransformer_parity/3dmatch_small

Prints a JSON report (max abs / relative error per stage, set agreement of index outputs, the
transform error); exit code 0 only if every stage is within tolerance.
"""

from __future__ import annotations

import argparse
import json
import sys

from psreg_jax.interop.parity import TOLERANCES, run_parity


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fixture", required=True, help="folder with params/inputs/outputs.npz + config.json")
    for name, value in TOLERANCES.items():
        parser.add_argument(f"--tol-{name.replace('_', '-')}", type=float, default=value, dest=f"tol_{name}")
    args = parser.parse_args(argv)
    tol = {k: getattr(args, f"tol_{k}") for k in TOLERANCES}
    try:
        report = run_parity(args.fixture, tol)
    except (FileNotFoundError, ValueError) as exc:
        print(f"parity: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(report, indent=1))
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
