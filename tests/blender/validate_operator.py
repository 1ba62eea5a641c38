"""Run inside Blender's Python (the bpy module): install the built extension zip into a
throwaway repository, then call its operator on a good and a bad package.

argv: EXTENSION_ZIP GOOD_PACKAGE BAD_PACKAGE; prints RESULT lines the test reads.
"""

import sys
import tempfile

import bpy

zip_path, good, bad = sys.argv[-3:]
bpy.ops.wm.read_factory_settings(use_empty=True)
repo_dir = tempfile.mkdtemp()
bpy.context.preferences.extensions.repos.new(name="tvbtf_test", module="tvbtf_test", custom_directory=repo_dir,
                                             source="USER")
result = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="tvbtf_test", enable_on_install=True)
print("RESULT install", sorted(result))
print("RESULT good", sorted(bpy.ops.tvbtf.validate_package(filepath=good)))
try:
    bpy.ops.tvbtf.validate_package(filepath=bad)
    print("RESULT bad accepted")
except RuntimeError as e:
    print("RESULT bad refused", str(e).strip().splitlines()[0])
