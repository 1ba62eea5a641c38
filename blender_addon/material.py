"""A TV-BTF material: the atlas image, the node group, the OSL script, the material and its
Age control.

The material has two outputs: for EEVEE always the node group; for Cycles the node group
(path "NODES") or the OSL shader (path "OSL": every baked component, shadow rays; needs
Cycles' Open Shading Language option, which the render command sets).
"""

from __future__ import annotations

import os

import bpy

from . import light_rig, node_builder
from .package_io import LoadedPackage, atlas_image

AGE_PROPERTY = "tvbtf_age"
OSL_FILE = os.path.join(os.path.dirname(__file__), "shader_nodes", "tvbtf_btf.osl")
OSL_TEXT = "tvbtf_btf.osl"
OSL_LIGHTS = 8  # light slots in the OSL shader
CONTROLS = ("Rate", "Strength", "Detail", "World", "Warped", "Sharpness")  # group inputs the artist sets (Age: a driver)
INTERPOLATIONS = ("linear", "warped")
# the same choice as a Blender enum (the import option and the panel's control)
INTERPOLATION_ITEMS = (
    ("LINEAR", "Linear", "Every texel fades between the measured ages at the same pace"),
    ("WARPED", "Warped", "Each texel changes at its own onset (the package's time-warp maps: rust spreads, "
                         "scratches appear); the same as linear for a package without them"))


def set_interpolation(mat, mode: str, sharpness: float | None = None):
    """Linear or warped interpolation between the measured ages (and the warped ramps'
    sharpness) on a TV-BTF material: the group node's inputs, which drive the OSL shader's."""
    if mode not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {', '.join(INTERPOLATIONS)}, not {mode!r}")
    node = mat.node_tree.nodes["TV-BTF"]
    node.inputs["Warped"].default_value = float(mode == "warped")
    if sharpness is not None:
        if not sharpness > 0:
            raise ValueError(f"sharpness must be positive, not {sharpness}")
        node.inputs["Sharpness"].default_value = float(sharpness)


def get_interpolation(mat) -> str:
    return "warped" if mat.node_tree.nodes["TV-BTF"].inputs["Warped"].default_value >= 0.5 else "linear"


def _drive_from_age(mat, socket, path=f'["{AGE_PROPERTY}"]'):
    socket.driver_remove("default_value")
    fcurve = socket.driver_add("default_value")
    drv = fcurve.driver
    drv.type = "AVERAGE"  # no Python: evaluates in background renders and after reload
    var = drv.variables.new()
    var.type = "SINGLE_PROP"
    var.targets[0].id_type = "MATERIAL"
    var.targets[0].id = mat
    var.targets[0].data_path = path


def osl_text():
    """The extension's own OSL source as a text datablock (never code from a package)."""
    text = bpy.data.texts.get(OSL_TEXT)
    if text is None:
        text = bpy.data.texts.new(OSL_TEXT)
    with open(OSL_FILE, encoding="utf-8") as f:
        source = f.read()
    if text.as_string() != source:
        text.clear()
        text.write(source)
    return text


def _wire_osl(mat, slots):
    """Connect the Script node to the frame, the age and the light slots."""
    tree = mat.node_tree
    script = tree.nodes.get("TV-BTF OSL")
    if script is None:
        return
    nodes, links = tree.nodes, tree.links
    for node in list(nodes):  # helper nodes of an earlier wiring
        if node.get("tvbtf_osl_helper"):
            nodes.remove(node)

    def helper(kind, **props):
        n = nodes.new(kind)
        n["tvbtf_osl_helper"] = True
        n.location = (-700, -200 - 60 * len([x for x in nodes if x.get("tvbtf_osl_helper")]))
        for k, v in props.items():
            setattr(n, k, v)
        return n

    if "Atlas" not in script.inputs:
        raise RuntimeError("the OSL script has no sockets: Cycles could not compile it (is oslquery available?)")
    image = bpy.data.images[mat["tvbtf_atlas"]]
    script.inputs["Atlas"].default_value = bpy.path.abspath(image.filepath)
    links.new(helper("ShaderNodeTexCoord").outputs["UV"], script.inputs["UV"])
    links.new(helper("ShaderNodeTangent", direction_type="UV_MAP").outputs["Tangent"], script.inputs["Tangent"])
    geo = helper("ShaderNodeNewGeometry")
    links.new(geo.outputs["Incoming"], script.inputs["Incoming"])
    for k, slot in enumerate(slots[:OSL_LIGHTS], start=1):
        links.new(helper("ShaderNodeTexCoord", object=slot.position).outputs["Object"], script.inputs[f"Light{k}"])
        sub = helper("ShaderNodeVectorMath", operation="SUBTRACT")
        links.new(geo.outputs["Position"], sub.inputs[0])
        links.new(helper("ShaderNodeTexCoord", object=slot.intensity).outputs["Object"], sub.inputs[1])
        links.new(sub.outputs[0], script.inputs[f"Intensity{k}"])
    for k in range(len(slots) + 1, OSL_LIGHTS + 1):
        script.inputs[f"Intensity{k}"].default_value = (0.0, 0.0, 0.0, 1.0)
    _drive_from_age(mat, script.inputs["Age"])
    for name in CONTROLS:  # one set of controls: the node group's
        _drive_from_age(mat, script.inputs[name], f'node_tree.nodes["TV-BTF"].inputs["{name}"].default_value')


