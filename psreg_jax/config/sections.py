"""The typed run-level sections of a `Config`: data, optim, train, mesh, eval, loss (the model's,
the pyramid's and the prior's live beside the code that uses them)."""

from __future__ import annotations

import dataclasses

from psreg_jax import checks


DATASETS = ("3dmatch", "modelnet", "packaged_objects", "packaged_scans", "rooms", "synthetic")
SCAN_DATASETS = ("3dmatch", "packaged_scans", "rooms")  # the 3DMatch layout
OBJECT_DATASETS = ("modelnet", "packaged_objects")


def train_mix_shares(entries) -> list[tuple[str, float]]:
    """data.train_mix ("packaged_scans:0.3", ...) -> [("packaged_scans", 0.3), ...]; ValueError naming a bad entry."""
    out = []
    for entry in entries:
        name, sep, share = str(entry).partition(":")
        try:
            value = float(share) if sep else float("nan")
        except ValueError:
            value = float("nan")
        if not name or not 0.0 < value < 1.0:
            raise ValueError(f"entry {entry!r} must be 'dataset:share' with 0 < share < 1, e.g. 'packaged_scans:0.3'")
        out.append((name, value))
    if sum(s for _, s in out) >= 1.0:
        raise ValueError(f"the shares sum to {sum(s for _, s in out):g}; they must leave data.dataset a share (sum < 1)")
    return out


