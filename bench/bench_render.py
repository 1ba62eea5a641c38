"""Render cost of the TV-BTF material against a Principled BSDF on the same scene.

Cycles: render time of the BTF material (node path and OSL) / a Principled BSDF, same sphere,
lights and samples, per (components, lights). Three figures each: the first render (with shader
compilation), the second, and the per-sample cost, the difference between a render at 5 x the
samples and one at the samples, per sample. Every render syncs the scene and compiles its
shaders again, which dominates at this bench's sizes and not in a production frame, so the
per-sample ratio is the cost of shading. Also a layered package (format version 4; on the
OSL path not with --quick; with each coat, the Schlick one on the node path only): the same factors as the
residual under an analytic layer of random inputs (render
cost does not depend on the values; tvbtf.shading.layer.random_maps, roughness 0.2-0.8), once
whole and at Detail 0 (the layer alone, issue 19's "analytic only"), between two steps and at a
measured age (the BTF-only material at a measured age too). A black frame of the node path stops
the run (Cycles' SVM stack overflowed). EEVEE: first and second render and the per-sample cost vs components. All in one
process, ratios against the baseline run here.

--layer times the analytic layer alone (Detail 0), each coat, between two steps and at a
measured age, and between two steps with Dither off (both steps' BSDFs), against a Principled BSDF (default inputs, and every lobe on), and nothing else: the least of three renders at each
sample count, 160 x 160, the baseline timed again before each repeat. The full run's short
renders put its per-sample layer figures within about 0.5 of each other from run to run; this
mode's repeats agree to about 0.15.

    python bench/bench_render.py [--quick] [--json] [--eevee] [--layer] [--partial FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "backend"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="Fewer configurations (under a minute).")
    ap.add_argument("--json", action="store_true", help="Print the figures as JSON.")
    ap.add_argument("--eevee", action="store_true", help="Also time EEVEE (slow on software GL).")
    ap.add_argument("--partial", type=Path, default=None,
                    help="Rewrite this JSON file with the figures measured so far after each configuration "
                         "(the full run takes over half an hour; a run stopped early keeps its rows).")
    ap.add_argument("--layer", action="store_true",
                    help="Time only the analytic layer (Detail 0) of each coat, with repeats (see above).")
    args = ap.parse_args()
    if args.layer:
        if args.eevee or args.partial:
            ap.error("--layer times the layer alone in Cycles: without --eevee and --partial")
        return layer_cost(args)
    if args.partial is not None and not args.partial.parent.is_dir():
        ap.error(f"--partial: {args.partial.parent} is not a folder")

    import bpy

    from tvbtf.render.blender_render import _assign, blender_output_to_stderr, import_package
    from tvbtf.common.directions import dome_subset
    from tvbtf.simulation.materials import make_material
    from tvbtf.package.io import write_package
    from tvbtf.simulation.synth import synth_content

    work = Path(tempfile.mkdtemp(prefix="tvbtf-bench-render-"))
    pkg = work / "rust.tvbtf"
    comps_max = 16
    model = make_material("rust", 32, seed=1, ages=(0.0, 10.0, 40.0, 70.0))
    d = dome_subset("small")
    content = synth_content(model, (0.0, 10.0, 40.0, 70.0), d, d, comps_max)
    write_package(pkg, content, overwrite=True)
    import numpy as np

    from tvbtf.shading.layer import FLAT_RANGES, random_maps

    rng = np.random.default_rng(6)
    content.analytic = [random_maps(32, 32, rng, FLAT_RANGES) for _ in content.steps]  # no normal map: the default fit's
    layered_pkg = work / "rust-layered.tvbtf"
    write_package(layered_pkg, content, overwrite=True)
    from tvbtf.format.schema import SCHLICK_COAT_MODEL

    content.analytic_model = SCHLICK_COAT_MODEL  # the same maps read as the Schlick-coat model
    schlick_pkg = work / "rust-layered-schlick.tvbtf"
    write_package(schlick_pkg, content, overwrite=True)
    size = (96, 96) if args.quick else (192, 192)
    samples = 4 if args.quick else 16
    configs = [(4, 1), (8, 4)] if args.quick else [(2, 1), (4, 1), (8, 1), (16, 1), (4, 4), (8, 4), (16, 4)]

    more = 5  # the per-sample cost: renders at `samples` and at more x samples

    def render(scene, n_samples, k):
        return render_seconds(scene, n_samples, work / f"frame{k}.exr")

    def timed(scene):
        """[first render (with shader compilation), second render] at `samples`, and the
        per-sample cost in seconds: every render syncs the scene and compiles its shaders
        again, which at this bench's sizes is a large share of a render, and not of a
        production frame's (many more pixels and samples). So the cost of shading is taken
        from the difference between a render at more x samples and one at `samples`."""
        first, second = render(scene, samples, 0), render(scene, samples, 1)
        long = render(scene, more * samples, 2)
        short = second
        for _ in range(2 if long < 0.5 else 0):  # a cheap render's difference is within its jitter: the least of 3 each
            short, long = min(short, render(scene, samples, 1)), min(long, render(scene, more * samples, 2))
        scene.cycles.samples = scene.eevee.taa_render_samples = samples
        return [first, second], max(long - short, 1e-9) / ((more - 1) * samples)

    def setup(engine, lights):
        return sphere_scene(engine, samples, size, lights)

    results = {"resolution": list(size), "samples": samples, "cycles": [], "eevee": []}

    def save_partial():
        if args.partial is not None:
            tmp = args.partial.with_name(args.partial.name + ".partial")
            tmp.write_text(json.dumps(results, indent=1))
            tmp.replace(args.partial)
    with blender_output_to_stderr():
        for engine in ("cycles", "osl"):
            for comps, lights in (configs[:1] if args.quick and engine == "osl" else configs):  # --quick: < 1 min
                scene, sphere = setup(engine, lights)
                principled = bpy.data.materials.new("principled")
                principled.use_nodes = True
                _assign(sphere, principled)
                base, base_per = timed(scene)
                t0 = time.perf_counter()
                mat = import_package(pkg, comps, lights, engine)
                import_s = time.perf_counter() - t0
                mat["tvbtf_age"] = 5.0  # between two measured steps: both are evaluated (the costly case)
                _assign(sphere, mat)
                btf, btf_per = timed(scene)
                if engine == "cycles":
                    refuse_black(scene, f"c={comps} lights={lights}")
                mat["tvbtf_age"] = 10.0  # a measured age: Cycles folds the other step away
                _, btf_measured_per = timed(scene)
                row = {
                    "path": engine, "components": comps, "lights": lights, "import_s": import_s,
                    "principled_s": base, "btf_s": btf, "ratio_first": btf[0] / base[0], "ratio_second": btf[1] / base[1],
                    "principled_per_sample_s": base_per, "btf_per_sample_s": btf_per, "ratio_per_sample": btf_per / base_per,
                    "btf_measured_age_ratio_per_sample": btf_measured_per / base_per,
                    "lookups_per_point": int(mat["tvbtf_group"]["tvbtf_lookups"])}
                # --quick: the node path's layer only (< 1 min); the Schlick coat (a Metallic BSDF
                # beside the Principled one per step) on the node path only
                for prefix, path in (("", layered_pkg), ("schlick_", schlick_pkg)):
                    if not (engine == "cycles" or (not args.quick and not prefix)):
                        continue
                    layered = import_package(path, comps, lights, engine)
                    layered["tvbtf_age"] = 5.0
                    _assign(sphere, layered)
                    group = layered.node_tree.nodes["TV-BTF"]
                    whole, whole_per = timed(scene)
                    if engine == "cycles":
                        refuse_black(scene, f"{prefix}layered c={comps} lights={lights}")
                    group.inputs["Detail"].default_value = 0.0
                    alone, alone_per = timed(scene)
                    layered["tvbtf_age"] = 10.0  # a measured age: Cycles folds the other step away
                    _, measured_per = timed(scene)
                    group.inputs["Detail"].default_value = float(comps)
                    _, whole_measured_per = timed(scene)
                    row.update({f"{prefix}layered_s": whole, f"{prefix}layered_ratio_second": whole[1] / base[1],
                                f"{prefix}analytic_only_s": alone, f"{prefix}analytic_only_ratio_second": alone[1] / base[1],
                                f"{prefix}layered_ratio_per_sample": whole_per / base_per,
                                f"{prefix}layered_measured_age_ratio_per_sample": whole_measured_per / base_per,
                                f"{prefix}analytic_only_ratio_per_sample": alone_per / base_per,
                                f"{prefix}analytic_only_measured_age_ratio_per_sample": measured_per / base_per})
                results["cycles"].append(row)
                save_partial()
        if args.eevee:
            for comps in ([2, 8] if args.quick else [2, 4, 8, 16]):
                scene, sphere = setup("eevee", 1)
                principled = bpy.data.materials.new("principled")
                principled.use_nodes = True
                _assign(sphere, principled)
                base, base_per = timed(scene)
                mat = import_package(pkg, comps, 1, "eevee")
                mat["tvbtf_age"] = 5.0
                _assign(sphere, mat)
                btf, btf_per = timed(scene)
                results["eevee"].append({"components": comps, "principled_s": base, "first_s": btf[0], "second_s": btf[1],
                                         "principled_per_sample_s": base_per, "per_sample_s": btf_per,
                                         "lookups_per_point": int(mat["tvbtf_group"]["tvbtf_lookups"])})
                save_partial()
    if args.json:
        print(json.dumps(results, indent=1))
    else:
        for r in results["cycles"]:
            print(f"cycles {r['path']:5s} c={r['components']:2d} lights={r['lights']}: BTF / Principled = "
                  f"{r['ratio_per_sample']:.2f} per sample, {r['ratio_first']:.2f} first render, "
                  f"{r['ratio_second']:.2f} second; {r['lookups_per_point']} lookups per point, import {r['import_s']:.1f} s"
                  + (f" ({r['btf_measured_age_ratio_per_sample']:.2f} at a measured age)"
                     f"; per sample: layered / Principled = {r['layered_ratio_per_sample']:.2f} "
                     f"({r['layered_measured_age_ratio_per_sample']:.2f} at a measured age), analytic only (Detail 0) "
                     f"{r['analytic_only_ratio_per_sample']:.2f} between steps, "
                     f"{r['analytic_only_measured_age_ratio_per_sample']:.2f} at a measured age" if "layered_s" in r else "")
                  + (f"; Schlick coat: layered {r['schlick_layered_ratio_per_sample']:.2f}, analytic only "
                     f"{r['schlick_analytic_only_ratio_per_sample']:.2f} between steps, "
                     f"{r['schlick_analytic_only_measured_age_ratio_per_sample']:.2f} at a measured age"
                     if "schlick_layered_s" in r else ""))
        for r in results["eevee"]:
            print(f"eevee c={r['components']:2d}: first render {r['first_s']:.1f} s, second {r['second_s']:.2f} s "
                  f"(Principled {r['principled_s'][1]:.2f} s); per sample {1e3 * r['per_sample_s']:.1f} ms "
                  f"(Principled {1e3 * r['principled_per_sample_s']:.1f} ms)")


def refuse_black(scene, what: str) -> None:
    """Stop on a black frame (the last render's file): Cycles' SVM stack overflowed."""
    import bpy
    import numpy as np

    img = bpy.data.images.load(scene.render.filepath, check_existing=False)
    buf = np.empty(len(img.pixels), np.float32)
    img.pixels.foreach_get(buf)
    bpy.data.images.remove(img)
    if not buf.reshape(-1, 4)[:, :3].max() > 0:
        raise SystemExit(f"bench_render: {what} rendered black")


def render_seconds(scene, n_samples: int, path: Path) -> float:
    """Seconds of one render of `scene` at n_samples (Cycles and EEVEE alike) written to path."""
    import bpy

    scene.cycles.samples = n_samples
    scene.eevee.taa_render_samples = n_samples
    scene.render.filepath = str(path)
    t0 = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    return time.perf_counter() - t0


def sphere_scene(engine: str, samples: int, size, lights: int):
    """The bench's scene: build_scene's sphere and key light, and lights - 1 point lights
    more; returns (scene, sphere)."""
    import bpy

    from tvbtf.render.blender_render import build_scene, reset_blender

    scene = reset_blender(engine, samples, size)
    sphere = build_scene("sphere")[0]
    for k in range(1, lights):
        light = bpy.data.objects.new(f"Extra{k}", bpy.data.lights.new(f"Extra{k}", "POINT"))
        light.data.energy = 300.0
        light.location = (4.0 * (-1) ** k, -3.0 + k, 3.0)
        scene.collection.objects.link(light)
    return scene, sphere


def layer_cost(args) -> None:
    """--layer: per-sample cost of the analytic layer alone (Detail 0) of each analytic model,
    between two steps and at a measured age (Dither on: one step's BSDFs per sample), and
    between two steps with Dither off (both steps' BSDFs evaluated), / a Principled BSDF
    of default inputs (a diffuse and a dielectric lobe) and / one with Metallic, Anisotropic and
    Coat Weight 0.5 (every lobe a layer's texel has), on the same sphere and lights (Cycles,
    node path)."""
    import bpy
    import numpy as np

    from tvbtf.common.directions import dome_subset
    from tvbtf.format.schema import ANALYTIC_MODELS
    from tvbtf.package.io import write_package
    from tvbtf.render.blender_render import _assign, blender_output_to_stderr, import_package
    from tvbtf.shading.layer import FLAT_RANGES, random_maps
    from tvbtf.simulation.materials import make_material
    from tvbtf.simulation.synth import synth_content

    work = Path(tempfile.mkdtemp(prefix="tvbtf-bench-layer-"))
    d = dome_subset("small")
    content = synth_content(make_material("rust", 32, seed=1, ages=(0.0, 10.0)), (0.0, 10.0), d, d, 4)
    rng = np.random.default_rng(6)
    # cost does not depend on the values, but on whether there is a normal map (not by default)
    content.analytic = [random_maps(32, 32, rng, FLAT_RANGES) for _ in content.steps]
    packages = {}
    for model in ANALYTIC_MODELS:
        content.analytic_model = model
        packages[model] = write_package(work / f"layer{len(packages)}.tvbtf", content, overwrite=True)
    size, samples, more = (160, 160), 16, 6
    repeats, light_counts = (1, (1,)) if args.quick else (2, (1, 4))

    frame = work / "frame.exr"

    def per_sample(scene):
        render_seconds(scene, samples, frame)  # compiles the shaders
        short = min(render_seconds(scene, samples, frame) for _ in range(3))
        long = min(render_seconds(scene, more * samples, frame) for _ in range(3))
        return max(long - short, 1e-9) / ((more - 1) * samples)

    rows = []
    with blender_output_to_stderr():
        for lights in light_counts:
            scene, sphere = sphere_scene("cycles", samples, size, lights)
            principled = bpy.data.materials.new("principled")
            principled.use_nodes = True
            # the like-for-like baseline: every lobe the layer's texels have on (the maps are random
            # over [0, 1], so a texel is partly metallic, anisotropic and coated)
            every_lobe = bpy.data.materials.new("principled_every_lobe")
            every_lobe.use_nodes = True
            bsdf = next(n for n in every_lobe.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
            for socket in ("Metallic", "Anisotropic", "Coat Weight"):
                bsdf.inputs[socket].default_value = 0.5
            materials = {}
            for model, path in packages.items():
                materials[model] = import_package(path, 4, lights, "cycles")
                materials[model].node_tree.nodes["TV-BTF"].inputs["Detail"].default_value = 0.0
            for repeat in range(repeats):
                _assign(sphere, principled)
                base = per_sample(scene)
                _assign(sphere, every_lobe)
                base_every = per_sample(scene)
                for model, mat in materials.items():
                    # Dither off between steps: the two steps' BSDFs both evaluated (Mix Shader by
                    # the later one's weight), as before stop 38
                    for where, age, dither in (("between_steps", 5.0, 1.0), ("measured_age", 10.0, 1.0),
                                               ("between_steps_dither_off", 5.0, 0.0)):
                        mat["tvbtf_age"] = age
                        mat.node_tree.nodes["TV-BTF"].inputs["Dither"].default_value = dither
                        _assign(sphere, mat)
                        cost = per_sample(scene)
                        rows.append({"model": model, "lights": lights, "repeat": repeat, "where": where,
                                     "principled_per_sample_s": base, "ratio_per_sample": cost / base,
                                     "every_lobe_per_sample_s": base_every, "ratio_every_lobe": cost / base_every})
    if args.json:
        print(json.dumps({"resolution": list(size), "samples": [samples, more * samples], "layer": rows}, indent=1))
    else:
        for r in rows:
            print(f"{r['model']} lights={r['lights']} {r['where']}: analytic only / Principled = "
                  f"{r['ratio_per_sample']:.2f} per sample, / a Principled BSDF with every lobe on "
                  f"{r['ratio_every_lobe']:.2f} (repeat {r['repeat']})")


if __name__ == "__main__":
    main()
