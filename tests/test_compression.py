"""Assembly and compression: PCA methods against the exact SVD, resumable assembly, memory
budget, dask, and `tvbtf process` end to end on both simulated materials."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tvbtf.compression.assemble import assemble, load_matrices
from tvbtf.common.directions import dome_subset
from tvbtf.quality.evaluate import evaluate_package
from tvbtf.compression.pca import RowBlocks, pca_svd_lowrank, relative_error, run_pca

ROOT = Path(__file__).resolve().parent.parent


def _btf_like(rows=6000, cols=400, rank=200, seed=0):
    """Mean + 1/k spectrum + noise: the slowly decaying spectrum BTFs have."""
    rng = np.random.default_rng(seed)
    U = np.linalg.qr(rng.standard_normal((rows, rank)))[0]
    V = np.linalg.qr(rng.standard_normal((cols, rank)))[0]
    M = (U / np.arange(1, rank + 1)) @ V.T * 50 + 0.003 * rng.standard_normal((rows, cols)) + rng.uniform(0, 1, cols)
    return M.astype(np.float32)


# EM-PCA at the CLI's default 3 passes (2 iterations): 1.011-1.047 x optimal over _btf_like
# seeds 0-9 at c = 8 (median 1.026) and 1.020-1.035 at c = 32 (median 1.024); bound 1.06 = the
# worst plus a third of the spread. Its trailing singular values are then up to 20 % off (the
# last components converge slowest), so only the leading half is held to 1 %.
@pytest.mark.parametrize("method,passes,tolerance,tail_rtol", [("gram", 2, 1e-4, 0.05), ("subspace", 3, 0.01, 0.05),
                                                               ("empca", 16, 0.01, 0.05), ("empca", 3, 0.06, None)])
@pytest.mark.parametrize("c", [8, 32])
def test_pca_methods_against_the_exact_svd(method, passes, tolerance, tail_rtol, c):
    M = _btf_like()
    mean = M.mean(axis=0)
    C = (M - mean).astype(np.float64)
    sv = np.linalg.svd(C, compute_uv=False)
    energy = float(np.sum(C ** 2))
    optimum = np.sqrt((energy - np.sum(sv[:c] ** 2)) / energy)
    r = run_pca(RowBlocks(M, mean, 1000), c, method, passes)
    err = np.linalg.norm(C - (r.U * r.S) @ r.V.T) / np.sqrt(energy)
    assert err / optimum < 1 + tolerance, (method, err / optimum)
    assert relative_error(energy, r.S) == pytest.approx(err, rel=1e-3)  # the report's formula is exact
    np.testing.assert_allclose(r.U.T @ r.U, np.eye(c), atol=1e-4)
    np.testing.assert_allclose(r.V.T @ r.V, np.eye(c), atol=1e-4)
    assert r.passes == passes
    np.testing.assert_allclose(r.S[: c // 2], sv[: c // 2], rtol=0.01)  # the leading ones; the last ones converge slowest
    if tail_rtol is not None:
        np.testing.assert_allclose(r.S, sv[:c], rtol=tail_rtol)


def test_the_cli_default_passes_are_what_the_pca_tests_check():
    """The EM-PCA and subspace cases above test the passes `tvbtf compress` uses by default."""
    import inspect

    from tvbtf.cli import compress
    from tvbtf.compression.pca import run_pca

    assert inspect.signature(compress).parameters["passes"].default.default == 3
    assert inspect.signature(run_pca).parameters["passes"].default == 3


def test_svd_lowrank_baseline_is_what_it_claims():
    M = _btf_like(2000, 200, 100)
    r = pca_svd_lowrank(M, M.mean(axis=0), 16)
    C = M - M.mean(axis=0)
    sv = np.linalg.svd(C, compute_uv=False)
    assert r.S[0] == pytest.approx(sv[0], rel=1e-3)


def _digest(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_resumed_assembly_is_bit_identical(processed_footage, tmp_path):
    _, rect = processed_footage
    whole = tmp_path / "whole"
    assemble(rect, whole, memory_budget=64 << 20)

    class Stop(Exception):
        pass

    def stop(done, total):
        if done == 2:
            raise Stop

    part = tmp_path / "part"
    with pytest.raises(Stop):
        assemble(rect, part, memory_budget=64 << 20, progress=stop)
    assert not (part / "matrices.json").exists()
    assemble(rect, part, memory_budget=64 << 20)
    a, b = _digest(whole), _digest(part)
    a.pop("matrices.json"), b.pop("matrices.json")  # names its own folder
    assert a == b
    doc = load_matrices(whole)
    assert doc["rows"] == 256 and doc["columns"] == 625
    # the matrix really holds the images: one column against its EXR
    import zarr
    from tvbtf.common.images import read_rgba
    from tvbtf.acquisition.rectify import image_name
    m = zarr.open_array(str(whole / doc["matrices"][1][2]), mode="r")
    img = read_rgba((rect / image_name(1, 3, 7)).read_bytes(), "x")
    np.testing.assert_array_equal(m[:, 3 * 25 + 7], img[:, :, 2].ravel())


def _peak_rss_mb(args) -> tuple[float, subprocess.CompletedProcess]:
    """Peak RSS (MiB) of `tvbtf ARGS` in a fresh process: the kernel's high-water mark of its
    memory map (VmHWM; ru_maxrss would carry over the forking pytest's size across exec)."""
    code = ("import sys; from tvbtf.cli import main; from tvbtf.compression.memory import peak_resident_bytes; "
            "rc = main(sys.argv[1:]); print('PEAK', peak_resident_bytes() / 2 ** 20); sys.exit(rc)")
    proc = subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True, timeout=600,
                          env={**__import__("os").environ, "PYTHONPATH": str(ROOT / "backend")})
    peak = [line for line in proc.stdout.splitlines() if line.startswith("PEAK")]
    return (float(peak[-1].split()[1]) if peak else 0.0), proc


