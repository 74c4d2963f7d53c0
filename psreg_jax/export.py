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


def config_from_reference(reference: dict):
    """Our full config for an official GeoTransformer config (the parity fixtures' config.json)."""
    import dataclasses

    from psreg_jax.config import base_config
    from psreg_jax.convert import model_config_from_reference

    c = base_config()
    mc = model_config_from_reference(reference)
    for k, v in dataclasses.asdict(mc).items():
        c.model[k] = tuple(v) if isinstance(v, list) else v
    pre = reference.get("preprocessing", {})
    c.pyramid.num_stages = mc.num_stages
    c.pyramid.fine_stage = mc.fine_stage
    c.pyramid.patch_size = mc.num_points_in_patch
    c.pyramid.init_voxel_size = pre.get("init_voxel_size", c.pyramid.init_voxel_size)
    c.pyramid.init_radius = pre.get("init_search_radius", c.pyramid.init_radius)
    c.pyramid.neighbor_limits = tuple(pre.get("neighbor_limits", c.pyramid.neighbor_limits))
    return c


def export_geotransformer(pth, out, config=None) -> pathlib.Path:
    """Convert an official state_dict (.pth/.pth.tar, or .npz of name -> array) into an export."""
    import jax
    import numpy as np

    from psreg_jax.api import expected_variables
    from psreg_jax.checkpoints import export_params
    from psreg_jax.config import base_config
    from psreg_jax.convert import convert_state_dict, load_torch_checkpoint

    c = config or base_config()
    if not pathlib.Path(pth).is_file():
        raise FileNotFoundError(f"checkpoint not found: {pth}")
    state = dict(np.load(pth)) if str(pth).endswith(".npz") else load_torch_checkpoint(pth)
    variables = convert_state_dict(state, expected_variables(c))
    return export_params(out, jax.tree.map(np.asarray, variables), c,
                         f"official GeoTransformer weights converted from {pathlib.Path(pth).name}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m psreg_jax.export", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--workdir", help="training run (its latest checkpoint)")
    src.add_argument("--geotransformer", help="official GeoTransformer 3DMatch .pth / .pth.tar")
    ap.add_argument("--reference-config", help="--geotransformer: the official config as JSON (default: the "
                                               "3DMatch architecture of configs/geotransformer_3dmatch.py)")
    ap.add_argument("--out", required=True, help="the export file to write (.psreg)")
    ap.add_argument("--description", default="", help="one line saying what the model is (shown when loaded)")
    args = ap.parse_args(argv)
    from psreg_jax.checkpoints import CheckpointError

    try:
        if args.workdir:
            path = export_workdir(args.workdir, args.out, args.description)
        else:
            import json

            config = config_from_reference(json.loads(pathlib.Path(args.reference_config).read_text())) \
                if args.reference_config else None
            path = export_geotransformer(args.geotransformer, args.out, config)
    except (CheckpointError, ValueError, FileNotFoundError) as e:
        print(f"export: {e}", file=sys.stderr)
        return 2
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
