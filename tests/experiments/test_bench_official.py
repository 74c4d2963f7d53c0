"""experiments/bench_official.py without torch: the batch it hands the official code, and its errors."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from conftest import REPO

sys.path.insert(0, str(REPO / "experiments"))
import bench_official  # noqa: E402


def test_exported_pair_has_the_official_collate_layout(tmp_path, parity_inputs):
    path = tmp_path / "pair.npz"
    info = bench_official.export_pair(700, path)
    with np.load(path) as z:
        got = {k: z[k] for k in z.files}
    # the fixture's names: its collate's arrays and the raw clouds (for the official collate row)
    assert set(got) == set(parity_inputs)
    for k in parity_inputs:
        assert got[k].dtype == parity_inputs[k].dtype, k
        assert got[k].ndim == parity_inputs[k].ndim, k
    assert list(got["lengths_3"]) == info["superpoints"]
    for s in range(4):
        total = int(got[f"lengths_{s}"].sum())
        assert got[f"points_{s}"].shape == (total, 3)
        assert got[f"neighbors_{s}"].shape[0] == total
        assert 0 <= got[f"neighbors_{s}"].min() and got[f"neighbors_{s}"].max() <= total  # total = shadow
    for s in range(3):  # subsampling: rows of stage s+1 into stage s; upsampling: the reverse
        assert got[f"subsampling_{s}"].shape[0] == got[f"lengths_{s + 1}"].sum()
        assert got[f"subsampling_{s}"].max() <= got[f"lengths_{s}"].sum()
        assert got[f"upsampling_{s}"].shape[0] == got[f"lengths_{s}"].sum()
        assert got[f"upsampling_{s}"].max() <= got[f"lengths_{s + 1}"].sum()
    rot = got["transform"][:3, :3]
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-5)


def test_a_folder_that_is_not_a_checkout_is_named(tmp_path):
    with pytest.raises(SystemExit, match="is not a GeoTransformer checkout"):
        bench_official.main(["--root", str(tmp_path), "--torch-python", sys.executable])
    with pytest.raises(SystemExit):
        bench_official.main(["--sizes", "5000"])  # --root and --torch-python are required