def test_memory_budget_holds(tmp_path):
    """`--memory-budget` bounds the whole process: assembling 180 MB of images and compressing
    the matrices peak within the budget + 10 %, however small the budget; a budget below what
    the process needs is refused up front with the figure it needs."""
    from tvbtf.common.images import write_rgba
    from tvbtf.acquisition.rectify import RECTIFIED_NAME, image_name

    rect = tmp_path / "rect"
    rng = np.random.default_rng(0)
    r = 128
    d = dome_subset("tiny")
    n = len(d)
    for v in range(n):
        for l in range(n):
            p = rect / image_name(0, v, l)
            p.parent.mkdir(parents=True, exist_ok=True)
            write_rgba(p, rng.random((r, r, 4), dtype=np.float32))
    angles = d.angles_deg().tolist()
    index = {"format": "tvbtf-rectified", "format_version": 1, "resolution": [r, r], "size_mm": [50, 50],
             "views": d.vectors.tolist(), "lights": d.vectors.tolist(), "views_deg": angles, "lights_deg": angles,
             "time": {"unit": "min", "steps": [{"age": 0, "label": ""}]}, "shots": {"total": n * n, "done": n * n, "skipped": 0},
             "skipped": [], "registration": [], "step_cameras": [], "exposure_factors": {}}
    (rect / RECTIFIED_NAME).write_text(json.dumps(index))
    assert r * r * 3 * 4 * n * n / 2 ** 20 > 100  # more data than the budgets below leave for buffers

    for budget in (160, 300):
        peak, proc = _peak_rss_mb(["assemble", rect, tmp_path / f"m{budget}", "--memory-budget", f"{budget}M"])
        assert proc.returncode == 0, proc.stderr
        assert peak <= 1.1 * budget, (budget, peak)
    peak, proc = _peak_rss_mb(["assemble", rect, tmp_path / "m64", "--memory-budget", "64M"])
    assert proc.returncode == 2 and "--memory-budget: 64.0 MiB is too small" in proc.stderr, proc.stderr
    assert "give at least" in proc.stderr and not (tmp_path / "m64").exists()

    # compression: torch alone takes ~270 MiB, and what the process holds at the start varies by
    # a few MiB with the machine, so the budget is set 15 % above the least one the refusal names
    # (a fixed 400 MiB once passed by 0.1 MiB and failed by as little)
    import re

    peak, proc = _peak_rss_mb(["compress", tmp_path / "m300", tmp_path / "q.tvbtf", "--components", "24",
                               "--memory-budget", "200M"])
    assert proc.returncode == 2 and "--memory-budget: 200.0 MiB is too small for compressing" in proc.stderr, proc.stderr
    assert not (tmp_path / "q.tvbtf").exists()
    least = float(re.search(r"give at least ([0-9.]+) MiB", proc.stderr).group(1))
    assert 300 < least < 600, least
    budget = round(1.15 * least)
    peak, proc = _peak_rss_mb(["compress", tmp_path / "m300", tmp_path / "p.tvbtf", "--components", "24",
                               "--memory-budget", f"{budget}M"])
    assert proc.returncode == 0, proc.stderr
    assert peak <= 1.1 * budget, (budget, peak)
    # the matrices are the same whatever the budget (only their chunking differs)
    import zarr
    a = zarr.open_array(str(tmp_path / "m160" / "S00_G.zarr"), mode="r")
    b = zarr.open_array(str(tmp_path / "m300" / "S00_G.zarr"), mode="r")
    np.testing.assert_array_equal(a[:], b[:])


