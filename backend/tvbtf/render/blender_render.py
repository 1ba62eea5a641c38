"""Headless renders of packages with the bpy module and the extension's own code:
`tvbtf render` (frames at several ages and a contact sheet) and `tvbtf fidelity` (the
renderer's self-check against a plain Diffuse BSDF and against the reference decoder).

Only this module needs bpy; it is imported by those two commands alone. The extension is
staged from the repository's blender_addon/ + shader_nodes/ + tvbtf.format (exactly what
tools/build_extension.py zips) and enabled from there, so what renders is what ships.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..format.errors import TvbtfError

ROOT = Path(__file__).resolve().parents[3]  # the repository (backend/tvbtf/render/ -> ../../..)
ENGINES = ("cycles", "osl", "eevee")
SCENES = ("sphere", "plane", "shaderball")
_EXT_MODULE = "tvbtf_local"


class blender_output_to_stderr:
    """Blender prints progress to file descriptor 1 from C; send it to stderr so that a
    command's --json output on stdout stays parseable."""

    def __enter__(self):
        sys.stdout.flush()
        self._saved = os.dup(1)
        os.dup2(2, 1)
        return self

    def __exit__(self, *exc):
        sys.stdout.flush()
        os.dup2(self._saved, 1)
        os.close(self._saved)
        return False


def _bpy():
    try:
        import bpy
    except ImportError as e:
        raise TvbtfError("bpy", f"the Blender module is not installed ({e}); pip install bpy==5.0.1") from e
    return bpy


# ----------------------------------------------------------------------------- set-up


def stage_extension(out: Path) -> Path:
    """Copy the extension's sources into out/tvbtf (as the built zip holds them)."""
    addon = ROOT / "blender_addon"
    if not addon.is_dir():
        raise TvbtfError(str(addon), "the Blender extension's sources are not there (a source checkout is needed)")
    staging = out / "tvbtf"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".*")
    shutil.copytree(addon, staging, ignore=ignore)
    shutil.copytree(ROOT / "shader_nodes", staging / "shader_nodes", ignore=ignore)
    shutil.copytree(ROOT / "backend" / "tvbtf" / "format", staging / "tvbtf_format", ignore=ignore)
    return staging


def reset_blender(engine: str, samples: int, resolution: tuple[int, int]):
    """An empty scene with the extension enabled and colour management for measurement
    (Standard view transform, float EXR output, no denoising, no film filter blur)."""
    if engine not in ENGINES:
        raise TvbtfError("--engine", f"{engine!r} is not one of {', '.join(ENGINES)}")
    bpy = _bpy()
    import addon_utils

    bpy.ops.wm.read_factory_settings(use_empty=True)
    repo_dir = Path(tempfile.mkdtemp(prefix="tvbtf-ext-"))
    stage_extension(repo_dir)
    prefs = bpy.context.preferences.extensions
    if _EXT_MODULE not in [r.module for r in prefs.repos]:
        prefs.repos.new(name=_EXT_MODULE, module=_EXT_MODULE, custom_directory=str(repo_dir), source="USER")
    else:
        next(r for r in prefs.repos if r.module == _EXT_MODULE).custom_directory = str(repo_dir)
    addon_utils.enable(f"bl_ext.{_EXT_MODULE}.tvbtf", default_set=True)
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y = resolution
    scene.render.resolution_percentage = 100
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    if engine in ("cycles", "osl"):
        scene.render.engine = "CYCLES"
        scene.cycles.device = "CPU"
        scene.cycles.samples = samples
        scene.cycles.use_denoising = False
        scene.cycles.shading_system = engine == "osl"
    else:
        scene.render.engine = "BLENDER_EEVEE"
        scene.eevee.taa_render_samples = samples
        # anisotropic filtering picks coarser mip levels where lookup coordinates jump
        # (cell ids change between neighbouring pixels), blurring table reads
        bpy.context.preferences.system.anisotropic_filter = "FILTER_0"
    world = bpy.data.worlds.new("black")
    world.color = (0.0, 0.0, 0.0)
    if world.node_tree is not None:  # 5.0 gives new worlds a grey Background node
        for node in world.node_tree.nodes:
            if node.type == "BACKGROUND":
                node.inputs["Strength"].default_value = 0.0
    scene.world = world
    return scene


def _set_world(scene, strength: float, hdri: str | None = None):
    """A uniform white world of `strength` (0: black), or with `hdri` an environment map of that
    strength: a path to an equirectangular image, or the name of one of the HDRIs bpy ships
    (datafiles/studiolights/world: city, courtyard, forest, interior, night, studio, sunrise,
    sunset)."""
    bpy = _bpy()
    for node in scene.world.node_tree.nodes:
        if node.type == "BACKGROUND":
            node.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
            node.inputs["Strength"].default_value = strength
            if hdri is not None:
                env = scene.world.node_tree.nodes.new("ShaderNodeTexEnvironment")
                env.image = bpy.data.images.load(str(hdri_path(hdri)), check_existing=True)
                scene.world.node_tree.links.new(env.outputs["Color"], node.inputs["Color"])


def hdri_path(hdri: str) -> Path:
    """The file of an --hdri: a path, or the name of an HDRI bpy ships."""
    path = Path(hdri)
    if path.suffix and path.is_file():
        return path
    bpy = _bpy()
    shipped = Path(bpy.utils.system_resource("DATAFILES")) / "studiolights" / "world"
    named = shipped / f"{hdri}.exr"
    if named.is_file():
        return named
    names = ", ".join(sorted(p.stem for p in shipped.glob("*.exr")))
    raise TvbtfError("--hdri", f"{hdri!r} is neither an image file nor one of the HDRIs bpy ships ({names})")


def _sharp_pixels(scene):
    """One sample per pixel centre, no filter: pixel values comparable with a decoder."""
    if scene.render.engine == "CYCLES":
        scene.cycles.samples = 1
        scene.cycles.pixel_filter_type = "BOX"
        scene.cycles.filter_width = 0.01
        scene.cycles.max_bounces = 0
    else:
        scene.eevee.taa_render_samples = 1
        scene.render.filter_size = 0.0


def import_package(package: Path, components: int, lights: int, engine: str, name: str | None = None):
    from bl_ext.tvbtf_local.tvbtf.material import create_material  # the extension's own code

    return create_material(str(package), components=components, max_lights=lights, name=name,
                           save_dir=tempfile.mkdtemp(prefix="tvbtf-atlas-"),
                           cycles_path="OSL" if engine == "osl" else "NODES")


def _assign(obj, mat):
    if obj.data.materials:
        obj.data.materials[0] = mat
    else:
        obj.data.materials.append(mat)
    if "tvbtf_group" in mat:  # the add-on's light linking follows the material's users
        from bl_ext.tvbtf_local.tvbtf.sync import sync_scene

        sync_scene(_bpy().context.scene)


def _direction(theta_deg: float, phi_deg: float):
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    return (math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t))


