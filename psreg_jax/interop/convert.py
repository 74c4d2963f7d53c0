"""Official GeoTransformer checkpoints and collates -> psreg-jax parameters and batches.

* `convert_state_dict`: a PyTorch `state_dict` (names as the official model prints them, NumPy
  values) -> Flax variables {"params", "constants"}, checked entry by entry against the model's
  own variable tree: any unmapped, missing or mis-shaped entry raises `CheckpointMismatchError`.
* `load_torch_checkpoint`: reader for `.pth` / `.pth.tar` files (torch-free; torch only as fallback).
* `batch_from_stacked`: the reference's stack-mode collate (ref rows then src rows, global
  indices, shadow = total count) -> our padded per-cloud layout.
* `stacked_from_pair`: the reverse, a `PairPyramid` -> the reference's stack-mode arrays (to feed
  the official model the very pyramid we use, e.g. in experiments/bench_official.py).
"""

from __future__ import annotations

import pathlib
from typing import Any, Mapping

import numpy as np

from psreg_jax.batch import PyramidArrays
from psreg_jax.data.pth import PthError, read_pth
from psreg_jax.geometry.partition import point_to_node_partition
from psreg_jax.geometry.pyramid import PyramidConfig
from psreg_jax.model.config import ModelConfig

_PARAM_BUFFERS = {"div_term"}  # torch buffers we recompute (checked, not stored)


class CheckpointMismatchError(ValueError):
    """A checkpoint does not fit the model it is loaded into."""


def torch_name_to_path(name: str) -> tuple[tuple[str, ...], str, bool]:
    """Map a state_dict name to (flax path, collection, transpose).

    backbone.encoder1_2.unary1.norm.norm.weight -> (backbone, encoder1_2, unary1, norm, scale)
    transformer.transformer.layers.3.attention.linear.weight -> (..., layers_3, attention, linear, kernel)
    """
    parts = name.split(".")
    out: list[str] = []
    i = 0
    while i < len(parts) - 1:
        p = parts[i]
        if p == "layers" and i + 1 < len(parts) - 1 and parts[i + 1].isdigit():
            out.append(f"layers_{parts[i + 1]}")
            i += 2
            continue
        if p.startswith("norm") and parts[i + 1] == "norm" and i + 2 == len(parts) - 1:
            # GroupNorm wrapper (norm / norm_conv) around nn.GroupNorm: one level in Flax
            out.append(p)
            i += 2
            continue
        out.append(p)
        i += 1
    leaf = parts[-1]
    if leaf == "kernel_points":
        return tuple(out) + ("kernel_points",), "constants", False
    if leaf == "weight":
        is_norm = bool(out) and out[-1].startswith("norm")
        return tuple(out) + (("scale",) if is_norm else ("kernel",)), "params", not is_norm
    return tuple(out) + (leaf,), "params", False


def _flatten(tree: Mapping[str, Any], prefix=()) -> dict[tuple[str, ...], Any]:
    flat = {}
    for k, v in tree.items():
        if isinstance(v, Mapping):
            flat.update(_flatten(v, prefix + (k,)))
        else:
            flat[prefix + (k,)] = v
    return flat


def _unflatten(flat: Mapping[tuple[str, ...], Any]) -> dict:
    tree: dict = {}
    for path, v in flat.items():
        node = tree
        for k in path[:-1]:
            node = node.setdefault(k, {})
        node[path[-1]] = v
    return tree


def convert_state_dict(state_dict: Mapping[str, np.ndarray], target: Mapping[str, Any]) -> dict:
    """Convert an official state_dict into variables shaped like `target`.

    Args:
      state_dict: name -> array (torch tensors must be converted with .numpy() first).
      target: the model's variables, or their `jax.eval_shape` (anything with .shape).

    Raises:
      CheckpointMismatchError naming every unmapped, missing or mis-shaped entry.
    """
    targets = {
        (col,) + path: leaf
        for col in ("params", "constants")
        for path, leaf in _flatten(target.get(col, {})).items()
    }
    out: dict[tuple[str, ...], np.ndarray] = {}
    problems: list[str] = []
    for name, value in state_dict.items():
        value = np.asarray(value)
        if name.split(".")[-1] in _PARAM_BUFFERS:
            continue
        path, col, transpose = torch_name_to_path(name)
        key = (col,) + path
        if key not in targets:
            problems.append(f"unmapped entry {name!r} (no model variable {'/'.join(key)})")
            continue
        if transpose:
            value = value.T
        want = tuple(targets[key].shape)
        if value.shape != want:
            problems.append(f"{name!r}: shape {value.shape} does not fit {'/'.join(key)} {want}")
            continue
        out[key] = value.astype(np.float32)
    missing = sorted("/".join(k) for k in targets if k not in out)
    problems += [f"model variable {m} has no checkpoint entry" for m in missing]
    if problems:
        shown = "\n  ".join(problems[:20])
        more = f"\n  ... and {len(problems) - 20} more" if len(problems) > 20 else ""
        raise CheckpointMismatchError(f"checkpoint does not fit the model:\n  {shown}{more}")
    tree = _unflatten(out)
    return {"params": tree.get("params", {}), "constants": tree.get("constants", {})}


