"""Numerical parity of psreg-jax against the official GeoTransformer on a fixture folder.

A fixture folder holds params.npz (the official state_dict), inputs.npz (its stack-mode collate),
outputs.npz (one forward pass) and config.json; see the fixture README. `run_parity` builds the
model from config.json, converts the weights, runs our jitted model on the fixture's inputs (padded
to bucket sizes, so padding is exercised too) and compares every stage that the fixture stores.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from psreg_jax.interop.convert import batch_from_stacked, convert_state_dict, model_config_from_reference
from psreg_jax.model.embedding import make_row_embedding, structure_indices
from psreg_jax.model.geotransformer import GeoTransformer
from psreg_jax.model.sinkhorn import log_optimal_transport

TOLERANCES = {
    "feature_rel": 1e-4,  # backbone / transformer features, relative to the largest magnitude
    "normalised_abs": 1e-5,  # L2-normalised coarse features
    "d_indices_diag_abs": 5e-3,  # the reference's distance formula leaves up to ~2e-3 on the diagonal
    "index_abs": 1e-4,  # distance (off-diagonal) and angle indices
    "embedding_abs": 2e-3,
    "score_rel": 1e-4,  # superpoint matching scores
    "log_score_abs": 1e-4,  # Sinkhorn log-assignment, valid entries
    "masked_max": -1e11,  # Sinkhorn entries of padded slots must stay below this
    "prob_abs": 1e-4,  # final correspondence scores
    "set_fraction": 0.99,  # index outputs, compared as sets
    "rotation_deg": 0.05,
    "translation_m": 5e-4,
}


def _rel(a, b) -> dict:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    err = float(np.max(np.abs(a - b))) if a.size else 0.0
    scale = float(np.max(np.abs(b))) if b.size else 0.0
    return {"max_abs": err, "max_rel": err / max(scale, 1e-12)}


def _entry(value: float, tol: float, key: str, extra: dict | None = None, below: bool = True) -> dict:
    ok = bool(value <= tol) if below else bool(value >= tol)
    return {key: value, "tolerance": tol, "ok": ok, **(extra or {})}


def _compare(stages: dict, key: str, ours, theirs, tol: float, metric: str = "max_rel") -> None:
    """stages[key]: our array against the reference's, by `metric` (max_rel or max_abs) within `tol`."""
    e = _rel(ours, theirs)
    stages[key] = _entry(e[metric], tol, metric, e)


def _set_fraction(ours: set, theirs: set) -> float:
    if not ours and not theirs:
        return 1.0
    return len(ours & theirs) / max(len(ours | theirs), 1)


def _split(stacked: np.ndarray, n_ref: int) -> tuple[np.ndarray, np.ndarray]:
    return stacked[:n_ref], stacked[n_ref:]


@dataclasses.dataclass
class _ParityRun:
    """One forward pass of our model on a fixture, and what the stage comparisons need."""

    tol: dict
    outputs: dict
    batch: Any  # PyramidArrays
    out: dict
    inter: dict
    variables: dict
    cfg: Any  # ModelConfig
    lengths: list
    n_fine: tuple
    n_c: list
    c_stage: int
    sizes: list


def _load_fixture(fixture_dir: pathlib.Path) -> tuple[dict, dict, dict, dict]:
    for name in ("config.json", "params.npz", "inputs.npz", "outputs.npz"):
        if not (fixture_dir / name).is_file():
            raise FileNotFoundError(f"fixture {fixture_dir} has no {name}")
    config = json.loads((fixture_dir / "config.json").read_text())
    return (config, dict(np.load(fixture_dir / "inputs.npz")), dict(np.load(fixture_dir / "outputs.npz")),
            dict(np.load(fixture_dir / "params.npz")))


def _forward(fixture_dir: pathlib.Path, tol: dict, dtype: str = "float32") -> _ParityRun:
    config, inputs, outputs, state = _load_fixture(fixture_dir)
    num_stages = config["model"]["backbone"]["num_stages"]
    lengths = [np.asarray(inputs[f"lengths_{s}"]) for s in range(num_stages)]
    n_fine = (outputs["ref_feats_f"].shape[0], outputs["src_feats_f"].shape[0])
    fine = [s for s in range(num_stages) if tuple(lengths[s]) == n_fine]
    if not fine:
        raise ValueError(f"no stage has the fine point counts {n_fine} of outputs.npz")
    cfg = model_config_from_reference({**config, "fine_stage": fine[0]}).replace(dtype=dtype)
    sizes = [128 * math.ceil(int(max(l)) / 128) for l in lengths]  # padding is part of the test
    batch = batch_from_stacked(inputs, num_stages, cfg.fine_stage, cfg.num_points_in_patch, sizes)
    model = GeoTransformer(cfg)
    target = jax.eval_shape(lambda: model.init(jax.random.key(0), batch))
    variables = convert_state_dict(state, target)
    out, inter = jax.jit(lambda v, b: model.apply(v, b, mutable=["intermediates"]))(variables, batch)
    c_stage = num_stages - 1
    return _ParityRun(tol, outputs, batch, jax.tree.map(np.asarray, out),
                      jax.tree.map(np.asarray, inter["intermediates"]), variables, cfg, lengths, n_fine,
                      [int(x) for x in lengths[c_stage]], c_stage, sizes)