def rebuild_group(mat, scene=None):
    """(Re)build the material's node group, and the OSL wiring, for the scene's current lights."""
    scene = scene or bpy.context.scene
    image = bpy.data.images.get(mat["tvbtf_atlas"])
    if image is None:
        raise RuntimeError(f"the atlas image {mat['tvbtf_atlas']!r} of {mat.name!r} is missing")
    if not image.has_data and not os.path.exists(bpy.path.abspath(image.filepath)):
        raise RuntimeError(f"the atlas file {image.filepath!r} of {mat.name!r} is missing: import the package again")
    layout = _plain(mat["tvbtf_layout"])
    max_lights = int(mat.get("tvbtf_max_lights", 4))
    if mat.get("tvbtf_cycles_path") == "OSL":
        max_lights = min(max_lights, OSL_LIGHTS)  # both engines handle the same lights
    slots = light_rig.rig_lights(scene, max_lights)
    node = mat.node_tree.nodes.get("TV-BTF")
    # the artist's settings on the group node survive a rebuild (Update Lights)
    kept = {name: node.inputs[name].default_value for name in CONTROLS
            if node.node_tree is not None and name in node.inputs}
    group = node_builder.build_group(mat["tvbtf_group"], image, layout, slots)
    node.node_tree = group
    for name, value in kept.items():
        node.inputs[name].default_value = value
    output = mat.node_tree.nodes.get("TV-BTF output")
    if output is not None:  # a new group's sockets are new: link them again
        mat.node_tree.links.new(node.outputs["Emission"], output.inputs["Surface"])
    _drive_from_age(mat, node.inputs["Age"])
    _wire_osl(mat, slots)
    link_receivers(scene, slots)
    return group


def link_receivers(scene, slots=None):
    """Exclude the rigged lights from every object that wears a TV-BTF material (light
    linking), so that the material's Diffuse world term does not count them again."""
    if slots is None:
        slots = light_rig.current_slots(scene)
    mats = set(tvbtf_materials())
    users = [o for o in scene.objects if o.type == "MESH" and any(s.material in mats for s in o.material_slots)]
    light_rig.link_lights(slots, users)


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
                    save_dir: str | None = None, cycles_path: str = "NODES", interpolation: str | None = None):
    """Load and validate a package and build its material; raises TvbtfError before touching the file.

    components: how many the atlas holds (the node path and the OSL shader use them all;
    the node group's Detail input lowers the node path's count); cycles_path: "NODES" or "OSL";
    interpolation: "linear" or "warped" (default: warped where the package has time-warp maps)."""
    if cycles_path not in ("NODES", "OSL"):
        raise ValueError(f"cycles_path must be NODES or OSL, not {cycles_path!r}")
    if interpolation is not None and interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {', '.join(INTERPOLATIONS)}, not {interpolation!r}")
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
    # The Emission closure stands for reflected light, not a light source: Cycles' default
    # (Auto) would add every triangle to the light tree and sample it from other surfaces.
    mat.cycles.emission_sampling = "NONE"
    tree = mat.node_tree
    tree.nodes.clear()
    out = tree.nodes.new("ShaderNodeOutputMaterial")
    out.name = "TV-BTF output"
    group_node = tree.nodes.new("ShaderNodeGroup")
    group_node.name = group_node.label = "TV-BTF"
    if cycles_path == "OSL":
        out.target = "EEVEE"
        osl_out = tree.nodes.new("ShaderNodeOutputMaterial")
        osl_out.name = "TV-BTF OSL output"
        osl_out.target = "CYCLES"
        osl_out.location = (0, -300)
        script = tree.nodes.new("ShaderNodeScript")
        script.name = script.label = "TV-BTF OSL"
        script.mode = "INTERNAL"
        script.script = osl_text()
        script.location = (-300, -300)
        if "Emission" in script.outputs:
            tree.links.new(script.outputs["Emission"], osl_out.inputs["Surface"])
    mat["tvbtf_package"] = bpy.path.relpath(package_path) if bpy.data.filepath else package_path
    mat["tvbtf_atlas"] = image.name
    mat["tvbtf_group"] = f"{node_builder.GROUP_PREFIX}{name}"
    mat["tvbtf_layout"] = layout
    mat["tvbtf_max_lights"] = max_lights
    mat["tvbtf_cycles_path"] = cycles_path
    mat["tvbtf_info"] = {
        "material": m.material_name, "unit": m.time_unit, "ages": [s.age for s in m.steps],
        "labels": [s.label for s in m.steps], "components": layout["components"],
        "package_components": m.max_components(), "size_mm": list(m.size_mm), "resolution": list(m.resolution),
        "time_warp": bool(layout["time_warp"])}
    mat[AGE_PROPERTY] = float(m.steps[0].age)
    ui = mat.id_properties_ui(AGE_PROPERTY)
    ages = [s.age for s in m.steps]
    ui.update(min=min(ages), max=max(ages), soft_min=min(ages), soft_max=max(ages),
              description=f"Age of the material in {m.time_unit} (measured: "
                          + ", ".join(f"{a:g}" for a in ages) + ")")
    rebuild_group(mat)
    if interpolation is not None:
        set_interpolation(mat, interpolation)
    group_node.location = (-300, 0)
    out.location = (0, 0)
    return mat


def tvbtf_materials():
    return [m for m in bpy.data.materials if "tvbtf_group" in m]
