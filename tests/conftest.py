"""Shared fixtures: small packages with known content, built once per session."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "backend"))

from tvbtf.analytic import AnalyticRust, analytic_package_content  # noqa: E402
from tvbtf.directions import dome_subset  # noqa: E402
from tvbtf.format.schema import TimeStep  # noqa: E402
from tvbtf.package import ChannelFactors, PackageContent, write_package  # noqa: E402


def random_content(width=12, height=10, dome="tiny", steps=(0.0, 10.0, 40.0), components=5, seed=1):
    """Package content with random orthonormal factors: every entry matters, nothing is smooth."""
    rng = np.random.default_rng(seed)
    d = dome_subset(dome)
    n = len(d)
    factors = []
    for _ in steps:
        row = []
        for _ in range(3):
            spatial = np.linalg.qr(rng.standard_normal((width * height, components)))[0]
            angular = np.linalg.qr(rng.standard_normal((n * n, components)))[0]
            sigma = np.sort(rng.uniform(1, 20, components))[::-1]
            row.append(ChannelFactors(
                mean=rng.uniform(0.05, 0.6, (n, n)).astype(np.float32),
                singular_values=sigma,
                spatial=spatial.reshape(height, width, components).astype(np.float32),
                angular=angular.reshape(n, n, components).astype(np.float32),
            ))
        factors.append(row)
    return PackageContent(
        material_name="random-test", size_mm=(30.0, 25.0), views=d, lights=d, time_unit="min",
        steps=[TimeStep(a, f"{a:g} min") for a in steps], factors=factors,
    )


@pytest.fixture(scope="session")
def random_package(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("pkg") / "random"
    return write_package(path, random_content())


@pytest.fixture(scope="session")
def random_zip(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("pkg") / "random.tvbtf"
    return write_package(path, random_content())


@pytest.fixture(scope="session")
def analytic_material() -> AnalyticRust:
    return AnalyticRust(width=8, height=8, ages=(0.0, 35.0, 70.0), seed=3)


@pytest.fixture(scope="session")
def analytic_package(tmp_path_factory, analytic_material) -> Path:
    d = dome_subset("tiny")
    content = analytic_package_content(analytic_material, d, d, components=12)
    return write_package(tmp_path_factory.mktemp("pkg") / "analytic.tvbtf", content)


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
