"""The whole content of a cloud file, or a FileNotFoundError that names the file and its kind."""

from __future__ import annotations

import pathlib


def read_file_bytes(path: str | pathlib.Path, kind: str) -> tuple[pathlib.Path, bytes]:
    """(path, its bytes); `kind` names the format in the error ("PCD", "PLY", ...)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{kind} file not found: {path}")
    return path, path.read_bytes()
