"""The assembled GeoTransformer registration model on one padded pair (vmap for a batch).

backbone (KPConv-FPN) -> geometric transformer on superpoints -> superpoint matching ->
patch score matrices -> Sinkhorn -> mutual top-k point matching -> LGR.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from psreg_jax.batch import PriorArrays, PyramidArrays
from psreg_jax.model.backbone import KPConvFPN
from psreg_jax.model.config import ModelConfig
from psreg_jax.model.kpconv import pad_shadow
from psreg_jax.model.matching import mutual_topk_candidates, superpoint_matching
from psreg_jax.model.registration import local_to_global_registration
from psreg_jax.model.sinkhorn import log_optimal_transport
from psreg_jax.model.transformer import GeometricTransformer

__all__ = ["GeoTransformer", "ModelConfig", "fine_matching", "sum_moe_metrics"]


def sum_moe_metrics(layers: dict) -> dict:
    """{"load_balancing_loss", "router_z_loss"} summed over PSMoE layers, and the layers."""
    zero = jnp.zeros((), jnp.float32)
    return {
        "load_balancing_loss": sum((m["load_balancing_loss"] for m in layers.values()), zero),
        "router_z_loss": sum((m["router_z_loss"] for m in layers.values()), zero),
        "layers": layers,
    }


class GeoTransformer(nn.Module):
    config: ModelConfig = ModelConfig()

    @nn.compact
    def __call__(self, pyramid: PyramidArrays, prior: PriorArrays | None = None, node_corr: tuple | None = None,
                 train: bool = False, rows=None, ref_rows=None) -> dict[str, Any]:
        """One padded pair (cloud axis [2]): its pyramid and, for prior-guided models, its prior.

        node_corr: optional (ref_idx [P], src_idx [P], valid [P]) to use instead of superpoint
        matching (training feeds ground-truth pairs, as the reference does).
        rows: the superpoints' structure embedding [2, N, N, D], computed before
        (`transformer.structure_rows`), reused by the passes on one pair; ref_rows [N, N, D]: the
        reference's alone, reused by many sources against one reference.
        Returns a dict of outputs; outputs["moe"] holds the summed PSMoE losses and per-layer
        routing metrics (empty layers for a dense model).
        """
        cfg = self.config
        pyramid = jax.tree.map(jnp.asarray, pyramid)
        prior = None if prior is None else jax.tree.map(jnp.asarray, prior)
        feats_c, feats_f = KPConvFPN(cfg, name="backbone")(pyramid)
        points_c, mask_c = pyramid.points[-1], pyramid.masks[-1]
        points_f = pyramid.points[cfg.fine_stage]
        out_c, moe_layers = GeometricTransformer(cfg, name="transformer")(points_c, feats_c, mask_c, prior, train,
                                                                         rows, ref_rows)
        # matching, Sinkhorn, LGR and the losses run in float32 whatever the compute dtype
        out_c, feats_c, feats_f = (a.astype(jnp.float32) for a in (out_c, feats_c, feats_f))
        norm_c = out_c / jnp.maximum(jnp.linalg.norm(out_c, axis=-1, keepdims=True), 1e-12)
        alpha = OptimalTransport(name="optimal_transport")()

        node_valid = pyramid.node_masks & mask_c
        if node_corr is None:
            ref_idx, src_idx, node_scores, corr_valid = superpoint_matching(
                jax.lax.stop_gradient(norm_c[0]), jax.lax.stop_gradient(norm_c[1]),
                node_valid[0], node_valid[1], cfg.num_correspondences, cfg.dual_normalization,
            )
        else:
            ref_idx, src_idx, corr_valid = node_corr
            node_scores = jnp.zeros(ref_idx.shape, jnp.float32)
        fine = fine_matching(cfg, pyramid, points_f, feats_f, ref_idx, src_idx, corr_valid, alpha)
        return {
            "feats_c": norm_c, "feats_c_raw": out_c, "backbone_feats_c": feats_c, "feats_f": feats_f,
            "ref_node_corr_indices": ref_idx, "src_node_corr_indices": src_idx,
            "node_corr_scores": node_scores, "node_corr_valid": corr_valid, **fine,
            "moe": sum_moe_metrics(moe_layers),
        }


def fine_matching(cfg: ModelConfig, pyramid: PyramidArrays, points_f, feats_f, ref_idx, src_idx, corr_valid,
                  alpha) -> dict[str, Any]:
    """Patches of the node correspondences -> Sinkhorn -> mutual top-k point matches -> LGR."""
    patches = patch_assignment(cfg, pyramid, points_f, feats_f, ref_idx, src_idx, corr_valid, alpha)
    return {**patches, **patch_registration(cfg, patches)}


def patch_assignment(cfg: ModelConfig, pyramid: PyramidArrays, points_f, feats_f, ref_idx, src_idx, corr_valid,
                     alpha) -> dict[str, Any]:
    """The [P, K] point patches of P node correspondences and their Sinkhorn log-assignment
    matching_scores [P, K + 1, K + 1] (dustbins last)."""
    knn, knn_mask = pyramid.node_knn_indices, pyramid.node_knn_masks
    ref_knn, src_knn = knn[0][ref_idx], knn[1][src_idx]  # [P, K]
    ref_kmask = knn_mask[0][ref_idx] & corr_valid[:, None]
    src_kmask = knn_mask[1][src_idx] & corr_valid[:, None]
    ref_kpts, src_kpts = pad_shadow(points_f[0])[ref_knn], pad_shadow(points_f[1])[src_knn]
    ref_kfeat, src_kfeat = pad_shadow(feats_f[0])[ref_knn], pad_shadow(feats_f[1])[src_knn]
    patch_scores = jnp.einsum("pkc,plc->pkl", ref_kfeat, src_kfeat) / jnp.sqrt(jnp.float32(feats_f.shape[-1]))
    log_assign = log_optimal_transport(patch_scores, ref_kmask, src_kmask, alpha, cfg.num_sinkhorn_iterations,
                                       domain=cfg.sinkhorn_domain)
    return {
        "ref_node_corr_knn_masks": ref_kmask, "src_node_corr_knn_masks": src_kmask,
        "ref_node_corr_knn_points": ref_kpts, "src_node_corr_knn_points": src_kpts,
        "patch_scores": patch_scores, "matching_scores": log_assign,
    }


def patch_registration(cfg: ModelConfig, patches: dict[str, Any]) -> dict[str, Any]:
    """patch_assignment's outputs -> mutual top-k point correspondences [P * K * k] -> LGR's transform."""
    ref_kmask, src_kmask = patches["ref_node_corr_knn_masks"], patches["src_node_corr_knn_masks"]
    ref_kpts, src_kpts = patches["ref_node_corr_knn_points"], patches["src_node_corr_knn_points"]
    probs = jnp.exp(jax.lax.stop_gradient(patches["matching_scores"][:, :-1, :-1]))
    cand, keep = mutual_topk_candidates(probs, ref_kmask, src_kmask, cfg.fine_topk, cfg.confidence_threshold,
                                        cfg.fine_mutual)
    p, k = cand.shape[0], cand.shape[1]
    corr_ref = jnp.broadcast_to(ref_kpts[:, :, None, :], (p, k, cfg.fine_topk, 3))
    corr_src = jnp.take_along_axis(src_kpts[:, None, :, :], cand[..., None], axis=2)
    corr_scores = jnp.take_along_axis(probs, cand, axis=-1) * keep
    group = lambda x: x.reshape(p, k * cfg.fine_topk, *x.shape[3:])  # noqa: E731
    transform, ok, overflow = local_to_global_registration(
        group(corr_ref), group(corr_src), group(corr_scores), group(keep),
        acceptance_radius=cfg.acceptance_radius, correspondence_threshold=cfg.correspondence_threshold,
        num_refinement_steps=cfg.num_refinement_steps, max_correspondences=cfg.max_correspondences,
    )
    return {
        "ref_corr_points": corr_ref.reshape(-1, 3), "src_corr_points": corr_src.reshape(-1, 3),
        "corr_scores": corr_scores.reshape(-1), "corr_valid": keep.reshape(-1),
        "transform": transform, "valid": ok, "corr_overflow": overflow,
    }


class OptimalTransport(nn.Module):
    """Holds the learnable dustbin score alpha (init 1.0)."""

    @nn.compact
    def __call__(self):
        return self.param("alpha", nn.initializers.ones, ())
