"""A TV-BTF material: the atlas image, the node group, the OSL script, the material and its
Age control.

The material has two outputs: for EEVEE always the node group; for Cycles the node group
(path "NODES") or the OSL shader (path "OSL": every baked component, shadow rays; needs
Cycles' Open Shading Language option, which the import turns on).

Everything a material uses is its own and found through ID pointers on it ("tvbtf_group",
"tvbtf_atlas"), never by name, so two imports never touch each other's data.
"""

from __future__ import annotations

import hashlib
import os
import tempfile

import bpy

from . import node_builder
from .package_io import LoadedPackage, atlas_image, atlas_pixels, write_atomic

AGE_PROPERTY = "tvbtf_age"
TILES_PER_UV = "tvbtf_tiles_per_uv"  # object property: sample tiles per UV unit (real-world size)
OSL_FILE = os.path.join(os.path.dirname(__file__), "shader_nodes", "tvbtf_btf.osl")
OSL_TEXT = "tvbtf_btf.osl"
OSL_LIGHTS = 8  # light slots in the OSL shader
CONTROLS = ("Rate", "Strength", "Detail", "World", "Warped", "Sharpness")  # group inputs the artist sets (Age: a driver)
SETTINGS = CONTROLS + ("Dither",)  # kept over a rebuild; Dither only the group's layer reads (no OSL input)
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


def group_of(mat):
    """The material's own node group (an ID pointer; files from before 0.2 stored its name)."""
    ref = mat.get("tvbtf_group")
    if isinstance(ref, str):
        return bpy.data.node_groups.get(ref)
    return ref


def atlas_of(mat):
    """The material's own atlas image (an ID pointer; older files stored its name)."""
    ref = mat.get("tvbtf_atlas")
    if isinstance(ref, str):
        return bpy.data.images.get(ref)
    return ref


def slot_count(mat, available: int) -> int:
    """How many light slots the material evaluates when the scene has `available` lights."""
    wanted = int(mat.get("tvbtf_max_lights", 4))
    if mat.get("tvbtf_cycles_path") == "OSL":
        wanted = min(wanted, OSL_LIGHTS)  # both engines handle the same lights
    return min(wanted, available)


def _slot_objects(slots) -> dict:
    return {**{f"{k}p": s.position for k, s in enumerate(slots)}, **{f"{k}i": s.intensity for k, s in enumerate(slots)}}


def uses_slots(holder, slots) -> bool:
    """Whether a group (or an OSL wiring's material) was built for exactly these slot Empties."""
    recorded = holder.get("tvbtf_slot_objects")
    if recorded is None:
        return not slots and holder.get("tvbtf_lights", 0) == 0
    recorded = dict(recorded.items())
    return recorded == _slot_objects(slots)


_OSL_CACHE: dict = {}  # (image session uid, packed size) -> cache file of that atlas


def osl_atlas_path(image) -> str:
    """An absolute path of a file that holds the atlas, for the OSL shader (which reads files,
    not Blender images): the image's own file where it exists, else a cache file written from
    the packed data (content-addressed in the extension's user folder, so any machine that
    opens the .blend recreates it)."""
    if image.packed_file is None:
        return bpy.path.abspath(image.filepath)
    key = (image.session_uid, image.packed_file.size)
    known = _OSL_CACHE.get(key)
    if known is not None and os.path.exists(known):  # sync runs this often: hash the atlas once
        return known
    data = image.packed_file.data
    digest = hashlib.sha256(data).hexdigest()[:16]
    try:
        folder = bpy.utils.extension_path_user(__package__, path="atlas-cache", create=True)
    except (ValueError, RuntimeError):  # not running as an extension (a plain add-on)
        folder = os.path.join(tempfile.gettempdir(), "tvbtf-atlas-cache")
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, f"{digest}.exr")
    if not os.path.exists(path):
        write_atomic(path, data)
    _OSL_CACHE[key] = path
    return path


