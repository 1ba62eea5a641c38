"""TV-BTF Materials: Blender extension entry point; it only registers.

Uses nothing but bpy, mathutils and numpy. The package reader in `tvbtf_format/` is an
exact copy of the backend's `tvbtf.format`, placed here by tools/build_extension.py.
"""

from . import operators, ui

_MODULES = (operators, ui)


def register():
    for module in _MODULES:
        module.register()


def unregister():
    for module in reversed(_MODULES):
        module.unregister()
