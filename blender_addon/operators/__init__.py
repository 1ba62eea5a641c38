"""One operator per module; each module exports a `classes` tuple (registered in order)."""

import bpy

from . import import_package, update_lights, validate_package

classes = (*validate_package.classes, *import_package.classes, *update_lights.classes)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.TOPBAR_MT_file_import.append(import_package.menu_import)


def unregister():
    bpy.types.TOPBAR_MT_file_import.remove(import_package.menu_import)
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
