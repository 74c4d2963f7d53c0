"""experiments/ablation.py at a tiny budget: the prior model first, its priors in the other rows'
training, every row evaluated with the iterative passes, routing for the MoE rows, and a rerun
that resumes instead of retraining."""

import json
import pathlib
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "experiments"))


@pytest.mark.heavy  # two rows trained, dumped, evaluated and rerun: ~5 min here (make test-heavy)
def test_ablation_runs_at_a_tiny_budget_and_resumes(tmp_path, capsys):
    import ablation

    args = ["--config", str(REPO / "configs" / "test.py"), "--max-steps", "2", "--rows", "ordered",
            "--eval-pairs", "2", "--routing-pairs", "1", "--out", str(tmp_path), "--set", "model.blocks=('self','cross')",
            "--set", "data.eval_splits=('val',)", "--set", "train.ckpt_every=2"]
    assert ablation.main(args) == 0
    rows = json.loads((tmp_path / "ablation.json").read_text())
    assert [r["row"] for r in rows] == ["geotransformer", "ordered"]  # the prior model always first
    for r in rows:
        assert r["seed"] == 0 and r["steps"] == 2 and set(r["metrics"]) == {"val"}
        methods = r["metrics"]["val"]
        assert f"{r['row']} (LGR)" in methods and all(m["pairs"] == 2 for m in methods.values())
    assert "routing" in rows[1] and "routing" not in rows[0]
    layer = next(iter(rows[1]["routing"].values()))
    assert 0.0 <= layer["gt_pairs_same_expert"] <= 1.0 and 0.0 < layer["chance_same_expert"] <= 1.0
    # the other rows trained on the first model's priors, computed on the fly (synthetic pairs
    # are drawn per epoch), with the safeguard's rate logged
    metrics = [json.loads(l) for l in open(tmp_path / "ordered_s0" / "metrics.jsonl")]
    assert all("prior_safeguard_rate" in m for m in metrics)
    saved = json.loads((tmp_path / "ordered_s0" / "config.json").read_text())
    assert saved["prior"]["train_source"] == "model"
    assert saved["prior"]["model_checkpoint"].endswith("geotransformer_s0/prior_model.psreg")
    md = (tmp_path / "ablation.md").read_text()
    assert "| ordered | 0 | 2 |" in md and "routing" in md
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("row.json")}
    capsys.readouterr()
    assert ablation.main(args) == 0  # everything done: nothing retrained or re-evaluated
    assert "training in" not in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("row.json")} == before


def test_ablation_flags_are_checked():
    import ablation

    with pytest.raises(SystemExit):
        ablation.main(["--out", "x"])  # neither --budget-min nor --max-steps
    budget = ablation.Budget(pathlib.Path("/nonexistent"))
    assert budget.spent == 0.0


def test_scan_ablation_rows_train_from_scratch_on_dumped_priors():
    import argparse

    import ablation

    base = ablation.DEFAULT_BASE["packaged_scans"]
    args = argparse.Namespace(max_steps=5, set=[], iterations=7)
    prior = {"kind": "file", "root": "/priors"}
    cfg = ablation.row_config(base, "ordered", 1, args, prior)
    assert cfg.train.init_from == ""  # the base fine-tunes the object model; ablation rows do not
    assert cfg.data.crop_radius == 1.0 and cfg.train.num_steps == 5 and cfg.seed == 1
    assert (cfg.prior.train_source, cfg.prior.eval_source, cfg.prior.file_root) == ("file", "file", "/priors")
    assert cfg.model.moe.enabled and cfg.prior.iterations == 7
    first = ablation.row_config(base, "geotransformer", 1, args, None)
    assert not first.model.moe.enabled and first.prior.train_source == "none" and first.train.init_from == ""
    kept = ablation.row_config(base, "peal", 0, argparse.Namespace(max_steps=5, set=["train.init_from='objects'"], iterations=7), prior)
    assert kept.train.init_from == "objects"  # --set wins over the row defaults


