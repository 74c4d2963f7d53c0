"""Training losses (spec section 5), masked for padding; one pair at a time (vmap for a batch).

* overlap_circle_loss: GeoTransformer's overlap-aware circle loss on superpoint features.
* point_matching_nll: negative log-likelihood of the Sinkhorn log-assignment, dustbin labels.
* registration_losses: the weighted total with the Switch load-balancing (+ router z) losses
  the model sums over its PSMoE layers (outputs["moe"]).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from psreg_jax.model.registration import apply_transform


def _masked_lse(x, mask, axis):
    x = jnp.where(mask, x, -jnp.inf)
    m = jnp.max(x, axis=axis, keepdims=True)
    m = jnp.where(jnp.isfinite(m), m, 0.0)
    return jnp.log(jnp.sum(jnp.where(mask, jnp.exp(x - m), 0.0), axis=axis)) + jnp.squeeze(m, axis)


def _masked_mean(x, mask):
    return jnp.sum(jnp.where(mask, x, 0.0)) / jnp.maximum(jnp.sum(mask), 1)


def overlap_circle_loss(ref_feats, src_feats, ref_mask, src_mask, gt_ref_idx, gt_src_idx, gt_overlaps,
                        gt_mask, positive_margin, negative_margin, positive_optimal, negative_optimal, log_scale,
                        positive_overlap):
    """ref_feats [N, D], src_feats [M, D] (L2-normalised), masks [N] / [M] (real superpoints, empty
    nodes included as in the reference); ground-truth node correspondences gt_* [G].

    Positives: overlap > positive_overlap; negatives: overlap == 0; detached weights
    max(0, d - O_p) sqrt(o) and max(0, O_n - d); log-sum-exp over *all* real entries of a row
    (zero-weight entries contribute exp(0)); mean over anchors with both kinds, rows and columns.
    """
    valid = ref_mask[:, None] & src_mask[None, :]
    d = jnp.sqrt(jnp.maximum(2.0 - 2.0 * ref_feats @ src_feats.T, 1e-12))
    overlaps = jnp.zeros(valid.shape, jnp.float32).at[gt_ref_idx, gt_src_idx].add(
        jnp.where(gt_mask, gt_overlaps, 0.0))
    pos = (overlaps > positive_overlap) & valid
    neg = (overlaps == 0.0) & valid
    pos_w = jax.lax.stop_gradient(jnp.maximum(d - positive_optimal, 0.0) * jnp.sqrt(jnp.where(pos, overlaps, 0.0)))
    neg_w = jax.lax.stop_gradient(jnp.where(neg, jnp.maximum(negative_optimal - d, 0.0), 0.0))
    pos_t = log_scale * (d - positive_margin) * pos_w
    neg_t = log_scale * (negative_margin - d) * neg_w
    row = jax.nn.softplus(_masked_lse(pos_t, valid, 1) + _masked_lse(neg_t, valid, 1)) / log_scale
    col = jax.nn.softplus(_masked_lse(pos_t, valid, 0) + _masked_lse(neg_t, valid, 0)) / log_scale
    row_ok = jnp.any(pos, axis=1) & jnp.any(neg, axis=1)
    col_ok = jnp.any(pos, axis=0) & jnp.any(neg, axis=0)
    return (_masked_mean(row, row_ok) + _masked_mean(col, col_ok)) / 2.0


def point_matching_nll(log_assignment, ref_knn_points, src_knn_points, ref_knn_masks, src_knn_masks,
                       transform, positive_radius):
    """log_assignment [P, K+1, K+1] (dustbins last), patch points [P, K, 3], masks [P, K], the
    ground truth [4, 4] (src -> ref). Valid ref slots without a partner within the radius are
    labelled at the dustbin column, src slots likewise at the dustbin row."""
    src = apply_transform(transform, src_knn_points)
    diff = ref_knn_points[:, :, None, :] - src[:, None, :, :]
    gt = (jnp.sum(diff * diff, axis=-1) < positive_radius**2) & ref_knn_masks[:, :, None] & src_knn_masks[:, None, :]
    slack_row = ~jnp.any(gt, axis=2) & ref_knn_masks
    slack_col = ~jnp.any(gt, axis=1) & src_knn_masks
    p, k = ref_knn_masks.shape
    labels = jnp.zeros((p, k + 1, k + 1), bool)
    labels = labels.at[:, :-1, :-1].set(gt).at[:, :-1, -1].set(slack_row).at[:, -1, :-1].set(slack_col)
    return -_masked_mean(log_assignment, labels)


def registration_losses(out: dict, pyramid, targets, lc) -> tuple[jax.Array, dict]:
    """Total loss and its terms for one pair: model outputs `out` (GeoTransformer, trained on the
    ground-truth node correspondences of `targets`), its PyramidArrays, TrainTargets, LossConfig."""
    masks = pyramid.masks[-1]
    coarse = overlap_circle_loss(
        out["feats_c"][0], out["feats_c"][1], masks[0], masks[1], targets.gt_ref_idx, targets.gt_src_idx,
        targets.gt_overlaps, targets.gt_mask, lc.positive_margin, lc.negative_margin, lc.positive_optimal,
        lc.negative_optimal, lc.log_scale, lc.positive_overlap)
    fine = point_matching_nll(out["matching_scores"], out["ref_node_corr_knn_points"],
                              out["src_node_corr_knn_points"], out["ref_node_corr_knn_masks"],
                              out["src_node_corr_knn_masks"], targets.transform, lc.positive_radius)
    moe = out["moe"]
    total = (lc.coarse_weight * coarse + lc.fine_weight * fine + lc.balance_weight * moe["load_balancing_loss"]
             + lc.router_z_weight * moe["router_z_loss"])
    metrics = {"loss": total, "coarse_loss": coarse, "fine_loss": fine,
               "balance_loss": moe["load_balancing_loss"], "router_z_loss": moe["router_z_loss"]}
    for name, layer in moe["layers"].items():  # per PSMoE layer: token share of each expert, drops
        metrics[f"moe/{name}/dropped_fraction"] = layer["dropped_fraction"]
        for e in range(layer["expert_load"].shape[-1]):
            metrics[f"moe/{name}/load_e{e}"] = layer["expert_load"][e]
    return total, metrics
