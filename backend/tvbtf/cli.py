"""The `tvbtf` command line: thin commands over the library (one per pipeline stage or tool).

Bad input ends with one line `tvbtf: error: <file>: <problem>` and exit status 2;
`--debug` (anywhere on the command line) shows the traceback instead.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from .format.errors import TvbtfError

app = typer.Typer(
    name="tvbtf", no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
    help="Time-varying BTF packages: build, inspect, decode, convert.",
)

EXIT_BAD_INPUT = 2
EXIT_INTERNAL = 3


def _angles(text: str, option: str) -> np.ndarray:
    from .common.directions import spherical_to_vectors

    try:
        theta, phi = (float(x) for x in text.split(","))
    except ValueError:
        raise TvbtfError(option, f"{text!r} is not THETA,PHI in degrees (e.g. 30,90)") from None
    if not (np.isfinite(theta) and np.isfinite(phi)):
        raise TvbtfError(option, f"{text!r} is not finite")
    if not 0.0 <= theta <= 90.0:
        # a BTF holds the upper hemisphere only; the decoder would clamp to the lowest ring
        raise TvbtfError(option, f"polar angle {theta:g} is outside 0 to 90 degrees (the sample's upper hemisphere)")
    return spherical_to_vectors(theta, phi)[0]


def _console():
    from rich.console import Console

    return Console(stderr=True)


@app.command()
def info(
    package: Path = typer.Argument(..., help="Package folder or .tvbtf zip."),
    as_json: bool = typer.Option(False, "--json", help="Print a JSON summary on stdout."),
):
    """Show a package's material, steps, directions, components, size and compression ratio.

    Validates the whole package (manifest, checksums, every factor image) on the way.
    """
    from .package.io import open_package

    with open_package(package) as pkg:
        pkg.check_all()
        summary = package_summary(pkg)
    if as_json:
        print(json.dumps(summary, indent=1))
        return
    from rich.console import Console
    from rich.table import Table

    console = Console(soft_wrap=True)
    m = summary
    console.print(f"[bold]{m['material']}[/bold]  ({m['path']})")
    console.print(f"format version {m['format_version']}, {m['resolution'][0]} x {m['resolution'][1]} texels "
                  f"over {m['size_mm'][0]:g} x {m['size_mm'][1]:g} mm, channels {' '.join(m['channels'])}, "
                  f"{m['color_space']} reflectance factor")
    console.print(f"{len(m['views'])} views x {len(m['lights'])} lights ({m['views_name']} / {m['lights_name']})")
    if m["analytic_layer"]:
        console.print(f"analytic layer: {m['analytic_layer']} per texel and step; the components hold the residual")
    table = Table("step", "age", "label", "components per channel")
    for i, (age, label, comps) in enumerate(zip(m["ages"], m["labels"], m["components_per_step"])):
        table.add_row(str(i), f"{age:g} {m['age_unit']}", label, " ".join(map(str, comps)))
    console.print(table)
    console.print(f"{m['bytes']:,} bytes on disk; encodes {m['hdr_bytes']:,} bytes of float32 HDR data: "
                  f"compression ratio {m['compression_ratio_hdr']:.1f} : 1")


def package_summary(pkg) -> dict:
    """The figures `tvbtf info --json` reports."""
    m = pkg.manifest
    return {
        "path": str(pkg.path),
        "format_version": m.format_version,
        "material": m.material_name,
        "description": m.material_description,
        "size_mm": list(m.size_mm),
        "resolution": list(m.resolution),
        "color_space": "linear Rec.709",
        "channels": list(m.channels),
        "age_unit": m.time_unit,
        "ages": [s.age for s in m.steps],
        "labels": [s.label for s in m.steps],
        "views_name": m.views.name,
        "lights_name": m.lights.name,
        "views": np.round(m.views.angles_deg(), 6).tolist(),
        "lights": np.round(m.lights.angles_deg(), 6).tolist(),
        "components": m.max_components(),
        "components_per_step": [[m.factor(s, c).components for c in m.channels] for s in range(len(m.steps))],
        "bytes": pkg.bytes_on_disk(),
        "hdr_bytes": m.hdr_bytes(),
        "compression_ratio_hdr": m.hdr_bytes() / pkg.bytes_on_disk(),
        "analytic_layer": m.analytic_model if m.analytic else None,
    }


@app.command()
def decode(
    package: Path = typer.Argument(..., help="Package folder or .tvbtf zip."),
    view: str = typer.Option(..., help="View direction THETA,PHI in degrees (tangent frame)."),
    light: str = typer.Option(..., help="Light direction THETA,PHI in degrees (tangent frame)."),
    age: float = typer.Option(..., help="Age in the package's time unit (clamped to the measured range)."),
    out: Path = typer.Option(..., help="Output image: .exr (linear float) or .png (sRGB preview)."),
    components: Optional[int] = typer.Option(None, min=1, help="Use only the first C components."),
    interpolation: str = typer.Option("linear", help="Between steps: linear, or warped (per-texel onsets; "
                                                     "packages of format version 2)."),
    sharpness: float = typer.Option(1.0, min=0.1, max=100.0, help="Transition sharpness of warped interpolation."),
    overwrite: bool = typer.Option(False, help="Replace an existing output."),
):
    """Decode the package's W x H image for one view, light and age (reference decoder)."""
    from .package.decode import Decoder
    from .common.images import write_image
    from .package.io import open_package

    v, l = _angles(view, "--view"), _angles(light, "--light")
    if not np.isfinite(age):
        raise TvbtfError("--age", f"{age} is not finite")
    if out.suffix.lower() not in (".exr", ".png"):
        raise TvbtfError(out, "output must end in .exr or .png")
    with open_package(package) as pkg:
        image = Decoder(pkg, components, interpolation, sharpness).decode_image(v, l, age)
    write_image(out, image, overwrite=overwrite)
    _console().print(f"wrote {out} ({image.shape[1]} x {image.shape[0]}, max {image.max():.4g})")


@app.command("export-btf")
def export_btf(
    package: Path = typer.Argument(..., help="Package folder or .tvbtf zip."),
    out: Path = typer.Argument(..., help="Output Bonn UBO2014 .btf file (DFMF)."),
    step: int = typer.Option(0, help="Time step to export (a .btf holds one)."),
    float32: bool = typer.Option(False, "--float32", help="Store float32 instead of half floats."),
    components: Optional[int] = typer.Option(None, min=1, help="With an analytic layer: components per channel "
                                                               "of the whole appearance (default: the package's)."),
    overwrite: bool = typer.Option(False, help="Replace an existing output."),
):
    """Write one time step as a Bonn UBO2014 DFMF .btf (see docs/bonn-btf.md).

    A package with an analytic layer exports its whole appearance at the measured directions
    (the layer plus the residual), factorized again by exact PCA."""
    from .package.interop import export_btf as run
    from .package.io import open_package

    with open_package(package) as pkg:
        rel_error = run(pkg, step, out, half=not float32, overwrite=overwrite, components=components)
        layered = pkg.has_analytic
    _console().print(f"wrote {out} ({out.stat().st_size:,} bytes)"
                     + (f"; analytic layer + residual at {100 * rel_error:.3f} % relative error" if layered else ""))


