"""The demo scene itself (bpy only): shader ball, key and fill light, camera, Age keyframes."""

import math

import bpy


def build(package: str, engine: str = "cycles", components: int = 12, frames: int = 120):
    scene = bpy.context.scene
    bpy.ops.mesh.primitive_uv_sphere_add(segments=96, ring_count=48, radius=1.0, location=(0, 0, 1.0))
    ball = bpy.context.active_object
    bpy.ops.object.shade_smooth()
    bpy.ops.mesh.primitive_cylinder_add(vertices=64, radius=0.7, depth=0.3, location=(0, 0, 0.0))
    pedestal = bpy.context.active_object
    grey = bpy.data.materials.new("pedestal")
    grey.diffuse_color = (0.18, 0.18, 0.18, 1.0)
    pedestal.data.materials.append(grey)
    for name, kind, power, loc in (("Key", "POINT", 1000.0, (3.0, -4.0, 5.0)), ("Fill", "AREA", 300.0, (-5.0, -2.0, 3.0))):
        light = bpy.data.objects.new(name, bpy.data.lights.new(name, kind))
        light.data.energy = power
        light.location = loc
        scene.collection.objects.link(light)
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    cam.data.lens = 85.0
    cam.location = (0.0, -7.5, 4.2)
    cam.rotation_euler = (math.radians(68), 0.0, 0.0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    bpy.ops.object.select_all(action="DESELECT")
    ball.select_set(True)
    bpy.context.view_layer.objects.active = ball
    result = bpy.ops.tvbtf.import_package(filepath=package, components=components,
                                          cycles_path="OSL" if engine == "osl" else "NODES")
    if "FINISHED" not in result:
        raise SystemExit(f"could not import {package}")
    mat = ball.data.materials[0]
    ages = list(mat["tvbtf_info"]["ages"])
    scene.frame_start, scene.frame_end = 1, frames
    mat["tvbtf_age"] = ages[0]
    mat.keyframe_insert('["tvbtf_age"]', frame=1)
    mat["tvbtf_age"] = ages[-1]
    mat.keyframe_insert('["tvbtf_age"]', frame=frames)
    return mat
