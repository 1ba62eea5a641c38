"""`tvbtf process` killed with SIGKILL at ten moments across its stages resumes each time and
ends with a package byte-identical to an uninterrupted run.

The moments come from a fixed seed: for each kill a stage is drawn (calibrate, register,
rectify, assemble, compress), the run is watched until that stage is under way (its output
not yet complete), and killed after a random fraction of the time the stage took in the
uninterrupted run. Only the main process is killed, as the kernel's OOM killer or a lost
session would: the worker processes it leaves must stop by themselves, and nothing they
finish writing may spoil the rerun.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
STAGES = ("calibrate", "register", "rectify", "assemble", "compress")
KILLS = 10
OPTIONS = ["--resolution", "8", "--components", "4", "--workers", "2"]


@pytest.fixture(scope="module")
def small_footage(micro_footage) -> Path:
    """The 13-direction dome, two aging steps, two exposure levels, 8 x 8 texels (conftest's
    micro footage, shared with test_cluster): a whole `process` in about a minute (12 process
    runs in all). The test that touches a shot's time stamp restores it."""
    return micro_footage


ENV = {**os.environ, "PYTHONPATH": str(ROOT / "backend")}


def _command(footage: Path, out: Path, *extra) -> list[str]:
    return [sys.executable, "-m", "tvbtf.cli", "process", str(footage), str(out), *OPTIONS, "--json", *extra]


def _start(footage: Path, out: Path, *extra) -> subprocess.Popen:
    return subprocess.Popen(_command(footage, out, *extra), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=ENV, start_new_session=True)


@pytest.fixture(scope="module")
def reference_run(small_footage, tmp_path_factory) -> tuple[Path, Path, dict]:
    """An uninterrupted `process` of the footage: its package, work folder and stage seconds."""
    reference = tmp_path_factory.mktemp("reference") / "reference.tvbtf"
    proc = _start(small_footage, reference)
    stdout, stderr = proc.communicate(timeout=900)
    assert proc.returncode == 0, stderr[-3000:]
    return reference, reference.with_name(reference.name + ".work"), json.loads(stdout)["stage_seconds"]


def _stage_running(work: Path, out: Path) -> str | None:
    """The stage a run is in, from what is on disk (the same test `process` uses to skip)."""
    if out.exists():
        return None
    for name, done in (("calibrate", work / "calibration.json"), ("register", work / "registration.json"),
                       ("rectify", work / "rectified" / "rectified.json"),
                       ("assemble", work / "matrices" / "matrices.json")):
        if not done.exists():
            return name
    return "compress"


def _session_alive(sid: int) -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[3]) == sid and fields[0] != "Z":  # field 6 of stat: the session id
                pids.append(int(entry.name))
    return pids


def test_sigkill_at_ten_moments_resumes_to_an_identical_package(small_footage, reference_run, tmp_path):
    # the uninterrupted run, and how long each of its stages took
    reference, _, seconds = reference_run

    rng = random.Random(20261216)
    plan = sorted((rng.choice(STAGES) for _ in range(KILLS)), key=STAGES.index)
    out = tmp_path / "killed.tvbtf"
    work = tmp_path / "killed.tvbtf.work"
    kills = []
    for target in plan:
        if _stage_running(work, out) is not None and STAGES.index(_stage_running(work, out)) > STAGES.index(target):
            target = _stage_running(work, out)  # that stage is done already: kill in the one under way
        proc = _start(small_footage, out)
        deadline = time.monotonic() + 600
        while (_stage_running(work, out) != target or not (work / "process.json").exists()) and proc.poll() is None:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        if proc.poll() is None:
            time.sleep(rng.uniform(0.0, 0.8) * max(seconds[target], 0.05))
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        if out.exists():
            # the last stage was quicker this time (or the kill landed after the package's final
            # rename, as the run exited): the package must be whole; remove it so that the next
            # planned kills land in the reruns of that stage, which resume from the work folder
            assert proc.returncode in (0, -signal.SIGKILL), proc.stderr.read()[-2000:]
            assert out.read_bytes() == reference.read_bytes()
            out.unlink()
            proc.stdout.close()
            proc.stderr.close()
            continue
        kills.append(target)
        # the workers it left stop by themselves (their parent is gone), promptly
        deadline = time.monotonic() + 60
        while _session_alive(proc.pid):
            assert time.monotonic() < deadline, f"workers outlived a killed run: {_session_alive(proc.pid)}"
            time.sleep(0.1)
        assert not out.exists()  # nothing that looks complete
        proc.stdout.close()
        proc.stderr.close()
    print("killed in", kills, "reference stage seconds", seconds)
    assert len(kills) >= KILLS - 2, kills
    assert len(set(kills)) >= 4, kills  # the moments spread across the stages

    if not out.exists():
        proc = _start(small_footage, out)
        stdout, stderr = proc.communicate(timeout=900)
        assert proc.returncode == 0, stderr[-3000:]
    assert out.read_bytes() == reference.read_bytes()
    assert not list(tmp_path.glob(".*.partial")), "temporaries of the package were left"


def test_footage_made_anew_at_the_same_path_is_not_taken_for_the_old(small_footage, reference_run, tmp_path):
    """Footage simulated again (or copied over) where the old one was: its work folder is not
    resumed. Without --overwrite the run is refused and nothing of the work is removed; with it
    every stage runs again. (The demo once rendered rectified images of the previous session's
    footage this way.)"""
    import shutil

    _, reference_work, _ = reference_run
    work = Path(shutil.copytree(reference_work, tmp_path / "work"))  # the finished work of this footage
    out = tmp_path / "p.tvbtf"
    shot = sorted((small_footage / "steps").rglob("C000_E0.*"))[-1]
    st = shot.stat()
    try:
        os.utime(shot, ns=(st.st_atime_ns, st.st_mtime_ns + 10 ** 9))  # as a re-simulation would leave it
        refused = subprocess.run(_command(small_footage, out, "--work", str(work)), capture_output=True, text=True,
                                 timeout=900, env=ENV)
        assert refused.returncode == 2 and "the footage's files changed" in refused.stderr, refused.stderr
        assert (work / "rectified" / "rectified.json").exists() and not out.exists()
        again = subprocess.run(_command(small_footage, out, "--work", str(work), "--overwrite"), capture_output=True,
                               text=True, timeout=900, env=ENV)
        assert again.returncode == 0, again.stderr[-2000:]
    finally:
        os.utime(shot, ns=(st.st_atime_ns, st.st_mtime_ns))  # the module's footage, as it was
    seconds = json.loads(again.stdout)["stage_seconds"]
    assert seconds["calibrate"] > 0 and seconds["rectify"] > 0 and seconds["assemble"] > 0
    # (unchanged footage resumes: test_compression.py's end-to-end run, and the kill test above)