def run_parity(fixture_dir: str | pathlib.Path, tolerances: dict | None = None,
               dtype: str = "float32") -> dict[str, Any]:
    """Compare every stage the fixture stores; {"ok", "failed", "stages", ...}. dtype: the
    model's compute dtype (bfloat16: how far mixed precision moves each stage; its tolerances
    are the float32 ones, so failures there measure bf16, not a bug)."""
    fixture_dir = pathlib.Path(fixture_dir)
    run = _forward(fixture_dir, {**TOLERANCES, **(tolerances or {})}, dtype)
    stages: dict[str, dict] = {}
    for compare in (_backbone_stages, _embedding_stages, _transformer_stages, _patches_stages, _matching_stages, _sinkhorn_stages,
                    _end_to_end_stages, _final_stages):
        stages.update(compare(run))
    return {
        "fixture": str(fixture_dir),
        "dtype": dtype,
        "padded_sizes": run.sizes,
        "ok": all(s["ok"] for s in stages.values()),
        "failed": [k for k, s in stages.items() if not s["ok"]],
        "stages": stages,
    }


def _backbone_stages(run: "_ParityRun") -> dict[str, dict]:
    """backbone, block by block"""
    tol = run.tol
    outputs = run.outputs
    out = run.out
    lengths = run.lengths
    n_fine = run.n_fine
    n_c = run.n_c
    stages: dict[str, dict] = {}
    bb = run.inter["backbone"]
    for key in sorted(k for k in outputs if k.startswith("backbone/") and not k.startswith("backbone/rows_")):
        block = key[len("backbone/"):].split("@")[0]
        if block in ("ref_feats_c", "src_feats_c"):
            continue
        if block.endswith(".KPConv"):
            ours_full = bb[block[: -len(".KPConv")]]["out:KPConv"][0]
            block = block[: -len(".KPConv")]
        else:
            ours_full = bb[f"out:{block}"][0]
        head = block.replace("encoder", "").replace("decoder", "")
        stage = int(head.split("_")[0]) - 1
        n_ref = int(lengths[stage][0])
        stacked = np.concatenate([ours_full[0, :n_ref], ours_full[1, : lengths[stage][1]]])
        if "@rows" in key:
            stacked = stacked[outputs[f"backbone/rows_{stage}"]]
        _compare(stages, key, stacked, outputs[key], tol["feature_rel"])
    for c, name in enumerate(("ref", "src")):
        _compare(stages, f"backbone/{name}_feats_c", out["backbone_feats_c"][c, : n_c[c]],
                 outputs[f"backbone/{name}_feats_c"], tol["feature_rel"])
        _compare(stages, f"{name}_feats_f", out["feats_f"][c, : n_fine[c]],
                 outputs[f"{name}_feats_f"], tol["feature_rel"])
    return stages


def _embedding_stages(run: "_ParityRun") -> dict[str, dict]:
    """geometric structure embedding: distance / angle indices and embedding rows"""
    tol, outputs, batch, cfg, n_c, c_stage = run.tol, run.outputs, run.batch, run.cfg, run.n_c, run.c_stage
    stages: dict[str, dict] = {}
    pts_c, mask_c = jnp.asarray(batch.points[c_stage]), jnp.asarray(batch.masks[c_stage])
    d_idx, a_idx = map(np.asarray, structure_indices(pts_c, mask_c, cfg.sigma_d, cfg.sigma_a, cfg.angle_k))
    emb_params = run.variables["params"]["transformer"]["embedding"]
    rows_fn = make_row_embedding(
        pts_c, mask_c,
        (emb_params["proj_d"]["kernel"], emb_params["proj_d"]["bias"]),
        (emb_params["proj_a"]["kernel"], emb_params["proj_a"]["bias"]),
        hidden_dim=cfg.transformer_hidden_dim, sigma_d=cfg.sigma_d, sigma_a=cfg.sigma_a,
        angle_k=cfg.angle_k, reduction_a=cfg.reduction_a, mode=cfg.embedding_mode,
        table_size=cfg.embedding_table_size,
    )
    for c, name in enumerate(("ref", "src")):
        n = n_c[c]
        ref_d = outputs.get(f"transformer/{name}_d_indices")
        if ref_d is not None:
            diff = np.abs(d_idx[c, :n, :n] - ref_d)
            diag = float(np.max(np.diag(diff)))
            off = float(np.max(diff - np.diag(np.diag(diff))))
            stages[f"transformer/{name}_d_indices"] = {
                "max_abs_offdiag": off, "max_abs_diag": diag, "tolerance": tol["index_abs"],
                "tolerance_diag": tol["d_indices_diag_abs"],
                "ok": off <= tol["index_abs"] and diag <= tol["d_indices_diag_abs"],
            }
        ref_a = outputs.get(f"transformer/{name}_a_indices")
        if ref_a is not None:
            _compare(stages, f"transformer/{name}_a_indices", a_idx[c, :n, :n], ref_a, tol["index_abs"], "max_abs")
    emb_key = next((k for k in ("transformer/ref_embeddings", "transformer/ref_embeddings_first_rows")
                    if k in outputs), None)
    if emb_key is not None:
        ref_emb = outputs[emb_key]
        r = np.asarray(rows_fn(jnp.arange(ref_emb.shape[0])))[0, :, : n_c[0]]
        _compare(stages, emb_key, r, ref_emb, tol["embedding_abs"], "max_abs")
    return stages


