"""Material Properties > TV-BTF: what the package holds, Age and the measured steps, mapping,
interpolation, the light rig's state and warnings."""

import bpy

from .material import (AGE_PROPERTY, INTERPOLATION_ITEMS, INTERPOLATIONS, get_interpolation, get_real_world,
                       get_uv_map, set_interpolation, set_real_world, set_uv_map)


def _has_group(mat):
    return mat.node_tree is not None and "TV-BTF" in mat.node_tree.nodes


def _get_mode(mat):
    return INTERPOLATIONS.index(get_interpolation(mat)) if _has_group(mat) else 0


def _set_mode(mat, index):
    if _has_group(mat):
        set_interpolation(mat, INTERPOLATIONS[index])


# no state of their own: they read and write the material's nodes (saved with the file)
interpolation_property = bpy.props.EnumProperty(
    name="Interpolation", items=INTERPOLATION_ITEMS, get=_get_mode, set=_set_mode,
    description="How appearance is interpolated between the measured ages")
real_world_property = bpy.props.BoolProperty(
    name="Real-world Size", get=lambda m: _has_group(m) and get_real_world(m),
    set=lambda m, v: set_real_world(m, v) if _has_group(m) else None,
    description="Show the sample at its measured size on every object (from the object's UV area); "
                "off: one sample per UV unit")
uv_map_property = bpy.props.StringProperty(
    name="UV Map", get=lambda m: get_uv_map(m) if _has_group(m) else "",
    set=lambda m, v: set_uv_map(m, v) if _has_group(m) else None,
    description="UV map the material reads (empty: the active render UV map)")


class TVBTF_OT_set_measured_step(bpy.types.Operator):
    """Set the material's Age to one of the package's measured ages"""

    bl_idname = "tvbtf.set_measured_step"
    bl_label = "Measured Step"
    bl_options = {"REGISTER", "UNDO"}

    step: bpy.props.IntProperty(name="Step", min=0)

    @classmethod
    def poll(cls, context):
        mat = getattr(context, "material", None)
        return mat is not None and "tvbtf_info" in mat

    def execute(self, context):
        mat = context.material
        ages = list(mat["tvbtf_info"]["ages"])
        if self.step >= len(ages):
            self.report({"ERROR"}, f"{mat.name} has {len(ages)} measured steps, not {self.step + 1}")
            return {"CANCELLED"}
        mat[AGE_PROPERTY] = float(ages[self.step])
        mat.update_tag()
        return {"FINISHED"}


class TVBTF_MT_measured_step(bpy.types.Menu):
    bl_label = "Measured Step"

    def draw(self, context):
        mat = context.material
        info = mat["tvbtf_info"]
        for i, (age, label) in enumerate(zip(info["ages"], info["labels"])):
            op = self.layout.operator(TVBTF_OT_set_measured_step.bl_idname, text=f"{age:g} {info['unit']}  {label}")
            op.step = i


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
        if "tvbtf_problem" in mat:
            col.label(text=mat["tvbtf_problem"], icon="ERROR")
        row = col.row(align=True)
        row.prop(mat, f'["{AGE_PROPERTY}"]', text=f"Age ({info['unit']})")
        row.menu(TVBTF_MT_measured_step.__name__, text="", icon="TIME")
        group = mat.node_tree.nodes.get("TV-BTF")
        if group is not None and group.node_tree is not None:
            if "Rate" in group.inputs:
                col.prop(group.inputs["Rate"], "default_value", text="Aging Rate")
            col.prop(group.inputs["Strength"], "default_value", text="Strength")
            col.prop(group.inputs["Detail"], "default_value", text="Detail")
            col.prop(group.inputs["World"], "default_value", text="World Light")
            if "Dither" in group.inputs:  # a package with an analytic layer
                col.prop(group.inputs["Dither"], "default_value", text="Texel Dither")
            if "Warped" in group.inputs:
                row = col.row()
                row.prop(mat, "tvbtf_interpolation", expand=True)
                sub = col.row()
                sub.active = get_interpolation(mat) == "warped"
                sub.prop(group.inputs["Sharpness"], "default_value", text="Sharpness")
                if not info.get("time_warp", False):
                    col.label(text="This package has no time-warp maps: warped equals linear", icon="INFO")
        obj = context.object
        box = col.box()
        box.label(text="Mapping")
        if obj is not None and getattr(obj.data, "uv_layers", None) is not None:
            box.prop_search(mat, "tvbtf_uv_map", obj.data, "uv_layers", text="UV Map")
            if not obj.data.uv_layers:
                box.label(text=f"{obj.name} has no UV map: the material needs one (UV > Unwrap)", icon="ERROR")
        box.prop(mat, "tvbtf_real_world")
        if get_real_world(mat) and obj is not None and "tvbtf_tiles_per_uv" in obj:
            box.label(text=f"{obj.name}: {obj['tvbtf_tiles_per_uv']:.2f} samples of "
                           f"{max(info['size_mm'][:2]):g} mm per UV unit")
        box = col.box()
        box.label(text=f"{info['material']}  ({info['size_mm'][0]:g} x {info['size_mm'][1]:g} mm, "
                       f"{info['resolution'][0]} x {info['resolution'][1]} texels)")
        box.label(text=f"{info['components']} of {info['package_components']} components in the node path")
        for age, label in zip(info["ages"], info["labels"]):
            box.label(text=f"step: {age:g} {info['unit']}  {label}")
        lights = int(group.node_tree.get("tvbtf_lights", 0)) if group is not None and group.node_tree else 0
        col.label(text=f"Responds to {lights} of the scene's lights (limit {int(mat.get('tvbtf_max_lights', 4))})",
                  icon="LIGHT")
        for name in context.scene.get("tvbtf_conflicts", []):
            col.label(text=f"{name} has its own light linking: TV-BTF objects it reaches are lit twice",
                      icon="ERROR")
        col.operator("tvbtf.update_lights", icon="FILE_REFRESH")
        scene = context.scene
        if scene.render.engine == "CYCLES" and mat.get("tvbtf_cycles_path") == "OSL" and not scene.cycles.shading_system:
            col.label(text="Cycles path is OSL: enable Render > Open Shading Language", icon="ERROR")
        if scene.render.engine.startswith("BLENDER_EEVEE") and context.preferences.system.anisotropic_filter != "FILTER_0":
            col.label(text="EEVEE: Preferences > Viewport > Anisotropic Filtering Off reads the tables exactly",
                      icon="INFO")


classes = (TVBTF_OT_set_measured_step, TVBTF_MT_measured_step, TVBTF_PT_material)
PROPERTIES = (("tvbtf_interpolation", interpolation_property), ("tvbtf_real_world", real_world_property),
              ("tvbtf_uv_map", uv_map_property))


def register():
    for name, prop in PROPERTIES:
        setattr(bpy.types.Material, name, prop)
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
    for name, _ in reversed(PROPERTIES):
        delattr(bpy.types.Material, name)
