"""Run with the bpy module and PYTHONPATH=backend: a layered material whose group predates the
residual's picked parts (its tvbtf_parts hold the three interpolating channels only, as in a
file saved before stop 39) is rebuilt (what Update Lights does when the rig changes): the
rebuilt group reuses the old channel parts, gains the picked ones, and renders as a rebuild of
a current group does.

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
    bpy, scene, objects, mat = layered_sphere(work, "layered.tvbtf", 2)
    # the extension's modules, as import_package loaded them
    package = next(m for m in sys.modules if m.endswith(".node_builder")).rsplit(".", 1)[0]
    node_builder, material, light_rig = (sys.modules[f"{package}.{m}"] for m in ("node_builder", "material", "light_rig"))
    slots = light_rig.rig_slots(scene, light_rig.rank_lights(scene, objects), 2)
    old = mat["tvbtf_group"]
    interpolating = node_builder.parts_of(old)[:3]
    pointers = old["tvbtf_parts"]
    for key in [k for k in pointers.keys() if int(k.split(":")[0]) >= 3]:
        del pointers[key]
    out["old_part_lists"] = len(node_builder.parts_of(old))
    old_name = old.name
    rebuilt = material.rebuild_group(mat, slots)
    parts = node_builder.parts_of(rebuilt)
    out["rebuilt_part_lists"] = len(parts)
    out["interpolating_parts_reused"] = parts[:3] == interpolating
    out["picked_parts_new"] = all(" picked" in p.name and p not in interpolating[ch] for ch, ps in enumerate(parts[3:]) for p in ps)
    out["old_group_removed"] = old_name not in bpy.data.node_groups
    pixels, _ = _render(scene, str(work / "from_old.exr"))
    out["mean_from_old"] = float(pixels[..., :3].mean())
    material.rebuild_group(mat, slots)  # a rebuild of a current group
    pixels, _ = _render(scene, str(work / "from_current.exr"))
    out["mean_from_current"] = float(pixels[..., :3].mean())
print("RESULT " + json.dumps(out))
