"""experiments/harness.py: the timing, rows and fresh-process runs every benchmark shares."""

from __future__ import annotations

import json
import sys

import pytest

from conftest import REPO

sys.path.insert(0, str(REPO / "experiments"))
import harness  # noqa: E402


def test_time_calls_leaves_warm_ups_out_and_orders_median_and_min():
    calls = []
    t = harness.time_calls(lambda: calls.append(1), repeats=5, warmup=2)
    assert len(calls) == 7 and len(t.times_s) == 5
    row = t.row(prefix="x_")
    assert set(row) == {"x_median_ms", "x_min_ms"} and 0 <= row["x_min_ms"] <= row["x_median_ms"]
    with pytest.raises(ValueError, match="repeats"):
        harness.time_calls(lambda: None, repeats=0)


def test_alternating_rounds_time_every_variant_in_turn():
    order = []
    times = harness.time_alternating({"a": lambda: order.append("a"), "b": lambda: order.append("b")},
                                     rounds=2, repeats=2, warmup=1)
    assert order == ["a"] * 3 + ["b"] * 3 + ["a"] * 3 + ["b"] * 3
    assert all(len(t.times_s) == 4 for t in times.values())


def test_rows_print_as_json_or_as_a_table(capsys):
    rows = [{"points": 5000, "median_ms": 12.345, "superpoints": [105, 81]}, {"points": 20000, "median_ms": None}]
    harness.emit(rows, True)
    assert json.loads(capsys.readouterr().out) == rows
    harness.emit(rows, False, [("points", ""), ("superpoints", ""), ("median_ms", ".1f")])
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["points", "superpoints", "median_ms"]
    assert lines[1].split() == ["5000", "105+81", "12.3"] and lines[2].split() == ["20000", "-", "-"]


def test_a_measurement_runs_in_a_fresh_process_and_a_failure_is_named():
    rss = harness.in_process("harness:peak_rss_mb", allocator="system")
    assert isinstance(rss, float) and rss > 0
    row = harness.in_process("harness:time_calls", None, 1, errors="row")  # None is not callable
    assert "error" in row and "TypeError" in row["error"]
    with pytest.raises(SystemExit, match="failed in its process"):
        harness.in_process("harness:no_such_function")


def test_a_stage_row_places_the_stage_under_its_roof():
    """bench_stages: XLA's FLOP and byte counts of a compiled stage, the rates they imply, and the
    roof that limits it (a GEMM is compute-bound, a streaming add memory-bound)."""
    import jax
    import jax.numpy as jnp

    import bench_stages

    peaks = {"peak_gflops": 100.0, "peak_gbs": 10.0}
    a = jnp.ones((256, 256), jnp.float32)
    gemm = jax.jit(lambda x: x @ x).lower(a).compile()
    flops, nbytes = bench_stages._cost(gemm)
    assert flops == pytest.approx(2 * 256**3, rel=0.01) and nbytes >= 2 * 256 * 256 * 4
    row = bench_stages._row("gemm", gemm, (a,), 2, peaks, (flops, nbytes))
    assert row["bound"] == "compute" and row["flop_per_byte"] > 10 and row["gflop"] == pytest.approx(0.034, abs=1e-3)
    add = jax.jit(lambda x: x + 1.0).lower(a).compile()
    row = bench_stages._row("add", add, (a,), 2, peaks, bench_stages._cost(add))
    assert row["bound"] == "memory" and row["flop_per_byte"] < 1
    assert row["of_roof"] == pytest.approx(row["gbs"] / peaks["peak_gbs"], rel=0.05)
    grad = bench_stages.grad_of(lambda w, x: {"y": w * x, "n": jnp.arange(3)})(2.0, 3.0)
    assert grad == (3.0, 2.0)  # d sum(float outputs) / d (w, x); the integer output is left out
