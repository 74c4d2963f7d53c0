"""The assembled GeoTransformer registration model on one padded pair (vmap for a batch).

backbone (KPConv-FPN) -> geometric transformer on superpoints -> superpoint matching ->
patch score matrices -> Sinkhorn -> mutual top-k point matching -> LGR.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from psreg_jax.model.backbone import KPConvFPN
from psreg_jax.model.kpconv import pad_shadow
from psreg_jax.model.matching import mutual_topk_candidates, superpoint_matching
from psreg_jax.model.registration import local_to_global_registration
from psreg_jax.model.sinkhorn import log_optimal_transport
from psreg_jax.model.transformer import GeometricTransformer


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Every architecture number (defaults: the official 3DMatch model)."""

    # backbone
    num_stages: int = 4
    init_dim: int = 64
    backbone_output_dim: int = 256
    kernel_size: int = 15
    init_radius: float = 0.0625
    init_sigma: float = 0.05
    group_norm: int = 32
    fine_stage: int = 1
    # geometric transformer
    transformer_hidden_dim: int = 256
    transformer_output_dim: int = 256
    num_heads: int = 4
    blocks: Sequence[str] = ("self", "cross", "self", "cross", "self", "cross")
    sigma_d: float = 0.2
    sigma_a: float = 15.0
    angle_k: int = 3
    reduction_a: str = "max"
    embedding_mode: str = "table"
    embedding_table_size: int = 8192
    attention_block_rows: int = 128
    # PSMoE (spec section 7); moe = "none" is GeoTransformer / PEAL
    moe: str = "none"  # none | vanilla | prior
    coding: str = "ordered"  # ordered | binary (prior correspondence encoding)
    num_experts: int = 8
    expert_dim: int | None = None  # None = 2 * transformer_hidden_dim (the FFN it replaces)
    capacity_factor_train: float | None = 1.25
    capacity_factor_eval: float | None = 2.0
    min_capacity: int = 4
    moe_layers: tuple[int, ...] | None = None  # indices into `blocks`; None = every self block
    moe_dispatcher: str = "index"
    # PEAL: non-anchor superpoints attend to anchors before each cross block
    one_way_attention: bool = False
    # matching
    num_correspondences: int = 256
    dual_normalization: bool = True
    num_points_in_patch: int = 64
    num_sinkhorn_iterations: int = 100
    fine_topk: int = 3
    fine_mutual: bool = True
    confidence_threshold: float = 0.05
    acceptance_radius: float = 0.1
    correspondence_threshold: int = 3
    num_refinement_steps: int = 5
    # LGR counts inliers over at most this many (highest-scoring) correspondences; None = all
    # P * K * topk slots. Exact unless a pair has more (outputs["corr_overflow"] says so).
    max_correspondences: int | None = 8192

    @property
    def coarse_dim(self) -> int:
        return self.init_dim * 2**self.num_stages

    @property
    def moe_args(self) -> dict:
        return {
            "num_experts": self.num_experts,
            "expert_dim": self.expert_dim or 2 * self.transformer_hidden_dim,
            "capacity_factor_train": self.capacity_factor_train,
            "capacity_factor_eval": self.capacity_factor_eval,
            "min_capacity": self.min_capacity,
            "dispatcher": self.moe_dispatcher,
        }

    def replace(self, **kw) -> "ModelConfig":
        return dataclasses.replace(self, **kw)


