"""Register two point clouds from the command line.

    psreg-register SOURCE TARGET [--model objects|scans | --checkpoint CKPT]
        [--prior model|fpfh|identity|FILE] [--iterations N] [--out result.json] [--plot result.png]
        [--save-aligned aligned.ply]

SOURCE and TARGET are .ply .pcd .xyz .txt .npy or .pth files; the estimated transform maps SOURCE
onto TARGET, in their units. Without --model the model is chosen from the clouds: an object in the
unit sphere goes to `objects` (real CAD shapes; --normalize for objects in other units), anything
larger is a scan for `scans` (metres, 2.5 cm voxels), its unit (m / cm / mm) inferred from the
extent and the cloud voxelised at the model's voxel, coarser for a room-sized scan; the `setup:`
line says what was chosen (--unit, --voxel-size, --model override it). The command warns when a
cloud is outside the chosen model's training domain and names the model that fits it. 3DMatch
needs trained or converted weights (docs/official_weights.md) through
--checkpoint. Errors print one line and exit 2.
"""

from __future__ import annotations

import json
import os
import pathlib
import sys
import tempfile
import types

import numpy as np


def build_parser():
    from psreg_jax.cli import ArgumentParser

    p = ArgumentParser(prog="psreg-register", description=__doc__)
    p.add_argument("source", help="the cloud to move (.ply .pcd .xyz .txt .npy .pth)")
    p.add_argument("target", help="the cloud it is aligned to")
    from psreg_jax.registration.shipped import SHIPPED_MODELS

    p.add_argument("--model", choices=list(SHIPPED_MODELS), default=None,
                   help="a shipped model: " + "; ".join(f"{m.name}: {m.summary}" for m in SHIPPED_MODELS.values())
                        + " (default: chosen from the clouds' extent)")
    p.add_argument("--checkpoint", help="a training workdir or an export file instead of a shipped model")
    p.add_argument("--prior", default=None,
                   help="prior transform for prior-guided models: 'model' (the config's prior model; the "
                        "'objects' model's default), 'fpfh' (FPFH + RANSAC), 'fpfh_sc2' (FPFH + spectral consistency), "
                        "'identity', or a file holding a "
                        "4x4 matrix (.npy or text); default: the model config's prior")
    p.add_argument("--pose", choices=["any", "near"], default=None,
                   help="any: search the pose when the first estimate is not confident (the object model's default: clouds in "
                        "any pose); near: do not (faster; pairs already within ~45 degrees)")
    p.add_argument("--iterations", type=int, default=None,
                   help="prior-guided passes, each using the previous estimate as prior (default: config)")
    p.add_argument("--unit", choices=["m", "cm", "mm"], default=None,
                   help="the scans' length unit (default: inferred from the extent for the scan model)")
    p.add_argument("--voxel-size", type=float, default=None,
                   help="voxelise both inputs at this size first, in the model's units (metres for scans; after "
                        "--normalize for objects); default: the model's voxel for scans denser than it")
    p.add_argument("--normalize", action="store_true",
                   help="object-sized inputs in any unit: move both clouds into the unit sphere (centre and radius "
                        "of the pair) for the model, and report the transform in the input units")
    p.add_argument("--max-points", type=int, default=None,
                   help="randomly keep at most this many points per cloud for the model (the demo model was "
                        "trained on 717-point clouds); outputs still use every point")
    p.add_argument("--no-scale-check", action="store_true", help="do not warn about units / density")
    p.add_argument("--out", help="write the result (transform, inlier ratio, timings) as JSON")
    p.add_argument("--plot", help="write a before/after picture (PNG)")
    p.add_argument("--save-aligned", help="write the source moved by the estimate (.ply .pcd .npy .xyz)")
    p.add_argument("--plot-experts", help="write the expert assignment of the superpoints in the first PSMoE layer (PNG)")
    p.add_argument("--compile-cache", default="auto", metavar="DIR|off",
                   help="persistent XLA compilation cache, so a second run of the same size skips compiling "
                        "(default auto: $PSREG_COMPILE_CACHE, else ~/.cache/psreg_jax/xla)")
    p.add_argument("--debug", action="store_true", help="show the full traceback on errors")
    return p


def _prior(arg):
    if arg is None or arg in ("model", "fpfh", "fpfh_sc2", "identity", "none"):
        return arg

    path = pathlib.Path(arg)
    if not path.is_file():
        raise ValueError(f"--prior: {arg!r} is neither model / fpfh / fpfh_sc2 / identity nor an existing file")
    t = np.load(path) if path.suffix == ".npy" else np.loadtxt(path)
    t = np.asarray(t, np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"--prior {path}: expected a 4x4 matrix, got shape {t.shape}")
    return t


