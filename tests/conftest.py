"""Shared fixtures: small packages with known content, built once per session."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "backend"))

from tvbtf.analytic import AnalyticRust, analytic_package_content, random_content  # noqa: E402
from tvbtf.directions import dome_subset  # noqa: E402
from tvbtf.package import write_package  # noqa: E402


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
