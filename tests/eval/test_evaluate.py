"""3DMatch registration-recall scoring on a miniature benchmark with hand-made est.log files."""

import json
import subprocess
import sys

import numpy as np
import pytest

from psreg_jax.data.benchmark_files import write_log
from psreg_jax.metrics import mat2quat, rotation_error_deg, threedmatch_transform_error
from psreg_jax.eval.threedmatch_recall import score_logs


def rot_z(deg):
    a = np.radians(deg)
    r = np.eye(4)
    r[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return r


def write_info(path, pairs):
    with open(path, "w") as f:
        for i, j in pairs:
            f.write(f"{i}\t{j}\t6\n")
            info = np.diag([100.0, 100, 100, 10, 10, 10])
            for row in info:
                f.write(" ".join(map(str, row)) + "\n")


def test_mat2quat_and_error_definitions():
    q = mat2quat(rot_z(90)[:3, :3])
    np.testing.assert_allclose(q, [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-12)
    assert rotation_error_deg(rot_z(30)[:3, :3], np.eye(3)) == pytest.approx(30.0)
    info = np.diag([100.0, 100, 100, 10, 10, 10])
    t = np.eye(4)
    t[0, 3] = 0.1
    assert threedmatch_transform_error(np.eye(4), t, info) == pytest.approx(0.01)  # 100 * 0.1^2 / 100


@pytest.fixture()
def benchmark(tmp_path):
    gt_dir, est_dir = tmp_path / "gt", tmp_path / "est"
    scenes = {
        # scene A: pairs (0,2) exact, (0,3) 0.1 m off (E = 0.01 < 0.04: success), (1,3) 0.3 m off
        # (E = 0.09: failure), (2,3) consecutive: ignored
        "A": [((0, 2), np.eye(4), np.eye(4)), ((0, 3), rot_z(10), rot_z(10) @ np.array(
            [[1, 0, 0, 0.1], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])),
            ((1, 3), np.eye(4), np.array([[1, 0, 0, 0.3], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])),
            ((2, 3), np.eye(4), rot_z(90))],
        # scene B: (0,2) exact, (0,4) missing from est.log
        "B": [((0, 2), rot_z(5), rot_z(5)), ((0, 4), np.eye(4), None)],
    }
    for name, pairs in scenes.items():
        (gt_dir / name).mkdir(parents=True)
        (est_dir / name).mkdir(parents=True)
        write_log(gt_dir / name / "gt.log", [(i, j, 5, g) for (i, j), g, _ in pairs])
        write_info(gt_dir / name / "gt.info", [p for p, _, _ in pairs])
        write_log(est_dir / name / "est.log", [(i, j, 5, e) for (i, j), _, e in pairs if e is not None])
    return est_dir, gt_dir


def test_recall_on_a_miniature_benchmark(benchmark):
    report = score_logs(*benchmark)
    a, b = report["scenes"]["A"], report["scenes"]["B"]
    assert (a["pairs"], a["registered"]) == (3, 2) and a["recall"] == pytest.approx(2 / 3)
    assert (b["pairs"], b["registered"], b["missing"]) == (2, 1, 1) and b["recall"] == 0.5
    assert report["mean_recall"] == pytest.approx((2 / 3 + 0.5) / 2)
    assert report["pair_recall"] == pytest.approx(3 / 5)


def test_command_line(benchmark, tmp_path):
    est, gt = benchmark
    proc = subprocess.run([sys.executable, "-m", "psreg_jax.cli.evaluate", "--score-logs", str(est),
                           "--benchmark-dir", str(gt)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["mean_recall"] == pytest.approx(7 / 12)
    proc = subprocess.run([sys.executable, "-m", "psreg_jax.cli.evaluate", "--score-logs", str(est),
                           "--benchmark-dir", str(tmp_path / "nope")], capture_output=True, text=True)
    assert proc.returncode == 2 and "benchmark folder not found" in proc.stderr and "Traceback" not in proc.stderr
