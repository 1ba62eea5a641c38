"""Bring every TV-BTF material up to date with the scene now (the add-on also does this by
itself after each change; this is the explicit button)."""

import bpy

from ..material import tvbtf_materials


class TVBTF_OT_update_lights(bpy.types.Operator):
    """Make TV-BTF materials respond to the scene's current lights and objects now"""

    bl_idname = "tvbtf.update_lights"
    bl_label = "Update Lights"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from ..sync import sync_scene

        done = sync_scene(context.scene)
        mats = tvbtf_materials()
        problems = [m for m in mats if "tvbtf_problem" in m]
        for mat in problems:  # a missing atlas image or file: say which, go on with the others
            self.report({"WARNING"}, mat["tvbtf_problem"])
        self.report({"INFO"}, f"{len(mats) - len(problems)} of {len(mats)} TV-BTF material(s) up to date "
                              f"({len(done['rebuilt'])} rebuilt)")
        return {"FINISHED"}


classes = (TVBTF_OT_update_lights,)
