"""Run with the bpy module and PYTHONPATH=backend: a layered package of 8 components under a
4-light rig, rendered between two steps with Dither on and off, and at Detail 0. The node
group mixes each step's residual emissions by light and channel; one mix over every light
overflowed Cycles' SVM stack there and rendered black (stop 38, found by bench_render).

argv: WORKDIR; prints a RESULT line (JSON) the test reads."""

import json
import sys
from pathlib import Path

import numpy as np

from tvbtf.common.directions import dome_subset
from tvbtf.package.io import write_package
from tvbtf.render.blender_render import (_assign, _bpy, _render, blender_output_to_stderr, build_scene,
                                         import_package, reset_blender)
from tvbtf.shading.layer import random_maps
from tvbtf.simulation.materials import make_material
from tvbtf.simulation.synth import synth_content

work = Path(sys.argv[-1])
work.mkdir(parents=True, exist_ok=True)
out = {}
with blender_output_to_stderr():
    d = dome_subset("small")
    content = synth_content(make_material("rust", 16, seed=1, ages=(0.0, 10.0)), (0.0, 10.0), d, d, 8)
    content.analytic = [random_maps(16, 16, np.random.default_rng(6)) for _ in content.steps]
    pkg = write_package(work / "layered8.tvbtf", content, overwrite=True)
    bpy = _bpy()
    scene = reset_blender("cycles", 4, (48, 48))
    objects = build_scene("sphere", fill=True)
    for k, (x, y) in enumerate(((3.0, 3.0), (-3.0, 3.0))):  # four lights in all
        light = bpy.data.objects.new(f"Extra{k}", bpy.data.lights.new(f"Extra{k}", "POINT"))
        light.data.energy = 300.0
        light.location = (x, y, 4.0)
        scene.collection.objects.link(light)
    mat = import_package(pkg, 8, 4, "cycles")
    for obj in objects:
        _assign(obj, mat)
    group = mat.node_tree.nodes["TV-BTF"]
    out["lights"] = int(group.node_tree["tvbtf_lights"])
    mat["tvbtf_age"] = 5.0
    for dither in (1.0, 0.0):
        for detail in (8.0, 0.0):
            group.inputs["Dither"].default_value = dither
            group.inputs["Detail"].default_value = detail
            pixels, _ = _render(scene, str(work / f"layered8_dither{dither:g}_detail{detail:g}.exr"))
            out[f"dither{dither:g}_detail{detail:g}"] = float(pixels[..., :3].mean())
print("RESULT " + json.dumps(out))
