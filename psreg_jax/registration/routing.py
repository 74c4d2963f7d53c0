"""Routing diagnostics (the paper's Fig. 3 claim made measurable) and expert-assignment pictures.

For a pair, `routing_agreement` gives, per PSMoE layer, the fraction of prior-matched superpoint
pairs whose two superpoints went to the same expert, and the same for ground-truth pairs.
"""

from __future__ import annotations

import pathlib
from typing import Any

import jax
import numpy as np

from psreg_jax.geometry import build_pair_pyramid, collate_pairs
from psreg_jax.priors.encode import prior_arrays
from psreg_jax.registration.inference import forward_pair
from psreg_jax.transforms import apply_transform_np


def moe_layer_metrics(moe: dict) -> dict[str, dict]:
    """{layer name: routing metrics (NumPy)} from a forward pass's outputs["moe"] (one pair)."""
    return {name: {k: np.asarray(v) for k, v in m.items()} for name, m in sorted(moe["layers"].items())}


def same_expert_fraction(expert_index: np.ndarray, ref_idx, src_idx, num_nodes: int) -> float:
    """expert_index [2 N] (ref tokens then src tokens); pairs (ref_idx, src_idx)."""
    ref_idx, src_idx = np.asarray(ref_idx), np.asarray(src_idx)
    if ref_idx.size == 0:
        return float("nan")
    return float(np.mean(expert_index[ref_idx] == expert_index[num_nodes + src_idx]))


def routing_agreement(moe: dict, num_nodes: int, prior_pairs=None, gt_pairs=None) -> dict[str, Any]:
    """Per layer of outputs["moe"]: same-expert fractions over prior pairs and ground-truth pairs
    ((ref, src) arrays), against the chance level sum_e load_e^2."""
    report = {}
    for name, aux in moe_layer_metrics(moe).items():
        row = {"expert_load": aux["expert_load"].tolist(), "dropped_fraction": float(aux["dropped_fraction"])}
        if prior_pairs is not None:
            row["prior_pairs_same_expert"] = same_expert_fraction(aux["expert_index"], *prior_pairs, num_nodes)
        if gt_pairs is not None:
            row["gt_pairs_same_expert"] = same_expert_fraction(aux["expert_index"], *gt_pairs, num_nodes)
        e = int(aux["expert_load"].shape[0])
        row["chance_same_expert"] = float(np.sum(aux["expert_load"] ** 2)) if e else float("nan")
        report[name] = row
    return report


def plot_expert_assignment(path, ref_nodes, src_nodes, expert_index, num_nodes: int, transform=None,
                           title: str = "expert assignment of superpoints") -> None:
    """PNG: superpoints of both clouds (src moved by `transform`, e.g. the ground truth) coloured
    by their expert in one PSMoE layer; ref as dots, src as crosses, viewed from above."""
    import matplotlib  # matplotlib (~0.5 s, a backend) only where a picture is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ref_nodes, src_nodes = np.asarray(ref_nodes), np.asarray(src_nodes)
    if transform is not None:
        src_nodes = apply_transform_np(src_nodes, transform)
    e_ref = expert_index[: ref_nodes.shape[0]]
    e_src = expert_index[num_nodes: num_nodes + src_nodes.shape[0]]
    fig, ax = plt.subplots(figsize=(6, 6), dpi=120)
    cmap = plt.get_cmap("tab10")
    ax.scatter(ref_nodes[:, 0], ref_nodes[:, 1], c=[cmap(i % 10) for i in e_ref], s=18, marker="o", label="ref")
    ax.scatter(src_nodes[:, 0], src_nodes[:, 1], c=[cmap(i % 10) for i in e_src], s=28, marker="x", label="src")
    ax.set_aspect("equal")
    ax.set_title(title)
    ax.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_experts(variables, cfg, path, target: np.ndarray, source: np.ndarray, prior_transform=None,
                 transform=None, layer: int = 0) -> pathlib.Path:
    """PNG of the superpoints of both clouds [N, 3], [M, 3] coloured by their expert in PSMoE layer
    `layer` (source moved by `transform`), from one forward pass of the model (`cfg`: its typed
    Config) under `prior_transform` [4, 4]."""
    if not cfg.model.moe.enabled:
        raise ValueError("this model has no PSMoE layers (model.moe = 'none'): no expert picture")
    pair = build_pair_pyramid(target, source, cfg.pyramid)
    prior = np.eye(4) if prior_transform is None else np.asarray(prior_transform, np.float64)
    priors = [prior_arrays(pair, prior, cfg.prior)] if cfg.model.needs_prior else None
    single = collate_pairs([pair], cfg.bucket, priors=priors).pair(0)
    out = jax.jit(lambda v, b: forward_pair(v, b, cfg.model)["moe"])(variables, single)
    layers = moe_layer_metrics(out)
    name = sorted(layers)[layer]
    plot_expert_assignment(path, pair.ref.points[-1], pair.src.points[-1], layers[name]["expert_index"],
                           single.pyramid.points[-1].shape[1], transform=transform,
                           title=f"experts of PSMoE layer {name}")
    return pathlib.Path(path)
