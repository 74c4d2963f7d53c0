"""The torch-free .pth reader, on files written once by torch 2.13 (tests/fixtures, see make_pth.md)."""

import pathlib

import numpy as np
import pytest

from psreg_jax.data.pth import PthError, read_pth, read_pth_points

DATA = pathlib.Path(__file__).resolve().parents[1] / "fixtures"


@pytest.mark.parametrize("name", ["cloud_legacy.pth", "cloud_zip.pth"])
def test_numpy_fragments(name):
    got = read_pth_points(DATA / name)
    want = np.load(DATA / "cloud_expected.npy")
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("name", ["tensor_legacy.pth", "tensor_zip.pth"])
def test_tensors(name):
    np.testing.assert_array_equal(read_pth(DATA / name), np.load(DATA / "tensor_expected.npy"))


def test_state_dict_checkpoint():
    state = read_pth(DATA / "state_dict.pth.tar")["model"]
    np.testing.assert_array_equal(state["w"], np.arange(6, dtype=np.float32).reshape(2, 3))


def test_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pth"):
        read_pth(tmp_path / "missing.pth")
    (tmp_path / "empty.pth").write_bytes(b"")
    with pytest.raises(PthError, match="empty"):
        read_pth(tmp_path / "empty.pth")
    raw = (DATA / "cloud_legacy.pth").read_bytes()
    (tmp_path / "cut.pth").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(PthError, match="cut.pth: corrupt"):
        read_pth(tmp_path / "cut.pth")
    import pickle

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    (tmp_path / "evil.pth").write_bytes(b"".join(pickle.dumps(x) for x in (0x1950A86A20F9469CFC6C, 1001, {})) + pickle.dumps(Evil()))
    with pytest.raises(PthError, match="refusing to unpickle builtins.print"):
        read_pth(tmp_path / "evil.pth")
    with pytest.raises(PthError, match=r"expected an \(N, 3\)"):
        read_pth_points(DATA / "state_dict.pth.tar")


def test_checkpoint_loader_reads_the_model_entry_without_torch():
    from psreg_jax.interop.convert import load_torch_checkpoint

    state = load_torch_checkpoint(DATA / "state_dict.pth.tar")
    assert list(state) == ["w"] and state["w"].shape == (2, 3)