def _reference_sections(config: Mapping[str, Any]):
    m = config["model"] if "backbone" not in config else config
    return m, m["backbone"], m["geotransformer"], m["coarse_matching"], m["fine_matching"], m.get("model", {})


def pyramid_from_reference(config: Mapping[str, Any]):
    """The `PyramidConfig` (shared geometry) of a reference config (the parity fixtures' layout).

    `fine_stage` is not part of the reference config (it is fixed per experiment: 3DMatch uses
    stage 1, ModelNet stage 0); pass it in `config["fine_stage"]` or it defaults to 1.
    """
    _, bb, _, _, _, mm = _reference_sections(config)
    pre = config.get("preprocessing", {})
    kw = {"num_stages": bb["num_stages"], "fine_stage": int(config.get("fine_stage", 1)),
          "patch_size": mm.get("num_points_in_patch", 64),
          "init_voxel_size": pre.get("init_voxel_size", bb.get("init_voxel_size", 0.025))}
    if "init_radius" in bb or "init_search_radius" in pre:
        kw["init_radius"] = pre.get("init_search_radius", bb.get("init_radius"))
    if "neighbor_limits" in pre:
        kw["neighbor_limits"] = tuple(pre["neighbor_limits"])
    elif bb["num_stages"] != 4:
        kw["neighbor_limits"] = (38,) * bb["num_stages"]
    return PyramidConfig(**kw)


def model_config_from_reference(config: Mapping[str, Any], geometry=None):
    """A `ModelConfig` from a reference config (geometry: its `pyramid_from_reference` by default)."""
    _, bb, gt, cm, fm, mm = _reference_sections(config)
    if fm.get("use_dustbin") or fm.get("use_global_score"):
        raise ValueError("fine_matching.use_dustbin / use_global_score = true are not supported")
    if fm.get("correspondence_limit") is not None:
        raise ValueError("fine_matching.correspondence_limit is not supported (the 3DMatch config uses none)")
    if gt.get("input_dim") not in (None, bb["init_dim"] * 2 ** bb["num_stages"]):
        raise ValueError(f"geotransformer.input_dim {gt['input_dim']} != backbone coarse width")
    geometry = geometry or pyramid_from_reference(config)
    if abs(geometry.radius - bb["init_radius"]) > 1e-9:
        raise ValueError(f"backbone.init_radius {bb['init_radius']} != the pyramid's radius {geometry.radius}")
    return ModelConfig(
        geometry=geometry, init_dim=bb["init_dim"], backbone_output_dim=bb["output_dim"],
        kernel_size=bb["kernel_size"], init_sigma=bb["init_sigma"], group_norm=bb["group_norm"],
        transformer_hidden_dim=gt["hidden_dim"], transformer_output_dim=gt["output_dim"],
        num_heads=gt["num_heads"], blocks=tuple(gt["blocks"]), sigma_d=gt["sigma_d"],
        sigma_a=gt["sigma_a"], angle_k=gt["angle_k"], reduction_a=gt["reduction_a"],
        num_correspondences=cm["num_correspondences"], dual_normalization=cm["dual_normalization"],
        num_sinkhorn_iterations=mm.get("num_sinkhorn_iterations", 100),
        fine_topk=fm["topk"], fine_mutual=fm["mutual"], confidence_threshold=fm["confidence_threshold"],
        acceptance_radius=fm["acceptance_radius"], correspondence_threshold=fm["correspondence_threshold"],
        num_refinement_steps=fm["num_refinement_steps"],
    )


def load_torch_checkpoint(path: str | pathlib.Path) -> dict[str, np.ndarray]:
    """Read an official `.pth`/`.pth.tar` checkpoint (its `model` entry) as NumPy arrays.

    Uses psreg-jax's torch-free reader; only if that refuses the file and torch is installed
    does it fall back to `torch.load`.
    """
    path = pathlib.Path(path)
    try:
        obj = read_pth(path)
    except PthError as exc:
        try:
            import torch  # torch is optional: only for a checkpoint that holds torch objects
        except ImportError:
            raise exc from None
        obj = torch.load(path, map_location="cpu", weights_only=False)
        obj = {k: v.detach().cpu().numpy() if hasattr(v, "detach") else v
               for k, v in (obj.get("model", obj) if isinstance(obj, dict) else obj).items()}
        return obj
    state = obj.get("model", obj) if isinstance(obj, dict) else obj
    if not isinstance(state, dict):
        raise CheckpointMismatchError(f"{path}: expected a state_dict (or a dict with 'model'), got {type(state).__name__}")
    return {k: np.asarray(v) for k, v in state.items()}


def batch_from_stacked(
    inputs: Mapping[str, np.ndarray],
    num_stages: int,
    fine_stage: int,
    patch_size: int,
    sizes: list[int] | None = None,
) -> PyramidArrays:
    """Re-lay a reference stack-mode collate as the PyramidArrays of one padded pair (cloud axis [2]).

    Point order is kept, so row r of cloud c here is row r of that cloud in the reference.
    """
    lengths = [np.asarray(inputs[f"lengths_{s}"]).astype(np.int64) for s in range(num_stages)]
    sizes = sizes or [int(max(l)) for l in lengths]
    totals = [int(l.sum()) for l in lengths]

    def split_points(s):
        p = np.asarray(inputs[f"points_{s}"], dtype=np.float32)
        n0 = lengths[s][0]
        return [p[:n0], p[n0:]]

    def split_table(name, q_stage, s_stage):
        t = np.asarray(inputs[name]).astype(np.int64)
        n0 = lengths[q_stage][0]
        out = []
        for c, rows in enumerate((slice(0, n0), slice(n0, None))):
            local = t[rows] - (0 if c == 0 else lengths[s_stage][0])
            shadow = (t[rows] >= totals[s_stage]) | (local < 0) | (local >= lengths[s_stage][c])
            local = np.where(shadow, sizes[s_stage], local)
            pad = np.full((sizes[q_stage], t.shape[1]), sizes[s_stage], dtype=np.int32)
            pad[: local.shape[0]] = local
            out.append(pad)
        return np.stack(out)

    def pad_rows(a, rows, fill=0):
        o = np.full((rows,) + a.shape[1:], fill, dtype=a.dtype)
        o[: a.shape[0]] = a
        return o

    f, k = fine_stage, num_stages - 1
    p2n, nmask, knn, kmask = [], [], [], []
    fine, coarse = split_points(f), split_points(k)
    for c in range(2):
        part = point_to_node_partition(fine[c], coarse[c], patch_size)
        p2n.append(pad_rows(part.point_to_node, sizes[f], sizes[k]))
        nmask.append(pad_rows(part.node_masks, sizes[k], False))
        idx = np.where(part.node_knn_masks, part.node_knn_indices, sizes[f]).astype(np.int32)
        knn.append(pad_rows(idx, sizes[k], sizes[f]))
        kmask.append(pad_rows(part.node_knn_masks, sizes[k], False))
    return PyramidArrays(
        points=tuple(np.stack([pad_rows(p, sizes[s]) for p in split_points(s)]) for s in range(num_stages)),
        masks=tuple(np.stack([np.arange(sizes[s]) < lengths[s][c] for c in range(2)]) for s in range(num_stages)),
        neighbors=tuple(split_table(f"neighbors_{s}", s, s) for s in range(num_stages)),
        subsampling=tuple(split_table(f"subsampling_{s}", s + 1, s) for s in range(num_stages - 1)),
        upsampling=tuple(split_table(f"upsampling_{s}", s, s + 1) for s in range(num_stages - 1)),
        lengths=np.stack([[int(lengths[s][c]) for s in range(num_stages)] for c in range(2)]).astype(np.int32),
        point_to_node=np.stack(p2n), node_masks=np.stack(nmask), node_knn_indices=np.stack(knn),
        node_knn_masks=np.stack(kmask),
    )


def stacked_from_pair(pair, transform: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """A `PairPyramid` (unpadded, per cloud) -> the reference's stack-mode collate arrays.

    Names as the parity fixture's inputs.npz: points_s [Nr+Ns, 3] (ref rows, then src rows),
    lengths_s [2], neighbors_s / subsampling_s / upsampling_s with global row indices and the
    shadow index = the support stage's total count, features [N0, 1] of ones, transform [4, 4].
    """
    clouds = (pair.ref, pair.src)
    stages = len(pair.ref.points)
    lengths = [[c.lengths[s] for c in clouds] for s in range(stages)]

    def table(name, index, support):
        n_ref, total = lengths[support][0], sum(lengths[support])
        parts = []
        for c, cloud in enumerate(clouds):
            t = np.asarray(getattr(cloud, name)[index]).astype(np.int64)
            shadow = (t < 0) | (t >= lengths[support][c])
            parts.append(np.where(shadow, total, t + (n_ref if c else 0)))
        return np.concatenate(parts, axis=0)

    out: dict[str, np.ndarray] = {}
    for s in range(stages):
        out[f"points_{s}"] = np.concatenate([np.asarray(c.points[s], np.float32) for c in clouds], axis=0)
        out[f"lengths_{s}"] = np.asarray(lengths[s], np.int64)
        out[f"neighbors_{s}"] = table("neighbors", s, s)
        if s < stages - 1:
            out[f"subsampling_{s}"] = table("subsampling", s, s)
            out[f"upsampling_{s}"] = table("upsampling", s, s + 1)
    out["features"] = np.ones((sum(lengths[0]), 1), np.float32)
    out["transform"] = np.eye(4, dtype=np.float32) if transform is None else np.asarray(transform, np.float32)
    return out