@app.command("import-btf")
def import_btf(
    btf: Path = typer.Argument(..., help="Bonn UBO2014 DFMF .btf file."),
    out: Path = typer.Argument(..., help="Output package: a folder, or a .tvbtf zip."),
    material: Optional[str] = typer.Option(None, help="Material name (default: the file name)."),
    age: float = typer.Option(0.0, help="Age of the one time step."),
    unit: str = typer.Option("step", help="Time unit."),
    label: str = typer.Option("", help="Label of the time step."),
    components: Optional[int] = typer.Option(None, min=1, help="Keep at most C components per channel."),
    size_mm: Optional[float] = typer.Option(None, min=0.001, help="Sample width in mm (default: from the header's pixels per mm)."),
    ignore_rotations: bool = typer.Option(False, help="Import a file with local frame rotations without them."),
    overwrite: bool = typer.Option(False, help="Replace an existing output."),
):
    """Convert a Bonn UBO2014 DFMF .btf into a one-step TV-BTF package."""
    from .package.interop import import_btf as run

    if not np.isfinite(age):
        raise TvbtfError("--age", f"{age} is not finite")
    run(btf, out, material=material, overwrite=overwrite, age=age, unit=unit, label=label,
        components=components, size_mm=size_mm, ignore_rotations=ignore_rotations)
    _console().print(f"wrote {out}")


@app.command()
def convert(
    package: Path = typer.Argument(..., help="Package folder or .tvbtf zip."),
    out: Path = typer.Argument(..., help="Output: a .tvbtf zip, or a folder for any other name."),
    overwrite: bool = typer.Option(False, help="Replace an existing output."),
):
    """Copy a package between folder and .tvbtf zip forms (validated, byte for byte)."""
    from .package.io import copy_package

    copy_package(package, out, overwrite=overwrite)
    _console().print(f"wrote {out}")


def _check_normal_map(normal_map: bool, analytic: bool) -> None:
    """--normal-map is the analytic layer's: without --analytic it would be dropped silently."""
    if normal_map and not analytic:
        raise TvbtfError("--normal-map", "fits the analytic layer's normal map; add --analytic")


def _check_coat(coat: str | None) -> None:
    from .shading.layer import coat_model

    coat_model(coat)  # TvbtfError before any work


def _material_with_lobes(material: str, lobes: str | None, resolution: int, **params):
    """make_material with --lobes checked (an unknown shape, or one given to lambert / ggx); None
    is the material's default."""
    from .simulation.materials import LOBE_SHAPES, make_material

    if lobes is not None and lobes not in LOBE_SHAPES:
        raise TvbtfError("--lobes", f"{lobes!r} is not one of {', '.join(LOBE_SHAPES)}")
    try:
        return make_material(material, resolution, lobes=lobes, **params)
    except ValueError as exc:
        raise TvbtfError("--lobes", str(exc)) from None


@app.command()
def synth(
    out: Path = typer.Argument(..., help="Output package: a folder, or a .tvbtf zip."),
    material: str = typer.Option("rust", help="Material model: lambert, ggx, rust or carpaint."),
    dome: str = typer.Option("full", help="Direction set: full (151), small (52) or tiny (25)."),
    resolution: int = typer.Option(64, min=2, max=1024, help="Texels per side of the sample."),
    steps: Optional[int] = typer.Option(None, min=1, max=64,
                                        help="Aging steps (default: the material's own: rust 4, carpaint 5, others 1)."),
    components: int = typer.Option(16, min=1, max=1024, help="PCA components per step and channel (exact truncated SVD)."),
    albedo: float = typer.Option(0.5, min=0.0, max=1.0, help="Albedo of lambert and ggx."),
    roughness: float = typer.Option(0.3, min=0.001, max=1.0, help="GGX roughness (alpha) of ggx."),
    size_mm: float = typer.Option(50.0, min=0.1, help="Physical size of the sample in mm."),
    seed: int = typer.Option(0, help="Random seed of the material's texture and aging."),
    lobes: Optional[str] = typer.Option(None, help="Distribution of rust's steel and car paint's flakes: beckmann "
                                                   "(their default: outside the Principled BSDF, the fit leaves a "
                                                   "residual) or ggx (what the Principled BSDF is)."),
    analytic: bool = typer.Option(False, "--analytic", help="Fit a Principled BSDF per texel and step and "
                                                            "compress the residual (format version 4)."),
    fit_columns: int = typer.Option(2000, min=20, help="With --analytic: (view, light) pairs the fit sees "
                                                       "(at most; half nearest the mirror direction)."),
    device: str = typer.Option("cpu", help="torch device of the fit: cpu or cuda."),
    coat: Optional[str] = typer.Option(None, help="With --analytic: the layer's coat, schlick (default: a lobe "
                                                  "with Schlick's Fresnel beside the Principled BSDF, car paint's "
                                                  "coat) or principled (the BSDF's own coat)."),
    normal_map: bool = typer.Option(False, "--normal-map", help="With --analytic: fit the Principled BSDF's "
                                                                "Normal too, a normal map per step (about 2x "
                                                                "the fit's time; docs/principled.md)."),
    overwrite: bool = typer.Option(False, help="Replace an existing output."),
):
    """Build a package straight from a material model at the dome's directions (no footage).

    A lambert of albedo A reads A * cos(theta_light) exactly; rust and carpaint age over their
    default steps. Compressed by exact PCA, fine at small sizes. With --analytic each step is a
    fitted Principled BSDF per texel plus the compressed residual (docs/principled.md).
    """
    from rich.progress import Progress

    from .common.directions import DOME_SUBSETS, dome_subset
    from .simulation.materials import MATERIALS, material_ages
    from .package.io import write_package
    from .simulation.synth import synth_content

    if material not in MATERIALS:
        raise TvbtfError("--material", f"{material!r} is not one of {', '.join(MATERIALS)}")
    if dome not in DOME_SUBSETS:
        raise TvbtfError("--dome", f"{dome!r} is not one of {', '.join(DOME_SUBSETS)}")
    _check_coat(coat)
    _check_normal_map(normal_map, analytic)
    ages = material_ages(material, steps)
    model = _material_with_lobes(material, lobes, resolution, seed=seed, size_mm=size_mm, albedo=albedo,
                                 roughness=roughness, ages=ages)
    directions = dome_subset(dome)
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise TvbtfError("--device", f"{device} requested but torch sees no CUDA device")
    fitted: list = []
    with Progress(console=_console(), transient=True) as progress:
        task = progress.add_task(f"{material}: BTF, {'Principled fit, ' if analytic else ''}exact PCA per step",
                                 total=len(ages))
        content = synth_content(model, ages, directions, directions, components,
                                progress=lambda: progress.advance(task), analytic=analytic,
                                fit_columns=fit_columns, device=device, report=fitted, coat=coat,
                                normal_map=normal_map)
    write_package(out, content, overwrite=overwrite)
    for st in fitted:
        _console().print(f"  age {st['age']:g}: Principled fit on {st['fit_columns']} pairs, relative RMSE "
                         f"{100 * st['fit_rel_rmse_median']:.2f} % (median texel), residual "
                         f"{100 * st['residual_energy_share']:.2f} % of the energy")
    _console().print(f"wrote {out}")