def test_dask_local_cluster_gives_the_same_package(processed_footage, tmp_path):
    """compress on a LocalCluster of two worker processes, one of them killed while it runs a
    block's kernel, writes the local package's bytes."""
    from distributed import Client, LocalCluster

    from conftest import WorkerKiller
    from tvbtf.compression.compress import compress_matrices

    _, rect = processed_footage
    mats = tmp_path / "m"
    assemble(rect, mats)
    local = compress_matrices(mats, tmp_path / "local.tvbtf", 16, method="subspace")
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client, WorkerKiller(client) as killer:
        compress_matrices(mats, tmp_path / "dask.tvbtf", 16, method="subspace", scheduler=client)
    assert killer.killed, "no worker was killed: the test proved nothing"
    assert (tmp_path / "local.tvbtf").read_bytes() == (tmp_path / "dask.tvbtf").read_bytes()
    assert local["steps"][0]["channels"]["R"]["passes"] == 3


def test_process_end_to_end(moving_sample_footage, tmp_path, tvbtf_cli):
    """tvbtf process on a tiny dome: the package decodes to >= 40 dB of the rectified input at c = 32.
    Car paint whose sample moved in its holder (registration needed); rust goes through
    `process` in the kill test and through each stage in test_acquisition."""
    footage = moving_sample_footage
    out = tmp_path / "carpaint.tvbtf"
    proc = tvbtf_cli("process", footage, out, "--resolution", "16", "--components", "32", "--json")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    work = Path(report["work"])
    vs_rect = evaluate_package(out, work / "rectified")
    # car paint's clear coat at its mirror directions reads ~70 x white: the default ladder's
    # dark level (a quarter of the flash power) holds it, so the truth is met over every texel
    vs_truth = evaluate_package(out, footage)
    assert report["clipped_share"] == 0.0
    for st in vs_rect["steps"]:
        assert min(st["psnr_db"].values()) >= 40.0, st
        assert max(st["rel_rmse"].values()) < 0.02, st
    assert vs_rect["compression_ratio_raw"] > 100
    for st in vs_truth["steps"]:
        assert min(st["psnr_db"].values()) >= 35.0, st
        # issue 18's bound; measured 1.3-2.4 % here (seed 0, 16 texels), 5.7-9.7 % at 32 texels
        # and 5 steps (docs/rectified-format.md)
        assert max(st["rel_rmse"].values()) < 0.10, st
    # resuming: every stage is done, a rerun only recompresses
    again = json.loads(tvbtf_cli("process", footage, out, "--resolution", "16", "--components", "32", "--json",
                                 "--overwrite", check=True).stdout)
    assert again["stage_seconds"]["rectify"] == 0.0 and again["stage_seconds"]["calibrate"] == 0.0


