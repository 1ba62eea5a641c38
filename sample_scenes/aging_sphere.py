"""Build the demo scene for a package: a shader ball (sphere on a pedestal) under a key and a
fill light, Age keyframed from the first to the last measured age over 120 frames, saved as
a .blend (the atlas packed inside: the file travels alone).

With the Blender application (the TV-BTF extension installed):
    blender -b -P sample_scenes/aging_sphere.py -- PACKAGE OUT.blend [--engine cycles|osl|eevee]
With the bpy module from this repository (the extension is loaded from the source tree):
    PYTHONPATH=backend python sample_scenes/aging_sphere.py PACKAGE OUT.blend
Then render a frame: blender -b OUT.blend -f 60, or the whole time-lapse with -a.
"""

import argparse
import os
import sys

import bpy


def arguments():
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    ap = argparse.ArgumentParser(description="Build the TV-BTF demo scene and save it as a .blend.")
    ap.add_argument("package")
    ap.add_argument("blend")
    ap.add_argument("--engine", default="cycles", choices=("cycles", "osl", "eevee"))
    ap.add_argument("--components", type=int, default=12)
    return ap.parse_args(argv)


def main():
    args = arguments()
    blend = os.path.abspath(args.blend)
    if any(name.split(".")[-1] == "tvbtf" for name in bpy.context.preferences.addons.keys()):
        bpy.ops.wm.read_homefile(use_empty=True)  # keeps the preferences: the extension stays enabled
        engine = "BLENDER_EEVEE" if args.engine == "eevee" else "CYCLES"
        bpy.context.scene.render.engine = engine
        if engine == "CYCLES":
            bpy.context.scene.cycles.shading_system = args.engine == "osl"
    else:  # the bpy module: load the extension from this repository
        sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "backend"))
        from tvbtf.render.blender_render import reset_blender

        reset_blender(args.engine, 32, (512, 512))
    from tvbtf_scene import build  # noqa: E402  (sample_scenes/tvbtf_scene.py, no add-on imports)

    os.makedirs(os.path.dirname(blend), exist_ok=True)
    build(args.package, args.engine, args.components)
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    print(f"saved {blend}")


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    main()
