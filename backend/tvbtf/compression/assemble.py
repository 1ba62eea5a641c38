"""`tvbtf assemble`: rectified images -> one (texels x (views * lights)) matrix per step and
colour channel, on disk (zarr), read image by image with bounded memory.

Rows are texels (row-major, row 0 at the top of the sample), columns (view * L + light), as
in packages and Bonn files. Images arrive one column each, so the matrix is built in blocks of
columns: as many images as the memory budget holds are read (each exactly once), and their
block of columns is written chunk by chunk, each chunk once. The column sums (the PCA mean)
and the column energies (for relative errors) are folded into the same pass. The Gram matrix
is not: assembly never holds two column blocks at once, and the compression's first pass
over row blocks computes it at the same cost where it pays (docs/matrices-format.md).
"""

from __future__ import annotations

import json
import os
import shutil
import threading
from pathlib import Path
from queue import Full, Queue

import numpy as np

from .. import __version__
from ..common.atomic import atomic_file, fsync_dir, read_dataset_index, write_text_atomic
from ..format.errors import TvbtfError
from ..common.images import read_rgba
from .memory import buffer_bytes
from ..common.parallel import run_tasks
from ..acquisition.rectify import image_name, load_rectified

MATRICES_NAME = "matrices.json"
PROGRESS_DIR = ".assemble"
CHANNELS = ("R", "G", "B")
CHUNK_BYTES = 8 << 20
QUEUE_IMAGES = 8  # decoded images read ahead of the writer
ENERGY_ROWS = 256


def matrix_name(step: int, channel: str) -> str:
    return f"S{step:02d}_{channel}.zarr"


def clipped_name(step: int) -> str:
    return f"S{step:02d}_clipped.zarr"


