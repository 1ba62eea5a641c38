"""The numpy Principled BSDF (tvbtf.shading.principled) held to Blender's own render.

Cases with a tilted Normal input (a normal map's) check what Cycles does with it: the glossy
lobes about a normal raised toward the surface's where the view's mirror direction would go
below it, and the diffuse's bump shadowing.

A flat plane with a Principled BSDF (distribution GGX) under one point light (radius 0, no
soft falloff, Cycles' point of power P gives irradiance P cos / (4 pi d^2)), seen by an
orthographic camera: every pixel has the same view direction and its own light direction
and distance, so one render compares hundreds of (view, light) pairs. Direct light only,
one sample at each pixel centre; the anisotropic cases take their tangent from the plane's
UV map (+x), as the shading frame does.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..common.directions import spherical_to_vectors
from ..shading.principled import Principled, evaluate
from . import blender_render as br

# (name, node inputs): each glossy lobe alone and in layers, tints, anisotropy
PRINCIPLED_CASES = (
    ("plastic", dict(base_color=(0.8, 0.3, 0.1), roughness=0.4)),
    ("glossy plastic, tinted specular", dict(base_color=(0.2, 0.5, 0.3), roughness=0.2, specular_ior_level=0.8,
                                              specular_tint=(1.0, 0.7, 0.5), ior=1.45)),
    ("rough dielectric, low level", dict(base_color=(0.6, 0.6, 0.6), roughness=0.75, specular_ior_level=0.25)),
    ("metal, F82 tint", dict(base_color=(0.95, 0.64, 0.54), metallic=1.0, roughness=0.3,
                             specular_tint=(0.9, 0.8, 1.0))),
    ("half metallic", dict(base_color=(0.5, 0.5, 0.9), metallic=0.5, roughness=0.55)),
    ("anisotropic steel", dict(base_color=(0.6, 0.6, 0.62), metallic=1.0, roughness=0.45, anisotropic=0.8,
                               anisotropic_rotation=0.125)),
    ("clear coat over paint", dict(base_color=(0.05, 0.1, 0.5), roughness=0.5, coat_weight=1.0,
                                   coat_roughness=0.1, coat_ior=1.5)),
    ("tinted half coat over metal", dict(base_color=(0.7, 0.7, 0.7), metallic=1.0, roughness=0.35,
                                         coat_weight=0.6, coat_roughness=0.25, coat_ior=1.6,
                                         coat_tint=(0.9, 0.8, 0.6))),
    # a normal map's Normal (the coat's stays the surface's): tilted 30 degrees away from the
    # second view, whose mirror direction about it goes below the surface (Cycles raises the
    # glossy lobes' normal), and the diffuse's bump shadowing
    ("metal, tilted normal", dict(base_color=(0.95, 0.64, 0.54), metallic=1.0, roughness=0.3,
                                  normal=(30.0, 200.0))),
    ("anisotropic steel, tilted normal", dict(base_color=(0.6, 0.6, 0.62), metallic=1.0, roughness=0.45,
                                              anisotropic=0.8, anisotropic_rotation=0.125, normal=(30.0, 200.0))),
    ("coated plastic, tilted normal", dict(base_color=(0.8, 0.3, 0.1), roughness=0.4, coat_weight=1.0,
                                           coat_roughness=0.1, normal=(40.0, 100.0))),
)
VIEWS = ((8.0, 70.0), (35.0, 20.0), (60.0, 200.0))  # theta, phi in degrees (straight down, pixel centres fall on the plane's diagonal edge)
LIGHT_DISTANCE = 2.5
LIGHT_OFFSET = (0.25, -0.15, 0.0)  # the highlight off centre, so the plane holds both its peak and its tail
LIGHT_POWER = 50.0  # at LIGHT_DISTANCE; scaled with the distance squared
# A sharp lobe's highlight must span many pixels: Cycles places its one sample within 0.005 px of
# the pixel centre, which moves the light direction by a few 1e-5 rad, enough to change a lobe
# of alpha 0.01 by 0.3 % when its highlight is 1.5 px wide. So the light moves away to
# HIGHLIGHT_REACH / alpha (the highlight then ~25 px wide at 64 px).
HIGHLIGHT_REACH = 0.6

_SOCKETS = {"base_color": "Base Color", "metallic": "Metallic", "roughness": "Roughness", "ior": "IOR",
            "specular_ior_level": "Specular IOR Level", "specular_tint": "Specular Tint",
            "anisotropic": "Anisotropic", "anisotropic_rotation": "Anisotropic Rotation",
            "coat_weight": "Coat Weight", "coat_roughness": "Coat Roughness", "coat_ior": "Coat IOR",
            "coat_tint": "Coat Tint"}


def _principled_material(inputs: dict):
    bpy = br._bpy()
    mat = bpy.data.materials.new("Principled check")
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = nodes["Principled BSDF"]
    bsdf.distribution = "GGX"
    values = {f: getattr(Principled(), f) for f in _SOCKETS} | inputs
    if "normal" in inputs:  # (theta, phi) in degrees: a world-space Normal, the plane's frame being the world's
        normal = nodes.new("ShaderNodeCombineXYZ")
        for k, c in enumerate(spherical_to_vectors(*inputs["normal"])[0]):
            normal.inputs[k].default_value = float(c)
        links.new(normal.outputs[0], bsdf.inputs["Normal"])
    for key, socket in _SOCKETS.items():
        v = values[key]
        bsdf.inputs[socket].default_value = (*v, 1.0) if isinstance(v, tuple) else (
            (v, v, v, 1.0) if key in Principled.COLOURS else v)
    tangent = nodes.new("ShaderNodeTangent")
    tangent.direction_type = "UV_MAP"
    links.new(tangent.outputs["Tangent"], bsdf.inputs["Tangent"])
    return mat


def _sharpest_alpha(p: Principled) -> float:
    alphas = [float(np.asarray(p.roughness)) ** 2 * (1.0 - 0.45 * float(np.asarray(p.anisotropic)))]
    if float(np.asarray(p.coat_weight)) > 0.0:
        alphas.append(float(np.asarray(p.coat_roughness)) ** 2)
    return max(min(alphas), 1e-6)


def principled_check(workdir: Path, engine: str = "cycles", resolution: int = 64) -> dict:
    """Each case's relative RMSE (render against evaluate) over the plane's pixels, per view
    and over all three; with the largest pixel's relative error where the value is not tiny."""
    bpy = br._bpy()
    workdir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    scene = br.reset_blender(engine, 1, (resolution, resolution))
    br._sharp_pixels(scene)
    bpy.ops.mesh.primitive_plane_add(size=2.0)
    plane = bpy.context.active_object
    cam = bpy.data.objects.new("Ortho", bpy.data.cameras.new("Ortho"))
    cam.data.type = "ORTHO"
    cam.data.ortho_scale = 2.2
    scene.collection.objects.link(cam)
    scene.camera = cam
    lamp = bpy.data.objects.new("Point", bpy.data.lights.new("Point", "POINT"))
    lamp.data.energy = LIGHT_POWER
    lamp.data.shadow_soft_size = 0.0
    lamp.data.use_soft_falloff = False
    scene.collection.objects.link(lamp)
    cases = []
    for k, (name, inputs) in enumerate(PRINCIPLED_CASES):
        mat = _principled_material(inputs)
        plane.data.materials.clear()
        plane.data.materials.append(mat)
        params = Principled(**{key: np.asarray(v, np.float64) for key, v in inputs.items() if key != "normal"},
                            normal=spherical_to_vectors(*inputs["normal"])[0] if "normal" in inputs else None)
        distance = max(LIGHT_DISTANCE, HIGHLIGHT_REACH / _sharpest_alpha(params))
        lamp.data.energy = LIGHT_POWER * (distance / LIGHT_DISTANCE) ** 2
        got_all, want_all, per_view = [], [], []
        for j, view in enumerate(VIEWS):
            v = spherical_to_vectors(*view)[0]
            br._aim(cam, v, 5.0)
            mirror = np.array([-v[0], -v[1], v[2]])
            if params.normal is not None:  # the highlight about the tilted normal, where it is above the plane
                about = 2.0 * np.dot(v, params.normal) * params.normal - v
                mirror = about if about[2] > 0.2 else mirror
            light_pos = np.asarray(LIGHT_OFFSET) + distance * mirror
            lamp.location = tuple(light_pos)
            got, _ = br._render(scene, str(workdir / f"principled_{engine}_{k}_{j}.exr"))
            _, hit = br._pixel_rays(cam, v, resolution)
            inside = br._erode((np.abs(hit[..., :2]) < 1.0).all(-1), 1)
            to_light = light_pos - hit[inside]
            d2 = np.sum(to_light ** 2, axis=-1, keepdims=True)
            l_dir = to_light / np.sqrt(d2)
            want = np.zeros_like(got, dtype=np.float64)
            want[inside] = evaluate(params, v, l_dir) * lamp.data.energy / (4.0 * np.pi * d2)
            exposure = br._png(workdir / f"principled_{engine}_{k}_{j}_numpy.png", want.astype(np.float32))
            br._png(workdir / f"principled_{engine}_{k}_{j}_render.png", got, exposure)
            g, w = got[inside].astype(np.float64), want[inside]
            per_view.append(float(np.linalg.norm(g - w) / max(np.linalg.norm(w), 1e-30)))
            got_all.append(g)
            want_all.append(w)
        g, w = np.concatenate(got_all), np.concatenate(want_all)
        big = w > 1e-3 * w.max()
        cases.append({"case": name, "inputs": {key: list(v) if isinstance(v, tuple) else v for key, v in inputs.items()},
                      "rel_rmse": float(np.linalg.norm(g - w) / max(np.linalg.norm(w), 1e-30)),
                      "rel_rmse_per_view": per_view,
                      "max_pixel_rel_err": float(np.max(np.abs(g[big] - w[big]) / w[big])),
                      "pixels": int(g.shape[0]), "light_distance": distance})
        bpy.data.materials.remove(mat)
    return {"engine": engine, "principled_rel_rmse": max(c["rel_rmse"] for c in cases), "views": VIEWS,
            "cases": cases, "seconds": time.perf_counter() - t0}
