"""Shared fixtures: small packages with known content, built once per session."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "backend"))

from tvbtf.simulation.materials import Rust  # noqa: E402
from tvbtf.simulation.synth import random_content, synth_content  # noqa: E402
from tvbtf.common.directions import dome_subset  # noqa: E402
from tvbtf.package.io import write_package  # noqa: E402


@pytest.fixture(scope="session")
def random_package(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("pkg") / "random"
    return write_package(path, random_content())


@pytest.fixture(scope="session")
def random_zip(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("pkg") / "random.tvbtf"
    return write_package(path, random_content())


@pytest.fixture(scope="session")
def warped_package(tmp_path_factory) -> Path:
    """Random factors and random time-warp maps (format version 2)."""
    path = tmp_path_factory.mktemp("pkg") / "warped.tvbtf"
    return write_package(path, random_content(time_warp=True, seed=4))


RUST_AGES = (0.0, 35.0, 70.0)


@pytest.fixture(scope="session")
def rust_material() -> Rust:
    return Rust(resolution=8, seed=3, ages=RUST_AGES)


@pytest.fixture(scope="session")
def rust_package(tmp_path_factory, rust_material) -> Path:
    """The rust model on the tiny dome, 8 x 8 texels, all 64 components: exact but for float32."""
    d = dome_subset("tiny")
    content = synth_content(rust_material, RUST_AGES, d, d, components=64)
    return write_package(tmp_path_factory.mktemp("pkg") / "rust.tvbtf", content)


@pytest.fixture()
def tvbtf_cli():
    """Run the CLI in a subprocess, as a user would: returns CompletedProcess."""
    import subprocess

    def run(*args, check=False):
        env = dict(os.environ, PYTHONPATH=str(ROOT / "backend"))
        proc = subprocess.run([sys.executable, "-m", "tvbtf.cli", *map(str, args)], capture_output=True,
                              text=True, env=env, timeout=600)
        if check and proc.returncode != 0:
            raise AssertionError(f"tvbtf {' '.join(map(str, args))} failed:\n{proc.stdout}\n{proc.stderr}")
        return proc

    return run


# The 13-direction dome, two aging steps, two exposure levels, 8 x 8 texels: the smallest
# footage every stage runs on (the kill and cluster tests, which run whole pipelines many times)
MICRO_FOOTAGE = dict(material="rust", dome="micro", steps=2, exposures=2, resolution=8, seed=0)


@pytest.fixture(scope="session")
def micro_footage(tmp_path_factory) -> Path:
    """MICRO_FOOTAGE simulated with two worker processes (read only: tests copy what they change)."""
    from tvbtf.simulation.simulate import SimConfig, simulate

    out = tmp_path_factory.mktemp("micro") / "footage"
    simulate(out, SimConfig(**MICRO_FOOTAGE, workers=2))
    return out


@pytest.fixture(scope="session")
def sim_footage(tmp_path_factory) -> Path:
    """A tiny simulated dome: rust, 3 aging steps, 16 x 16 texels, 4 exposures, DNG raws; the
    sample stays where it is in its holder (the registration must not invent motion). GGX
    steel, not the simulator's default Beckmann: the rectified images' accuracy (a PSNR per image,
    against that image's own peak) needs signal in every image, and a Beckmann steel's tail is
    black far from its mirror direction, so that bare steel's images measure the noise alone."""
    from tvbtf.simulation.simulate import SimConfig, simulate

    out = tmp_path_factory.mktemp("sim") / "footage"
    simulate(out, SimConfig(material="rust", lobes="ggx", dome="tiny", steps=3, resolution=16, seed=0,
                            sample_shift_mm=0.0, sample_rotation_deg=0.0))
    return out


@pytest.fixture(scope="session")
def processed_footage(sim_footage, tmp_path_factory):
    """The tiny simulated dome calibrated, registered and rectified (16 x 16 texels)."""
    from tvbtf.acquisition.calibrate import calibrate
    from tvbtf.acquisition.rectify import rectify, register_steps

    calibrate(sim_footage)
    register_steps(sim_footage, resolution=16)
    out = tmp_path_factory.mktemp("rect") / "rectified"
    rectify(sim_footage, out, resolution=16)
    return sim_footage, out


@pytest.fixture(scope="session")
def moving_sample_footage(tmp_path_factory):
    """Car paint whose sample also moves inside the holder between steps (registration needed)."""
    from tvbtf.acquisition.calibrate import calibrate
    from tvbtf.simulation.simulate import SimConfig, simulate

    out = tmp_path_factory.mktemp("simc") / "footage"
    simulate(out, SimConfig(material="carpaint", dome="tiny", steps=3, resolution=16, exposures=3, seed=0,
                            sample_shift_mm=0.4, sample_rotation_deg=0.4))
    calibrate(out)
    return out


def clone_tree(src: Path, dst: Path) -> Path:
    """A cheap copy of a footage folder (hard links) whose files a test may replace, not edit."""
    import shutil

    shutil.copytree(src, dst, copy_function=os.link)
    return dst


class WorkerKiller:
    """Kill one worker process the first time the scheduler has a task running on it. The
    worker's nanny starts a new one; the scheduler hands the killed task to a live worker."""

    def __init__(self, client):
        self.client = client
        self.killed = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set() and self.killed is None:
            busy = [w for w, keys in self.client.processing().items() if keys]
            if busy:
                pid = self.client.run(os.getpid, workers=[busy[0]])[busy[0]]
                os.kill(pid, signal.SIGKILL)
                self.killed = (busy[0], pid)
            time.sleep(0.01)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        # wait for the nanny's replacement, so the next stage starts with two workers. It
        # joins in a second or two, but where another LocalCluster on the machine kills and
        # closes its own workers meanwhile (the fit's and compress's kill tests on the other
        # xdist worker) it has taken over a minute (reproduced with a script doing just
        # that; not with CPU load alone, nor with separate scratch folders). The stages
        # finish either way, on one worker until it is back.
        start = time.monotonic()
        while len(self.client.scheduler_info()["workers"]) < 2 and time.monotonic() < start + 20:
            time.sleep(0.1)
        waited = time.monotonic() - start
        if waited >= 20:
            import warnings

            warnings.warn(f"the killed worker's replacement took {waited:.0f} s to join "
                          f"({len(self.client.scheduler_info()['workers'])} workers now)")


# Worker processes (dask LocalCluster, fork server) import tvbtf from the source tree too.
os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT / "backend"), os.environ.get("PYTHONPATH")]))