@app.command()
def simulate(
    out: Path = typer.Argument(..., help="Output footage folder (created; an unfinished one is resumed)."),
    material: str = typer.Option("rust", help="Material: rust (4 steps: 0/10/40/70 min) or carpaint (5 steps), "
                                              "or lambert / ggx (no aging)."),
    dome: str = typer.Option("tiny", help="Dome: full (151 cameras and flashes), small (52), tiny (25) or micro (13, for quick checks)."),
    steps: Optional[int] = typer.Option(None, min=1, max=64, help="Aging steps (default: the material's own)."),
    resolution: int = typer.Option(32, min=4, max=1024, help="Texels per side of the sample's ground truth."),
    exposures: int = typer.Option(4, min=1, max=8, help="Exposure levels per shot from the flash's full power up "
                                                        "(ISO and flash power double each)."),
    dark_levels: int = typer.Option(1, min=0, max=4, help="Levels below full power for highlights, each at a "
                                                         "quarter of the next one's flash power (ISO 100)."),
    raw: str = typer.Option("dng", help="Raw file type: dng (Bayer, 16-bit), png, tiff (16-bit mosaic) or exr."),
    cfa: str = typer.Option("RGGB", help="The sensor's Bayer pattern: RGGB, BGGR, GRBG or GBRG."),
    seed: int = typer.Option(0, help="Random seed: same seed and options give the same bytes."),
    lobes: Optional[str] = typer.Option(None, help="Distribution of rust's steel and car paint's flakes: beckmann "
                                                   "(their default: outside the Principled BSDF the fit stage uses) "
                                                   "or ggx."),
    image_size: Optional[str] = typer.Option(None, help="Camera image WIDTHxHEIGHT (default: max(320, 6R) x 3/4 of it)."),
    holder_shift: float = typer.Option(0.5, min=0.0, help="Holder placement error between steps, mm (standard deviation)."),
    holder_rotation: float = typer.Option(0.5, min=0.0, help="Holder rotation error between steps, degrees."),
    sample_shift: float = typer.Option(0.3, min=0.0, help="Sample shift inside the holder after aging, mm (standard "
                                                         "deviation; only image registration between steps undoes it)."),
    sample_rotation: float = typer.Option(0.3, min=0.0, help="Sample rotation inside the holder after aging, degrees."),
    poses: int = typer.Option(10, min=3, max=50, help="LED-target poses per camera and zoom step."),
    zoom_steps: str = typer.Option("0.25,1", help="Calibration zoom steps as focal multipliers, ending at the "
                                                  "measurement zoom 1 (a wide step pins down the principal point)."),
    effect: list[str] = typer.Option([], help="Set one effect the pipeline does not share, NAME=VALUE "
                                              "(repeatable; names and defaults in docs/footage-format.md), "
                                              "e.g. --effect flash_offset_mm=0."),
    no_effects: bool = typer.Option(False, "--no-effects", help="Turn every such effect off (then --effect "
                                                               "turns single ones on)."),
    workers: int = typer.Option(0, min=0, help="Worker processes (default 0: all cores)."),
    scheduler: Optional[str] = typer.Option(None, help="dask.distributed scheduler address (tcp://host:8786); "
                                                     "its workers must see the folders at the same paths."),
    overwrite: bool = typer.Option(False, help="Replace finished footage in OUT."),
):
    """Simulate dome footage of an aging material, with ground truth (see docs/footage-format.md).

    Writes LED-target calibration shots and, per aging step, one raw shot per (light, camera,
    exposure), plus ground_truth/ (true calibration, holder poses, BTF per step). Streams to
    disk with bounded memory and runs on all cores.
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from .common.directions import DOME_SUBSETS
    from .acquisition.footage import RAW_FORMATS
    from .simulation.materials import MATERIALS
    from .simulation.simulate import SimConfig, apply_effects, simulate as run

    if material not in MATERIALS:
        raise TvbtfError("--material", f"{material!r} is not one of {', '.join(MATERIALS)}")
    if dome not in DOME_SUBSETS:
        raise TvbtfError("--dome", f"{dome!r} is not one of {', '.join(DOME_SUBSETS)}")
    writable = ("dng", "png", "tiff", "exr")  # the simulator writes these; the other raws are read only
    if raw not in writable:
        raise TvbtfError("--raw", f"{raw!r} is not one of {', '.join(writable)} (the simulator cannot write "
                                  f"{raw!r}{' raws' if raw in RAW_FORMATS else ''})")
    width = height = None
    if image_size:
        try:
            width, height = (int(v) for v in image_size.lower().split("x"))
        except ValueError:
            raise TvbtfError("--image-size", f"{image_size!r} is not WIDTHxHEIGHT") from None
        if not (64 <= width <= 8192 and 64 <= height <= 8192):
            raise TvbtfError("--image-size", f"{image_size} is outside 64..8192 per side")
    try:
        zooms = tuple(float(z) for z in zoom_steps.split(","))
    except ValueError:
        raise TvbtfError("--zoom-steps", f"{zoom_steps!r} is not a comma-separated list of numbers") from None
    if zooms[-1] != 1.0 or any(not 0.1 <= z <= 1.0 for z in zooms) or list(zooms) != sorted(set(zooms)):
        raise TvbtfError("--zoom-steps", f"{zoom_steps!r} must increase strictly within [0.1, 1] and end at 1")
    _material_with_lobes(material, lobes, 4)  # a bad pair is refused before anything is written
    config = SimConfig(material=material, lobes=lobes, dome=dome, steps=steps, resolution=resolution, exposures=exposures,
                       dark_levels=dark_levels, raw=raw,
                       cfa=cfa,
                       seed=seed, image_width=width, image_height=height, holder_shift_mm=holder_shift,
                       holder_rotation_deg=holder_rotation, sample_shift_mm=sample_shift,
                       sample_rotation_deg=sample_rotation, calibration_poses=poses, zoom_steps=zooms, workers=workers)
    config = apply_effects(config, effect, no_effects)
    columns = (TextColumn("simulating"), BarColumn(), MofNCompleteColumn(), TextColumn("camera tasks"),
               TimeRemainingColumn())
    with Progress(*columns, console=_console(), transient=True) as progress:
        task = progress.add_task("simulate", total=None)
        footage = run(out, config, progress=lambda done, total: progress.update(task, completed=done, total=total),
                      overwrite=overwrite, scheduler=scheduler)
    _console().print(f"wrote {out}: {len(footage.cameras)} cameras, {len(footage.steps)} steps, "
                     f"{footage.shots_per_step()} shots per step")


def _report_clipped(share: float, worst: list) -> None:
    """One line on the samples clipped at every exposure level (not measurements) and where."""
    _console().print(f"{100 * share:.3f} % of (texel, view, light) samples are clipped at every exposure level"
                     + (f"; most in step {worst[0]['step']}, view {worst[0]['view']}, light {worst[0]['light']} "
                        f"({100 * worst[0]['share']:.0f} % of its texels)" if worst else ""))


def _report_refused(refused: list, cameras: int, stage: str) -> None:
    """Say on stderr how many cameras a stage refused and why (the JSON on stdout lists them too)."""
    if not refused:
        return
    err = _console()  # stderr
    err.print(f"{stage}: {len(refused)} of {cameras} cameras refused; their views will be interpolated "
              "from the neighbouring cameras' (docs/rectified-format.md):")
    for r in refused:
        steps = f" (steps {', '.join(map(str, r['steps']))})" if "steps" in r else ""
        err.print(f"  camera {r['camera']}{steps}: {r['reason']}")


@app.command()
def calibrate(
    footage: Path = typer.Argument(..., help="Footage folder (docs/footage-format.md)."),
    out: Optional[Path] = typer.Option(None, help="Where to write calibration.json (default: FOOTAGE/calibration.json)."),
    workers: int = typer.Option(0, min=0, help="Worker processes (default 0: all cores)."),
    skip_bad: bool = typer.Option(False, help="Record cameras that cannot be calibrated instead of stopping."),
    per_pair_factors: bool = typer.Option(False, help="Keep each (camera, flash) radiometric factor as its shot's "
                                          "targets give it, instead of fitting camera gain x flash output."),
    scheduler: Optional[str] = typer.Option(None, help="dask.distributed scheduler address (tcp://host:8786); "
                                                     "its workers must see the folders at the same paths."),
    as_json: bool = typer.Option(False, "--json", help="Print a JSON summary (against ground truth when present)."),
):
    """Calibrate the dome: intrinsics (Zhang, zoom carry), extrinsics (holder markers), radiometry (targets)."""
    from rich.progress import Progress

    from .acquisition.calibrate import calibrate as run, calibration_summary
    from .acquisition.footage import load_footage

    n = len(load_footage(footage).cameras)
    with Progress(console=_console(), transient=True) as progress:
        task = progress.add_task("calibrating cameras", total=2 * n)
        cal = run(footage, out, workers=workers, skip_bad=skip_bad, progress=lambda k: progress.advance(task, k),
                  per_pair=per_pair_factors, scheduler=scheduler)
    summary = calibration_summary(cal)
    if (footage / "ground_truth" / "truth.json").is_file() and summary["calibrated"]:
        from .quality.evaluate import calibration_vs_truth

        summary["vs_ground_truth"] = calibration_vs_truth(cal, footage)
    if as_json:
        print(json.dumps(summary, indent=1))
    else:
        rms = summary["reprojection_rms_px_mean"]
        _console().print(f"calibrated {summary['calibrated']} of {summary['cameras']} cameras"
                         + (f", mean reprojection RMS {rms:.3f} px" if rms is not None else "")
                         + f"; wrote {out or footage / 'calibration.json'}")
    _report_refused(summary["refused"], summary["cameras"], "calibration")


@app.command()
def register(
    footage: Path = typer.Argument(..., help="Footage folder, calibrated."),
    resolution: int = typer.Option(64, min=4, max=4096, help="Texels per side (the registration works at twice this)."),
    calibration: Optional[Path] = typer.Option(None, help="calibration.json (default: FOOTAGE/calibration.json)."),
    out: Optional[Path] = typer.Option(None, help="Where to write registration.json (default: FOOTAGE/)."),
    workers: int = typer.Option(0, min=0, help="Worker processes for the frontal views (default 0: all cores)."),
    scheduler: Optional[str] = typer.Option(None, help="dask.distributed scheduler address (tcp://host:8786); "
                                                     "its workers must see the folders at the same paths."),
    as_json: bool = typer.Option(False, "--json", help="Print the transforms (and errors against ground truth)."),
):
    """Align every aging step's sample to step 0 (the sample moves in the holder between steps)."""
    from .acquisition.rectify import register_steps

    doc = register_steps(footage, calibration, resolution, out, workers=workers, scheduler=scheduler)
    summary = {"steps": doc["steps"]}
    truth = footage / "ground_truth" / "truth.json"
    if truth.is_file():
        from .quality.evaluate import registration_error_texels

        summary["registration_err_px_max"] = registration_error_texels(footage, doc["steps"], resolution)
    if as_json:
        print(json.dumps(summary, indent=1))
    else:
        for s in doc["steps"]:
            _console().print(f"step {s['step']}: rotation {s['angle_deg']:+.3f} deg, shift "
                             f"({s['shift_mm'][0]:+.3f}, {s['shift_mm'][1]:+.3f}) mm, ECC {s['ecc']:.3f}")


