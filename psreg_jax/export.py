"""Single-file model exports, for sharing and for `register --checkpoint`.

    python -m psreg_jax.export --workdir runs/demo --out demo.psreg
    python -m psreg_jax.export --geotransformer geotransformer-3dmatch.pth.tar --out geotr.psreg

The second form converts an official GeoTransformer 3DMatch checkpoint (torch not needed) into
the `configs/geotransformer_3dmatch.py` model; every tensor is checked by name and shape.
"""

from __future__ import annotations

import argparse
import pathlib
import sys


def export_workdir(workdir, out, description: str = "") -> pathlib.Path:
    from psreg_jax.checkpoints import export_params, restore_workdir

    variables, config, step = restore_workdir(workdir)
    return export_params(out, variables, config, description or f"{config.name}: {workdir}, step {step}")


def export_geotransformer(pth, out, config=None) -> pathlib.Path:
    import jax
    import numpy as np

    from psreg_jax.api import expected_variables
    from psreg_jax.checkpoints import export_params
    from psreg_jax.config import base_config
    from psreg_jax.convert import convert_state_dict, load_torch_checkpoint

    c = config or base_config()
    state = load_torch_checkpoint(pth)
    variables = convert_state_dict(state, expected_variables(c))
    return export_params(out, jax.tree.map(np.asarray, variables), c,
                         f"official GeoTransformer weights converted from {pathlib.Path(pth).name}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m psreg_jax.export", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--workdir", help="training run (its latest checkpoint)")
    src.add_argument("--geotransformer", help="official GeoTransformer 3DMatch .pth / .pth.tar")
    ap.add_argument("--out", required=True, help="the export file to write (.psreg)")
    ap.add_argument("--description", default="", help="one line saying what the model is (shown when loaded)")
    args = ap.parse_args(argv)
    from psreg_jax.checkpoints import CheckpointError

    try:
        path = export_workdir(args.workdir, args.out, args.description) if args.workdir else export_geotransformer(args.geotransformer, args.out)
    except (CheckpointError, ValueError, FileNotFoundError) as e:
        print(f"export: {e}", file=sys.stderr)
        return 2
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
