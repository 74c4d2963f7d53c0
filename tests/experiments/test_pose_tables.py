"""experiments/pose_tables.py: evaluation folders collated into rows, with the wrong-but-valid counts."""

from __future__ import annotations

import json
import sys

from conftest import REPO

sys.path.insert(0, str(REPO / "experiments"))
import pose_tables  # noqa: E402


def _results(folder, pairs):
    summary = {"pairs": len(pairs), "rre_median": 2.0, "rre_mean": 3.0, "rte_median": 0.01, "cd_mean": 0.001,
               "success_rate": sum(p["success"] for p in pairs) / len(pairs), "time_s_mean": 1.5}
    folder.mkdir()
    (folder / "results.json").write_text(json.dumps(
        {"splits": {"furniture_test": {"summary": {"objects (LGR)": summary, "FPFH + RANSAC": summary},
                                       "pairs": [{**p, "method": "objects (LGR)"} for p in pairs]}}}))


def test_rows_count_the_wrong_answers_still_valid_and_the_right_share_of_the_valid(tmp_path, capsys):
    pairs = [{"success": True, "valid": True}, {"success": True, "valid": False},
             {"success": False, "valid": True}, {"success": False, "valid": False}, {"success": False, "valid": False}]
    _results(tmp_path / "a", pairs)
    rows = pose_tables.rows_of("any pose, 0.7", tmp_path / "a", {"objects (LGR)": "the default"}, set())
    assert len(rows) == 1
    r = rows[0]
    assert r["method"] == "the default" and r["pairs"] == 5
    assert (r["wrong_valid_count"], r["wrong_count"]) == (1, 3)
    assert abs(r["wrong_valid"] - 1 / 3) < 1e-9 and r["right_among_valid"] == 0.5
    assert pose_tables.main([f"any pose, 0.7={tmp_path / 'a'}"]) == 0
    out = capsys.readouterr().out
    assert "| 1 / 3 | 50.0% |" in out  # the model row
    assert "| FPFH + RANSAC | 2.00 |" in out and "| - | - |" in out  # a baseline has no validity
