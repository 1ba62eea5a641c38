"""Run with the bpy module: what artists do with the extension in real scenes, each case in a
fresh scene, reported as one JSON line (RESULT {...}). Renders are Cycles, 1 sample, fixed
seed: the same scene renders the same pixels, so "renders as before" is an exact check.

argv: scenarios PACKAGE PACKAGE_SAME_NAME WORKDIR
      save-for-another-machine PACKAGE WORKDIR   (renders, saves nodes.blend and osl.blend)
      render-blend BLEND OUT.npy [--with-extension]  (open a moved file, render, save pixels)
"""

import json
import os
import shutil
import sys
from pathlib import Path

import bpy
import numpy as np

from tvbtf.render.blender_render import _render, build_scene, reset_blender

RES = (32, 32)


def fresh(fill=False, engine="cycles"):
    scene = reset_blender(engine, 1, RES)
    sphere = build_scene("sphere", fill=fill)[0]
    select(sphere)
    return scene, sphere


def select(obj):
    for o in bpy.context.selected_objects:
        o.select_set(False)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj


def render(scene, name):
    bpy.context.view_layer.update()
    pixels, _ = _render(scene, str(WORK / f"{name}.exr"))
    return pixels


def diff(a, b):
    return float(np.abs(a - b).max())


def tvbtf_mats():
    return [m for m in bpy.data.materials if m.get("tvbtf_group") is not None]


def new_material(before):
    return next(m for m in tvbtf_mats() if m not in before)


def import_pkg(path, **kw):
    before = tvbtf_mats()
    result = bpy.ops.tvbtf.import_package(filepath=str(path), components=3, **kw)
    assert result == {"FINISHED"}, result
    return new_material(before)


def group_ok(mat):
    group = mat["tvbtf_group"]
    node = mat.node_tree.nodes["TV-BTF"]
    parts = [n.node_tree for n in group.nodes if n.bl_idname == "ShaderNodeGroup"]
    return (node.node_tree == group and len(group.nodes) > 10 and all(p is not None and len(p.nodes) > 5 for p in parts)
            and all(n.object is not None for n in group.nodes if n.bl_idname == "ShaderNodeTexCoord"))


def user_files():
    base = Path(bpy.utils.extension_path_user("bl_ext.tvbtf_local.tvbtf", create=True))
    return sorted(str(p.relative_to(base)) for p in base.rglob("*") if p.is_file())


def rig_lights(scene):
    coll = scene.get("tvbtf_rig")
    if coll is None:
        return []
    slots = sorted((o["tvbtf_slot"], o["tvbtf_light"].name) for o in coll.objects
                   if o.get("tvbtf_role") == "position" and o.get("tvbtf_light") is not None)
    return [name for _, name in slots]


