"""The notebooks run top to bottom (nbclient, time-bounded), so they cannot rot."""

import pathlib

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((pathlib.Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


# the quickstart runs in CI's slow step (~1 min here); jax_integration (~1.3 min) and train_small (~0.7 min)
# in the heavy tier (make test-heavy)
TIER = {"quickstart": pytest.mark.slow}


@pytest.mark.parametrize("path", [pytest.param(p, marks=TIER.get(p.stem, pytest.mark.heavy)) for p in NOTEBOOKS],
                         ids=lambda p: p.stem)
def test_notebook_executes(path, tmp_path, monkeypatch):
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors
