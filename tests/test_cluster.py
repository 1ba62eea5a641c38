"""Every heavy stage on a dask.distributed cluster (issue 21): a LocalCluster of two worker
processes, one of which is killed (SIGKILL) while it runs one of the stage's tasks. The stage
must still finish, and its output must be byte for byte the local run's.

The stages are run as `tvbtf.process` runs them, on footage of the micro dome: simulate
(its shots and ground truth), calibrate (calibration.json), register (registration.json),
rectify (every image and rectified.json) and assemble (the matrices, their sums and
energies). Compress on a cluster is held to the local package in test_compression.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from tvbtf.acquisition.calibrate import calibrate
from tvbtf.acquisition.rectify import rectify, register_steps
from tvbtf.compression.assemble import assemble
from tvbtf.simulation.simulate import SimConfig, simulate

from conftest import MICRO_FOOTAGE, WorkerKiller

CONFIG = SimConfig(**MICRO_FOOTAGE, workers=2)


@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as c:
        yield c


def files_of(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def assert_same_files(local: Path, on_cluster: Path):
    a, b = files_of(local), files_of(on_cluster)
    assert sorted(a) == sorted(b)
    different = [name for name in a if a[name] != b[name]]
    assert not different, f"{len(different)} of {len(a)} files differ: {different[:5]}"


@pytest.fixture(scope="module")
def stages_local(tmp_path_factory, micro_footage):
    """Every stage run locally (two worker processes), the reference for the cluster runs; the
    footage is conftest's micro footage, simulated locally with CONFIG."""
    root = tmp_path_factory.mktemp("local")
    footage = micro_footage
    (root / "footage").symlink_to(footage)
    calibrate(footage, root / "calibration.json", workers=2)
    register_steps(footage, root / "calibration.json", resolution=8, out=root / "registration.json", workers=2)
    rectify(footage, root / "rectified", 8, root / "calibration.json", root / "registration.json", workers=2)
    # a budget of a few images per block: many blocks, so a killed worker leaves work to others
    assemble(root / "rectified", root / "matrices", memory_budget=20 * 8 * 8 * 3 * 4)
    return root


def test_simulate_on_a_cluster_with_a_worker_killed(client, stages_local, tmp_path):
    with WorkerKiller(client) as killer:
        simulate(tmp_path / "footage", CONFIG, scheduler=client)
    assert killer.killed, "no worker was killed: the test proved nothing"
    assert_same_files(stages_local / "footage", tmp_path / "footage")


def test_calibrate_and_register_on_a_cluster_with_a_worker_killed(client, stages_local, tmp_path):
    footage = stages_local / "footage"
    with WorkerKiller(client) as killer:
        calibrate(footage, tmp_path / "calibration.json", scheduler=client)
    assert killer.killed
    assert (tmp_path / "calibration.json").read_bytes() == (stages_local / "calibration.json").read_bytes()
    with WorkerKiller(client) as killer:
        register_steps(footage, stages_local / "calibration.json", resolution=8, out=tmp_path / "registration.json",
                       scheduler=client)
    assert killer.killed
    assert (tmp_path / "registration.json").read_bytes() == (stages_local / "registration.json").read_bytes()


def test_rectify_and_assemble_on_a_cluster_with_a_worker_killed(client, stages_local, tmp_path):
    footage = stages_local / "footage"
    with WorkerKiller(client) as killer:
        rectify(footage, tmp_path / "rectified", 8, stages_local / "calibration.json",
                stages_local / "registration.json", scheduler=client)
    assert killer.killed
    assert_same_files(stages_local / "rectified", tmp_path / "rectified")
    with WorkerKiller(client) as killer:
        # the local run's rectified images, so the matrices record the same source folder
        doc = assemble(stages_local / "rectified", tmp_path / "matrices", memory_budget=20 * 8 * 8 * 3 * 4,
                       scheduler=client)
    assert killer.killed
    assert doc["block_columns"] < doc["columns"] / 4  # many blocks: the kill left work for the other worker
    assert_same_files(stages_local / "matrices", tmp_path / "matrices")


@pytest.fixture(scope="module")
def real_cluster(tmp_path_factory):
    """`dask scheduler` and `dask worker` as an operator starts them (two one-thread workers)."""
    import json
    import subprocess
    import sys

    from distributed import Client

    folder = tmp_path_factory.mktemp("cluster")
    file = folder / "scheduler.json"
    dask = str(Path(sys.executable).parent / "dask")
    # each in its own process group, so that its children (the workers under their nanny) end with it
    procs = [subprocess.Popen([dask, "scheduler", "--scheduler-file", str(file), "--port", "0",
                               "--dashboard-address", ":0"], cwd=folder, stderr=subprocess.DEVNULL,
                              start_new_session=True)]
    try:
        deadline = time.monotonic() + 60
        while not file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        procs.append(subprocess.Popen([dask, "worker", "--scheduler-file", str(file), "--nworkers", "2",
                                       "--nthreads", "1", "--no-dashboard"], cwd=folder, stderr=subprocess.DEVNULL,
                                      start_new_session=True))
        with Client(scheduler_file=str(file)) as c:
            c.wait_for_workers(2, timeout=120)
        yield json.loads(file.read_text())["address"]
    finally:
        # killed, not terminated: the outputs are checked already, and a graceful close of the
        # workers and their nanny took 8 s of the suite
        for p in reversed(procs):
            os.killpg(p.pid, signal.SIGKILL)
        for p in procs:
            p.wait(timeout=30)


def test_process_on_a_real_scheduler_and_workers(real_cluster, stages_local, tmp_path, tvbtf_cli):
    """`tvbtf process --scheduler` against `dask scheduler` + `dask worker` processes: every stage's
    output is the local run's (the matrices by value: process's budget blocks them otherwise), and
    the package is the one a local compress makes of the same matrices."""
    import numpy as np
    import zarr

    from tvbtf.acquisition.footage import load_footage
    from tvbtf.compression.compress import compress_matrices

    footage = stages_local / "footage"
    out = tmp_path / "footage.tvbtf"
    tvbtf_cli("process", footage, out, "--resolution", "8", "--components", "8", "--scheduler", real_cluster,
              "--json", check=True)
    work = tmp_path / "footage.tvbtf.work"
    for name in ("calibration.json", "registration.json"):
        assert (work / name).read_bytes() == (stages_local / name).read_bytes(), name
    assert_same_files(stages_local / "rectified", work / "rectified")
    # the matrices as a local assemble lays them out under process's budget (the column
    # energies' float sums follow the block layout, so the layout must be the same)
    assemble(work / "rectified", tmp_path / "matrices", memory_budget=2 << 30, budget_scope="process")
    assert_same_files(tmp_path / "matrices", work / "matrices")
    for s in range(CONFIG.steps):
        for name in (f"S{s:02d}_R.zarr", f"S{s:02d}_clipped.zarr"):  # and the values are the small-block ones
            np.testing.assert_array_equal(zarr.open_array(str(work / "matrices" / name), mode="r")[:],
                                          zarr.open_array(str(stages_local / "matrices" / name), mode="r")[:])
    compress_matrices(work / "matrices", tmp_path / "local.tvbtf", 8, material="footage",
                      description=load_footage(footage).generator, memory_budget=2 << 30, budget_scope="process")
    assert out.read_bytes() == (tmp_path / "local.tvbtf").read_bytes()


_FAULTS_SCRIPT = """
import resource, sys
import numpy as np
sys.path.insert(0, sys.argv[1])
from tvbtf.common.parallel import tune_malloc_for_arrays

def faults():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(200):  # what a task's temporaries do: arrays of a few MiB, made and dropped
        a = np.empty(1 << 18)
        a[:] = 1.0
        del a
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

faults()
pinned = faults()
tune_malloc_for_arrays()
faults()
print(pinned, faults())
"""


def test_a_dask_workers_malloc_setting_is_undone_for_array_work(tmp_path):
    """dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536; in such a process every
    2 MiB temporary is a fresh mapping whose 512 pages fault in one by one, and after
    parallel.tune_malloc_for_arrays they come from the heap (measured here: ~102,000 faults for
    200 arrays, then none)."""
    import subprocess
    import sys

    env = dict(os.environ, MALLOC_TRIM_THRESHOLD_="65536")
    out = subprocess.run([sys.executable, "-c", _FAULTS_SCRIPT, str(Path(__file__).parent.parent / "backend")],
                         env=env, capture_output=True, text=True, check=True).stdout.split()
    pinned, tuned = int(out[0]), int(out[1])
    assert pinned > 200 * 400, pinned  # the pinned threshold: most of 512 pages per array
    assert tuned < pinned / 20, (pinned, tuned)
