"""Keeps every TV-BTF material of a scene right while the artist works: the shared light rig,
light linking, real-world mapping, OSL atlas paths, and materials appended from other files.

`sync_scene` is idempotent and cheap when nothing changed (it compares before it writes), so
it can run after every depsgraph update. In the UI it runs from a timer shortly after the
last update (debounced: dragging a light does not rebuild anything on every frame); in
background mode (`blender -b`, the bpy module) it runs at once, and again before each render
and after each file load.

What it maintains, per scene:
- the rig (light_rig.py): slot k = the k-th light by irradiance at the TV-BTF objects;
  lights added, removed, renamed, re-typed or moved are retargeted without touching any node
  tree; a material's group is rebuilt only when its number of slots changes (a light added
  below its Lights limit, or removed) or when it was built for another rig (appended);
- light linking: each object that wears a TV-BTF material is excluded from the slots its
  material evaluates itself, whenever it got the material (import, drag, Ctrl+L, a script);
- `tvbtf_tiles_per_uv` on each such object, for the "Real-world Size" mapping;
- the OSL Script node's atlas path (a cache file recreated from the packed atlas);
- strays: helper Empties, lights, receiver collections and objects that an append dragged
  in from another file's rig, deleted once nothing uses them.
"""

from __future__ import annotations

import bpy
import numpy as np

from . import light_rig
from .material import (TILES_PER_UV, atlas_of, get_real_world, group_of, rebuild_group, resolve_osl_atlas, slot_count,
                       tvbtf_materials, uses_slots)

DEBOUNCE_S = 0.3
_state = {"busy": False, "pending": set(), "signature": {}}


def receivers(scene, mats=None) -> list:
    """Objects of the scene that wear a TV-BTF material."""
    mats = set(tvbtf_materials() if mats is None else mats)
    return [o for o in scene.objects
            if getattr(o, "material_slots", None) and any(s.material in mats for s in o.material_slots)]


def slots_for(mat, scene):
    """The rig's slots a (new) material gets in this scene; creates the slots it needs."""
    objs = receivers(scene)
    ranked = light_rig.rank_lights(scene, objs)
    count = slot_count(mat, len(ranked))
    existing = len(light_rig.current_slots(scene))
    return light_rig.rig_slots(scene, ranked, min(max(count, existing), len(ranked)))[:count]


def _uv_scale(obj, size_m: float) -> float | None:
    """Sample tiles per UV unit that show the sample at its real size on this object: the
    object's world-space surface area over its UV area (area-weighted over triangles)."""
    mesh = obj.data
    if not isinstance(mesh, bpy.types.Mesh) or not mesh.uv_layers or not mesh.polygons:
        return None
    mesh.calc_loop_triangles()
    tris = mesh.loop_triangles
    if not len(tris):
        return None
    loops = np.empty(len(tris) * 3, np.int32)
    tris.foreach_get("loops", loops)
    verts = np.empty(len(tris) * 3, np.int32)
    tris.foreach_get("vertices", verts)
    co = np.empty(len(mesh.vertices) * 3, np.float32)
    mesh.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3).astype(np.float64)
    mw = np.array(obj.matrix_world, np.float64)
    world = co @ mw[:3, :3].T
    uv_layer = mesh.uv_layers.active
    uv = np.empty(len(uv_layer.data) * 2, np.float32)
    uv_layer.data.foreach_get("uv", uv)
    uv = uv.reshape(-1, 2).astype(np.float64)
    p = world[verts].reshape(-1, 3, 3)
    q = uv[loops].reshape(-1, 3, 2)
    area_world = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum()
    e1, e2 = q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]
    area_uv = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
    if area_uv <= 0 or area_world <= 0:
        return None
    return float(np.sqrt(area_world / area_uv) / size_m)


def _update_tiles(obj, mats):
    """Write the object's tiles-per-UV for the largest sample among its TV-BTF materials
    that use real-world size, only when the mesh or the object's transform changed."""
    sizes = [max(m["tvbtf_info"]["size_mm"][:2]) / 1000.0 for m in mats if get_real_world(m)]
    if not sizes:
        return
    key = (len(obj.data.vertices) if hasattr(obj.data, "vertices") else 0,
           tuple(round(v, 6) for row in obj.matrix_world for v in row), sizes[0],
           obj.data.uv_layers.active.name if getattr(obj.data, "uv_layers", None) and obj.data.uv_layers.active else "")
    if obj.get("tvbtf_tiles_key") == repr(key):
        return
    scale = _uv_scale(obj, sizes[0])
    if scale is not None:
        obj[TILES_PER_UV] = scale
        obj["tvbtf_tiles_key"] = repr(key)


