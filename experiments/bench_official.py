"""Side by side, in one run: the official GeoTransformer (PyTorch) and psreg-jax on the same pairs.

    python experiments/bench_official.py --root PATH/TO/GeoTransformer --torch-python PATH/TO/bin/python
        [--sizes 5000 20000] [--modes train forward] [--repeats 5] [--threads 2] [--json]

Needs a checkout of the official code (github qinzheng93/GeoTransformer: its `geotransformer`
package importable by --torch-python, with torch, numpy, einops, easydict and what its modules
import) — psreg-jax itself installs none of that. Per size, the benchmark pair
`fragment_pair(n, seed=n)` goes through psreg-jax's
pyramid (parity-tested against the official collate: the same points per stage and the same
neighbour sets, tests/geometry/test_pyramid.py) and is laid out as the official stack-mode batch
(`convert.stacked_from_pair`), so both sides see the same superpoints and neighbour tables.

Official side, in its own process: the 3DMatch experiment (--experiment), random init
(torch.manual_seed(0), numpy seed 0), `torch.set_num_threads(--threads)`, `.cuda()` made a no-op.
  train:   model.train(), the experiment's OverallLoss, Adam(lr 1e-4, weight_decay 1e-6) as its
           trainval.py; one step = forward + loss + backward + optimizer.step + zero_grad.
  forward: model.eval() under no_grad (it still computes the ground-truth node correspondences).
  collate: its `registration_collate_fn_stack_mode` on the raw pair (needs its C++ extension,
           `geotransformer.ext`; the row is skipped with a message when that does not import),
           with our pyramid's voxel size, radius and neighbour limits; the superpoints it finds
           are reported beside ours.
2 warm-ups, then the median of --repeats (experiments/harness.py). psreg-jax side: the `measure`
functions of experiments/bench_train.py (configs/geotransformer_3dmatch.py), bench_inference.py
and bench_preprocess.py on the same pair, each in a fresh process, right after.
Rows: mode, points, official_ms, psreg_ms, ratio (official / psreg); the table adds end to end
(collate + forward) when both rows ran.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile

from harness import REPO, emit, in_process, peak_rss_mb, time_calls
EXPERIMENT = "geotransformer.3dmatch.stage4.gse.k3.max.oacl.stage2.sinkhorn"


def export_pair(points: int, path: pathlib.Path) -> dict:
    """Write the official stack-mode batch of fragment_pair(points, seed=points) to `path`."""
    import numpy as np

    from psreg_jax.config import load_config_file, translate
    from psreg_jax.interop.convert import stacked_from_pair
    from psreg_jax.data.synthetic import fragment_pair
    from psreg_jax.geometry import build_pair_pyramid

    cfg = translate(load_config_file(REPO / "configs" / "geotransformer_3dmatch.py"))
    ref, src, transform = fragment_pair(points, seed=points)
    pair = build_pair_pyramid(ref, src, cfg.pyramid)
    np.savez(path, **stacked_from_pair(pair, transform), ref_points_raw=ref.astype(np.float32),
             src_points_raw=src.astype(np.float32))
    p = cfg.pyramid
    return {"ref_points": int(ref.shape[0]), "src_points": int(src.shape[0]),
            "superpoints": [pair.ref.lengths[-1], pair.src.lengths[-1]],
            "pyramid": {"num_stages": p.num_stages, "voxel_size": p.init_voxel_size,
                        "radius": p.init_radius or 2.5 * p.init_voxel_size,
                        "neighbor_limits": [int(x) for x in p.neighbor_limits]}}


def torch_worker(npz: str, root: str, experiment: str, mode: str, repeats: int, threads: int,
                 pyramid: dict | None = None) -> dict:
    """Runs under --torch-python: times the official model on the stacked batch in `npz`."""
    import numpy as np
    import torch

    torch.set_num_threads(threads)
    torch.Tensor.cuda = lambda self, *a, **k: self  # the official code calls .cuda() throughout
    torch.nn.Module.cuda = lambda self, *a, **k: self
    sys.path[:0] = [root, os.path.join(root, "experiments", experiment)]
    from config import make_cfg  # the experiment's own modules
    from loss import OverallLoss
    from model import create_model

    cfg = make_cfg()
    torch.manual_seed(0)
    np.random.seed(0)
    model = create_model(cfg)
    with np.load(npz) as z:
        arrays = {k: z[k] for k in z.files}
    stages = sum(1 for k in arrays if k.startswith("points_"))

    def tensors(prefix, n):
        return [torch.from_numpy(arrays[f"{prefix}_{s}"]) for s in range(n)]

    data = {"points": tensors("points", stages), "lengths": tensors("lengths", stages),
            "neighbors": tensors("neighbors", stages), "subsampling": tensors("subsampling", stages - 1),
            "upsampling": tensors("upsampling", stages - 1), "features": torch.from_numpy(arrays["features"]),
            "transform": torch.from_numpy(arrays["transform"]), "batch_size": 1}
    if mode == "collate":
        try:
            from geotransformer.utils.data import registration_collate_fn_stack_mode
        except ImportError as e:  # its C++ extension is not built
            return {"skipped": f"the official collate does not import ({e})"}
        raw = {"ref_points": arrays["ref_points_raw"], "src_points": arrays["src_points_raw"],
               "ref_feats": np.ones((len(arrays["ref_points_raw"]), 1), np.float32),
               "src_feats": np.ones((len(arrays["src_points_raw"]), 1), np.float32),
               "transform": arrays["transform"]}
        def collate():
            return registration_collate_fn_stack_mode([raw], pyramid["num_stages"], pyramid["voxel_size"],
                                                      pyramid["radius"], pyramid["neighbor_limits"])

        timing = time_calls(collate, repeats, warmup=2)
        extra = {"official_superpoints": [int(x) for x in collate()["lengths"][-1]]}
    elif mode == "train":
        model.train()
        loss_fn = OverallLoss(cfg)
        optimizer = torch.optim.Adam(model.parameters(), lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
        def step():
            loss = loss_fn(model(data), data)["loss"]
            loss.backward()
            optimizer.step()
            optimizer.zero_grad()
            return loss

        timing = time_calls(step, repeats, warmup=2)
        extra = {"loss": float(step())}
    elif mode == "forward":
        model.eval()
        with torch.no_grad():
            timing = time_calls(lambda: model(data), repeats, warmup=2)
            extra = {"correspondences": int(model(data)["ref_corr_points"].shape[0])}
    else:
        raise ValueError(f"mode must be 'train', 'forward' or 'collate', got {mode!r}")
    return {"official_ms": round(timing.median_ms, 1), "official_min_ms": round(timing.min_ms, 1),
            "official_peak_rss_mb": peak_rss_mb(),
            "torch": torch.__version__, "threads": threads, **extra}


def _official_row(proc: subprocess.CompletedProcess, what: str) -> dict:
    """The official side runs under another Python (torch): its row is the last line it prints."""
    if proc.returncode != 0:
        raise SystemExit(f"bench_official: {what} failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def psreg_row(mode: str, points: int, repeats: int) -> dict:
    """psreg-jax's side of a row, measured by the benchmark of that stage in a fresh process (mimalloc)."""
    if mode == "train":
        row = in_process("bench_train:measure", str(REPO / "configs" / "geotransformer_3dmatch.py"),
                         {"kind": "fragment", "points": points, "label": f"fragment_pair({points})"}, repeats, False)
        return {"psreg_ms": row["step_ms"], "psreg_min_ms": row["step_min_ms"], "psreg_peak_rss_mb": row["peak_rss_mb"]}
    if mode == "collate":
        row = in_process("bench_preprocess:measure", points, repeats)
        return {"psreg_ms": row["median_ms"], "psreg_min_ms": row["min_ms"]}
    row = in_process("bench_inference:measure", points, repeats)
    return {"psreg_ms": row["median_ms"], "psreg_min_ms": row["min_ms"], "psreg_peak_rss_mb": row["peak_rss_mb"]}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", help="a checkout of the official GeoTransformer")
    parser.add_argument("--torch-python", help="a Python that imports torch and the official package")
    parser.add_argument("--experiment", default=EXPERIMENT, help="folder under ROOT/experiments")
    parser.add_argument("--sizes", type=int, nargs="+", default=[5000, 20000])
    parser.add_argument("--modes", nargs="+", default=["train", "forward", "collate"],
                        choices=["train", "forward", "collate"])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads of the official side")
    parser.add_argument("--no-psreg", action="store_true", help="only the official side")
    parser.add_argument("--json", action="store_true", help="print one JSON list of rows")
    parser.add_argument("--_worker", nargs=4, metavar=("NPZ", "MODE", "EXPERIMENT", "PYRAMID"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args._worker:
        npz, mode, experiment, pyramid = args._worker
        print(json.dumps(torch_worker(npz, args.root, experiment, mode, args.repeats, args.threads,
                                      json.loads(pyramid))))
        return
    if not args.root or not args.torch_python:
        parser.error("--root and --torch-python are required")
    root = pathlib.Path(args.root).resolve()
    if not (root / "geotransformer").is_dir() or not (root / "experiments" / args.experiment).is_dir():
        raise SystemExit(f"bench_official: {root} is not a GeoTransformer checkout with experiments/{args.experiment}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            npz = pathlib.Path(tmp) / f"pair_{n}.npz"
            info = export_pair(n, npz)
            for mode in args.modes:
                cmd = [args.torch_python, __file__, "--root", str(root), "--repeats", str(args.repeats),
                       "--threads", str(args.threads), "--_worker", str(npz), mode, args.experiment,
                       json.dumps(info["pyramid"])]
                row = {"mode": mode, "points": n, "pair": f"fragment_pair({n})", **info,
                       **_official_row(subprocess.run(cmd, capture_output=True, text=True), f"official {mode} at {n}")}
                if "skipped" in row:
                    print(f"bench_official: {mode} at {n} skipped: {row['skipped']}", file=sys.stderr)
                    continue
                if not args.no_psreg:
                    row.update(psreg_row(mode, n, args.repeats))
                    row["ratio"] = round(row["official_ms"] / row["psreg_ms"], 2)
                rows.append(row)
    by = {(r["mode"], r["points"]): r for r in rows}
    for n in args.sizes:  # end to end = collate + forward, where both ran
        c, f = by.get(("collate", n)), by.get(("forward", n))
        if c and f and "psreg_ms" in c and "psreg_ms" in f:
            off, ours = c["official_ms"] + f["official_ms"], c["psreg_ms"] + f["psreg_ms"]
            rows_e2e = {"mode": "end to end", "points": n, "superpoints": f["superpoints"], "official_ms": round(off, 1),
                        "psreg_ms": round(ours, 1), "ratio": round(off / ours, 2)}
            rows.append(rows_e2e)
    emit(rows, args.json, [("mode", ""), ("points", ""), ("superpoints", ""), ("official_ms", ".0f"),
                           ("psreg_ms", ".0f"), ("ratio", "")])

if __name__ == "__main__":
    main()