@app.command()
def rectify(
    footage: Path = typer.Argument(..., help="Footage folder, calibrated (and registered)."),
    out: Path = typer.Argument(..., help="Output rectified dataset folder (an unfinished one is resumed)."),
    resolution: int = typer.Option(64, min=4, max=4096, help="Texels per side of the rectified sample."),
    calibration: Optional[Path] = typer.Option(None, help="calibration.json (default: FOOTAGE/calibration.json)."),
    registration: Optional[Path] = typer.Option(None, help="registration.json (default: FOOTAGE/registration.json)."),
    no_register: bool = typer.Option(False, help="Rectify in the holder frame, without cross-step registration."),
    workers: int = typer.Option(0, min=0, help="Worker processes (default 0: all cores)."),
    skip_bad: bool = typer.Option(False, help="Record unusable shots in the index instead of stopping."),
    scheduler: Optional[str] = typer.Option(None, help="dask.distributed scheduler address (tcp://host:8786)."),
    as_json: bool = typer.Option(False, "--json", help="Print a JSON summary (against ground truth when present)."),
):
    """Rectify every shot: HDR merge, marker-located warp to the sample frame, reflectance units."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from .acquisition.rectify import rectify as run

    columns = (TextColumn("rectifying"), BarColumn(), MofNCompleteColumn(), TextColumn("camera tasks"),
               TimeRemainingColumn())
    with Progress(*columns, console=_console(), transient=True) as progress:
        task = progress.add_task("rectify", total=None)
        index = run(footage, out, resolution, calibration, registration, not no_register, workers, skip_bad,
                    progress=lambda done, total: progress.update(task, completed=done, total=total),
                    scheduler=scheduler)
    summary = {"shots_total": index["shots"]["total"], "shots_done": index["shots"]["done"],
               "shots_skipped": index["shots"]["skipped"], "refused_cameras": index["refused_cameras"],
               "clipped_share": index["clipped"]["share"], "clipped_worst": index["clipped"]["worst"]}
    if (footage / "ground_truth" / "truth.json").is_file():
        from .quality.evaluate import rectified_vs_truth

        summary["vs_ground_truth"] = rectified_vs_truth(out, footage)
    if as_json:
        print(json.dumps(summary, indent=1))
    else:
        _console().print(f"rectified {summary['shots_done']} of {summary['shots_total']} shots into {out}")
        _report_clipped(summary["clipped_share"], summary["clipped_worst"])
    _report_refused(index["refused_cameras"], len(index["views"]), "rectify")


@app.command()
def montage(
    footage: Path = typer.Argument(..., help="Footage folder."),
    out: Path = typer.Argument(..., help="Output PNG of one camera and flash across the aging steps."),
    camera: int = typer.Option(0, min=0, help="Camera (view) index."),
    light: Optional[int] = typer.Option(None, min=0, help="Flash index (default: the camera's own)."),
    rectified: Optional[Path] = typer.Option(None, help="Also write contact sheets of this rectified dataset."),
):
    """Pictures for a quick look: raw footage across aging steps (faded left to right) and, with
    --rectified, a contact sheet per step (OUT-step<k>.png; rows views, columns lights)."""
    from .acquisition.footage import load_footage
    from .quality.montage import aging_strip, contact_sheet, write_png

    f = load_footage(footage)
    if camera >= len(f.cameras):
        raise TvbtfError("--camera", f"{camera} is not a camera of this footage (0 to {len(f.cameras) - 1})")
    light = f.cameras[camera].flash if light is None else light
    if light >= len(f.flashes):
        raise TvbtfError("--light", f"{light} is not a flash of this footage (0 to {len(f.flashes) - 1})")
    if rectified:
        from .acquisition.rectify import load_rectified

        index = load_rectified(rectified)
        if len(index["time"]["steps"]) != len(f.steps) or len(index["views"]) != len(f.cameras):
            raise TvbtfError("--rectified", f"{rectified} holds {len(index['time']['steps'])} aging steps of "
                                            f"{len(index['views'])} views, {footage} {len(f.steps)} of "
                                            f"{len(f.cameras)}: it is not this footage's rectified dataset")
    write_png(out, aging_strip(footage, camera, light))
    written = [out]
    if rectified:
        for s in range(len(f.steps)):
            path = out.with_name(f"{out.stem}-step{s}.png")
            write_png(path, contact_sheet(rectified, s))
            written.append(path)
    _console().print("wrote " + ", ".join(map(str, written)))


def _memory(text: str, option: str) -> int:
    units = {"k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}
    t = text.strip().lower().rstrip("b")
    try:
        value = float(t[:-1]) * units[t[-1]] if t and t[-1] in units else float(t)
    except (ValueError, IndexError):
        raise TvbtfError(option, f"{text!r} is not a size such as 512M or 4G") from None
    if not 16 << 20 <= value <= 1 << 44:
        raise TvbtfError(option, f"{text} is outside 16M..16T")
    return int(value)


@app.command()
def assemble(
    rectified: Path = typer.Argument(..., help="Rectified dataset folder (tvbtf rectify)."),
    out: Path = typer.Argument(..., help="Output folder of matrices (zarr); an unfinished one is resumed."),
    memory_budget: str = typer.Option("2G", help="Peak memory of this process, e.g. 512M, 4G (sets the image blocks; "
                                                 "with --scheduler, of each worker thread)."),
    scheduler: Optional[str] = typer.Option(None, help="dask.distributed scheduler address (tcp://host:8786); "
                                                     "its workers must see the folders at the same paths."),
):
    """Build the (texels x views*lights) matrix of every step and channel, reading each image once."""
    from rich.progress import Progress

    from .compression.assemble import assemble as run

    budget = _memory(memory_budget, "--memory-budget")
    with Progress(console=_console(), transient=True) as progress:
        task = progress.add_task("assembling column blocks", total=None)
        doc = run(rectified, out, budget, progress=lambda d, t: progress.update(task, completed=d, total=t),
                  budget_scope="process", scheduler=scheduler)
    _console().print(f"wrote {out}: {len(doc['matrices'])} steps x 3 channels of {doc['rows']} x {doc['columns']}")


@app.command()
def compress(
    matrices: Path = typer.Argument(..., help="Matrices folder (tvbtf assemble)."),
    out: Path = typer.Argument(..., help="Output package: a .tvbtf zip, or a folder."),
    components: int = typer.Option(16, min=1, max=1024, help="PCA components per step and channel."),
    method: str = typer.Option("auto", help="auto, gram (exact), subspace (randomized, 3 passes), empca."),
    passes: int = typer.Option(3, min=2, max=50, help="Passes over the data for subspace / empca."),
    device: str = typer.Option("cpu", help="cpu or cuda."),
    material: Optional[str] = typer.Option(None, help="Material name (default: the folder's name)."),
    compare_decorrelated: bool = typer.Option(False, help="Also report the error of a YCoCg compression."),
    scheduler: Optional[str] = typer.Option(None, help="dask.distributed scheduler address for the row-block passes."),
    memory_budget: str = typer.Option("2G", help="Peak memory of this process, e.g. 512M, 4G (sets the row blocks)."),
    overwrite: bool = typer.Option(False, help="Replace an existing output."),
    as_json: bool = typer.Option(False, "--json", help="Print the compression report as JSON."),
):
    """Mean-centred PCA per step and channel, streamed from disk, into a TV-BTF package."""
    from .compression.compress import compress_matrices
    from .compression.pca import METHODS

    if method not in METHODS or method == "svd_lowrank":
        raise TvbtfError("--method", f"{method!r} is not one of auto, gram, subspace, empca")
    if device != "cpu" and not device.startswith("cuda"):
        raise TvbtfError("--device", f"{device!r} is not cpu or cuda")
    budget = _memory(memory_budget, "--memory-budget")
    report = compress_matrices(matrices, out, components, method, device, passes, material,
                               overwrite=overwrite, compare_decorrelated=compare_decorrelated, scheduler=scheduler,
                               memory_budget=budget, budget_scope="process")
    if as_json:
        print(json.dumps(report, indent=1))
    else:
        for s in report["steps"]:
            _console().print(f"age {s['age']:g}: relative error {100 * s['rel_error_rgb']:.3f} % "
                             + " ".join(f"{k}:{v['method']}/{v['passes']}p" for k, v in s["channels"].items()))
        _console().print(f"wrote {out}")


@app.command()
def fit(
    matrices: Path = typer.Argument(..., help="Matrices folder (tvbtf assemble)."),
    out: Path = typer.Argument(..., help="Output folder: the layer's maps and the residual matrices (resumed "
                                         "when unfinished)."),
    columns: int = typer.Option(2000, min=20, help="(view, light) pairs a texel's fit sees (at most; half nearest "
                                                   "the mirror direction)."),
    device: str = typer.Option("cpu", help="torch device of the fit: cpu or cuda."),
    workers: int = typer.Option(0, min=0, help="Worker processes (default 0: all cores)."),
    scheduler: Optional[str] = typer.Option(None, help="dask.distributed scheduler address; its workers must see "
                                                     "the folders at the same paths."),
    as_json: bool = typer.Option(False, "--json", help="Print the fit's report as JSON."),
    coat: Optional[str] = typer.Option(None, help="The layer's coat, schlick (default: a lobe "
                                                  "with Schlick's Fresnel beside the Principled BSDF, car paint's "
                                                  "coat) or principled (the BSDF's own coat)."),
    normal_map: bool = typer.Option(False, "--normal-map", help="Fit the Principled BSDF's Normal too, a normal "
                                                                "map per step (about 2x the fit's time)."),
):
    """Fit a Principled BSDF per texel and step to assembled matrices and write the residual
    as matrices; `tvbtf compress OUT PKG` then makes a layered package (docs/principled.md)."""
    from rich.progress import Progress

    from .shading.fit_stage import fit_matrices

    if device != "cpu" and not device.startswith("cuda"):
        raise TvbtfError("--device", f"{device!r} is not cpu or cuda")
    with Progress(console=_console(), transient=True) as progress:
        task = progress.add_task("Principled fit per texel block", total=None)
        doc = fit_matrices(matrices, out, columns, device, workers, scheduler,
                           progress=lambda done, total: progress.update(task, completed=done, total=total), coat=coat,
                           normal_map=normal_map)
    if as_json:
        print(json.dumps(doc["analytic"], indent=1))
        return
    for st in doc["analytic"]["steps"]:
        _console().print(f"  age {st['age']:g}: Principled fit on {doc['analytic']['fit_columns']} pairs, relative "
                         f"RMSE {100 * st['fit_rel_rmse_median']:.2f} % (median texel), residual "
                         f"{100 * st['residual_energy_share']:.2f} % of the energy")
    _console().print(f"wrote {out}")


@app.command()
def process(
    footage: Path = typer.Argument(..., help="Footage folder (docs/footage-format.md)."),
    out: Path = typer.Argument(..., help="Output package: a .tvbtf zip, or a folder."),
    components: int = typer.Option(16, min=1, max=1024, help="PCA components per step and channel."),
    resolution: int = typer.Option(64, min=4, max=4096, help="Texels per side of the sample."),
    work: Optional[Path] = typer.Option(None, help="Work folder of the stages (default: OUT.work)."),
    workers: int = typer.Option(0, min=0, help="Worker processes (default 0: all cores)."),
    memory_budget: str = typer.Option("2G", help="Peak memory of assemble and compress, e.g. 512M, 4G."),
    method: str = typer.Option("auto", help="PCA method: auto, gram, subspace, empca."),
    device: str = typer.Option("cpu", help="cpu or cuda for the PCA."),
    no_register: bool = typer.Option(False, help="Skip registration between aging steps."),
    analytic: bool = typer.Option(False, "--analytic", help="Fit a Principled BSDF per texel and step (the fit "
                                                            "stage) and compress the residual (format version 4)."),
    skip_bad: bool = typer.Option(False, help="Record unusable shots and cameras instead of stopping."),
    coat: Optional[str] = typer.Option(None, help="With --analytic: the layer's coat, schlick (default: a lobe "
                                                  "with Schlick's Fresnel beside the Principled BSDF, car paint's "
                                                  "coat) or principled (the BSDF's own coat)."),
    normal_map: bool = typer.Option(False, "--normal-map", help="With --analytic: fit the Principled BSDF's "
                                                                "Normal too, a normal map per step (about 2x "
                                                                "the fit's time; docs/principled.md)."),
    material: Optional[str] = typer.Option(None, help="Material name (default: the footage folder's name)."),
    scheduler: Optional[str] = typer.Option(None, help="dask.distributed scheduler address (tcp://host:8786) for "
                                                     "every stage; its workers must see the folders at the same paths."),
    overwrite: bool = typer.Option(False, help="Replace an existing package."),
    as_json: bool = typer.Option(False, "--json", help="Print the report as JSON."),
):
    """Footage to package: calibrate -> register -> rectify -> assemble -> [fit] -> compress, resuming."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from .process import STAGES, process as run

    budget = _memory(memory_budget, "--memory-budget")
    _check_coat(coat)
    _check_normal_map(normal_map, analytic)
    columns = (TextColumn("{task.description:>10}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[state]}"))
    with Progress(*columns, console=_console()) as progress:
        tasks = {name: progress.add_task(name, total=1, state="waiting") for name in STAGES
                 if name != "fit" or analytic}

        def update(name, state, counts):
            if name not in tasks:  # the fit stage of a run without --analytic
                return
            if state == "progress":
                done, total = counts
                progress.update(tasks[name], completed=done, total=total, state="running")
            elif state == "done":
                t = progress.tasks[tasks[name]].total or 1
                progress.update(tasks[name], completed=t, state="done")
            else:
                progress.update(tasks[name], state=state)

        report = run(footage, out, components, resolution, work, workers, budget, method, device, skip_bad,
                     material, overwrite, not no_register, stage_progress=update, scheduler=scheduler,
                     budget_scope="process", analytic=analytic, coat=coat, normal_map=normal_map)
    if as_json:
        print(json.dumps(report, indent=1))
    else:
        _console().print(f"wrote {out} (work in {report['work']})")
        if "clipped_share" in report:
            _report_clipped(report["clipped_share"], report["clipped_worst"])
    _report_refused(report["refused_cameras"], report["cameras"], "process")


