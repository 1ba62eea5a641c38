"""The fit stage (tvbtf.shading.fit_stage): assembled matrices -> the analytic layer and the
residual matrices, then a layered package from footage (issue 19)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

# a texel's fit sees this many (view, light) pairs here (the tiny dome has 625): the stage's
# arithmetic is what is tested, the fit's quality has its own tests (test_analytic_layer)
COLUMNS = 100


@pytest.fixture(scope="module")
def fitted(processed_footage, tmp_path_factory):
    from tvbtf.compression.assemble import assemble
    from tvbtf.shading.fit_stage import fit_matrices

    _, rect = processed_footage
    root = tmp_path_factory.mktemp("fit")
    assemble(rect, root / "matrices")
    stopped = []

    def stop_after_two(done, total):
        if done >= 2 and not stopped:
            stopped.append(done)
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):  # a run stopped after two blocks, then resumed
        fit_matrices(root / "matrices", root / "residual", columns=COLUMNS, workers=1, progress=stop_after_two)
    assert (root / "residual" / ".fit").is_dir() and not (root / "residual" / "matrices.json").exists()
    doc = fit_matrices(root / "matrices", root / "residual", columns=COLUMNS, workers=1)
    return root, doc


def test_residual_plus_layer_is_the_data_at_every_column(fitted):
    from tvbtf.compression.assemble import load_matrices
    from tvbtf.compression.pca import _rows
    from tvbtf.shading.fit_stage import load_layer
    from tvbtf.shading.layer import layer_at_columns

    root, _ = fitted
    data, res = load_matrices(root / "matrices"), load_matrices(root / "residual")
    assert res["analytic"]["fit_columns"] == COLUMNS and not (root / "residual" / ".fit").exists()
    maps = load_layer(res)
    views, lights = np.asarray(data["views"]), np.asarray(data["lights"])
    sums, energy = np.load(root / "residual" / "column_sums.npy"), np.load(root / "residual" / "column_energy.npy")
    for s, names in enumerate(data["matrices"]):
        layer = layer_at_columns(maps[s], views, lights, np.arange(data["columns"]),
                                 res["analytic"]["model"]).reshape(data["rows"], -1, 3)
        for c, name in enumerate(names):
            m = _rows(str(root / "matrices" / name), 0, data["rows"])
            r = _rows(str(root / "residual" / res["matrices"][s][c]), 0, data["rows"])
            # float32 storage of both: a few ulps of the data's peak
            np.testing.assert_allclose(r + layer[..., c], m, rtol=0, atol=4e-7 * np.abs(m).max())
            np.testing.assert_allclose(sums[s, c], r.astype(np.float64).sum(0), rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(energy[s, c], (r.astype(np.float64) ** 2).sum(0), rtol=1e-9, atol=1e-12)
        # the layer carries most of the appearance: measured here 0.1-4.6 % left (a 25-camera
        # dome's noise and rust's cast shadows), asserted with room
        assert res["analytic"]["steps"][s]["residual_energy_share"] < 0.15


def test_a_resumed_fit_equals_an_unbroken_one_on_a_cluster(fitted, tmp_path):
    """The fixture's fit was stopped and resumed on this process; one on a dask LocalCluster of
    two worker processes, one of them killed while it fits a block, writes the same bytes (the
    fit runs on one thread, so its float reductions are the same wherever it runs, and a block
    fitted again overwrites the same chunks)."""
    from distributed import Client, LocalCluster

    from conftest import WorkerKiller
    from tvbtf.shading.fit_stage import fit_matrices

    root, doc = fitted
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client, WorkerKiller(client) as killer:
        fresh = fit_matrices(root / "matrices", tmp_path / "residual", columns=COLUMNS, scheduler=client)
    assert killer.killed, "no worker was killed: the test proved nothing"
    for name in doc["analytic"]["maps"]:
        assert (tmp_path / "residual" / name).read_bytes() == (root / "residual" / name).read_bytes()
    for names in doc["matrices"]:
        for name in names:
            for chunk in (root / "residual" / name / "c").rglob("*"):
                if chunk.is_file():
                    other = tmp_path / "residual" / name / chunk.relative_to(root / "residual" / name)
                    assert other.read_bytes() == chunk.read_bytes(), chunk
    assert fresh["analytic"]["steps"] == doc["analytic"]["steps"]


def test_layered_package_from_matrices_is_as_right_as_the_btf_at_measured_directions(fitted, processed_footage,
                                                                                     tmp_path, tvbtf_cli):
    """The issue's measured-directions check: eval --reference rel_rmse no more than 0.5 %
    (absolute) worse than the BTF-only package of the same matrices and components."""
    from tvbtf.package.io import open_package

    footage, _ = processed_footage
    root, _ = fitted
    for name, folder in (("layered", "residual"), ("btf", "matrices")):
        tvbtf_cli("compress", str(root / folder), str(tmp_path / f"{name}.tvbtf"), "--components", "8", check=True)
    with open_package(tmp_path / "layered.tvbtf") as pkg:
        assert pkg.has_analytic and pkg.analytic(0).shape == (16, 16, 12)
    figures = {}
    for name in ("layered", "btf"):
        out = tvbtf_cli("eval", str(tmp_path / f"{name}.tvbtf"), "--reference", str(footage), "--json", check=True)
        figures[name] = json.loads(out.stdout)
    for a, b in zip(figures["layered"]["steps"], figures["btf"]["steps"]):
        for channel in ("R", "G", "B"):
            assert a["rel_rmse"][channel] <= b["rel_rmse"][channel] + 0.005, (a["rel_rmse"], b["rel_rmse"])


def test_compress_refuses_a_residual_whose_appearance_is_gone(fitted, tmp_path, tvbtf_cli):
    root, _ = fitted
    shutil.copytree(root / "residual", tmp_path / "residual")
    doc = json.loads((tmp_path / "residual" / "matrices.json").read_text())
    doc["analytic"]["appearance"] = str(tmp_path / "gone")
    (tmp_path / "residual" / "matrices.json").write_text(json.dumps(doc))
    out = tvbtf_cli("compress", str(tmp_path / "residual"), str(tmp_path / "p.tvbtf"))
    assert out.returncode != 0 and "gone" in out.stderr and not (tmp_path / "p.tvbtf").exists()


def test_fit_refuses_its_own_output_and_a_torn_map(fitted, tmp_path, tvbtf_cli):
    root, _ = fitted
    out = tvbtf_cli("fit", str(root / "residual"), str(tmp_path / "again"))
    assert out.returncode != 0 and "residual matrices" in out.stderr
    shutil.copytree(root / "residual", tmp_path / "residual")
    (tmp_path / "residual" / "analytic_S01.npy").write_bytes(b"\x93NUMPY torn")
    out = tvbtf_cli("compress", str(tmp_path / "residual"), str(tmp_path / "p.tvbtf"))
    assert out.returncode != 0 and "analytic_S01.npy" in out.stderr and not (tmp_path / "p.tvbtf").exists()


def test_a_finished_fit_of_another_coat_is_not_reused_and_a_bad_coat_is_refused(fitted, tmp_path, tvbtf_cli):
    """The fit records its model; the package made from it carries that model; `process
    --analytic` refuses a work folder whose finished fit is of another coat than asked, and a
    coat that is neither is refused before any work."""
    from tvbtf.format.errors import TvbtfError
    from tvbtf.package.io import open_package
    from tvbtf.shading.fit_stage import check_finished_fit
    from tvbtf.shading.layer import COATS, DEFAULT_COAT

    root, doc = fitted
    assert doc["analytic"]["model"] == COATS[DEFAULT_COAT]
    check_finished_fit(root / "residual", DEFAULT_COAT)  # the same coat: reused
    other = next(c for c in COATS if c != DEFAULT_COAT)
    with pytest.raises(TvbtfError, match=f"--coat {other}"):
        check_finished_fit(root / "residual", other)
    out = tvbtf_cli("compress", str(root / "residual"), str(tmp_path / "p.tvbtf"))
    assert out.returncode == 0, out.stderr
    with open_package(tmp_path / "p.tvbtf") as pkg:
        assert pkg.analytic_model == COATS[DEFAULT_COAT]
    out = tvbtf_cli("fit", str(root / "matrices"), str(tmp_path / "f"), "--coat", "lacquer")
    assert out.returncode != 0 and "--coat" in out.stderr and "lacquer" in out.stderr and not (tmp_path / "f").exists()
    # nor is one without a normal map when one is asked for (process --analytic --normal-map)
    assert doc["analytic"]["normal_map"] is False
    with pytest.raises(TvbtfError, match="without a normal map"):
        check_finished_fit(root / "residual", DEFAULT_COAT, normal_map=True)
