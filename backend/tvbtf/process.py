"""`tvbtf process`: footage -> package in one go, resuming from the stages already done.

Stages and their outputs in the work folder (default: OUT + '.work'), each a dataset the
stage's own command reads and writes (docs/guarantees.md):
  calibrate  -> calibration.json
  register   -> registration.json
  rectify    -> rectified/   (rectified.json when complete)
  assemble   -> matrices/    (matrices.json when complete)
  fit        -> residual/    (with analytic=True: the layer's maps and the residual matrices,
                              matrices.json when complete; tvbtf.shading.fit_stage)
  compress   -> OUT          (the package; written atomically)
A stage whose output is complete is skipped; rectify and assemble also resume inside.
The work folder records the footage it was made from (its files' names, sizes and
modification times): footage simulated or copied anew at the same path is not taken for the
old one. `--overwrite` then starts the work over; without it the run is refused.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from .common.atomic import remove_partials, write_text_atomic
from .common.parallel import cluster_client
from .format.errors import TvbtfError

STAGES = ("calibrate", "register", "rectify", "assemble", "fit", "compress")
WORK_OUTPUTS = ("calibration.json", "registration.json", "rectified", "matrices", "residual")


def work_folder(out: Path, work: Path | None) -> Path:
    return Path(work) if work else out.with_name(out.name + ".work")


def footage_fingerprint(footage_dir) -> str:
    """A digest of what the footage is (docs/footage-format.md): footage.json and every file
    under calibration/ and steps/, by relative path, size and modification time (a stat per
    file, no reading: seconds for a full dome's million shots). What else a user keeps in the
    folder (a stage's output, notes) does not count."""
    import hashlib

    root = Path(footage_dir)
    entries = []
    stack = [root / "calibration", root / "steps"]
    while stack:
        folder = stack.pop()
        if not folder.is_dir():
            continue
        with os.scandir(folder) as it:
            for entry in it:
                if entry.is_dir():
                    stack.append(Path(entry.path))
                elif not entry.name.startswith("."):  # temporaries of a simulation being written
                    st = entry.stat()
                    entries.append(f"{os.path.relpath(entry.path, root)}\t{st.st_size}\t{st.st_mtime_ns}")
    st = (root / "footage.json").stat()
    entries.append(f"footage.json\t{st.st_size}\t{st.st_mtime_ns}")
    digest = hashlib.sha256()
    for line in sorted(entries):
        digest.update(line.encode() + b"\n")
    return digest.hexdigest()


def _start_over(work: Path) -> None:
    import shutil

    for name in WORK_OUTPUTS:
        path = work / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)


def process(footage_dir, out, components: int = 16, resolution: int = 64, work=None, workers: int = 0,
            memory_budget: int = 2 << 30, method: str = "auto", device: str = "cpu", skip_bad: bool = False,
            material: str | None = None, overwrite: bool = False, register: bool = True, stage_progress=None,
            scheduler=None, budget_scope: str = "buffers", analytic: bool = False, fit_device: str | None = None,
            coat: str | None = None, normal_map: bool = False) -> dict:
    """Run every stage not yet done; returns the compression report with the stage timings.
    memory_budget bounds assemble and compress (scope: tvbtf.compression.memory; the CLI's is "process").
    analytic: fit the Principled layer per texel and step (the fit stage) and compress the
    residual, a layered package (format version 4); fit_device its torch device (default `device`),
    coat the analytic model's coat (tvbtf.shading.layer.COATS, default DEFAULT_COAT), normal_map
    whether the fit gives the layer a normal map."""
    import time

    from .compression.assemble import MATRICES_NAME, assemble
    from .acquisition.calibrate import calibrate
    from .compression.compress import compress_matrices
    from .acquisition.footage import load_footage
    from .acquisition.rectify import RECTIFIED_NAME, rectify, register_steps

    out = Path(out)
    footage = load_footage(footage_dir)
    if out.exists() and not overwrite:
        raise TvbtfError(out, "already exists (use --overwrite to replace it)")
    work = work_folder(out, work)
    work.mkdir(parents=True, exist_ok=True)
    settings = {"footage": str(Path(footage_dir).resolve()), "resolution": resolution, "register": register,
                "footage_files": footage_fingerprint(footage_dir)}
    marker = work / "process.json"
    if marker.exists():
        before = json.loads(marker.read_text())
        if before != settings:
            what = [k for k in settings if before.get(k) != settings[k]]
            if not overwrite:
                reason = ("the footage's files changed since (sizes or modification times)" if what == ["footage_files"]
                          else f"it was made with another {', '.join(what)}")
                raise TvbtfError(work, f"holds the work of another footage or settings: {reason}; "
                                       "--overwrite starts it over, or pass --work elsewhere")
            _start_over(work)
    write_text_atomic(marker, json.dumps(settings))
    # what a killed run was writing is redone, so its temporaries are only litter
    remove_partials(work)
    remove_partials(out.parent, f".{out.name}.*.partial")
    timings = {}

    def stage(name, done: bool, fn, **kw):
        t0 = time.perf_counter()
        if stage_progress:
            stage_progress(name, "skipped" if done else "running", None)
        result = None if done else fn(**kw)
        timings[name] = 0.0 if done else time.perf_counter() - t0
        if stage_progress:
            stage_progress(name, "done", None)
        return result

    def progress_for(name):
        return (lambda d, t: stage_progress(name, "progress", (d, t))) if stage_progress else None

    with cluster_client(scheduler) as scheduler:  # one connection for every stage
        cal = work / "calibration.json"
        stage("calibrate", cal.exists(),
              lambda: calibrate(footage_dir, cal, workers=workers, skip_bad=skip_bad, scheduler=scheduler))
        reg = work / "registration.json"
        stage("register", reg.exists() or not register,
              lambda: register_steps(footage_dir, cal, resolution=resolution, out=reg, workers=workers,
                                     scheduler=scheduler))
        rect = work / "rectified"
        stage("rectify", (rect / RECTIFIED_NAME).exists(),
              lambda: rectify(footage_dir, rect, resolution, cal, reg, register, workers, skip_bad,
                              progress=progress_for("rectify"), scheduler=scheduler))
        mats = work / "matrices"
        stage("assemble", (mats / MATRICES_NAME).exists(),
              lambda: assemble(rect, mats, memory_budget, progress=progress_for("assemble"), budget_scope=budget_scope,
                               scheduler=scheduler))
        residual = work / "residual"
        from .shading.fit_stage import check_finished_fit, fit_matrices

        if analytic and (residual / MATRICES_NAME).exists():
            check_finished_fit(residual, coat, normal_map)  # a finished fit of other settings is not reused silently
        stage("fit", (residual / MATRICES_NAME).exists() or not analytic,
              lambda: fit_matrices(mats, residual, device=fit_device or device, workers=workers,
                                   scheduler=scheduler, progress=progress_for("fit"), coat=coat,
                                   normal_map=normal_map))
        # read before the package exists: once it is written, process only returns
        # (cameras refused in calibration or rectify, their views interpolated: matrices.json;
        # samples clipped at every exposure level, rectify's A = 0: rectified.json)
        matrices = json.loads((mats / MATRICES_NAME).read_text())
        extra = {"cameras": len(matrices["views"]), "refused_cameras": matrices.get("refused_cameras", [])}
        clipped = json.loads((rect / RECTIFIED_NAME).read_text()).get("clipped")
        if clipped is not None:
            extra.update(clipped_share=clipped["share"], clipped_worst=clipped["worst"])
        report = stage("compress", False,
                       lambda: compress_matrices(residual if analytic else mats, out, components, method, device,
                                                 material=material or Path(footage_dir).name,
                                                 description=footage.generator, overwrite=overwrite, scheduler=scheduler,
                                                 memory_budget=memory_budget, budget_scope=budget_scope))
        report.update(extra)
    report["stage_seconds"] = timings
    report["work"] = str(work)
    return report