# With pytest-xdist (`make test`: -n 2 --dist loadgroup --no-loadscope-reorder) the tests of one
# group run on one worker, in order, and the groups are handed out in the order below.
WITH_THE_RENDERS = ("test_blender_render.py", "test_blender_workflows.py", "test_cluster.py", "test_resume_kill.py")
# ... and the two tests of the moving-sample footage, which no other test uses (its fixture and
# the two took ~225 s of the pipeline worker's ~1,210 s in stop 29's CI, against ~755 s here)
WITH_THE_RENDERS_TOO = ("test_registration_recovers_a_sample_that_moved_in_its_holder", "test_process_end_to_end")
# the tiny dome's footage, simulated and processed once per session (~150 s)
FOOTAGE_FIXTURES = {"sim_footage", "processed_footage"}


def _xdist_group(item) -> tuple[int, str]:
    if item.path.name in WITH_THE_RENDERS or item.originalname in WITH_THE_RENDERS_TOO:
        return 0, "renders-and-clusters"
    if FOOTAGE_FIXTURES & set(getattr(item, "fixturenames", ())):
        return 1, "footage"
    return 2, "file-" + item.path.stem  # a module's own fixtures are built once too


# tryfirst: xdist's own hook turns the marks into the node ids' @group suffix, which is what
# --dist loadgroup schedules by; run after it, the marks came too late and were ignored
@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Groups for pytest-xdist: the Blender renders, which spend most of their time compiling
    shaders on one thread, the cluster and kill tests (which alone use the micro footage) and
    the moving-sample tests in one (~800 s in stop 32's run); the tests of the tiny dome's
    footage in another (~500 s); every other file a group of its own, which the worker that
    is free first takes. Each session fixture is then built once, the two big groups start
    first (the items are sorted by group), and the files even out the end."""
    groups = {id(item): _xdist_group(item) for item in items}
    items.sort(key=lambda item: groups[id(item)][0])  # stable: a module's tests keep their order
    for item in items:
        item.add_marker(pytest.mark.xdist_group(groups[id(item)][1]))