def _write_atomic(path: pathlib.Path, write) -> pathlib.Path:
    """Write through a temporary file in the same folder (so a failure leaves nothing behind)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=path.suffix, prefix=".tmp-")
    os.close(fd)
    try:
        write(pathlib.Path(tmp))
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise
    return pathlib.Path(tmp)


def _check_args(args) -> None:
    for opt in ("out", "plot", "save_aligned", "plot_experts"):
        v = getattr(args, opt)
        if v and not pathlib.Path(v).absolute().parent.is_dir():
            raise ValueError(f"--{opt.replace('_', '-')}: folder {pathlib.Path(v).absolute().parent} does not exist")
    if args.iterations is not None and args.iterations < 1:
        raise ValueError(f"--iterations must be >= 1, got {args.iterations}")
    if args.model is not None and args.checkpoint is not None:
        raise ValueError("--model and --checkpoint: give one of them")
    if args.max_points is not None and args.max_points < 16:
        raise ValueError(f"--max-points must be >= 16, got {args.max_points}")
    if args.voxel_size is not None and not args.voxel_size > 0:
        raise ValueError(f"--voxel-size must be > 0, got {args.voxel_size}")
    if args.unit is not None and args.normalize:
        raise ValueError("--unit and --normalize: give one of them (--normalize moves an object into the unit sphere)")


def _thinned(args, source, target):
    """--max-points: a random subset of each cloud for the model."""
    if not args.max_points:
        return source, target
    rng = np.random.default_rng(0)
    source = source[np.sort(rng.permutation(len(source))[: args.max_points])]
    target = target[np.sort(rng.permutation(len(target))[: args.max_points])]
    return source, target


def _write_outputs(args, reg, result, source, target, model_view) -> None:
    """--out / --plot / --plot-experts / --save-aligned, all or none (temporary files, then renames)."""
    from psreg_jax.io import save_points
    from psreg_jax.transforms import apply_transform_np

    writers = []
    if args.out:
        payload = {"source": str(args.source), "target": str(args.target), **result.to_json(), "model": reg.info}
        writers.append((args.out, lambda p: p.write_text(json.dumps(payload, indent=1))))
    if args.plot:
        from psreg_jax.viz import plot_registration

        title = f"{pathlib.Path(args.source).name} -> {pathlib.Path(args.target).name}"
        writers.append((args.plot, lambda p: plot_registration(
            p, target, source, result.transform, (result.target_points, result.source_points), title)))
    if args.plot_experts:
        writers.append((args.plot_experts, lambda p: reg.plot_experts(p, *model_view)))
    if args.save_aligned:
        writers.append((args.save_aligned, lambda p: save_points(p, apply_transform_np(source, result.transform))))
    temps = []
    try:
        for final, write in writers:
            temps.append((_write_atomic(pathlib.Path(final), write), final))
    except BaseException:
        for tmp, _ in temps:
            tmp.unlink(missing_ok=True)
        raise
    for tmp, final in temps:
        tmp.replace(final)


def run(args) -> int:
    from psreg_jax.registration.input_setup import choose_input_setup, choose_model
    from psreg_jax.io import check_points, load_points

    _check_args(args)
    source_full = check_points(load_points(args.source, "source"), "source")
    target_full = check_points(load_points(args.target, "target"), "target")
    source, target = _thinned(args, source_full, target_full)
    prior = _prior(args.prior)
    model = args.model
    if model is None and args.checkpoint is None:
        model = choose_model(source, target, unit=args.unit, normalize=args.normalize)
    from psreg_jax.registration.api import input_voxel, load_registrar  # imports jax: after the cheap checks
    from psreg_jax.runtime.compile_cache import enable_compile_cache

    enable_compile_cache(args.compile_cache)
    reg = load_registrar(args.checkpoint, model, args.pose)
    setup = choose_input_setup(source, target, model=reg.info.get("model", "checkpoint"),
                               model_voxel=input_voxel(reg), unit=args.unit,
                               voxel_size=args.voxel_size, normalize=args.normalize, infer="model" in reg.info)
    print(setup.summary())
    for note in setup.notes:
        print(f"warning: {note}", file=sys.stderr)
    src_m, tgt_m = setup.to_model(source), setup.to_model(target)
    if not args.no_scale_check:
        for w in reg.domain_warnings({"source": src_m, "target": tgt_m}):
            print(f"warning: {w}", file=sys.stderr)
    result = reg.register_with_setup(target, source, setup, prior=prior, iterations=args.iterations)
    model_view = (tgt_m, src_m, setup.transform_to_model(result.prior_transform)
                  if result.prior_transform is not None else None, setup.transform_to_model(result.transform))
    _write_outputs(args, reg, result, source_full, target_full, model_view)
    np.set_printoptions(precision=6, suppress=True)
    if reg.info.get("description"):
        print(f"model: {reg.info['description']}")
    print(f"transform (source -> target):\n{result.transform}")
    margin = "" if result.margin != result.margin else f"  margin: {result.margin:.3f}"
    conf = "" if result.confidence != result.confidence else f"  confidence: {result.confidence:.2f}"
    print(f"valid: {result.valid}{conf}  correspondences: {len(result.scores)}  inlier ratio: "
          f"{result.inlier_ratio:.3f}  fitness: {result.fitness:.3f}{margin}  time: {result.timings['total']:.2f} s")
    if not result.valid:
        print("warning: the estimate is not reliable (too few correspondences, or a fitness / margin / confidence "
              "below the model's calibrated thresholds)", file=sys.stderr)
    return 0


def main(argv=None) -> int:
    from psreg_jax.cli import run_main

    args = build_parser().parse_args(argv)
    return run_main("register", lambda: run(args), args.debug)


class _CallableModule(types.ModuleType):
    """`import psreg_jax.cli.register` shadows the package's `register` function with this module;
    keep `psreg_jax.register(source, target)` working either way."""

    def __call__(self, source, target, **kwargs):
        from psreg_jax.registration.api import register

        return register(source, target, **kwargs)


sys.modules[__name__].__class__ = _CallableModule


if __name__ == "__main__":
    from psreg_jax.cli import run_script

    run_script(main)
