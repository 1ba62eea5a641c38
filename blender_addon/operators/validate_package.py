"""Check a TV-BTF package with the same rules as the backend and report what it holds."""

import bpy
from bpy.props import BoolProperty, StringProperty

from ..tvbtf_format.container import open_source, read_manifest
from ..tvbtf_format.errors import TvbtfError


def summarize(path: str, verify: bool = True) -> str:
    """One line describing the package; raises TvbtfError with the reader's message."""
    source = open_source(path)
    try:
        m = read_manifest(source, verify=verify)
    finally:
        source.close()
    ages = ", ".join(f"{s.age:g}" for s in m.steps)
    return (f"{m.material_name}: {m.width}x{m.height} texels, {len(m.views)} views x {len(m.lights)} lights, "
            f"ages {ages} {m.time_unit}, up to {m.max_components()} components")


class TVBTF_OT_validate_package(bpy.types.Operator):
    """Validate a TV-BTF package (manifest, files, checksums) and report its contents"""

    bl_idname = "tvbtf.validate_package"
    bl_label = "Validate TV-BTF Package"
    bl_options = {"REGISTER"}

    filepath: StringProperty(name="Package", subtype="FILE_PATH", description="A .tvbtf zip or a package folder")
    verify_checksums: BoolProperty(name="Verify Checksums", default=True)

    def execute(self, context):
        try:
            text = summarize(bpy.path.abspath(self.filepath), self.verify_checksums)
        except TvbtfError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, text)
        return {"FINISHED"}

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}


classes = (TVBTF_OT_validate_package,)