def _aim(obj, direction, distance: float, target=(0.0, 0.0, 0.0), track="-Z"):
    from mathutils import Vector

    d = Vector(direction).normalized()
    obj.location = Vector(target) + d * distance
    obj.rotation_mode = "QUATERNION"
    obj.rotation_quaternion = (-d).to_track_quat(track, "Y") if track == "-Z" else d.to_track_quat("Z", "Y")


def _tile_uvs(obj, repeat_u: float, repeat_v: float):
    """Repeat the texture over a mesh (the shaders tile uv with fract)."""
    for loop_uv in obj.data.uv_layers.active.data:
        loop_uv.uv = (loop_uv.uv[0] * repeat_u, loop_uv.uv[1] * repeat_v)


def build_scene(kind: str, camera_dir=(75.0, -90.0), light_dir=(45.0, -40.0), light_power: float = 1000.0,
                fill: bool = False):
    """The demo scenes: a UV sphere (texture repeated 4 x 2 so texels stay square), a flat
    square, or a shader ball (sphere on a pedestal); a perspective camera and a point light
    from the given (theta, phi) in degrees, and with `fill` a weaker light near the camera."""
    if kind not in SCENES:
        raise TvbtfError("--scene", f"{kind!r} is not one of {', '.join(SCENES)}")
    bpy = _bpy()
    scene = bpy.context.scene
    objects = []
    if kind in ("sphere", "shaderball"):
        bpy.ops.mesh.primitive_uv_sphere_add(segments=96, ring_count=48, radius=1.0)
        ball = bpy.context.active_object
        bpy.ops.object.shade_smooth()
        _tile_uvs(ball, 4.0, 2.0)
        objects.append(ball)
        if kind == "shaderball":
            ball.location.z = 1.0
            bpy.ops.mesh.primitive_cylinder_add(vertices=64, radius=0.7, depth=0.3, location=(0, 0, -0.15 + 0.15))
            pedestal = bpy.context.active_object
            grey = bpy.data.materials.new("pedestal")
            grey.diffuse_color = (0.18, 0.18, 0.18, 1.0)
            pedestal.data.materials.append(grey)
    else:
        bpy.ops.mesh.primitive_plane_add(size=2.0)
        objects.append(bpy.context.active_object)
    target = (0.0, 0.0, 1.0 if kind == "shaderball" else 0.0)
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(cam)
    cam.data.lens = 85.0
    _aim(cam, _direction(*camera_dir), 7.5 if kind != "plane" else 6.5, target)
    scene.camera = cam
    light = bpy.data.objects.new("Key", bpy.data.lights.new("Key", "POINT"))
    light.data.energy = light_power
    light.data.shadow_soft_size = 0.0
    scene.collection.objects.link(light)
    _aim(light, _direction(*light_dir), 6.0, target, track="Z")
    if fill:
        fill_light = bpy.data.objects.new("Fill", bpy.data.lights.new("Fill", "POINT"))
        fill_light.data.energy = 0.25 * light_power
        fill_light.data.shadow_soft_size = 0.0
        scene.collection.objects.link(fill_light)
        _aim(fill_light, _direction(camera_dir[0] - 10.0, camera_dir[1] + 35.0), 6.0, target, track="Z")
    return objects


# ----------------------------------------------------------------------------- reading renders


def _render_pixels(path: str) -> np.ndarray:
    """(H, W, 3) float32, top row first, of a rendered EXR (read back through Blender)."""
    bpy = _bpy()
    img = bpy.data.images.load(path, check_existing=False)
    w, h = img.size
    buf = np.empty(w * h * 4, np.float32)
    img.pixels.foreach_get(buf)
    bpy.data.images.remove(img)
    return buf.reshape(h, w, 4)[::-1, :, :3].copy()


def _render(scene, path: str) -> tuple[np.ndarray, float]:
    bpy = _bpy()
    scene.render.filepath = path
    t0 = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    return _render_pixels(path), time.perf_counter() - t0


def _png(path: Path, image: np.ndarray, exposure: float | None = None) -> float:
    """Tone-mapped PNG of a linear render (written atomically); returns the exposure used, so
    images meant for comparison can share it."""
    from ..quality.montage import tone_map, write_png

    if exposure is None:
        exposure = 1.0 / max(float(np.percentile(image, 99.5)), 1e-9)
    write_png(path, tone_map(image, 1.0 / exposure))
    return exposure


# ----------------------------------------------------------------------------- tvbtf render


