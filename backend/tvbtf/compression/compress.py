"""PCA compression of BTF matrices into package factors.

`factorize_dense` is the exact (Eckart-Young optimal) mean-centred PCA of a matrix that
fits in memory; the out-of-core methods of the compression stage build on the same
conventions: rows are texels (row-major, row 0 at the top), columns (view * L + light),
the mean is taken over texels per column, and signs are fixed so results are repeatable.
"""

from __future__ import annotations

import numpy as np
import torch

from ..package.io import ChannelFactors


def fix_signs(spatial: np.ndarray, angular: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flip each component so its largest-magnitude spatial entry is positive (deterministic output)."""
    flip = np.sign(spatial[np.argmax(np.abs(spatial), axis=0), np.arange(spatial.shape[1])])
    flip[flip == 0] = 1
    return spatial * flip, angular * flip


def factorize_dense(btf: np.ndarray, components: int) -> ChannelFactors:
    """Exact rank-`components` mean-centred PCA of one step and channel.

    btf (H, W, V, L) float, reflectance factor. Computed through the eigendecomposition of
    the smaller Gram matrix in float64, so it is optimal to rounding.
    """
    h, w, v, l = btf.shape
    m = torch.from_numpy(np.ascontiguousarray(btf, dtype=np.float64).reshape(h * w, v * l))
    mean = m.mean(dim=0)
    centred = m - mean
    c = min(components, min(centred.shape))
    if centred.shape[0] <= centred.shape[1]:
        gram = centred @ centred.T
        evals, evecs = torch.linalg.eigh(gram)
        order = torch.argsort(evals, descending=True)[:c]
        sigma = torch.sqrt(torch.clamp(evals[order], min=0))
        spatial = evecs[:, order]
        angular = (centred.T @ spatial) / torch.where(sigma > 0, sigma, 1.0)
    else:
        gram = centred.T @ centred
        evals, evecs = torch.linalg.eigh(gram)
        order = torch.argsort(evals, descending=True)[:c]
        sigma = torch.sqrt(torch.clamp(evals[order], min=0))
        angular = evecs[:, order]
        spatial = (centred @ angular) / torch.where(sigma > 0, sigma, 1.0)
    spatial, angular = fix_signs(spatial.numpy(), angular.numpy())
    return ChannelFactors(
        mean=mean.numpy().reshape(v, l).astype(np.float32),
        singular_values=sigma.numpy(),
        spatial=spatial.reshape(h, w, c).astype(np.float32),
        angular=angular.reshape(v, l, c).astype(np.float32),
    )


def compress_matrices(matrices_dir, out, components: int, method: str = "auto", device: str = "cpu",
                      passes: int = 3, material: str | None = None, description: str = "",
                      block_rows: int = 8192, overwrite: bool = False, progress=None,
                      compare_decorrelated: bool = False, scheduler: str | None = None,
                      memory_budget: int | None = None, budget_scope: str = "buffers") -> dict:
    """Compress assembled matrices (tvbtf assemble) into a package; returns the report.

    Per step and RGB channel: mean over texels per column, PCA by `method` (tvbtf.compression.pca), the
    factors written as a package at `out`. The report gives per step and channel the method,
    passes over the data, seconds and the relative error ||M - M_c|| / ||M||, computed exactly
    from the singular values and the column energies folded in during assembly.

    memory_budget, when given, sets the row blocks instead of `block_rows`: in the "buffers"
    scope it is the memory for one block, in the "process" scope (the CLI's) the whole
    process's peak, results and the method's factors included (tvbtf.compression.memory)."""
    from pathlib import Path

    from .assemble import load_matrices
    from ..common.directions import direction_set
    from ..format.errors import TvbtfError
    from ..format.schema import ANALYTIC_MODEL, TimeStep
    from ..package.io import PackageContent, write_package
    from .pca import set_threads
    from .warp import estimate_warps

    set_threads()
    doc = load_matrices(matrices_dir)
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise TvbtfError("--device", f"{device} requested but torch sees no CUDA device")
    from ..common.parallel import dask_client

    client = dask_client(scheduler)
    plan = dict(components=components, method=method, device=device, passes=passes, block_rows=block_rows,
                memory_budget=memory_budget, budget_scope=budget_scope, client=client)
    factors, steps_report = _factorize_steps(doc, progress=progress, compare_decorrelated=compare_decorrelated, **plan)
    root = Path(doc["root"]).resolve()
    n_v, n_l = len(doc["views"]), len(doc["lights"])
    views = direction_set(f"views-{n_v}", np.asarray(doc["views"]))
    lights = direction_set(f"lights-{n_l}", np.asarray(doc["lights"]))
    from ..shading.fit_stage import fitted_folder, load_layer

    analytic, whole = None, factors
    if fitted_folder(doc):
        # residual matrices of `tvbtf fit`: the package takes the layer, and the time warp
        # follows the whole appearance, as a renderer shows it (the matrices fitted to)
        analytic = load_layer(doc)
        if len(factors) > 1:
            appearance = Path(doc["analytic"]["appearance"])
            if not (appearance / "matrices.json").is_file():
                raise TvbtfError(root / "matrices.json", f"names the matrices it was fitted to, {appearance}, which "
                                                         "are gone: the time warp is estimated from them")
            whole, _ = _factorize_steps(load_matrices(appearance), **plan)
    content = PackageContent(
        material_name=material or root.name, size_mm=tuple(doc["size_mm"]), views=views, lights=lights,
        time_unit=doc["time"]["unit"], steps=[TimeStep(float(st["age"]), st["label"]) for st in doc["time"]["steps"]],
        factors=factors, material_description=description,
        time_warp=estimate_warps(whole, unmeasured=doc.get("unmeasured_columns", ())) if len(factors) > 1 else None,
        analytic=analytic, analytic_model=doc["analytic"]["model"] if analytic is not None else ANALYTIC_MODEL,
        unmeasured_columns=doc.get("unmeasured_columns", ()))
    write_package(out, content, overwrite=overwrite)
    if isinstance(scheduler, str) and client is not None:
        client.close()
    report = {"package": str(out), "components": components, "device": device, "steps": steps_report}
    if analytic is not None:
        report["analytic"] = doc["analytic"]["steps"]
    return report


def _factorize_steps(doc: dict, components: int, method: str, device: str, passes: int, block_rows: int,
                     memory_budget: int | None, budget_scope: str, client, progress=None,
                     compare_decorrelated: bool = False) -> tuple[list, list]:
    """Factors ([step][channel] ChannelFactors) and the per-step report of a matrices folder
    (load_matrices' doc)."""
    import time
    from pathlib import Path

    from .pca import RowBlocks, relative_error, run_pca

    root = Path(doc["root"]).resolve()  # dask workers open the arrays by this path
    r = doc["resolution"][0]
    n_v, n_l = len(doc["views"]), len(doc["lights"])
    sums = np.load(root / doc["column_sums"])
    energy = np.load(root / doc["column_energy"])
    rows = doc["rows"]
    for names in doc["matrices"]:
        for name in names:
            check_matrix(root / name, rows, n_v * n_l)
    if memory_budget is not None:
        block_rows = plan_row_blocks(rows, n_v * n_l, len(doc["matrices"]), components, method, device,
                                     memory_budget, budget_scope, filling=any(doc.get("clipped_samples", ())),
                                     chunk_rows=doc.get("chunk_rows"))
    steps_report, factors = [], []
    for s, names in enumerate(doc["matrices"]):
        row, report = [], {"age": doc["time"]["steps"][s]["age"], "channels": {}}
        residual_energy, total_energy = 0.0, 0.0
        # matrices assembled before the clipped samples were kept have no mask: measured as they are
        clipped = doc.get("clipped_samples", [0] * len(doc["matrices"]))[s]
        if clipped:
            check_mask(root / doc["clipped"][s], rows, n_v * n_l)
        for c, name in enumerate(names):
            t0 = time.perf_counter()
            if clipped:
                result, mean, total, fill = _pca_filling_clipped(root / name, root / doc["clipped"][s], sums[s, c],
                                                                 energy[s, c], components, method, passes, block_rows,
                                                                 device, client)
                fill["samples"] = int(clipped)
            else:
                mean = sums[s, c] / rows
                src = RowBlocks(str(root / name), mean, block_rows, device, client=client)
                result = run_pca(src, components, method, passes)
                total, fill = float(energy[s, c].sum()), None
            seconds = time.perf_counter() - t0
            centred = total - rows * float(np.sum(mean ** 2))
            k = len(result.S)
            row.append(ChannelFactors(
                mean=mean.reshape(n_v, n_l).astype(np.float32), singular_values=result.S,
                spatial=result.U.reshape(r, r, k).astype(np.float32),
                angular=result.V.reshape(n_v, n_l, k).astype(np.float32)))
            residual = relative_error(centred, result.S) * np.sqrt(centred / total) if total > 0 else 0.0
            residual_energy += residual ** 2 * total
            total_energy += total
            report["channels"][doc["channels"][c]] = {
                "method": result.method, "passes": result.passes, "seconds": seconds, "components": k,
                "rel_error": residual, "singular_values": result.S.tolist()}
            if fill is not None:
                report["channels"][doc["channels"][c]]["filled"] = fill
            if progress:
                progress()
        report["rel_error_rgb"] = float(np.sqrt(residual_energy / total_energy)) if total_energy > 0 else 0.0
        if compare_decorrelated:
            report["decorrelated"] = _decorrelated_errors(root, names, sums[s], rows, components, method, passes,
                                                          block_rows, device, energy[s], client)
        factors.append(row)
        steps_report.append(report)
    return factors, steps_report



# Filling clipped samples: rounds of PCA, each refilling them from the last one's rank-c
# reconstruction, until the fill's excess over the bounds changes by less than this share of
# the filled values' norm.
FILL_ROUNDS = 12
FILL_TOLERANCE = 1e-3


def _pca_filling_clipped(path, mask, sums, energy, components, method, passes, block_rows, device, client):
    """PCA of a matrix whose clipped samples (`mask`, a boolean zarr array) are not
    measurements but lower bounds (rectify gives them the level the sensor saturated at):
    censored EM imputation. Round 1 takes the bounds; each later round refills them with the
    last PCA's reconstruction, kept at or above the bound, measures the filled matrix's mean
    and energy in one pass and repeats the PCA, until the fill settles. Returns the last PCA,
    its column mean, the filled matrix's energy and a report of the fill."""
    from .pca import Fill, RowBlocks, run_pca

    import zarr

    rows = zarr.open_array(str(path), mode="r").shape[0]
    mean, total = sums / rows, float(energy.sum())
    fill, previous, change, all_passes = Fill(str(mask)), 0.0, np.inf, 0
    excess = fill_norm = 0.0
    for rounds in range(1, FILL_ROUNDS + 1):
        src = RowBlocks(str(path), mean, block_rows, device, client=client, fill=fill)
        if rounds > 1:
            column_sums, column_energy, excess2, values2 = src.fill_statistics()
            mean, total = column_sums / rows, float(column_energy.sum())
            src.mean = mean.astype(np.float32)
            excess, fill_norm = float(np.sqrt(excess2)), float(np.sqrt(values2))
            change = abs(excess - previous) / max(fill_norm, 1e-30)
            previous = excess
        result = run_pca(src, components, method, passes)
        all_passes += src.passes
        if change < FILL_TOLERANCE:
            break
        fill = Fill(str(mask), result.U, (result.S[:, None] * result.V.T).astype(np.float32), mean.astype(np.float32))
    return result, mean, total, {"rounds": rounds, "passes": all_passes, "excess_over_bounds": excess,
                                 "filled_norm": fill_norm, "last_change": change}


def check_matrix(path, rows: int, cols: int) -> None:
    """Refuse, before any pass, a matrix array that is missing, of another shape or type, or
    with a chunk file of the wrong size (a torn write: assembly stores chunks uncompressed)."""
    import zarr

    from ..format.errors import TvbtfError

    if not (path / "zarr.json").is_file():
        raise TvbtfError(path, "is missing (or not a zarr array): rerun `tvbtf assemble`")
    try:
        array = zarr.open_array(str(path), mode="r")
    except Exception as e:  # zarr raises several types for a malformed zarr.json
        raise TvbtfError(path / "zarr.json", f"is not a readable zarr array ({type(e).__name__}: {e})") from None
    if array.shape != (rows, cols) or array.dtype != np.float32 or array.compressors:
        raise TvbtfError(path, f"is a {array.dtype} {'x'.join(map(str, array.shape))} array, matrices.json says "
                               f"float32 {rows}x{cols}, stored uncompressed")
    size = int(np.prod(array.chunks)) * 4
    for chunk in (path / "c").rglob("*"):
        if chunk.is_file() and chunk.stat().st_size != size:
            raise TvbtfError(chunk, f"holds {chunk.stat().st_size} bytes, a chunk of this array holds {size}")


def check_mask(path, rows: int, cols: int) -> None:
    """Refuse, before any pass, a clipped-sample mask that is missing or of another shape or type."""
    import zarr

    from ..format.errors import TvbtfError

    if not (path / "zarr.json").is_file():
        raise TvbtfError(path, "is missing (or not a zarr array): rerun `tvbtf assemble`")
    try:
        array = zarr.open_array(str(path), mode="r")
    except Exception as e:  # zarr raises several types for a malformed zarr.json
        raise TvbtfError(path / "zarr.json", f"is not a readable zarr array ({type(e).__name__}: {e})") from None
    if array.shape != (rows, cols) or array.dtype != np.bool_ or array.compressors:
        raise TvbtfError(path, f"is a {array.dtype} {'x'.join(map(str, array.shape))} array, matrices.json says "
                               f"a bool {rows}x{cols} mask of the clipped samples, stored uncompressed")
    size = int(np.prod(array.chunks))
    for chunk in (path / "c").rglob("*"):
        if chunk.is_file() and chunk.stat().st_size != size:
            raise TvbtfError(chunk, f"holds {chunk.stat().st_size} bytes, a chunk of this mask holds {size}")


MAX_BLOCK_BYTES = 256 << 20


def plan_row_blocks(rows: int, cols: int, steps: int, components: int, method: str, device: str,
                    memory_budget: int, budget_scope: str, filling: bool = False, chunk_rows: int | None = None) -> int:
    """Rows per block so that compression stays within the budget (see compress_matrices).

    Counted: the factors of every step and channel, held until the package is written; the
    method's own matrices (for subspace iteration the basis, its update and QR workspace on
    the columns, and the projection Y = C Q with its float64 copies on the rows; for the Gram
    method the Gram matrix, its eigenvectors and workspace); per block row the block as read
    (centred in place) and the chunk zarr decodes on the way. When clipped samples are filled
    (`filling`): the previous round's factors, and per block row the filled copy and the mask.

    A block is a whole number of the matrices' chunk rows where the budget allows one, so
    that its rows come from whole chunk rows (one read per chunk file)."""
    from .assemble import CHUNK_BYTES
    from .memory import buffer_bytes
    from .pca import choose_method

    c = min(components, rows, cols)
    method = choose_method(rows, cols, c, device) if method == "auto" else method
    k = min(c + c // 2 + 10, rows, cols) if method == "subspace" else c
    results = steps * 3 * (rows * c + cols * (c + 1)) * 4 + steps * 3 * cols * 8 * 2
    # the time-warp estimation after the PCA: its per-texel maps and a few strips of samples
    from .warp import STRIP_BYTES, WORKING_BYTES_PER_TEXEL

    results += rows * WORKING_BYTES_PER_TEXEL + 6 * STRIP_BYTES
    if method == "gram":
        factors = 4 * cols * cols * 8 + rows * c * (4 + 8)
    else:
        factors = 6 * cols * k * 8 + rows * k * (4 + 8 + 8) + rows * c * 8
    per_row = cols * 4 + k * 8
    if filling:
        factors += (rows + cols) * c * 4 + cols * 4
        per_row += cols * (4 + 1)
    least = per_row * min(rows, 64)
    free = buffer_bytes(memory_budget, budget_scope, results + factors + 2 * CHUNK_BYTES, least,
                        f"compressing {steps} x 3 matrices of {rows} x {cols} into {c} components ({method})")
    # a power of two: the blocks (hence the float sums, hence the package's bytes) stay the
    # same when a rerun's process holds a little more or less memory
    # at most MAX_BLOCK_BYTES of data per block, whatever the budget: past a few hundred MB a
    # block only costs page faults and cache misses (full dome, 128 x 128 texels: 1.5 GB
    # blocks took 25 s where 187 MB ones took 19 s, bench/full_dome.py)
    fit = max(64, min(free // per_row, MAX_BLOCK_BYTES // (cols * 4)))
    if chunk_rows and fit >= chunk_rows:
        return int(min(rows, chunk_rows * (1 << (int(fit // chunk_rows).bit_length() - 1))))
    return int(min(rows, 1 << (int(fit).bit_length() - 1)))


# RGB -> YCoCg: luminance and two chroma channels, exactly invertible, decorrelating for most materials
_YCOCG = np.array([[0.25, 0.5, 0.25], [0.5, 0.0, -0.5], [-0.25, 0.5, -0.25]])


def _decorrelated_errors(root, names, sums, rows, components, method, passes, block_rows, device, energy,
                         client=None) -> dict:
    """Relative RGB error if the step were compressed in YCoCg with the same components per
    channel: reported beside the RGB figures (the package itself stays RGB). The inverse
    transform is not orthogonal, so the RGB error is measured with a last pass over the data."""
    import zarr

    from .pca import RowBlocks, run_pca

    paths = [str(root / n) for n in names]
    arrays = [zarr.open_array(p, mode="r") for p in paths]
    results, means = [], []
    for j in range(3):
        mean = (_YCOCG[j][:, None] * sums).sum(axis=0) / rows
        src = RowBlocks(paths, mean, block_rows, device, combine=list(_YCOCG[j]), client=client)
        results.append(run_pca(src, components, method, passes))
        means.append(mean)
    inverse = np.linalg.inv(_YCOCG)
    residual = 0.0
    for r0 in range(0, rows, block_rows):
        r1 = min(rows, r0 + block_rows)
        approx = [means[j] + (results[j].U[r0:r1] * results[j].S) @ results[j].V.T for j in range(3)]
        for i in range(3):
            rgb = sum(inverse[i, j] * approx[j] for j in range(3))
            residual += float(np.sum((np.asarray(arrays[i][r0:r1]) - rgb) ** 2))
    total = float(energy.sum())
    return {"space": "YCoCg", "rel_error_rgb": float(np.sqrt(residual / total)) if total > 0 else 0.0}