def plan_blocks(texels: int, columns: int, buffer_bytes: int) -> tuple[int, int]:
    """(columns per block, rows per chunk): the image buffer of one block (3 channels, float32)
    takes at most `buffer_bytes`; chunks are ~8 MB."""
    per_image = texels * len(CHANNELS) * 4
    cols = int(max(1, min(columns, 1024, buffer_bytes // per_image)))
    rows = int(max(1, min(texels, CHUNK_BYTES // (cols * 4))))
    return cols, rows


def _column_energy(buffer: np.ndarray) -> np.ndarray:
    """Sum of squares per channel and column in float64, a few rows at a time (a float64 copy
    of the whole block would double the memory the budget allows)."""
    energy = np.zeros((buffer.shape[0], buffer.shape[2]))
    for r0 in range(0, buffer.shape[1], ENERGY_ROWS):
        part = buffer[:, r0:r0 + ENERGY_ROWS].astype(np.float64)
        energy += np.einsum("cij,cij->cj", part, part)
    return energy


def _fsync_files(folder: Path, names) -> None:
    for name in names:
        path = folder / name
        if path.exists():  # an all-zero chunk may be left unwritten (it reads as the fill value)
            with open(path, "rb") as f:
                os.fsync(f.fileno())
            fsync_dir(path.parent)


class _ImageReader:
    """Read images in a background thread, so decoding overlaps writing.

    The thread is always joined before the block ends, also when the block fails: a daemon
    thread still inside OpenEXR's C++ at interpreter exit is torn down by the runtime and
    aborts the process ("terminate called without an active exception"), which turned a clean
    one-line refusal into a core dump."""

    def __init__(self, paths, root: Path):
        self.queue: Queue = Queue(maxsize=QUEUE_IMAGES)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, args=(paths, root), name="assemble-reader")

    def _put(self, item) -> bool:
        while not self.stop.is_set():
            try:
                self.queue.put(item, timeout=0.1)
                return True
            except Full:
                continue
        return False

    def _run(self, paths, root: Path):
        for path in paths:
            if self.stop.is_set():
                return
            try:
                item = ("ok", path, read_rgba(path.read_bytes(), str(path.relative_to(root))))
            except (OSError, TvbtfError) as e:
                item = ("error", path, e)
            if not self._put(item):
                return
        self._put(("end", None, None))

    def __enter__(self):
        self.thread.start()
        return self

    def __iter__(self):
        while True:
            kind, path, item = self.queue.get()
            if kind == "end":
                return
            if kind == "error":
                raise item if isinstance(item, TvbtfError) else TvbtfError(path, f"cannot be read ({item})")
            yield path, item

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join()


def assemble(rectified_dir: str | os.PathLike, out: str | os.PathLike, memory_budget: int = 2 << 30,
             progress=None, budget_scope: str = "buffers", scheduler=None) -> dict:
    """Build the matrices of every step and channel into `out` (resumable); returns matrices.json.

    scheduler: a dask.distributed address or Client; each column block is then a task on a
    worker that sees `rectified_dir` and `out` at the same paths (a shared filesystem), and
    holds one block per thread (the budget's block size).

    memory_budget: in the "buffers" scope, 60 % of it holds the block of images; in the
    "process" scope (the CLI's), it bounds the whole process (tvbtf.compression.memory)."""
    import zarr

    index = load_rectified(rectified_dir)
    root = Path(rectified_dir)
    out = Path(out)
    r = index["resolution"][0]
    texels, n_v, n_l = r * r, len(index["views"]), len(index["lights"])
    columns = n_v * n_l
    steps = len(index["time"]["steps"])
    sources = _column_sources(index, root)
    if index["shots"]["skipped"]:
        first = index["skipped"][0]
        raise TvbtfError(root / image_name(first["step"], first["camera"], first["light"]),
                         f"is missing ({index['shots']['skipped']} shots were skipped in rectify): a matrix "
                         "needs every (view, light) image; re-shoot or re-rectify them")
    if (out / MATRICES_NAME).exists():
        raise TvbtfError(out, "already holds finished matrices; remove it or choose another folder")
    if out.exists() and any(out.iterdir()) and not (out / PROGRESS_DIR).is_dir():
        raise TvbtfError(out, "exists and is not an unfinished assembly; choose an empty or new folder")
    per_image = texels * len(CHANNELS) * 4
    if budget_scope == "buffers":
        buffer = int(0.6 * memory_budget)
    else:
        # besides the block: the read-ahead queue (decoded images and their file bytes), the
        # chunk copies zarr makes while writing, and a block of the energy sum in float64
        held = (QUEUE_IMAGES + 1) * texels * 4 * 4 * 2 + 3 * CHUNK_BYTES + len(CHANNELS) * ENERGY_ROWS * 1024 * 8
        free = buffer_bytes(memory_budget, budget_scope, held, 2 * per_image, f"assembling {r} x {r} images")
        # zarr encodes all chunks of a channel's column block at once (measured: about two
        # copies of that channel's part of the block), so the block gets 3/5 of what is free,
        # less its mask of clipped samples (a byte per sample against the block's 12)
        buffer = int(free * 3 / 5 * 12 / 13)
    cols, rows = plan_blocks(texels, columns, buffer)
    settings = {"rectified": str(root.resolve()), "block_columns": cols, "chunk_rows": rows}
    (out / PROGRESS_DIR).mkdir(parents=True, exist_ok=True)
    marker = out / PROGRESS_DIR / "settings.json"
    if marker.exists():
        previous = json.loads(marker.read_text())
        if previous["rectified"] != settings["rectified"]:
            raise TvbtfError(out, "holds an unfinished assembly of another rectified dataset")
        cols, rows = previous["block_columns"], previous["chunk_rows"]  # keep the layout already on disk
        settings = previous
    write_text_atomic(marker, json.dumps(settings))
    blocks = [(j0, min(columns, j0 + cols)) for j0 in range(0, columns, cols)]
    total = steps * len(blocks)
    done_count = 0
    todo = []
    for s in range(steps):
        # a step with a finished block has complete array metadata; otherwise a kill may have
        # torn its creation, so it is created afresh
        started = any((out / PROGRESS_DIR).glob(f"S{s:02d}_B*.json"))
        for ch in CHANNELS:
            path = out / matrix_name(s, ch)
            if not started:
                zarr.create_array(store=str(path), shape=(texels, columns), chunks=(rows, cols),
                                  dtype="float32", compressors=None, fill_value=0.0, overwrite=True)
                _fsync_files(path, ["zarr.json"])
        # every sample clipped at every exposure level (its image's A = 0) is not a measurement:
        # compress treats it as missing, bounded below by its value (docs/compression.md)
        mask_path = out / clipped_name(s)
        if not started:
            zarr.create_array(store=str(mask_path), shape=(texels, columns), chunks=(rows, cols),
                              dtype="bool", fill_value=False, compressors=None, overwrite=True)
            _fsync_files(mask_path, ["zarr.json"])
        for b, (j0, j1) in enumerate(blocks):
            if (out / PROGRESS_DIR / f"S{s:02d}_B{b:04d}.json").exists():
                done_count += 1
            else:
                todo.append((s, b, j0, j1))
    # every step's arrays exist: the blocks open them themselves (on whichever worker they run)
    if progress:
        progress(done_count, total)
    for _ in run_tasks(_assemble_block, todo, 1, _assemble_init,
                       (str(root.resolve()), str(out.resolve()), r, n_l, sources, rows), scheduler=scheduler):
        done_count += 1
        if progress:
            progress(done_count, total)
    # gather the folded statistics
    sums = np.zeros((steps, len(CHANNELS), columns))
    energy = np.zeros((steps, len(CHANNELS), columns))
    saturated = np.zeros((steps, columns), np.int64)
    for s in range(steps):
        for b, (j0, j1) in enumerate(blocks):
            st = json.loads((out / PROGRESS_DIR / f"S{s:02d}_B{b:04d}.json").read_text())
            sums[s, :, j0:j1] = st["sums"]
            energy[s, :, j0:j1] = st["energy"]
            saturated[s, j0:j1] = st["saturated"]
    np.save(out / "column_sums.npy", sums)
    np.save(out / "column_energy.npy", energy)
    doc = {
        "format": "tvbtf-matrices", "format_version": 1, "generator": f"tvbtf {__version__} assemble",
        "rectified": str(root.resolve()), "resolution": [r, r], "size_mm": index["size_mm"],
        "rows": texels, "columns": columns, "views": index["views"], "lights": index["lights"],
        "views_deg": index["views_deg"], "lights_deg": index["lights_deg"], "time": index["time"],
        "channels": list(CHANNELS), "block_columns": cols, "chunk_rows": rows,
        "matrices": [[matrix_name(s, ch) for ch in CHANNELS] for s in range(steps)],
        "column_sums": "column_sums.npy", "column_energy": "column_energy.npy",
        "saturated_texels": int(saturated.sum()),
        "clipped": [clipped_name(s) for s in range(steps)],
        "clipped_samples": saturated.sum(axis=1).tolist(),
        # columns clipped at every exposure for some texel in some step: their values are not
        # measurements (the time warp is estimated without them)
        # and the views of refused cameras, interpolated from their neighbours
        "unmeasured_columns": sorted(set(np.flatnonzero(saturated.sum(axis=0) > 0).tolist())
                                     | {v * n_l + l for v in range(n_v) if sources[v][0][0] != v or len(sources[v]) > 1
                                        for l in range(n_l)}),
        "refused_cameras": index.get("refused_cameras", []),
        "interpolated_views": {str(v): [[int(a), float(w)] for a, w in sources[v]] for v in range(n_v)
                               if len(sources[v]) > 1 or sources[v][0][0] != v},
        "layout": "row = texel (y * W + x, row 0 at the top), column = view * L + light; float32 reflectance factor",
    }
    with atomic_file(out / MATRICES_NAME, overwrite=True) as tmp:
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
    shutil.rmtree(out / PROGRESS_DIR, ignore_errors=True)
    return doc


_BLOCK: dict = {}


def _assemble_init(root: str, out: str, r: int, n_l: int, sources: list, rows: int) -> None:
    _BLOCK.update(root=Path(root), out=Path(out), r=r, n_l=n_l, sources=sources, rows=rows)


def _assemble_block(task: tuple) -> tuple:
    """Read one block of columns of step s (each image once) and write its chunks of the three
    channels' matrices and of the clipped mask; recorded as done only once they are on disk, so
    a block cut short is simply done again (on any worker: blocks write disjoint chunks)."""
    import zarr

    s, b, j0, j1 = task
    root, out, r, n_l, sources, rows = (_BLOCK[k] for k in ("root", "out", "r", "n_l", "sources", "rows"))
    texels = r * r
    buffer = np.zeros((len(CHANNELS), texels, j1 - j0), np.float32)
    clipped = np.zeros((texels, j1 - j0), bool)  # samples clipped at every exposure level
    # each column is its own image, or, for a refused camera's view, the barycentric
    # blend of its neighbours' images of the same light
    reads = [(j - j0, view, w) for j in range(j0, j1) for view, w in sources[j // n_l]]
    paths = [root / image_name(s, view, (j0 + k) % n_l) for k, view, _ in reads]
    with _ImageReader(paths, root) as images:
        for (k, _, w), (path, item) in zip(reads, images):
            if item.shape != (r, r, 4):
                raise TvbtfError(path, f"is {item.shape[1]} x {item.shape[0]}, the index says {r} x {r}")
            if not np.isfinite(item).all():
                raise TvbtfError(path, "holds NaN or Inf values")
            if w == 1.0:
                buffer[:, :, k] = item[:, :, :3].reshape(texels, 3).T
            else:
                buffer[:, :, k] += np.float32(w) * item[:, :, :3].reshape(texels, 3).T
            clipped[:, k] |= item[:, :, 3].reshape(texels) < 0.5
    chunks = range(-(-texels // rows))
    for c, ch in enumerate(CHANNELS):
        array = zarr.open_array(str(out / matrix_name(s, ch)), mode="r+")
        array[:, j0:j1] = buffer[c]
        # the block is recorded as done only once its chunks are on disk
        encode = array.metadata.chunk_key_encoding.encode_chunk_key
        _fsync_files(out / matrix_name(s, ch), [encode((i, b)) for i in chunks])
    masks = zarr.open_array(str(out / clipped_name(s)), mode="r+")
    masks[:, j0:j1] = clipped
    _fsync_files(out / clipped_name(s), [masks.metadata.chunk_key_encoding.encode_chunk_key((i, b)) for i in chunks])
    stats = {"sums": buffer.sum(axis=1, dtype=np.float64).tolist(),
             "energy": _column_energy(buffer).tolist(),
             "saturated": clipped.sum(axis=0).tolist()}
    with atomic_file(out / PROGRESS_DIR / f"S{s:02d}_B{b:04d}.json", overwrite=True) as tmp:
        tmp.write_text(json.dumps(stats))
    return s, b


def _column_sources(index: dict, root: Path) -> list[list[tuple[int, float]]]:
    """Per view, the (view, weight) images its columns are built from: itself, or for a camera
    refused in rectify the spherical barycentric weights of the other cameras' directions
    (the decoder's interpolation over their triangulation)."""
    from ..common.directions import triangulate
    from ..format.interp import SphericalInterpolator

    views = np.asarray(index["views"], np.float64)
    refused = sorted({int(r["camera"]) for r in index.get("refused_cameras", [])})
    sources = [[(v, 1.0)] for v in range(len(views))]
    if not refused:
        return sources
    kept = [v for v in range(len(views)) if v not in refused]
    try:
        interp = SphericalInterpolator(views[kept], triangulate(views[kept]))
    except ValueError as e:
        raise TvbtfError(root / "rectified.json", f"the {len(kept)} cameras left after refusing "
                                                  f"{len(refused)} cannot be interpolated between: {e}") from None
    idx, w = interp.weights(views[refused])
    for v, vi, vw in zip(refused, idx, w):
        sources[v] = [(kept[int(a)], float(b)) for a, b in zip(vi, vw) if b > 1e-12]
    return sources


def load_matrices(folder: str | os.PathLike) -> dict:
    return read_dataset_index(folder, MATRICES_NAME, "matrices", "matrices",
                              "not an assembled matrix folder, or its assembly did not finish")
