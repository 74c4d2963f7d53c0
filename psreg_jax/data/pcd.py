"""PCL's .pcd point-cloud files (ascii, binary and binary_compressed), read without PCL or Open3D.

`binary_compressed` stores <u4 compressed size><u4 raw size> and an LZF stream whose raw buffer
holds each FIELD as one contiguous array of POINTS values (structure of arrays, header order).
"""

from __future__ import annotations

import pathlib
from typing import NamedTuple

import numba
import numpy as np

from psreg_jax.data.file_bytes import read_file_bytes

_TYPES = {("F", 4): np.float32, ("F", 8): np.float64, ("U", 1): np.uint8, ("U", 2): np.uint16,
          ("U", 4): np.uint32, ("U", 8): np.uint64, ("I", 1): np.int8, ("I", 2): np.int16,
          ("I", 4): np.int32, ("I", 8): np.int64}


class PCDError(ValueError):
    """A .pcd file that cannot be read (names the file and the problem)."""


class PCDCloud(NamedTuple):
    fields: dict[str, np.ndarray]  # name -> [POINTS] or [POINTS, COUNT]
    width: int
    height: int  # > 1 for organized clouds (row-major HEIGHT x WIDTH)

    @property
    def xyz(self) -> np.ndarray:
        """[POINTS, 3] float64 including non-finite rows (organized clouds keep their grid)."""
        missing = [k for k in "xyz" if k not in self.fields]
        if missing:
            raise ValueError(f"no {'/'.join(missing)} field (fields: {', '.join(self.fields) or 'none'})")
        with np.errstate(invalid="ignore", over="ignore"):
            return np.stack([self.fields[k] for k in "xyz"], axis=1).astype(np.float64)


@numba.njit(cache=True)
def _lzf_decompress(data, out_len):
    out = np.empty(out_len, np.uint8)
    ip = op = 0
    n = data.shape[0]
    while ip < n:
        c = data[ip]
        ip += 1
        if c < 32:  # literal run of c + 1 bytes
            c += 1
            if op + c > out_len or ip + c > n:
                return out, -1
            out[op:op + c] = data[ip:ip + c]
            ip += c
            op += c
        else:  # back-reference
            length = c >> 5
            ref = op - ((c & 0x1F) << 8) - 1
            if length == 7:
                length += data[ip]
                ip += 1
            ref -= data[ip]
            ip += 1
            length += 2
            if ref < 0 or op + length > out_len:
                return out, -1
            for _ in range(length):  # byte by byte: the ranges may overlap
                out[op] = out[ref]
                op += 1
                ref += 1
    return out, op


def lzf_decompress(data: bytes, out_len: int) -> bytes:
    """Decompress an LZF stream of known decompressed length."""
    out, n = _lzf_decompress(np.frombuffer(data, np.uint8), int(out_len))
    if n != out_len:
        raise ValueError(f"corrupt LZF stream (decoded {n} of {out_len} bytes)")
    return out.tobytes()


def _read_header(raw: bytes, path) -> tuple[dict, int]:
    """{KEY: [values]} of the header lines and the offset of the data after the DATA line."""
    header, pos = {}, 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise PCDError(f"{path}: header has no DATA line")
        line = raw[pos:end].decode("ascii", "replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, _, value = line.partition(" ")
        header[key.upper()] = value.split()
        if key.upper() == "DATA":
            return header, pos


def _decode_body(body: bytes, mode: str, names, dtypes, counts, points: int, path) -> dict[str, np.ndarray]:
    fields: dict[str, np.ndarray] = {}
    if mode == "ascii":
        table = np.loadtxt(body.decode("ascii").splitlines(), dtype=np.float64, ndmin=2)
        col = 0
        for name, dt, c in zip(names, dtypes, counts):
            fields[name] = table[:, col:col + c].astype(dt).squeeze(-1) if c == 1 else table[:, col:col + c].astype(dt)
            col += c
    elif mode == "binary":
        rec = np.dtype([(f"f{i}", dt, (c,)) for i, (dt, c) in enumerate(zip(dtypes, counts))])
        arr = np.frombuffer(body, rec, count=points)
        for i, (name, c) in enumerate(zip(names, counts)):
            fields[name] = arr[f"f{i}"][:, 0] if c == 1 else arr[f"f{i}"]
    elif mode == "binary_compressed":
        csize, usize = np.frombuffer(body[:8], "<u4")
        buf = lzf_decompress(body[8:8 + int(csize)], int(usize))
        off = 0
        for name, dt, c in zip(names, dtypes, counts):
            a = np.frombuffer(buf, dt, count=c * points, offset=off).reshape(points, c)
            fields[name] = a[:, 0] if c == 1 else a
            off += dt.itemsize * c * points
    else:
        raise PCDError(f"{path}: unsupported DATA mode {mode!r}")
    return fields


def read_pcd(path: str | pathlib.Path) -> PCDCloud:
    """Read a .pcd file into named field arrays."""
    path, raw = read_file_bytes(path, "PCD")
    header, pos = _read_header(raw, path)
    try:
        names = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(s) for s in header.get("COUNT", ["1"] * len(names))]
        width, height = int(header["WIDTH"][0]), int(header.get("HEIGHT", ["1"])[0])
        points = int(header.get("POINTS", [width * height])[0])
        mode = header["DATA"][0].lower()
        dtypes = [np.dtype(_TYPES[(t.upper(), s)]) for t, s in zip(types, sizes)]
    except (KeyError, ValueError, IndexError) as e:
        raise PCDError(f"{path}: malformed header ({e!r})") from None
    if not {"x", "y", "z"} <= set(names):
        raise PCDError(f"{path}: no x/y/z fields (fields: {names})")
    try:
        fields = _decode_body(raw[pos:], mode, names, dtypes, counts, points, path)
    except PCDError:
        raise
    except ValueError as e:
        raise PCDError(f"{path}: corrupt {mode} data ({e})") from None
    if any(len(v) != points for v in fields.values()):
        raise PCDError(f"{path}: expected {points} points, file holds fewer")
    return PCDCloud(fields, width, height)


def write_pcd(path: str | pathlib.Path, points: np.ndarray, mode: str = "ascii") -> None:
    """Write an x y z float32 cloud (ascii or binary; for tests and exports)."""
    points = np.asarray(points, np.float32)
    head = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\n"
            f"TYPE F F F\nCOUNT 1 1 1\nWIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
            f"POINTS {len(points)}\nDATA {mode}\n")
    with open(path, "wb") as f:
        f.write(head.encode())
        if mode == "ascii":
            np.savetxt(f, points, fmt="%.6f")
        elif mode == "binary":
            f.write(points.tobytes())
        else:
            raise ValueError(f"write_pcd mode must be ascii or binary, got {mode!r}")