def sync_scene(scene) -> dict:
    """Bring the scene's rig, light linking and TV-BTF materials up to date. Returns what it
    did: {"rebuilt": [material names], "conflicts": [light names], "removed": n}."""
    if _state["busy"]:
        return {"rebuilt": [], "conflicts": [], "removed": 0}
    _state["busy"] = True
    try:
        return _sync(scene)
    finally:
        _state["busy"] = False


def _sync(scene) -> dict:
    mats = tvbtf_materials()
    objs = receivers(scene, mats)
    ranked = light_rig.rank_lights(scene, objs)
    wanted = {m: slot_count(m, len(ranked)) for m in mats}
    count = max(wanted.values(), default=0)
    slots = light_rig.rig_slots(scene, ranked, count) if count else []
    rebuilt = []
    for mat in mats:
        mine = slots[:wanted[mat]]
        group = group_of(mat)
        osl = mat.node_tree.nodes.get("TV-BTF OSL") if mat.node_tree else None
        if atlas_of(mat) is None:
            mat["tvbtf_problem"] = f"the atlas image of {mat.name!r} is missing: import the package again"
            continue
        stale = group is None or not uses_slots(group, mine)
        if osl is not None and not uses_slots(mat, mine[:8]):
            stale = True
        if stale:
            try:
                rebuild_group(mat, mine)
                rebuilt.append(mat.name)
            except RuntimeError as e:  # a missing atlas: said in the panel; the others go on
                mat["tvbtf_problem"] = str(e)
                continue
        if "tvbtf_problem" in mat:
            del mat["tvbtf_problem"]
        resolve_osl_atlas(mat)
    light_rig.remove_slots_from(scene, count)
    per_slot = [set() for _ in range(count)]
    for obj in objs:
        worn = [s.material for s in obj.material_slots if s.material in wanted]
        # the rig's lights must not light a Diffuse term twice; an analytic layer's Principled
        # BSDFs are lit by them like by any light (its residual's emissions are what they add)
        need = max([wanted[m] for m in worn if not m["tvbtf_info"].get("analytic")], default=0)
        for k in range(need):
            per_slot[k].add(obj)
        if hasattr(obj.data, "uv_layers"):
            _update_tiles(obj, worn)
    conflicts = light_rig.link_lights(slots, per_slot, light_rig.scene_lights(scene))
    if list(scene.get("tvbtf_conflicts", [])) != conflicts:
        scene["tvbtf_conflicts"] = conflicts
    removed = remove_strays()
    return {"rebuilt": rebuilt, "conflicts": conflicts, "removed": removed}


def _in_any_scene(obj) -> bool:
    return bool(obj.users_scene)


def remove_strays() -> int:
    """Delete what an append dragged in from another file's rig once no tree uses it: helper
    Empties in no scene, the lights they were parented to (in no scene), rig and receiver
    collections no scene's rig uses, and objects that came only inside those collections."""
    live_receivers = set()
    for scene in bpy.data.scenes:
        for pair in light_rig.helpers(scene).values():
            pos = pair.get("position")
            if pos is not None and isinstance(pos.get(light_rig.RECEIVERS_TAG), bpy.types.Collection):
                live_receivers.add(pos[light_rig.RECEIVERS_TAG])
    live_rigs = {s.get(light_rig.RIG_TAG) for s in bpy.data.scenes}
    stray_helpers = [o for o in bpy.data.objects if light_rig.SLOT_TAG in o and not _in_any_scene(o)]
    stray_colls = [c for c in bpy.data.collections
                   if (light_rig.is_ours(c) and c not in live_receivers)
                   or (c.get(light_rig.RIG_TAG) and c not in live_rigs)]
    if not stray_helpers and not stray_colls:
        return 0
    used = set()
    for group in bpy.data.node_groups:
        for node in group.nodes:
            if node.bl_idname == "ShaderNodeTexCoord" and node.object is not None:
                used.add(node.object)
    for mat in bpy.data.materials:
        if mat.node_tree:
            for node in mat.node_tree.nodes:
                if node.bl_idname == "ShaderNodeTexCoord" and node.object is not None:
                    used.add(node.object)
    removed = 0
    lights = set()
    for obj in stray_helpers:
        if obj in used:
            continue
        if obj.parent is not None and obj.parent.type == "LIGHT" and not _in_any_scene(obj.parent):
            lights.add(obj.parent)
        bpy.data.objects.remove(obj)
        removed += 1
    members = set()
    for coll in stray_colls:
        members |= set(coll.objects)
        bpy.data.collections.remove(coll)
        removed += 1
    for light in lights:
        data = light.data
        bpy.data.objects.remove(light)
        if data.users == 0:
            bpy.data.lights.remove(data)
        removed += 1
    for obj in members:
        if obj.name in bpy.data.objects and not _in_any_scene(obj) and obj.users <= 1:
            data = obj.data
            bpy.data.objects.remove(obj)
            if data is not None and data.users == 0 and isinstance(data, bpy.types.Mesh):
                bpy.data.meshes.remove(data)
            removed += 1
    return removed


