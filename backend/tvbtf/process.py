"""`tvbtf process`: footage -> package in one go, resuming from the stages already done.

Stages and their outputs in the work folder (default: OUT + '.work'), each a dataset the
stage's own command reads and writes (docs/process.md):
  calibrate  -> calibration.json
  register   -> registration.json
  rectify    -> rectified/   (rectified.json when complete)
  assemble   -> matrices/    (matrices.json when complete)
  compress   -> OUT          (the package; written atomically)
A stage whose output is complete is skipped; rectify and assemble also resume inside.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from .atomic import remove_partials, write_text_atomic
from .format.errors import TvbtfError

STAGES = ("calibrate", "register", "rectify", "assemble", "compress")


def work_folder(out: Path, work: Path | None) -> Path:
    return Path(work) if work else out.with_name(out.name + ".work")


def process(footage_dir, out, components: int = 16, resolution: int = 64, work=None, workers: int = 0,
            memory_budget: int = 2 << 30, method: str = "auto", device: str = "cpu", skip_bad: bool = False,
            material: str | None = None, overwrite: bool = False, register: bool = True, stage_progress=None,
            scheduler=None, budget_scope: str = "buffers") -> dict:
    """Run every stage not yet done; returns the compression report with the stage timings.
    memory_budget bounds assemble and compress (scope: tvbtf.memory; the CLI's is "process")."""
    import time

    from .assemble import MATRICES_NAME, assemble
    from .calibrate import calibrate
    from .compress import compress_matrices
    from .footage import load_footage
    from .rectify import RECTIFIED_NAME, rectify, register_steps

    out = Path(out)
    footage = load_footage(footage_dir)
    if out.exists() and not overwrite:
        raise TvbtfError(out, "already exists (use --overwrite to replace it)")
    work = work_folder(out, work)
    work.mkdir(parents=True, exist_ok=True)
    settings = {"footage": str(Path(footage_dir).resolve()), "resolution": resolution, "register": register}
    marker = work / "process.json"
    if marker.exists() and json.loads(marker.read_text()) != settings:
        raise TvbtfError(work, "holds the work of another footage or resolution; remove it or pass --work elsewhere")
    write_text_atomic(marker, json.dumps(settings))
    # what a killed run was writing is redone, so its temporaries are only litter
    remove_partials(work)
    remove_partials(out.parent, f".{out.name}.*.partial")
    timings = {}

    def stage(name, done: bool, fn, **kw):
        t0 = time.perf_counter()
        if stage_progress:
            stage_progress(name, "skipped" if done else "running", None)
        if not done:
            fn(**kw)
        timings[name] = 0.0 if done else time.perf_counter() - t0
        if stage_progress:
            stage_progress(name, "done", None)

    def progress_for(name):
        return (lambda d, t: stage_progress(name, "progress", (d, t))) if stage_progress else None

    cal = work / "calibration.json"
    stage("calibrate", cal.exists(), lambda: calibrate(footage_dir, cal, workers=workers, skip_bad=skip_bad))
    reg = work / "registration.json"
    stage("register", reg.exists() or not register,
          lambda: register_steps(footage_dir, cal, resolution=resolution, out=reg))
    rect = work / "rectified"
    stage("rectify", (rect / RECTIFIED_NAME).exists(),
          lambda: rectify(footage_dir, rect, resolution, cal, reg, register, workers, skip_bad,
                          progress=progress_for("rectify"), scheduler=scheduler))
    mats = work / "matrices"
    stage("assemble", (mats / MATRICES_NAME).exists(),
          lambda: assemble(rect, mats, memory_budget, progress=progress_for("assemble"), budget_scope=budget_scope))
    t0 = time.perf_counter()
    if stage_progress:
        stage_progress("compress", "running", None)
    report = compress_matrices(mats, out, components, method, device, material=material or Path(footage_dir).name,
                               description=footage.generator, overwrite=overwrite, scheduler=scheduler,
                               memory_budget=memory_budget, budget_scope=budget_scope)
    timings["compress"] = time.perf_counter() - t0
    if stage_progress:
        stage_progress("compress", "done", None)
    report["stage_seconds"] = timings
    report["work"] = str(work)
    return report
