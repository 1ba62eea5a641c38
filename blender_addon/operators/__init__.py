"""One operator per module; each module exports a `classes` tuple (registered in order)."""

import bpy

from . import validate_package

classes = (*validate_package.classes,)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