def test_eval_cli_json_and_plots(processed_footage, tmp_path, tvbtf_cli):
    import zarr

    footage, rect = processed_footage
    mats = tmp_path / "m"
    doc = assemble(rect, mats)
    tvbtf_cli("compress", mats, tmp_path / "p.tvbtf", "--components", "8", "--method", "gram", check=True)
    out = json.loads(tvbtf_cli("eval", tmp_path / "p.tvbtf", "--reference", footage, "--json", "--plots",
                               tmp_path / "plots", check=True).stdout)
    assert {"steps", "compression_ratio_hdr", "compression_ratio_raw"} <= set(out)
    assert len(out["steps"]) == 3 and {"age", "psnr_db", "rel_rmse"} <= set(out["steps"][0])
    assert set(out["steps"][0]["psnr_db"]) == {"R", "G", "B"}
    assert out["reference_kind"] == "ground truth" and out["compression_ratio_raw"] > 100
    # against the rectified images it was compressed from, eval's error curve is the Eckart-Young
    # optimum of the exact PCA: sqrt(sum of the trailing squared singular values) / |M|
    assert doc["saturated_texels"] == 0  # every texel measured: eval counts all of them
    vs_rect = json.loads(tvbtf_cli("eval", tmp_path / "p.tvbtf", "--reference", rect, "--json", check=True).stdout)
    for step, ch in ((0, 0), (2, 0), (2, 2)):
        M = np.asarray(zarr.open_array(str(mats / doc["matrices"][step][ch]), mode="r")[:], np.float64)
        sv = np.linalg.svd(M - M.mean(axis=0), compute_uv=False)
        curve = vs_rect["steps"][step]["RGB"[ch]]["rel_rmse_by_components"]
        assert sorted(curve, key=int) == ["1", "2", "4", "8"]
        for c, err in curve.items():
            optimum = np.sqrt(np.sum(sv[int(c):] ** 2)) / np.linalg.norm(M)
            assert err == pytest.approx(optimum, rel=2e-3), (step, ch, c, err, optimum)
    for name in ("spectrum.png", "error_vs_components.png", "error_maps.png"):
        assert (tmp_path / "plots" / name).read_bytes()[:4] == b"\x89PNG"


def test_eval_compares_at_the_package_resolution(processed_footage, tmp_path, tvbtf_cli):
    """A package at half the simulation's resolution is compared with the truth's area averages
    over its own texels. Its input is the 16-texel rectified data averaged 2 x 2 (a rectified
    texel is an area average, so this is what rectifying at 8 texels measures, less the noise
    of a second rectification); it must read as close to the truth as the 16-texel package."""
    from tvbtf.common.images import read_rgba, write_rgba
    from tvbtf.acquisition.rectify import RECTIFIED_NAME

    footage, rect = processed_footage
    half = tmp_path / "rect8"
    for image in rect.rglob("*.exr"):
        px = read_rgba(image.read_bytes(), str(image))
        out = half / image.relative_to(rect)
        out.parent.mkdir(parents=True, exist_ok=True)
        blocks = px.reshape(8, 2, 8, 2, 4)
        write_rgba(out, np.concatenate([blocks[..., :3].mean(axis=(1, 3)), blocks[..., 3:].min(axis=(1, 3))], -1))
    index = json.loads((rect / RECTIFIED_NAME).read_text())
    index["resolution"] = [8, 8]
    (half / RECTIFIED_NAME).write_text(json.dumps(index))
    reports = {}
    for name, source in (("16", rect), ("8", half)):
        assemble(source, tmp_path / f"m{name}")
        tvbtf_cli("compress", tmp_path / f"m{name}", tmp_path / f"p{name}.tvbtf", "--components", "16", check=True)
        reports[name] = json.loads(tvbtf_cli("eval", tmp_path / f"p{name}.tvbtf", "--reference", footage, "--json",
                                             check=True).stdout)
    for fine, coarse in zip(reports["16"]["steps"], reports["8"]["steps"]):
        for ch in "RGB":
            # averaging halves the noise, and 16 components hold more of 64 texels than of 256
            assert coarse["psnr_db"][ch] > fine["psnr_db"][ch] - 1.0, (fine, coarse)
            assert coarse["psnr_db"][ch] > 35.0, coarse


