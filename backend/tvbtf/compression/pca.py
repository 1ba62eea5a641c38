"""Mean-centred PCA of tall matrices streamed by row blocks (torch, float32, CPU or CUDA).

Every method touches the data only through `RowBlocks.reduce` (sum a kernel over row
blocks) and `RowBlocks.collect` (stack a kernel's per-block rows), which count the passes
and run either in this process or, given a dask.distributed client, on the cluster's
workers, each reading its own row blocks from the zarr array.

- `gram`: G = sum_b C_b^T C_b in one pass, eigh, then U = C V / S in a second: exact.
- `subspace` (default on large matrices): randomized subspace iteration with oversampling
  (c/2 + 10) and a QR after every pass, each pass fused per row block as C_b^T (C_b Q); the
  last pass forms Y = C Q and a small SVD finishes. 3 passes reach within 1 % of optimal on
  BTF-like spectra (bench/pca.py).
- `empca`: Roweis' EM-PCA, the original report's method, E and M steps fused in one pass.
- `svd_lowrank`: torch.svd_lowrank on the matrix in memory (the benchmark's baseline).

Every method returns (U rows x c, S c, V cols x c) with U = C V / S, so the rank-c error is
sqrt(||C||^2 - sum S^2) exactly, whatever the method.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

from pathlib import Path

import numpy as np
import torch

from ..common.parallel import tune_malloc_for_arrays

METHODS = ("auto", "gram", "subspace", "empca", "svd_lowrank")


# ----------------------------------------------------------------------------- row blocks


def _open(source):
    """A zarr path opens read-only; anything else is an array already."""
    if isinstance(source, str):
        import zarr

        return zarr.open_array(source, mode="r")
    return source


def _rows(source, r0: int, r1: int) -> np.ndarray:
    """Rows r0:r1 of a matrix: of an uncompressed zarr path (what assemble writes) straight
    from its chunk files, else through zarr or the array itself."""
    if isinstance(source, str):
        layout = _raw_layout(source)
        if layout is not None:
            return _read_raw_rows(source, layout, r0, r1)
    return np.asarray(_open(source)[r0:r1])


def _block(source, r0: int, r1: int, combine) -> np.ndarray:
    if combine is None:
        return _rows(source, r0, r1)
    # a linear combination of several arrays (a colour transform of the channel matrices)
    return sum(w * _rows(src, r0, r1) for w, src in zip(combine, source))


# Reading a row block through zarr (3.1) ran at about half the speed of reading its chunk files
# (bench/full_dome.py: 1.1-1.7 against 2.6 GB/s from the page cache), and zarr reads a chunk
# whole, so a block of a quarter of a chunk's rows read each chunk four times per pass. The
# matrices are stored uncompressed (assemble, check_matrix), so rows r0:r1 of a chunk are one
# contiguous byte range of its file: read just those.
def _raw_layout(path: str):
    """(shape, chunk shape, dtype, fill value, chunk key separator) of a plain uncompressed
    zarr v3 array in C order, or None for any other layout (read through zarr). Read afresh
    for every block (a small file): a long-lived dask worker may see the folder reassembled."""
    import json

    layout = None
    try:
        meta = json.loads((Path(path) / "zarr.json").read_text())
        codecs = meta.get("codecs", [])
        grid = meta["chunk_grid"]
        keys = meta["chunk_key_encoding"]
        if (meta.get("zarr_format") == 3 and grid.get("name") == "regular" and len(codecs) == 1
                and codecs[0]["name"] == "bytes" and codecs[0].get("configuration", {}).get("endian", "little") == "little"
                and keys.get("name") == "default" and not meta.get("storage_transformers")
                and meta["data_type"] in ("float32", "bool") and len(meta["shape"]) == 2):
            sep = keys.get("configuration", {}).get("separator", "/")
            dtype = np.dtype("<f4") if meta["data_type"] == "float32" else np.dtype(bool)
            layout = (tuple(meta["shape"]), tuple(grid["configuration"]["chunk_shape"]), dtype,
                      meta.get("fill_value", 0), sep)
    except (OSError, ValueError, KeyError, TypeError, IndexError):
        layout = None
    return layout


def _read_raw_rows(path: str, layout, r0: int, r1: int) -> np.ndarray:
    (rows, cols), (chunk_rows, chunk_cols), dtype, fill, sep = layout
    r1 = min(r1, rows)
    out = np.empty((r1 - r0, cols), dtype)
    row_bytes = chunk_cols * dtype.itemsize
    buf = np.empty(min(r1 - r0, chunk_rows) * chunk_cols, dtype)
    for i in range(r0 // chunk_rows, -(-r1 // chunk_rows)):
        a, b = max(r0, i * chunk_rows), min(r1, (i + 1) * chunk_rows)  # rows of chunk row i wanted
        part = buf[:(b - a) * chunk_cols].reshape(b - a, chunk_cols)
        for j in range(-(-cols // chunk_cols)):
            c0, c1 = j * chunk_cols, min(cols, (j + 1) * chunk_cols)
            name = os.path.join(path, "c", f"{i}{sep}{j}") if sep == "/" else os.path.join(path, f"c{sep}{i}{sep}{j}")
            try:
                f = open(name, "rb", buffering=0)
            except FileNotFoundError:  # a chunk never written reads as the fill value
                out[a - r0:b - r0, c0:c1] = fill
                continue
            with f:
                f.seek((a - i * chunk_rows) * row_bytes)
                want = (b - a) * row_bytes
                got = f.readinto(memoryview(part).cast("B"))
            if got != want:
                from ..format.errors import TvbtfError

                raise TvbtfError(name, f"holds {got} of the {want} bytes wanted at row {a} (a torn chunk)")
            out[a - r0:b - r0, c0:c1] = part[:, :c1 - c0]
    return out


FILL_ROWS = 64


@dataclass
class Fill:
    """Samples that are not measurements but lower bounds (clipped at every exposure level):
    a boolean zarr mask of the matrix's shape, and the reconstruction that fills them, kept at
    or above their recorded value: mean + U (S V^T) of a previous PCA (None: the bound itself)."""

    mask: str
    U: np.ndarray | None = None  # (rows, c)
    SVt: np.ndarray | None = None  # (c, cols)
    mean: np.ndarray | None = None  # (cols,)

    def part(self, r0: int, r1: int) -> tuple:
        """What the block r0:r1 needs (shipped to a dask worker instead of all of U)."""
        return self.mask, None if self.U is None else self.U[r0:r1], self.SVt, self.mean


def _apply_fill(data: np.ndarray, part, r0: int, r1: int) -> tuple[np.ndarray, np.ndarray]:
    """(filled block, its mask); `data` is not changed."""
    mask_path, U_b, SVt, mean = part
    mask = np.asarray(_rows(mask_path, r0, r1), dtype=bool)
    if U_b is None or not mask.any():
        return data, mask
    out = data.copy()
    rows = np.flatnonzero(mask.any(axis=1))  # the reconstruction only where it is needed,
    for i in range(0, len(rows), FILL_ROWS):  # a few rows at a time (bounded temporaries)
        sel = rows[i:i + FILL_ROWS]
        recon = mean[None, :] + U_b[sel] @ SVt
        sub = out[sel]
        out[sel] = np.where(mask[sel], np.maximum(sub, recon), sub)
    return out, mask


def _run_kernel(kernel, source, combine, mean, r0, r1, device, args, fill=None):
    tune_malloc_for_arrays()  # a dask worker's (parallel.tune_malloc_for_arrays)
    raw = _block(source, r0, r1, combine)
    data = np.ascontiguousarray(raw, dtype=np.float32)
    if fill is not None:
        data = _apply_fill(data, fill, r0, r1)[0]
    if torch.device(device).type == "cpu" and (data is not raw or isinstance(source, str) or combine is not None):
        # a block read for this pass alone is centred in place: one copy of it in memory, not
        # two (a row block of the caller's own array is a view, and is copied instead)
        block = torch.from_numpy(data)
        block -= torch.from_numpy(np.asarray(mean, dtype=np.float32))
    else:
        block = torch.as_tensor(data, device=device)
        block = block - torch.as_tensor(mean, device=device)
    args = [torch.as_tensor(a, device=device) if isinstance(a, np.ndarray) else a for a in args]
    return [o.cpu().numpy() if torch.is_tensor(o) else o for o in kernel(block, *args)]


def _fill_statistics(source, fill, r0, r1):
    """Per column sum and energy of the filled block, and over its filled samples the energy
    of their excess over the recorded bound and of their values (float64)."""
    tune_malloc_for_arrays()
    raw = np.ascontiguousarray(_block(source, r0, r1, None), dtype=np.float32)
    data, mask = _apply_fill(raw, fill, r0, r1)
    sums, energy, excess2, values2 = np.zeros(data.shape[1]), np.zeros(data.shape[1]), 0.0, 0.0
    for i in range(0, data.shape[0], FILL_ROWS):  # float64 a few rows at a time
        part, m = data[i:i + FILL_ROWS].astype(np.float64), mask[i:i + FILL_ROWS]
        sums += part.sum(axis=0)
        energy += np.einsum("ij,ij->j", part, part)
        excess = part[m] - raw[i:i + FILL_ROWS][m]
        excess2 += float(excess @ excess)
        values2 += float(part[m] @ part[m])
    return [sums, energy, np.array(excess2), np.array(values2)]


class RowBlocks:
    """Row blocks of a (rows x cols) matrix, centred by `mean`.

    `source` is a zarr path (workers open it themselves), an array (numpy, memmap, zarr), or
    with `combine` a list of such whose weighted sum is the matrix. Memory is one block per
    worker plus the method's small factors.

    `fill` (a Fill) replaces the samples that are not measurements as blocks are read."""

    def __init__(self, source, mean: np.ndarray, block_rows: int = 8192, device: str = "cpu", combine=None,
                 client=None, fill: Fill | None = None):
        self.source = source
        self.fill = fill
        self.combine = combine
        first = _open(source[0] if combine is not None else source)
        self.rows, self.cols = first.shape
        self.mean = np.asarray(mean, dtype=np.float32)
        self.block_rows = int(block_rows)
        self.device = torch.device(device)
        self.client = client
        self.passes = 0

    def ranges(self):
        return [(r0, min(self.rows, r0 + self.block_rows)) for r0 in range(0, self.rows, self.block_rows)]

    def _fill_of(self, r0: int, r1: int):
        return None if self.fill is None else self.fill.part(r0, r1)

    def fill_statistics(self) -> list[np.ndarray]:
        """One pass: _fill_statistics summed over the row blocks (needs `fill` and a zarr path)."""
        self.passes += 1
        if self.client is None:
            parts = (_fill_statistics(self.source, self._fill_of(r0, r1), r0, r1) for r0, r1 in self.ranges())
        else:
            futures = [self.client.submit(_fill_statistics, self.source, self._fill_of(r0, r1), r0, r1, pure=False)
                       for r0, r1 in self.ranges()]
            parts = (f.result() for f in futures)
        total = None
        for out in parts:
            total = out if total is None else [t + o for t, o in zip(total, out)]
        return total

    def _map(self, kernel, args):
        self.passes += 1
        if self.client is None:
            for r0, r1 in self.ranges():
                yield r0, r1, _run_kernel(kernel, self.source, self.combine, self.mean, r0, r1, self.device, args,
                                          self._fill_of(r0, r1))
            return
        if not isinstance(self.source, str) and self.combine is None:
            raise ValueError("a dask client needs the matrix as a zarr path")
        args = [a.cpu().numpy() if torch.is_tensor(a) else a for a in args]
        futures = [self.client.submit(_run_kernel, kernel, self.source, self.combine, self.mean, r0, r1, "cpu", args,
                                      self._fill_of(r0, r1), pure=False) for r0, r1 in self.ranges()]
        for (r0, r1), fut in zip(self.ranges(), futures):
            yield r0, r1, fut.result()

    def reduce(self, kernel, *args) -> list[torch.Tensor]:
        """Sum of kernel(block, *args) over all row blocks (one pass); float64 accumulation."""
        total = None
        for _, _, out in self._map(kernel, args):
            if total is None:
                total = [np.asarray(o, dtype=np.float64) for o in out]
            else:
                for t, o in zip(total, out):
                    t += o
        return [torch.as_tensor(t, device=self.device) for t in total]

    def collect(self, kernel, *args) -> torch.Tensor:
        """kernel(block, *args) for every row block, stacked in row order (one pass)."""
        out = None
        for r0, r1, (part,) in self._map(kernel, args):
            if out is None:
                out = np.empty((self.rows, part.shape[1]), dtype=np.float32)
            out[r0:r1] = part
        return torch.as_tensor(out, device=self.device)


# The kernels are module-level functions so that dask can ship them to its workers.
def _gram_kernel(block):
    return [block.T @ block]


def _project_kernel(block, Q):
    return [block @ Q.float()]


def _subspace_kernel(block, Q):
    return [block.T @ (block @ Q.float())]


def _empca_kernel(block, P):
    Z = block @ P.float()
    return [block.T @ Z, Z.T @ Z]


def _scaled_project_kernel(block, V, scale):
    return [(block @ V.float()) * scale.float()]


# ----------------------------------------------------------------------------- methods


@dataclass
class PCAResult:
    U: np.ndarray  # (rows, c) orthonormal columns
    S: np.ndarray  # (c,) non-increasing
    V: np.ndarray  # (cols, c) orthonormal columns
    passes: int
    method: str


def _canonical(U: torch.Tensor, S: torch.Tensor, V: torch.Tensor, passes: int, method: str) -> PCAResult:
    U = U.cpu().float().numpy()
    V = V.cpu().float().numpy()
    S = S.cpu().double().numpy()
    # signs fixed so that the largest-magnitude entry of each spatial component is positive
    flip = np.sign(U[np.argmax(np.abs(U), axis=0), np.arange(U.shape[1])])
    flip[flip == 0] = 1
    return PCAResult(U * flip, S, V * flip, passes, method)


def _finish_from_basis(src: RowBlocks, Q: torch.Tensor, c: int, method: str) -> PCAResult:
    """Last pass: Y = C Q, then the SVD of the small factor: C ~ U S (Q W)^T."""
    Y = src.collect(_project_kernel, Q.float())
    G = Y.T.double() @ Y.double()
    evals, W = torch.linalg.eigh(G)
    order = torch.argsort(evals, descending=True)[:c]
    S = torch.sqrt(torch.clamp(evals[order], min=0))
    W = W[:, order]
    V = Q.double() @ W
    U = Y.double() @ W / torch.where(S > 0, S, 1.0)
    return _canonical(U, S, V, src.passes, method)


def pca_gram(src: RowBlocks, c: int) -> PCAResult:
    (G,) = src.reduce(_gram_kernel)
    evals, V = torch.linalg.eigh(G)
    order = torch.argsort(evals, descending=True)[:c]
    S = torch.sqrt(torch.clamp(evals[order], min=0))
    V = V[:, order]
    scale = torch.where(S > 0, 1.0 / S, 0.0)
    U = src.collect(_scaled_project_kernel, V.float(), scale.float())
    return _canonical(U, S, V, src.passes, "gram")


def pca_subspace(src: RowBlocks, c: int, passes: int = 3, oversample: int | None = None, seed: int = 0) -> PCAResult:
    # Oversampling grows with c: BTF spectra decay slowly, and at c = 100 a fixed +10 leaves
    # 3 passes ~1.8 % above optimal where +60 is within 0.7 % (bench/pca.py).
    oversample = c // 2 + 10 if oversample is None else oversample
    k = min(c + oversample, src.cols, src.rows)
    gen = torch.Generator(device="cpu").manual_seed(seed)
    Q = torch.linalg.qr(torch.randn((src.cols, k), generator=gen, dtype=torch.float64))[0].to(src.device)
    for _ in range(max(0, passes - 1)):
        (Z,) = src.reduce(_subspace_kernel, Q.float())
        Q = torch.linalg.qr(Z)[0]
    return _finish_from_basis(src, Q, c, "subspace")


def pca_empca(src: RowBlocks, c: int, iterations: int = 10, seed: int = 0) -> PCAResult:
    """Roweis (1998): W <- C^T Z (Z^T Z)^-1 with Z = C W (W^T W)^-1, fused into one pass."""
    gen = torch.Generator(device="cpu").manual_seed(seed)
    W = torch.randn((src.cols, c), generator=gen, dtype=torch.float64).to(src.device)
    for _ in range(iterations):
        P = torch.linalg.solve(W.T @ W, W.T).T  # W (W^T W)^-1, cols x c
        A, B = src.reduce(_empca_kernel, P.float())
        W = torch.linalg.solve(B, A.T).T
    Q = torch.linalg.qr(W)[0]
    return _finish_from_basis(src, Q, c, "empca")


def pca_svd_lowrank(matrix: np.ndarray, mean: np.ndarray, c: int, niter: int = 2, device: str = "cpu",
                    seed: int = 0) -> PCAResult:
    torch.manual_seed(seed)
    M = torch.as_tensor(np.asarray(matrix, dtype=np.float32), device=device)
    mu = torch.as_tensor(np.asarray(mean, dtype=np.float32), device=device)[None, :].expand_as(M)
    U, S, V = torch.svd_lowrank(M, q=c + 10, niter=niter, M=mu)
    return _canonical(U[:, :c], S[:c], V[:, :c], 2 * niter + 2, "svd_lowrank")


def choose_method(rows: int, cols: int, c: int, device: str = "cpu") -> str:
    """Gram when its one big product costs no more than the subspace passes (few columns, or a
    GPU with the Gram in memory); subspace iteration otherwise."""
    k = c + c // 2 + 10
    if device.startswith("cuda") and cols <= 32768:
        return "gram"
    return "gram" if rows * cols * cols <= 3 * 2 * rows * cols * k or cols <= 512 else "subspace"


def run_pca(src: RowBlocks, c: int, method: str = "auto", passes: int = 3, seed: int = 0) -> PCAResult:
    c = min(c, src.cols, src.rows)
    if method == "auto":
        method = choose_method(src.rows, src.cols, c, str(src.device))
    if method == "gram":
        return pca_gram(src, c)
    if method == "subspace":
        return pca_subspace(src, c, passes=passes, seed=seed)
    if method == "empca":
        return pca_empca(src, c, iterations=max(1, passes - 1), seed=seed)
    raise ValueError(f"unknown method {method!r}")


def set_threads() -> None:
    torch.set_num_threads(max(1, os.cpu_count() or 1))


def relative_error(total_energy: float, S: np.ndarray) -> float:
    """||C - U S V^T||_F / ||C||_F for factors with U S = C V (exact for every method here)."""
    residual = max(total_energy - float(np.sum(np.square(S))), 0.0)
    return math.sqrt(residual / total_energy) if total_energy > 0 else 0.0
