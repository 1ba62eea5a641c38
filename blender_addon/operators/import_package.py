"""File > Import > TV-BTF, and dropping a .tvbtf onto the viewport."""

import bpy
from bpy.props import BoolProperty, EnumProperty, IntProperty, StringProperty
from bpy_extras.io_utils import ImportHelper

from ..material import INTERPOLATION_ITEMS, create_material
from ..tvbtf_format.errors import TvbtfError


class TVBTF_OT_import_package(bpy.types.Operator, ImportHelper):
    """Import a TV-BTF package (.tvbtf zip or package folder) as a material with an Age control"""

    bl_idname = "tvbtf.import_package"
    bl_label = "Import TV-BTF"
    bl_options = {"REGISTER", "UNDO", "PRESET"}

    filename_ext = ".tvbtf"
    filter_glob: StringProperty(default="*.tvbtf;manifest.json", options={"HIDDEN"})
    directory: StringProperty(subtype="DIR_PATH", options={"HIDDEN", "SKIP_SAVE"})
    components: IntProperty(name="Real-time Components", default=4, min=1, max=64,
                            description="Components the node path evaluates per channel (more: closer to the "
                                        "package, slower; EEVEE compiles slowly above ~8)")
    max_lights: IntProperty(name="Lights", default=4, min=1, max=16,
                            description="How many of the scene's lights (brightest first) the material responds to")
    cycles_path: EnumProperty(
        name="Cycles Path", default="NODES",
        items=(("NODES", "Nodes", "Cycles and EEVEE both use the node group (no shadows from the BTF lights)"),
               ("OSL", "OSL", "Cycles uses the OSL shader: all lights up to 8, shadow rays; needs Render > "
                              "Open Shading Language (CPU)")),
        description="How Cycles reconstructs the material")
    interpolation: EnumProperty(
        name="Interpolation", default="WARPED", items=INTERPOLATION_ITEMS,
        description="How appearance is interpolated between the measured ages")
    assign: BoolProperty(name="Assign to Selected", default=True,
                         description="Put the material on the selected mesh objects")

    def execute(self, context):
        path = self.filepath
        if path.endswith("manifest.json"):  # a package folder, picked by its manifest
            path = path[: -len("manifest.json")].rstrip("/\\")
        try:
            mat = create_material(bpy.path.abspath(path), self.components, self.max_lights,
                                  cycles_path=self.cycles_path, interpolation=self.interpolation.lower())
        except TvbtfError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        if self.assign:
            for obj in context.selected_objects:
                if obj.type == "MESH":
                    if obj.data.materials:
                        obj.data.materials[0] = mat
                    else:
                        obj.data.materials.append(mat)
        from ..material import link_receivers

        link_receivers(context.scene)
        self.report({"INFO"}, f"imported {mat.name}: {mat['tvbtf_info']['components']} components, "
                              f"{len(mat['tvbtf_info']['ages'])} aging steps")
        return {"FINISHED"}


class TVBTF_FH_package(bpy.types.FileHandler):
    bl_idname = "TVBTF_FH_package"
    bl_label = "TV-BTF package"
    bl_import_operator = "tvbtf.import_package"
    bl_file_extensions = ".tvbtf"

    @classmethod
    def poll_drop(cls, context):
        return context.area is not None and context.area.type == "VIEW_3D"


def menu_import(self, context):
    self.layout.operator(TVBTF_OT_import_package.bl_idname, text="TV-BTF (.tvbtf)")


classes = (TVBTF_OT_import_package, TVBTF_FH_package)