@dataclasses.dataclass(frozen=True)
class DataConfig:
    dataset: str = "3dmatch"  # 3dmatch | modelnet | packaged_objects | packaged_scans | rooms | synthetic
    # dataset root: 3DMatch the folder holding data/ and metadata/; ModelNet the
    # modelnet40_ply_hdf5_2048 folder; packaged_*: "" = the fetch cache (psreg-fetch)
    root: str = ""
    train_split: str = "train"
    val_split: str = "val"  # periodic validation (train.eval_every)
    eval_splits: tuple[str, ...] = ("3DMatch", "3DLoMatch")
    skip_corrupt: bool = False  # skip unreadable fragments with a counted warning instead of failing
    # ModelNet-style datasets (modelnet, packaged_objects): the registration protocol
    protocol: str = "rpmnet"  # rpmnet (RPM-Net/Predator) | geotransformer
    p_keep: tuple[float, float] = (0.7, 0.7)  # ModelLoNet: (0.5, 0.5)
    # training split only: each pair draws one keep ratio from these, e.g. (0.5, 0.7); () = p_keep
    train_p_keep_choices: tuple[float, ...] = ()
    num_points: int = 717
    rotation_deg: float = 45.0
    # object datasets: modelnet45 (Euler angles up to rotation_deg, the papers' protocol) | so3 (any pose)
    pose: str = "modelnet45"
    point_limit: int = 30000
    # 3DMatch-format training pairs: both clouds cut to a ball of this radius around a random point
    # of its own (threedmatch.crop_to_own_balls); None = whole fragments. Validation and evaluation
    # pairs are always whole fragments
    crop_radius: float | None = None
    # training split only: extra 3DMatch-format datasets at a share of every epoch, each "dataset:share"
    # (their training splits, cut and limited as this dataset is; data.mixed.MixedPairs), e.g. ("packaged_scans:0.3",)
    train_mix: tuple[str, ...] = ()
    synthetic_pairs: int = 64  # dataset = synthetic: number of generated pairs and their size
    synthetic_points: int = 1500
    batch_size: int = 1
    workers: int = 0  # grain worker processes (0: this process prepares the batches)
    # reader threads per process and batches prepared ahead: grain's defaults (16 threads, 500
    # elements) would preprocess hundreds of pairs ahead, contending with the step for the cores
    read_threads: int = 1
    prefetch: int = 2
    augment: bool = True
    rotation: float = 1.0  # GeoTransformer's augmentation_rotation (1 = full range)
    noise: float = 0.005  # uniform noise of this total width on every coordinate
    matching_radius: float = 0.05  # ground-truth node correspondences (spec 3.3)
    max_gt_correspondences: int = 4096
    num_targets: int = 128  # fine-stage training pairs ...
    target_overlap: float = 0.1  # ... drawn among ground-truth pairs with more overlap than this

    def __post_init__(self):
        w = "data."
        checks.choice(w + "dataset", self.dataset, DATASETS)
        checks.choice(w + "protocol", self.protocol, ("rpmnet", "geotransformer"))
        checks.choice(w + "pose", self.pose, ("modelnet45", "so3"))
        if len(self.p_keep) != 2:
            checks.fail(w + "p_keep", self.p_keep, "must be (src, ref) keep ratios")
        for p in self.p_keep:
            checks.number(w + "p_keep", p, lo=0.0, lo_open=True, hi=1.0)
        for p in self.train_p_keep_choices:
            checks.number(w + "train_p_keep_choices", p, lo=0.0, lo_open=True, hi=1.0)
        for name in ("num_points", "point_limit", "synthetic_pairs", "synthetic_points", "batch_size",
                     "max_gt_correspondences", "num_targets"):
            checks.integer_at_least(w + name, getattr(self, name), 1)
        checks.integer_at_least(w + "workers", self.workers, 0)
        checks.integer_at_least(w + "read_threads", self.read_threads, 0)
        checks.integer_at_least(w + "prefetch", self.prefetch, 0)
        checks.number(w + "rotation_deg", self.rotation_deg, lo=0.0, hi=180.0)
        checks.number(w + "rotation", self.rotation, lo=0.0, hi=1.0)
        checks.number(w + "noise", self.noise, lo=0.0)
        checks.positive(w + "matching_radius", self.matching_radius)
        checks.positive(w + "crop_radius", self.crop_radius, optional=True)
        if self.crop_radius is not None and self.dataset not in SCAN_DATASETS:
            checks.fail(w + "crop_radius", self.crop_radius, "applies to 3DMatch-format datasets (3dmatch, "
                        "packaged_scans, rooms); object datasets crop by their protocol")
        checks.fraction(w + "target_overlap", self.target_overlap)
        try:
            mix = train_mix_shares(self.train_mix)
        except ValueError as e:
            checks.fail(w + "train_mix", self.train_mix, str(e))
        for name, _ in mix:
            if name not in SCAN_DATASETS or self.dataset not in SCAN_DATASETS:
                checks.fail(w + "train_mix", self.train_mix, "mixes 3DMatch-format datasets (packaged_scans, rooms) "
                            "into a 3DMatch-format data.dataset")
            if name in (self.dataset, "3dmatch"):
                checks.fail(w + "train_mix", self.train_mix, f"cannot mix in {name!r} (it is data.dataset, or "
                            "needs a data.root of its own)")

    @property
    def kind(self) -> str:
        """objects (ModelNet-style metrics) or scans (3DMatch-style metrics)."""
        return "objects" if self.dataset in OBJECT_DATASETS else "scans"


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    name: str = "adam"  # adam (coupled L2, as the reference) | adamw
    learning_rate: float = 1e-4
    weight_decay: float = 1e-6
    schedule: str = "exponential"  # exponential (x decay_rate per epoch) | warmup_cosine (ModelNet)
    decay_rate: float = 0.95  # per epoch
    warmup_steps: int = 10000  # warmup_cosine: linear from warmup_init * lr ...
    warmup_init: float = 0.1
    min_lr_ratio: float = 0.1  # ... then cosine down to min_lr_ratio * lr at train.num_steps
    steps_per_epoch: int | None = None  # None = pairs / batch size
    grad_clip: float | None = None

    def __post_init__(self):
        w = "optim."
        checks.choice(w + "name", self.name, ("adam", "adamw"))
        checks.positive(w + "learning_rate", self.learning_rate)
        checks.number(w + "weight_decay", self.weight_decay, lo=0.0)
        checks.choice(w + "schedule", self.schedule, ("exponential", "warmup_cosine"))
        checks.number(w + "decay_rate", self.decay_rate, lo=0.0, lo_open=True, hi=1.0)
        checks.integer_at_least(w + "warmup_steps", self.warmup_steps, 0)
        checks.fraction(w + "warmup_init", self.warmup_init)
        checks.fraction(w + "min_lr_ratio", self.min_lr_ratio)
        checks.integer_at_least(w + "steps_per_epoch", self.steps_per_epoch, 1, optional=True)
        checks.positive(w + "grad_clip", self.grad_clip, optional=True)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    num_steps: int = 40 * 20642
    log_every: int = 50  # metrics leave the device (and go to metrics.jsonl) this often
    ckpt_every: int = 1000
    max_to_keep: int = 3
    max_seconds: float | None = None  # stop (and checkpoint) after this wall time
    # max_seconds leaves out the seconds XLA spends compiling the step's shapes (or loading them from
    # the compile cache), so a budget buys the same training on a cold cache as on a warm one
    max_seconds_excludes_compile: bool = False
    tensorboard: bool = True
    eval_every: int | None = None  # validate on data.val_split this often; keeps the best checkpoint
    eval_pairs: int = 32  # validation pairs per evaluation (drawn per scene with a fixed seed: data.subsets)
    # which validation figure picks the best checkpoint (lower is better): loss | rre_median |
    # rte_median | rr_error (1 - registration recall by RMSE, eval.rr_rmse)
    best_metric: str = "loss"
    # one device: the train step serialized per input shape to WORKDIR/compiled (jax.export), so a
    # resumed run skips tracing it (psreg_jax/training/exported_step.py)
    export_step: bool = True
    # a resumed run loads those programs on a background thread from its start, while it restores
    # the state and reads its first batch (exported_step.StepPrewarmer)
    prewarm_step: bool = True
    # a fresh run starts from these weights (a shipped model's name, an export file or a workdir;
    # same architecture) with a new optimizer; "" = random init. Ignored when resuming.
    init_from: str = ""
    # take only init_from's parameters whose path and shape this model shares (e.g. a GeoTransformer
    # or PEAL model from a PSReg one: all but the FFNs / MoEs and the prior embedding); the others
    # keep their fresh init, and WORKDIR/init_from.json lists both
    init_from_partial: bool = False
    # with init_from_partial: a MoE whose layer has a dense FFN in init_from starts every expert as a
    # copy of it (sparse upcycling; the output weights scaled by E, since the gate is ~1/E at init),
    # so a PSReg or vanilla-MoE model fine-tunes from a GeoTransformer or PEAL one without fresh experts
    init_upcycle: bool = False

    def __post_init__(self):
        w = "train."
        for name in ("num_steps", "log_every", "ckpt_every", "max_to_keep", "eval_pairs"):
            checks.integer_at_least(w + name, getattr(self, name), 1)
        checks.positive(w + "max_seconds", self.max_seconds, optional=True)
        checks.integer_at_least(w + "eval_every", self.eval_every, 1, optional=True)
        checks.choice(w + "best_metric", self.best_metric, ("loss", "rre_median", "rte_median", "rr_error"))
        if self.init_upcycle and not self.init_from_partial:
            checks.fail(w + "init_upcycle", True, "only with train.init_from_partial = True (experts and FFN differ in shape)")


