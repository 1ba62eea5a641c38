"""File > Import > TV-BTF, and dropping one or more .tvbtf files onto the viewport."""

import os

import bpy
from bpy.props import BoolProperty, CollectionProperty, EnumProperty, IntProperty, StringProperty
from bpy_extras.io_utils import ImportHelper

from ..material import INTERPOLATION_ITEMS, create_material
from ..tvbtf_format.errors import TvbtfError


class TVBTF_OT_import_package(bpy.types.Operator, ImportHelper):
    """Import TV-BTF packages (.tvbtf zips or package folders) as materials with an Age control"""

    bl_idname = "tvbtf.import_package"
    bl_label = "Import TV-BTF"
    bl_options = {"REGISTER", "UNDO", "PRESET"}

    filename_ext = ".tvbtf"
    filter_glob: StringProperty(default="*.tvbtf;manifest.json", options={"HIDDEN"})
    directory: StringProperty(subtype="DIR_PATH", options={"HIDDEN", "SKIP_SAVE"})
    files: CollectionProperty(type=bpy.types.OperatorFileListElement, options={"HIDDEN", "SKIP_SAVE"})
    components: IntProperty(name="Real-time Components", default=4, min=1, max=64,
                            description="Components the node path evaluates per channel (more: closer to the "
                                        "package, slower; EEVEE compiles slowly above ~8)")
    max_lights: IntProperty(name="Lights", default=4, min=1, max=16,
                            description="How many of the scene's lights (strongest at the objects first) the "
                                        "material responds to")
    cycles_path: EnumProperty(
        name="Cycles Path", default="NODES",
        items=(("NODES", "Nodes", "Cycles and EEVEE both use the node group (no shadows from the BTF lights)"),
               ("OSL", "OSL", "Cycles uses the OSL shader: all lights up to 8, shadow rays; turns on Render > "
                              "Open Shading Language (CPU)")),
        description="How Cycles reconstructs the material")
    interpolation: EnumProperty(
        name="Interpolation", default="WARPED", items=INTERPOLATION_ITEMS,
        description="How appearance is interpolated between the measured ages")
    assign: BoolProperty(name="Assign to Selected", default=True,
                         description="Put the material on the selected mesh objects")
    mark_asset: BoolProperty(name="Mark as Asset", default=True,
                             description="Mark the material as an asset with a preview (Asset Browser > Current File)")

    def invoke(self, context, event):
        # a drop sets filepath: show the options, not the file browser (as glTF-Blender-IO does)
        return self.invoke_popup(context)

    def paths(self) -> list[str]:
        if self.files and self.directory and any(f.name for f in self.files):
            chosen = [os.path.join(self.directory, f.name) for f in self.files if f.name]
        else:
            chosen = [self.filepath]
        out = []
        for path in chosen:
            if path.endswith("manifest.json"):  # a package folder, picked by its manifest
                path = path[: -len("manifest.json")].rstrip("/\\")
            out.append(bpy.path.abspath(path))
        return out

    def execute(self, context):
        paths = self.paths()
        wm = context.window_manager
        wm.progress_begin(0, 100 * len(paths))
        made, failed = [], []
        try:
            for i, path in enumerate(paths):
                def progress(fraction, base=100 * i):
                    wm.progress_update(base + int(100 * fraction))
                try:
                    mat = create_material(path, self.components, self.max_lights, cycles_path=self.cycles_path,
                                          interpolation=self.interpolation.lower(), scene=context.scene,
                                          progress=progress, mark_asset=self.mark_asset)
                except TvbtfError as e:
                    failed.append(str(e))
                    continue
                made.append(mat)
        finally:
            wm.progress_end()
        if made and self.assign:
            for obj in context.selected_objects:
                if obj.type == "MESH":
                    if obj.data.materials:
                        obj.data.materials[0] = made[-1]
                    else:
                        obj.data.materials.append(made[-1])
        from ..sync import sync_scene

        if made:
            sync_scene(context.scene)  # light linking for the objects that now wear it
        no_uv = [o.name for o in context.selected_objects if o.type == "MESH" and not o.data.uv_layers]
        if made and self.assign and no_uv:
            self.report({"WARNING"}, f"{', '.join(no_uv)}: no UV map; the material reads UVs (UV > Unwrap)")
        for mat in made:
            self.report({"INFO"}, f"imported {mat.name}: {mat['tvbtf_info']['components']} components, "
                                  f"{len(mat['tvbtf_info']['ages'])} aging steps")
        if failed:
            for message in failed:
                self.report({"ERROR"}, message)
            return {"FINISHED"} if made else {"CANCELLED"}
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