def resolve_osl_atlas(mat):
    """Point the OSL Script node at a file that holds the material's atlas (on import, load
    and before a render: paths are never stored absolute in a way that breaks on a move)."""
    script = mat.node_tree.nodes.get("TV-BTF OSL") if mat.node_tree else None
    image = atlas_of(mat)
    if script is None or image is None or "Atlas" not in script.inputs:
        return
    path = osl_atlas_path(image)
    if script.inputs["Atlas"].default_value != path:
        script.inputs["Atlas"].default_value = path


def _wire_osl(mat, slots):
    """Connect the Script node to the mapping, the age and the light slots."""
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
    resolve_osl_atlas(mat)
    links.new(tree.nodes["TV-BTF mapped UV"].outputs[0], script.inputs["UV"])
    links.new(tree.nodes["TV-BTF tangent"].outputs["Tangent"], script.inputs["Tangent"])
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
    # a layered package: the Script node renders the residual under the rig, and the node
    # group's Principled layer (its Layer output) is added to it, lit by every light and the world
    group_node = tree.nodes.get("TV-BTF")
    layered = group_node is not None and "Layer" in group_node.outputs
    if "Layered" in script.inputs:  # a Script node saved before the input existed had no layered package
        script.inputs["Layered"].default_value = int(layered)
    surface = script.outputs["Emission"]
    if layered:
        add = helper("ShaderNodeAddShader")
        links.new(surface, add.inputs[0])
        links.new(group_node.outputs["Layer"], add.inputs[1])
        surface = add.outputs[0]
    osl_out = tree.nodes.get("TV-BTF OSL output")
    if osl_out is not None:
        links.new(surface, osl_out.inputs["Surface"])
    _drive_from_age(mat, script.inputs["Age"])
    for name in CONTROLS:  # one set of controls: the node group's
        _drive_from_age(mat, script.inputs[name], f'node_tree.nodes["TV-BTF"].inputs["{name}"].default_value')
    mat["tvbtf_slot_objects"] = _slot_objects(slots[:OSL_LIGHTS])
    mat["tvbtf_lights"] = len(slots[:OSL_LIGHTS])


def rebuild_group(mat, slots):
    """(Re)build the material's own node group, and its OSL wiring, for these light slots
    (light_rig.LightSlot). Nothing another material uses is touched: the old group and its
    channel parts are found through this material's pointers and removed once replaced; the
    parts are reused when the atlas and its layout are unchanged."""
    image = atlas_of(mat)
    if image is None:
        raise RuntimeError(f"the atlas image of {mat.name!r} is missing")
    if not image.has_data and image.packed_file is None and not os.path.exists(bpy.path.abspath(image.filepath)):
        raise RuntimeError(f"the atlas file {image.filepath!r} of {mat.name!r} is missing: import the package again")
    layout = _plain(mat["tvbtf_layout"])
    node = mat.node_tree.nodes.get("TV-BTF")
    old = group_of(mat)
    parts = None
    if old is not None and old.get("tvbtf_atlas") == image and "tvbtf_parts" in old:
        parts = node_builder.parts_of(old)
    # the artist's settings on the group node survive a rebuild (Update Lights)
    kept = {name: node.inputs[name].default_value for name in SETTINGS
            if node.node_tree is not None and name in node.inputs}
    group = node_builder.build_group(f"{node_builder.GROUP_PREFIX}{mat.name}", image, layout, slots, parts)
    group["tvbtf_slot_objects"] = _slot_objects(slots)
    links = [(l.from_socket.node.name, l.from_socket.identifier, l.to_socket.identifier)
             for l in mat.node_tree.links if l.to_node == node]
    node.node_tree = group
    for from_node, from_id, to_id in links:  # a new group's sockets are new: link them again
        src = next(s for s in mat.node_tree.nodes[from_node].outputs if s.identifier == from_id)
        dst = next((s for s in node.inputs if s.identifier == to_id), None)
        if dst is not None:
            mat.node_tree.links.new(src, dst)
    for name, value in kept.items():
        node.inputs[name].default_value = value
    mat["tvbtf_group"] = group
    output = mat.node_tree.nodes.get("TV-BTF output")
    if output is not None:
        mat.node_tree.links.new(node.outputs["Emission"], output.inputs["Surface"])
    _drive_from_age(mat, node.inputs["Age"])
    _wire_osl(mat, slots)
    if old is not None and old != group:
        node_builder.remove_group(old, keep=node_builder.parts_of(group))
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