def scenarios(pkg, pkg_same_name):
    out = {}
    # ---- 1, 2, 9: two imports of one package, a second package of the same name, unsaved file
    scene, sphere = fresh()
    files_before = user_files()
    m1 = import_pkg(pkg)
    reference = render(scene, "one_import")
    m2 = import_pkg(pkg, assign=False)
    m3 = import_pkg(pkg_same_name, assign=False)
    out["names"] = [m.name for m in (m1, m2, m3)]
    out["groups_distinct"] = len({m["tvbtf_group"].name for m in (m1, m2, m3)}) == 3
    out["atlases_distinct"] = len({m["tvbtf_atlas"].name for m in (m1, m2, m3)}) == 3
    out["first_group_intact"] = group_ok(m1)
    out["first_after_more_imports"] = diff(render(scene, "after_more_imports"), reference)
    out["packed"] = [m["tvbtf_atlas"].packed_file is not None for m in (m1, m2, m3)]
    out["atlas_bytes"] = m1["tvbtf_atlas"].packed_file.size
    out["package_bytes"] = os.path.getsize(pkg)
    out["atlas_size"] = list(m1["tvbtf_atlas"].size)
    out["user_files_added"] = sorted(set(user_files()) - set(files_before))
    blend = WORK / "two_imports.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    scene = bpy.context.scene
    mats = {m.name: m for m in tvbtf_mats()}
    out["after_reload_intact"] = all(group_ok(mats[n]) for n in out["names"])
    out["after_reload_atlases"] = all(mats[n]["tvbtf_atlas"].has_data or mats[n]["tvbtf_atlas"].packed_file
                                      for n in out["names"])
    out["after_reload_render"] = diff(render(scene, "two_imports_reloaded"), reference)

    # ---- 5a: material given to an object after import (a script, Ctrl+L, drag from the browser)
    scene, sphere = fresh()
    mat = import_pkg(pkg, assign=False)
    sphere.data.materials.append(mat)
    out["assigned_later"] = diff(render(scene, "assigned_later"), reference)
    # ---- 5c: a renamed light keeps lighting the material
    bpy.data.objects["Key"].name = "Key renamed"
    out["renamed_light"] = diff(render(scene, "renamed_light"), reference)
    out["renamed_rig"] = rig_lights(scene)

    # ---- 5b: a deleted light stops lighting it
    scene, sphere = fresh(fill=True)
    mat = import_pkg(pkg, max_lights=2)
    with_fill = render(scene, "with_fill")
    bpy.data.objects.remove(bpy.data.objects["Fill"])
    out["fill_changed_render"] = diff(with_fill, reference)
    out["deleted_light"] = diff(render(scene, "deleted_fill"), reference)
    out["deleted_light_slots"] = int(mat["tvbtf_group"]["tvbtf_lights"])
    out["helpers_after_delete"] = sorted(o.name for o in bpy.data.objects if "tvbtf_slot" in o)

    # ---- 4: a second material with fewer lights keeps the first one's helpers
    scene, sphere = fresh(fill=True)
    third = bpy.data.objects.new("Third", bpy.data.lights.new("Third", "POINT"))
    third.data.energy = 300.0
    third.location = (3.0, 2.0, 2.0)
    scene.collection.objects.link(third)
    mat_a = import_pkg(pkg, max_lights=3)
    before = render(scene, "three_lights")
    import_pkg(pkg, max_lights=1, assign=False)
    out["three_light_slots"] = int(mat_a["tvbtf_group"]["tvbtf_lights"])
    out["after_second_material"] = diff(render(scene, "three_lights_after"), before)
    out["first_material_group_intact"] = group_ok(mat_a)

    # ---- 5d: lights ranked by irradiance at the objects (W vs W/m^2)
    scene, sphere = fresh()
    key = bpy.data.objects["Key"]
    key.data.energy = 100.0
    key.location = (0.0, -4.0, 1.0)
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sun.data.energy = 2.0  # 2 W/m^2 at the sphere; the point light gives 100 / (4 pi 17) = 0.47
    scene.collection.objects.link(sun)
    import_pkg(pkg, max_lights=1)
    out["ranked_rig"] = rig_lights(scene)
    sun.data.energy = 0.1  # now the point light is stronger at the sphere: the slot follows
    bpy.context.view_layer.update()
    out["reranked_rig"] = rig_lights(scene)
    # a script moves the key light far away and asks for the update at once, before anything
    # has evaluated the depsgraph: the ranking must see where the light is now (0.1 W/m^2 sun
    # against 100 W at 400 m)
    key.location = (0.0, -400.0, 1.0)
    bpy.ops.tvbtf.update_lights()
    out["scripted_move_rig"] = rig_lights(scene)

    # ---- 6: the artist's own light linking on a rigged light
    scene, sphere = fresh()
    key = bpy.data.objects["Key"]
    artist = bpy.data.collections.new("Artist linking")
    key.light_linking.receiver_collection = artist
    import_pkg(pkg)
    out["artist_linking_kept"] = key.light_linking.receiver_collection == artist
    out["conflicts"] = list(scene.get("tvbtf_conflicts", []))

    # ---- 7: append the material from the saved file into another file
    scene, sphere = fresh()
    own = {o.name for o in bpy.data.objects}
    before_mats = set(bpy.data.materials)
    with bpy.data.libraries.load(str(blend), link=False) as (src, dst):
        dst.materials = ["rust"] if "rust" in src.materials else [out["names"][0]]
    appended = next(m for m in bpy.data.materials if m not in before_mats)
    sphere.data.materials.append(appended)
    out["appended_render"] = diff(render(scene, "appended"), reference)
    out["appended_objects"] = sorted({o.name for o in bpy.data.objects} - own - {
        o.name for o in bpy.data.objects if "tvbtf_slot" in o and o.users_scene})
    out["appended_orphans"] = sorted(o.name for o in bpy.data.objects if not o.users_scene)
    out["appended_lights"] = sorted(l.name for l in bpy.data.lights)
    out["appended_collections"] = sorted(c.name for c in bpy.data.collections)

    # ---- 8: mapping: Vector input, real-world size, meshes without UVs
    scene = reset_blender("cycles", 1, RES)
    build_scene("plane")
    plane = next(o for o in scene.objects if o.type == "MESH")
    select(plane)
    mat = import_pkg(pkg)
    group_node = mat.node_tree.nodes["TV-BTF"]
    out["vector_linked"] = group_node.inputs["Vector"].is_linked
    size_m = max(mat["tvbtf_info"]["size_mm"][:2]) / 1000.0
    us = [d.uv[0] for d in plane.data.uv_layers.active.data]
    one_tile = render(scene, "one_tile")
    mat.tvbtf_real_world = True
    real = render(scene, "real_world")
    out["tiles_per_uv"] = plane.get("tvbtf_tiles_per_uv")
    out["tiles_expected"] = plane.dimensions.x / (max(us) - min(us)) / size_m
    mat.tvbtf_real_world = False
    for loop_uv in plane.data.uv_layers.active.data:
        loop_uv.uv = (loop_uv.uv[0] * out["tiles_expected"], loop_uv.uv[1] * out["tiles_expected"])
    scaled = render(scene, "uv_scaled")
    out["real_world_vs_scaled_uvs"] = float(np.abs(real - scaled).mean() / max(float(scaled.mean()), 1e-9))
    out["real_world_vs_one_tile"] = float(np.abs(real - one_tile).mean() / max(float(one_tile.mean()), 1e-9))
    bare = bpy.data.objects.new("No UVs", bpy.data.meshes.new("No UVs"))
    bare.data.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [(0, 1, 2)])
    scene.collection.objects.link(bare)
    select(bare)
    print("NO-UV-IMPORT-BEGIN", flush=True)
    import_pkg(pkg)
    print("NO-UV-IMPORT-END", flush=True)

    # ---- 10: a drop (invoke with the file set) goes to the options, not the file browser
    # (headless, the options popup executes at once; the file browser would wait, modal)
    scene, sphere = fresh()
    before = tvbtf_mats()
    out["drop_invoke"] = sorted(bpy.ops.tvbtf.import_package("INVOKE_DEFAULT", filepath=str(pkg)))
    out["drop_imported"] = len(tvbtf_mats()) - len(before)
    # several files at once, progress, Solid colour, asset, measured step
    scene, sphere = fresh()
    folder = WORK / "drop"
    folder.mkdir(exist_ok=True)
    shutil.copy(pkg, folder / "a.tvbtf")
    shutil.copy(pkg_same_name, folder / "b.tvbtf")
    before = tvbtf_mats()
    result = bpy.ops.tvbtf.import_package(directory=str(folder), files=[{"name": "a.tvbtf"}, {"name": "b.tvbtf"}],
                                          components=2)
    out["multi_import"] = [sorted(result), len(tvbtf_mats()) - len(before)]
    mat = new_material(before)
    out["diffuse_color"] = list(mat.diffuse_color)
    out["mean_albedo"] = list(mat["tvbtf_layout"]["mean_albedo"])
    out["is_asset"] = mat.asset_data is not None
    preview = np.array(mat.preview.image_pixels_float[:]) if mat.preview else np.zeros(1)
    out["preview_size"] = list(mat.preview.image_size) if mat.preview else [0, 0]
    out["preview_lit_share"] = float((preview.reshape(-1, 4)[:, :3].max(axis=1) > 0.05).mean())
    ages = list(mat["tvbtf_info"]["ages"])
    with bpy.context.temp_override(material=mat):
        out["step_result"] = sorted(bpy.ops.tvbtf.set_measured_step(step=len(ages) - 1))
    out["age_after_step"] = mat["tvbtf_age"]
    out["last_age"] = ages[-1]
    from bl_ext.tvbtf_local.tvbtf.material import create_material

    seen = []
    create_material(str(pkg), 2, progress=seen.append, mark_asset=False)
    out["progress"] = seen

    # ---- 3: OSL path: import turns OSL on, the Script node reads an existing file
    scene, sphere = fresh()
    scene.cycles.shading_system = False
    mat = import_pkg(pkg, cycles_path="OSL")
    out["osl_enabled"] = bool(scene.cycles.shading_system)
    atlas_path = mat.node_tree.nodes["TV-BTF OSL"].inputs["Atlas"].default_value
    out["osl_atlas_exists"] = os.path.isfile(atlas_path)
    print("RESULT " + json.dumps(out))


