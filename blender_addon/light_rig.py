"""Helper Empties that bring each light into the node group, surviving save, reload and
background renders (no Python drivers, only constraints and simple-expression drivers).

Per light, two Empties in the "TV-BTF Lights" collection:
- position: parented to the light, rotation and scale pinned to the world identity by
  constraints, at the light (point, spot, area: its centre) or, for a sun, 10 km along its
  direction; the node group reads it through Texture Coordinate > Object: -P_local is the
  vector to the light.
- intensity: located at (r, g, b) * I, its radiant intensity per colour: P / (4 pi) for
  point, spot and area lights (W/sr; spots without their cone, areas as points), and for a
  sun S * (10 km)^2, so that I / d^2 is its irradiance S. Simple-expression drivers follow
  the light's power and colour.
"""

from __future__ import annotations

import bpy

COLLECTION = "TV-BTF Lights"
RECEIVERS = "TV-BTF Receivers"  # objects whose TV-BTF material shades the rigged lights itself
SUN_DISTANCE = 1.0e4
_FOUR_PI = 12.566370614359172


class LightSlot:
    def __init__(self, light, position, intensity):
        self.light = light
        self.position = position
        self.intensity = intensity


def _collection(scene):
    coll = bpy.data.collections.get(COLLECTION)
    if coll is None:
        coll = bpy.data.collections.new(COLLECTION)
    if coll.name not in scene.collection.children:
        scene.collection.children.link(coll)
    coll.hide_render = False
    return coll


def _empty(name, coll):
    obj = bpy.data.objects.get(name)
    if obj is None:
        obj = bpy.data.objects.new(name, None)
        obj.empty_display_size = 0.05
        coll.objects.link(obj)
    obj.hide_render = False  # Empties render nothing, but a render-hidden object gives the nodes no coordinates
    obj.hide_select = True
    return obj


def _pin_world_identity(obj):
    obj.constraints.clear()
    rot = obj.constraints.new("LIMIT_ROTATION")
    rot.use_limit_x = rot.use_limit_y = rot.use_limit_z = True
    rot.owner_space = "WORLD"
    scl = obj.constraints.new("LIMIT_SCALE")
    for axis in "xyz":
        setattr(scl, f"use_min_{axis}", True)
        setattr(scl, f"use_max_{axis}", True)
        setattr(scl, f"min_{axis}", 1.0)
        setattr(scl, f"max_{axis}", 1.0)
    scl.owner_space = "WORLD"


def _drive(obj, light):
    obj.animation_data_clear()
    factor = f"{SUN_DISTANCE ** 2!r}" if light.data.type == "SUN" else f"(1/{_FOUR_PI!r})"
    for axis in range(3):
        fcurve = obj.driver_add("location", axis)
        drv = fcurve.driver
        drv.type = "SCRIPTED"
        for var_name, path in (("energy", "energy"), ("c", f"color[{axis}]")):
            var = drv.variables.new()
            var.name = var_name
            var.type = "SINGLE_PROP"
            var.targets[0].id_type = "LIGHT"
            var.targets[0].id = light.data
            var.targets[0].data_path = path
        drv.expression = f"energy * c * {factor}"  # a simple expression: no Python needed


def scene_lights(scene):
    return [o for o in scene.objects if o.type == "LIGHT" and not o.hide_render]


def rig_lights(scene, max_lights: int = 4) -> list[LightSlot]:
    """Create or refresh the helper Empties of up to `max_lights` lights (brightest first)."""
    coll = _collection(scene)
    lights = sorted(scene_lights(scene), key=lambda o: -o.data.energy)[:max_lights]
    slots = []
    for light in lights:
        pos = _empty(f"TV-BTF pos {light.name}", coll)
        inten = _empty(f"TV-BTF intensity {light.name}", coll)
        pos.parent = light
        pos.matrix_parent_inverse.identity()
        pos.location = (0.0, 0.0, SUN_DISTANCE if light.data.type == "SUN" else 0.0)
        _pin_world_identity(pos)
        inten.parent = None
        _drive(inten, light)
        slots.append(LightSlot(light, pos, inten))
    # helpers of lights that are gone
    names = {s.position.name for s in slots} | {s.intensity.name for s in slots}
    for obj in list(coll.objects):
        if obj.name not in names:
            bpy.data.objects.remove(obj)
    return slots


def link_lights(slots, objects):
    """Light linking: the rigged lights do not illuminate `objects` (their TV-BTF material
    computes those lights itself; its Diffuse world term must not count them again). Other
    lights, the world and indirect light still reach the Diffuse term."""
    coll = bpy.data.collections.get(RECEIVERS)
    if coll is None:
        coll = bpy.data.collections.new(RECEIVERS)
    for obj in list(coll.objects):
        if obj not in objects:
            coll.objects.unlink(obj)
    for obj in objects:
        if obj.name not in coll.objects:
            coll.objects.link(obj)
    for item in coll.collection_objects:
        item.light_linking.link_state = "EXCLUDE"
    rigged = {slot.light for slot in slots}
    for light in bpy.data.objects:
        if light.type != "LIGHT":
            continue
        if light in rigged:
            light.light_linking.receiver_collection = coll
        elif light.light_linking.receiver_collection == coll:
            light.light_linking.receiver_collection = None


def current_slots(scene) -> list[LightSlot]:
    """The lights that have helper Empties now (without changing anything)."""
    slots = []
    for light in scene_lights(scene):
        pos = bpy.data.objects.get(f"TV-BTF pos {light.name}")
        inten = bpy.data.objects.get(f"TV-BTF intensity {light.name}")
        if pos is not None and inten is not None:
            slots.append(LightSlot(light, pos, inten))
    return slots
