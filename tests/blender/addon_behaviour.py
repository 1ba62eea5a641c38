"""Run with the bpy module: what an artist does with the add-on, reported as one JSON line.

argv: GOOD_PACKAGE BAD_PACKAGE WORKDIR
"""

import json
import os
import sys
from pathlib import Path

import bpy

from tvbtf.render.blender_render import _render, build_scene, reset_blender

good, bad, work = sys.argv[-3:]
work = Path(work)
out = {}
scene = reset_blender("cycles", 1, (48, 48))
sphere = build_scene("sphere")[0]
sphere.select_set(True)
bpy.context.view_layer.objects.active = sphere
before = (len(bpy.data.materials), len(bpy.data.images), len(bpy.data.node_groups), len(bpy.data.objects))
try:
    res = bpy.ops.tvbtf.import_package(filepath=bad)
    out["bad"] = sorted(res)
except RuntimeError as e:  # operators that report ERROR raise in background mode
    out["bad"] = ["CANCELLED"]
    out["bad_message"] = str(e)
out["untouched"] = before == (len(bpy.data.materials), len(bpy.data.images), len(bpy.data.node_groups),
                              len(bpy.data.objects))

out["good"] = sorted(bpy.ops.tvbtf.import_package(filepath=good, components=3))
mat = sphere.data.materials[0]
out["material"] = mat.name
ui = mat.id_properties_ui("tvbtf_age").as_dict()
out["age_ui"] = {k: ui.get(k) for k in ("min", "max", "description")}
group = mat.node_tree.nodes["TV-BTF"]
out["group_age_range"] = [group.node_tree.interface.items_tree["Age"].min_value,
                          group.node_tree.interface.items_tree["Age"].max_value]
out["lights_before"] = int(group.node_tree["tvbtf_lights"])


def image_lookups(tree) -> int:
    """Image Texture nodes a shading point evaluates: the tree's own plus those of every group
    node's tree, counted per instance."""
    return sum(1 if n.bl_idname == "ShaderNodeTexImage" else image_lookups(n.node_tree)
               if n.bl_idname == "ShaderNodeGroup" and n.node_tree else 0 for n in tree.nodes)


out["lookups_recorded"] = int(group.node_tree["tvbtf_lookups"])
out["lookups_counted"] = image_lookups(group.node_tree)

# keyframed Age drives the node input
mat["tvbtf_age"] = 0.0
mat.keyframe_insert('["tvbtf_age"]', frame=1)
mat["tvbtf_age"] = 40.0
mat.keyframe_insert('["tvbtf_age"]', frame=11)
scene.frame_set(6)
out["age_at_frame_6"] = group.inputs["Age"].default_value

# the interpolation control reads and writes the group's Warped input; settings survive a rebuild
out["interpolation_imported"] = mat.tvbtf_interpolation
mat.tvbtf_interpolation = "LINEAR"
out["warped_input_linear"] = group.inputs["Warped"].default_value
group.inputs["Sharpness"].default_value = 3.0
group.inputs["Strength"].default_value = 0.75
osl_like = [d.driver.variables[0].targets[0].data_path for d in (mat.node_tree.animation_data.drivers
                                                                  if mat.node_tree.animation_data else [])]
out["osl_driven"] = osl_like

# a light added later is picked up by Update Lights
fill = bpy.data.objects.new("Fill", bpy.data.lights.new("Fill", "SPOT"))
fill.location = (-3, -3, 4)
scene.collection.objects.link(fill)
out["update"] = sorted(bpy.ops.tvbtf.update_lights())
out["lights_after"] = int(mat.node_tree.nodes["TV-BTF"].node_tree["tvbtf_lights"])
group = mat.node_tree.nodes["TV-BTF"]
out["kept_after_update"] = [mat.tvbtf_interpolation, group.inputs["Sharpness"].default_value,
                            group.inputs["Strength"].default_value]
mat.tvbtf_interpolation = "WARPED"
group.inputs["Strength"].default_value = 1.0

# save, reload, render the same pixels
first, _ = _render(scene, str(work / "before_save.exr"))
blend = work / "scene.blend"
bpy.ops.wm.save_as_mainfile(filepath=str(blend))
out["atlas_path"] = mat["tvbtf_atlas"].filepath
bpy.ops.wm.open_mainfile(filepath=str(blend))
scene = bpy.context.scene
second, _ = _render(scene, str(work / "after_reload.exr"))
out["reload_max_abs_diff"] = float(abs(first - second).max())
out["reload_mean"] = float(first.mean())
out["interpolation_after_reload"] = bpy.data.materials[out["material"]].tvbtf_interpolation

# a missing atlas (the image deleted by hand): Update Lights warns and carries on, nothing crashes
mat = bpy.data.materials[out["material"]]
bpy.data.images.remove(mat["tvbtf_atlas"])
out["update_missing_atlas"] = sorted(bpy.ops.tvbtf.update_lights())
out["missing_atlas_problem"] = mat.get("tvbtf_problem", "")
print("RESULT " + json.dumps(out))