def _mapping_nodes(mat, uv_map: str = ""):
    """Material-level mapping into the group's Vector and Tangent inputs: UV Map -> optional
    real-world scale (per object: the `tvbtf_tiles_per_uv` property sync.py writes) -> Vector;
    a UV Tangent of the same map -> Tangent. The artist may relink Vector to any coordinates."""
    tree = mat.node_tree
    nodes, links = tree.nodes, tree.links
    uv = nodes.new("ShaderNodeUVMap")
    uv.name = uv.label = "TV-BTF UV map"
    uv.uv_map = uv_map
    uv.location = (-1100, 120)
    tangent = nodes.new("ShaderNodeTangent")
    tangent.name = tangent.label = "TV-BTF tangent"
    tangent.direction_type = "UV_MAP"
    tangent.uv_map = uv_map
    tangent.location = (-700, -120)
    attr = nodes.new("ShaderNodeAttribute")
    attr.name = attr.label = "TV-BTF tiles per UV"
    attr.attribute_type = "OBJECT"
    attr.attribute_name = TILES_PER_UV
    attr.location = (-1100, -60)
    real = nodes.new("ShaderNodeValue")
    real.name = real.label = "TV-BTF real-world"
    real.outputs[0].default_value = 0.0
    real.location = (-1100, -200)

    def math(op, a, b, c=None, loc=(0, 0)):
        n = nodes.new("ShaderNodeMath")
        n.operation = op
        n.location = loc
        for i, x in enumerate((a, b, c)):
            if x is None:
                continue
            if isinstance(x, float):
                n.inputs[i].default_value = x
            else:
                links.new(x, n.inputs[i])
        return n.outputs[0]

    # scale = 1 + real * (tiles - 1), tiles = the object's property or 1 where it has none
    has = math("GREATER_THAN", attr.outputs["Fac"], 0.0, loc=(-900, -40))
    tiles = math("MULTIPLY_ADD", has, math("SUBTRACT", attr.outputs["Fac"], 1.0, loc=(-900, -100)), 1.0,
                 loc=(-760, -60))
    scale = math("MULTIPLY_ADD", real.outputs[0], math("SUBTRACT", tiles, 1.0, loc=(-640, -100)), 1.0,
                 loc=(-520, -60))
    mapped = nodes.new("ShaderNodeVectorMath")
    mapped.name = mapped.label = "TV-BTF mapped UV"
    mapped.operation = "SCALE"
    mapped.location = (-400, 80)
    links.new(uv.outputs["UV"], mapped.inputs[0])
    links.new(scale, mapped.inputs["Scale"])
    return mapped, tangent


def get_real_world(mat) -> bool:
    node = mat.node_tree.nodes.get("TV-BTF real-world")
    return node is not None and node.outputs[0].default_value >= 0.5


def set_real_world(mat, on: bool):
    """Show the sample at its real size (size_mm) on every object, from each object's UV
    area; off: one sample per UV unit. The flag lives in a Value node (renders without the
    extension); sync.py writes the per-object scale."""
    node = mat.node_tree.nodes.get("TV-BTF real-world")
    if node is not None:
        node.outputs[0].default_value = float(on)


def get_uv_map(mat) -> str:
    node = mat.node_tree.nodes.get("TV-BTF UV map")
    return node.uv_map if node is not None else ""


def set_uv_map(mat, name: str):
    """Read the material's texture through the UV map `name` ("": the active render map)."""
    for key in ("TV-BTF UV map", "TV-BTF tangent"):
        node = mat.node_tree.nodes.get(key)
        if node is not None and node.uv_map != name:
            node.uv_map = name


