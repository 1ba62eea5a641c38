"""The scene the layered-package scripts here share (run with the bpy module and
PYTHONPATH=backend; a script's own folder is on sys.path): a layered package of 8 components
(rust seed 1 on the 52-direction dome, 16 x 16 texels, steps 0 and 10, random maps) on
build_scene's sphere and floor, Cycles at 4 samples, 48 x 48, at age 5 (between the steps)."""

from pathlib import Path

import numpy as np

from tvbtf.common.directions import dome_subset
from tvbtf.package.io import write_package
from tvbtf.render.blender_render import _assign, _bpy, build_scene, import_package, reset_blender
from tvbtf.shading.layer import FLAT_RANGES, random_maps
from tvbtf.simulation.materials import make_material
from tvbtf.simulation.synth import synth_content


def layered_sphere(work: Path, package_name: str, slots: int, extra_lights=()):
    """(bpy, scene, objects, material); extra_lights: (x, y) of point lights added at z 4."""
    d = dome_subset("small")
    content = synth_content(make_material("rust", 16, seed=1, ages=(0.0, 10.0)), (0.0, 10.0), d, d, 8)
    # without a normal map (the default fit's; the tolerances of the scripts here were measured so)
    content.analytic = [random_maps(16, 16, np.random.default_rng(6), FLAT_RANGES) for _ in content.steps]
    pkg = write_package(work / package_name, content, overwrite=True)
    bpy = _bpy()
    scene = reset_blender("cycles", 4, (48, 48))
    objects = build_scene("sphere", fill=True)
    for k, (x, y) in enumerate(extra_lights):
        light = bpy.data.objects.new(f"Extra{k}", bpy.data.lights.new(f"Extra{k}", "POINT"))
        light.data.energy = 300.0
        light.location = (x, y, 4.0)
        scene.collection.objects.link(light)
    mat = import_package(pkg, 8, slots, "cycles")
    for obj in objects:
        _assign(obj, mat)
    mat["tvbtf_age"] = 5.0
    return bpy, scene, objects, mat
