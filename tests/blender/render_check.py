"""Run inside the bpy module: render a package on a flat square with an orthographic camera and
compare each pixel with the reference decoder (tvbtf.decode) at that pixel's uv, directions
and age. Writes the renders (EXR and PNG) and a JSON report into OUTDIR.

argv: EXTENSION_ZIP PACKAGE OUTDIR CASES_JSON [ENGINE]
CASES_JSON: [{"view": [theta, phi], "light": [theta, phi], "age": a}, ...]
"""

import json
import os
import sys
import tempfile

import bpy
import numpy as np

ENGINES = ("CYCLES", "OSL", "BLENDER_EEVEE")
zip_path, package, outdir, cases_json = sys.argv[-5:-1] if sys.argv[-1] in ENGINES else sys.argv[-4:]
path = sys.argv[-1] if sys.argv[-1] in ENGINES else "CYCLES"
engine = "CYCLES" if path == "OSL" else path
cases = json.loads(cases_json)
os.makedirs(outdir, exist_ok=True)

from tvbtf.decode import Decoder  # noqa: E402  (backend, for the reference)
from tvbtf.directions import spherical_to_vectors  # noqa: E402
from tvbtf.package import open_package  # noqa: E402

bpy.ops.wm.read_factory_settings(use_empty=True)
repo = tempfile.mkdtemp()
bpy.context.preferences.extensions.repos.new(name="tvbtf_test", module="tvbtf_test", custom_directory=repo, source="USER")
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="tvbtf_test", enable_on_install=True)
scene = bpy.context.scene
bpy.ops.mesh.primitive_plane_add(size=2.0)
plane = bpy.context.active_object
n_lights = int(os.environ.get("TVBTF_LIGHTS", "1"))  # identical suns: their sum is one sun of 3 W/m2
suns = []
for i in range(n_lights):
    sun = bpy.data.objects.new(f"Sun{i}", bpy.data.lights.new(f"Sun{i}", "SUN"))
    scene.collection.objects.link(sun)
    sun.data.energy = 3.0 / n_lights
    suns.append(sun)
SUN_TOTAL = 3.0
res = 96
scene.render.resolution_x = scene.render.resolution_y = res
scene.render.engine = engine
scene.view_settings.view_transform = "Standard"
scene.view_settings.look = "None"
scene.render.image_settings.file_format = "OPEN_EXR"
scene.render.image_settings.color_depth = "32"
if engine == "CYCLES":
    scene.cycles.samples = 1
    scene.cycles.use_denoising = False
    scene.cycles.pixel_filter_type = "BOX"
    scene.cycles.filter_width = 0.01
    scene.cycles.device = "CPU"
    scene.cycles.max_bounces = 0
    scene.cycles.shading_system = path == "OSL"
else:
    scene.eevee.taa_render_samples = 1
    scene.render.filter_size = 0.0
cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
cam.data.type = "ORTHO"
scene.collection.objects.link(cam)
scene.camera = cam
world = bpy.data.worlds.new("black")
world.color = (0, 0, 0)
scene.world = world

components = int(os.environ.get("TVBTF_C", "64"))
import time
t_import = time.perf_counter()
result = bpy.ops.tvbtf.import_package(filepath=package, components=components, max_lights=n_lights,
                                      cycles_path="OSL" if path == "OSL" else "NODES")
mat = plane.data.materials[0]
if "TVBTF_SHADOWS" in os.environ and "TV-BTF OSL" in mat.node_tree.nodes:
    mat.node_tree.nodes["TV-BTF OSL"].inputs["Shadows"].default_value = int(os.environ["TVBTF_SHADOWS"])
if "TVBTF_PROBE" in os.environ:
    mat.node_tree.nodes["TV-BTF OSL"].inputs["Probe"].default_value = int(os.environ["TVBTF_PROBE"])
pkg = open_package(package)
dec = Decoder(pkg, components)
t_import = time.perf_counter() - t_import
report = {"import_s": t_import, "cases": [], "lookups": int(bpy.data.node_groups[mat["tvbtf_group"]]["tvbtf_lookups"])}
for k, case in enumerate(cases):
    v = spherical_to_vectors(*case["view"])[0]
    l = spherical_to_vectors(*case["light"])[0]
    # camera looking at the origin from direction v, ortho scale covering the square
    from mathutils import Vector
    cam.location = Vector(v) * 5.0
    cam.rotation_mode = "QUATERNION"
    up = Vector((0.0, 1.0, 0.0)) if abs(v[2]) < 0.999 else Vector((0.0, 1.0, 0.0))
    cam.rotation_quaternion = (-Vector(v)).to_track_quat("-Z", "Y")
    cam.data.ortho_scale = 2.2
    for sun in suns:
        sun.rotation_mode = "QUATERNION"
        sun.rotation_quaternion = Vector(l).to_track_quat("Z", "Y")  # a sun shines along its -Z
    mat["tvbtf_age"] = float(case["age"])
    bpy.ops.tvbtf.update_lights()
    scene.render.filepath = os.path.join(outdir, f"case{k}.exr")
    t_render = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    t_render = time.perf_counter() - t_render
    img = bpy.data.images.load(scene.render.filepath)
    px = np.array(img.pixels[:], dtype=np.float32).reshape(res, res, 4)[::-1, :, :3]  # top row first
    bpy.data.images.remove(img)
    # where each pixel's ray meets the plane (orthographic: parallel rays along -v)
    M = np.array(cam.matrix_world)
    right, upv, origin = M[:3, 0], M[:3, 1], M[:3, 3]
    s = (np.arange(res) + 0.5) / res - 0.5
    X, Y = np.meshgrid(s, -s)
    P = origin + (X[..., None] * right + Y[..., None] * upv) * cam.data.ortho_scale
    t = P[..., 2] / v[2]
    hit = P - t[..., None] * v
    uv = (hit[..., :2] + 1.0) / 2.0
    inside = (uv > 0.02).all(-1) & (uv < 0.98).all(-1)
    want = dec.decode(uv[inside], v, l, case["age"]) * SUN_TOTAL / np.pi
    got = px[inside]
    rel = float(np.linalg.norm(got - want) / max(np.linalg.norm(want), 1e-20))
    report["cases"].append({**case, "rel_rmse": rel, "render_s": t_render, "pixels": int(inside.sum()), "mean_got": got.mean(0).tolist(), "mean_want": want.mean(0).tolist(), "corr": float(np.corrcoef(got.ravel(), want.ravel())[0, 1])})
    # a viewable PNG too
    from tvbtf.images import linear_to_srgb8
    import cv2
    scale = max(float(np.percentile(px, 99)), 1e-9)
    cv2.imwrite(os.path.join(outdir, f"case{k}.png"), linear_to_srgb8(px / scale)[:, :, ::-1])
with open(os.path.join(outdir, "report.json"), "w") as f:
    json.dump(report, f, indent=1)
print("REPORT", json.dumps(report))