def render_package(package: Path, outdir: Path, scene_kind: str = "sphere", ages=None, engine: str = "cycles",
                   samples: int = 16, resolution=(256, 256), camera_dir=(75.0, -90.0), light_dir=(45.0, -40.0),
                   components: int = 8, lights: int = 4, label: str | None = None, world: float = 0.0,
                   interpolations=("linear",), sharpness: float = 1.0, hdri: str | None = None,
                   dither: float = 1.0) -> dict:
    """Render `package` at each age, with each interpolation between measured ages ("linear",
    "warped"), a layered package with the node group's Dither (1: the texels' BSDFs blend); writes frame EXRs and PNGs (one exposure for all), contact_sheet.png (a row per
    interpolation) and render.json into outdir. Returns the report."""
    from ..package.io import open_package

    if not interpolations or any(m not in ("linear", "warped") for m in interpolations):
        raise TvbtfError("--interpolation", f"{interpolations!r}: each must be linear or warped")
    pkg = open_package(package)
    manifest = pkg.manifest
    if "warped" in interpolations and not pkg.has_time_warp:
        raise TvbtfError(package, "has no time-warp maps: warped interpolation needs a package written with them "
                                  "(format version 2, tvbtf compress/process/synth)")
    measured = [float(s.age) for s in manifest.steps]
    ages = measured if not ages else [float(a) for a in ages]
    outdir.mkdir(parents=True, exist_ok=True)
    scene = reset_blender(engine, samples, resolution)
    objects = build_scene(scene_kind, camera_dir, light_dir, fill=True)
    _set_world(scene, world, hdri)
    scene.render.film_transparent = True  # the world lights the object but is not the backdrop
    t0 = time.perf_counter()
    mat = import_package(package, components, lights, engine)
    import_s = time.perf_counter() - t0
    for obj in objects:
        _assign(obj, mat)
    group = mat.node_tree.nodes["TV-BTF"]
    if "Dither" in group.inputs:  # an analytic layer
        group.inputs["Dither"].default_value = float(dither)
    from bl_ext.tvbtf_local.tvbtf.material import set_interpolation

    def name(age, mode):
        return f"frame_{age:g}" if len(interpolations) == 1 else f"frame_{age:g}_{mode}"

    frames, times = {}, []
    for mode in interpolations:
        set_interpolation(mat, mode, sharpness)
        for age in ages:
            # at a measured age both interpolations give that step exactly: render it once
            if age in measured and mode != interpolations[0]:
                frames[(age, mode)] = frames[(age, interpolations[0])]
                shutil.copyfile(outdir / f"{name(age, interpolations[0])}.exr", outdir / f"{name(age, mode)}.exr")
                continue
            mat["tvbtf_age"] = age
            pixels, seconds = _render(scene, str(outdir / f"{name(age, mode)}.exr"))
            frames[(age, mode)] = pixels
            times.append(seconds)
    exposure = 1.0 / max(float(np.percentile(np.stack(list(frames.values())), 99.5)), 1e-9)
    for (age, mode), pixels in frames.items():
        _png(outdir / f"{name(age, mode)}.png", pixels, exposure)
    unit = manifest.time_unit
    title = label or manifest.material_name
    rows = []
    for mode in interpolations:
        tag = "" if len(interpolations) == 1 else f"{mode}: "
        rows.append(contact_sheet([outdir / f"{name(a, mode)}.png" for a in ages],
                                  [tag + f"{a:g} {unit}" + ("" if a in measured else " (interp.)") for a in ages]))
    import cv2

    sheet = _with_title(np.concatenate(rows, axis=0),
                        f"{title} ({engine}; measured ages {', '.join(f'{a:g}' for a in measured)} {unit}"
                        + (f"; rows: {', '.join(interpolations)}" if len(interpolations) > 1 else "") + ")",
                        max(18, rows[0].shape[0] // 11))
    cv2.imwrite(str(outdir / "contact_sheet.png"), sheet)
    report = {"package": str(package), "engine": engine, "scene": scene_kind, "ages": ages, "measured_ages": measured,
              "unit": unit, "samples": samples, "resolution": list(resolution), "components": components,
              "interpolations": list(interpolations), "sharpness": sharpness,
              "dither": float(dither) if "Dither" in group.inputs else None,
              "import_s": import_s, "render_s": times, "exposure": exposure, "world": world, "hdri": hdri,
              "lookups_per_point": int(mat["tvbtf_group"]["tvbtf_lookups"])}
    (outdir / "render.json").write_text(json.dumps(report, indent=1))
    return report


def _label(cell: np.ndarray, text: str, y0: int, band: int):
    import cv2

    w = cell.shape[1]
    scale = band / 40.0
    while scale > 0.2 and cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] > w - 4:
        scale *= 0.9
    size, _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.putText(cell, text, (max(2, (w - size[0]) // 2), y0 + int(band * 0.7)), cv2.FONT_HERSHEY_SIMPLEX,
                scale, (235, 235, 235), 1, cv2.LINE_AA)


def contact_sheet(pngs, labels, tile: int | None = None, title: str | None = None) -> np.ndarray:
    """Frames side by side with a label under each and an optional title row (BGR uint8)."""
    import cv2

    images = [cv2.imread(str(p)) for p in pngs]
    h, w = images[0].shape[:2]
    if tile:
        images = [cv2.resize(im, (tile, tile * h // w), interpolation=cv2.INTER_AREA) for im in images]
        h, w = images[0].shape[:2]
    band = max(18, h // 10)
    cells = []
    for im, text in zip(images, labels):
        cell = np.zeros((h + band, w, 3), np.uint8)
        cell[:h] = im
        _label(cell, text, h, band)
        cells.append(cell)
    sheet = np.concatenate(cells, axis=1)
    return _with_title(sheet, title, band) if title else sheet


def _with_title(sheet: np.ndarray, title: str, band: int) -> np.ndarray:
    head = np.zeros((band, sheet.shape[1], 3), np.uint8)
    _label(head, title, 0, band)
    return np.concatenate([head, sheet], axis=0)


# ----------------------------------------------------------------------------- tvbtf fidelity


def _diffuse_material(albedo: float):
    """A material of one Diffuse BSDF (Lambert: Roughness 0) of grey `albedo`."""
    bpy = _bpy()
    mat = bpy.data.materials.new("diffuse")
    mat.use_nodes = True
    bsdf = mat.node_tree.nodes.new("ShaderNodeBsdfDiffuse")
    bsdf.inputs["Color"].default_value = (albedo, albedo, albedo, 1.0)
    bsdf.inputs["Roughness"].default_value = 0.0
    out = next(n for n in mat.node_tree.nodes if n.type == "OUTPUT_MATERIAL")
    mat.node_tree.links.new(bsdf.outputs[0], out.inputs["Surface"])
    return mat


def lambert_check(workdir: Path, engine: str, albedo: float = 0.5, resolution: int = 96, world: float = 0.0) -> dict:
    """A package made from a Lambertian of `albedo` and a Diffuse BSDF of that albedo, same
    point light and camera (and, with `world` > 0, a uniform white world of that strength):
    relative RMSE of the BTF render against the Diffuse one."""
    from ..common.directions import dome_subset
    from ..simulation.materials import make_material
    from ..package.io import write_package
    from ..simulation.synth import synth_content

    bpy = _bpy()
    pkg_path = workdir / "lambert.tvbtf"
    if not pkg_path.exists():
        model = make_material("lambert", 4, albedo=albedo, ages=(0.0,))
        d = dome_subset("full")
        write_package(pkg_path, synth_content(model, (0.0,), d, d, 2), overwrite=True)
    scene = reset_blender(engine, 1, (resolution, resolution))
    _sharp_pixels(scene)
    tag = engine
    if world > 0:
        tag = f"{engine}_world"
        _set_world(scene, world)
        if engine in ("cycles", "osl"):
            scene.cycles.samples = 64  # the same random numbers in both renders: the noise mostly cancels
        else:
            scene.eevee.taa_render_samples = 16
    # a square seen from 35 degrees under a point light 50 degrees off the normal: every
    # light direction within the measured cap (75 degrees), both sides of the square lit unevenly
    plane = build_scene("plane", camera_dir=(35.0, -90.0), light_dir=(50.0, 30.0), light_power=500.0)[0]
    _assign(plane, _diffuse_material(albedo))
    want, _ = _render(scene, str(workdir / f"lambert_diffuse_{tag}.exr"))
    mat = import_package(pkg_path, 2, 1, engine)
    _assign(plane, mat)
    got, _ = _render(scene, str(workdir / f"lambert_btf_{tag}.exr"))
    inside = _erode(want.mean(axis=2) > 0.02 * want.max(), 1) if world == 0 else _plane_mask(scene, plane, resolution)
    exposure = _png(workdir / f"lambert_diffuse_{tag}.png", want)
    _png(workdir / f"lambert_btf_{tag}.png", got, exposure)
    err = float(np.linalg.norm(got[inside] - want[inside]) / np.linalg.norm(want[inside]))
    return {"lambert_rel_err": err, "scale": float(got[inside].sum() / want[inside].sum()),
            "pixels": int(inside.sum())}


DECODER_CASES = (  # (view theta, phi), (light theta, phi), age, interpolation: measured and in-between
    ((0.0, 0.0), (30.0, 0.0), 0.0, "linear"),
    ((37.5, 30.0), (52.5, -120.0), 10.0, "linear"),
    ((20.0, 71.0), (41.0, 200.0), 25.0, "linear"),
    ((55.0, 160.0), (33.0, 12.0), 40.0, "linear"),
    ((10.0, -35.0), (62.0, 95.0), 33.3, "linear"),
    ((37.5, 30.0), (52.5, -120.0), 10.0, "warped"),
    ((10.0, -35.0), (62.0, 95.0), 33.3, "warped"),
    ((20.0, 71.0), (41.0, 200.0), 30.0, "warped", 0.5),  # Rate 0.5: shows age 15
)
WARPED_SHARPNESS = 2.0  # the warped cases also exercise the sharpness control


def _flat_sample_rig(workdir: Path, engine: str, resolution: int, components: int, pkg_path: Path | None = None,
                     samples: int = 1):
    """The decoder checks' scene: the rust model's package (or `pkg_path`) on a 2 x 2 plane at
    the origin (uv = (x + 1) / 2), a sun and an orthographic camera; returns (scene, sun,
    camera, material, package path)."""
    from ..common.directions import dome_subset
    from ..simulation.materials import make_material
    from ..package.io import write_package
    from ..simulation.synth import synth_content

    bpy = _bpy()
    pkg_path = pkg_path or workdir / "rust.tvbtf"
    if not pkg_path.exists():
        model = make_material("rust", 24, seed=3, ages=(0.0, 20.0, 40.0))
        d = dome_subset("small")
        write_package(pkg_path, synth_content(model, (0.0, 20.0, 40.0), d, d, components), overwrite=True)
    scene = reset_blender(engine, samples, (resolution, resolution))
    _sharp_pixels(scene)
    if samples > 1 and scene.render.engine != "CYCLES":
        scene.eevee.taa_render_samples = samples
    bpy.ops.mesh.primitive_plane_add(size=2.0)
    plane = bpy.context.active_object
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sun.data.energy = 3.0
    sun.data.angle = 0.0
    scene.collection.objects.link(sun)
    cam = bpy.data.objects.new("Ortho", bpy.data.cameras.new("Ortho"))
    cam.data.type = "ORTHO"
    cam.data.ortho_scale = 2.2
    scene.collection.objects.link(cam)
    scene.camera = cam
    mat = import_package(pkg_path, components, 1, engine)
    _assign(plane, mat)
    return scene, sun, cam, mat, pkg_path


def _shoot(scene, cam, sun, mat, view, light, age: float, path: Path, resolution: int):
    """Aim the orthographic camera along `view` and the sun along `light` (THETA, PHI degrees),
    set the material's age, sync the rig and render: (pixels, the pixels' ray origins, their
    hits on the plane z = 0, uv there, view vector, light vector)."""
    from ..common.directions import spherical_to_vectors

    bpy = _bpy()
    v, l_dir = spherical_to_vectors(*view)[0], spherical_to_vectors(*light)[0]
    _aim(cam, v, 5.0)
    _aim(sun, l_dir, 5.0, track="Z")  # a sun shines along its -Z; its location does not matter
    mat["tvbtf_age"] = float(age)
    bpy.ops.tvbtf.update_lights()
    got, _ = _render(scene, str(path))
    origins, hit = _pixel_rays(cam, v, resolution)
    return got, origins, hit, (hit[..., :2] + 1.0) / 2.0, v, l_dir


def _pixel_rays(cam, v, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Each pixel's orthographic ray (parallel, along -v): its origin on the camera plane and
    where it meets the sample plane z = 0, both (res, res, 3)."""
    # matrix_world follows a new location and rotation only once the depsgraph is evaluated: a
    # camera aimed and not yet rendered still has its old one (the environment case read its
    # pixels through the camera's previous pose until stop 37, 4 % of them off the sample)
    _bpy().context.view_layer.update()
    M = np.array(cam.matrix_world)
    right, up, origin = M[:3, 0], M[:3, 1], M[:3, 3]
    s = (np.arange(resolution) + 0.5) / resolution - 0.5
    X, Y = np.meshgrid(s, -s)
    P = origin + (X[..., None] * right + Y[..., None] * up) * cam.data.ortho_scale
    return P, P - (P[..., 2] / v[2])[..., None] * v


def _sample_mask(uv: np.ndarray) -> np.ndarray:
    return _erode((uv > 0.01).all(-1) & (uv < 0.99).all(-1), 2)


def decoder_check(workdir: Path, engine: str, resolution: int = 96, components: int = 8) -> dict:
    """A flat sample seen by an orthographic camera under a sun, each pixel compared with the
    reference decoder at that pixel's uv, directions and age (relative RMSE per case)."""

    from ..package.decode import Decoder
    from ..package.io import open_package

    scene, sun, cam, mat, pkg_path = _flat_sample_rig(workdir, engine, resolution, components)
    from bl_ext.tvbtf_local.tvbtf.material import set_interpolation

    package = open_package(pkg_path)
    decoders = {mode: Decoder(package, components, mode=mode, sharpness=WARPED_SHARPNESS)
                for mode in ("linear", "warped")}
    cases = []
    group = mat.node_tree.nodes["TV-BTF"]
    for k, (view, light, age, mode, *rest) in enumerate(DECODER_CASES):
        set_interpolation(mat, mode, WARPED_SHARPNESS)
        rate = rest[0] if rest else 1.0
        group.inputs["Rate"].default_value = rate
        shown = package.manifest.steps[0].age + (age - package.manifest.steps[0].age) * rate
        dec = decoders[mode]
        got, _, _, uv, v, l_dir = _shoot(scene, cam, sun, mat, view, light, age,
                                         workdir / f"decoder_{engine}_case{k}.exr", resolution)
        inside = _sample_mask(uv)
        want = np.zeros_like(got)
        want[inside] = dec.decode(uv[inside], v, l_dir, shown) * sun.data.energy / np.pi
        exposure = _png(workdir / f"decoder_{engine}_case{k}_decoder.png", want)
        _png(workdir / f"decoder_{engine}_case{k}_render.png", got, exposure)
        rel = float(np.linalg.norm(got[inside] - want[inside]) / max(np.linalg.norm(want[inside]), 1e-20))
        case = {"view": view, "light": light, "age": age, "rate": rate, "interpolation": mode, "rel_rmse": rel,
                "pixels": int(inside.sum())}
        if mode == "warped":  # how far the warped reference is from linear: the check must see a difference
            other = decoders["linear"].decode(uv[inside], v, l_dir, shown) * sun.data.energy / np.pi
            case["warped_vs_linear_rel"] = float(np.linalg.norm(want[inside] - other) / max(np.linalg.norm(other), 1e-20))
        cases.append(case)
    return {"decoder_rel_rmse": max(c["rel_rmse"] for c in cases), "cases": cases}


ANALYTIC_CASES = (  # (view theta, phi), (light theta, phi), age, Detail, Dither: measured ages and between
    # not straight down: there the pixel centres on the plane's diagonal sit exactly on the edge
    # of its two triangles, and their shadow rays hit the other one (those pixels lost the sun)
    ((1.0, 0.0), (30.0, 0.0), 0.0, None, 1.0),
    ((37.5, 30.0), (52.5, -120.0), 10.0, None, 1.0),
    ((20.0, 71.0), (41.0, 200.0), 4.0, None, 1.0),
    ((55.0, 160.0), (33.0, 12.0), 7.5, None, 1.0),
    ((35.0, 40.0), (35.0, 220.0), 5.0, None, 1.0),  # near the mirror direction: the lobes' peaks
    ((35.0, 40.0), (35.0, 220.0), 5.0, 0.0, 1.0),  # Detail 0: the layer alone
    ((37.5, 30.0), (52.5, -120.0), 5.0, None, 0.0),  # Dither 0: the texels' inputs blended
)
# The OSL band (docs/blender.md, Known limits): now and then one render thread's pixels of the
# OSL path's residual come out 1e2-1e4 x too bright for several renders in a row (half the
# image at 2 threads), so analytic_model_check renders OSL on one thread and reports each case's
# share of such pixels


def _osl_band_share(got: np.ndarray, decoded: np.ndarray) -> float:
    """Share of pixels (n, 3) over 20 x the decoder's value: the OSL band's signature (a
    wrong pick, one of a pixel's candidates, is within a few x of the blend)."""
    return float(np.mean(got.sum(-1) > 20 * np.abs(decoded).sum(-1) + 1e-6))


DITHER_BINS = 4  # bins of a pixel's bilinear fraction in which its picked texels are counted
DITHER_CLEAR = 0.003  # a pixel matches each candidate within this share of its value (10 x the best distance at least)


def layered_package(path: Path, anisotropic: bool = True, model: str | None = None) -> Path:
    """A package with an analytic layer whose every input varies: random maps (roughness and
    coat roughness >= 0.2, where Cycles' float32 GGX is exact to 1e-3, docs/principled.md) over
    the random residual factors of synth.random_content, two steps (0 and 10 min), 6 x 5 texels.
    anisotropic=False: Anisotropic 0 everywhere (EEVEE renders no anisotropy). model: the
    analytic model (schema.ANALYTIC_MODELS; default Principled's own coat)."""
    from ..format.schema import ANALYTIC_MODEL
    from ..package.io import write_package
    from ..simulation.synth import random_content
    from ..shading.layer import RENDERABLE_RANGES, random_maps

    content = random_content(width=6, height=5, steps=(0.0, 10.0), components=4, seed=5)
    rng = np.random.default_rng(6)
    for row in content.factors:  # a residual a tenth of the layer's level
        for f in row:
            f.mean *= 0.1
            f.singular_values *= 0.01
    ranges = RENDERABLE_RANGES + tuple((f"base_color_{c}", 0.1, 0.9) for c in "rgb")
    if not anisotropic:
        ranges += (("anisotropic", 0.0, 0.0),)
    content.analytic = [random_maps(5, 6, rng, ranges) for _ in content.steps]
    content.analytic_model = model or ANALYTIC_MODEL
    return write_package(path, content, overwrite=True)


def analytic_check(workdir: Path, engine: str, resolution: int = 96, components: int = 4, samples: int = 1,
                   anisotropic: bool = True) -> dict:
    """analytic_model_check of each analytic model (schema.ANALYTIC_MODELS), the cases of both in
    one report (each case names its model)."""
    from ..format.schema import ANALYTIC_MODELS

    cases = []
    for model in ANALYTIC_MODELS:
        cases += analytic_model_check(workdir, engine, model, resolution, components, samples, anisotropic)["cases"]
    return {"analytic_rel_rmse": max(c["rel_rmse"] for c in cases), "cases": cases}


def analytic_model_check(workdir: Path, engine: str, model: str, resolution: int = 96, components: int = 4,
                         samples: int = 1, anisotropic: bool = True) -> dict:
    """The node group's analytic layer (format version 4) against the reference decoder: a flat
    layered_package under a sun, which lights its Principled BSDFs directly while the residual
    is the rig's emission, each pixel compared with the decoder (relative RMSE per case). On
    the OSL path the Script node renders the residual and the node group's Layer output the
    layer. anisotropic: as layered_package."""
    from ..format.schema import SCHLICK_COAT_MODEL
    from ..package.decode import Decoder
    from ..package.io import open_package

    workdir.mkdir(parents=True, exist_ok=True)
    schlick = model == SCHLICK_COAT_MODEL
    tag = "schlick_" if schlick else ""  # Principled's coat: the file names of before
    pkg_path = layered_package(workdir / ("layered_schlick.tvbtf" if schlick else "layered.tvbtf"), anisotropic, model)
    # Cycles lights a Principled BSDF under a sun of angle 0 deterministically (one light sample,
    # every closure evaluated); EEVEE's soft shadows and light sampling need samples
    scene, sun, cam, mat, _ = _flat_sample_rig(workdir, engine, resolution, components, pkg_path, samples)
    if scene.render.engine != "CYCLES" and samples > 1:
        # EEVEE's samples jitter only within its pixel filter: at 0 (sharp pixels) every sample
        # of a pixel meets the same point, keeps the same Dither pick, and the image is the picks'
        # pattern (32-132 % off the blend at 32 samples); at Blender's 1.5 px they average
        scene.render.filter_size = 1.5
    if engine == "osl":  # one render thread: with two the OSL band hit 2 of 8 runs, with one 0 of 14
        scene.render.threads_mode = "FIXED"
        scene.render.threads = 1
    package = open_package(pkg_path)
    group = mat.node_tree.nodes["TV-BTF"]
    scale = sun.data.energy / np.pi
    cases = []
    for k, (view, light, age, detail, dither) in enumerate(ANALYTIC_CASES):
        group.inputs["Detail"].default_value = float(components if detail is None else detail)
        group.inputs["Dither"].default_value = dither
        # Detail 0: the layer alone; Dither 0: the BSDF of the texels' blended inputs
        dec = Decoder(package, components, residual=detail is None, layer_blend="bsdfs" if dither else "inputs")
        got, _, _, uv, v, l_dir = _shoot(scene, cam, sun, mat, view, light, age,
                                         workdir / f"analytic_{tag}{engine}_case{k}.exr", resolution)
        inside = _sample_mask(uv)
        case = {"model": model, "view": view, "light": light, "age": age, "detail": detail, "dither": dither,
                "pixels": int(inside.sum())}
        picks = dither and samples == 1  # one pick per pixel (several average the picks: the blend)
        decoded = dec.decode(uv[inside], v, l_dir, age) * scale if engine == "osl" or not picks else None
        if engine == "osl":  # docs/blender.md, Known limits
            case["osl_band_share"] = _osl_band_share(got[inside], decoded)
        want = np.zeros_like(got)
        if picks:
            # the node path picks a step (its layer and residual); OSL's Layer output and Script node blend them
            taps, weights = dec.decode_taps(uv[inside], v, l_dir, age, steps="blended" if engine == "osl" else "picked")
            case.update(_dither_statistics(got[inside], taps * scale, weights))
            want[inside] = case.pop("shown")
        else:
            want[inside] = decoded
        exposure = _png(workdir / f"analytic_{tag}{engine}_case{k}_decoder.png", want)
        _png(workdir / f"analytic_{tag}{engine}_case{k}_render.png", got, exposure)
        case["rel_rmse"] = float(np.linalg.norm(got[inside] - want[inside]) / max(np.linalg.norm(want[inside]), 1e-20))
        cases.append(case)
    group.inputs["Detail"].default_value = float(components)
    group.inputs["Dither"].default_value = 1.0
    scene.render.threads_mode = "AUTO"
    return {"analytic_rel_rmse": max(c["rel_rmse"] for c in cases), "cases": cases}


def _dither_statistics(got: np.ndarray, taps: np.ndarray, weights: np.ndarray) -> dict:
    """One sample per pixel with Dither on shows the appearance with the layer of one of its
    four bilinear texels, and on the node path also one of the two steps around its age and the
    residual at one of the 3 x 3 (view, light) vertices of its angular interpolation (taps
    (n, steps, 4, pairs, 3), weights (n, steps, 4, pairs) as Decoder.decode_taps): each pixel is
    compared with the candidate of non-zero weight it matches best (`shown`, whose relative
    RMSE the caller reports), and the picks are held to the weights. Per axis (texel u and v,
    later step, view vertex 0 and 1, light vertex 0 and 1), in DITHER_BINS bins of the pixels'
    weight of that choice, the share that made it against the mean weight, as z-scores
    (binomial spread; a nearest-texel pick scores tens). A pixel whose value several candidates
    match (the next within 10 x the best's distance or DITHER_CLEAR of the value) counts the
    weighted share of them that made the choice: over the picks its mean is the weight, where
    counting only the unambiguous pixels would not be (which pixels are ambiguous depends on
    what they picked). dither_clear_pixels: those with one match. dither_mean_z: the pixels'
    mean against the weights' blend, over the picks' spread."""
    n, slots, _, pairs = weights.shape
    taps, flat_w = taps.reshape(n, slots * 4 * pairs, -1), weights.reshape(n, slots * 4 * pairs)
    err = np.where(flat_w > 0, np.abs(got[:, None, :] - taps).sum(-1), np.inf)
    best = err.argmin(1)
    shown = taps[np.arange(n), best]
    matches = err <= np.maximum(10 * err[np.arange(n), best], DITHER_CLEAR * np.abs(shown).sum(-1))[:, None]
    # one match, or several of the same value (Detail 0: the vertices' residual is off)
    clear = np.where(matches, err - err[np.arange(n), best][:, None], 0.0).max(1) <= 1e-6 * np.abs(shown).sum(-1)
    share = np.where(matches, flat_w, 0.0)
    share = (share / share.sum(1, keepdims=True)).reshape(n, slots, 4, pairs)  # each match's part of the pixel
    w_texel, s_texel = weights.sum((1, 3)), share.sum((1, 3))
    # taps are (y0, x0), (y0, x1), (y1, x0), (y1, x1) (format.interp.bilinear_taps)
    axes = [(s_texel[:, 1] + s_texel[:, 3], w_texel[:, 1] + w_texel[:, 3]),
            (s_texel[:, 2] + s_texel[:, 3], w_texel[:, 2] + w_texel[:, 3])]
    if slots == 2:  # the steps picked too
        axes.append((share[:, 1].sum((-1, -2)), weights[:, 1].sum((-1, -2))))
    if pairs == 9:  # and the residual's vertices: pair 3 i + j is view vertex i, light vertex j
        w_pair, s_pair = weights.sum((1, 2)).reshape(n, 3, 3), share.sum((1, 2)).reshape(n, 3, 3)
        for k in range(2):
            axes.append((s_pair[:, k].sum(-1), w_pair[:, k].sum(-1)))
            axes.append((s_pair[:, :, k].sum(-1), w_pair[:, :, k].sum(-1)))
    z = []
    for picked, fraction in axes:
        fraction = np.clip(fraction, 0.0, 1.0)  # float32 weights may sum a little past 1
        bins = np.minimum((fraction * DITHER_BINS).astype(int), DITHER_BINS - 1)
        for b in range(DITHER_BINS):
            sel = bins == b
            if sel.sum() < 20 or fraction[sel].max() < 1e-6 or fraction[sel].min() > 1 - 1e-6:
                continue  # too few pixels, or a choice no pixel can make (or all must)
            spread = np.sqrt(np.sum(fraction[sel] * (1 - fraction[sel]))) / sel.sum()
            z.append(float((picked[sel].mean() - fraction[sel].mean()) / max(spread, 1e-12)))
    blend = np.einsum("nt,ntc->nc", flat_w, taps)
    variance = np.einsum("nt,ntc->nc", flat_w, (taps - blend[:, None]) ** 2)
    mean_z = (got.mean(0) - blend.mean(0)) / np.maximum(np.sqrt(variance.sum(0)) / n, 1e-20)
    return {"shown": shown, "dither_pick_z": z, "dither_mean_z": mean_z.tolist(),
            "dither_clear_pixels": int(clear.sum())}


ENV_VIEW = (30.0, 20.0)  # the camera's (theta, phi) in degrees
ENV_AGES = (0.0, 40.0)  # bare steel, which mirrors the map, and rust over half of it
ENV_MATERIAL_SEED = 9  # the rust model's seed (no parameter was chosen on it)
ENV_DRAWS = 60000  # the Monte Carlo's draws per age: 0.1-0.2 % standard error on the mean here


def environment_check(workdir: Path, engine: str = "cycles", hdri: str = "city", resolution: int = 64,
                      samples: int = 64, components: int = 8, seed: int = ENV_MATERIAL_SEED, material: str = "rust",
                      normal_map: bool = False) -> dict:
    """A flat rust sample (4 x 4 texels, `tvbtf synth` on the 52-direction dome; `material` another
    model at its first and middle default ages, `normal_map` its layer fitted with one) under an HDRI
    bpy ships, no lamps, against the Monte Carlo integral of the material model under the same
    map (tvbtf.quality.environment): the layered package (format version 4) and the BTF-only
    one of the same model, side by side. env_rel_err is the relative RMSE over channels of the
    sample's mean radiance (what a distant object shows); env_texel_rel_err takes each texel's
    pixels' mean against its integral. The residual is the rig's emission and there is no rig
    light, so the layered render is the layer alone; the BTF-only one is its Diffuse world term.
    Each is rendered twice: as built, the maps read bilinearly between texel centres (env_*),
    and with each pixel given its texel's maps (env_closest_*, _set_map_filter), which is what
    the model's texels are: the inputs of two unlike texels blended are not the blend of their
    BSDFs, and at 4 x 4 texels most pixels are such blends. white_diffuse_rel_err: a white
    Diffuse BSDF on the same pixels against the map's irradiance / pi."""
    from ..common.directions import dome_subset, spherical_to_vectors
    from ..package.io import write_package
    from ..quality.environment import ENV_SEED, model_radiance, read_environment, sample_environment
    from ..quality.evaluate import texel_area_average
    from ..simulation.materials import make_material, material_ages
    from ..simulation.synth import synth_content

    bpy = _bpy()
    workdir.mkdir(parents=True, exist_ok=True)
    default = material_ages(material, None)
    env_ages = ENV_AGES if material == "rust" else (default[0], default[len(default) // 2])
    model = make_material(material, 4, seed=seed, ages=env_ages)
    d = dome_subset("small")
    packages = {"layered": workdir / f"env_layered_seed{seed}.tvbtf", "btf_only": workdir / f"env_btf_seed{seed}.tvbtf"}
    for kind, path in packages.items():  # made afresh: packages kept from an older fit would be measured instead
        write_package(path, synth_content(model, env_ages, d, d, components, analytic=kind == "layered",
                                          normal_map=normal_map and kind == "layered"), overwrite=True)
    env_file = hdri_path(hdri)
    env = read_environment(env_file)
    view = spherical_to_vectors(*ENV_VIEW)[0]
    truth = {age: model_radiance(model, age, view, env, ENV_DRAWS, seed=ENV_SEED) for age in env_ages}
    report = {"hdri": str(env_file.name), "view": list(ENV_VIEW), "samples": samples, "draws": ENV_DRAWS,
              "seed": seed, "material": material, "normal_map": bool(normal_map), "cases": []}
    for kind, path in packages.items():
        scene, sun, cam, mat, _ = _flat_sample_rig(workdir, engine, resolution, components, path)
        bpy.data.objects.remove(sun)  # no lamps: the map alone
        _set_world(scene, 1.0, hdri)
        for node in scene.world.node_tree.nodes:
            if node.type == "TEX_ENVIRONMENT":
                node.interpolation = "Closest"  # each pixel a constant radiance, as integrated
        if scene.render.engine == "CYCLES":
            scene.cycles.samples = samples
        else:
            scene.eevee.taa_render_samples = samples
        _aim(cam, view, 5.0)
        # (tag, map filter, Dither): as built; the texels' inputs blended; each pixel its texel's
        modes = ((("", "Linear", 1.0), ("_inputs", "Linear", 0.0), ("_closest", "Closest", 0.0)) if kind == "layered"
                 else (("", "Linear", None), ("_closest", "Closest", None)))
        _, hit = _pixel_rays(cam, view, resolution)
        uv = (hit[..., :2] + 1.0) / 2.0
        inside = _sample_mask(uv)
        h, w = model.resolution, model.resolution
        col = np.clip((uv[..., 0] * w).astype(int), 0, w - 1)
        row = np.clip(((1.0 - uv[..., 1]) * h).astype(int), 0, h - 1)  # row 0 at the sample's top
        for age in env_ages:
            mat["tvbtf_age"] = float(age)
            bpy.ops.tvbtf.update_lights()
            want_texels, spread = truth[age]
            want = want_texels[row, col]
            mean_want = want[inside].mean(0)
            case = {"package": kind, "age": age, "pixels": int(inside.sum()), "reference_mean": mean_want.tolist(),
                    "reference_standard_error": float(np.sqrt(np.mean((np.sqrt((spread ** 2).mean((0, 1)) / (h * w))
                                                                       / want_texels.mean((0, 1))) ** 2)))}
            exposure = _png(workdir / f"env_{kind}_{engine}_{age:g}_reference.png", np.where(inside[..., None], want, 0))
            for tag, interpolation, dither in modes:
                _set_map_filter(mat, interpolation)
                if dither is not None:
                    mat.node_tree.nodes["TV-BTF"].inputs["Dither"].default_value = dither
                got, _ = _render(scene, str(workdir / f"env_{kind}_{engine}_{age:g}{tag}.exr"))
                mean_got = got[inside].mean(0)
                far = float(np.sqrt(np.mean(((mean_got - mean_want) / mean_want) ** 2)))
                texel_got = np.full((h, w, 3), np.nan)  # each texel's pixels' mean (NaN: no pixel inside)
                for r, c in np.ndindex(h, w):
                    sel = inside & (row == r) & (col == c)
                    if sel.any():
                        texel_got[r, c] = got[sel].mean(0)
                ok = np.isfinite(texel_got).all(-1)
                # the model is bilinear between its texel centres: a texel's pixels show its area
                # average, except with each pixel given its own texel's maps
                want_t = want_texels if tag == "_closest" else texel_area_average(want_texels)
                texel = float(np.linalg.norm(texel_got[ok] - want_t[ok]) / np.linalg.norm(want_t[ok]))
                _png(workdir / f"env_{kind}_{engine}_{age:g}{tag}_render.png", got, exposure)
                case.update({f"env{tag}_rel_err": far, f"env{tag}_texel_rel_err": texel, f"render{tag}_mean": mean_got.tolist()})
            report["cases"].append(case)
        _set_map_filter(mat, "Linear")
        if kind == "layered":
            mat.node_tree.nodes["TV-BTF"].inputs["Dither"].default_value = 1.0
    # the scene's own check: a white Diffuse BSDF on the same pixels has the map's irradiance / pi
    # (a stale camera pose put 4 % of the pixels off the sample until stop 37)
    dirs, radiance, pdf = sample_environment(env, ENV_DRAWS, ENV_SEED)
    want = (np.maximum(dirs[:, 2], 0.0)[:, None] / np.pi * radiance / pdf[:, None]).mean(0)
    _assign(next(o for o in scene.objects if o.type == "MESH"), _diffuse_material(1.0))
    got, _ = _render(scene, str(workdir / f"env_white_diffuse_{engine}.exr"))
    report["white_diffuse_rel_err"] = float(np.sqrt(np.mean(((got[inside].mean(0) - want) / want) ** 2)))
    for kind in packages:
        rows = [c for c in report["cases"] if c["package"] == kind]
        report[kind] = {key: max(c[key] for c in rows) for key in rows[0] if key.startswith("env_")}
    report["env_rel_err"] = report["layered"]["env_rel_err"]
    return report


def _set_map_filter(mat, interpolation: str):
    """The filter of the image lookups that a TV-BTF material's own node group builds Linear
    (the analytic maps, read between texel centres as the decoder reads them, and the warp's
    onsets): "Linear" as built, or "Closest", which gives each pixel its texel's inputs. Lookups
    built Closest (cells and tables) stay so, and the per-channel groups inside (the residual's)
    are not touched. Only the environment case sets Closest, to hold the fitted BSDFs
    themselves to a model whose texels are constant; there no rig light carries the residual,
    and at a measured age the warp weighs nothing."""
    for node in mat.node_tree.nodes["TV-BTF"].node_tree.nodes:
        if node.type == "TEX_IMAGE" and node.interpolation in ("Linear", "Closest"):
            if node.get("tvbtf_filter") is None:
                node["tvbtf_filter"] = node.interpolation  # as built
            node.interpolation = interpolation if node["tvbtf_filter"] == "Linear" else node["tvbtf_filter"]


def _box_hit(origins: np.ndarray, direction: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Whether rays origin + s * direction (s > 0) pass through the axis-aligned box [lo, hi]
    (slab test; direction has no zero component here)."""
    t0 = (lo - origins) / direction
    t1 = (hi - origins) / direction
    near = np.minimum(t0, t1).max(axis=-1)
    far = np.maximum(t0, t1).min(axis=-1)
    return (far > np.maximum(near, 0.0))


SHADOW_CASE = ((8.0, 20.0), (40.0, 30.0), 20.0)  # view, light (theta, phi in degrees), age
BOX = ((0.25, 0.2, 0.45), 0.4)  # centre, edge (Blender units; the sample spans -1..1): the shadow falls inside


def shadow_check(workdir: Path, engine: str, resolution: int = 96, components: int = 8) -> dict:
    """The decoder check with a box floating over the sample, between it and the sun: the OSL
    shader's trace() must put the sample in the box's shadow where a ray toward the sun meets
    the box (computed here by a slab test), and match the decoder elsewhere. Pixels within
    2 of a shadow or box edge are left out (a sharp edge splits them)."""
    from ..package.decode import Decoder
    from ..package.io import open_package

    bpy = _bpy()
    scene, sun, cam, mat, pkg_path = _flat_sample_rig(workdir, engine, resolution, components)
    (view, light, age), (centre, edge) = SHADOW_CASE, BOX
    bpy.ops.mesh.primitive_cube_add(size=edge, location=centre)
    got, origins, hit, uv, v, l_dir = _shoot(scene, cam, sun, mat, view, light, age,
                                             workdir / f"shadow_{engine}.exr", resolution)
    lo, hi = np.asarray(centre) - edge / 2, np.asarray(centre) + edge / 2
    box_seen = _box_hit(origins, -v, lo, hi)  # the camera sees the box, not the sample
    shadowed = _box_hit(hit + 1e-6 * l_dir, l_dir, lo, hi)
    sample = _sample_mask(uv) & _erode(~box_seen, 2)
    lit, dark = sample & _erode(~shadowed, 2), sample & _erode(shadowed, 2)
    dec = Decoder(open_package(pkg_path), components)
    want = np.zeros_like(got)
    want[lit] = dec.decode(uv[lit], v, l_dir, float(age)) * sun.data.energy / np.pi
    exposure = _png(workdir / f"shadow_{engine}_decoder.png", want)
    _png(workdir / f"shadow_{engine}_render.png", got, exposure)
    compared = lit | dark
    norm = max(np.linalg.norm(want[compared]), 1e-20)
    rel = float(np.linalg.norm(got[compared] - want[compared]) / norm)
    # what a shader without shadows would score: the check's power to see them
    unshadowed = dec.decode(uv[dark], v, l_dir, float(age)) * sun.data.energy / np.pi
    lit_mean = float(got[lit].mean()) if lit.any() else 0.0
    return {"shadow_rel_rmse": rel, "shadowless_rel_rmse": float(np.linalg.norm(unshadowed) / norm),
            "lit_pixels": int(lit.sum()), "shadowed_pixels": int(dark.sum()),
            # what a shadowed pixel still shows, against a lit one's mean (no world light: 0)
            "shadowed_over_lit": float(got[dark].mean() / lit_mean) if dark.any() and lit_mean > 0 else None}


def _erode(mask: np.ndarray, pixels: int) -> np.ndarray:
    """Drop pixels within `pixels` of the mask's border: a rasteriser shades edge pixels of the
    square at points its geometry interpolation extrapolates, which no decoder query matches."""
    out = mask.copy()
    for _ in range(pixels):
        inner = out.copy()
        inner[1:] &= out[:-1]
        inner[:-1] &= out[1:]
        inner[:, 1:] &= out[:, :-1]
        inner[:, :-1] &= out[:, 1:]
        out = inner
    return out


def _plane_mask(scene, plane, resolution: int) -> np.ndarray:
    """Pixels whose centre sees the square (its four corners projected into the camera)."""
    from bpy_extras.object_utils import world_to_camera_view
    from matplotlib.path import Path as Polygon

    corners = [world_to_camera_view(scene, scene.camera, plane.matrix_world @ plane.data.vertices[i].co)
               for i in (0, 1, 3, 2)]  # primitive_plane_add's vertices in order around the square
    s = (np.arange(resolution) + 0.5) / resolution
    X, Y = np.meshgrid(s, 1 - s)
    inside = Polygon([(c.x, c.y) for c in corners]).contains_points(np.stack([X.ravel(), Y.ravel()], 1))
    return _erode(inside.reshape(resolution, resolution), 1)


def fidelity(engine: str, workdir: Path) -> dict:
    workdir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    lam = lambert_check(workdir, engine)
    lam_world = lambert_check(workdir, engine, world=0.5)
    # the analytic layer (format version 4) and its residual against the decoder, before the
    # decoder check: on the OSL path a layered material rendered after the BTF-only one in the
    # same process rendered a band of rows thousands of times too bright in some runs (cause not
    # found; docs/blender.md, "Known limits"); alone, or first, it never did in 20 runs.
    # EEVEE's Principled BSDF is not Cycles' (docs/principled.md)
    analytic = analytic_check(workdir, engine) if engine in ("cycles", "osl") else None
    dec = decoder_check(workdir, engine)
    report = {"engine": engine, "lambert_rel_err": max(lam["lambert_rel_err"], lam_world["lambert_rel_err"]),
              "decoder_rel_rmse": dec["decoder_rel_rmse"], "lambert": lam, "lambert_world": lam_world,
              "decoder": dec}
    if engine in ("cycles", "osl"):
        # the numpy Principled BSDF the analytic layer is fitted with, against Cycles' own (EEVEE
        # approximates the Principled BSDF: 4-38 % off Cycles, docs/principled.md; not checked here)
        from .principled_check import principled_check

        report["principled"] = principled_check(workdir, engine)
        report["principled_rel_rmse"] = report["principled"]["principled_rel_rmse"]
        report["analytic"] = analytic
        report["analytic_rel_rmse"] = analytic["analytic_rel_rmse"]
    if engine == "cycles":
        # under an HDRI and no lamps, against the material model's Monte Carlo integral there
        report["environment"] = environment_check(workdir, engine)
        report["env_rel_err"] = report["environment"]["env_rel_err"]
    if engine == "osl":  # only the OSL shader traces shadow rays; the node path has none
        report["shadow"] = shadow_check(workdir, engine)
        report["shadow_rel_rmse"] = report["shadow"]["shadow_rel_rmse"]
    report.update(seconds=time.perf_counter() - t0, images=str(workdir))
    (workdir / f"fidelity_{engine}.json").write_text(json.dumps(report, indent=1))
    return report