@app.command("eval")
def evaluate(
    package: Path = typer.Argument(..., help="Package folder or .tvbtf zip (with --holdout: or simulated footage)."),
    reference: Optional[Path] = typer.Option(None, help="Simulated footage (its ground truth) or a rectified dataset."),
    plots: Optional[Path] = typer.Option(None, help="Folder for PNG plots: spectrum, error vs c, error maps."),
    unclipped_in: Optional[Path] = typer.Option(None, help="A rectified dataset of the same footage: count only "
                                                           "the texels it did not find clipped at every exposure."),
    holdout: Optional[int] = typer.Option(None, help="Leave out this middle step and predict it from its "
                                                     "neighbours, linearly and time-warped."),
    sharpness: float = typer.Option(1.0, min=0.1, max=100.0, help="Transition sharpness of the warped prediction."),
    novel: Optional[int] = typer.Option(None, min=1, max=100000,
                                        help="Compare with the material model at N random (view, light) pairs the "
                                             "dome did not measure (theta <= 75 deg), at the measured ages and "
                                             "half-way; --reference is simulated footage or model:NAME:SEED."),
    novel_seed: int = typer.Option(0, help="Seed of the --novel pairs."),
    interpolation: str = typer.Option("linear", help="With --novel: linear or warped between steps."),
    as_json: bool = typer.Option(False, "--json", help="Print the figures as JSON."),
):
    """Quality of a package against a reference: PSNR and relative RMSE per step and channel,
    error as a function of c, compression ratios. With --holdout: how well linear and
    time-warped interpolation predict a measured step (PSNR, SSIM, state accuracy). With
    --novel: relative RMSE, its far-field form and CIEDE2000 at unmeasured directions, for
    the package and its BTF-only decode side by side."""
    from .quality.evaluate import evaluate_package

    if novel is not None:
        from .quality.novel import novel_eval

        if reference is None:
            raise TvbtfError("--reference", "is required with --novel (simulated footage or model:NAME:SEED)")
        report = novel_eval(package, str(reference), novel, novel_seed, interpolation)
        if as_json:
            print(json.dumps(report, indent=1))
            return
        _console().print(f"{package} vs {reference} at {novel} unmeasured pairs (theta <= {report['max_theta_deg']:g}"
                         f" deg){'' if report['analytic_layer'] else ', no analytic layer'}:")
        for r in report["ages"]:
            _console().print(f"  age {r['age']:g}{'' if r['measured'] else ' (half-way)'}: " + "; ".join(
                f"{name} rel {100 * r[name]['rel_rmse']:.2f} %, far {100 * r[name]['far_rel_rmse']:.2f} %, "
                f"dE2000 {r[name]['de2000_mean']:.2f}" for name in ("package", "btf_only", "layer_only") if name in r))
        return

    if holdout is not None:
        from .compression.warp import FULL_SUPPORT
        from .quality.holdout import holdout as run_holdout

        report = run_holdout(package, holdout, sharpness)
        if as_json:
            print(json.dumps(report, indent=1))
            return
        _console().print(f"{package}: step {holdout} (age {report['age']:g} {report['unit']}) from its neighbours, "
                         f"{100 * report['changed_fraction']:.1f} % of the texels changing")
        kinds = ", ".join(f"{n} {kind}" for kind, n in report["regions"].items() if n)
        _console().print(f"  regions: {kinds or 'none'}; support of their timing {report['support']['mean']:.2f} "
                         f"(least {report['support']['min']:.2f}; below {FULL_SUPPORT} ramps move toward linear)")
        for mode in ("linear", "warped"):
            r = report[mode]
            _console().print(f"  {mode:>6}: PSNR {r['psnr_db']:.2f} dB, SSIM {r['ssim']:.4f}, "
                             f"state accuracy {100 * r['state_accuracy']:.1f} %")
        return
    if reference is None:
        raise TvbtfError("--reference", "is required (or pass --holdout K)")
    result = evaluate_package(package, reference, plots, unclipped_in=unclipped_in)
    if as_json:
        print(json.dumps(result, indent=1))
        return
    _console().print(f"{package} vs {result['reference_kind']} {reference}:")
    for st in result["steps"]:
        _console().print(f"  age {st['age']:g}: PSNR " + " ".join(f"{k} {v:.1f} dB" for k, v in st["psnr_db"].items())
                         + ", relative RMSE " + " ".join(f"{k} {100 * v:.2f} %" for k, v in st["rel_rmse"].items()))
    raw = result["compression_ratio_raw"]
    _console().print(f"  compression ratio {result['compression_ratio_hdr']:.1f} : 1 vs float32 HDR"
                     + (f", {raw:.1f} : 1 vs raw footage" if raw else ""))