def test_room_ablation_rows_fine_tune_one_first_model_on_its_given_priors():
    """--dataset rooms with --prior-model / --prior-root: every row's training priors from that
    model's dump, its estimate on each test pair, the passes of --iterations; with the upcycling
    flags every row starts from one dense model."""
    import argparse

    import ablation

    base = ablation.DEFAULT_BASE["rooms"]
    start = ["train.init_from='scans_geotransformer'", "train.init_from_partial=True", "train.init_upcycle=True"]
    args = argparse.Namespace(max_steps=300, set=start, iterations=3)
    prior = {"kind": "given", "root": "/priors", "checkpoint": "/first.psreg"}
    cfg = ablation.row_config(base, "ordered", 2, args, prior)
    assert cfg.data.dataset == "rooms" and cfg.seed == 2 and cfg.train.num_steps == 300
    assert (cfg.prior.train_source, cfg.prior.eval_source) == ("file", "model")
    assert (cfg.prior.file_root, cfg.prior.model_checkpoint, cfg.prior.iterations) == ("/priors", "/first.psreg", 3)
    assert cfg.train.init_from == "scans_geotransformer" and cfg.train.init_upcycle and cfg.model.moe.enabled
    first = ablation.row_config(base, "geotransformer", 2, args, None)
    assert first.prior.train_source == "none" and not first.model.moe.enabled
    with pytest.raises(SystemExit):
        ablation.main(["--dataset", "rooms", "--max-steps", "1", "--out", "x", "--prior-model", "m.psreg"])
    with pytest.raises(SystemExit, match="no such export"):
        ablation.given_prior(base, argparse.Namespace(prior_model="/nonexistent.psreg", prior_root="/p",
                                                      max_steps=1, set=[], iterations=3))


def test_tables_summarise_several_seeds_and_keep_earlier_seeds(tmp_path):
    import ablation

    def row(name, seed, rre, success, steps=10):
        return {"row": name, "seed": seed, "steps": steps, "train_seconds": 1.0,
                "metrics": {"test": {f"{name} (LGR)": {"pairs": 4, "rre_median": rre, "rte_median": 0.1,
                                                       "success_rate": success}}}}

    rows = [row("geotransformer", 0, 10.0, 0.25), row("ordered", 0, 4.0, 0.5),
            row("geotransformer", 1, 20.0, 0.75), row("ordered", 1, 6.0, 1.0, steps=20)]
    md = ablation.markdown(rows)
    assert "### test: mean ± std over seeds" in md
    # mean and sample std over the two seeds (std of 10, 20 is 7.07; of 25 %, 75 % or 50 %, 100 % is 35.4 %)
    assert "| geotransformer | 2 | 10 | LGR | 15.00 ± 7.07 | 50.0 ± 35.4 % |" in md
    assert "| ordered | 2 | 15 | LGR | 5.00 ± 1.41 | 75.0 ± 35.4 % |" in md
    assert "mean ± std" not in ablation.markdown(rows[:2])  # one seed: per-seed table only
    for r in rows:  # seed 0 finished in an earlier run; a run of seed 1 keeps it in its tables
        d = tmp_path / f"{r['row']}_s{r['seed']}"
        d.mkdir()
        (d / "row.json").write_text(json.dumps(r))
    kept = ablation.earlier_rows(tmp_path, range(1, 2))
    assert sorted((r["row"], r["seed"]) for r in kept) == [("geotransformer", 0), ("ordered", 0)]


def test_the_row_budget_leaves_compiles_out(tmp_path):
    import time

    import jax
    import jax.numpy as jnp
    import numpy as np

    import ablation

    salt = float(np.random.default_rng().uniform())

    def work():
        jax.jit(lambda x: jnp.tanh(x) * salt + jnp.cumsum(x[::-1]))(jnp.arange(9.0)).block_until_ready()
        time.sleep(0.2)

    budget = ablation.Budget(tmp_path)
    t0 = time.perf_counter()
    budget.run(work)
    wall = time.perf_counter() - t0
    assert budget.compile_s > 0.0 and 0.2 <= budget.spent
    assert budget.spent + budget.compile_s == pytest.approx(wall, abs=0.05)
    again = ablation.Budget(tmp_path)  # kept in budget.json: a rerun continues the accounting
    assert (again.spent, again.compile_s) == (budget.spent, budget.compile_s)