def _transformer_stages(run: "_ParityRun") -> dict[str, dict]:
    """transformer layers and outputs"""
    tol, outputs, out, cfg, n_c = run.tol, run.outputs, run.out, run.cfg, run.n_c
    stages: dict[str, dict] = {}
    layers = run.inter["transformer"]["transformer"]
    for i in range(len(cfg.blocks)):
        ours = layers[f"out:layer{i}"][0]
        for c, name in enumerate(("ref", "src")):
            key = f"transformer/layer{i}_{name}"
            if key in outputs:
                _compare(stages, key, ours[c, : n_c[c]], outputs[key], tol["feature_rel"])
    for c, name in enumerate(("ref", "src")):
        _compare(stages, f"transformer/{name}_feats_out", out["feats_c_raw"][c, : n_c[c]],
                 outputs[f"transformer/{name}_feats_out"], tol["feature_rel"])
        _compare(stages, f"{name}_feats_c", out["feats_c"][c, : n_c[c]],
                 outputs[f"{name}_feats_c"], tol["normalised_abs"], "max_abs")
    return stages


def _patches_stages(run: "_ParityRun") -> dict[str, dict]:
    """patches (geometry on the fixture's own points)"""
    tol = run.tol
    outputs = run.outputs
    batch = run.batch
    n_fine = run.n_fine
    n_c = run.n_c
    stages: dict[str, dict] = {}
    for c, name in enumerate(("ref", "src")):
        p2n = batch.point_to_node[c, : n_fine[c]]
        mism = int(np.sum(p2n != outputs[f"{name}_point_to_node"]))
        stages[f"{name}_point_to_node"] = _entry(mism, 0, "mismatches")
        knn, kmask = batch.node_knn_indices[c], batch.node_knn_masks[c]
        fk, fm = outputs[f"{name}_node_knn_indices"], outputs[f"{name}_node_knn_masks"]
        same = np.mean([set(knn[j][kmask[j]].tolist()) == set(fk[j][fm[j]].tolist()) for j in range(n_c[c])])
        stages[f"{name}_node_knn_sets"] = _entry(float(same), tol["set_fraction"], "fraction_identical",
                                                 below=False)
    return stages


def _node_pairs(run: "_ParityRun"):
    valid = run.out["node_corr_valid"]
    ours = list(zip(run.out["ref_node_corr_indices"][valid].tolist(), run.out["src_node_corr_indices"][valid].tolist()))
    fix = list(zip(run.outputs["ref_node_corr_indices"].tolist(), run.outputs["src_node_corr_indices"].tolist()))
    return valid, ours, fix


def _matching_stages(run: "_ParityRun") -> dict[str, dict]:
    """superpoint matching"""
    tol = run.tol
    outputs = run.outputs
    out = run.out
    stages: dict[str, dict] = {}
    valid, ours_pairs, fix_pairs = _node_pairs(run)
    frac = _set_fraction(set(ours_pairs), set(fix_pairs))
    stages["node_correspondences"] = _entry(frac, tol["set_fraction"], "fraction_identical",
                                            {"ours": len(ours_pairs), "reference": len(fix_pairs)}, below=False)
    _compare(stages, "node_corr_scores", np.sort(out["node_corr_scores"][valid])[::-1],
             outputs["node_corr_scores"], tol["score_rel"])
    return stages


