"""Rebuild every TV-BTF material's node group for the scene's current lights."""

import bpy

from ..material import rebuild_group, tvbtf_materials


class TVBTF_OT_update_lights(bpy.types.Operator):
    """Make TV-BTF materials respond to the scene's current lights (after adding or removing lights)"""

    bl_idname = "tvbtf.update_lights"
    bl_label = "Update Lights"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        mats = tvbtf_materials()
        updated = 0
        for mat in mats:
            try:
                rebuild_group(mat, context.scene)
                updated += 1
            except RuntimeError as e:  # a missing atlas image or file: say which, go on with the others
                self.report({"WARNING"}, str(e))
        self.report({"INFO"}, f"updated {updated} of {len(mats)} TV-BTF material(s)")
        return {"FINISHED"}


classes = (TVBTF_OT_update_lights,)
