"""Material Properties > TV-BTF: what the package holds, the Age slider, Update Lights."""

import bpy

from .material import AGE_PROPERTY, INTERPOLATION_ITEMS, INTERPOLATIONS, get_interpolation, set_interpolation


def _get_mode(mat):
    return INTERPOLATIONS.index(get_interpolation(mat)) if "TV-BTF" in mat.node_tree.nodes else 0


def _set_mode(mat, index):
    if "TV-BTF" in mat.node_tree.nodes:
        set_interpolation(mat, INTERPOLATIONS[index])


# no state of its own: it reads and writes the group node's Warped input (saved with the file)
interpolation_property = bpy.props.EnumProperty(
    name="Interpolation",
    items=INTERPOLATION_ITEMS,
    get=_get_mode, set=_set_mode,
    description="How appearance is interpolated between the measured ages")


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
            if "Rate" in group.inputs:
                col.prop(group.inputs["Rate"], "default_value", text="Aging Rate")
            col.prop(group.inputs["Strength"], "default_value", text="Strength")
            col.prop(group.inputs["Detail"], "default_value", text="Detail")
            col.prop(group.inputs["World"], "default_value", text="World Light")
            if "Warped" in group.inputs:
                row = col.row()
                row.prop(mat, "tvbtf_interpolation", expand=True)
                sub = col.row()
                sub.active = get_interpolation(mat) == "warped"
                sub.prop(group.inputs["Sharpness"], "default_value", text="Sharpness")
                if not info.get("time_warp", False):
                    col.label(text="This package has no time-warp maps: warped equals linear", icon="INFO")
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
    bpy.types.Material.tvbtf_interpolation = interpolation_property
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
    del bpy.types.Material.tvbtf_interpolation