def _theta_phi(text: str, option: str) -> tuple[float, float]:
    try:
        theta, phi = (float(x) for x in text.split(","))
    except ValueError:
        raise TvbtfError(option, f"{text!r} is not THETA,PHI in degrees (e.g. 60,-90)") from None
    if not (np.isfinite(theta) and np.isfinite(phi)) or not 0 <= theta < 90:
        raise TvbtfError(option, f"{text!r}: theta must be finite and in [0, 90) degrees")
    return theta, phi


@app.command()
def render(
    package: Path = typer.Argument(..., help="Package folder or .tvbtf zip."),
    outdir: Path = typer.Argument(..., help="Folder for the frames (EXR and PNG), contact_sheet.png, render.json."),
    scene: str = typer.Option("sphere", help="sphere, plane or shaderball."),
    ages: Optional[str] = typer.Option(None, help="Comma-separated ages (default: the measured ones)."),
    between: int = typer.Option(0, min=0, max=16, help="Also render this many ages evenly between measured ones."),
    engine: str = typer.Option("cycles", help="cycles (node path), osl (Cycles with the OSL shader) or eevee."),
    samples: int = typer.Option(16, min=1, max=4096, help="Samples per pixel."),
    resolution: str = typer.Option("256x256", help="WxH in pixels."),
    camera_dir: str = typer.Option("60,-90", help="Camera direction THETA,PHI in degrees."),
    light_dir: str = typer.Option("45,-40", help="Key light direction THETA,PHI in degrees."),
    components: int = typer.Option(8, min=1, max=64, help="Components baked for the renderer."),
    world: float = typer.Option(0.0, min=0.0, max=100.0, help="Strength of a uniform white world (0: black), "
                                                              "or of the --hdri."),
    hdri: Optional[str] = typer.Option(None, help="World light from an HDRI: an image file, or one bpy ships "
                                                  "(city, courtyard, forest, interior, night, studio, sunrise, "
                                                  "sunset); its strength is --world."),
    interpolation: str = typer.Option("linear", help="Between measured ages: linear, warped (the package's "
                                                     "time-warp maps) or both (a contact-sheet row each)."),
    sharpness: float = typer.Option(1.0, help="Warped interpolation: how abruptly changing texels change."),
    dither: float = typer.Option(1.0, min=0.0, max=1.0,
                                 help="A package with an analytic layer, between texel centres: 1 each sample "
                                      "shades one of the four texels (their BSDFs blend), 0 their inputs blend."),
    as_json: bool = typer.Option(False, "--json", help="Print the report as JSON."),
):
    """Render a package headless (bpy module, the extension's own code) at several ages."""
    from .render.blender_render import blender_output_to_stderr, render_package
    from .package.io import open_package

    manifest = open_package(package).manifest  # validated before Blender starts
    try:
        size = tuple(int(x) for x in resolution.lower().split("x"))
        assert len(size) == 2 and all(8 <= x <= 8192 for x in size)
    except (ValueError, AssertionError):
        raise TvbtfError("--resolution", f"{resolution!r} is not WxH with sides 8..8192") from None
    age_list = None
    if ages:
        try:
            age_list = [float(a) for a in ages.split(",")]
        except ValueError:
            raise TvbtfError("--ages", f"{ages!r} is not a comma-separated list of numbers") from None
        if not all(np.isfinite(age_list)):
            raise TvbtfError("--ages", f"{ages!r} holds a non-finite age")
    if between:
        measured = sorted(age_list or [float(st.age) for st in manifest.steps])
        age_list = [float(a) for lo, hi in zip(measured, measured[1:])
                    for a in np.linspace(lo, hi, between + 2)[:-1]] + [measured[-1]]
        age_list = [round(a, 6) for a in age_list]
    modes = {"linear": ("linear",), "warped": ("warped",), "both": ("linear", "warped")}
    if interpolation not in modes:
        raise TvbtfError("--interpolation", f"{interpolation!r} is not one of linear, warped, both")
    if not (np.isfinite(sharpness) and sharpness > 0):
        raise TvbtfError("--sharpness", f"{sharpness} is not a positive number")
    with blender_output_to_stderr():
        report = render_package(package, outdir, scene, age_list, engine, samples, size,
                                _theta_phi(camera_dir, "--camera-dir"), _theta_phi(light_dir, "--light-dir"),
                                components, world=world, interpolations=modes[interpolation], sharpness=sharpness,
                                hdri=hdri, dither=dither)
    if as_json:
        print(json.dumps(report, indent=1))
    else:
        _console().print(f"rendered {len(report['ages'])} frames into {outdir} ({engine}, "
                         f"{sum(report['render_s']):.1f} s): {outdir / 'contact_sheet.png'}")


