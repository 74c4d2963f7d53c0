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

from psreg_jax.config import load_config_file, translate
from psreg_jax.data.synthetic import fragment_pair
from psreg_jax.geometry import build_pair_pyramid, collate_pairs
from psreg_jax.geometry.correspondences import node_correspondences, patch_points
from psreg_jax.registration.inference import forward_pair, init_variables
from psreg_jax.priors import prior_arrays
from psreg_jax.registration.routing import moe_layer_metrics, plot_expert_assignment, routing_agreement


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True)
    parser.add_argument("--points", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--png", default="")
    args = parser.parse_args(argv)
    cfg = translate(load_config_file(args.config))
    mc = cfg.model
    if not mc.moe.enabled:
        raise SystemExit(f"{args.config} has no PSMoE (model.moe = 'none')")
    ref, src, t = fragment_pair(args.points, seed=args.seed)
    pair = build_pair_pyramid(ref, src, cfg.pyramid)
    prior = prior_arrays(pair, t, cfg.prior)
    batch = collate_pairs([pair], cfg.bucket, priors=[prior])
    variables = init_variables(mc, batch, seed=args.seed)
    single = batch.pair(0)
    moe = jax.jit(lambda v, b: forward_pair(v, b, mc)["moe"])(variables, single)
    n = single.pyramid.points[-1].shape[1]
    f = pair.config.fine_stage
    parts = [pair.ref.partition, pair.src.partition]
    gt = node_correspondences(
        pair.ref.points[-1], pair.src.points[-1],
        *(patch_points(cl.points[f], p.node_knn_indices, p.node_knn_masks) for cl, p in zip((pair.ref, pair.src), parts)),
        parts[0].node_knn_masks, parts[1].node_knn_masks, t, cfg.prior.matching_radius,
        parts[0].node_masks, parts[1].node_masks)
    m = prior["prior_mask"]
    report = routing_agreement(moe, n, (prior["prior_ref_idx"][m], prior["prior_src_idx"][m]),
                               (gt.ref_idx[gt.overlaps > 0.1], gt.src_idx[gt.overlaps > 0.1]))
    print(json.dumps(report, indent=1))
    if args.png:
        first = sorted(report)[0]
        idx = moe_layer_metrics(moe)[first]["expert_index"]
        plot_expert_assignment(args.png, pair.ref.points[-1], pair.src.points[-1], idx, n, transform=t,
                               title=f"{cfg.name}: experts of {first} (random weights)")
        print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