# ----------------------------------------------------------------------------- handlers


def _signature(scene):
    """What the rig depends on; a depsgraph update that leaves it unchanged costs nothing more."""
    mats = tvbtf_materials()
    if not mats:
        return None
    objs = receivers(scene, mats)
    ranked = light_rig.rank_lights(scene, objs)
    return (tuple((l.session_uid, l.data.type, l.data.session_uid) for l in ranked),
            tuple(sorted((o.session_uid, tuple(s.material.session_uid for s in o.material_slots if s.material))
                         for o in objs)),
            tuple((m.session_uid, int(m.get("tvbtf_max_lights", 4)), get_real_world(m),
                   group_of(m).session_uid if group_of(m) else 0) for m in mats),
            tuple(round(v, 5) for o in objs for row in o.matrix_world for v in row),
            len(bpy.data.objects))


def _run_pending():
    for name in list(_state["pending"]):
        _state["pending"].discard(name)
        scene = bpy.data.scenes.get(name)
        if scene is not None:
            sync_scene(scene)
            _state["signature"][name] = _signature(scene)
    return None  # one shot


@bpy.app.handlers.persistent
def on_depsgraph_update(scene, depsgraph=None):
    if _state["busy"]:
        return
    signature = _signature(scene)
    if signature is None or _state["signature"].get(scene.name) == signature:
        return
    _state["signature"][scene.name] = signature
    if bpy.app.background:
        sync_scene(scene)
        _state["signature"][scene.name] = _signature(scene)
        return
    _state["pending"].add(scene.name)
    if bpy.app.timers.is_registered(_run_pending):
        bpy.app.timers.unregister(_run_pending)
    bpy.app.timers.register(_run_pending, first_interval=DEBOUNCE_S)


@bpy.app.handlers.persistent
def on_load_post(*_args):
    _state["signature"].clear()
    for scene in bpy.data.scenes:
        if tvbtf_materials():
            sync_scene(scene)


@bpy.app.handlers.persistent
def on_render_pre(scene, *_args):
    # In the UI the render runs in a job thread: data must not change there; the debounced
    # handler has already synced. Headless, this is the main thread and the last chance.
    if bpy.app.background and tvbtf_materials():
        sync_scene(scene)


HANDLERS = ((bpy.app.handlers.depsgraph_update_post, on_depsgraph_update),
            (bpy.app.handlers.load_post, on_load_post),
            (bpy.app.handlers.render_pre, on_render_pre))


def _drop(handlers, fn):
    """Remove fn and any earlier copy of it (a reloaded module's function is a new object)."""
    for old in [h for h in handlers if getattr(h, "__qualname__", None) == fn.__qualname__
                and getattr(h, "__module__", None) == fn.__module__]:
        handlers.remove(old)


def register():
    for handlers, fn in HANDLERS:
        _drop(handlers, fn)
        handlers.append(fn)


def unregister():
    for handlers, fn in reversed(HANDLERS):
        _drop(handlers, fn)
    if bpy.app.timers.is_registered(_run_pending):
        bpy.app.timers.unregister(_run_pending)