def _sinkhorn_stages(run: "_ParityRun") -> dict[str, dict]:
    """Sinkhorn in isolation: the fixture's own score matrices and masks"""
    tol = run.tol
    outputs = run.outputs
    cfg = run.cfg
    stages: dict[str, dict] = {}
    alpha = run.variables["params"]["optimal_transport"]["alpha"]
    key = next((k for k in outputs if k.startswith("sinkhorn_input_scores")), None)
    if key is not None:
        scores = outputs[key]
        nf = scores.shape[0]
        rm, cm = outputs["ref_node_corr_knn_masks"][:nf], outputs["src_node_corr_knn_masks"][:nf]
        la = np.asarray(log_optimal_transport(jnp.asarray(scores), jnp.asarray(rm), jnp.asarray(cm), alpha,
                                              cfg.num_sinkhorn_iterations, domain=cfg.sinkhorn_domain))
        ref_la = outputs["matching_scores"][:nf]
        finite = ref_la > tol["masked_max"]
        e = _rel(la[finite], ref_la[finite])
        pattern = bool(np.array_equal(finite, la > tol["masked_max"]))
        stages["sinkhorn(fixture inputs)"] = _entry(e["max_abs"], tol["log_score_abs"], "max_abs",
                                                     {**e, "masked_pattern_equal": pattern})
        stages["sinkhorn(fixture inputs)"]["ok"] &= pattern
    return stages


def _end_to_end_stages(run: "_ParityRun") -> dict[str, dict]:
    """end to end: Sinkhorn output for node pairs whose patches coincide slot by slot"""
    tol = run.tol
    outputs = run.outputs
    batch = run.batch
    out = run.out
    stages: dict[str, dict] = {}
    valid, ours_pairs, fix_pairs = _node_pairs(run)
    pos = {p: i for i, p in enumerate(ours_pairs)}
    errs, compared = [], 0
    for j, pair in enumerate(fix_pairs):
        i = pos.get(pair)
        if i is None:
            continue
        r_same = np.array_equal(batch.node_knn_indices[0][pair[0]][outputs["ref_node_corr_knn_masks"][j]],
                                outputs["ref_node_corr_knn_indices"][j][outputs["ref_node_corr_knn_masks"][j]])
        s_same = np.array_equal(batch.node_knn_indices[1][pair[1]][outputs["src_node_corr_knn_masks"][j]],
                                outputs["src_node_corr_knn_indices"][j][outputs["src_node_corr_knn_masks"][j]])
        if not (r_same and s_same):
            continue
        ref_la, la = outputs["matching_scores"][j], out["matching_scores"][np.flatnonzero(valid)[i]]
        finite = ref_la > tol["masked_max"]
        errs.append(float(np.max(np.abs(la[finite] - ref_la[finite]))))
        compared += 1
    stages["matching_scores(end to end)"] = _entry(max(errs) if errs else 0.0, tol["log_score_abs"], "max_abs",
                                                   {"patches_compared": compared, "patches": len(fix_pairs)})
    return stages


def _final_stages(run: "_ParityRun") -> dict[str, dict]:
    """final correspondences and transform"""
    tol = run.tol
    outputs = run.outputs
    out = run.out
    stages: dict[str, dict] = {}
    cv = out["corr_valid"]
    key_of = lambda r, s: (tuple(np.round(r, 5)), tuple(np.round(s, 5)))
    ours_corr = {key_of(r, s): w for r, s, w in zip(out["ref_corr_points"][cv], out["src_corr_points"][cv],
                                                     out["corr_scores"][cv])}
    fix_corr = {key_of(r, s): w for r, s, w in zip(outputs["ref_corr_points"], outputs["src_corr_points"],
                                                    outputs["corr_scores"])}
    frac = _set_fraction(set(ours_corr), set(fix_corr))
    stages["correspondences"] = _entry(frac, tol["set_fraction"], "fraction_identical",
                                       {"ours": len(ours_corr), "reference": len(fix_corr)}, below=False)
    common = sorted(set(ours_corr) & set(fix_corr))
    err = max((abs(float(ours_corr[k]) - float(fix_corr[k])) for k in common), default=0.0)
    stages["corr_scores"] = _entry(err, tol["prob_abs"], "max_abs", {"compared": len(common)})
    t_ours, t_ref = out["transform"].astype(np.float64), outputs["estimated_transform"].astype(np.float64)
    # the angle between two rotations from their chordal distance, |R1 - R2|_F = 2 sqrt(2) sin(theta / 2):
    # acos of the trace cannot resolve angles below ~0.02 deg from float32 matrices (1 - 6e-8)
    chord = float(np.linalg.norm(t_ours[:3, :3] - t_ref[:3, :3]))
    rot_err = math.degrees(2.0 * math.asin(min(chord / (2.0 * math.sqrt(2.0)), 1.0)))
    stages["estimated_transform/rotation"] = _entry(rot_err, tol["rotation_deg"], "error_deg")
    stages["estimated_transform/translation"] = _entry(
        float(np.linalg.norm(t_ours[:3, 3] - t_ref[:3, 3])), tol["translation_m"], "error_m")
    stages["estimated_transform/valid"] = {"value": bool(out["valid"]), "ok": bool(out["valid"])}
    return stages
