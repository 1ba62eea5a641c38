"""Safe access to a package's files, whether it is a folder or a `.tvbtf` zip.

Only plain files at plain relative paths are readable: no absolute paths, no `..`,
no symlinks, no entries the manifest does not list, no decompression bombs.
Pure standard library, shared verbatim with the Blender extension.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
import zipfile
import zlib
from typing import BinaryIO, Iterator

from .errors import PackageError
from .schema import MANIFEST_NAME, MAX_FILE_BYTES, Manifest, check_member_path, clip, parse_manifest

PACKAGE_SUFFIX = ".tvbtf"
MAX_MANIFEST_BYTES = 32 * 2**20
MAX_PACKAGE_BYTES = 256 * 2**30
# Deflate cannot exceed ~1032:1; EXR data is compressed already and barely shrinks again,
# so a large member shrinking more than this is a bomb, not a package.
MAX_COMPRESSION_RATIO = 200
_RATIO_FLOOR_BYTES = 1 << 20
_READ_BLOCK = 1 << 20
_LOCAL_HEADER_BYTES = 30
# Flag bits zipfile cannot read (compressed patch data, strong encryption): refused up front.
_UNSUPPORTED_FLAGS = 0x20 | 0x40
# What zipfile raises for a corrupt member: bad headers or CRC, deflate errors, a short file,
# a header name that is not UTF-8.
_ZIP_READ_ERRORS = (zipfile.BadZipFile, zlib.error, UnicodeDecodeError, OSError, EOFError)


class PackageSource:
    """Read-only view of the files of one package."""

    path: str

    def names(self) -> set[str]:
        raise NotImplementedError

    def size(self, name: str) -> int:
        raise NotImplementedError

    def open(self, name: str) -> BinaryIO:
        raise NotImplementedError

    def display(self, name: str) -> str:
        """How to name a member in messages."""
        return f"{self.path}/{name}" if not self.path.endswith("/") else self.path + name

    def read_bytes(self, name: str, limit: int) -> bytes:
        size = self.size(name)
        if size > limit:
            raise PackageError(self.display(name), f"is {size} bytes, more than the limit of {limit}")
        # In blocks: one read(limit) allocates `limit` bytes up front, whatever the data holds.
        blocks, got = [], 0
        with self.open(name) as f:
            while got <= limit:
                block = f.read(min(_READ_BLOCK, limit + 1 - got))
                if not block:
                    break
                blocks.append(block)
                got += len(block)
        if got > limit:
            raise PackageError(self.display(name), f"is larger than the limit of {limit} bytes")
        return b"".join(blocks)

    def sha256(self, name: str) -> str:
        digest = hashlib.sha256()
        with self.open(name) as f:
            for block in iter(lambda: f.read(_READ_BLOCK), b""):
                digest.update(block)
        return digest.hexdigest()

    def close(self) -> None:
        pass


class FolderSource(PackageSource):
    def __init__(self, path: str):
        self.path = os.fspath(path)
        self._names = set(self._walk())

    def _walk(self) -> Iterator[str]:
        for root, dirs, files in os.walk(self.path, followlinks=False):
            for d in list(dirs):
                full = os.path.join(root, d)
                if os.path.islink(full):
                    raise PackageError(full, "is a symbolic link; packages may not contain links")
            for name in files:
                full = os.path.join(root, name)
                rel = os.path.relpath(full, self.path).replace(os.sep, "/")
                mode = os.lstat(full).st_mode
                if stat.S_ISLNK(mode):
                    raise PackageError(full, "is a symbolic link; packages may not contain links")
                if not stat.S_ISREG(mode):
                    raise PackageError(full, "is not a regular file")
                yield rel

    def names(self) -> set[str]:
        return self._names

    def _full(self, name: str) -> str:
        check_member_path(name, self.path)
        if name not in self._names:
            raise PackageError(self.display(name), "is missing")
        return os.path.join(self.path, *name.split("/"))

    def size(self, name: str) -> int:
        return os.lstat(self._full(name)).st_size

    def open(self, name: str) -> BinaryIO:
        return open(self._full(name), "rb")


class ZipSource(PackageSource):
    def __init__(self, path: str):
        self.path = os.fspath(path)
        try:
            self._zip = zipfile.ZipFile(self.path)
        except (zipfile.BadZipFile, zipfile.LargeZipFile, UnicodeDecodeError) as e:
            raise PackageError(self.path, f"is not a valid .tvbtf zip archive ({clip(str(e))})") from None
        except NotImplementedError as e:  # a newer zip specification version than zipfile reads
            raise PackageError(self.path, f"uses unsupported zip features ({clip(str(e))})") from None
        except OSError as e:
            raise PackageError(self.path, f"cannot be read ({e.strerror or e})") from None
        try:
            self._check_entries(os.fstat(self._zip.fp.fileno()).st_size)
        except BaseException:
            self._zip.close()
            raise

    def _check_entries(self, archive_bytes: int) -> None:
        self._infos: dict[str, zipfile.ZipInfo] = {}
        total = 0
        for info in self._zip.infolist():
            name = info.filename
            if name.endswith("/"):
                check_member_path(name.rstrip("/"), self.path, "zip entry")
            else:
                check_member_path(name, self.path, "zip entry")
            kind = (info.external_attr >> 16) & 0o170000
            if kind == stat.S_IFLNK:
                raise PackageError(self.display(name), "is a symbolic link; packages may not contain links")
            if info.flag_bits & 0x1:
                raise PackageError(self.display(name), "is encrypted")
            if info.flag_bits & _UNSUPPORTED_FLAGS:
                raise PackageError(self.display(name), f"uses unsupported zip flags 0x{info.flag_bits:x}")
            if name.endswith("/"):
                continue
            if name in self._infos:
                raise PackageError(self.display(name), "appears twice in the zip")
            if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
                raise PackageError(self.display(name), f"uses unsupported zip compression {info.compress_type}")
            if info.file_size > MAX_FILE_BYTES:
                raise PackageError(self.display(name), f"declares {info.file_size} bytes, more than the limit")
            # sizes are only claims: the compressed bytes must lie inside the archive, and a
            # stored member is exactly as long as its compressed bytes
            end = info.header_offset + _LOCAL_HEADER_BYTES + info.compress_size
            if info.header_offset < 0 or end > archive_bytes:
                raise PackageError(self.display(name), f"declares {info.compress_size} compressed bytes at offset "
                                                       f"{info.header_offset}, past the end of the archive "
                                                       f"({archive_bytes} bytes)")
            if info.compress_type == zipfile.ZIP_STORED and info.file_size != info.compress_size:
                raise PackageError(self.display(name), f"is stored uncompressed but declares {info.file_size} bytes "
                                                       f"for {info.compress_size} stored")
            if (info.file_size > _RATIO_FLOOR_BYTES
                    and info.file_size > MAX_COMPRESSION_RATIO * max(info.compress_size, 1)):
                raise PackageError(self.display(name), f"expands {info.file_size // max(info.compress_size, 1)}:1, "
                                                       "refused as a decompression bomb")
            total += info.file_size
            self._infos[name] = info
        if total > MAX_PACKAGE_BYTES:
            raise PackageError(self.path, f"declares {total} uncompressed bytes, more than the limit")

    def display(self, name: str) -> str:
        return f"{self.path}!{name}"

    def names(self) -> set[str]:
        return set(self._infos)

    def _info(self, name: str) -> zipfile.ZipInfo:
        info = self._infos.get(name)
        if info is None:
            raise PackageError(self.display(name), "is missing")
        return info

    def size(self, name: str) -> int:
        return self._info(name).file_size

    def open(self, name: str) -> BinaryIO:
        return self._zip.open(self._info(name))

    def read_bytes(self, name: str, limit: int) -> bytes:
        try:
            return super().read_bytes(name, limit)
        except _ZIP_READ_ERRORS as e:
            raise PackageError(self.display(name), f"cannot be read from the zip ({clip(str(e))})") from None

    def sha256(self, name: str) -> str:
        try:
            return super().sha256(name)
        except _ZIP_READ_ERRORS as e:
            raise PackageError(self.display(name), f"cannot be read from the zip ({clip(str(e))})") from None

    def close(self) -> None:
        self._zip.close()


def open_source(path: str | os.PathLike) -> PackageSource:
    """A folder, or a zip file (any suffix; `.tvbtf` by convention)."""
    path = os.fspath(path)
    if os.path.islink(path):
        path = os.path.realpath(path)
    if os.path.isdir(path):
        return FolderSource(path)
    if os.path.isfile(path):
        return ZipSource(path)
    raise PackageError(path, "does not exist")


def read_manifest(source: PackageSource, verify: bool = True) -> Manifest:
    """Parse and validate manifest.json, check every listed file is present with the
    declared size (and, with `verify`, SHA-256), and that nothing unlisted is there."""
    where = source.display(MANIFEST_NAME)
    if MANIFEST_NAME not in source.names():
        raise PackageError(where, "is missing: this is not a TV-BTF package")
    raw = source.read_bytes(MANIFEST_NAME, MAX_MANIFEST_BYTES)
    try:
        data = json.loads(raw.decode("utf-8"), parse_constant=_refuse_constant)
    except UnicodeDecodeError as e:
        raise PackageError(where, f"is not UTF-8 text ({e.reason} at byte {e.start})") from None
    except json.JSONDecodeError as e:
        raise PackageError(where, f"is not valid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None
    except ValueError as e:
        raise PackageError(where, str(e)) from None
    except RecursionError:
        raise PackageError(where, "is nested too deeply") from None
    manifest = parse_manifest(data, where)
    listed = {ref.path for ref in manifest.files()}
    extra = sorted(source.names() - listed - {MANIFEST_NAME})
    if extra:
        raise PackageError(source.display(extra[0]), "is not listed in manifest.json")
    for ref in manifest.files():
        if ref.path not in source.names():
            raise PackageError(source.display(ref.path), "is missing")
        size = source.size(ref.path)
        if size != ref.bytes:
            raise PackageError(source.display(ref.path), f"is {size} bytes, manifest.json says {ref.bytes}")
        if verify:
            digest = source.sha256(ref.path)
            if digest != ref.sha256:
                raise PackageError(source.display(ref.path), "SHA-256 does not match manifest.json (file corrupt or altered)")
    return manifest


def _refuse_constant(name: str):
    raise ValueError(f"contains {name}, which is not valid JSON")
