"""A TV-BTF material: the atlas image, the node group, the material and its Age control."""

from __future__ import annotations

import os

import bpy

from . import light_rig, node_builder
from .package_io import LoadedPackage, atlas_image

AGE_PROPERTY = "tvbtf_age"


def _age_driver(mat, group_node):
    socket = group_node.inputs["Age"]
    socket.driver_remove("default_value")
    fcurve = socket.driver_add("default_value")
    drv = fcurve.driver
    drv.type = "AVERAGE"  # no Python: evaluates in background renders and after reload
    var = drv.variables.new()
    var.type = "SINGLE_PROP"
    var.targets[0].id_type = "MATERIAL"
    var.targets[0].id = mat
    var.targets[0].data_path = f'["{AGE_PROPERTY}"]'


def rebuild_group(mat, scene=None):
    """(Re)build the material's node group for the scene's current lights."""
    scene = scene or bpy.context.scene
    image = bpy.data.images.get(mat["tvbtf_atlas"])
    if image is None:
        raise RuntimeError(f"the atlas image {mat['tvbtf_atlas']!r} of {mat.name!r} is missing")
    layout = _plain(mat["tvbtf_layout"])
    slots = light_rig.rig_lights(scene, int(mat.get("tvbtf_max_lights", 4)))
    group = node_builder.build_group(mat["tvbtf_group"], image, layout, slots)
    node = mat.node_tree.nodes.get("TV-BTF")
    node.node_tree = group
    output = mat.node_tree.nodes.get("TV-BTF output")
    if output is not None:  # a new group's sockets are new: link them again
        mat.node_tree.links.new(node.outputs["Emission"], output.inputs["Surface"])
    _age_driver(mat, node)
    return group


def _plain(value):
    """ID properties back to plain Python lists and dicts."""
    if hasattr(value, "to_dict"):
        value = value.to_dict()
    if hasattr(value, "to_list"):
        value = value.to_list()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def create_material(package_path: str, components: int = 4, max_lights: int = 4, name: str | None = None,
                    save_dir: str | None = None):
    """Load and validate a package and build its material; raises TvbtfError before touching the file."""
    pkg = LoadedPackage(package_path)  # validates; raises the reader's message
    try:
        m = pkg.manifest
        name = name or m.material_name
        if save_dir is None and bpy.data.filepath:
            save_dir = os.path.join(os.path.dirname(bpy.data.filepath), "textures")
        image, layout = atlas_image(pkg, f"TV-BTF atlas {name}", components, save_dir)
    finally:
        pkg.close()
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    tree = mat.node_tree
    tree.nodes.clear()
    out = tree.nodes.new("ShaderNodeOutputMaterial")
    out.name = "TV-BTF output"
    group_node = tree.nodes.new("ShaderNodeGroup")
    group_node.name = group_node.label = "TV-BTF"
    mat["tvbtf_package"] = bpy.path.relpath(package_path) if bpy.data.filepath else package_path
    mat["tvbtf_atlas"] = image.name
    mat["tvbtf_group"] = f"{node_builder.GROUP_PREFIX}{name}"
    mat["tvbtf_layout"] = layout
    mat["tvbtf_max_lights"] = max_lights
    mat["tvbtf_info"] = {
        "material": m.material_name, "unit": m.time_unit, "ages": [s.age for s in m.steps],
        "labels": [s.label for s in m.steps], "components": layout["components"],
        "package_components": m.max_components(), "size_mm": list(m.size_mm), "resolution": list(m.resolution)}
    mat[AGE_PROPERTY] = float(m.steps[0].age)
    ui = mat.id_properties_ui(AGE_PROPERTY)
    ages = [s.age for s in m.steps]
    ui.update(min=min(ages), max=max(ages), soft_min=min(ages), soft_max=max(ages),
              description=f"Age of the material in {m.time_unit} (measured: "
                          + ", ".join(f"{a:g}" for a in ages) + ")")
    rebuild_group(mat)
    group_node.location = (-300, 0)
    out.location = (0, 0)
    return mat


def tvbtf_materials():
    return [m for m in bpy.data.materials if "tvbtf_group" in m]
