"""`tvbtf fit`: assembled matrices -> the analytic layer and the residual matrices.

Reads a matrices folder (tvbtf assemble) by row blocks and fits, per texel and aging step, the
Principled layer of tvbtf.shading.layer to the texel's measured (view, light) samples, then
writes a matrices folder of the same format (docs/matrices-format.md) holding the *residual*:
the data minus the layer at every column. `tvbtf compress` of that folder writes a layered
package (format version 4): it factorizes the residual and takes the layer's maps, and the time
warp from the whole appearance (the folder names the matrices it was fitted to).

- Columns that are not measurements (refused cameras' interpolated views, samples clipped at
  every exposure) are left out of a texel's fit. A clipped sample's residual is its bound less
  the layer, still a lower bound, which compress fills as before.
- Each task is one step's block of FIT_TEXELS rows, its outputs written under .fit/ and marked
  done last: a killed run resumes at the blocks not done, on local processes or a dask cluster
  (tasks are idempotent; the residual's chunks are a block's rows, so no two tasks write one).
- The residual's column sums and energies (compress's mean and relative errors) are folded in
  per block, as assemble does for the data.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from .. import __version__
from ..common.atomic import atomic_file, write_text_atomic
from ..format.errors import TvbtfError
from ..format.schema import ANALYTIC_CHANNELS

MATRICES_NAME = "matrices.json"
PROGRESS_DIR = ".fit"
FIT_TEXELS = 128  # rows per task: the fit's batch, a few seconds to a minute of work
ANALYTIC_NAME = "analytic_S{step:02d}.npy"
MAPS = len(ANALYTIC_CHANNELS)  # channels of a fitted map (schema.ANALYTIC_CHANNELS)


def fitted_folder(doc: dict) -> bool:
    """Whether a matrices.json describes residual matrices of this stage."""
    return "analytic" in doc


def fit_matrices(matrices_dir, out, columns: int | None = None, device: str = "cpu", workers: int = 0,
                 scheduler=None, progress=None, coat: str | None = None, normal_map: bool = False) -> dict:
    """Fit the layer to every step of `matrices_dir` and write the residual matrices folder `out`
    (resumable); returns its matrices.json. columns: (view, light) pairs a texel's fit sees
    (tvbtf.shading.layer.fit_columns), at most the dome's. workers: local processes (0: one
    per core; one on a CUDA device, which batches the texels itself). coat: the analytic model's
    coat (tvbtf.shading.layer.COATS; default DEFAULT_COAT). normal_map: fit the Normal input too."""
    import zarr

    from ..compression.assemble import load_matrices
    from ..common.parallel import run_tasks, worker_count
    from ..compression.compress import check_mask, check_matrix
    from .layer import FIT_COLUMNS, coat_model

    model = coat_model(coat)

    doc = load_matrices(matrices_dir)
    if fitted_folder(doc):
        raise TvbtfError(matrices_dir, "already holds residual matrices of `tvbtf fit`; fit the assembled ones")
    root = Path(doc["root"]).resolve()
    out = Path(out)
    if (out / MATRICES_NAME).exists():
        raise TvbtfError(out, "already holds a finished fit; remove it or choose another folder")
    if out.exists() and any(out.iterdir()) and not (out / PROGRESS_DIR).is_dir():
        raise TvbtfError(out, "exists and is not an unfinished fit; choose an empty or new folder")
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise TvbtfError("--device", f"{device} requested but torch sees no CUDA device")
    rows, cols = doc["rows"], doc["columns"]
    r = doc["resolution"][0]
    steps = len(doc["matrices"])
    for s, names in enumerate(doc["matrices"]):
        for name in names:
            check_matrix(root / name, rows, cols)
        if doc.get("clipped"):
            check_mask(root / doc["clipped"][s], rows, cols)
    columns = int(columns or FIT_COLUMNS)
    settings = {"matrices": str(root), "columns": columns, "fit_texels": FIT_TEXELS, "model": model,
                "normal_map": bool(normal_map)}
    progress_dir = out / PROGRESS_DIR
    progress_dir.mkdir(parents=True, exist_ok=True)
    marker = progress_dir / "settings.json"
    if marker.exists() and json.loads(marker.read_text()) != settings:
        raise TvbtfError(out, "holds an unfinished fit of other matrices or settings; remove it or choose another folder")
    write_text_atomic(marker, json.dumps(settings))
    block_cols = int(doc["block_columns"])
    blocks = [(r0, min(rows, r0 + FIT_TEXELS)) for r0 in range(0, rows, FIT_TEXELS)]
    todo, done = [], 0
    for s, names in enumerate(doc["matrices"]):
        started = any(progress_dir.glob(f"S{s:02d}_R*.json"))
        for name in names:
            if not started:  # else a finished block's chunks are in it: keep them
                zarr.create_array(store=str(out / name), shape=(rows, cols), chunks=(FIT_TEXELS, block_cols),
                                  dtype="float32", compressors=None, fill_value=0.0, overwrite=True)
        for b, (r0, r1) in enumerate(blocks):
            if (progress_dir / f"S{s:02d}_R{b:05d}.json").exists():
                done += 1
            else:
                todo.append((s, b, r0, r1))
    total = steps * len(blocks)
    if progress:
        progress(done, total)
    init = (str(root), str(out.resolve()), doc, columns, device, model, bool(normal_map))
    workers = 1 if device.startswith("cuda") else worker_count(workers)
    for _ in run_tasks(_fit_block, todo, workers, _fit_init, init, scheduler=scheduler):
        done += 1
        if progress:
            progress(done, total)
    return _finish(doc, root, out, blocks, columns, model, r, normal_map)


_STATE: dict = {}


def _fit_init(root: str, out: str, doc: dict, columns: int, device: str, model: str, normal_map: bool) -> None:
    from .layer import fit_columns

    views, lights = np.asarray(doc["views"], np.float64), np.asarray(doc["lights"], np.float64)
    unmeasured = np.zeros(doc["columns"], bool)
    unmeasured[list(doc.get("unmeasured_columns", ()))] = True
    _STATE.update(root=Path(root), out=Path(out), doc=doc, views=views, lights=lights, unmeasured=unmeasured,
                  fit_columns=fit_columns(views, lights, columns), device=device, model=model, normal_map=normal_map)


def _fit_block(task: tuple) -> dict:
    """Fit rows r0:r1 of step s; writes their residual rows, maps, sums and report."""
    import zarr

    from ..compression.pca import _rows
    from .fit import fit_principled
    from .layer import layer_at_columns, params_to_maps

    s, b, r0, r1 = task
    st = _STATE
    doc, root, out = st["doc"], st["root"], st["out"]
    n_l = len(st["lights"])
    values = np.stack([_rows(str(root / name), r0, r1) for name in doc["matrices"][s]], -1)  # (n, C, 3)
    measured = np.broadcast_to(~st["unmeasured"], values.shape[:2]).copy()
    if doc.get("clipped") and doc.get("clipped_samples", [1] * (s + 1))[s]:
        measured &= ~_rows(str(root / doc["clipped"][s]), r0, r1)
    cols = st["fit_columns"]
    vi, li = cols // n_l, cols % n_l
    fit = fit_principled(values[:, cols], st["views"][vi], st["lights"][li], measured[:, cols], batch=r1 - r0,
                         device=st["device"], model=st["model"], normal_map=st["normal_map"])
    maps = params_to_maps(fit.params, r1 - r0, 1).reshape(r1 - r0, -1)
    texel_maps = maps[:, None, :]  # (n, 1, 12): layer_at_columns takes an image of maps
    residual = np.empty_like(values)
    for c0 in range(0, values.shape[1], 4096):  # the layer a few thousand columns at a time (float64 temporaries)
        c1 = min(values.shape[1], c0 + 4096)
        layer = layer_at_columns(texel_maps, st["views"], st["lights"], np.arange(c0, c1), st["model"])
        residual[:, c0:c1] = values[:, c0:c1] - layer[:, 0]
    for c, name in enumerate(doc["matrices"][s]):
        zarr.open_array(str(out / name), mode="r+")[r0:r1] = residual[..., c]
    res64 = residual.astype(np.float64)
    stats = np.stack([res64.sum(0).T, (res64 ** 2).sum(0).T])  # (2, 3, C): sums and energies per channel
    data_energy = float(np.sum(values.astype(np.float64) ** 2))
    stem = f"S{s:02d}_R{b:05d}"
    for suffix, array in (("maps", maps.astype(np.float32)), ("stats", stats)):
        with atomic_file(out / PROGRESS_DIR / f"{stem}_{suffix}.npy", overwrite=True) as tmp:
            with open(tmp, "wb") as f:
                np.save(f, array)
    report = {"rows": [r0, r1], "fit_rel_rmse": fit.rel_rmse.tolist(), "energy": data_energy}
    with atomic_file(out / PROGRESS_DIR / f"{stem}.json", overwrite=True) as tmp:  # last: the block is done
        tmp.write_text(json.dumps(report))
    return {"step": s, "block": b}


def _load_npy(path: Path, shape, *also) -> np.ndarray:
    """The array in `path`, of `shape` (or one of the shapes `also`)."""
    try:
        array = np.load(path)  # numeric arrays only: numpy refuses object arrays by default
    except (OSError, ValueError) as e:
        raise TvbtfError(path, f"is not a readable .npy array ({e}); remove it and rerun `tvbtf fit`") from None
    if array.shape not in (tuple(shape), *map(tuple, also)):
        raise TvbtfError(path, f"holds a {array.shape} array, {tuple(shape)} expected; remove it and rerun `tvbtf fit`")
    return array


def _finish(doc: dict, root: Path, out: Path, blocks, columns: int, model: str, r: int, normal_map: bool) -> dict:
    """Gather the blocks' outputs into the residual folder's maps, statistics and matrices.json."""
    progress_dir = out / PROGRESS_DIR
    steps, cols = len(doc["matrices"]), doc["columns"]
    sums, energy = np.zeros((steps, 3, cols)), np.zeros((steps, 3, cols))
    maps_names, reports = [], []
    for s in range(steps):
        maps = np.empty((doc["rows"], MAPS), np.float32)
        rel, data_energy = [], 0.0
        for b, (r0, r1) in enumerate(blocks):
            stem = progress_dir / f"S{s:02d}_R{b:05d}"
            maps[r0:r1] = _load_npy(Path(f"{stem}_maps.npy"), (r1 - r0, MAPS))
            stats = _load_npy(Path(f"{stem}_stats.npy"), (2, 3, cols))
            sums[s] += stats[0]
            energy[s] += stats[1]
            block = json.loads(Path(f"{stem}.json").read_text())
            rel += block["fit_rel_rmse"]
            data_energy += block["energy"]
        name = ANALYTIC_NAME.format(step=s)
        with atomic_file(out / name, overwrite=True) as tmp:
            with open(tmp, "wb") as f:
                np.save(f, maps.reshape(r, r, MAPS))
        maps_names.append(name)
        reports.append({"age": doc["time"]["steps"][s]["age"], "fit_rel_rmse_median": float(np.median(rel)),
                        "fit_rel_rmse_worst": float(np.max(rel)),
                        "residual_energy_share": float(energy[s].sum() / max(data_energy, 1e-300))})
    for name in doc.get("clipped", ()):  # the masks as they are (a byte per sample)
        if not (out / name).exists():
            shutil.copytree(root / name, out / f".{name}.partial")
            os.replace(out / f".{name}.partial", out / name)
    np.save(out / "column_sums.npy", sums)
    np.save(out / "column_energy.npy", energy)
    result = {k: v for k, v in doc.items() if k != "root"}
    result.update({
        "generator": f"tvbtf {__version__} fit", "chunk_rows": FIT_TEXELS,
        "column_sums": "column_sums.npy", "column_energy": "column_energy.npy",
        "layout": doc["layout"].replace("reflectance factor", "reflectance factor less the analytic layer"),
        "analytic": {"model": model, "normal_map": bool(normal_map), "maps": maps_names, "appearance": str(root),
                     "fit_columns": min(columns, cols), "steps": reports},
    })
    with atomic_file(out / MATRICES_NAME, overwrite=True) as tmp:
        tmp.write_text(json.dumps(result, indent=1) + "\n")
    shutil.rmtree(progress_dir, ignore_errors=True)
    return result


def check_finished_fit(folder, coat: str | None, normal_map: bool = False) -> None:
    """TvbtfError unless the finished fit in `folder` is of `coat`'s model (default DEFAULT_COAT),
    with a normal map or without as asked."""
    from .layer import DEFAULT_COAT, coat_model

    wanted = coat_model(coat)
    doc = json.loads((Path(folder) / MATRICES_NAME).read_text())
    model = doc.get("analytic", {}).get("model")
    if model != wanted:
        raise TvbtfError(folder, f"holds a finished fit of the analytic model {model!r}, not --coat "
                                 f"{coat or DEFAULT_COAT}'s ({wanted!r}); remove it to fit again")
    fitted = bool(doc.get("analytic", {}).get("normal_map", False))
    if fitted != bool(normal_map):
        raise TvbtfError(folder, f"holds a finished fit {'with' if fitted else 'without'} a normal map, not "
                                 f"{'with' if normal_map else 'without'} as asked; remove it to fit again")


def load_layer(doc: dict) -> list[np.ndarray]:
    """The (H, W, 12) maps of a fitted matrices folder's steps (doc from load_matrices), checked;
    a folder fitted before the normal map (10 channels) has the surface's normal."""
    from ..format.schema import ANALYTIC_CHANNELS_FLAT, ANALYTIC_MODELS, analytic_map_problem, padded_analytic

    root = Path(doc["root"])
    if doc["analytic"].get("model") not in ANALYTIC_MODELS:
        raise TvbtfError(root / MATRICES_NAME, f"analytic.model {doc['analytic'].get('model')!r} is not one of "
                                               f"{', '.join(ANALYTIC_MODELS)}")
    r = doc["resolution"][0]
    maps = []
    for name in doc["analytic"]["maps"]:
        m = padded_analytic(_load_npy(root / name, (r, r, MAPS), (r, r, len(ANALYTIC_CHANNELS_FLAT))))
        problem = analytic_map_problem(m, (r, r))
        if problem:
            raise TvbtfError(root / name, problem)
        maps.append(m)
    return maps
