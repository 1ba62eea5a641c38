"""Write outputs under a temporary name and rename them when complete.

A crash, a full disk or a kill leaves either the old output or none, never half of one;
temporary names start with '.' and end in '.partial' so nothing mistakes them for results.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

from ..format.errors import TvbtfError


def fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def os_error(path, e: OSError) -> TvbtfError:
    """An OSError as a one-line TvbtfError naming the file."""
    reason = {errno.ENOSPC: "no space left on device", errno.EDQUOT: "disk quota exceeded",
              errno.EACCES: "permission denied", errno.EROFS: "read-only file system"}.get(e.errno, e.strerror or str(e))
    return TvbtfError(getattr(e, "filename", None) or path, f"cannot write: {reason}")


def check_destination(dest: Path, overwrite: bool) -> None:
    """Refuse early (before any work) an output that exists or cannot be written."""
    if dest.exists() and not overwrite:
        raise TvbtfError(dest, "already exists (use --overwrite to replace it)")
    parent = dest.parent
    if parent.exists() and not parent.is_dir():
        raise TvbtfError(parent, "is not a folder (the output's parent must be one)")
    if not parent.is_dir():
        raise TvbtfError(parent, "output folder does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise TvbtfError(parent, "output folder is not writable")


def _replace(tmp: Path, dest: Path, sync_dir: bool = True) -> None:
    """Move tmp onto dest, replacing a previous dest (file or folder)."""
    old = None
    if dest.is_dir() and not dest.is_symlink():
        old = dest.with_name(f".{dest.name}.{os.getpid()}.old")
        os.replace(dest, old)
    os.replace(tmp, dest)
    if sync_dir:
        fsync_dir(dest.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def fsync_tree(root: Path) -> None:
    for dirpath, _, files in os.walk(root):
        for name in files:
            with open(os.path.join(dirpath, name), "rb") as f:
                os.fsync(f.fileno())
        fsync_dir(Path(dirpath))


@contextlib.contextmanager
def atomic_dir(dest: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Yield an empty temporary folder next to `dest`; on success it becomes `dest`."""
    dest = Path(dest)
    check_destination(dest, overwrite)
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".partial", dir=dest.parent))
    except OSError as e:
        raise os_error(dest.parent, e) from None
    try:
        yield tmp
        fsync_tree(tmp)
        _replace(tmp, dest)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise os_error(dest, e) from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


@contextlib.contextmanager
def atomic_file(dest: str | os.PathLike, overwrite: bool = False, sync_dir: bool = True) -> Iterator[Path]:
    """Yield a temporary file path next to `dest`; on success it is fsynced and becomes `dest`.

    sync_dir=False leaves the folder's fsync (which makes the rename durable) to the caller,
    who writes many files into one folder and fsyncs it once after the last."""
    dest = Path(dest)
    check_destination(dest, overwrite)
    try:
        fd, name = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".partial", dir=dest.parent)
        os.close(fd)
    except OSError as e:
        raise os_error(dest.parent, e) from None
    tmp = Path(name)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        _replace(tmp, dest, sync_dir)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise os_error(dest, e) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text_atomic(dest: str | os.PathLike, text: str) -> None:
    """Replace `dest` with `text` durably: a kill leaves the old text or the new, never a part
    (progress markers are read on the next run, so a torn one would stop every resume)."""
    with atomic_file(dest, overwrite=True) as tmp:
        tmp.write_text(text, encoding="utf-8")


def remove_partials(folder: str | os.PathLike, pattern: str = "**/.*.partial") -> int:
    """Delete the temporary files and folders a killed run left in `folder` (matching `pattern`);
    returns how many. Only for a folder this run alone writes: a temporary is never read."""
    removed = 0
    for path in sorted(Path(folder).glob(pattern), reverse=True):  # children before their folders
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)
        removed += 1
    return removed


def read_dataset_index(folder: str | os.PathLike, name: str, kind: str, title: str, missing: str) -> dict:
    """The JSON index of a stage's dataset folder, which the stage writes last (so its absence
    means the stage did not finish), checked for format "tvbtf-<kind>" and version 1; adds
    "root" = folder. title names the dataset in messages, missing says why the index may be absent."""
    folder = Path(folder)
    path = folder / name
    if not path.is_file():
        raise TvbtfError(path, f"is missing: {missing}")
    doc = json.loads(path.read_text())
    if doc.get("format") != f"tvbtf-{kind}":
        raise TvbtfError(path, f"is not a tvbtf {title} index")
    if doc.get("format_version", 0) > 1:
        raise TvbtfError(path, f"{kind} format {doc['format_version']} is newer than this reader (1)")
    doc["root"] = str(folder)
    return doc