def create_material(package_path: str, components: int = 4, max_lights: int = 4, name: str | None = None,
                    save_dir: str | None = None, cycles_path: str = "NODES", interpolation: str | None = None,
                    scene=None, progress=None, mark_asset: bool = True):
    """Load and validate a package and build its material; raises TvbtfError before touching the file.

    components: how many the atlas holds (the node path and the OSL shader use them all;
    the node group's Detail input lowers the node path's count); cycles_path: "NODES" or "OSL";
    interpolation: "linear" or "warped" (default: warped where the package has time-warp maps).
    Each call makes a material of its own: its node group and atlas are its own (named after
    it, referenced by pointer), so importing a package twice, or two packages with the same
    material name, gives two independent materials. The atlas is packed into the .blend;
    save_dir, when given, also keeps its file there (for inspection). progress(fraction)
    is called as the import advances."""
    if cycles_path not in ("NODES", "OSL"):
        raise ValueError(f"cycles_path must be NODES or OSL, not {cycles_path!r}")
    if interpolation is not None and interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {', '.join(INTERPOLATIONS)}, not {interpolation!r}")
    progress = progress or (lambda fraction: None)
    scene = scene or bpy.context.scene
    pkg = LoadedPackage(package_path)  # validates; raises the reader's message
    progress(0.2)
    try:
        m = pkg.manifest
        name = name or m.material_name
        pixels, layout = atlas_pixels(pkg, components)
    finally:
        pkg.close()
    progress(0.5)
    mat = bpy.data.materials.new(name)  # Blender makes the name unique: the rest follows it
    image = atlas_image(pixels, f"TV-BTF atlas {mat.name}", save_dir)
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
    mapped, tangent = _mapping_nodes(mat)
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
        scene.cycles.shading_system = True  # the OSL path needs it; the node path is unaffected
    mat["tvbtf_package"] = bpy.path.relpath(package_path) if bpy.data.filepath else package_path
    mat["tvbtf_atlas"] = image
    mat["tvbtf_layout"] = layout
    mat["tvbtf_max_lights"] = max_lights
    mat["tvbtf_cycles_path"] = cycles_path
    mat["tvbtf_info"] = {
        "material": m.material_name, "unit": m.time_unit, "ages": [s.age for s in m.steps],
        "labels": [s.label for s in m.steps], "components": layout["components"],
        "package_components": m.max_components(), "size_mm": list(m.size_mm), "resolution": list(m.resolution),
        "time_warp": bool(layout["time_warp"]), "analytic": bool(layout.get("analytic"))}
    mat[AGE_PROPERTY] = float(m.steps[0].age)
    ui = mat.id_properties_ui(AGE_PROPERTY)
    ages = [s.age for s in m.steps]
    ui.update(min=min(ages), max=max(ages), soft_min=min(ages), soft_max=max(ages),
              description=f"Age of the material in {m.time_unit} (measured: "
                          + ", ".join(f"{a:g}" for a in ages) + ")")
    # Solid view and the asset browser show the mean albedo of the first step
    albedo = layout.get("mean_albedo", [0.5, 0.5, 0.5])
    mat.diffuse_color = (*albedo, 1.0)
    progress(0.6)
    from . import sync  # the rig is shared by every TV-BTF material of the scene

    slots = sync.slots_for(mat, scene)
    rebuild_group(mat, slots)
    tree.links.new(mapped.outputs[0], group_node.inputs["Vector"])
    tree.links.new(tangent.outputs["Tangent"], group_node.inputs["Tangent"])
    if interpolation is not None:
        set_interpolation(mat, interpolation)
    group_node.location = (-300, 0)
    out.location = (0, 0)
    progress(0.8)
    if mark_asset:  # drag it from the asset browser (Current File) onto objects
        from .preview import set_preview, sphere_preview

        mat.asset_mark()
        mat.asset_data.description = f"TV-BTF {m.material_name}: ages " + ", ".join(f"{a:g}" for a in ages) \
            + f" {m.time_unit}"
        set_preview(mat, sphere_preview(pixels, layout))
    progress(0.9)
    return mat


def tvbtf_materials():
    return [m for m in bpy.data.materials if m.get("tvbtf_group") is not None]
