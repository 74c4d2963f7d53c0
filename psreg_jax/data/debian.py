"""Reading Debian packages without dpkg: the data.tar.* member of a `.deb` (an `ar` archive)."""

from __future__ import annotations

import io
import pathlib
import tarfile

FURNITURE_DIR = "usr/share/sweethome3d/furniture/"  # the furniture catalogues in sweethome3d-furniture


class DebianPackageError(RuntimeError):
    """A file that is not a readable Debian package."""


def deb_data(deb: pathlib.Path) -> tarfile.TarFile:
    """The data.tar.* member of a Debian package, opened as a tar file."""
    raw = pathlib.Path(deb).read_bytes()
    if not raw.startswith(b"!<arch>\n"):
        raise DebianPackageError(f"{deb}: not a Debian package")
    pos = 8
    while pos < len(raw):
        name = raw[pos:pos + 16].decode().strip().rstrip("/")
        size = int(raw[pos + 48:pos + 58].decode().strip())
        body = raw[pos + 60:pos + 60 + size]
        if name.startswith("data.tar"):
            return tarfile.open(fileobj=io.BytesIO(body), mode="r:*")
        pos += 60 + size + (size % 2)
    raise DebianPackageError(f"{deb}: no data.tar member")
