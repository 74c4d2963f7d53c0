"""Every architecture number, as frozen typed configs (defaults: the official 3DMatch model).

`ModelConfig` is the one object every model module takes (`config=`), as flax's wmt example
passes its `TransformerConfig`. The geometry it shares with the input pipeline (stages, fine
stage, patch size, voxel -> kernel radius / sigma) is not repeated here: it lives in `geometry`
(a `PyramidConfig`) and is derived from it where the reference derives it
(radius = 2.5 voxel, sigma = 2.0 voxel unless set).
"""

from __future__ import annotations

import dataclasses
import enum

from psreg_jax import checks
from psreg_jax.geometry.pyramid import PyramidConfig
from psreg_jax.model.kpconv import resolve_impl


class Dispatcher(enum.Enum):
    """How SwitchMoE moves tokens into expert buffers (same result, different kernels)."""

    INDEX = "index"  # scatter/gather by slot index
    EINSUM = "einsum"  # one-hot matrices (vmoe's einsum dispatcher)


class Router(enum.Enum):
    NONE = "none"  # dense FFN (GeoTransformer, PEAL)
    VANILLA = "vanilla"  # Switch router on the tokens
    PRIOR = "prior"  # PSMoE: router on tokens + prior correspondence embeddings


@dataclasses.dataclass(frozen=True)
class MoEConfig:
    """PSMoE (spec section 7). Surface names: model.moe, model.coding, model.num_experts, ..."""

    router: Router = Router.NONE
    coding: str = "ordered"  # ordered | binary (prior correspondence encoding)
    num_experts: int = 8
    expert_dim: int | None = None  # None = 2 * transformer_hidden_dim (the FFN it replaces)
    capacity_factor_train: float | None = 1.25  # None = unlimited
    capacity_factor_eval: float | None = 2.0
    min_capacity: int = 4
    layers: tuple[int, ...] | None = None  # indices into `blocks`; None = every self block
    dispatcher: Dispatcher = Dispatcher.INDEX
    router_init_std: float = 0.02
    # set by the trainer inside its shard_map when mesh.expert_parallel > 1 (never in config files):
    # this device holds num_experts / axis size experts, tokens reach them by all-to-all
    expert_axis: str | None = None

    def __post_init__(self):
        checks.choice("model.moe", self.router, tuple(Router))
        checks.choice("model.coding", self.coding, ("ordered", "binary"))
        checks.integer_at_least("model.num_experts", self.num_experts, 1)
        checks.integer_at_least("model.expert_dim", self.expert_dim, 1, optional=True)
        checks.positive("model.capacity_factor_train", self.capacity_factor_train, optional=True)
        checks.positive("model.capacity_factor_eval", self.capacity_factor_eval, optional=True)
        checks.integer_at_least("model.min_capacity", self.min_capacity, 1)
        checks.choice("model.moe_dispatcher", self.dispatcher, tuple(Dispatcher))
        checks.positive("model.router_init_std", self.router_init_std)

    @property
    def enabled(self) -> bool:
        return self.router is not Router.NONE

    def capacity_factor(self, train: bool) -> float | None:
        return self.capacity_factor_train if train else self.capacity_factor_eval


# how the model is computed, not which model it is (ModelConfig.network)
COMPUTATION_FIELDS = ("sinkhorn_domain", "attention_block_rows", "embedding_memory_mb", "cpu_kernels")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The registration model. Shared geometry comes from `geometry`; MoE numbers from `moe`."""

    geometry: PyramidConfig = PyramidConfig()
    # backbone
    init_dim: int = 64
    backbone_output_dim: int = 256
    kernel_size: int = 15
    init_sigma: float | None = None  # KPConv influence sigma at stage 0; None = 2.0 x voxel
    group_norm: int = 32
    # the CPU kernels (psreg_jax/kernels: KPConv's influence and neighbour weighting, the max pools,
    # the backbone's GroupNorms, the structure embedding's lookups): "on", "off" (the XLA
    # formulations), "auto" = on where they apply (one CPU device, float32 backbone) and build here
    cpu_kernels: str = "auto"
    # geometric transformer
    transformer_hidden_dim: int = 256
    transformer_output_dim: int = 256
    num_heads: int = 4
    blocks: tuple[str, ...] = ("self", "cross", "self", "cross", "self", "cross")
    sigma_d: float = 0.2
    sigma_a: float = 15.0
    angle_k: int = 3
    reduction_a: str = "max"
    embedding_mode: str = "table"
    embedding_table_size: int = 8192
    attention_block_rows: int = 128
    # the structure embedding r [2, N, N, D] is built once per forward and shared by the self
    # blocks while it takes at most this many MiB; larger clouds recompute it per row block
    # (attention_block_rows) under jax.checkpoint, so memory stays O(rows x N x D) in training too
    embedding_memory_mb: float = 1024.0
    moe: MoEConfig = MoEConfig()
    one_way_attention: bool = False  # PEAL: non-anchor superpoints attend to anchors before cross blocks
    # matching
    num_correspondences: int = 256
    dual_normalization: bool = True
    num_sinkhorn_iterations: int = 100
    # "scaling": Sinkhorn's mat-vec scaling form with absorbed potentials (3x faster here);
    # "log": log-sum-exp iterations. Same iterations, same results within float32 rounding.
    sinkhorn_domain: str = "scaling"
    fine_topk: int = 3
    fine_mutual: bool = True
    confidence_threshold: float = 0.05
    acceptance_radius: float = 0.1
    correspondence_threshold: int = 3
    num_refinement_steps: int = 5
    # LGR counts inliers over at most this many (highest-scoring) correspondences; None = all
    # P * K * topk slots. Exact unless a pair has more (outputs["corr_overflow"] says so).
    max_correspondences: int | None = 8192
    # compute precision: "bfloat16" runs the backbone and transformer matmuls / activations in bf16
    # (weights stay float32); routers, softmax normalisations, Sinkhorn, LGR and losses stay float32
    dtype: str = "float32"

    def __post_init__(self):
        w = "model."
        for name in ("init_dim", "backbone_output_dim", "kernel_size", "group_norm", "transformer_hidden_dim",
                     "transformer_output_dim", "num_heads", "angle_k", "embedding_table_size",
                     "attention_block_rows", "num_correspondences", "num_sinkhorn_iterations", "fine_topk",
                     "correspondence_threshold", "num_refinement_steps"):
            checks.integer_at_least(w + name, getattr(self, name), 1)
        checks.integer_at_least(w + "max_correspondences", self.max_correspondences, 1, optional=True)
        for name in ("sigma_d", "sigma_a", "acceptance_radius"):
            checks.positive(w + name, getattr(self, name))
        checks.positive(w + "init_sigma", self.init_sigma, optional=True)
        checks.number(w + "embedding_memory_mb", self.embedding_memory_mb, lo=0)
        checks.fraction(w + "confidence_threshold", self.confidence_threshold)
        checks.choice(w + "reduction_a", self.reduction_a, ("max", "mean"))
        checks.choice(w + "embedding_mode", self.embedding_mode, ("table", "exact"))
        checks.choice(w + "dtype", self.dtype, ("float32", "bfloat16"))
        checks.choice(w + "sinkhorn_domain", self.sinkhorn_domain, ("scaling", "log"))
        checks.choice(w + "cpu_kernels", self.cpu_kernels, ("auto", "on", "off"))
        for b in self.blocks:
            checks.choice(w + "blocks", b, ("self", "cross"))
        if self.init_dim % 2 or (self.init_dim // 2) % self.group_norm:  # narrowest block: init_dim / 2
            checks.fail(w + "group_norm", self.group_norm, f"must divide model.init_dim / 2 = {self.init_dim / 2:g}")
        if self.transformer_hidden_dim % self.num_heads:
            checks.fail(w + "num_heads", self.num_heads,
                        f"must divide model.transformer_hidden_dim = {self.transformer_hidden_dim}")
        if self.embedding_mode == "table" and self.embedding_table_size < 2:
            checks.fail(w + "embedding_table_size", self.embedding_table_size, "must be >= 2 in table mode")
        for i in self.moe.layers or ():
            if not (0 <= i < len(self.blocks) and self.blocks[i] == "self"):
                checks.fail(w + "moe_layers", self.moe.layers, "must index self blocks of model.blocks")

    def kernel_impl(self, dtype=None) -> str:
        """"kernel" or "xla": what cpu_kernels resolves to here for activations of `dtype`."""
        return resolve_impl({"on": "kernel", "off": "xla"}.get(self.cpu_kernels, "auto"), dtype or self.dtype)

    # geometry shared with the pyramid, derived as the reference derives it
    @property
    def num_stages(self) -> int:
        return self.geometry.num_stages

    @property
    def fine_stage(self) -> int:
        return self.geometry.fine_stage

    @property
    def num_points_in_patch(self) -> int:
        return self.geometry.patch_size

    @property
    def init_radius(self) -> float:
        return self.geometry.radius

    @property
    def kernel_sigma(self) -> float:
        return self.init_sigma if self.init_sigma is not None else 2.0 * self.geometry.init_voxel_size

    @property
    def coarse_dim(self) -> int:
        return self.init_dim * 2**self.num_stages

    @property
    def expert_dim(self) -> int:
        return self.moe.expert_dim or 2 * self.transformer_hidden_dim

    @property
    def needs_prior(self) -> bool:
        """The model consumes prior arrays (PSMoE router guidance or PEAL anchors)."""
        return self.moe.router is Router.PRIOR or self.one_way_attention

    def replace(self, **kw) -> "ModelConfig":
        return dataclasses.replace(self, **kw)

    def network(self) -> "ModelConfig":
        """resolved(), with the fields that only choose how the model is computed (same weights,
        results within float32 rounding) at their defaults: a checkpoint or workdir of one config
        accepts any other with the same network() form."""
        defaults = {f: getattr(ModelConfig, f) for f in COMPUTATION_FIELDS}
        return self.resolved().replace(**defaults)

    def resolved(self) -> "ModelConfig":
        """The same model with derived values written out (radius, sigma), for comparisons:
        two configs describe the same network iff their resolved forms are equal."""
        return self.replace(geometry=dataclasses.replace(self.geometry, init_radius=self.geometry.radius),
                            init_sigma=self.kernel_sigma)
