"""One light rig per scene, shared by every TV-BTF material: helper Empties that bring the
scene's lights into the node groups, surviving save, reload, background renders and renders
without the extension (no Python drivers, only a parent, constraints and simple-expression
drivers).

Slot k of a scene's rig holds the k-th of the scene's lights ranked by their irradiance at
the objects that wear a TV-BTF material. Each slot has two Empties in the scene's rig
collection, found by the tags and pointers they carry, never by name:
- position: parented to the slot's light, rotation and scale pinned to the world identity,
  at the light (point, spot, area: its centre) or, for a sun, 10 km along its direction;
  the node group reads it through Texture Coordinate > Object: -P_local is the vector to
  the light.
- intensity: located at (r, g, b) * I, its radiant intensity per colour: P / (4 pi) for
  point, spot and area lights (W/sr; spots without their cone, areas as points), and for a
  sun S * (10 km)^2, so that I / d^2 is its irradiance S. Simple-expression drivers follow
  the light's power and colour.
Node groups reference the slot Empties, so when lights are added, removed, renamed or
re-ranked the slots are retargeted and no node tree changes; a group is rebuilt only when
the number of slots it needs changes (sync.py).

Light linking: the light in slot k excludes (receiver collection, link state EXCLUDE) the
objects whose TV-BTF material evaluates slot k itself, so the material's Diffuse world term
does not count that light a second time. A light that already has the artist's own
receiver collection is left alone and reported as a conflict.
"""

from __future__ import annotations

import math

import bpy

RIG_TAG = "tvbtf_rig"  # on the rig collection, and on the scene as a pointer to it
SLOT_TAG = "tvbtf_slot"  # on each helper Empty: its slot index
ROLE_TAG = "tvbtf_role"  # "position" or "intensity"
LIGHT_TAG = "tvbtf_light"  # on a position Empty: pointer to the slot's light
RECEIVERS_TAG = "tvbtf_receivers"  # on a receiver collection: its slot index
SUN_DISTANCE = 1.0e4
_FOUR_PI = 4.0 * math.pi


class LightSlot:
    def __init__(self, light, position, intensity):
        self.light = light
        self.position = position
        self.intensity = intensity


def scene_lights(scene):
    return [o for o in scene.objects if o.type == "LIGHT" and not o.hide_render]


def _luminance(color) -> float:
    return 0.2126 * color[0] + 0.7152 * color[1] + 0.0722 * color[2]


def irradiance_at(light, point) -> float:
    """Irradiance (W/m^2, luminance-weighted, at normal incidence) that the shaders give
    `light` at a world-space point: suns S, other lights P / (4 pi d^2) (spot cones and area
    sizes ignored, as in the shaders)."""
    data = light.data
    power = data.energy * _luminance(data.color)
    if data.type == "SUN":
        return power
    d2 = max((light.matrix_world.translation - point).length_squared, 1e-12)
    return power / (_FOUR_PI * d2)


def object_centre(obj):
    from mathutils import Vector

    corners = [obj.matrix_world @ Vector(c) for c in obj.bound_box]
    return sum(corners, Vector()) / 8.0


def rank_lights(scene, receivers) -> list:
    """The scene's render-visible lights, strongest irradiance at the receivers first (at the
    world origin when no object wears a TV-BTF material yet); ties by name for stability."""
    from mathutils import Vector

    points = [object_centre(o) for o in receivers] or [Vector((0.0, 0.0, 0.0))]
    scored = [(max(irradiance_at(light, p) for p in points), light.name, light) for light in scene_lights(scene)]
    scored.sort(key=lambda s: (-s[0], s[1]))
    return [s[2] for s in scored]


# ----------------------------------------------------------------------------- the rig's data


def rig_collection(scene, create: bool = True):
    coll = scene.get(RIG_TAG)
    if coll is not None and not isinstance(coll, bpy.types.Collection):
        coll = None
    if coll is None and create:
        coll = bpy.data.collections.new("TV-BTF Lights")
        coll[RIG_TAG] = True
        scene[RIG_TAG] = coll
    if coll is not None and create and coll.name not in scene.collection.children:
        scene.collection.children.link(coll)
        coll.hide_render = False
    return coll


def helpers(scene) -> dict:
    """{slot: {"position": obj, "intensity": obj}} of the scene's rig."""
    coll = rig_collection(scene, create=False)
    out = {}
    if coll is None:
        return out
    for obj in coll.objects:
        slot, role = obj.get(SLOT_TAG), obj.get(ROLE_TAG)
        if isinstance(slot, int) and role in ("position", "intensity"):
            out.setdefault(slot, {})[role] = obj
    return out