@app.command()
def fidelity(
    engine: str = typer.Option("cycles", help="cycles, osl or eevee."),
    outdir: Optional[Path] = typer.Option(None, help="Folder for the test renders (default: a temporary one)."),
    as_json: bool = typer.Option(False, "--json", help="Print the figures as JSON."),
):
    """Self-check of the renderer on this install: a Lambertian package vs a Diffuse BSDF
    (lambert_rel_err), a flat sample vs the reference decoder (decoder_rel_rmse) and, with
    OSL, that sample in the shadow of a box (shadow_rel_rmse); with Cycles and OSL, the numpy
    Principled BSDF against Blender's on a plane under a point light (principled_rel_rmse) and
    the node group's analytic layer against the decoder (analytic_rel_rmse); with Cycles, a flat
    rust sample under bpy's city HDRI against the material model's Monte Carlo integral
    (env_rel_err; docs/principled.md, "Under an HDRI")."""
    import tempfile

    from .render.blender_render import ENGINES, blender_output_to_stderr, fidelity as run_fidelity

    if engine not in ENGINES:
        raise TvbtfError("--engine", f"{engine!r} is not one of {', '.join(ENGINES)}")
    folder = outdir or Path(tempfile.mkdtemp(prefix="tvbtf-fidelity-"))
    with blender_output_to_stderr():
        report = run_fidelity(engine, folder)
    if as_json:
        print(json.dumps(report, indent=1))
    else:
        shadow = (f", with a box's shadow {100 * report['shadow_rel_rmse']:.3f} %" if "shadow_rel_rmse" in report
                  else "")
        principled = (f", Principled BSDF vs numpy {100 * report['principled_rel_rmse']:.3f} %"
                      if "principled_rel_rmse" in report else "")
        analytic = (f", analytic layer vs the decoder {100 * report['analytic_rel_rmse']:.3f} %"
                    if "analytic_rel_rmse" in report else "")
        env = report.get("environment")
        world = (f"; under the {Path(env['hdri']).stem} HDRI (sample mean, worst age) layered "
                 f"{100 * env['layered']['env_rel_err']:.1f} % ({100 * env['layered']['env_closest_rel_err']:.1f} % "
                 f"with each pixel its texel's maps), BTF only {100 * env['btf_only']['env_rel_err']:.1f} %"
                 if env else "")
        _console().print(f"{engine}: Lambertian vs Diffuse BSDF {100 * report['lambert_rel_err']:.2f} %, "
                         f"vs the decoder {100 * report['decoder_rel_rmse']:.3f} % (worst case){shadow}{principled}"
                         f"{analytic}{world}; renders in {folder}")


