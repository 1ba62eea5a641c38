"""Run with the bpy module and PYTHONPATH=backend: a layered package of 8 components under a
4-light rig, rendered between two steps with Dither on and off, and at Detail 0. The node
group mixes each step's residual emissions by light and channel; one mix over every light
overflowed Cycles' SVM stack there and rendered black (stop 38, found by bench_render).

argv: WORKDIR; prints a RESULT line (JSON) the test reads."""

import json
import sys
from pathlib import Path

from layered_scene import layered_sphere
from tvbtf.render.blender_render import _render, blender_output_to_stderr

work = Path(sys.argv[-1])
work.mkdir(parents=True, exist_ok=True)
out = {}
with blender_output_to_stderr():
    _, scene, _, mat = layered_sphere(work, "layered8.tvbtf", 4, extra_lights=((3.0, 3.0), (-3.0, 3.0)))  # four in all
    group = mat.node_tree.nodes["TV-BTF"]
    out["lights"] = int(group.node_tree["tvbtf_lights"])
    for dither in (1.0, 0.0):
        for detail in (8.0, 0.0):
            group.inputs["Dither"].default_value = dither
            group.inputs["Detail"].default_value = detail
            pixels, _ = _render(scene, str(work / f"layered8_dither{dither:g}_detail{detail:g}.exr"))
            out[f"dither{dither:g}_detail{detail:g}"] = float(pixels[..., :3].mean())
print("RESULT " + json.dumps(out))