class GeoTransformer(nn.Module):
    config: ModelConfig = ModelConfig()

    @nn.compact
    def __call__(self, batch: dict[str, Any], node_corr: tuple | None = None, train: bool = False) -> dict[str, Any]:
        """batch: one padded pair (cloud axis [2]); with moe = "prior" also prior_ref_idx,
        prior_src_idx, prior_overlaps, prior_mask [Cp]; with one_way_attention anchor_masks [2, N_c].

        node_corr: optional (ref_idx [P], src_idx [P], valid [P]) to use instead of superpoint
        matching (training feeds ground-truth pairs, as the reference does).
        """
        cfg = self.config
        batch = jax.tree.map(jnp.asarray, batch)
        feats_c, feats_f = KPConvFPN(
            cfg.num_stages, cfg.init_dim, cfg.backbone_output_dim, cfg.kernel_size,
            cfg.init_radius, cfg.init_sigma, cfg.group_norm, cfg.fine_stage, name="backbone",
        )(batch)
        c_stage, f_stage = cfg.num_stages - 1, cfg.fine_stage
        points_c, mask_c = batch["points"][c_stage], batch["masks"][c_stage]
        points_f = batch["points"][f_stage]
        out_c = GeometricTransformer(
            feats_c.shape[-1], cfg.transformer_hidden_dim, cfg.transformer_output_dim, cfg.num_heads,
            tuple(cfg.blocks), cfg.sigma_d, cfg.sigma_a, cfg.angle_k, cfg.reduction_a,
            cfg.embedding_mode, cfg.embedding_table_size, cfg.attention_block_rows,
            cfg.moe, cfg.moe_args, cfg.moe_layers, cfg.coding, name="transformer",
        )(points_c, feats_c, mask_c, prior=batch if cfg.moe == "prior" else None,
          anchors=batch["anchor_masks"] if cfg.one_way_attention else None, train=train)
        norm_c = out_c / jnp.maximum(jnp.linalg.norm(out_c, axis=-1, keepdims=True), 1e-12)
        alpha = OptimalTransport(name="optimal_transport")()

        node_valid = batch["node_masks"] & mask_c
        if node_corr is None:
            ref_idx, src_idx, node_scores, corr_valid = superpoint_matching(
                jax.lax.stop_gradient(norm_c[0]), jax.lax.stop_gradient(norm_c[1]),
                node_valid[0], node_valid[1], cfg.num_correspondences, cfg.dual_normalization,
            )
        else:
            ref_idx, src_idx, corr_valid = node_corr
            node_scores = jnp.zeros(ref_idx.shape, jnp.float32)

        knn, knn_mask = batch["node_knn_indices"], batch["node_knn_masks"]
        ref_knn, src_knn = knn[0][ref_idx], knn[1][src_idx]  # [P, K]
        ref_kmask = knn_mask[0][ref_idx] & corr_valid[:, None]
        src_kmask = knn_mask[1][src_idx] & corr_valid[:, None]
        ref_kpts, src_kpts = pad_shadow(points_f[0])[ref_knn], pad_shadow(points_f[1])[src_knn]
        ref_kfeat, src_kfeat = pad_shadow(feats_f[0])[ref_knn], pad_shadow(feats_f[1])[src_knn]
        patch_scores = jnp.einsum("pkc,plc->pkl", ref_kfeat, src_kfeat) / jnp.sqrt(
            jnp.float32(feats_f.shape[-1]))
        log_assign = log_optimal_transport(patch_scores, ref_kmask, src_kmask, alpha,
                                           cfg.num_sinkhorn_iterations)

        probs = jnp.exp(jax.lax.stop_gradient(log_assign[:, :-1, :-1]))
        cand, keep = mutual_topk_candidates(probs, ref_kmask, src_kmask, cfg.fine_topk,
                                            cfg.confidence_threshold, cfg.fine_mutual)
        p, k = cand.shape[0], cand.shape[1]
        corr_ref = jnp.broadcast_to(ref_kpts[:, :, None, :], (p, k, cfg.fine_topk, 3))
        corr_src = jnp.take_along_axis(src_kpts[:, None, :, :], cand[..., None], axis=2)
        corr_scores = jnp.take_along_axis(probs, cand, axis=-1) * keep
        group = lambda x: x.reshape(p, k * cfg.fine_topk, *x.shape[3:])
        transform, ok, overflow = local_to_global_registration(
            group(corr_ref), group(corr_src), group(corr_scores), group(keep),
            acceptance_radius=cfg.acceptance_radius,
            correspondence_threshold=cfg.correspondence_threshold,
            num_refinement_steps=cfg.num_refinement_steps,
            max_correspondences=cfg.max_correspondences,
        )
        return {
            "feats_c": norm_c, "feats_c_raw": out_c, "backbone_feats_c": feats_c, "feats_f": feats_f,
            "ref_node_corr_indices": ref_idx, "src_node_corr_indices": src_idx,
            "node_corr_scores": node_scores, "node_corr_valid": corr_valid,
            "ref_node_corr_knn_masks": ref_kmask, "src_node_corr_knn_masks": src_kmask,
            "ref_node_corr_knn_points": ref_kpts, "src_node_corr_knn_points": src_kpts,
            "patch_scores": patch_scores, "matching_scores": log_assign,
            "ref_corr_points": corr_ref.reshape(-1, 3), "src_corr_points": corr_src.reshape(-1, 3),
            "corr_scores": corr_scores.reshape(-1), "corr_valid": keep.reshape(-1),
            "transform": transform, "valid": ok, "corr_overflow": overflow,
        }


class OptimalTransport(nn.Module):
    """Holds the learnable dustbin score alpha (init 1.0)."""

    @nn.compact
    def __call__(self):
        return self.param("alpha", nn.initializers.ones, ())
