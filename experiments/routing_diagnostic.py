"""Routing diagnostic of a PSMoE model on one pair (the paper's Fig. 3 claim, measured).

    python experiments/routing_diagnostic.py --config configs/test.py [--variables FILE.npz]
                                             [--points 3000] [--png experts.png]

Per PSMoE layer: the fraction of prior-matched superpoint pairs routed to the same expert, the
same for ground-truth pairs, and the chance level (sum of squared expert loads); the PNG colours
the superpoints of both clouds (src aligned by the ground truth) by expert. Without --variables
the model has random weights, so the numbers show the diagnostic works, not that routing learned.
"""

from __future__ import annotations

import argparse
import json

import jax
import numpy as np

from psreg_jax.config import bucket_rule, load_config_file, model_config, prior_config, pyramid_config
from psreg_jax.data.synthetic import fragment_pair
from psreg_jax.geometry import build_pair_pyramid, collate_pairs
from psreg_jax.geometry.correspondences import node_correspondences, patch_points
from psreg_jax.inference import init_variables
from psreg_jax.model.geotransformer import GeoTransformer
from psreg_jax.priors import prior_arrays
from psreg_jax.routing import plot_expert_assignment, routing_agreement


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True)
    parser.add_argument("--points", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--png", default="")
    args = parser.parse_args(argv)
    c = load_config_file(args.config)
    mc = model_config(c)
    if mc.moe == "none":
        raise SystemExit(f"{args.config} has no PSMoE (model.moe = 'none')")
    ref, src, t = fragment_pair(args.points, seed=args.seed)
    pair = build_pair_pyramid(ref, src, pyramid_config(c))
    prior = prior_arrays(pair, t, prior_config(c))
    batch = collate_pairs([pair], bucket_rule(c), priors=[prior])
    variables = init_variables(mc, batch, seed=args.seed)
    single = jax.tree.map(lambda x: np.asarray(x)[0], batch)
    _, aux = jax.jit(lambda v, b: GeoTransformer(mc).apply(v, b, mutable=["aux"]))(variables, single)
    n = single["points"][-1].shape[1]
    f = pair.config.fine_stage
    parts = [pair.ref.partition, pair.src.partition]
    gt = node_correspondences(
        pair.ref.points[-1], pair.src.points[-1],
        *(patch_points(cl.points[f], p.node_knn_indices, p.node_knn_masks) for cl, p in zip((pair.ref, pair.src), parts)),
        parts[0].node_knn_masks, parts[1].node_knn_masks, t, c.prior.matching_radius,
        parts[0].node_masks, parts[1].node_masks)
    m = prior["prior_mask"]
    report = routing_agreement(aux["aux"], n, (prior["prior_ref_idx"][m], prior["prior_src_idx"][m]),
                               (gt.ref_idx[gt.overlaps > 0.1], gt.src_idx[gt.overlaps > 0.1]))
    print(json.dumps(report, indent=1))
    if args.png:
        first = sorted(report)[0]
        idx = np.asarray(aux["aux"]["transformer"]["transformer"][first]["output"]["stats"][0]["expert_index"])
        plot_expert_assignment(args.png, pair.ref.points[-1], pair.src.points[-1], idx, n, transform=t,
                               title=f"{c.name}: experts of {first} (random weights)")
        print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
