"""Mean-centred PCA of tall matrices streamed by row blocks (torch, float32, CPU or CUDA).

All methods see the matrix only through `RowBlocks`, which counts passes over the data:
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

import numpy as np
import torch

METHODS = ("auto", "gram", "subspace", "empca", "svd_lowrank")


class RowBlocks:
    """Row blocks of a (rows x cols) array (numpy, memmap or zarr), centred by `mean`, as torch
    tensors on `device`; memory is one block plus the method's small factors."""

    def __init__(self, array, mean: np.ndarray, block_rows: int = 8192, device: str = "cpu", transform=None):
        self.array = array
        self.rows, self.cols = array.shape if array is not None else (0, len(mean))
        self.mean = torch.as_tensor(np.asarray(mean, dtype=np.float32), device=device)
        self.block_rows = int(block_rows)
        self.device = torch.device(device)
        self.transform = transform  # optional callable (r0, r1) -> numpy block, instead of array slicing
        self.passes = 0

    def __iter__(self):
        self.passes += 1
        for r0 in range(0, self.rows, self.block_rows):
            r1 = min(self.rows, r0 + self.block_rows)
            block = self.transform(r0, r1) if self.transform is not None else np.asarray(self.array[r0:r1])
            yield r0, r1, torch.as_tensor(np.ascontiguousarray(block, dtype=np.float32), device=self.device) - self.mean


@dataclass
class PCAResult:
    U: np.ndarray  # (rows, c) orthonormal columns
    S: np.ndarray  # (c,) non-increasing
    V: np.ndarray  # (cols, c) orthonormal columns
    passes: int
    method: str


def _finish_from_basis(src: RowBlocks, Q: torch.Tensor, c: int, method: str) -> PCAResult:
    """Last pass: Y = C Q, then the SVD of the small factor: C ~ U S (Q W)^T."""
    Y = torch.empty((src.rows, Q.shape[1]), dtype=torch.float32, device=src.device)
    for r0, r1, block in src:
        Y[r0:r1] = block @ Q
    # SVD of the tall Y through its Gram (k x k), accurate enough in float64
    G = (Y.T.double() @ Y.double())
    evals, W = torch.linalg.eigh(G)
    order = torch.argsort(evals, descending=True)[:c]
    S = torch.sqrt(torch.clamp(evals[order], min=0))
    W = W[:, order]
    V = (Q.double() @ W).float()
    U = (Y.double() @ W / torch.where(S > 0, S, 1.0)).float()
    # one re-orthonormalisation keeps U's columns orthonormal to float32 precision
    return _canonical(U, S, V, src.passes, method)


def _canonical(U: torch.Tensor, S: torch.Tensor, V: torch.Tensor, passes: int, method: str) -> PCAResult:
    U = U.cpu().numpy()
    V = V.cpu().numpy()
    S = S.cpu().double().numpy()
    # signs fixed so that the largest-magnitude entry of each spatial component is positive
    flip = np.sign(U[np.argmax(np.abs(U), axis=0), np.arange(U.shape[1])])
    flip[flip == 0] = 1
    return PCAResult(U * flip, S, V * flip, passes, method)


def pca_gram(src: RowBlocks, c: int) -> PCAResult:
    G = torch.zeros((src.cols, src.cols), dtype=torch.float64, device=src.device)
    for _, _, block in src:
        G += (block.T @ block).double()  # float32 products, float64 accumulation over blocks
    evals, V = torch.linalg.eigh(G)
    order = torch.argsort(evals, descending=True)[:c]
    S = torch.sqrt(torch.clamp(evals[order], min=0))
    V = V[:, order].float()
    U = torch.empty((src.rows, c), dtype=torch.float32, device=src.device)
    scale = torch.where(S > 0, 1.0 / S, 0.0).float()
    for r0, r1, block in src:
        U[r0:r1] = (block @ V) * scale
    return _canonical(U, S, V, src.passes, "gram")


def pca_subspace(src: RowBlocks, c: int, passes: int = 3, oversample: int | None = None, seed: int = 0) -> PCAResult:
    # Oversampling grows with c: BTF spectra decay slowly, and at c = 100 a fixed +10 leaves
    # 3 passes ~1.8 % above optimal where +60 is within 0.7 % (bench/pca.py).
    oversample = c // 2 + 10 if oversample is None else oversample
    k = min(c + oversample, src.cols, src.rows)
    gen = torch.Generator(device="cpu").manual_seed(seed)
    Q = torch.linalg.qr(torch.randn((src.cols, k), generator=gen).to(src.device))[0]
    for _ in range(max(0, passes - 1)):
        Z = torch.zeros((src.cols, k), dtype=torch.float32, device=src.device)
        for _, _, block in src:
            Z += block.T @ (block @ Q)
        Q = torch.linalg.qr(Z)[0]
    return _finish_from_basis(src, Q, c, "subspace")


def pca_empca(src: RowBlocks, c: int, iterations: int = 10, seed: int = 0) -> PCAResult:
    """Roweis (1998): W <- C^T Z (Z^T Z)^-1 with Z = C W (W^T W)^-1, fused into one pass."""
    gen = torch.Generator(device="cpu").manual_seed(seed)
    W = torch.randn((src.cols, c), generator=gen).to(src.device)
    for _ in range(iterations):
        P = torch.linalg.solve(W.T @ W, W.T).T  # W (W^T W)^-1, cols x c
        A = torch.zeros((src.cols, c), dtype=torch.float32, device=src.device)
        B = torch.zeros((c, c), dtype=torch.float64, device=src.device)
        for _, _, block in src:
            Z = block @ P
            A += block.T @ Z
            B += (Z.T @ Z).double()
        W = torch.linalg.solve(B.float(), A.T).T
    Q = torch.linalg.qr(W)[0]
    return _finish_from_basis(src, Q, c, "empca")


def pca_svd_lowrank(matrix: np.ndarray, mean: np.ndarray, c: int, niter: int = 2, device: str = "cpu",
                    seed: int = 0) -> PCAResult:
    torch.manual_seed(seed)
    M = torch.as_tensor(np.asarray(matrix, dtype=np.float32), device=device)
    U, S, V = torch.svd_lowrank(M, q=c + 10, niter=niter, M=torch.as_tensor(mean, device=device)[None, :].expand_as(M))
    return _canonical(U[:, :c], S[:c], V[:, :c], 2 * niter + 2, "svd_lowrank")


def choose_method(rows: int, cols: int, c: int, device: str = "cpu") -> str:
    """Gram when its one big product costs no more than the subspace passes (few columns, or a
    GPU with the Gram in memory); subspace iteration otherwise."""
    k = c + c // 2 + 10
    gram_cost = rows * cols * cols
    subspace_cost = 3 * 2 * rows * cols * k
    if device.startswith("cuda") and cols <= 32768:
        return "gram"
    return "gram" if gram_cost <= subspace_cost or cols <= 512 else "subspace"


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
