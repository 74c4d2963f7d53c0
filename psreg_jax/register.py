"""Register two point clouds from the command line.

    python -m psreg_jax.register SOURCE TARGET [--model objects|scans | --checkpoint CKPT]
        [--prior model|fpfh|identity|FILE] [--iterations N] [--out result.json] [--plot result.png]
        [--save-aligned aligned.ply]

SOURCE and TARGET are .ply .pcd .xyz .txt .npy or .pth files; the estimated transform maps SOURCE
onto TARGET. The default model, `objects`, was trained on real CAD shapes scaled into the unit
sphere (use --normalize for objects in other units); `scans` is for fragments in metres at 2.5 cm
voxels. The command warns when a cloud is outside the chosen model's training domain and names
the model that fits it. 3DMatch needs trained or converted weights (README: importing official
GeoTransformer weights) through --checkpoint. Errors print one line and exit 2.
"""

from __future__ import annotations

import json
import os
import pathlib
import sys
import tempfile
import types


def build_parser():
    from psreg_jax.cli import ArgumentParser

    p = ArgumentParser(prog="python -m psreg_jax.register", description=__doc__)
    p.add_argument("source", help="the cloud to move (.ply .pcd .xyz .txt .npy .pth)")
    p.add_argument("target", help="the cloud it is aligned to")
    from psreg_jax.shipped import SHIPPED_MODELS

    p.add_argument("--model", choices=list(SHIPPED_MODELS), default=None,
                   help="a shipped model: " + "; ".join(f"{m.name}: {m.summary}" for m in SHIPPED_MODELS.values())
                        + " (default: objects)")
    p.add_argument("--checkpoint", help="a training workdir or an export file instead of a shipped model")
    p.add_argument("--prior", default=None,
                   help="prior transform for prior-guided models: 'model' (the config's prior model; the "
                        "'objects' model's default), 'fpfh' (FPFH + RANSAC), 'identity', or a file holding a "
                        "4x4 matrix (.npy or text); default: the model config's prior")
    p.add_argument("--iterations", type=int, default=None,
                   help="prior-guided passes, each using the previous estimate as prior (default: config)")
    p.add_argument("--voxel-size", type=float, default=None,
                   help="voxelise both inputs at this size first, in the model's units (after --normalize); use it "
                        "when the scale check suggests it")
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
    if arg is None or arg in ("model", "fpfh", "identity", "none"):
        return arg
    import numpy as np

    path = pathlib.Path(arg)
    if not path.is_file():
        raise ValueError(f"--prior: {arg!r} is neither model / fpfh / identity nor an existing file")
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


def _model_inputs(args, source, target):
    """Thinned / normalised clouds for the model, and the normalisation (centre, scale)."""
    import numpy as np

    rng = np.random.default_rng(0)
    if args.max_points:
        source = source[np.sort(rng.permutation(len(source))[: args.max_points])]
        target = target[np.sort(rng.permutation(len(target))[: args.max_points])]
    centre, scale = np.zeros(3), 1.0
    if args.normalize:
        centre = np.concatenate([source, target]).mean(0)
        scale = 1.0 / max(np.linalg.norm(source - centre, axis=1).max(), np.linalg.norm(target - centre, axis=1).max())
        source, target = (source - centre) * scale, (target - centre) * scale
    return source, target, centre, scale


def _voxelize_and_warn(args, reg, source, target):
    import numpy as np

    from psreg_jax.geometry.grid import grid_subsample

    if args.voxel_size:
        source = np.asarray(grid_subsample(source.astype(np.float32), args.voxel_size), np.float64)
        target = np.asarray(grid_subsample(target.astype(np.float32), args.voxel_size), np.float64)
    if not args.no_scale_check:
        for w in reg.domain_warnings({"source": source, "target": target}):
            print(f"warning: {w}", file=sys.stderr)
    return source, target


def _to_input_units(result, centre, scale) -> None:
    """Back to input units: T = N^-1 T_n N with N(x) = (x - centre) * scale."""
    from psreg_jax.transforms import normalized_frame_transform

    result.transform = normalized_frame_transform(result.transform, centre, scale)
    result.target_points = result.target_points / scale + centre
    result.source_points = result.source_points / scale + centre
    if result.prior_transform is not None:
        result.prior_transform = normalized_frame_transform(result.prior_transform, centre, scale)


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
    import numpy as np

    from psreg_jax.io import load_points
    from psreg_jax.transforms import to_normalized_frame

    _check_args(args)
    source_full = load_points(args.source, "source")
    target_full = load_points(args.target, "target")
    source, target, centre, scale = _model_inputs(args, source_full, target_full)
    prior = _prior(args.prior)
    from psreg_jax.api import Registrar  # imports jax: after the cheap checks
    from psreg_jax.compile_cache import enable_compile_cache

    enable_compile_cache(args.compile_cache)
    reg = Registrar.load(args.checkpoint, model=args.model)
    source, target = _voxelize_and_warn(args, reg, source, target)
    if args.normalize and isinstance(prior, np.ndarray):  # a given prior is in input units
        prior = to_normalized_frame(prior, centre, scale)
    result = reg.register_arrays(target, source, prior=prior, iterations=args.iterations)
    model_view = (target, source, result.prior_transform, result.transform)  # for the expert picture
    if args.normalize:
        _to_input_units(result, centre, scale)
    _write_outputs(args, reg, result, source_full, target_full, model_view)
    np.set_printoptions(precision=6, suppress=True)
    if reg.info.get("description"):
        print(f"model: {reg.info['description']}")
    print(f"transform (source -> target):\n{result.transform}")
    print(f"valid: {result.valid}  correspondences: {len(result.scores)}  inlier ratio: {result.inlier_ratio:.3f}  "
          f"time: {result.timings['total']:.2f} s")
    if not result.valid:
        print("warning: too few correspondences for a reliable estimate", file=sys.stderr)
    return 0


def main(argv=None) -> int:
    from psreg_jax.cli import run_main

    args = build_parser().parse_args(argv)
    return run_main("register", lambda: run(args), args.debug)


class _CallableModule(types.ModuleType):
    """`import psreg_jax.register` shadows the package's `register` function with this module;
    keep `psreg_jax.register(source, target)` working either way."""

    def __call__(self, source, target, **kwargs):
        from psreg_jax.api import register

        return register(source, target, **kwargs)


sys.modules[__name__].__class__ = _CallableModule


if __name__ == "__main__":
    from psreg_jax.allocator import use_caching_malloc

    use_caching_malloc()  # re-executes once with mimalloc preloaded (PSREG_ALLOCATOR=system: off)
    sys.exit(main())
