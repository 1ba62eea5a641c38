"""Material Properties > TV-BTF: what the package holds, the Age slider, Update Lights."""

import bpy

from .material import AGE_PROPERTY


class TVBTF_PT_material(bpy.types.Panel):
    bl_label = "TV-BTF"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "material"

    @classmethod
    def poll(cls, context):
        return context.material is not None and "tvbtf_group" in context.material

    def draw(self, context):
        mat = context.material
        info = mat["tvbtf_info"]
        col = self.layout.column()
        col.prop(mat, f'["{AGE_PROPERTY}"]', text=f"Age ({info['unit']})")
        group = mat.node_tree.nodes.get("TV-BTF")
        if group is not None:
            col.prop(group.inputs["Strength"], "default_value", text="Strength")
            col.prop(group.inputs["Detail"], "default_value", text="Detail")
            col.prop(group.inputs["World"], "default_value", text="World Light")
        box = col.box()
        box.label(text=f"{info['material']}  ({info['size_mm'][0]:g} x {info['size_mm'][1]:g} mm, "
                       f"{info['resolution'][0]} x {info['resolution'][1]} texels)")
        box.label(text=f"{info['components']} of {info['package_components']} components in the node path")
        for age, label in zip(info["ages"], info["labels"]):
            box.label(text=f"step: {age:g} {info['unit']}  {label}")
        col.operator("tvbtf.update_lights", icon="LIGHT")
        scene = context.scene
        if scene.render.engine == "CYCLES" and mat.get("tvbtf_cycles_path") == "OSL" and not scene.cycles.shading_system:
            col.label(text="Cycles path is OSL: enable Render > Open Shading Language", icon="ERROR")
        if scene.render.engine.startswith("BLENDER_EEVEE") and context.preferences.system.anisotropic_filter != "FILTER_0":
            col.label(text="EEVEE: Preferences > Viewport > Anisotropic Filtering Off reads the tables exactly",
                      icon="INFO")


classes = (TVBTF_PT_material,)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
