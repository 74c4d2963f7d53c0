"""Read `torch.save` files without torch: NumPy arrays (3DMatch fragments) and tensors.

Both the legacy format (a sequence of pickles followed by raw storages) and the zip format
(torch >= 1.6) are handled. Unpickling is restricted to NumPy arrays, tensors and plain
containers; anything else is refused with an error naming it (a .pth file can run code).
"""

from __future__ import annotations

import collections
import io
import pathlib
import pickle
import zipfile
from typing import Any

import numpy as np

from psreg_jax.data.file_bytes import read_file_bytes

_STORAGE_DTYPES = {
    "DoubleStorage": np.float64, "FloatStorage": np.float32, "HalfStorage": np.float16,
    "LongStorage": np.int64, "IntStorage": np.int32, "ShortStorage": np.int16, "CharStorage": np.int8,
    "ByteStorage": np.uint8, "BoolStorage": np.bool_,
}
_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C


class PthError(ValueError):
    """A file that is not a readable torch.save of arrays/tensors."""


class _Storage:
    def __init__(self, dtype, key: str, numel: int):
        self.dtype, self.key, self.numel = np.dtype(dtype), key, numel
        self.data: np.ndarray | None = None


class _LazyTensor:
    def __init__(self, storage: _Storage, offset: int, size, stride):
        self.storage, self.offset, self.size, self.stride = storage, offset, tuple(size), tuple(stride)

    def materialise(self) -> np.ndarray:
        data = self.storage.data
        if data is None:
            raise PthError(f"tensor storage {self.storage.key} has no data in the file")
        item = data.itemsize
        return np.lib.stride_tricks.as_strided(
            data[self.offset:], shape=self.size, strides=[s * item for s in self.stride]).copy()


def _rebuild_tensor(storage, offset, size, stride, *args):
    return _LazyTensor(storage, offset, size, stride)


class _Unpickler(pickle.Unpickler):
    def __init__(self, f, storages: dict, path: str):
        super().__init__(f)
        self.storages, self.path = storages, path

    def find_class(self, module: str, name: str):
        if module.startswith("numpy"):
            module = module.replace("numpy.core", "numpy._core", 1) if module.startswith("numpy.core") else module
            if name in ("_reconstruct", "ndarray", "dtype", "scalar", "_frombuffer") or module == "numpy":
                return super().find_class(module, name)
        if module == "_codecs" and name == "encode":  # how protocol-2 pickles store bytes
            return super().find_class(module, name)
        if module == "collections" and name == "OrderedDict":
            return collections.OrderedDict
        if module == "torch._utils" and name in ("_rebuild_tensor_v2", "_rebuild_tensor"):
            return _rebuild_tensor
        if module == "torch" and name in _STORAGE_DTYPES:
            return _STORAGE_DTYPES[name]
        raise PthError(f"{self.path}: refusing to unpickle {module}.{name} (only arrays and tensors are read)")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and pid and pid[0] == "storage"):
            raise PthError(f"{self.path}: unsupported persistent id {pid!r:.80}")
        _, dtype, key, _location, numel = pid[:5]
        if key not in self.storages:
            self.storages[key] = _Storage(dtype, str(key), int(numel))
        return self.storages[key]


def _materialise(obj):
    if isinstance(obj, _LazyTensor):
        return obj.materialise()
    if isinstance(obj, dict):
        return type(obj)((k, _materialise(v)) for k, v in obj.items())
    if isinstance(obj, (list, tuple)):
        return type(obj)(_materialise(v) for v in obj)
    return obj


def read_pth(path: str | pathlib.Path) -> Any:
    """Load a torch.save file; tensors come back as NumPy arrays."""
    path, raw = read_file_bytes(path, ".pth")
    if not raw:
        raise PthError(f"{path}: the file is empty")
    storages: dict = {}
    try:
        if zipfile.is_zipfile(io.BytesIO(raw)):
            with zipfile.ZipFile(io.BytesIO(raw)) as zf:
                names = zf.namelist()
                pkl = next((n for n in names if n.endswith("/data.pkl") or n == "data.pkl"), None)
                if pkl is None:
                    raise PthError(f"{path}: zip file without data.pkl (not a torch.save file)")
                prefix = pkl[: -len("data.pkl")]
                obj = _Unpickler(io.BytesIO(zf.read(pkl)), storages, str(path)).load()
                for key, st in storages.items():
                    st.data = np.frombuffer(zf.read(f"{prefix}data/{key}"), dtype=st.dtype)
        else:
            f = io.BytesIO(raw)
            if pickle.load(f) != _LEGACY_MAGIC:
                raise PthError(f"{path}: not a torch.save file (bad magic number)")
            pickle.load(f)  # protocol version
            pickle.load(f)  # sys info
            obj = _Unpickler(f, storages, str(path)).load()
            keys = pickle.load(f)
            for key in keys:
                numel = int(np.frombuffer(f.read(8), "<i8")[0])
                st = storages[key]
                st.data = np.frombuffer(f.read(numel * st.dtype.itemsize), dtype=st.dtype)
    except PthError:
        raise
    except Exception as exc:  # noqa: BLE001 - truncated/corrupt files fail in many ways
        raise PthError(f"{path}: corrupt or unsupported torch.save file ({type(exc).__name__}: {exc})") from exc
    return _materialise(obj)


def read_pth_points(path: str | pathlib.Path) -> np.ndarray:
    """A 3DMatch fragment: an (N, 3) array, float64 as stored."""
    obj = read_pth(path)
    arr = np.asarray(obj) if isinstance(obj, np.ndarray) else None
    if arr is None or arr.ndim != 2 or arr.shape[1] != 3 or not np.issubdtype(arr.dtype, np.floating):
        desc = f"array {arr.shape} {arr.dtype}" if arr is not None else type(obj).__name__
        raise PthError(f"{path}: expected an (N, 3) floating point array, got {desc}")
    if arr.shape[0] == 0:
        raise PthError(f"{path}: the fragment is empty (0 points)")
    return arr


def write_pth(path: str | pathlib.Path, array: np.ndarray) -> None:
    """Save a NumPy array the way `torch.save(array, path)` does (torch's zip format: the array
    pickled with protocol 2 in archive/data.pkl), without torch; `read_pth` reads it back, and so
    does `torch.load(path, weights_only=False)`."""
    path = pathlib.Path(path)
    body = pickle.dumps(np.ascontiguousarray(array), protocol=2)
    tmp = path.with_name(path.name + ".tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
        for name, data in (("archive/data.pkl", body), ("archive/byteorder", b"little"), ("archive/version", b"3\n")):
            zf.writestr(zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0)), data)  # same bytes every time
    tmp.replace(path)