@dataclasses.dataclass(frozen=True)
class MeshConfig:
    """How training spreads over devices: the global batch (data.batch_size pairs) is split over
    every device of every process; expert_parallel > 1 also splits each SwitchMoE's experts over
    a mesh axis of that size (devices = data x expert_parallel), tokens exchanged by all-to-all."""

    expert_parallel: int = 1

    def __post_init__(self):
        checks.integer_at_least("mesh.expert_parallel", self.expert_parallel, 1)


# evaluation rows: model = this config's network; fpfh_ransac / fpfh_sc2: FPFH correspondences solved by
# RANSAC / by spectral consistency (SC2-PCR's estimator); icp from the identity. The default leaves fpfh_sc2 out
METHODS = ("model", "fpfh_ransac", "fpfh_sc2", "icp")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    max_pairs: int | None = None  # per split; None = all
    methods: tuple[str, ...] = ("model", "fpfh_ransac", "icp")  # any of METHODS
    ransac_samples: tuple[int, ...] = (5000, 2500, 1000, 500, 250)  # 3DMatch-like: RANSAC on the top-N matches
    ransac_distance: float = 0.05
    ransac_iterations: int = 50000  # Open3D RANSAC (the papers' "RANSAC-50k")
    ransac_confidence: float = 0.999
    fpfh_voxel: float = 0.05  # the FPFH + RANSAC baseline (and the fpfh prior); tune: psreg-tune-baselines
    fpfh_normal_factor: float = 2.0  # normals within this many voxels
    fpfh_feature_factor: float = 5.0  # FPFH within this many voxels
    fpfh_orient: str = "none"  # normal signs: none (Open3D's, pose-dependent) | centroid (towards the centroid)
    # the FPFH voxel from the clouds: fpfh_voxel grown x1.5 (at most 3 times) until the larger cloud has at
    # most this many points on it (baselines.adaptive_voxel); 0 = fpfh_voxel as set
    fpfh_max_points: int = 0
    icp_distance: float = 0.1  # point-to-plane ICP from identity: max correspondence distance
    # 3DMatch: folder of <split>/<scene>/gt.log + gt.info (the official benchmark files; "" = use
    # <data.root>/metadata/benchmarks when it exists); every row then gets the official recall
    # ("rr_official") by scoring the est.log files written
    benchmark_dir: str = ""
    success_rre: float = 5.0  # objects: success at RRE < 5 deg and RTE < 0.1 x object radius
    success_rte: float = 0.1
    rr_rmse: float = 0.2  # scans: registered when the RMSE under T_gt^-1 T_est is below this (m)
    inlier_radius: float = 0.1  # scans: IR counts correspondences within this under T_gt (m)
    fmr_inlier_ratio: float = 0.05  # scans: FMR counts pairs with IR above this
    # a registration whose fitness (psreg_jax.registration.confidence) is below this is reported valid=False;
    # calibrate on a validation split: experiments/calibrate_confidence.py
    min_fitness: float = 0.0
    # ... and one whose fitness margin over a different pose is below this
    min_margin: float = 0.0
    # confidence = sigmoid(w0 + w1 fitness + w2 margin + w3 inlier ratio) (psreg_jax.registration.confidence), the
    # weights fitted on validation pairs (experiments/calibrate_confidence.py --fit); () = none (NaN)
    confidence_weights: tuple[float, ...] = ()
    # ... and one whose confidence is below this is reported valid=False
    min_confidence: float = 0.0

    def __post_init__(self):
        w = "eval."
        checks.integer_at_least(w + "max_pairs", self.max_pairs, 1, optional=True)
        for m in self.methods:
            checks.choice(w + "methods", m, METHODS)
        for k in self.ransac_samples:
            checks.integer_at_least(w + "ransac_samples", k, 3)
        for name in ("ransac_distance", "fpfh_voxel", "fpfh_normal_factor", "fpfh_feature_factor", "icp_distance", "success_rre", "success_rte", "rr_rmse",
                     "inlier_radius"):
            checks.positive(w + name, getattr(self, name))
        checks.integer_at_least(w + "ransac_iterations", self.ransac_iterations, 1)
        checks.number(w + "ransac_confidence", self.ransac_confidence, lo=0.0, lo_open=True, hi=1.0)
        checks.fraction(w + "fmr_inlier_ratio", self.fmr_inlier_ratio)
        checks.fraction(w + "min_fitness", self.min_fitness)
        checks.fraction(w + "min_margin", self.min_margin)
        checks.fraction(w + "min_confidence", self.min_confidence)
        if len(self.confidence_weights) not in (0, 4):
            checks.fail(w + "confidence_weights", self.confidence_weights,
                        "() or 4 numbers (a bias, then the weights of fitness, margin and inlier ratio)")
        checks.choice(w + "fpfh_orient", self.fpfh_orient, ("none", "centroid"))
        checks.integer_at_least(w + "fpfh_max_points", self.fpfh_max_points, 0)


@dataclasses.dataclass(frozen=True)
class LossConfig:
    coarse_weight: float = 1.0
    fine_weight: float = 1.0
    # Switch load-balancing: the paper writes L = L_c + L_f + L_g with coefficient 1; Switch's L_g
    # carries its own alpha = 0.01, which is this weight (summed over PSMoE layers)
    balance_weight: float = 0.01
    router_z_weight: float = 0.0
    # overlap-aware circle loss (spec 5.1; 3DMatch and ModelNet alike)
    positive_margin: float = 0.1
    negative_margin: float = 1.4
    positive_optimal: float = 0.1
    negative_optimal: float = 1.4
    log_scale: float = 24.0
    positive_overlap: float = 0.1
    positive_radius: float = 0.05  # point-matching NLL: ground-truth matches within this (spec 5.2)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in ("log_scale", "positive_radius"):
                checks.positive(f"loss.{f.name}", v)
            else:
                checks.number(f"loss.{f.name}", v, lo=0.0)


# ---- surface <-> typed: the names users type, mapped once