def reflowed(doc: str | None) -> str | None:
    """A docstring with each paragraph's lines joined, so rich wraps the help to the terminal
    (typer keeps single line breaks after the first paragraph, which printed ragged lines).
    Indented lines and list items keep their own line."""
    import inspect

    if not doc:
        return doc
    paragraphs = []
    for para in inspect.cleandoc(doc).split("\n\n"):
        lines = para.splitlines()
        out = [lines[0]]
        for line in lines[1:]:
            if line.startswith((" ", "- ", "* ")):
                out.append("\n" + line)
            else:
                out.append(" " + line.strip())
        paragraphs.append("".join(out))
    return "\n\n".join(paragraphs)


@app.callback()
def _root(debug: bool = typer.Option(False, "--debug", help="Show tracebacks for errors.")):
    pass


for _command in app.registered_commands:
    _command.help = reflowed(_command.help or _command.callback.__doc__)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    if debug:
        argv.remove("--debug")
    try:
        app(args=argv, prog_name="tvbtf", standalone_mode=True)
    except SystemExit as e:
        return int(e.code or 0) if not isinstance(e.code, str) else 1
    except TvbtfError as e:
        if debug:
            raise
        print(f"tvbtf: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("tvbtf: interrupted", file=sys.stderr)
        return 130
    except MemoryError:
        if debug:
            raise
        print("tvbtf: error: out of memory (lower --memory-budget or the resolution)", file=sys.stderr)
        return EXIT_INTERNAL
    except Exception as e:
        if debug:
            raise
        print(f"tvbtf: internal error: {type(e).__name__}: {e} (rerun with --debug for the traceback)", file=sys.stderr)
        return EXIT_INTERNAL
    return 0


if __name__ == "__main__":
    sys.exit(main())