def test_area_average_weights_resample_the_bilinear_truth():
    """The truth's texel-area averages on another grid: the same grid gives texel_area_average,
    a grid twice as fine averaged 2 x 2 gives it too (area averages add up), rows sum to 1, and
    a grid 3 / 2 as fine matches a brute-force integral of the tiling bilinear function."""
    from tvbtf.quality.evaluate import area_average_weights, texel_area_average, texel_area_average_at

    rng = np.random.default_rng(1)
    values = rng.random((6, 6, 3)).astype(np.float32)
    np.testing.assert_allclose(texel_area_average_at(values, 6, 6), texel_area_average(values), atol=1e-6)
    fine = texel_area_average_at(values, 12, 12)
    np.testing.assert_allclose(fine.reshape(6, 2, 6, 2, 3).mean(axis=(1, 3)), texel_area_average(values), atol=1e-6)
    for n_in, n_out in ((6, 9), (7, 3), (5, 5)):
        w = area_average_weights(n_in, n_out)
        np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
        # brute force: the periodic piecewise-linear interpolant sampled densely over each cell
        x = (np.arange(n_out * 999) + 0.5) / (n_out * 999)
        pos = x * n_in - 0.5
        i0 = np.floor(pos).astype(int)
        f = pos - i0
        basis = np.zeros((len(x), n_in))
        basis[np.arange(len(x)), i0 % n_in] += 1 - f
        basis[np.arange(len(x)), (i0 + 1) % n_in] += f
        np.testing.assert_allclose(basis.reshape(n_out, 999, n_in).mean(axis=1), w, atol=1e-5)


def _clipped_low_rank(tmp_path, rows=600, cols=40, rank=3, seed=0):
    """A non-negative rank-3 matrix whose brightest samples in five columns are clipped: the
    matrix records them at the clip level (a lower bound) and the mask marks them."""
    import zarr

    rng = np.random.default_rng(seed)
    truth = rng.gamma(2.0, 1.0, (rows, rank)) @ rng.gamma(2.0, 1.0, (rank, cols))
    mask = np.zeros((rows, cols), bool)
    for j in (3, 11, 17, 25, 31):
        cap = np.percentile(truth[:, j], 90)
        mask[:, j] = truth[:, j] > cap
    recorded = np.where(mask, np.minimum(truth, np.array([np.percentile(truth[:, j], 90) for j in range(cols)])),
                        truth).astype(np.float32)
    matrix = zarr.create_array(store=str(tmp_path / "m.zarr"), shape=(rows, cols), chunks=(128, cols),
                               dtype="float32", compressors=None)
    matrix[:] = recorded
    stored = zarr.create_array(store=str(tmp_path / "mask.zarr"), shape=(rows, cols), chunks=(128, cols),
                               dtype="bool", fill_value=False, compressors=None)
    stored[:] = mask
    return truth, recorded, mask


@pytest.mark.parametrize("method", ["gram", "subspace"])
def test_clipped_samples_are_filled_as_missing_not_taken_as_measured(tmp_path, method):
    """Censored EM imputation (compress with a clipped-sample mask): a rank-3 matrix with 10 % of
    five columns clipped at the column's 90th percentile. The plain PCA reconstructs the clip
    level there; the filled one the true values, which the other columns determine."""
    from tvbtf.compression.compress import FILL_ROUNDS, _pca_filling_clipped

    truth, recorded, mask = _clipped_low_rank(tmp_path)
    rows = truth.shape[0]
    sums = recorded.astype(np.float64).sum(axis=0)
    energy = (recorded.astype(np.float64) ** 2).sum(axis=0)
    plain = run_pca(RowBlocks(recorded, sums / rows, 128), 3, method)
    plain_recon = sums / rows + (plain.U * plain.S) @ plain.V.T
    result, mean, total, report = _pca_filling_clipped(tmp_path / "m.zarr", tmp_path / "mask.zarr", sums, energy, 3,
                                                       method, 3, 128, "cpu", None)
    recon = mean + (result.U * result.S) @ result.V.T
    shortfall = np.sqrt(np.mean((truth - recorded)[mask] ** 2))
    plain_error = np.sqrt(np.mean((plain_recon - truth)[mask] ** 2)) / shortfall
    filled_error = np.sqrt(np.mean((recon - truth)[mask] ** 2)) / shortfall
    # measured on seeds 0-5 (both methods alike): plain 0.50-0.57 of the shortfall below the
    # truth, filled 0.0035-0.0078 after 10-12 rounds
    assert plain_error > 0.3, plain_error
    assert filled_error < 0.03, filled_error
    assert 1 < report["rounds"] <= FILL_ROUNDS and report["last_change"] < 1e-2
    # the mean and energy are those of the filled matrix, as the package and its errors need
    filled = np.where(mask, recon, recorded)
    np.testing.assert_allclose(mean, filled.mean(axis=0), rtol=1e-3)
    assert total == pytest.approx(float((filled ** 2).sum()), rel=1e-3)
    # the measured samples are still reproduced
    assert np.abs(recon - truth)[~mask].max() < 1e-2 * truth.max()