def save_for_another_machine(pkg):
    """An unsaved file: import (nodes and OSL), render, save; the caller moves the .blend."""
    out = {}
    for path in ("NODES", "OSL"):
        scene, sphere = fresh()
        import_pkg(pkg, cycles_path=path)
        pixels = render(scene, f"here_{path}")
        np.save(WORK / f"here_{path}.npy", pixels)
        bpy.ops.wm.save_as_mainfile(filepath=str(WORK / f"{path.lower()}.blend"))
        out[path] = float(pixels.mean())
    print("RESULT " + json.dumps(out))


def render_blend(blend, target, with_extension):
    if with_extension:
        reset_blender("cycles", 1, RES)  # installs and enables the extension
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    scene = bpy.context.scene
    scene.render.filepath = str(Path(target).with_suffix(".exr"))
    bpy.ops.render.render(write_still=True)
    from tvbtf.render.blender_render import _render_pixels

    pixels = _render_pixels(scene.render.filepath)
    np.save(target, pixels)
    enabled = [a.module for a in bpy.context.preferences.addons]
    print("RESULT " + json.dumps({"mean": float(pixels.mean()), "addons": enabled}))


if __name__ == "__main__":
    args = sys.argv[sys.argv.index(__file__) + 1:] if __file__ in sys.argv else sys.argv[1:]
    mode = args[0]
    if mode == "scenarios":
        WORK = Path(args[3])
        scenarios(Path(args[1]), Path(args[2]))
    elif mode == "save-for-another-machine":
        WORK = Path(args[2])
        save_for_another_machine(Path(args[1]))
    elif mode == "render-blend":
        WORK = Path(args[2]).parent
        render_blend(Path(args[1]), args[2], "--with-extension" in args)
    else:
        raise SystemExit(f"unknown mode {mode}")
