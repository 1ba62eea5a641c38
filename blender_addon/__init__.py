"""TV-BTF Materials: Blender extension entry point; it only registers.

Uses nothing but bpy, mathutils and numpy. The package reader in `tvbtf_format/` is an
exact copy of the backend's `tvbtf.format`, placed here by tools/build_extension.py.
"""

import os
import sys

import bpy

from . import operators, sync, ui

_MODULES = (operators, ui, sync)


def _enable_osl_queries():
    """Cycles reads an OSL script's parameters with the bundled `oslquery` module, which is not
    on Blender's module path by default: without it Script nodes silently get no sockets."""
    site = os.path.join(bpy.utils.resource_path("LOCAL"), "python", "lib",
                        f"python{sys.version_info.major}.{sys.version_info.minor}", "site-packages")
    if os.path.isdir(site) and site not in sys.path:
        sys.path.append(site)


def register():
    _enable_osl_queries()
    for module in _MODULES:
        module.register()


def unregister():
    for module in reversed(_MODULES):
        module.unregister()
