"""The vertex coordinates of a .ply file (ascii, binary little / big endian), checked against the file.

Open3D's reader returns a cloud of the header's vertex count even when the file ends early (the
unread vertices are zeros), a silent wrong answer; this reader refuses a file whose data does not
hold what its header announces, and allocates nothing the file cannot fill.
"""

from __future__ import annotations

import pathlib

import numpy as np

from psreg_jax.data.file_bytes import read_file_bytes

_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
          "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
          "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


class PlyError(ValueError):
    """A .ply file that is malformed or shorter than its header says."""


def _header(raw: bytes, path) -> tuple[str, list, int]:
    """(format, [(element, count, [(name, type | ("list", count type, item type))])], data offset)."""
    if not raw.startswith(b"ply"):
        raise PlyError(f"{path}: not a PLY file (no 'ply' magic)")
    end = raw.find(b"end_header")
    if end < 0:
        raise PlyError(f"{path}: no end_header line")
    stop = raw.find(b"\n", end)
    offset = len(raw) if stop < 0 else stop + 1
    fmt, elements = None, []
    for line in raw[:end].decode("latin-1").splitlines()[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) >= 2:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3:
            try:
                count = int(words[2])
            except ValueError:
                raise PlyError(f"{path}: element {words[1]!r} has a count that is not a number: {words[2]!r}") from None
            if count < 0:
                raise PlyError(f"{path}: element {words[1]!r} has a negative count {count}")
            elements.append((words[1], count, []))
        elif words[0] == "property" and elements:
            if len(words) == 5 and words[1] == "list" and words[2] in _TYPES and words[3] in _TYPES:
                elements[-1][2].append((words[4], ("list", _TYPES[words[2]], _TYPES[words[3]])))
            elif len(words) == 3 and words[1] in _TYPES:
                elements[-1][2].append((words[2], _TYPES[words[1]]))
            else:
                raise PlyError(f"{path}: bad property line {line.strip()!r}")
        else:
            raise PlyError(f"{path}: bad header line {line.strip()!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise PlyError(f"{path}: unknown or missing format {fmt!r}")
    return fmt, elements, offset


def read_ply_xyz(path: str | pathlib.Path) -> np.ndarray:
    """[N, 3] float64 x, y, z of the 'vertex' element (faces and other elements after it ignored)."""
    path, raw = read_file_bytes(path, "PLY")
    fmt, elements, offset = _header(raw, path)
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise PlyError(f"{path}: no 'vertex' element")
    vi = names.index("vertex")
    _, count, props = elements[vi]
    pnames = [p[0] for p in props]
    missing = [c for c in "xyz" if c not in pnames]
    if missing:
        raise PlyError(f"{path}: the vertex element has no {'/'.join(missing)} property")
    if fmt == "ascii":
        lines = raw[offset:].decode("latin-1").splitlines()
        skip = 0
        for name, n, p in elements[:vi]:  # elements before the vertices: one line per item
            skip += n
        rows = [ln for ln in lines[skip:] if ln.strip()][:count]
        if len(rows) < count:
            raise PlyError(f"{path}: the header announces {count} vertices, the file holds {len(rows)}")
        cols = [pnames.index(c) for c in "xyz"]
        try:
            table = [[float(ln.split()[c]) for c in cols] for ln in rows]
        except (ValueError, IndexError):
            raise PlyError(f"{path}: a vertex line is not {len(props)} numbers") from None
        return np.asarray(table, np.float64).reshape(count, 3)
    if any(isinstance(p[1], tuple) for p in props) or any(any(isinstance(q[1], tuple) for q in e[2]) or e[1]
                                                           for e in elements[:vi]):
        if elements[:vi] and any(e[1] for e in elements[:vi]):
            raise PlyError(f"{path}: binary elements before the vertices are not supported")
        raise PlyError(f"{path}: list properties in the vertex element are not supported")
    order = "<" if fmt == "binary_little_endian" else ">"
    dtype = np.dtype([(name, order + t) for name, t in props])
    need = count * dtype.itemsize
    if len(raw) - offset < need:
        raise PlyError(f"{path}: the header announces {count} vertices ({need} bytes), the file holds "
                       f"{len(raw) - offset} bytes of data")
    table = np.frombuffer(raw, dtype, count=count, offset=offset)
    with np.errstate(invalid="ignore", over="ignore"):
        return np.stack([table[c].astype(np.float64) for c in "xyz"], axis=1)