def _new_empty(coll, slot: int, role: str):
    obj = bpy.data.objects.new(f"TV-BTF light {slot + 1} {role}", None)
    obj.empty_display_size = 0.05
    obj[SLOT_TAG] = slot
    obj[ROLE_TAG] = role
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


def _slot_target(pos, inten):
    """What a slot points at now: (light object, light data, light type) or None."""
    light = pos.get(LIGHT_TAG)
    if light is None or pos.parent is not light:
        return None
    return light, light.data, light.data.type, inten.get("tvbtf_light_data")


def _wanted_target(light):
    return light, light.data, light.data.type, light.data


def slot_is_current(pos, inten, light) -> bool:
    return _slot_target(pos, inten) == _wanted_target(light)


def target_slot(pos, inten, light):
    """Point a slot's two Empties at `light` (only what differs, so that a sync that changes
    nothing causes no depsgraph update)."""
    if slot_is_current(pos, inten, light):
        return
    pos[LIGHT_TAG] = light
    pos.parent = light
    pos.matrix_parent_inverse.identity()
    pos.location = (0.0, 0.0, SUN_DISTANCE if light.data.type == "SUN" else 0.0)
    if len(pos.constraints) != 2:
        _pin_world_identity(pos)
    inten.parent = None
    inten["tvbtf_light_data"] = light.data
    _drive(inten, light)


def rig_slots(scene, ranked: list, count: int) -> list[LightSlot]:
    """Create or retarget slots 0 .. count - 1 to ranked[0 .. count - 1]; helpers of higher
    slots are removed (call only once no node tree references them)."""
    coll = rig_collection(scene)
    found = helpers(scene)
    slots = []
    for k in range(count):
        pair = found.get(k, {})
        pos = pair.get("position") or _new_empty(coll, k, "position")
        inten = pair.get("intensity") or _new_empty(coll, k, "intensity")
        target_slot(pos, inten, ranked[k])
        slots.append(LightSlot(ranked[k], pos, inten))
    return slots


def remove_slots_from(scene, count: int):
    """Delete the helpers of slots >= count."""
    for k, pair in helpers(scene).items():
        if k >= count:
            for obj in pair.values():
                bpy.data.objects.remove(obj)


def current_slots(scene) -> list[LightSlot]:
    """The rig's slots as they are now, in slot order, up to the first one that is missing or
    has no light (without changing anything)."""
    found = helpers(scene)
    slots = []
    for k in range(len(found)):
        pair = found.get(k, {})
        pos, inten = pair.get("position"), pair.get("intensity")
        if pos is None or inten is None or pos.get(LIGHT_TAG) is None:
            break
        slots.append(LightSlot(pos[LIGHT_TAG], pos, inten))
    return slots


# ----------------------------------------------------------------------------- light linking


def is_ours(coll) -> bool:
    return coll is not None and isinstance(coll.get(RECEIVERS_TAG), int)


def receiver_collection(slot: int, position_empty):
    """The receiver collection of a slot (a pointer on its position Empty)."""
    coll = position_empty.get(RECEIVERS_TAG)
    if not isinstance(coll, bpy.types.Collection):
        coll = bpy.data.collections.new(f"TV-BTF receivers of light {slot + 1}")
        coll[RECEIVERS_TAG] = slot
        position_empty[RECEIVERS_TAG] = coll
    return coll


def link_lights(slots: list[LightSlot], receivers_per_slot: list[set], all_lights) -> list[str]:
    """Light linking for the rig: the light of slot k does not illuminate receivers_per_slot[k]
    (their TV-BTF material computes that light itself). Lights outside the rig lose a receiver
    collection of ours. Returns the names of rigged lights whose own (the artist's) light
    linking was kept: those light a TV-BTF object twice (its Diffuse term and the rig)."""
    conflicts = []
    rigged = set()
    for k, slot in enumerate(slots):
        coll = receiver_collection(k, slot.position)
        wanted = receivers_per_slot[k]
        for obj in list(coll.objects):
            if obj not in wanted:
                coll.objects.unlink(obj)
        for obj in wanted:
            if obj.name not in coll.objects:
                coll.objects.link(obj)
        for item in coll.collection_objects:
            if item.light_linking.link_state != "EXCLUDE":
                item.light_linking.link_state = "EXCLUDE"
        linking = slot.light.light_linking
        rigged.add(slot.light)
        if linking.receiver_collection is None or is_ours(linking.receiver_collection):
            if linking.receiver_collection != coll:
                linking.receiver_collection = coll
        else:
            conflicts.append(slot.light.name)
    for light in all_lights:
        if light not in rigged and is_ours(light.light_linking.receiver_collection):
            light.light_linking.receiver_collection = None
    return conflicts
