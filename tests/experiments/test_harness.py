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
