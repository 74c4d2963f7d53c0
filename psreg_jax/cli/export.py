"""Single-file model exports, for sharing and for `register --checkpoint`.

    psreg-export --workdir runs/demo --out demo.psreg [--set prior.model_checkpoint=NAME ...]
    psreg-export --geotransformer geotransformer-3dmatch.pth.tar --out geotr.psreg

`--set KEY=VALUE` changes the config stored with the weights (checked as a config): e.g. the
first model a two-stage model takes its prior from, named as it will be found where the export is
used (a shipped model's name instead of a path on the training machine).

The second form converts an official GeoTransformer 3DMatch checkpoint (torch not needed) into
the `configs/geotransformer_3dmatch.py` model; every tensor is checked by name and shape.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import sys

import numpy as np


def export_workdir(workdir, out, description: str = "", best: bool = False, overrides=()) -> pathlib.Path:
    from psreg_jax.checkpoints import export_params, restore_workdir
    from psreg_jax.config import apply_overrides, translate

    variables, config, step = restore_workdir(workdir, best=best)
    if overrides:
        config = apply_overrides(config, list(overrides))
        translate(config)  # a bad value fails here, not when the export is loaded
    return export_params(out, variables, config, description or f"{config.name}: {workdir}, step {step}")


def config_from_reference(reference: dict):
    """Our surface config for an official GeoTransformer config (the parity fixtures' config.json)."""
    from psreg_jax.config import base_config
    from psreg_jax.interop.convert import model_config_from_reference, pyramid_from_reference

    c = base_config()
    pyr = pyramid_from_reference(reference)
    mc = model_config_from_reference(reference, pyr)
    for f in dataclasses.fields(pyr):
        c.pyramid[f.name] = getattr(pyr, f.name)
    for f in dataclasses.fields(mc):
        if f.name not in ("geometry", "moe"):
            c.model[f.name] = getattr(mc, f.name)
    return c


def export_geotransformer(pth, out, config=None) -> pathlib.Path:
    """Convert an official state_dict (.pth/.pth.tar, or .npz of name -> array) into an export."""
    import jax

    from psreg_jax.registration.api import expected_variables
    from psreg_jax.checkpoints import export_params
    from psreg_jax.config import base_config, translate
    from psreg_jax.interop.convert import convert_state_dict, load_torch_checkpoint

    c = config or base_config()
    if not pathlib.Path(pth).is_file():
        raise FileNotFoundError(f"checkpoint not found: {pth}")
    state = dict(np.load(pth)) if str(pth).endswith(".npz") else load_torch_checkpoint(pth)
    variables = convert_state_dict(state, expected_variables(translate(c)))
    return export_params(out, jax.tree.map(np.asarray, variables), c,
                         f"official GeoTransformer weights converted from {pathlib.Path(pth).name}")


def main(argv=None) -> int:
    from psreg_jax.cli import ArgumentParser, run_main

    ap = ArgumentParser(prog="psreg-export", description=__doc__)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--workdir", help="training run (its latest checkpoint)")
    src.add_argument("--geotransformer", help="official GeoTransformer 3DMatch .pth / .pth.tar")
    ap.add_argument("--best", action="store_true", help="--workdir: export the best validation checkpoint")
    ap.add_argument("--reference-config", help="--geotransformer: the official config as JSON (default: the "
                                               "3DMatch architecture of configs/geotransformer_3dmatch.py)")
    ap.add_argument("--out", required=True, help="the export file to write (.psreg)")
    ap.add_argument("--description", default="", help="one line saying what the model is (shown when loaded)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="--workdir: change the stored config, e.g. prior.model_checkpoint=scans_geotransformer")
    ap.add_argument("--debug", action="store_true", help="show the full traceback on errors")
    args = ap.parse_args(argv)
    if args.set and not args.workdir:
        ap.error("--set applies to --workdir exports")

    def run() -> int:
        if args.workdir:
            path = export_workdir(args.workdir, args.out, args.description, best=args.best, overrides=args.set)
        else:
            ref = pathlib.Path(args.reference_config) if args.reference_config else None
            if ref is not None and not ref.is_file():
                raise FileNotFoundError(f"--reference-config: {ref} not found")
            config = config_from_reference(json.loads(ref.read_text())) if ref else None
            path = export_geotransformer(args.geotransformer, args.out, config)
        print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
        return 0

    return run_main("export", run, args.debug)


if __name__ == "__main__":
    sys.exit(main())
